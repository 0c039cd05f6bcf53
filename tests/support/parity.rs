//! Backend parity: the same forward and backward passes on any backend, so that two backends
//! can be compared number for number.
//!
//! [`ParityCase::new`] fixes everything a pass depends on, on the host: a tiny synthetic frame,
//! the weights of a tiny SSLCounter (initialised once, on the reference backend, and carried to
//! every other backend as bytes), and the inputs of the component passes. [`run_passes`] then
//! runs, on backend `B`:
//!
//! - `encoder`: the shared 2D encoder on the frame's images; outputs the density maps and the
//!   coarsest pyramid level, and the gradient of a fixed weighted sum of both with respect to
//!   the images;
//! - `lifting`: projection of the voxel centres into every view, bilinear sampling of fixed
//!   pyramid features, masked mean and variance over the views; output and feature gradients;
//! - `trilinear`: both trilinear lookups of a fixed volume at fixed points; output, volume and
//!   point gradients;
//! - `composite`: NeuS compositing of fixed SDF, colour and density samples; depth, colour,
//!   density, opacity, and the gradients with respect to every input and `beta`; once through
//!   the backend's `composite` (the fused kernel on ndarray and flex) and once through
//!   `composite_reference` (`composite_reference.*`);
//! - `step`: one training step on the frame (supervised and SSL terms, backward, gradient
//!   clipping, AdamW); every loss term before the step and after it.
//!
//! [`compare`] measures each named output of one run against a reference run. The tolerance is
//! relative to the reference's largest magnitude (`max |a - b| / max |a|`), because gradients of
//! different passes live on very different scales.

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
use burn::record::{BinBytesRecorder, FullPrecisionSettings, Recorder};
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};
use sslcounter_data::{generate, Dataset, Frame, Labels, Preset, Size, Split, SynthConfig};
use sslcounter_geometry::VoxelGrid;
use sslcounter_model::encoder::pyramid_sizes;
use sslcounter_model::LiftingPlan;
use sslcounter_render::composite::composite_reference;
use sslcounter_render::{composite, trilinear, RaySamples, RenderAutodiff, RenderOps, TrilinearMethod};

use sslcounter_train::batch::frame_inputs;
use sslcounter_train::step::{frame_losses, StepKind};
use sslcounter_train::trainer::{frame_grid, init_system, model_config};
use sslcounter_train::{System, TrainConfig, TrainError};

/// Rays of the compositing pass.
const RAYS: usize = 24;
/// Samples per ray of the compositing pass.
const SAMPLES: usize = 16;
/// Points of the trilinear pass.
const POINTS: usize = 64;
/// Volume of the trilinear pass, `[C, Z, Y, X]`.
const VOLUME: [usize; 4] = [4, 3, 6, 7];

/// One named output of a pass, flattened to host numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct PassOutput {
    /// `pass.quantity`, e.g. `encoder.grad_images`.
    pub name: String,
    /// The values, row-major.
    pub values: Vec<f32>,
}

/// Everything the passes depend on, fixed on the host so that every backend sees the same
/// numbers.
#[derive(Debug, Clone)]
pub struct ParityCase {
    dataset: Dataset,
    config: TrainConfig,
    /// The tiny system's weights, as written by burn's byte recorder (full precision).
    weights: Vec<u8>,
}

impl ParityCase {
    /// Generates the tiny frame and initialises the tiny model on `B` (the reference backend,
    /// ndarray in the tests), keeping its weights as bytes.
    pub fn new<B: Backend>(device: &B::Device) -> Result<Self, TrainError> {
        let dataset = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 5))?;
        let config = TrainConfig { rays_per_view: 24, samples_per_ray: 12, ..TrainConfig::tiny() };
        let network = model_config(&config, &dataset)?;
        let system = init_system::<B>(&network, 11, device)?;
        let weights = BinBytesRecorder::<FullPrecisionSettings>::default()
            .record(system.into_record(), ())
            .map_err(|e| TrainError::model(format!("recording the parity weights: {e}")))?;
        Ok(Self { dataset, config, weights })
    }

    /// The tiny system on `B` with the case's weights.
    pub fn system<B: RenderOps>(&self, device: &B::Device) -> Result<System<B>, TrainError> {
        let network = model_config(&self.config, &self.dataset)?;
        let system = System::<B>::new(&network, device)?;
        let record = BinBytesRecorder::<FullPrecisionSettings>::default()
            .load(self.weights.clone(), device)
            .map_err(|e| TrainError::model(format!("loading the parity weights: {e}")))?;
        Ok(system.load_record(record))
    }

    fn frame(&self) -> Result<(&Frame, &Labels), TrainError> {
        let sample = self
            .dataset
            .split(Split::Train)
            .next()
            .ok_or_else(|| TrainError::config("dataset", "the parity dataset has no training frame"))?;
        Ok((sample.frame(), sample.labels()))
    }

    fn grid(&self) -> Result<VoxelGrid, TrainError> {
        let (frame, _) = self.frame()?;
        frame_grid(&self.dataset, frame)
    }
}

/// A deterministic pattern of `n` numbers in `[-1, 1]` (an integer hash, identical everywhere).
fn pattern(n: usize, salt: u64) -> Vec<f32> {
    (0..n as u64)
        .map(|i| {
            let mut x =
                (i.wrapping_add(1)).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ salt.wrapping_mul(0xbf58_476d);
            x ^= x >> 31;
            x = x.wrapping_mul(0x94d0_49bb_1331_11eb);
            x ^= x >> 29;
            ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn tensor<B: Backend, const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &B::Device,
) -> Tensor<B, D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

fn host<B: Backend, const D: usize>(name: &str, t: Tensor<B, D>) -> Result<PassOutput, TrainError> {
    let values = t
        .into_data()
        .convert::<f32>()
        .to_vec::<f32>()
        .map_err(|e| TrainError::model(format!("reading {name}: {e:?}")))?;
    Ok(PassOutput { name: name.to_string(), values })
}

/// A fixed weighted sum of `t`: the scalar every component pass differentiates.
fn weighted_sum<B: Backend, const D: usize>(t: Tensor<B, D>, salt: u64) -> Tensor<B, 1> {
    let shape = t.shape();
    let weights =
        Tensor::<B, D>::from_data(TensorData::new(pattern(shape.num_elements(), salt), shape), &t.device());
    (t * weights).sum()
}

fn missing_grad(name: &str) -> TrainError {
    TrainError::model(format!("{name} received no gradient"))
}

/// Runs every pass on `B` and returns their outputs in a fixed order.
pub fn run_passes<B: RenderAutodiff>(
    case: &ParityCase,
    device: &B::Device,
) -> Result<Vec<PassOutput>, TrainError> {
    let mut out = Vec::new();
    out.extend(encoder_pass::<B>(case, device)?);
    out.extend(lifting_pass::<B>(case, device)?);
    out.extend(trilinear_pass::<B>(device)?);
    out.extend(composite_pass::<B>(device)?);
    out.extend(step_pass::<B>(case, device)?);
    Ok(out)
}

fn encoder_pass<B: RenderAutodiff>(
    case: &ParityCase,
    device: &B::Device,
) -> Result<Vec<PassOutput>, TrainError> {
    let system = case.system::<B>(device)?;
    let (frame, _) = case.frame()?;
    let images = frame_inputs::<B>(frame, device)?.images.require_grad();
    let encoded = system.network.encoder.forward(images.clone()).map_err(TrainError::model)?;
    let [_, _, coarse] = encoded.pyramid;
    let loss = weighted_sum(encoded.density.clone(), 1) + weighted_sum(coarse.clone(), 2);
    let grads = loss.backward();
    let grad = images.grad(&grads).ok_or_else(|| missing_grad("encoder images"))?;
    Ok(vec![
        host("encoder.density", encoded.density)?,
        host("encoder.pyramid_coarse", coarse)?,
        host("encoder.grad_images", grad)?,
    ])
}

fn lifting_pass<B: RenderAutodiff>(
    case: &ParityCase,
    device: &B::Device,
) -> Result<Vec<PassOutput>, TrainError> {
    let system = case.system::<B>(device)?;
    let (frame, _) = case.frame()?;
    let inputs = frame_inputs::<B>(frame, device)?;
    let [v, _, h, w] = inputs.images.dims();
    let grid = case.grid()?;
    let plan = LiftingPlan::<B>::new(&inputs.cameras, &grid, [h, w], device).map_err(TrainError::model)?;
    let f = system.network.lifting.empty.val().dims()[1] / 2;
    let levels: Vec<Tensor<B, 4>> = pyramid_sizes([h, w])
        .iter()
        .enumerate()
        .map(|(l, &[lh, lw])| {
            tensor::<B, 4>(pattern(v * f * lh * lw, 10 + l as u64), [v, f, lh, lw], device).require_grad()
        })
        .collect();
    let pyramid: [Tensor<B, 4>; 3] = [levels[0].clone(), levels[1].clone(), levels[2].clone()];
    let fused = system.network.lifting.forward(&pyramid, &plan).map_err(TrainError::model)?;
    let grads = weighted_sum(fused.clone(), 3).backward();
    let mut out = vec![host("lifting.fused", fused)?];
    for (l, level) in levels.iter().enumerate() {
        let g = level.grad(&grads).ok_or_else(|| missing_grad("lifting features"))?;
        out.push(host(&format!("lifting.grad_level{l}"), g)?);
    }
    Ok(out)
}

fn trilinear_pass<B: RenderAutodiff>(device: &B::Device) -> Result<Vec<PassOutput>, TrainError> {
    let [c, z, y, x] = VOLUME;
    let mut out = Vec::new();
    let methods = [
        ("fused", TrilinearMethod::Fused),
        ("gather", TrilinearMethod::Gather),
        ("slices", TrilinearMethod::GridSampleSlices),
    ];
    for (name, method) in methods {
        let volume = tensor::<B, 5>(pattern(c * z * y * x, 20), [1, c, z, y, x], device).require_grad();
        // Inside the box, away from its faces, where the lookup is differentiable in the points.
        let points =
            tensor::<B, 3>(pattern(POINTS * 3, 21).iter().map(|p| p * 0.9).collect(), [1, POINTS, 3], device)
                .require_grad();
        let values = trilinear(volume.clone(), points.clone(), method).map_err(TrainError::render)?;
        let grads = weighted_sum(values.clone(), 22).backward();
        let gv = volume.grad(&grads).ok_or_else(|| missing_grad("trilinear volume"))?;
        let gp = points.grad(&grads).ok_or_else(|| missing_grad("trilinear points"))?;
        out.push(host(&format!("trilinear_{name}.values"), values)?);
        out.push(host(&format!("trilinear_{name}.grad_volume"), gv)?);
        out.push(host(&format!("trilinear_{name}.grad_points"), gp)?);
    }
    Ok(out)
}

fn composite_pass<B: RenderAutodiff>(device: &B::Device) -> Result<Vec<PassOutput>, TrainError> {
    let (k, m) = (RAYS, SAMPLES);
    // Evenly spaced samples in [1, 3] with a per-ray jitter; the SDF crosses zero mid-ray.
    let jitter = pattern(k, 30);
    let mut t = Vec::with_capacity(k * m);
    for j in &jitter {
        for s in 0..m {
            t.push(1.0 + (s as f32 + 0.5 + 0.3 * j) * 2.0 / m as f32);
        }
    }
    let sdf_values: Vec<f32> = t.iter().zip(pattern(k * m, 31)).map(|(ti, p)| 2.0 - ti + 0.05 * p).collect();
    let t = tensor::<B, 2>(t, [k, m], device);
    let deltas = Tensor::cat(
        vec![
            t.clone().narrow(1, 1, m - 1) - t.clone().narrow(1, 0, m - 1),
            Tensor::<B, 2>::ones([k, 1], device).mul_scalar(3.0) - t.clone().narrow(1, m - 1, 1),
        ],
        1,
    );
    let samples = RaySamples {
        t: t.clone(),
        points: tensor::<B, 3>(pattern(k * m * 3, 32), [k, m, 3], device),
        deltas,
        directions: tensor::<B, 2>(pattern(k * 3, 33), [k, 3], device),
    };
    let mut out = Vec::new();
    // The backend's compositing (the fused kernel on ndarray and flex) and the tensor reference,
    // so that the reference is compared across backends too.
    for (pass, reference) in [("composite", false), ("composite_reference", true)] {
        let sdf = tensor::<B, 2>(sdf_values.clone(), [k, m], device).require_grad();
        let colours =
            tensor::<B, 3>(pattern(k * m * 3, 34).iter().map(|p| 0.5 + 0.5 * p).collect(), [k, m, 3], device)
                .require_grad();
        let densities = tensor::<B, 2>(pattern(k * m, 35).iter().map(|p| p.abs()).collect(), [k, m], device)
            .require_grad();
        let beta = tensor::<B, 1>(vec![20.0], [1], device).require_grad();
        let c = if reference {
            composite_reference(
                samples.t.clone(),
                sdf.clone(),
                colours.clone(),
                densities.clone(),
                beta.clone(),
            )
        } else {
            composite(&samples, sdf.clone(), colours.clone(), densities.clone(), beta.clone())
        }
        .map_err(TrainError::render)?;
        let loss = weighted_sum(c.depth.clone(), 36)
            + weighted_sum(c.colour.clone(), 37)
            + weighted_sum(c.density.clone(), 38)
            + weighted_sum(c.opacity.clone(), 39);
        let grads = loss.backward();
        let name = |q: &str| format!("{pass}.{q}");
        let grad = |q: &str, t: Option<Tensor<B::InnerBackend, 2>>| {
            t.ok_or_else(|| missing_grad(&name(q))).and_then(|g| host(&name(q), g))
        };
        out.extend([
            host(&name("depth"), c.depth)?,
            host(&name("colour"), c.colour)?,
            host(&name("density"), c.density)?,
            host(&name("opacity"), c.opacity)?,
            grad("grad_sdf", sdf.grad(&grads))?,
            host(&name("grad_colours"), colours.grad(&grads).ok_or_else(|| missing_grad("colours"))?)?,
            grad("grad_densities", densities.grad(&grads))?,
            host(&name("grad_beta"), beta.grad(&grads).ok_or_else(|| missing_grad("beta"))?)?,
        ]);
    }
    Ok(out)
}

fn step_pass<B: RenderAutodiff>(
    case: &ParityCase,
    device: &B::Device,
) -> Result<Vec<PassOutput>, TrainError> {
    let system = case.system::<B>(device)?;
    let (frame, labels) = case.frame()?;
    let grid = case.grid()?;
    let config = case.config.resolved_for(case.dataset.depth_prior)?;
    let kind = StepKind { supervised: true, ssl: true, seed: 7 };
    let terms = |system: &System<B>| -> Result<(Vec<f32>, Option<Tensor<B, 1>>), TrainError> {
        let losses = frame_losses(system, &config, frame, Some(labels), &grid, kind, device)?;
        let mut values = Vec::with_capacity(losses.terms.len());
        for (term, t) in &losses.terms {
            values.extend(host(term.name(), t.clone())?.values);
        }
        Ok((values, losses.total()))
    };
    let (before, total) = terms(&system)?;
    let total =
        total.ok_or_else(|| TrainError::config("weights", "the parity step computed no loss term"))?;
    let grads = GradientsParams::from_grads(total.backward(), &system);
    let mut optim = AdamWConfig::new()
        .with_weight_decay(config.weight_decay as f32)
        .with_grad_clipping(Some(burn::grad_clipping::GradientClippingConfig::Norm(config.grad_clip as f32)))
        .init::<B, System<B>>();
    let system = optim.step(1e-3, system, grads);
    let (after, _) = terms(&system)?;
    Ok(vec![
        PassOutput { name: "step.loss_terms_before".into(), values: before },
        PassOutput { name: "step.loss_terms_after".into(), values: after },
    ])
}

/// How far one output of a run is from the reference's.
#[derive(Debug, Clone, PartialEq)]
pub struct Deviation {
    /// The output's name.
    pub name: String,
    /// `max |a - b| / max |a|` over the output (`max |a|` at least `1e-12`); infinite when the
    /// shapes differ or a value is not finite.
    pub relative: f64,
    /// `max |a - b|`.
    pub absolute: f64,
}

/// Each output of `run` against the same-named output of `reference` (outputs missing from
/// either side are reported with an infinite deviation).
pub fn compare(reference: &[PassOutput], run: &[PassOutput]) -> Vec<Deviation> {
    reference
        .iter()
        .map(|r| {
            let Some(o) = run.iter().find(|o| o.name == r.name) else {
                return Deviation { name: r.name.clone(), relative: f64::INFINITY, absolute: f64::INFINITY };
            };
            if o.values.len() != r.values.len() || o.values.iter().any(|v| !v.is_finite()) {
                return Deviation { name: r.name.clone(), relative: f64::INFINITY, absolute: f64::INFINITY };
            }
            let scale = r.values.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs()))).max(1e-12);
            let absolute = r
                .values
                .iter()
                .zip(&o.values)
                .fold(0.0f64, |m, (a, b)| m.max((f64::from(*a) - f64::from(*b)).abs()));
            Deviation { name: r.name.clone(), relative: absolute / scale, absolute }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    type B = burn::backend::Autodiff<burn::backend::NdArray<f32>>;

    #[test]
    fn pattern_is_deterministic_and_in_range() {
        let a = pattern(1000, 3);
        assert_eq!(a, pattern(1000, 3));
        assert_ne!(a, pattern(1000, 4));
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        assert!(mean.abs() < 0.1, "mean {mean}");
    }

    /// How far two runs of the same passes in one process may differ. Forward values and the
    /// step's losses agree to 1e-5. Gradients get the parity suite's gradient tolerance: with
    /// burn-ndarray's SIMD kernels on an AVX2 CPU (AMD EPYC), the lifting's feature-map
    /// gradients of two runs differed by up to 8.7e-5 (relative to the largest), and which of a
    /// few values a run got followed the allocator's memory (glibc's `MALLOC_PERTURB_` made the
    /// runs agree); a build without the SIMD kernels passed 6 of 6 runs there, and the 1e-5
    /// check passed on an AVX-512 CPU (Intel Xeon).
    fn self_tolerance(name: &str) -> f64 {
        if name.contains(".grad_") {
            1e-3
        } else {
            1e-5
        }
    }

    #[test]
    fn a_backend_agrees_with_itself_and_weights_round_trip() {
        let device = Default::default();
        let case = ParityCase::new::<B>(&device).unwrap();
        let a = run_passes::<B>(&case, &device).unwrap();
        let b = run_passes::<B>(&case, &device).unwrap();
        assert!(a.len() >= 20, "{} outputs", a.len());
        for d in compare(&a, &b) {
            assert!(d.relative < self_tolerance(&d.name), "{d:?}");
        }
        // Every pass produced something non-trivial (a pass that silently returned zeros would
        // agree with itself on every backend).
        for o in &a {
            assert!(o.values.iter().any(|v| *v != 0.0), "{} is all zeros", o.name);
        }
        // The training step moved the loss.
        let before = &a.iter().find(|o| o.name == "step.loss_terms_before").unwrap().values;
        let after = &a.iter().find(|o| o.name == "step.loss_terms_after").unwrap().values;
        assert_ne!(before, after);
    }

    #[test]
    fn compare_flags_missing_and_different_outputs() {
        let r = vec![PassOutput { name: "x".into(), values: vec![1.0, -2.0] }];
        let same = compare(&r, &r);
        assert_eq!(same[0].relative, 0.0);
        let off = compare(&r, &[PassOutput { name: "x".into(), values: vec![1.0, -1.0] }]);
        assert!((off[0].relative - 0.5).abs() < 1e-12 && (off[0].absolute - 1.0).abs() < 1e-12);
        assert!(compare(&r, &[]).iter().all(|d| d.relative.is_infinite()));
        let nan = compare(&r, &[PassOutput { name: "x".into(), values: vec![f32::NAN, 0.0] }]);
        assert!(nan[0].relative.is_infinite());
    }
}
