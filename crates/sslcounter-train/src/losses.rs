//! The paper's loss terms (section 2.3) as small tensor functions.
//!
//! Gradient flow of the consistency terms, and why:
//! - **density consistency** `MSE(D_r, D_bar_r)`: the encoder's image density `D_bar` is the
//!   target and is detached. The point of the term is to teach the *volume* (through the decoder)
//!   a spatially meaningful density from the 2D branch, which is the better-supervised one on
//!   labeled frames and the only one with a direct image-space signal on unlabeled ones; letting
//!   gradient flow into the 2D head as well would let both sides collapse to agree on zero.
//! - **depth prior** `Z_r` vs `Z_bar`: the prior is a fixed input (no parameters).
//! - **colour** `C_r` vs the input pixel: the pixel is data.

use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

/// The opacity below which [`expected_depth`] stops dividing (a ray this transparent has no
/// meaningful surface; its normalised depth then shrinks towards 0 instead of amplifying noise).
pub const DEPTH_OPACITY_FLOOR: f64 = 1e-3;

/// The expected depth of the surface a ray meets, `Z_r / max(O_r, DEPTH_OPACITY_FLOOR)`, from
/// the composited depth `Z_r = sum_i w_i t_i` and opacity `O_r = sum_i w_i` (both `[K]`, see
/// `sslcounter_render::Composited`). `Z_r` alone is the expectation with the missing mass
/// `1 - O_r` put at depth 0, so it scales with each ray's opacity; divided by `O_r` it is the
/// mean depth given that the ray stops, which is what a depth prior (and `1 / Z` for a
/// disparity prior) describes. Returns `[K]`.
pub fn expected_depth<B: Backend>(depth: Tensor<B, 1>, opacity: Tensor<B, 1>) -> Tensor<B, 1> {
    depth / opacity.clamp_min(DEPTH_OPACITY_FLOOR)
}

/// Mean squared error over all elements: `mean((a - b)^2)`. Shapes must match.
pub fn mse<B: Backend, const D: usize>(prediction: Tensor<B, D>, target: Tensor<B, D>) -> Tensor<B, 1> {
    (prediction - target).powi_scalar(2).mean()
}

/// Mean squared error over the elements where `weights > 0`, weighted: `sum(w (a - b)^2) /
/// max(sum(w), 1e-6)`. `prediction`, `target` and `weights` share one shape (`weights` is 0 or
/// 1 for a mask). Returns 0 (with a live graph) when every weight is 0.
pub fn masked_mse<B: Backend, const D: usize>(
    prediction: Tensor<B, D>,
    target: Tensor<B, D>,
    weights: Tensor<B, D>,
) -> Tensor<B, 1> {
    let denom = weights.clone().sum().clamp_min(1e-6);
    ((prediction - target).powi_scalar(2) * weights).sum() / denom
}

/// The closed-form scale and shift `(w, q)` minimising `sum m (w x + q - y)^2` (MiDaS /
/// MonoSDF `compute_scale_and_shift`), for one image. `x`, `y`, `m` are `[K]`. Returns
/// `(w, q)` as `[1]` tensors; a degenerate system (fewer than two distinct masked `x`) gives
/// `w = 0, q = 0` instead of NaN.
pub fn scale_and_shift<B: Backend>(
    x: Tensor<B, 1>,
    y: Tensor<B, 1>,
    m: Tensor<B, 1>,
) -> (Tensor<B, 1>, Tensor<B, 1>) {
    let a00 = (m.clone() * x.clone() * x.clone()).sum();
    let a01 = (m.clone() * x.clone()).sum();
    let a11 = m.clone().sum();
    let b0 = (m.clone() * x * y.clone()).sum();
    let b1 = (m * y).sum();
    let det = a00.clone() * a11.clone() - a01.clone() * a01.clone();
    let ok = det.clone().abs().greater_elem(1e-9);
    let safe_det = det.mask_fill(ok.clone().bool_not(), 1.0);
    let w = ((a11 * b0.clone() - a01.clone() * b1.clone()) / safe_det.clone())
        .mask_fill(ok.clone().bool_not(), 0.0);
    let q = ((a00 * b1 - a01 * b0) / safe_det).mask_fill(ok.bool_not(), 0.0);
    (w, q)
}

/// Scale-and-shift-invariant MSE (REFERENCE.md section 3): aligns `x` to `y` with the
/// closed-form `(w, q)` of [`scale_and_shift`] and returns `masked_mse(w x + q, y, m)`.
///
/// The alignment itself is computed from detached statistics, so gradient reaches `x` only
/// through the aligned residual (the MiDaS convention); `y` is the prior and carries no gradient.
/// All inputs `[K]`.
pub fn ssi_mse<B: Backend>(x: Tensor<B, 1>, y: Tensor<B, 1>, m: Tensor<B, 1>) -> Tensor<B, 1> {
    let (w, q) = scale_and_shift(x.clone().detach(), y.clone(), m.clone());
    let aligned = x * w + q;
    masked_mse(aligned, y, m)
}

/// Rendered density in the encoder's unit, people per map cell, along each ray:
/// `D_r = Omega_r / V_voxel * sum_i d_i t_i^2 delta_i`, the people in the cone of solid angle
/// `Omega_r` (the ray's map cell, `RayTargets::footprint`) that the ray's samples cross.
///
/// `density` `[K, M]` is the fields' point density in people per voxel (times the training
/// scale, like the encoder's map), `t` and `deltas` `[K, M]` the samples' distances and intervals
/// in metres (`sslcounter_render::RaySamples`), `inside` `[K, M]` 1 for samples inside the box
/// (the lookup repeats the floor layer below it), `footprint` `[K]` in steradians and
/// `voxel_volume` in cubic metres. An image density map counts every head that projects into a
/// cell, seen or hidden, so this is a plain integral along the ray, without the transmittance
/// that weighs the paper's composited `sum_i w_i d_i`: that one is people per voxel at the
/// first surface, a unit no per-view scale converts to people per cell (the cell's footprint
/// grows with depth squared). Returns `[K]`.
pub fn density_per_cell<B: Backend>(
    density: Tensor<B, 2>,
    t: Tensor<B, 2>,
    deltas: Tensor<B, 2>,
    inside: Tensor<B, 2>,
    footprint: Tensor<B, 1>,
    voxel_volume: f64,
) -> Tensor<B, 1> {
    let k = density.dims()[0];
    let path = t.clone() * t * deltas * inside; // [K, M] cubic metres per unit solid angle
    (density * path).sum_dim(1).reshape([k]) * footprint / voxel_volume
}

/// The paper's density consistency `MSE(D_r, D_bar_r)` in one unit: `rendered` `[K]` from
/// [`density_per_cell`], `target` `[K]` the encoder's image density at each ray's cell
/// (detached by the caller), `mask` `[K]` 1 on the rays whose pixel can only show people inside
/// the box (`RayTargets::box_only`: the encoder's map also counts people outside it, whom the
/// volume cannot hold). Returns `[1]`, 0 when no ray is in the mask.
pub fn density_consistency<B: Backend>(
    rendered: Tensor<B, 1>,
    target: Tensor<B, 1>,
    mask: Tensor<B, 1>,
) -> Tensor<B, 1> {
    masked_mse(rendered, target, mask)
}

/// The earlier form of the density consistency, kept for comparison
/// (`DensityConsistency::ScaledComposite`): the composited `sum_i w_i d_i` `[K]` aligned to the
/// target `[K]` by one closed-form least-squares scale per view (detached, no shift), then the
/// masked MSE, averaged over views; `per_view` rays per view in view order, `mask` `[K]`.
pub fn scaled_density_consistency<B: Backend>(
    rendered: Tensor<B, 1>,
    target: Tensor<B, 1>,
    mask: Tensor<B, 1>,
    per_view: usize,
) -> Tensor<B, 1> {
    let zero = rendered.clone().sum() * 0.0;
    mean_over_views(rendered.dims()[0], per_view, zero, |rays| {
        let r = rendered.clone().slice([rays.clone()]);
        let t = target.clone().slice([rays.clone()]);
        let m = mask.clone().slice([rays]);
        let rd = r.clone().detach();
        let scale =
            (rd.clone() * t.clone() * m.clone()).sum() / (rd.clone() * rd * m.clone()).sum().clamp_min(1e-6);
        masked_mse(r * scale.clamp_min(0.0), t, m)
    })
}

/// The mean over views of a per-view term: `term(rays)` for the ray range of each of the
/// `k / per_view` views (rays in view order, `per_view` per view), or `empty` (a `[1]` zero
/// with a live graph) when there is no whole view.
pub(crate) fn mean_over_views<B: Backend>(
    k: usize,
    per_view: usize,
    empty: Tensor<B, 1>,
    mut term: impl FnMut(std::ops::Range<usize>) -> Tensor<B, 1>,
) -> Tensor<B, 1> {
    let views = k / per_view.max(1);
    (0..views)
        .map(|v| term(v * per_view..(v + 1) * per_view))
        .reduce(|a, b| a + b)
        .map_or(empty, |total| total / views as f64)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use burn::backend::{Autodiff, NdArray};
    use burn::tensor::TensorData;

    type B = NdArray<f32>;

    /// A 1-D tensor of `values` (shared with the step's tests).
    pub(crate) fn t(values: &[f32]) -> Tensor<B, 1> {
        Tensor::from_data(TensorData::new(values.to_vec(), [values.len()]), &Default::default())
    }

    /// The first value of `x`.
    pub(crate) fn scalar(x: Tensor<B, 1>) -> f32 {
        x.into_data().convert::<f32>().to_vec::<f32>().unwrap()[0]
    }

    #[test]
    fn ssi_is_zero_for_an_affine_copy() {
        let x = t(&[1.0, 2.0, 3.5, 7.0, 0.25]);
        let y = x.clone() * 3.0 - 2.0;
        let m = t(&[1.0; 5]);
        let (w, q) = scale_and_shift(x.clone(), y.clone(), m.clone());
        assert!((scalar(w) - 3.0).abs() < 1e-4);
        assert!((scalar(q) + 2.0).abs() < 1e-4);
        assert!(scalar(ssi_mse(x, y, m)) < 1e-8);
    }

    #[test]
    fn ssi_ignores_masked_outliers_and_survives_degenerate_input() {
        let x = t(&[1.0, 2.0, 3.0, 100.0]);
        let y = t(&[2.0, 4.0, 6.0, -50.0]);
        let m = t(&[1.0, 1.0, 1.0, 0.0]);
        assert!(scalar(ssi_mse(x, y.clone(), m.clone())) < 1e-6);
        let flat = t(&[5.0, 5.0, 5.0, 5.0]);
        let loss = scalar(ssi_mse(flat, y, m));
        assert!(loss.is_finite());
    }

    #[test]
    fn masked_mse_weights_and_empty_mask() {
        let a = t(&[1.0, 2.0, 3.0]);
        let b = t(&[1.0, 0.0, 0.0]);
        assert!((scalar(masked_mse(a.clone(), b.clone(), t(&[1.0, 1.0, 0.0]))) - 2.0).abs() < 1e-6);
        assert_eq!(scalar(masked_mse(a.clone(), b.clone(), t(&[0.0, 0.0, 0.0]))), 0.0);
        assert!((scalar(mse(a, b)) - 13.0 / 3.0).abs() < 1e-6);
    }

    #[test]
    fn per_view_terms_are_averaged_over_whole_views() {
        let x = t(&[1.0, 1.0, 3.0, 3.0, 9.0]);
        let mean = mean_over_views(5, 2, t(&[0.0]), |rays| x.clone().slice([rays]).mean());
        assert!((scalar(mean) - 2.0).abs() < 1e-6, "the fifth ray is no whole view");
        assert_eq!(scalar(mean_over_views(1, 2, t(&[0.0]), |rays| x.clone().slice([rays]).mean())), 0.0);
    }

    #[test]
    fn expected_depth_undoes_the_opacity_of_each_ray() {
        // Three rays stopping at 2, 5 and 8 m with opacities 0.35, 0.9 and 1: composited depths
        // 0.7, 4.5 and 8; a transparent ray keeps a finite value.
        let z = expected_depth(t(&[0.7, 4.5, 8.0, 0.0]), t(&[0.35, 0.9, 1.0, 0.0]));
        let z: Vec<f32> = z.into_data().convert::<f32>().to_vec().unwrap();
        for (got, want) in z.iter().zip([2.0, 5.0, 8.0, 0.0]) {
            assert!((got - want).abs() < 1e-5, "{z:?}");
        }
    }

    #[test]
    fn ssi_gradient_flows_to_the_rendered_side_only() {
        type A = Autodiff<NdArray<f32>>;
        let device = Default::default();
        let x = Tensor::<A, 1>::from_data(TensorData::new(vec![1.0f32, 2.0, 4.0, 3.0], [4]), &device)
            .require_grad();
        let y = Tensor::<A, 1>::from_data(TensorData::new(vec![1.0f32, 2.5, 3.0, 3.5], [4]), &device);
        let m = Tensor::<A, 1>::ones([4], &device);
        let grads = ssi_mse(x.clone(), y, m).backward();
        let g: Vec<f32> = x.grad(&grads).unwrap().into_data().convert::<f32>().to_vec().unwrap();
        assert!(g.iter().all(|v| v.is_finite()) && g.iter().any(|v| v.abs() > 1e-6));
    }
}
