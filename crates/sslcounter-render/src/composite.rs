//! Compositing: weights times per-sample fields, summed along each ray.
//!
//! Small single-purpose renderers (depth, colour, density, accumulation) and [`composite`], which
//! runs the NeuS opacity and all of them:
//! `Z_r = sum_i w_i t_i`, `C_r = sum_i w_i c_i`, `D_r = sum_i w_i d_i`, opacity `= sum_i w_i`.
//!
//! For depth, `t_i` is the midpoint of interval `i` ([`RaySamples::interval_midpoints`]):
//! weight `w_i` is the probability that the ray stops between samples `i` and `i + 1`, so its
//! midpoint is the unbiased depth of that interval (the sample `t_i` itself would bias depth
//! short by half an interval). Colour and density use the sample values `c_i` and `d_i` as in
//! the paper.

use burn::tensor::{backend::Backend, Tensor};

use crate::error::{check_shape, Result};
use crate::neus::{neus_alpha, weights_from_alpha};
use crate::sampling::RaySamples;

/// Per-ray outputs of compositing.
#[derive(Debug, Clone)]
pub struct Composited<B: Backend> {
    /// Rendered depth `Z_r`, `[K]` (distance along the ray).
    pub depth: Tensor<B, 1>,
    /// Rendered colour `C_r`, `[K, 3]`.
    pub colour: Tensor<B, 2>,
    /// Rendered image-level density `D_r`, `[K]`.
    pub density: Tensor<B, 1>,
    /// Accumulated opacity `sum_i w_i`, `[K]`.
    pub opacity: Tensor<B, 1>,
    /// Compositing weights `[K, M]`.
    pub weights: Tensor<B, 2>,
}

impl<B: Backend> Composited<B> {
    /// Zeroes every output of the rays whose `valid_weights` (`[K]`, 1 or 0) is 0.
    pub fn masked(self, valid_weights: Tensor<B, 1>) -> Self {
        let per_ray = valid_weights.clone().unsqueeze_dim::<2>(1); // [K, 1]
        Self {
            depth: self.depth * valid_weights.clone(),
            colour: self.colour * per_ray.clone(),
            density: self.density * valid_weights.clone(),
            opacity: self.opacity * valid_weights,
            weights: self.weights * per_ray,
        }
    }
}

/// Expected depth `sum_i w_i t_i`: `weights` `[K, M]`, `t` `[K, M]` -> `[K]`.
pub fn render_depth<B: Backend>(weights: Tensor<B, 2>, t: Tensor<B, 2>) -> Tensor<B, 1> {
    (weights * t).sum_dim(1).squeeze_dim(1)
}

/// Composited features `sum_i w_i f_i`: `weights` `[K, M]`, `features` `[K, M, C]` -> `[K, C]`
/// (colour with `C = 3`).
pub fn render_features<B: Backend>(weights: Tensor<B, 2>, features: Tensor<B, 3>) -> Tensor<B, 2> {
    (weights.unsqueeze_dim::<3>(2) * features).sum_dim(1).squeeze_dim(1)
}

/// Composited colour: [`render_features`] for `colours` `[K, M, 3]` -> `[K, 3]`.
pub fn render_colour<B: Backend>(weights: Tensor<B, 2>, colours: Tensor<B, 3>) -> Tensor<B, 2> {
    render_features(weights, colours)
}

/// Composited image-level density `sum_i w_i d_i`: `weights` `[K, M]`, `densities` `[K, M]`
/// -> `[K]`.
pub fn render_density<B: Backend>(weights: Tensor<B, 2>, densities: Tensor<B, 2>) -> Tensor<B, 1> {
    (weights * densities).sum_dim(1).squeeze_dim(1)
}

/// Accumulated opacity `sum_i w_i`: `weights` `[K, M]` -> `[K]`.
pub fn accumulation<B: Backend>(weights: Tensor<B, 2>) -> Tensor<B, 1> {
    weights.sum_dim(1).squeeze_dim(1)
}

/// NeuS compositing of per-sample fields along the rays of `samples` (`K` rays, `M` samples).
///
/// - `sdf`: `[K, M]` SDF values.
/// - `colours`: `[K, M, 3]` colours.
/// - `densities`: `[K, M]` scene densities.
/// - `beta`: `[1]` sharpness ([`crate::neus::Sharpness::beta`]).
pub fn composite<B: Backend>(
    samples: &RaySamples<B>,
    sdf: Tensor<B, 2>,
    colours: Tensor<B, 3>,
    densities: Tensor<B, 2>,
    beta: Tensor<B, 1>,
) -> Result<Composited<B>> {
    let (k, m) = (samples.num_rays(), samples.num_samples());
    check_shape("sdf", &sdf.dims(), &[Some(k), Some(m)])?;
    check_shape("colours", &colours.dims(), &[Some(k), Some(m), Some(3)])?;
    check_shape("densities", &densities.dims(), &[Some(k), Some(m)])?;
    check_shape("beta", &beta.dims(), &[Some(1)])?;
    let weights = weights_from_alpha(neus_alpha(sdf, beta)); // [K, M]
    Ok(Composited {
        depth: render_depth(weights.clone(), samples.interval_midpoints()),
        colour: render_colour(weights.clone(), colours),
        density: render_density(weights.clone(), densities),
        opacity: accumulation(weights.clone()),
        weights,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::pixels::PixelSample;
    use crate::rays::{HostRay, HostRays, RayBatch};
    use crate::sampling::{stratified_samples, StratifiedConfig};
    use burn::tensor::{backend::Backend, Distribution, TensorData};

    type TestBackend = burn::backend::NdArray;
    type F32Grad = burn::backend::Autodiff<burn::backend::NdArray>;

    fn to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f64> {
        t.into_data().convert::<f64>().to_vec().unwrap()
    }

    /// `k` rays along +x from the origin, hitting the box over `[near, far]`.
    fn rays<B: Backend>(k: usize, near: f64, far: f64) -> RayBatch<B> {
        let pixel = PixelSample { view: 0, x: 0, y: 0 };
        let v = (0..k)
            .map(|_| HostRay::new(pixel, [0.0; 3], [1.0, 0.0, 0.0], Some((near, far))).unwrap())
            .collect();
        HostRays { rays: v }.to_batch(&Default::default()).unwrap()
    }

    fn beta<B: Backend>(b: f64) -> Tensor<B, 1> {
        Tensor::from_floats([b as f32], &Default::default())
    }

    /// A plane crossing every ray at `t0`: `s = t0 - t` (positive in front of it).
    fn planar<B: Backend>(samples: &RaySamples<B>, t0: f64) -> Tensor<B, 2> {
        samples.t.clone().neg() + t0
    }

    #[test]
    fn planar_sdf_renders_its_depth_ever_closer_as_beta_grows() {
        let (near, far, t0, m) = (0.0, 1.0, 0.3137, 256);
        let dt = (far - near) / m as f64;
        let r = rays::<TestBackend>(3, near, far);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: m, jitter: true }, 4).unwrap();
        let zeros = Tensor::zeros([3, m, 3], &Default::default());
        let dens = Tensor::zeros([3, m], &Default::default());
        // Error budget: the logistic weight beyond the nearer box face (exp(-beta d), d = 0.3137),
        // the opacity that NeuS's 1e-5 guard leaks in front of the plane (1e-5 per interval,
        // about 1e-5 t0^2 / (2 dt) of depth), and f32 rounding.
        let tol = |b: f64| 2.0 * (-b * (t0 - near)).exp() + 1e-5 * t0 * t0 / dt + 5e-5;
        let mut errors = Vec::new();
        for b in [10.0, 20.0, 40.0, 100.0, 250.0] {
            let out = composite(&s, planar(&s, t0), zeros.clone(), dens.clone(), beta(b)).unwrap();
            let err = to_vec(out.depth).iter().map(|d| (d - t0).abs()).fold(0.0, f64::max);
            assert!(err < tol(b), "beta {b}: depth error {err} >= {}", tol(b));
            let opacity = to_vec(out.opacity);
            let open = 2.0 * (-b * (far - t0)).exp() + 1e-3;
            assert!(opacity.iter().all(|o| (o - 1.0).abs() < open), "beta {b}: {opacity:?}");
            errors.push(err);
        }
        assert!(errors[4] < errors[0] / 10.0, "{errors:?}");
        assert!(errors[4] < 5e-4, "{errors:?}");
    }

    #[test]
    fn constant_colour_renders_colour_times_opacity() {
        let device = Default::default();
        let r = rays::<TestBackend>(4, 0.5, 3.0);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 24, jitter: true }, 9).unwrap();
        let [k, m] = s.t.dims();
        // Different SDFs per ray: some reach the surface, some do not.
        let sdf = Tensor::<TestBackend, 2>::random([k, m], Distribution::Uniform(-0.5, 0.5), &device);
        let sdf = sdf.cumsum(1).neg();
        let c = [0.2f32, 0.7, 0.4];
        let colours = Tensor::<TestBackend, 1>::from_floats(c, &device).reshape([1, 1, 3]).expand([k, m, 3]);
        let dens = Tensor::<TestBackend, 2>::full([k, m], 2.5, &device);
        let out = composite(&s, sdf, colours, dens, beta(15.0)).unwrap();
        let opacity = to_vec(out.opacity);
        let colour = to_vec(out.colour);
        let density = to_vec(out.density);
        for ray in 0..k {
            for ch in 0..3 {
                assert!((colour[3 * ray + ch] - f64::from(c[ch]) * opacity[ray]).abs() < 1e-5);
            }
            assert!((density[ray] - 2.5 * opacity[ray]).abs() < 1e-5);
        }
    }

    #[test]
    fn weights_are_in_unit_interval_and_sum_to_at_most_one() {
        let device = Default::default();
        for seed in 0..4u64 {
            TestBackend::seed(&device, seed);
            let r = rays::<TestBackend>(8, 0.0, 4.0);
            let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 32, jitter: true }, seed)
                .unwrap();
            let sdf = Tensor::<TestBackend, 2>::random([8, 32], Distribution::Normal(0.0, 1.0), &device);
            let zeros = Tensor::zeros([8, 32, 3], &device);
            let dens = Tensor::zeros([8, 32], &device);
            for b in [0.1, 20.0, 1e4] {
                let out = composite(&s, sdf.clone(), zeros.clone(), dens.clone(), beta(b)).unwrap();
                let w = to_vec(out.weights.clone());
                assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
                for ray in w.chunks(32) {
                    assert!(ray.iter().sum::<f64>() <= 1.0 + 1e-6);
                    assert_eq!(ray[31], 0.0);
                }
            }
        }
    }

    #[test]
    fn extreme_inputs_stay_finite() {
        let device = Default::default();
        let r = rays::<F32Grad>(4, 0.0, 1.0);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 6, jitter: true }, 1).unwrap();
        let cases: [Vec<f64>; 4] = [
            vec![1e6; 24],
            vec![-1e6; 24],
            // Sign flips between huge values: alpha = 1 at the first crossing.
            (0..24).map(|i| if i % 6 < 3 { 1e6 } else { -1e6 }).collect(),
            (0..24).map(|i| if i % 2 == 0 { 1e6 } else { -1e6 }).collect(),
        ];
        let masked = rays::<F32Grad>(4, 0.0, 0.0);
        let zero_len =
            stratified_samples(&masked, &StratifiedConfig { samples_per_ray: 6, jitter: true }, 1).unwrap();
        for samples in [&s, &zero_len] {
            for sdf in &cases {
                for v in [-5.0, -1.0, 0.3, 1.0, 5.0] {
                    let sdf = Tensor::<F32Grad, 2>::from_data(TensorData::new(sdf.clone(), [4, 6]), &device)
                        .require_grad();
                    let v = Tensor::<F32Grad, 1>::from_data(TensorData::new(vec![v], [1]), &device)
                        .require_grad();
                    let b = (v.clone() * 10.0).exp().clamp(1e-6, 1e6);
                    let colours = Tensor::ones([4, 6, 3], &device);
                    let dens = Tensor::ones([4, 6], &device);
                    let out = composite(samples, sdf.clone(), colours, dens, b).unwrap();
                    let loss = out.depth.clone().sum()
                        + out.colour.clone().sum()
                        + out.density.clone().sum()
                        + out.opacity.clone().sum();
                    let grads = loss.backward();
                    for vals in
                        [to_vec(out.depth), to_vec(out.colour), to_vec(out.density), to_vec(out.weights)]
                    {
                        assert!(vals.iter().all(|x| x.is_finite()));
                    }
                    assert!(to_vec(sdf.grad(&grads).unwrap()).iter().all(|x| x.is_finite()));
                    assert!(v.grad(&grads).unwrap().into_scalar().is_finite());
                }
            }
        }
        // A direct alpha = 1 everywhere: weights (1, 1e-7, ...), finite.
        let alpha = Tensor::<TestBackend, 2>::ones([2, 5], &device);
        let w = to_vec(weights_from_alpha(alpha));
        assert!(w.iter().all(|x| x.is_finite()) && (w[0] - 1.0).abs() < 1e-6 && w[1] < 1e-6);
    }

    #[test]
    fn masking_zeroes_invalid_rays() {
        let device = Default::default();
        let pixel = PixelSample { view: 0, x: 0, y: 0 };
        let host = HostRays {
            rays: vec![
                HostRay::new(pixel, [0.0; 3], [1.0, 0.0, 0.0], Some((0.0, 2.0))).unwrap(),
                HostRay::new(pixel, [0.0; 3], [1.0, 0.0, 0.0], None).unwrap(),
            ],
        };
        let r = host.to_batch::<TestBackend>(&device).unwrap();
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 8, jitter: false }, 0).unwrap();
        let sdf = planar(&s, 1.0);
        let out =
            composite(&s, sdf, Tensor::ones([2, 8, 3], &device), Tensor::ones([2, 8], &device), beta(30.0))
                .unwrap()
                .masked(r.valid_weights());
        let opacity = to_vec(out.opacity);
        assert!(opacity[0] > 0.9 && opacity[1] == 0.0);
        assert_eq!(to_vec(out.colour)[3..], [0.0; 3]);
    }

    #[test]
    fn small_renderers_on_uniform_weights() {
        let device = Default::default();
        let w = Tensor::<TestBackend, 2>::full([2, 4], 0.25, &device);
        let t = Tensor::<TestBackend, 2>::from_data([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 4.0, 4.0]], &device);
        assert_eq!(to_vec(render_depth(w.clone(), t)), vec![2.5, 2.0]);
        assert_eq!(to_vec(accumulation(w.clone())), vec![1.0, 1.0]);
        let f = Tensor::<TestBackend, 3>::ones([2, 4, 5], &device) * 3.0;
        assert_eq!(to_vec(render_features(w, f)), vec![3.0; 10]);
    }

    #[test]
    fn shape_mismatch_is_an_error() {
        let device = Default::default();
        let r = rays::<TestBackend>(2, 0.0, 1.0);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 4, jitter: false }, 0).unwrap();
        let res = composite(
            &s,
            Tensor::zeros([2, 3], &device),
            Tensor::zeros([2, 4, 3], &device),
            Tensor::zeros([2, 4], &device),
            beta(1.0),
        );
        assert!(res.is_err());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]

        /// Any finite SDF and sharpness give weights in [0, 1] summing to at most 1.
        #[test]
        fn weights_stay_a_sub_probability(
            sdf in proptest::collection::vec(-50.0f32..50.0, 12),
            log_beta in -6.0f64..6.0,
        ) {
            let device = Default::default();
            let r = rays::<TestBackend>(2, 0.0, 1.0);
            let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 6, jitter: false }, 0).unwrap();
            let sdf = Tensor::<TestBackend, 2>::from_data(TensorData::new(sdf, [2, 6]), &device);
            let out = composite(&s, sdf, Tensor::ones([2, 6, 3], &device), Tensor::ones([2, 6], &device), beta(10f64.powf(log_beta))).unwrap();
            let w = to_vec(out.weights);
            proptest::prop_assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
            for ray in w.chunks(6) {
                proptest::prop_assert!(ray.iter().sum::<f64>() <= 1.0 + 1e-6);
            }
            let depth = to_vec(out.depth);
            proptest::prop_assert!(depth.iter().all(|d| d.is_finite() && *d >= 0.0 && *d <= 1.0 + 1e-6));
        }
    }
}
