//! The decoder benchmark at one fixed shape, so that implementations can be compared.
//!
//! One step is the decoder of the paper, forward and backward: stratified samples on `K` rays
//! (`M` per ray), trilinear lookup in a `C`-channel volume `Z x Y x X`, positional encodings of
//! the normalised point (`L_p` frequencies: `3 + 6 L_p` values) and of the direction (`L_d`:
//! `3 + 6 L_d`), three heads (SDF from point and feature, colour from point, feature and
//! direction, density from point and feature), each `Linear -> ReLU -> Linear -> ReLU ->
//! Linear` with hidden width `H`, NeuS compositing with a learnable sharpness, and one MSE loss
//! each on depth, colour and density; then `backward` with gradients for every head parameter,
//! the sharpness and the volume. The heads here are the benchmark's own (the model crate owns
//! the real ones); their cost is what matters.
//!
//! `benches/decoder.rs` runs it on burn's ndarray backend (and flex with `--features flex`) and
//! writes the JSON report; this module stays generic over the backend.
//!
//! # The JSON report (`schema: "sslcounter-render/decoder-bench/v3"`)
//! - `optimised`: whether it was an optimised build; `available_parallelism`: the threads the
//!   OS offers; `shape`: the [`DecoderShape`] (`rays` K, `samples` M, `channels` C, `z`, `y`,
//!   `x`, `point_frequencies`, `direction_frequencies`, `hidden`).
//! - `runs`: one entry per backend, each with
//!   - `backend`: the burn backend, in words;
//!   - `decoder`: one entry per [`TrilinearMethod`] (`"Gather"`, `"GridSampleSlices"`): a
//!     [`Timing`] of [`decoder_step`] (`median_ms`, `min_ms`, `max_ms`, `warmup`,
//!     `repetitions`) and `samples_per_s` = `K M / median`;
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
    nn::{Linear, LinearConfig},
    tensor::{
        activation::{relu, sigmoid},
        backend::{AutodiffBackend, Backend},
        Distribution, ElementConversion, Tensor, TensorData,
    },
};
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Ray};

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

    /// Width of the point encoding, `3 + 6 L_p`.
    pub fn point_encoding_width(&self) -> usize {
        3 + 6 * self.point_frequencies
    }

    /// Width of the direction encoding, `3 + 6 L_d`.
    pub fn direction_encoding_width(&self) -> usize {
        3 + 6 * self.direction_frequencies
    }
}

/// NeRF positional encoding of `x` `[N, 3]`: `[x, sin(2^0 pi x), cos(2^0 pi x), ...,
/// sin(2^(L-1) pi x), cos(2^(L-1) pi x)]`, `[N, 3 + 6 L]` (frequency-major).
pub fn positional_encoding<B: Backend>(x: Tensor<B, 2>, frequencies: usize) -> Tensor<B, 2> {
    let [n, d] = x.dims();
    if frequencies == 0 {
        return x;
    }
    let scales: Vec<f32> =
        (0..frequencies).map(|l| (2.0f64.powi(l as i32) * std::f64::consts::PI) as f32).collect();
    let scales = Tensor::<B, 1>::from_floats(scales.as_slice(), &x.device()).reshape([1, frequencies, 1]);
    let scaled = x.clone().unsqueeze_dim::<3>(1) * scales; // [N, L, 3]
    let waves = Tensor::cat(vec![scaled.clone().sin(), scaled.cos()], 2); // [N, L, 6]
    Tensor::cat(vec![x, waves.reshape([n, frequencies * 2 * d])], 1)
}

/// A head: `Linear -> ReLU -> Linear -> ReLU -> Linear`.
#[derive(Module, Debug)]
pub struct Head<B: Backend> {
    hidden1: Linear<B>,
    hidden2: Linear<B>,
    output: Linear<B>,
}

impl<B: Backend> Head<B> {
    /// A head from `input` features through two hidden layers of width `hidden` to `output`.
    pub fn new(input: usize, hidden: usize, output: usize, device: &B::Device) -> Self {
        Self {
            hidden1: LinearConfig::new(input, hidden).init(device),
            hidden2: LinearConfig::new(hidden, hidden).init(device),
            output: LinearConfig::new(hidden, output).init(device),
        }
    }

    /// `[N, input]` -> `[N, output]`.
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let h = relu(self.hidden1.forward(x));
        let h = relu(self.hidden2.forward(h));
        self.output.forward(h)
    }
}

/// The benchmark decoder: three heads and the NeuS sharpness.
#[derive(Module, Debug)]
pub struct BenchDecoder<B: Backend> {
    sdf: Head<B>,
    colour: Head<B>,
    density: Head<B>,
    sharpness: Sharpness<B>,
    point_frequencies: usize,
    direction_frequencies: usize,
}

impl<B: RenderOps> BenchDecoder<B> {
    /// Heads sized for `shape` (SDF and density read point encoding and feature; colour also
    /// the direction encoding).
    pub fn new(shape: &DecoderShape, device: &B::Device) -> Self {
        let geo = shape.point_encoding_width() + shape.channels;
        let dir = shape.direction_encoding_width();
        Self {
            sdf: Head::new(geo, shape.hidden, 1, device),
            colour: Head::new(geo + dir, shape.hidden, 3, device),
            density: Head::new(geo, shape.hidden, 1, device),
            sharpness: SharpnessConfig::new().init(device),
            point_frequencies: shape.point_frequencies,
            direction_frequencies: shape.direction_frequencies,
        }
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
        let pe_point = positional_encoding(u, self.point_frequencies); // [N, 39]
        let dirs = samples.expanded_directions().reshape([n, 3]);
        let pe_dir = positional_encoding(dirs, self.direction_frequencies); // [N, 27]
        let geo = Tensor::cat(vec![pe_point, features], 1); // [N, 55]
        let sdf = self.sdf.forward(geo.clone()).reshape([k, m]);
        let colour =
            sigmoid(self.colour.forward(Tensor::cat(vec![geo.clone(), pe_dir], 1))).reshape([k, m, 3]);
        let density = relu(self.density.forward(geo)).reshape([k, m]);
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
    scaled_step(decoder, inputs, samples_per_ray, method, seed, 1.0)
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
        total += scaled_step(decoder, &chunk, samples_per_ray, method, seed, len as f64 / k as f64)?;
    }
    Ok(total)
}

fn scaled_step<B: RenderAutodiff>(
    decoder: &BenchDecoder<B>,
    inputs: &BenchInputs<B>,
    samples_per_ray: usize,
    method: TrilinearMethod,
    seed: u64,
    scale: f64,
) -> Result<f64> {
    let config = StratifiedConfig { samples_per_ray, jitter: true };
    let samples = stratified_samples(&inputs.rays, &config, seed)?;
    let volume = inputs.volume.clone().require_grad();
    let out = decoder.forward(volume.clone(), &inputs.aabb, &samples, method)?;
    let loss = (mse(out.depth, inputs.depth.clone())
        + mse(out.colour, inputs.colour.clone())
        + mse(out.density, inputs.density.clone()))
        * scale;
    let grads = loss.backward();
    finish(&volume, &grads);
    Ok(loss.into_scalar().elem())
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
    fn encodings_have_the_documented_widths() {
        let device = Default::default();
        let x = Tensor::<TestBackend, 2>::zeros([5, 3], &device);
        assert_eq!(positional_encoding(x.clone(), 6).dims(), [5, 39]);
        assert_eq!(positional_encoding(x.clone(), 4).dims(), [5, 27]);
        // cos(0) = 1 in every cosine slot, sin(0) = 0 elsewhere.
        let pe: Vec<f32> = positional_encoding(x, 1).into_data().to_vec().unwrap();
        assert_eq!(&pe[..9], &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    }

    #[test]
    fn a_small_step_runs_and_gives_a_finite_loss() {
        let device = Default::default();
        let shape =
            DecoderShape { rays: 16, samples: 8, channels: 4, z: 2, y: 6, x: 6, ..DecoderShape::default() };
        let inputs = bench_inputs::<TestBackend>(&shape, 1, &device).unwrap();
        let decoder = BenchDecoder::new(&shape, &device);
        for method in [TrilinearMethod::Gather, TrilinearMethod::GridSampleSlices] {
            let loss = decoder_step(&decoder, &inputs, shape.samples, method, 3).unwrap();
            assert!(loss.is_finite() && loss > 0.0);
            let chunked = decoder_step_chunked(&decoder, &inputs, shape.samples, method, 3, 5).unwrap();
            assert!(chunked.is_finite() && chunked > 0.0);
        }
        let pts = random_points::<TestBackend>(10, 2, &device);
        assert!(lookup_step(&inputs.volume, &pts, TrilinearMethod::Gather).unwrap().is_finite());
    }
}
