//! A monocular-like depth prior that behaves like Depth Anything's output: relative disparity
//! (larger is nearer) with an unknown per-image scale and shift, a smooth low-frequency warp,
//! blur across object edges and pixel noise. It is computed from the rendered depth, which
//! itself stays in the labels for evaluation only.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::array::{InstanceMask, Map2};

/// How strongly the prior departs from the true disparity.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PriorParams {
    /// Amplitude of the low-frequency multiplicative warp (log-space), e.g. 0.15.
    pub warp: f64,
    /// Gaussian blur sigma at object edges, pixels.
    pub edge_blur_px: f64,
    /// Relative per-pixel noise, e.g. 0.02.
    pub noise: f64,
}

impl Default for PriorParams {
    fn default() -> Self {
        Self { warp: 0.15, edge_blur_px: 1.5, noise: 0.02 }
    }
}

/// Separable Gaussian blur of a map (edge pixels clamp).
fn blur(map: &Map2, sigma: f64) -> Map2 {
    if sigma <= 0.0 {
        return map.clone();
    }
    let reach = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-reach..=reach).map(|i| (-0.5 * (i * i) as f64 / (sigma * sigma)).exp()).collect();
    let ks: f64 = k.iter().sum();
    let (h, w) = (map.height as isize, map.width as isize);
    let mut tmp = vec![0.0f32; map.data.len()];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let xx = (x + j as isize - reach).clamp(0, w - 1);
                s += kv * map.data[(y * w + xx) as usize] as f64;
            }
            tmp[(y * w + x) as usize] = (s / ks) as f32;
        }
    }
    let mut out = vec![0.0f32; map.data.len()];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let yy = (y + j as isize - reach).clamp(0, h - 1);
                s += kv * tmp[(yy * w + x) as usize] as f64;
            }
            out[(y * w + x) as usize] = (s / ks) as f32;
        }
    }
    Map2 { height: map.height, width: map.width, data: out }
}

/// Pixels within `radius` of a change of instance id.
fn edge_band(mask: &InstanceMask, radius: usize) -> Vec<bool> {
    let (w, h) = (mask.width as usize, mask.height as usize);
    let mut edge = vec![false; w * h];
    for y in 0..h {
        for x in 0..w {
            let v = mask.data[y * w + x];
            let right = x + 1 < w && mask.data[y * w + x + 1] != v;
            let down = y + 1 < h && mask.data[(y + 1) * w + x] != v;
            if right || down {
                edge[y * w + x] = true;
            }
        }
    }
    let mut band = edge.clone();
    let r = radius as isize;
    for y in 0..h as isize {
        for x in 0..w as isize {
            if !edge[(y * w as isize + x) as usize] {
                continue;
            }
            for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx >= 0 && yy >= 0 && xx < w as isize && yy < h as isize {
                        band[(yy * w as isize + xx) as usize] = true;
                    }
                }
            }
        }
    }
    band
}

/// Builds the prior `[H, W]` from true depth along the ray (`depth`, 0 = no hit) and the
/// instance mask; deterministic in `seed`. The output is finite everywhere: `s * d' + b` with
/// `d'` the distorted disparity (0 for the sky), a random scale `s` and shift `b`.
pub fn depth_prior(depth: &Map2, mask: &InstanceMask, params: &PriorParams, seed: u64) -> Map2 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (h, w) = (depth.height, depth.width);
    let disparity = Map2 {
        height: h,
        width: w,
        data: depth.data.iter().map(|&d| if d > 0.0 && d.is_finite() { 1.0 / d } else { 0.0 }).collect(),
    };
    // Low-frequency warp: a few random cosines over the normalised image.
    let waves: Vec<(f64, f64, f64, f64)> = (0..3)
        .map(|_| {
            (
                rng.random_range(0.3..1.5) * std::f64::consts::TAU,
                rng.random_range(0.3..1.5) * std::f64::consts::TAU,
                rng.random_range(0.0..std::f64::consts::TAU),
                rng.random_range(0.4..1.0),
            )
        })
        .collect();
    let blurred = blur(&disparity, params.edge_blur_px);
    let band = edge_band(mask, params.edge_blur_px.ceil() as usize);
    let noise = Normal::new(0.0, params.noise.max(0.0)).ok();
    let max_disp = disparity.data.iter().copied().fold(0.0f32, f32::max).max(1e-6) as f64;
    let scale = rng.random_range(0.5..2.0) / max_disp;
    let shift = rng.random_range(0.0..0.3);
    let mut data = Vec::with_capacity(h * w);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let base = if band[i] { blurred.data[i] } else { disparity.data[i] } as f64;
            let (u, v) = (x as f64 / w.max(1) as f64, y as f64 / h.max(1) as f64);
            let warp: f64 =
                waves.iter().map(|&(fu, fv, ph, a)| a * (fu * u + fv * v + ph).cos()).sum::<f64>() / 3.0;
            let n = match &noise {
                Some(d) if params.noise > 0.0 => d.sample(&mut rng),
                _ => 0.0,
            };
            let value = base * (params.warp * warp).exp() * (1.0 + n);
            data.push((scale * value + shift) as f32);
        }
    }
    Map2 { height: h, width: w, data }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn prior_is_monotone_in_depth_up_to_distortion_and_finite() {
        // Depth increasing down the rows; no edges, tiny warp and noise.
        let (h, w) = (16, 8);
        let depth = Map2 { height: h, width: w, data: (0..h * w).map(|i| 2.0 + (i / w) as f32).collect() };
        let mask = InstanceMask { width: w as u32, height: h as u32, data: vec![1; h * w] };
        let p = depth_prior(&depth, &mask, &PriorParams { warp: 0.01, edge_blur_px: 1.0, noise: 0.0 }, 3);
        assert!(p.data.iter().all(|v| v.is_finite()));
        for y in 1..h {
            assert!(p.get(y, 3) < p.get(y - 1, 3), "disparity must fall as depth grows");
        }
    }

    #[test]
    fn scale_and_shift_differ_between_seeds() {
        let depth = Map2 { height: 4, width: 4, data: vec![5.0; 16] };
        let mask = InstanceMask { width: 4, height: 4, data: vec![1; 16] };
        let params = PriorParams { warp: 0.0, edge_blur_px: 0.0, noise: 0.0 };
        let a = depth_prior(&depth, &mask, &params, 1);
        let b = depth_prior(&depth, &mask, &params, 2);
        assert_ne!(a.data[0], b.data[0]);
    }
}
