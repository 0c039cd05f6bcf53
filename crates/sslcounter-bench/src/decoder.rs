//! The decoder benchmark at one fixed shape, so that implementations can be compared.
//!
//! One step is the decoder of the paper, forward and backward: stratified samples on `K` rays
//! (`M` per ray), trilinear lookup in a `C`-channel volume `Z x Y x X`, positional encodings of
//! the normalised point (`L_p` frequencies: `3 + 6 L_p` values) and of the direction (`L_d`:
//! `3 + 6 L_d`), the model's own fields (`sslcounter_model::fields::Fields`: one trunk layer of
//! width `H` over `[PE(p), f]`, then the SDF, density and colour heads with one hidden layer of
//! width `H` each, the colour reading `PE(d)` too), NeuS compositing with a learnable sharpness,
//! and one MSE loss each on depth, colour and density; then `backward` with gradients for every
//! field parameter, the sharpness and the volume. The fields run either as the fused kernel
//! ([`FieldMethod::Fused`]) or as burn tensor ops ([`FieldMethod::Reference`]).
//!
//! `benches/decoder.rs` runs it on burn's ndarray backend (and flex with `--features flex`) and
//! writes the JSON report; this module stays generic over the backend.
//!
//! # The JSON report (`schema: "sslcounter-bench/decoder-bench/v4"`)
//! - `optimised`: whether it was an optimised build; `available_parallelism`: the threads the
//!   OS offers; `shape`: the [`DecoderShape`] (`rays` K, `samples` M, `channels` C, `z`, `y`,
//!   `x`, `point_frequencies`, `direction_frequencies`, `hidden`).
//! - `runs`: one entry per backend, each with
//!   - `backend`: the burn backend, in words;
//!   - `decoder`: one entry per variant, `fields` (a [`FieldMethod`]: `"Fused"`,
//!     `"Reference"`) and `method` (a [`TrilinearMethod`]: `"Fused"`, `"Gather"`,
//!     `"GridSampleSlices"`): a [`Timing`] of [`decoder_step`] (`median_ms`, `min_ms`,
//!     `max_ms`, `warmup`, `repetitions`) and `samples_per_s` = `K M / median`;
//!   - `decoder_chunked`: the same step with the default lookup run in chunks of rays
//!     ([`decoder_step_chunked`]): `chunk_rays`, a [`Timing`] and `samples_per_s`;
//!   - `lookup_points` (`K M`) and `lookup`: per method, a [`Timing`] of [`lookup_step`]
//!     (trilinear forward plus backward into the volume, nothing else) and `points_per_s`;
//!   - `sweep`: the decoder step with the default lookup over a grid of `K` and `M`: `method`,
//!     `warmup`, `repetitions`, `points` (`rays`, `samples`, `samples_per_step`, `median_ms`,
//!     `samples_per_s`) and `loglog_slope`, the least-squares slope of `ln ms` against
//!     `ln (K M)` ([`loglog_slope`]; 1 means cost linear in the number of samples).

use burn::{
    module::Module,
    tensor::{
        backend::{AutodiffBackend, Backend},
        Distribution, ElementConversion, Tensor, TensorData,
    },
};
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Ray};
use sslcounter_model::fields::{Fields, FieldsConfig};
use sslcounter_render::fields::FieldMethod;

use sslcounter_render::trilinear::normalise_points_in_box;
use sslcounter_render::{
    composite, stratified_samples, trilinear, Composited, HostRay, HostRays, PixelSample, RayBatch,
    RaySamples, RenderAutodiff, RenderOps, Sharpness, SharpnessConfig, StratifiedConfig, TrilinearMethod,
};

use crate::error::{BenchError, Result};

/// The benchmark shape (defaults: the fixed shape).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DecoderShape {
    /// Rays per step `K`.
    pub rays: usize,
    /// Samples per ray `M`.
    pub samples: usize,
    /// Volume channels `C`.
    pub channels: usize,
    /// Volume depth (height cells) `Z`.
    pub z: usize,
    /// Volume rows `Y`.
    pub y: usize,
    /// Volume columns `X`.
    pub x: usize,
    /// Positional-encoding frequencies of the point `L_p` (`3 + 6 L_p` values).
    pub point_frequencies: usize,
    /// Positional-encoding frequencies of the direction `L_d` (`3 + 6 L_d` values).
    pub direction_frequencies: usize,
    /// Hidden width `H` of the heads.
    pub hidden: usize,
}

impl Default for DecoderShape {
    fn default() -> Self {
        Self {
            rays: 1024,
            samples: 32,
            channels: 16,
            z: 8,
            y: 48,
            x: 48,
            point_frequencies: 6,
            direction_frequencies: 4,
            hidden: 64,
        }
    }
}

impl DecoderShape {
    /// Samples per step `K M`.
    pub fn samples_per_step(&self) -> usize {
        self.rays * self.samples
    }
}

/// The benchmark decoder: the model's own fields ([`Fields`]: a trunk layer and the SDF, colour
/// and density heads, one hidden layer each) and the NeuS sharpness.
#[derive(Module, Debug)]
pub struct BenchDecoder<B: Backend> {
    fields: Fields<B>,
    sharpness: Sharpness<B>,
}

impl<B: RenderOps> BenchDecoder<B> {
    /// The model's fields sized for `shape` (feature channels, hidden width, encodings), run
    /// with `method` (the fused kernel or burn's tensor ops).
    pub fn new(shape: &DecoderShape, method: FieldMethod, device: &B::Device) -> Self {
        let fields = FieldsConfig::new(shape.channels, shape.hidden)
            .with_position_frequencies(shape.point_frequencies)
            .with_direction_frequencies(shape.direction_frequencies);
        let mut fields = fields.init(device);
        fields.method = method;
        let decoder = Self { fields, sharpness: SharpnessConfig::new().init(device) };
        // Draw the lazily initialised weights now, so that `with_method` copies share them.
        sslcounter_train::trainer::materialise(&decoder);
        decoder
    }

    /// The same weights run with another field implementation.
    pub fn with_method(mut self, method: FieldMethod) -> Self {
        self.fields.method = method;
        self
    }

    /// Fields at the samples and their compositing.
    ///
    /// - `volume`: `[1, C, Z, Y, X]` over `aabb`.
    /// - `samples`: `K` rays, `M` samples.
    pub fn forward(
        &self,
        volume: Tensor<B, 5>,
        aabb: &Aabb,
        samples: &RaySamples<B>,
        method: TrilinearMethod,
    ) -> Result<Composited<B>> {
        let (k, m) = (samples.num_rays(), samples.num_samples());
        let n = k * m;
        let c = volume.dims()[1];
        let u = normalise_points_in_box(samples.points.clone(), aabb)?.reshape([n, 3]); // [N, 3]
        let features = trilinear(volume, u.clone().reshape([1, n, 3]), method)?.reshape([n, c]); // [N, C]
        let dirs = samples.expanded_directions().reshape([n, 3]);
        let out = self
            .fields
            .forward(u, features, dirs)
            .map_err(|e| BenchError::Invalid { name: "fields", detail: e.to_string() })?;
        let sdf = out.sdf.reshape([k, m]);
        let colour = out.rgb.reshape([k, m, 3]);
        let density = out.density.reshape([k, m]);
        Ok(composite(samples, sdf, colour, density, self.sharpness.beta())?)
    }
}

/// Everything one benchmark step reads besides the decoder.
#[derive(Debug, Clone)]
pub struct BenchInputs<B: Backend> {
    /// The scene box.
    pub aabb: Aabb,
    /// The rays, all crossing the box.
    pub rays: RayBatch<B>,
    /// Feature volume `[1, C, Z, Y, X]`.
    pub volume: Tensor<B, 5>,
    /// Depth targets `[K]`.
    pub depth: Tensor<B, 1>,
    /// Colour targets `[K, 3]`.
    pub colour: Tensor<B, 2>,
    /// Density targets `[K]`.
    pub density: Tensor<B, 1>,
}

impl<B: Backend> BenchInputs<B> {
    /// Rays `start..start + len` with their targets (the volume is shared).
    pub fn narrow(&self, start: usize, len: usize) -> Result<Self> {
        Ok(Self {
            aabb: self.aabb,
            rays: self.rays.narrow(start, len)?,
            volume: self.volume.clone(),
            depth: self.depth.clone().narrow(0, start, len),
            colour: self.colour.clone().narrow(0, start, len),
            density: self.density.clone().narrow(0, start, len),
        })
    }
}

/// Synthetic inputs for `shape`: a 16 m x 16 m x 2 m box, rays from camera positions 6-10 m
/// above and around it towards random points inside it, a random volume and random targets.
pub fn bench_inputs<B: Backend>(
    shape: &DecoderShape,
    seed: u64,
    device: &B::Device,
) -> Result<BenchInputs<B>> {
    let aabb = Aabb::new(Point3::new(-8.0, -8.0, 0.0), Point3::new(8.0, 8.0, 2.0))
        .map_err(|e| BenchError::Invalid { name: "bench box", detail: e.to_string() })?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rays = Vec::with_capacity(shape.rays);
    while rays.len() < shape.rays {
        let angle = rng.random::<f64>() * std::f64::consts::TAU;
        let origin = Point3::new(12.0 * angle.cos(), 12.0 * angle.sin(), 6.0 + 4.0 * rng.random::<f64>());
        let target = Point3::new(
            -7.0 + 14.0 * rng.random::<f64>(),
            -7.0 + 14.0 * rng.random::<f64>(),
            0.2 + 1.6 * rng.random::<f64>(),
        );
        let direction: Vector3<f64> = (target - origin).normalize();
        let ray = Ray { origin, direction };
        let pixel = PixelSample { view: 0, x: rays.len() as u32, y: 0 };
        let host = HostRay::new(
            pixel,
            [origin.x, origin.y, origin.z],
            [direction.x, direction.y, direction.z],
            aabb.intersect(&ray),
        )?;
        if host.valid {
            rays.push(host);
        }
    }
    let rays = HostRays { rays }.to_batch::<B>(device)?;
    let k = shape.rays;
    let host_uniform = |n: usize, lo: f64, hi: f64, rng: &mut ChaCha8Rng| -> Vec<f32> {
        (0..n).map(|_| (lo + (hi - lo) * rng.random::<f64>()) as f32).collect()
    };
    let volume_values = host_uniform(shape.channels * shape.z * shape.y * shape.x, -1.0, 1.0, &mut rng);
    let volume = Tensor::from_data(
        TensorData::new(volume_values, [1, shape.channels, shape.z, shape.y, shape.x]),
        device,
    );
    let depth = Tensor::from_data(TensorData::new(host_uniform(k, 6.0, 14.0, &mut rng), [k]), device);
    let colour = Tensor::from_data(TensorData::new(host_uniform(3 * k, 0.0, 1.0, &mut rng), [k, 3]), device);
    let density = Tensor::from_data(TensorData::new(host_uniform(k, 0.0, 0.1, &mut rng), [k]), device);
    Ok(BenchInputs { aabb, rays, volume, depth, colour, density })
}

/// Reads one value of the volume gradient back to the host, so that a lazy backend has run the
/// whole backward pass before the clock stops.
fn finish<B: AutodiffBackend>(volume: &Tensor<B, 5>, grads: &B::Gradients) {
    if let Some(g) = volume.grad(grads) {
        let first: f64 = g.slice([0..1, 0..1, 0..1, 0..1, 0..1]).into_scalar().elem();
        std::hint::black_box(first);
    }
}

fn mse<B: Backend, const D: usize>(a: Tensor<B, D>, b: Tensor<B, D>) -> Tensor<B, 1> {
    (a - b).powi_scalar(2).mean()
}

/// One decoder step, forward and backward; returns the loss. The volume is tracked (its
/// gradient is computed, as the encoder's would be), and the step ends by reading one gradient
/// value so that lazy backends finish their work inside the step.
pub fn decoder_step<B: RenderAutodiff>(
    decoder: &BenchDecoder<B>,
    inputs: &BenchInputs<B>,
    samples_per_ray: usize,
    method: TrilinearMethod,
    seed: u64,
) -> Result<f64> {
    Ok(timed_step(decoder, inputs, samples_per_ray, method, seed, 1.0)?.loss)
}

/// The same step run over chunks of `chunk_rays` rays, one forward and backward per chunk, with
/// each chunk's loss scaled by its share of the rays so that the chunk gradients sum to the
/// full-batch gradient (a trainer adds them up; this benchmark drops them like
/// [`decoder_step`] does). Returns the summed loss.
pub fn decoder_step_chunked<B: RenderAutodiff>(
    decoder: &BenchDecoder<B>,
    inputs: &BenchInputs<B>,
    samples_per_ray: usize,
    method: TrilinearMethod,
    seed: u64,
    chunk_rays: usize,
) -> Result<f64> {
    if chunk_rays == 0 {
        return Err(BenchError::Invalid { name: "chunk_rays", detail: "must be at least 1".to_string() });
    }
    let k = inputs.rays.num_rays();
    let mut total = 0.0;
    for (i, start) in (0..k).step_by(chunk_rays).enumerate() {
        let len = chunk_rays.min(k - start);
        let chunk = inputs.narrow(start, len)?;
        let seed = seed.wrapping_mul(1 << 16).wrapping_add(i as u64);
        total += timed_step(decoder, &chunk, samples_per_ray, method, seed, len as f64 / k as f64)?.loss;
    }
    Ok(total)
}

/// One [`decoder_step`] with its two halves timed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepTimes {
    /// The step's loss.
    pub loss: f64,
    /// Ray sampling, the decoder's forward pass and the loss, up to reading the loss back (ms).
    pub forward_ms: f64,
    /// `backward()` and reading one volume-gradient value back (ms).
    pub backward_ms: f64,
}

/// [`decoder_step`] with its forward half (sampling, decoder, loss, the loss read back) and its
/// backward half (`backward()`, one gradient value read back) timed apart, for A/B comparisons
/// of two builds (`benches/decoder_step.rs`).
pub fn decoder_step_timed<B: RenderAutodiff>(
    decoder: &BenchDecoder<B>,
    inputs: &BenchInputs<B>,
    samples_per_ray: usize,
    method: TrilinearMethod,
    seed: u64,
) -> Result<StepTimes> {
    timed_step(decoder, inputs, samples_per_ray, method, seed, 1.0)
}

fn timed_step<B: RenderAutodiff>(
    decoder: &BenchDecoder<B>,
    inputs: &BenchInputs<B>,
    samples_per_ray: usize,
    method: TrilinearMethod,
    seed: u64,
    scale: f64,
) -> Result<StepTimes> {
    let start = std::time::Instant::now();
    let config = StratifiedConfig { samples_per_ray, jitter: true };
    let samples = stratified_samples(&inputs.rays, &config, seed)?;
    let volume = inputs.volume.clone().require_grad();
    let out = decoder.forward(volume.clone(), &inputs.aabb, &samples, method)?;
    let loss = (mse(out.depth, inputs.depth.clone())
        + mse(out.colour, inputs.colour.clone())
        + mse(out.density, inputs.density.clone()))
        * scale;
    let value: f64 = loss.clone().into_scalar().elem();
    let mid = std::time::Instant::now();
    let grads = loss.backward();
    finish(&volume, &grads);
    let end = std::time::Instant::now();
    Ok(StepTimes {
        loss: value,
        forward_ms: (mid - start).as_secs_f64() * 1e3,
        backward_ms: (end - mid).as_secs_f64() * 1e3,
    })
}

/// One trilinear lookup of `points` `[1, N, 3]` in `volume` `[1, C, Z, Y, X]`, forward and
/// backward (gradient in the volume); returns the sum of the output.
pub fn lookup_step<B: RenderAutodiff>(
    volume: &Tensor<B, 5>,
    points: &Tensor<B, 3>,
    method: TrilinearMethod,
) -> Result<f64> {
    let volume = volume.clone().require_grad();
    let out = trilinear(volume.clone(), points.clone(), method)?.sum();
    let grads = out.backward();
    finish(&volume, &grads);
    Ok(out.into_scalar().elem())
}

/// `N` uniformly random normalised points `[1, N, 3]` in `[-1, 1]^3` from a seeded host stream.
pub fn random_points<B: Backend>(n: usize, seed: u64, device: &B::Device) -> Tensor<B, 3> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let values: Vec<f32> = (0..3 * n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    Tensor::from_data(TensorData::new(values, [1, n, 3]), device)
}

/// A random `[1, C, Z, Y, X]` volume for `shape` (backend RNG; timing only).
pub fn random_volume<B: Backend>(shape: &DecoderShape, device: &B::Device) -> Tensor<B, 5> {
    Tensor::random([1, shape.channels, shape.z, shape.y, shape.x], Distribution::Uniform(-1.0, 1.0), device)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    type TestBackend = burn::backend::Autodiff<burn::backend::NdArray>;

    #[test]
    fn a_small_step_runs_and_gives_a_finite_loss() {
        let device = Default::default();
        let shape =
            DecoderShape { rays: 16, samples: 8, channels: 4, z: 2, y: 6, x: 6, ..DecoderShape::default() };
        let inputs = bench_inputs::<TestBackend>(&shape, 1, &device).unwrap();
        let decoder = BenchDecoder::new(&shape, FieldMethod::Fused, &device);
        let reference = decoder.clone().with_method(FieldMethod::Reference);
        for method in [TrilinearMethod::Gather, TrilinearMethod::GridSampleSlices] {
            let loss = decoder_step(&decoder, &inputs, shape.samples, method, 3).unwrap();
            assert!(loss.is_finite() && loss > 0.0);
            // The same weights through burn's tensor ops: the same loss to rounding.
            let other = decoder_step(&reference, &inputs, shape.samples, method, 3).unwrap();
            assert!((loss - other).abs() <= 1e-5 * loss.abs(), "{loss} vs {other}");
            let chunked = decoder_step_chunked(&decoder, &inputs, shape.samples, method, 3, 5).unwrap();
            assert!(chunked.is_finite() && chunked > 0.0);
        }
        let pts = random_points::<TestBackend>(10, 2, &device);
        assert!(lookup_step(&inputs.volume, &pts, TrilinearMethod::Gather).unwrap().is_finite());
    }
}
