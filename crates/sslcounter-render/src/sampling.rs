//! Points along rays: stratified sampling and weight-guided (hierarchical) up-sampling.
//!
//! Random offsets are drawn on the host from a seeded ChaCha8 stream and uploaded with
//! `from_data`, because the random streams of burn's backends differ: the same seed gives the
//! same samples on every backend. Sample distances carry no gradient.

use burn::tensor::{backend::Backend, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{check_shape, RenderError, Result};
use crate::rays::RayBatch;

/// `M` sample points on each of `K` rays.
#[derive(Debug, Clone)]
pub struct RaySamples<B: Backend> {
    /// Distances along the rays `[K, M]`, non-decreasing along `M`, within `[near, far]`.
    pub t: Tensor<B, 2>,
    /// World points `[K, M, 3]`: `origin + t * direction`.
    pub points: Tensor<B, 3>,
    /// `[K, M]`: `t[i + 1] - t[i]`; the last entry is `far - t[M - 1]` (all `>= 0`).
    pub deltas: Tensor<B, 2>,
    /// The unit ray directions `[K, 3]` (for view-dependent colour).
    pub directions: Tensor<B, 2>,
}

impl<B: Backend> RaySamples<B> {
    /// Samples at the given distances `t` `[K, M]` (sorted along `M`, inside `[near, far]`).
    pub fn from_t(rays: &RayBatch<B>, t: Tensor<B, 2>) -> Result<Self> {
        let k = rays.num_rays();
        check_shape("t", &t.dims(), &[Some(k), None])?;
        let m = t.dims()[1];
        if m == 0 {
            return Err(RenderError::Invalid { name: "samples per ray", detail: "0".to_string() });
        }
        let t = t.detach();
        let points = rays.origins.clone().unsqueeze_dim::<3>(1)
            + rays.directions.clone().unsqueeze_dim::<3>(1) * t.clone().unsqueeze_dim::<3>(2); // [K, M, 3]
        let last = (rays.far().unsqueeze_dim::<2>(1) - t.clone().slice([0..k, m - 1..m])).clamp_min(0.0); // [K, 1]
        let deltas = if m > 1 {
            let inner = t.clone().slice([0..k, 1..m]) - t.clone().slice([0..k, 0..m - 1]); // [K, M-1]
            Tensor::cat(vec![inner, last], 1)
        } else {
            last
        };
        Ok(Self { t, points, deltas, directions: rays.directions.clone() })
    }

    /// Number of rays `K`.
    pub fn num_rays(&self) -> usize {
        self.t.dims()[0]
    }

    /// Samples per ray `M`.
    pub fn num_samples(&self) -> usize {
        self.t.dims()[1]
    }

    /// The ray directions repeated for every sample, `[K, M, 3]`.
    pub fn expanded_directions(&self) -> Tensor<B, 3> {
        let [k, m] = self.t.dims();
        self.directions.clone().unsqueeze_dim::<3>(1).expand([k, m, 3])
    }

    /// Interval midpoints `[K, M]`: `(t[i] + t[i + 1]) / 2`, the last entry `t[M - 1]`.
    ///
    /// With the NeuS opacity of [`crate::neus::neus_alpha`], interval `i` (between samples `i`
    /// and `i + 1`) carries weight `w[i]`, so this is where that weight sits along the ray.
    pub fn interval_midpoints(&self) -> Tensor<B, 2> {
        let [k, m] = self.t.dims();
        if m < 2 {
            return self.t.clone();
        }
        let mids = (self.t.clone().slice([0..k, 1..m]) + self.t.clone().slice([0..k, 0..m - 1])) * 0.5;
        Tensor::cat(vec![mids, self.t.clone().slice([0..k, m - 1..m])], 1)
    }
}

/// Options of [`stratified_samples`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StratifiedConfig {
    /// Samples per ray `M` (`>= 1`).
    pub samples_per_ray: usize,
    /// Whether each sample gets a random offset inside its interval (training) or sits at the
    /// interval centre (evaluation).
    pub jitter: bool,
}

impl Default for StratifiedConfig {
    fn default() -> Self {
        Self { samples_per_ray: 64, jitter: true }
    }
}

/// Stratified samples: `[near, far]` of every ray is cut into `M` equal intervals and sample `i`
/// sits at `near + (far - near) (i + u_i) / M`, with one uniform offset `u_i` in `[0, 1)` per
/// interval (or `u_i = 0.5` without jitter). Masked rays (`near = far = 0`) get `M` samples at
/// `t = 0` with zero-length intervals. Identical seeds give identical samples.
pub fn stratified_samples<B: Backend>(
    rays: &RayBatch<B>,
    config: &StratifiedConfig,
    seed: u64,
) -> Result<RaySamples<B>> {
    let m = config.samples_per_ray;
    if m == 0 {
        return Err(RenderError::Invalid {
            name: "samples_per_ray",
            detail: "must be at least 1".to_string(),
        });
    }
    let k = rays.num_rays();
    let device = rays.device();
    let fractions: Vec<f32> = if config.jitter {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..k * m)
            .map(|j| ((j % m) as f64 + rng.random::<f64>()) / m as f64)
            .map(|f| (f as f32).min(1.0))
            .collect()
    } else {
        (0..k * m).map(|j| (((j % m) as f64 + 0.5) / m as f64) as f32).collect()
    };
    let fractions = Tensor::<B, 2>::from_data(TensorData::new(fractions, [k, m]), &device); // [K, M]
    let near = rays.near().unsqueeze_dim::<2>(1); // [K, 1]
    let span = rays.far().unsqueeze_dim::<2>(1) - near.clone(); // [K, 1]
    let t = near + span * fractions; // [K, M]
    RaySamples::from_t(rays, t)
}

/// How the uniform positions of inverse-CDF sampling are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PdfJitter {
    /// `u_j = (j + 0.5) / N`: deterministic, as NeuS's up-sampling does.
    Centres,
    /// `u_j = (j + r_j) / N` with `r_j` uniform in `[0, 1)` from a ChaCha8 stream of this seed.
    Seeded(u64),
}

/// Inverse-CDF sampling of `n` new distances per ray from a piecewise-constant density.
///
/// Interval `i` is `[t[i], t[i + 1]]` and has mass `weights[i] + 1e-5` (the `1e-5` keeps every
/// interval reachable, as in NeuS); `weights[M - 1]` belongs to no interval and is ignored (it is
/// zero for NeuS weights, see [`crate::neus::neus_alpha`]). Inside an interval new samples are
/// spread linearly. No gradient flows (weights and `t` are detached).
///
/// - `t`: `[K, M]`, sorted along `M`, `M >= 2`.
/// - `weights`: `[K, M]`, non-negative.
/// - returns `[K, n]`, sorted along `n`.
///
/// burn has no `searchsorted`: the interval of each `u` is found by counting the CDF entries
/// `<= u` with a `[K, n, M]` comparison, fine for the `M` of a renderer (tens to hundreds).
pub fn sample_pdf<B: Backend>(
    t: Tensor<B, 2>,
    weights: Tensor<B, 2>,
    n: usize,
    jitter: PdfJitter,
) -> Result<Tensor<B, 2>> {
    let [k, m] = t.dims();
    check_shape("weights", &weights.dims(), &[Some(k), Some(m)])?;
    if m < 2 || n == 0 {
        return Err(RenderError::Invalid {
            name: "pdf sampling",
            detail: format!("needs M >= 2 samples and n >= 1 draws, got M = {m}, n = {n}"),
        });
    }
    let device = t.device();
    let t = t.detach();
    let mass = weights.detach().slice([0..k, 0..m - 1]).clamp_min(0.0) + 1e-5; // [K, M-1]
    let pdf = mass.clone() / mass.sum_dim(1); // [K, M-1]
    let cdf = Tensor::cat(vec![Tensor::zeros([k, 1], &device), pdf.cumsum(1)], 1); // [K, M]

    let u: Vec<f32> = match jitter {
        PdfJitter::Centres => (0..k * n).map(|j| (((j % n) as f64 + 0.5) / n as f64) as f32).collect(),
        PdfJitter::Seeded(seed) => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..k * n)
                .map(|j| ((((j % n) as f64 + rng.random::<f64>()) / n as f64) as f32).min(1.0))
                .collect()
        }
    };
    let u = Tensor::<B, 2>::from_data(TensorData::new(u, [k, n]), &device); // [K, n]

    // below = (number of cdf entries <= u) - 1, clamped to a valid interval index.
    let le = cdf.clone().unsqueeze_dim::<3>(1).lower_equal(u.clone().unsqueeze_dim::<3>(2).expand([k, n, m])); // [K, n, M]
    let count: Tensor<B, 2, Int> = le.int().sum_dim(2).squeeze_dim(2); // [K, n]
    let below = (count - 1).clamp(0, m as i64 - 2); // [K, n]
    let above = below.clone() + 1; // [K, n]

    let cdf_lo = cdf.clone().gather(1, below.clone()); // [K, n]
    let cdf_hi = cdf.gather(1, above.clone()); // [K, n]
    let t_lo = t.clone().gather(1, below); // [K, n]
    let t_hi = t.gather(1, above); // [K, n]
    let denom = cdf_hi - cdf_lo.clone(); // [K, n]
    let denom = denom.clone().mask_fill(denom.lower_elem(1e-5), 1.0);
    let frac = ((u - cdf_lo) / denom).clamp(0.0, 1.0); // [K, n]
    Ok(t_lo.clone() + (t_hi - t_lo) * frac)
}

/// Merges two sets of distances per ray into one sorted set `[K, Ma + Mb]`.
pub fn merge_t<B: Backend>(a: Tensor<B, 2>, b: Tensor<B, 2>) -> Result<Tensor<B, 2>> {
    check_shape("merged t", &b.dims(), &[Some(a.dims()[0]), None])?;
    Ok(Tensor::cat(vec![a.detach(), b.detach()], 1).sort(1))
}

/// One round of hierarchical up-sampling: draws `n` new distances per ray from the current
/// `weights` `[K, M]` with [`sample_pdf`] and returns the merged samples with `M + n` points.
///
/// NeuS's schedule (REFERENCE.md section 2) runs four rounds of 16 with weights recomputed at
/// fixed sharpness 64, 128, 256, 512 ([`crate::neus::neus_weights_fixed`]) from SDF values of
/// the merged points; evaluating the SDF belongs to the model, so the model loops over rounds.
pub fn upsample<B: Backend>(
    rays: &RayBatch<B>,
    samples: &RaySamples<B>,
    weights: Tensor<B, 2>,
    n: usize,
    jitter: PdfJitter,
) -> Result<RaySamples<B>> {
    let extra = sample_pdf(samples.t.clone(), weights, n, jitter)?;
    RaySamples::from_t(rays, merge_t(samples.t.clone(), extra)?)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::pixels::PixelSample;
    use crate::rays::{HostRay, HostRays};

    type TestBackend = burn::backend::NdArray;

    fn rays(k: usize) -> RayBatch<TestBackend> {
        let pixel = PixelSample { view: 0, x: 0, y: 0 };
        let mut v: Vec<HostRay> = (0..k)
            .map(|i| {
                let near = 0.5 + i as f64;
                HostRay::new(pixel, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], Some((near, near + 2.0))).unwrap()
            })
            .collect();
        v.push(HostRay::new(pixel, [0.0; 3], [0.0, 1.0, 0.0], None).unwrap());
        HostRays { rays: v }.to_batch(&Default::default()).unwrap()
    }

    fn to_vec<const D: usize>(t: Tensor<TestBackend, D>) -> Vec<f32> {
        t.into_data().to_vec().unwrap()
    }

    #[test]
    fn stratified_samples_stay_in_their_intervals() {
        let r = rays(3);
        let m = 8;
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: m, jitter: true }, 11).unwrap();
        assert_eq!(s.t.dims(), [4, m]);
        assert_eq!(s.points.dims(), [4, m, 3]);
        let t = to_vec(s.t.clone());
        for ray in 0..3 {
            let near = 0.5 + ray as f32;
            for i in 0..m {
                let lo = near + 2.0 * i as f32 / m as f32;
                let hi = near + 2.0 * (i + 1) as f32 / m as f32;
                let v = t[ray * m + i];
                assert!(v >= lo - 1e-6 && v <= hi + 1e-6, "{v} not in [{lo}, {hi}]");
            }
        }
        // The masked ray: all samples at 0, zero-length intervals.
        assert!(t[3 * m..].iter().all(|v| *v == 0.0));
        let d = to_vec(s.deltas.clone());
        assert!(d[3 * m..].iter().all(|v| *v == 0.0));
        assert!(d.iter().all(|v| *v >= 0.0 && v.is_finite()));
        // Points lie on the rays: x = t, y = 0, z = 1 for the valid rays.
        let p = to_vec(s.points);
        for j in 0..3 * m {
            assert!((p[3 * j] - t[j]).abs() < 1e-6 && p[3 * j + 1] == 0.0 && p[3 * j + 2] == 1.0);
        }
    }

    #[test]
    fn deltas_sum_to_far_minus_first_sample() {
        let r = rays(2);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 5, jitter: true }, 3).unwrap();
        let t = to_vec(s.t.clone());
        let sums = to_vec(s.deltas.clone().sum_dim(1).squeeze_dim::<1>(1));
        for ray in 0..2 {
            let far = 2.5 + ray as f32;
            assert!((sums[ray] - (far - t[ray * 5])).abs() < 1e-5);
        }
    }

    #[test]
    fn same_seed_gives_identical_samples() {
        let r = rays(4);
        let cfg = StratifiedConfig { samples_per_ray: 6, jitter: true };
        let a = to_vec(stratified_samples(&r, &cfg, 42).unwrap().t);
        let b = to_vec(stratified_samples(&r, &cfg, 42).unwrap().t);
        let c = to_vec(stratified_samples(&r, &cfg, 43).unwrap().t);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let pdf = |seed| {
            let s = stratified_samples(&r, &cfg, 1).unwrap();
            let w = Tensor::<TestBackend, 2>::ones([5, 6], &Default::default());
            to_vec(sample_pdf(s.t, w, 4, PdfJitter::Seeded(seed)).unwrap())
        };
        assert_eq!(pdf(9), pdf(9));
        assert_ne!(pdf(9), pdf(10));
    }

    #[test]
    fn no_jitter_puts_samples_at_interval_centres() {
        let r = rays(1);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 4, jitter: false }, 0).unwrap();
        let t = to_vec(s.t.clone());
        for (i, v) in t[..4].iter().enumerate() {
            assert!((v - (0.5 + 0.5 * i as f32 + 0.25)).abs() < 1e-6);
        }
        let mids = to_vec(s.interval_midpoints());
        assert!((mids[0] - 1.0).abs() < 1e-6 && (mids[3] - t[3]).abs() < 1e-6);
    }

    #[test]
    fn pdf_sampling_concentrates_where_the_weight_is() {
        let device = Default::default();
        // t = 0, 1, ..., 9; all weight on interval [4, 5].
        let t = Tensor::<TestBackend, 2>::from_data(
            TensorData::new((0..10).map(|v| v as f32).collect::<Vec<_>>(), [1, 10]),
            &device,
        );
        let mut w = vec![0.0f32; 10];
        w[4] = 1.0;
        let w = Tensor::<TestBackend, 2>::from_data(TensorData::new(w, [1, 10]), &device);
        let s = to_vec(sample_pdf(t.clone(), w, 16, PdfJitter::Centres).unwrap());
        let inside = s.iter().filter(|v| (4.0..=5.0).contains(*v)).count();
        assert!(inside >= 15, "{s:?}");
        assert!(s.windows(2).all(|p| p[0] <= p[1]));
        // Uniform weights give (nearly) uniformly spread samples.
        let ones = Tensor::<TestBackend, 2>::ones([1, 10], &device);
        let s = to_vec(sample_pdf(t, ones, 9, PdfJitter::Centres).unwrap());
        for (j, v) in s.iter().enumerate() {
            assert!((v - 9.0 * (j as f32 + 0.5) / 9.0).abs() < 1e-4, "{s:?}");
        }
    }

    #[test]
    fn upsample_merges_sorted_samples() {
        let r = rays(2);
        let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 8, jitter: true }, 5).unwrap();
        let w = Tensor::<TestBackend, 2>::ones([3, 8], &Default::default());
        let up = upsample(&r, &s, w, 4, PdfJitter::Seeded(2)).unwrap();
        assert_eq!(up.t.dims(), [3, 12]);
        let t = to_vec(up.t.clone());
        for ray in t.chunks(12) {
            assert!(ray.windows(2).all(|p| p[0] <= p[1]));
        }
        assert!(to_vec(up.deltas).iter().all(|d| *d >= 0.0));
        assert!(t.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn invalid_sampling_arguments_are_rejected() {
        let r = rays(1);
        let cfg = StratifiedConfig { samples_per_ray: 0, jitter: false };
        assert!(stratified_samples(&r, &cfg, 0).is_err());
        let device = Default::default();
        let t = Tensor::<TestBackend, 2>::zeros([2, 1], &device);
        assert!(sample_pdf(t.clone(), t.clone(), 3, PdfJitter::Centres).is_err());
        let t3 = Tensor::<TestBackend, 2>::zeros([2, 3], &device);
        let w2 = Tensor::<TestBackend, 2>::zeros([2, 2], &device);
        assert!(sample_pdf(t3, w2, 3, PdfJitter::Centres).is_err());
    }
}
