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
//!
//! Besides the paper's terms, [`scene_count_term`] (off unless a config weighs it) penalises the
//! volume's count directly: the MSE over voxels weighs a count error spread over the box as
//! little as its square divided by the number of voxels.

use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

use crate::config::DepthLoss;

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

/// The paper's image-density term of `L_FSL`, `MSE(D_bar, D_hat)`: the encoder's per-view
/// density maps `prediction` against the ground-truth maps `target`, both `[V, 1, H, W]`
/// (scaled people per map cell). Returns `[1]`.
pub fn image_density_term<B: Backend>(prediction: Tensor<B, 4>, target: Tensor<B, 4>) -> Tensor<B, 1> {
    mse(prediction, target)
}

/// The scene-volume density term (the volume network's output supervised voxel by voxel, the
/// paper's 3D ground truth `D_hat` on the scene grid): `MSE` of the predicted scene density
/// `prediction` against `target`, both `[1, 1, Z, Y, X]`. Returns `[1]`.
pub fn volume_density_term<B: Backend>(prediction: Tensor<B, 5>, target: Tensor<B, 5>) -> Tensor<B, 1> {
    mse(prediction, target)
}

/// The paper's point term of `L_FSL`, `sum_r sum_i MSE(d_i, d_bar_i)`: the density field `d_i`
/// at every ray sample `[K, M]` against the ground-truth volume sampled there `[K, M]`, over the
/// samples of valid rays inside the box (`mask` `[K, M]`, 0 or 1). Returns `[1]`.
pub fn point_density_term<B: Backend>(
    density: Tensor<B, 2>,
    target: Tensor<B, 2>,
    mask: Tensor<B, 2>,
) -> Tensor<B, 1> {
    masked_mse(density, target, mask)
}

/// The paper's colour term of `L_SSL`, `sum_r MSE(C_r, C_bar_r)`: each ray's composited colour
/// `colour` `[K, 3]` against its input pixel `pixels` `[K, 3]`, over the valid rays (`mask`
/// `[K, 3]`). Returns `[1]`.
pub fn colour_term<B: Backend>(
    colour: Tensor<B, 2>,
    pixels: Tensor<B, 2>,
    mask: Tensor<B, 2>,
) -> Tensor<B, 1> {
    masked_mse(colour, pixels, mask)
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
///
/// Returns the term `[1]` and the scales `[V]` it used, one per whole view in view order
/// (`max(0, sum r t m / max(sum r^2 m, 1e-6))`, detached; empty without a whole view), which the
/// trainer logs per step.
pub fn scaled_density_consistency<B: Backend>(
    rendered: Tensor<B, 1>,
    target: Tensor<B, 1>,
    mask: Tensor<B, 1>,
    per_view: usize,
) -> (Tensor<B, 1>, Vec<Tensor<B, 1>>) {
    let zero = rendered.clone().sum() * 0.0;
    let mut scales = Vec::new();
    let term = mean_over_views(rendered.dims()[0], per_view, zero, |rays| {
        let r = rendered.clone().slice([rays.clone()]);
        let t = target.clone().slice([rays.clone()]);
        let m = mask.clone().slice([rays]);
        let rd = r.clone().detach();
        let scale = ((rd.clone() * t.clone() * m.clone()).sum()
            / (rd.clone() * rd * m.clone()).sum().clamp_min(1e-6))
        .clamp_min(0.0);
        scales.push(scale.clone());
        masked_mse(r * scale, t, m)
    });
    (term, scales)
}

/// The paper's depth term `MSE(Z_r, Z_bar_r)`, per view (a relative prior's unknown scale and
/// shift differ between images) and averaged over the views, in the form `kind` chooses.
///
/// `depth` `[K]` is each ray's expected depth given that it stops ([`expected_depth`]: the
/// composited depth divided by the opacity), so that neither the disparity `1 / Z` nor the
/// depth carries a per-ray opacity factor; `prior` and `prior_mask` are `[K]`, `per_view` rays
/// per view in view order. Returns `[1]`.
pub fn depth_term<B: Backend>(
    kind: DepthLoss,
    depth: Tensor<B, 1>,
    prior: Tensor<B, 1>,
    prior_mask: Tensor<B, 1>,
    per_view: usize,
) -> Tensor<B, 1> {
    let zero = depth.clone().sum() * 0.0;
    mean_over_views(depth.dims()[0], per_view, zero, |rays| {
        let d = depth.clone().slice([rays.clone()]);
        let y = prior.clone().slice([rays.clone()]);
        let m = prior_mask.clone().slice([rays]);
        match kind {
            DepthLoss::SsiDisparity => {
                // A division, not `recip`: burn-ndarray's SIMD `recip` is the CPU's approximate
                // reciprocal (relative error up to about 3e-5; see `stable_sigmoid`).
                let d = d.clamp_min(1e-3);
                ssi_mse(d.ones_like() / d, y, m)
            }
            DepthLoss::SsiDepth => ssi_mse(d, y, m),
            DepthLoss::MetricMse => masked_mse(d, y, m),
        }
    })
}

/// The scene-count term (not one of the paper's): `(sum max(v, 0) / scale - n)^2`, the squared
/// error in people of the count that evaluation reads from the predicted scene density `volume`
/// (any shape, people per voxel times `scale`, the training's density scale), against the
/// frame's true scene count `n`. Negative voxels are clamped as evaluation clamps them, so they
/// get no gradient from this term. Returns `[1]`.
pub fn scene_count_term<B: Backend, const D: usize>(
    volume: Tensor<B, D>,
    count: f64,
    scale: f64,
) -> Tensor<B, 1> {
    (volume.clamp_min(0.0).sum() / scale - count).powi_scalar(2)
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

    /// Two views of two rays each: the first renders twice its target (scale 0.5, term 0), the
    /// second the negative of its target (the least-squares scale -1 is clamped to 0, so the
    /// term is the target's mean square, 2.5); the term is the mean over the views.
    #[test]
    fn scaled_density_consistency_returns_its_per_view_scales() {
        let rendered = t(&[2.0, 4.0, -1.0, -2.0]);
        let target = t(&[1.0, 2.0, 1.0, 2.0]);
        let (term, scales) = scaled_density_consistency(rendered, target, t(&[1.0; 4]), 2);
        let scales: Vec<f32> = scales.into_iter().map(scalar).collect();
        assert_eq!(scales, vec![0.5, 0.0]);
        assert!((scalar(term) - 1.25).abs() < 1e-6);
        // No whole view: no scales, a zero term.
        let (term, scales) = scaled_density_consistency(t(&[1.0]), t(&[1.0]), t(&[1.0]), 2);
        assert!(scales.is_empty() && scalar(term) == 0.0);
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

    /// One view whose rays stop at known depths with different opacities, against an exact
    /// affine disparity prior: the disparity term vanishes once the depth is normalised by the
    /// opacity, and does not when `1 / Z` is taken of the composited depth itself.
    #[test]
    fn the_disparity_term_sees_the_depth_not_the_opacity() {
        let surface = [2.0f32, 3.0, 4.0, 6.0, 9.0];
        let opacity = [0.35f32, 0.9, 0.5, 1.0, 0.7];
        let composited: Vec<f32> = surface.iter().zip(&opacity).map(|(z, o)| z * o).collect();
        let prior: Vec<f32> = surface.iter().map(|z| 3.0 / z + 0.2).collect();
        let mask = t(&[1.0; 5]);
        let normalised = expected_depth(t(&composited), t(&opacity));
        for kind in [DepthLoss::SsiDisparity, DepthLoss::SsiDepth] {
            let y = match kind {
                DepthLoss::SsiDisparity => t(&prior),
                _ => t(&surface) * 0.5 + 1.0,
            };
            let fixed = scalar(depth_term(kind, normalised.clone(), y.clone(), mask.clone(), 5));
            assert!(fixed < 1e-8, "{kind:?}: {fixed}");
            let raw = scalar(depth_term(kind, t(&composited), y, mask.clone(), 5));
            assert!(raw > 1e-3, "{kind:?}: the composited depth alone gives {raw}");
        }
    }

    /// Two people (scale 100: 200 in the volume's unit) spread over voxels, one voxel negative:
    /// the term is the squared count error in people, with the negative voxel clamped as
    /// evaluation clamps it, and its gradient is `2 e / scale` on every positive voxel.
    #[test]
    fn the_scene_count_term_is_the_squared_count_error_in_people() {
        let exact = t(&[120.0, 50.0, 30.0, -10.0]);
        assert!(scalar(scene_count_term(exact.clone(), 2.0, 100.0)).abs() < 1e-9);
        assert!((scalar(scene_count_term(exact, 5.0, 100.0)) - 9.0).abs() < 1e-4);
        type A = Autodiff<NdArray<f32>>;
        let v = Tensor::<A, 1>::from_data(
            TensorData::new(vec![150.0f32, 100.0, 0.5, -3.0], [4]),
            &Default::default(),
        )
        .require_grad();
        let grads = scene_count_term(v.clone(), 2.0, 100.0).backward();
        let g: Vec<f32> = v.grad(&grads).unwrap().into_data().convert::<f32>().to_vec().unwrap();
        // Count 2.505, error 0.505: gradient 2 * 0.505 / 100 where positive, 0 where clamped.
        for (got, want) in g.iter().zip([0.0101f32, 0.0101, 0.0101, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{g:?}");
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
