//! One pyramid level of the lifting as a renderer operation: sample every view's feature map at
//! the projected voxel centres, fuse the views with a masked mean and variance, and give voxels
//! that no view sees a learned empty feature.
//!
//! The model's lifting (`sslcounter-model`'s `lifting` module) builds the plan (projected points
//! and visibility, constant data) and calls [`RenderOps::lift_pyramid`] on every level at once
//! ([`RenderOps::lift_views`] is one level); this module holds the references with burn ops. The
//! fused CPU kernel is `sslcounter_kernels::lifting`.

use burn::tensor::{backend::Backend, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{check_shape, RenderError, Result};
use crate::ops::RenderOps;
use crate::trilinear::trilinear_gather;

/// Masked mean and variance over the views of samples `[V, N, F]` with visibility `[V, N, 1]`,
/// and the empty feature `empty` (`[2 F]`) where no view sees a voxel: returns `[N, 2 F]`, per
/// voxel the mean then the variance.
///
/// `count = sum_v m_v`, `mean = sum_v s_v m_v / max(count, 1)`, `var = sum_v (s_v - mean)^2 m_v
/// / max(count, 1)`; the result is `stats * seen + empty * (1 - seen)` with `seen = count > 0.5`.
/// Both statistics are symmetric in the views, so the result does not depend on their order or
/// count.
///
/// The sums over views and the centring run on `[V, N F]` views of the samples: a tensor
/// broadcast along its first axis only is a shared row there, which burn-flex adds and
/// multiplies with SIMD, while `[1, N, F]` against `[V, N, F]` (and the backward of a sum over
/// the first of three axes, a product with such a broadcast) falls to its element-by-element
/// strided loop (45 % of the samples of flex's lifting step in a `perf` profile before).
pub fn view_statistics<B: Backend>(
    samples: Tensor<B, 3>,
    mask: Tensor<B, 3>,
    empty: Tensor<B, 1>,
) -> Result<Tensor<B, 2>> {
    let [v, n, f] = samples.dims();
    check_shape("mask", &mask.dims(), &[Some(v), Some(n), Some(1)])?;
    check_shape("empty", &empty.dims(), &[Some(2 * f)])?;
    let count = mask.clone().sum_dim(0).reshape([n, 1]); // [N, 1]

    // A product with the reciprocal, taken by a division: the backward of a division by a tensor
    // multiplies by burn's `recip`, which burn-ndarray computes with the CPU's approximate
    // reciprocal (relative error up to 3.7e-4 with AVX2's `rcpps`, 6e-5 with AVX-512's `rcp14`),
    // while a division's forward and a product's backward are exact.
    let inv = count.ones_like() / count.clone().clamp_min(1.0); // [N, 1]
    let sum_views = |t: Tensor<B, 3>| t.reshape([v, n * f]).sum_dim(0).reshape([n, f]);
    let mean = sum_views(samples.clone() * mask.clone()) * inv.clone(); // [N, F]
    let centred = (samples.reshape([v, n * f]) - mean.clone().reshape([1, n * f])).reshape([v, n, f]);
    let var = sum_views(centred.clone() * centred * mask) * inv; // [N, F]
    let seen = count.greater_elem(0.5).float(); // [N, 1]
    let stats = Tensor::cat(vec![mean, var], 1); // [N, 2 F]
    Ok(stats * seen.clone() + empty.reshape([1, 2 * f]) * (seen.neg() + 1.0))
}

/// Checks the shapes of a lifting call: `features` `[V, F, H, W]` with `V, H, W >= 1`, `points`
/// `[V, N, 3]`, `mask` `[V, N, 1]`, `empty` `[2 F]`.
pub(crate) fn check_lift_shapes<B: Backend>(
    features: &Tensor<B, 4>,
    points: &Tensor<B, 3>,
    mask: &Tensor<B, 3>,
    empty: &Tensor<B, 1>,
) -> Result<()> {
    check_lift_dims(features.dims(), points.dims(), mask.dims(), empty.dims())
}

/// [`check_lift_shapes`] on the dimensions alone.
fn check_lift_dims(
    features: [usize; 4],
    points: [usize; 3],
    mask: [usize; 3],
    empty: [usize; 1],
) -> Result<()> {
    let [v, f, h, w] = features;
    if v == 0 || h == 0 || w == 0 {
        return Err(RenderError::Shape {
            what: "features",
            expected: "[V >= 1, F, H >= 1, W >= 1]".to_string(),
            got: features.to_vec(),
        });
    }
    check_shape("points", &points, &[Some(v), None, Some(3)])?;
    let n = points[1];
    check_shape("mask", &mask, &[Some(v), Some(n), Some(1)])?;
    check_shape("empty", &empty, &[Some(2 * f)])
}

/// The reference of [`RenderOps::lift_views`]: [`trilinear_gather`] on each map viewed as a
/// one-cell-high volume `[V, F, 1, H, W]`, then [`view_statistics`].
///
/// - `features`: `[V, F, H, W]`, one pyramid level of every view.
/// - `points`: `[V, N, 3]`, the voxel centres' normalised map coordinates `(x, y, z)` (`z` is
///   ignored: the map is one cell high), border-clamped.
/// - `mask`: `[V, N, 1]`, 1 where the view sees the voxel.
/// - `empty`: `[2 F]`, the level's empty feature.
/// - returns `[N, 2 F]`.
pub fn lift_views_reference<B: Backend>(
    features: Tensor<B, 4>,
    points: Tensor<B, 3>,
    mask: Tensor<B, 3>,
    empty: Tensor<B, 1>,
) -> Result<Tensor<B, 2>> {
    lift_views_with(trilinear_gather, features, points, mask, empty)
}

/// [`lift_views_reference`] with `lookup` (semantics of [`trilinear_gather`]) in place of
/// `trilinear_gather`: the GPU path samples the maps with its lookup kernel
/// ([`RenderOps::trilinear_lookup`]) and keeps the tensor-level statistics.
pub(crate) fn lift_views_with<B: Backend>(
    lookup: impl FnOnce(Tensor<B, 5>, Tensor<B, 3>) -> Result<Tensor<B, 3>>,
    features: Tensor<B, 4>,
    points: Tensor<B, 3>,
    mask: Tensor<B, 3>,
    empty: Tensor<B, 1>,
) -> Result<Tensor<B, 2>> {
    check_lift_shapes(&features, &points, &mask, &empty)?;
    let [v, f, h, w] = features.dims();
    let samples = lookup(features.reshape([v, f, 1, h, w]), points)?; // [V, N, F]
    view_statistics(samples, mask, empty)
}

/// One pyramid level's inputs to [`RenderOps::lift_pyramid`] (shapes as [`lift_views_reference`]).
#[derive(Debug, Clone)]
pub struct LiftLevelInputs<B: Backend> {
    /// `[V, F, H_l, W_l]`, the level's map of every view.
    pub features: Tensor<B, 4>,
    /// `[V, N, 3]`, the voxel centres' normalised map coordinates.
    pub points: Tensor<B, 3>,
    /// `[V, N, 1]`, 1 where the view sees the voxel.
    pub mask: Tensor<B, 3>,
}

/// Checks a pyramid lifting call: at least one level, each a valid [`lift_views_reference`]
/// call with its row of `empty` (`[L, 2 F]`, one row per level), every level over the same `N`
/// voxels. Returns `(N, F)`.
pub(crate) fn check_pyramid_shapes<B: Backend>(
    levels: &[LiftLevelInputs<B>],
    empty: &Tensor<B, 2>,
) -> Result<(usize, usize)> {
    let [rows, width] = empty.dims();
    let first = levels.first().ok_or_else(|| RenderError::Shape {
        what: "pyramid levels",
        expected: "at least one level".to_string(),
        got: vec![0],
    })?;
    let [_, f, _, _] = first.features.dims();
    check_shape("empty", &[rows, width], &[Some(levels.len()), Some(2 * f)])?;
    let n = first.points.dims()[1];
    for level in levels {
        check_lift_dims(level.features.dims(), level.points.dims(), level.mask.dims(), [width])?;
        check_shape("points", &level.points.dims(), &[None, Some(n), Some(3)])?;
    }
    Ok((n, f))
}

/// Every level through `lift` (semantics of [`lift_views_reference`]) with its row of `empty`,
/// the `[N, 2 F]` results side by side and transposed: `[2 F L, N]`.
pub(crate) fn lift_pyramid_with<B: Backend>(
    lift: impl Fn(Tensor<B, 4>, Tensor<B, 3>, Tensor<B, 3>, Tensor<B, 1>) -> Result<Tensor<B, 2>>,
    levels: Vec<LiftLevelInputs<B>>,
    empty: Tensor<B, 2>,
) -> Result<Tensor<B, 2>> {
    let (_, f) = check_pyramid_shapes(&levels, &empty)?;
    let parts = levels
        .into_iter()
        .enumerate()
        .map(|(l, level)| {
            let row = empty.clone().narrow(0, l, 1).reshape([2 * f]);
            lift(level.features, level.points, level.mask, row)
        })
        .collect::<Result<Vec<_>>>()?; // L x [N, 2 F]
    Ok(Tensor::cat(parts, 1).swap_dims(0, 1)) // [2 F L, N]
}

/// The reference of [`RenderOps::lift_pyramid`]: [`lift_views_reference`] per level, the levels'
/// `[N, 2 F]` results concatenated along the channels and transposed.
///
/// - `levels`: the `L >= 1` levels, each over the same `N` voxels with the same `F` channels.
/// - `empty`: `[L, 2 F]`, row `l` the empty feature of level `l`.
/// - returns `[2 F L, N]`: rows `2 F l .. 2 F (l + 1)` are level `l`'s mean then variance.
pub fn lift_pyramid_reference<B: Backend>(
    levels: Vec<LiftLevelInputs<B>>,
    empty: Tensor<B, 2>,
) -> Result<Tensor<B, 2>> {
    lift_pyramid_with(lift_views_reference, levels, empty)
}

/// Every level of the lifting with the chosen implementation; shapes as
/// [`lift_pyramid_reference`].
pub fn lift_pyramid<B: RenderOps>(
    method: LiftMethod,
    levels: Vec<LiftLevelInputs<B>>,
    empty: Tensor<B, 2>,
) -> Result<Tensor<B, 2>> {
    match method {
        LiftMethod::Fused => B::lift_pyramid(levels, empty),
        LiftMethod::Reference => lift_pyramid_reference(levels, empty),
    }
}

/// Which implementation [`lift_views`] and [`lift_pyramid`] use. Both compute the same outputs
/// (to rounding).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum LiftMethod {
    /// The backend's [`RenderOps::lift_views`] / [`RenderOps::lift_pyramid`] (the default): the
    /// fused CPU kernel on burn-ndarray (f32) and burn-flex, one autodiff node with a
    /// hand-written backward under `Autodiff`, and the reference on the other backends.
    #[default]
    Fused,
    /// [`lift_views_reference`] / [`lift_pyramid_reference`] on every backend (burn tensor ops).
    Reference,
}

/// One level of the lifting with the chosen implementation; shapes as
/// [`lift_views_reference`].
pub fn lift_views<B: RenderOps>(
    method: LiftMethod,
    features: Tensor<B, 4>,
    points: Tensor<B, 3>,
    mask: Tensor<B, 3>,
    empty: Tensor<B, 1>,
) -> Result<Tensor<B, 2>> {
    match method {
        LiftMethod::Fused => B::lift_views(features, points, mask, empty),
        LiftMethod::Reference => lift_views_reference(features, points, mask, empty),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    type TestBackend = NdArray;

    fn values<const D: usize>(t: Tensor<TestBackend, D>) -> Vec<f32> {
        t.into_data().convert::<f32>().to_vec().unwrap()
    }

    #[test]
    fn statistics_are_the_masked_mean_and_variance_or_the_empty_feature() {
        let d = Default::default();
        // Two views, one channel, three voxels: seen by both, by the first only, by none.
        let samples =
            Tensor::<TestBackend, 1>::from_floats([1.0, 5.0, 7.0, 3.0, 9.0, 11.0], &d).reshape([2, 3, 1]);
        let mask =
            Tensor::<TestBackend, 1>::from_floats([1.0, 1.0, 0.0, 1.0, 0.0, 0.0], &d).reshape([2, 3, 1]);
        let empty = Tensor::<TestBackend, 1>::from_floats([-4.0, 0.5], &d);
        let out = view_statistics(samples, mask, empty).unwrap();
        // Per voxel: (mean, variance); the third is the empty feature.
        assert_eq!(values(out), vec![2.0, 1.0, 5.0, 0.0, -4.0, 0.5]);
    }

    #[test]
    fn shapes_are_checked() {
        let d = Default::default();
        let features = Tensor::<TestBackend, 4>::zeros([2, 3, 4, 5], &d);
        let points = Tensor::<TestBackend, 3>::zeros([2, 7, 3], &d);
        let mask = Tensor::<TestBackend, 3>::zeros([2, 7, 1], &d);
        let empty = Tensor::<TestBackend, 1>::zeros([6], &d);
        assert_eq!(
            lift_views_reference(features.clone(), points.clone(), mask.clone(), empty.clone())
                .unwrap()
                .dims(),
            [7, 6]
        );
        let bad_empty = Tensor::<TestBackend, 1>::zeros([3], &d);
        assert!(matches!(
            lift_views_reference(features.clone(), points.clone(), mask.clone(), bad_empty),
            Err(RenderError::Shape { what: "empty", .. })
        ));
        let bad_mask = Tensor::<TestBackend, 3>::zeros([1, 7, 1], &d);
        assert!(matches!(
            TestBackend::lift_views(features, points, bad_mask, empty),
            Err(RenderError::Shape { what: "mask", .. })
        ));
    }
}
