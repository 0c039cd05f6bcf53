//! Compositing: weights times per-sample fields, summed along each ray.
//!
//! Small single-purpose renderers (depth, colour, density, accumulation) and [`composite`], which
//! runs the NeuS opacity and all of them:
//! `Z_r = sum_i w_i t_i`, `C_r = sum_i w_i c_i`, `D_r = sum_i w_i d_i`, opacity `= sum_i w_i`.
//!
//! Weight `w_i` is the probability that the ray stops between samples `i` and `i + 1`, so every
//! quantity is read at that interval's midpoint, as NeuS does (its code evaluates all fields at
//! section midpoints):
//! - depth: `t_i` is the midpoint `(t_i + t_{i + 1}) / 2` ([`RaySamples::interval_midpoints`]);
//! - colour and density: `c_i` and `d_i` are the means of the interval's two end samples
//!   ([`interval_values`]), the linear interpolation of the field at the midpoint.
//!
//! Reading the interval's start sample instead would shift every quantity by half an interval
//! towards the camera (for a field linear along the ray, by half its change over one interval),
//! and disagree with the depth. With midpoint values, a field linear in `t` renders exactly
//! `a O + b Z` for `f(t) = a + b t` (opacity `O`, depth `Z`), its value at the rendered depth for
//! an opaque ray.

use burn::tensor::{backend::Backend, Tensor};

use crate::error::{check_shape, RenderError, Result};
use crate::neus::{neus_alpha, weights_from_alpha};
use crate::ops::RenderOps;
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

/// Per-interval values from per-sample values along axis 1: `[K, M, ...]` -> `[K, M, ...]`.
/// Entry `i < M - 1` is `(v_i + v_{i + 1}) / 2`, the field linearly interpolated at the midpoint
/// of interval `i` (between samples `i` and `i + 1`, the interval that NeuS weight `w_i` belongs
/// to); entry `M - 1`, whose weight is always 0 ([`crate::neus::neus_alpha`]), keeps `v_{M - 1}`.
/// A single-sample ray keeps its value.
pub fn interval_values<B: Backend, const D: usize>(values: Tensor<B, D>) -> Tensor<B, D> {
    let m = values.dims()[1];
    if m < 2 {
        return values;
    }
    let mids = (values.clone().narrow(1, 0, m - 1) + values.clone().narrow(1, 1, m - 1)) * 0.5; // [K, M-1, ...]
    Tensor::cat(vec![mids, values.narrow(1, m - 1, 1)], 1) // [K, M, ...]
}

/// Accumulated opacity `sum_i w_i`: `weights` `[K, M]` -> `[K]`.
pub fn accumulation<B: Backend>(weights: Tensor<B, 2>) -> Tensor<B, 1> {
    weights.sum_dim(1).squeeze_dim(1)
}

/// NeuS compositing of per-sample fields along the rays of `samples` (`K` rays, `M` samples).
/// Depth, colour and density are read at the interval midpoints (see the module docs).
///
/// - `sdf`: `[K, M]` SDF values at the samples.
/// - `colours`: `[K, M, 3]` colours at the samples.
/// - `densities`: `[K, M]` scene densities at the samples.
/// - `beta`: `[1]` sharpness ([`crate::neus::Sharpness::beta`]).
///
/// Runs the backend's [`RenderOps::neus_composite`]: the fused kernel of `sslcounter-kernels` on
/// the CPU backends (one autodiff node under `Autodiff`), [`composite_reference`] elsewhere.
pub fn composite<B: RenderOps>(
    samples: &RaySamples<B>,
    sdf: Tensor<B, 2>,
    colours: Tensor<B, 3>,
    densities: Tensor<B, 2>,
    beta: Tensor<B, 1>,
) -> Result<Composited<B>> {
    B::neus_composite(samples.t.clone(), sdf, colours, densities, beta)
}

/// Checks the shapes of a compositing call against the sample distances `t` `[K, M]`.
pub(crate) fn check_composite_shapes<B: Backend>(
    t: &Tensor<B, 2>,
    sdf: &Tensor<B, 2>,
    colours: &Tensor<B, 3>,
    densities: &Tensor<B, 2>,
    beta: &Tensor<B, 1>,
) -> Result<()> {
    let [k, m] = t.dims();
    if m == 0 {
        return Err(RenderError::Invalid { name: "samples per ray", detail: "0".to_string() });
    }
    check_shape("sdf", &sdf.dims(), &[Some(k), Some(m)])?;
    check_shape("colours", &colours.dims(), &[Some(k), Some(m), Some(3)])?;
    check_shape("densities", &densities.dims(), &[Some(k), Some(m)])?;
    check_shape("beta", &beta.dims(), &[Some(1)])
}

/// The tensor-level reference of [`composite`], from the sample distances `t` `[K, M]`
/// ([`RaySamples::t`]); the other arguments as there. Every backend can run it, and the f64
/// finite-difference tests check it.
pub fn composite_reference<B: Backend>(
    t: Tensor<B, 2>,
    sdf: Tensor<B, 2>,
    colours: Tensor<B, 3>,
    densities: Tensor<B, 2>,
    beta: Tensor<B, 1>,
) -> Result<Composited<B>> {
    check_composite_shapes(&t, &sdf, &colours, &densities, &beta)?;
    let weights = weights_from_alpha(neus_alpha(sdf, beta)); // [K, M]
    Ok(Composited {
        // `interval_values` of `t` is `RaySamples::interval_midpoints`, bit for bit.
        depth: render_depth(weights.clone(), interval_values(t)),
        colour: render_colour(weights.clone(), interval_values(colours)),
        density: render_density(weights.clone(), interval_values(densities)),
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

    /// Colour and density linear along the ray, `f(t) = a + b t`, render `a O + b Z` exactly:
    /// each interval's weight meets the field at that interval's midpoint, where the depth reads
    /// it too. The start value of each interval would be short by `b dt / 2` (about 8e-3 here).
    #[test]
    fn fields_linear_along_the_ray_render_their_value_at_the_rendered_depth() {
        let (near, far, t0, m) = (0.0, 1.0, 0.437, 32);
        let r = rays::<TestBackend>(3, near, far);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: m, jitter: true }, 21).unwrap();
        let (a, b) = (0.2, 0.5);
        let linear = s.t.clone() * b + a; // [K, M]
        let colours = linear.clone().unsqueeze_dim::<3>(2).expand([3, m, 3]);
        let out = composite(&s, planar(&s, t0), colours, linear.clone() * 2.0, beta(40.0)).unwrap();
        let (opacity, depth) = (to_vec(out.opacity), to_vec(out.depth));
        let (colour, density) = (to_vec(out.colour), to_vec(out.density));
        let start = to_vec(render_density(out.weights.clone(), linear));
        for ray in 0..3 {
            assert!((opacity[ray] - 1.0).abs() < 1e-4, "ray {ray}: opacity {}", opacity[ray]);
            let want = a * opacity[ray] + b * depth[ray];
            for ch in 0..3 {
                assert!(
                    (colour[3 * ray + ch] - want).abs() < 1e-5,
                    "ray {ray}: {} vs {want}",
                    colour[3 * ray]
                );
            }
            assert!(
                (density[ray] - 2.0 * want).abs() < 2e-5,
                "ray {ray}: {} vs {}",
                density[ray],
                2.0 * want
            );
            // The colour is the field's value at the surface up to the depth's own error.
            let at_surface = a + b * t0;
            assert!((colour[3 * ray] - at_surface).abs() <= b * (depth[ray] - t0).abs() + 2e-5);
            // The interval-start reading this replaced is visibly biased towards the camera.
            assert!(want - start[ray] > 1e-3, "ray {ray}: start values give {}", start[ray]);
        }
    }

    /// Rays from a camera through the scene box whose SDF is the fields' initial one, the plane
    /// of the floor (`s = u_z + 1` in normalised box coordinates, `ground_z = -1`), at NeuS's
    /// initial sharpness: with the rays sampled past the floor ([`crate::rays::FLOOR_MARGIN`])
    /// every ray is opaque and renders the distance to the floor. Ending at the floor, the same
    /// rays had opacity below 0.5 and depth about half the distance.
    ///
    /// Depth tolerance, per ray: the weights are the exact masses of the logistic law of the
    /// surface crossing over the intervals (NeuS's discrete opacity on a plane), read at interval
    /// midpoints, so the error is the midpoint rule's, at most `beta_t dt_max^2 / 24` with
    /// `beta_t = beta |ds/dt|` the law's rate per metre and `dt_max` the longest interval
    /// (doubled for the higher-order terms); plus the `1e-5` guard's leak in front of the
    /// surface (at most `1e-5` per interval times the distance from `near`); plus f32 rounding
    /// (`1e-5` of the distance). About 5 mm on 11.7 m here.
    #[test]
    fn rays_through_the_initial_floor_surface_are_opaque_with_unbiased_depth() {
        use crate::neus::SharpnessConfig;
        use crate::trilinear::normalise_points_in_box;
        use nalgebra::{Point3, Vector3};
        use sslcounter_geometry::{Aabb, Camera, Distortion, Intrinsics, Pose};
        let device = Default::default();
        let aabb = Aabb::new(Point3::new(-4.0, -4.0, 0.0), Point3::new(4.0, 4.0, 2.0)).unwrap();
        let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5).unwrap();
        let pose = Pose::look_at(Point3::new(0.0, -10.0, 6.0), Point3::origin(), Vector3::z()).unwrap();
        let cam = Camera::new(k, Distortion::None, pose, 64, 48).unwrap();
        let pixels: Vec<PixelSample> = (0..5)
            .flat_map(|i| (0..5).map(move |j| PixelSample { view: 0, x: 16 + 8 * i, y: 16 + 5 * j }))
            .collect();
        let host = HostRays::from_cameras(std::slice::from_ref(&cam), &aabb, &pixels).unwrap();
        // Keep the rays that meet the floor inside the box.
        let floor: Vec<HostRay> = host
            .rays
            .iter()
            .filter(|r| {
                let t = -r.origin[2] / r.direction[2];
                let (x, y) = (r.origin[0] + t * r.direction[0], r.origin[1] + t * r.direction[1]);
                r.valid && r.direction[2] < 0.0 && x.abs() < 4.0 && y.abs() < 4.0
            })
            .copied()
            .collect();
        assert!(floor.len() >= 15, "{} floor rays", floor.len());
        let batch = HostRays { rays: floor.clone() }.to_batch::<TestBackend>(&device).unwrap();
        let m = 128;
        let s =
            stratified_samples(&batch, &StratifiedConfig { samples_per_ray: m, jitter: true }, 5).unwrap();
        let kr = floor.len();
        let u = normalise_points_in_box(s.points.clone(), &aabb).unwrap(); // [K, M, 3]
        let sdf = u.narrow(2, 2, 1).reshape([kr, m]) + 1.0; // the initial plane, normalised units
        let sharpness = SharpnessConfig::new().init::<TestBackend>(&device);
        let b0 = to_vec(sharpness.beta())[0];
        let zeros = Tensor::zeros([kr, m, 3], &device);
        let out = composite(&s, sdf, zeros, Tensor::zeros([kr, m], &device), sharpness.beta()).unwrap();
        let (opacity, depth, t) = (to_vec(out.opacity), to_vec(out.depth), to_vec(s.t));
        let height = aabb.max.z - aabb.min.z;
        for (i, r) in floor.iter().enumerate() {
            assert!(opacity[i] > 0.95, "ray {i}: opacity {}", opacity[i]);
            let t_floor = -r.origin[2] / r.direction[2];
            let ts = &t[i * m..(i + 1) * m];
            let dt_max = ts.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
            let beta_t = b0 * 2.0 * r.direction[2].abs() / height;
            let tol =
                2.0 * beta_t * dt_max * dt_max / 24.0 + 1e-5 * m as f64 * (t_floor - r.near) + 1e-5 * t_floor;
            let err = (depth[i] - t_floor).abs();
            assert!(err < tol, "ray {i}: depth {} vs floor at {t_floor}: error {err} >= {tol}", depth[i]);
        }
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
