//! The lifting of one pyramid level, forward and backward: bilinear sampling of every view's
//! feature map at the projected voxel centres, masked mean and variance over the views, and the
//! learned empty feature where no view sees a voxel.
//!
//! The spec is `sslcounter_render::lifting::lift_views_reference` (the row-select lookup of
//! `trilinear_gather` on each map viewed as a one-cell-high volume, then
//! `sslcounter_render::lifting::view_statistics`). Per voxel `n`, with samples `s_v` (`[F]`) and
//! visibility `m_v` of views `v = 0 .. V` (float32, the reference's operation order):
//!
//! - `count = sum_v m_v`, `denom = max(count, 1)`;
//! - `mean = (sum_v s_v m_v) / denom`, `var = (sum_v ((s_v - mean)^2) m_v) / denom`;
//! - the output row `[2 F]` is `[mean, var]` where `count > 0.5`, else the empty feature `e`.
//!
//! The reference blends with `stats * seen + e * (1 - seen)`; the kernel selects instead, which
//! is the same value unless `e` or the statistics hold infinities or NaN.
//!
//! Backward, per seen voxel and channel, with `g_m`, `g_v` the output gradients of the mean and
//! the variance and `a = sum_w m_w (s_w - mean)` (zero up to rounding; kept because the
//! reference's chain rule has it):
//!
//! `d s_v = m_v g_m / denom + 2 m_v (s_v - mean) g_v / denom - 2 a g_v m_v / denom^2`;
//!
//! unseen voxels pass their output gradient to `e` (`d e = sum` over them, in f64, by chunks of
//! [`POINTS_PER_CHUNK`] points in order) and none to the samples. The sample gradients then go
//! through [`trilinear_backward`] view by view (its owner-row sums are deterministic). The
//! sampling points are constant data (the lifting plan): they get no gradient.

use rayon::prelude::*;

use crate::error::{check_len, checked_product, KernelError, Result};
use crate::trilinear::{trilinear_backward, trilinear_forward, VolumeShape};

/// Voxels per parallel work item of the statistics. Results do not depend on it except through
/// the order of the empty feature's gradient sum, which is fixed by it.
pub const POINTS_PER_CHUNK: usize = 512;

/// The shape of one level's lifting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct LiftShape {
    /// Views `V >= 1`.
    pub views: usize,
    /// Voxel centres `N`.
    pub points: usize,
    /// Feature channels `F`.
    pub channels: usize,
    /// Feature-map height `H_l >= 1`.
    pub height: usize,
    /// Feature-map width `W_l >= 1`.
    pub width: usize,
}

impl LiftShape {
    /// One view's map as a one-cell-high channels-last volume `[1, H_l, W_l, F]`.
    fn volume(&self) -> VolumeShape {
        VolumeShape::new(1, self.height, self.width, self.channels)
    }

    fn describe(&self) -> String {
        format!(
            "V={}, N={}, F={}, H={}, W={}",
            self.views, self.points, self.channels, self.height, self.width
        )
    }
}

/// The inputs of one level's lifting (row-major, contiguous).
#[derive(Debug, Clone, Copy)]
pub struct LiftInputs<'a> {
    /// Feature maps `[V, H_l, W_l, F]`, channels last.
    pub features: &'a [f32],
    /// Sampling points `[V, N, 3]`: normalised `(x, y, z)` on the map (`x` along the width, `y`
    /// along the height, `z` ignored: the map is one cell high), border-clamped as in
    /// [`trilinear_forward`].
    pub points: &'a [f32],
    /// Visibility `[V, N]`: 1 where view `v` sees voxel `n`, else 0.
    pub mask: &'a [f32],
    /// The learned feature of voxels no view sees, `[2 F]`.
    pub empty: &'a [f32],
}

/// Gradients of [`lift_forward`].
#[derive(Debug, Clone, PartialEq)]
pub struct LiftGrads {
    /// `d features`, `[V, H_l, W_l, F]`.
    pub features: Vec<f32>,
    /// `d empty`, `[2 F]`.
    pub empty: Vec<f32>,
}

/// Checks every length against `shape`.
fn check_inputs(shape: &LiftShape, inputs: &LiftInputs<'_>) -> Result<()> {
    let LiftShape { views, points, channels, height, width } = *shape;
    if views == 0 || height == 0 || width == 0 {
        return Err(KernelError::Invalid {
            what: "lifting shape",
            detail: format!("{}: at least one view and a non-empty map are needed", shape.describe()),
        });
    }
    let describe = || shape.describe();
    let features = checked_product("lifting shape", &[views, height, width, channels])?;
    check_len("features", inputs.features.len(), features, || format!("[V, H, W, F] with {}", describe()))?;
    let n3 = checked_product("lifting shape", &[views, points, 3])?;
    check_len("points", inputs.points.len(), n3, || format!("[V, N, 3] with {}", describe()))?;
    check_len("mask", inputs.mask.len(), views * points, || format!("[V, N] with {}", describe()))?;
    check_len("empty", inputs.empty.len(), 2 * channels, || format!("[2 F] with {}", describe()))
}

/// Every view's samples, `V` buffers of `[N, F]`.
fn samples(shape: &LiftShape, inputs: &LiftInputs<'_>) -> Result<Vec<Vec<f32>>> {
    let volume = shape.volume();
    let per_view = shape.height * shape.width * shape.channels;
    (0..shape.views)
        .map(|v| {
            let map = &inputs.features[v * per_view..(v + 1) * per_view];
            let points = &inputs.points[v * shape.points * 3..(v + 1) * shape.points * 3];
            trilinear_forward(map, volume, points)
        })
        .collect()
}

/// `(count, denom)` of voxel `n`: `sum_v m_v` and `max(count, 1)`.
#[inline]
fn view_count(mask: &[f32], views: usize, points: usize, n: usize) -> (f32, f32) {
    let count = (0..views).fold(0.0f32, |acc, v| acc + mask[v * points + n]);
    (count, count.max(1.0))
}

/// Writes voxel `n`'s masked mean over the views into `mean` (`[F]`, zeroed).
#[inline]
fn masked_mean(samples: &[Vec<f32>], mask: &[f32], points: usize, n: usize, denom: f32, mean: &mut [f32]) {
    let f = mean.len();
    for (v, s) in samples.iter().enumerate() {
        let m = mask[v * points + n];
        for (acc, x) in mean.iter_mut().zip(&s[n * f..(n + 1) * f]) {
            *acc += x * m;
        }
    }
    for acc in mean.iter_mut() {
        *acc /= denom;
    }
}

/// Writes voxel `n`'s `[mean, var]` into `row` (`[2 F]`, zeroed) from the views' samples.
#[inline]
fn statistics(samples: &[Vec<f32>], mask: &[f32], points: usize, n: usize, denom: f32, row: &mut [f32]) {
    let f = row.len() / 2;
    let (mean, var) = row.split_at_mut(f);
    masked_mean(samples, mask, points, n, denom, mean);
    for (v, s) in samples.iter().enumerate() {
        let m = mask[v * points + n];
        for ((acc, x), mu) in var.iter_mut().zip(&s[n * f..(n + 1) * f]).zip(mean.iter()) {
            let c = x - mu;
            *acc += c * c * m;
        }
    }
    for acc in var.iter_mut() {
        *acc /= denom;
    }
}

/// One level's lifting: `[N, 2 F]`, per voxel the masked mean then the masked variance of the
/// views' samples, or the empty feature where no view sees it (see the module docs).
///
/// Errors: no views, an empty map, a slice whose length does not match `shape`.
pub fn lift_forward(shape: &LiftShape, inputs: &LiftInputs<'_>) -> Result<Vec<f32>> {
    check_inputs(shape, inputs)?;
    let (n, f) = (shape.points, shape.channels);
    let samples = samples(shape, inputs)?;
    let mut out = vec![0.0f32; n * 2 * f];
    if f == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(POINTS_PER_CHUNK * 2 * f).enumerate().for_each(|(chunk, rows)| {
        for (i, row) in rows.chunks_exact_mut(2 * f).enumerate() {
            let p = chunk * POINTS_PER_CHUNK + i;
            let (count, denom) = view_count(inputs.mask, shape.views, n, p);
            if count > 0.5 {
                statistics(&samples, inputs.mask, n, p, denom, row);
            } else {
                row.copy_from_slice(inputs.empty);
            }
        }
    });
    Ok(out)
}

/// Backward of [`lift_forward`] from `grad_out` (`d out`, `[N, 2 F]`): the gradients of the
/// feature maps and of the empty feature (see the module docs for the formulas and the order of
/// the sums). Deterministic: the same bits under any number of threads.
///
/// Errors: those of [`lift_forward`] and a `grad_out` length other than `N 2 F`.
pub fn lift_backward(shape: &LiftShape, inputs: &LiftInputs<'_>, grad_out: &[f32]) -> Result<LiftGrads> {
    check_inputs(shape, inputs)?;
    let (v_count, n, f) = (shape.views, shape.points, shape.channels);
    check_len("grad_out", grad_out.len(), n * 2 * f, || format!("[N, 2 F] with {}", shape.describe()))?;
    let samples = samples(shape, inputs)?;
    if f == 0 {
        return Ok(LiftGrads { features: vec![0.0; inputs.features.len()], empty: Vec::new() });
    }
    // Per chunk of voxels: the sample gradients `[V, chunk, F]` and the chunk's share of `d e`.
    let chunks: Vec<(Vec<f32>, Vec<f64>)> = grad_out
        .par_chunks(POINTS_PER_CHUNK * 2 * f)
        .enumerate()
        .map(|(chunk, grads)| {
            let first = chunk * POINTS_PER_CHUNK;
            let len = grads.len() / (2 * f);
            let mut d_samples = vec![0.0f32; v_count * len * f];
            let mut d_empty = vec![0.0f64; 2 * f];
            let mut mean = vec![0.0f32; f];
            let mut a = vec![0.0f32; f];
            for (i, g) in grads.chunks_exact(2 * f).enumerate() {
                let p = first + i;
                let (count, denom) = view_count(inputs.mask, v_count, n, p);
                if count <= 0.5 {
                    for (acc, x) in d_empty.iter_mut().zip(g) {
                        *acc += f64::from(*x);
                    }
                    continue;
                }
                // The backward needs the mean only (the variance's gradient is in closed form).
                mean.fill(0.0);
                masked_mean(&samples, inputs.mask, n, p, denom, &mut mean);
                let (g_mean, g_var) = g.split_at(f);
                a.fill(0.0);
                for (v, s) in samples.iter().enumerate() {
                    let m = inputs.mask[v * n + p];
                    for ((acc, x), mu) in a.iter_mut().zip(&s[p * f..(p + 1) * f]).zip(&mean) {
                        *acc += (x - mu) * m;
                    }
                }
                for (v, s) in samples.iter().enumerate() {
                    let m = inputs.mask[v * n + p];
                    let out = &mut d_samples[(v * len + i) * f..(v * len + i + 1) * f];
                    let terms = out.iter_mut().zip(&s[p * f..(p + 1) * f]).zip(&mean).zip(g_mean).zip(g_var);
                    for (((((d, x), mu), gm), gv), av) in terms.zip(&a) {
                        let (gm, gv) = (gm / denom, gv / denom);
                        *d = m * gm + 2.0 * m * (x - mu) * gv - 2.0 * av * gv * m / denom;
                    }
                }
            }
            (d_samples, d_empty)
        })
        .collect();
    // Reassemble `[V, N, F]` and sum `d e` over the chunks in order.
    let mut d_samples = vec![vec![0.0f32; n * f]; v_count];
    let mut d_empty = vec![0.0f64; 2 * f];
    for (chunk, (part, part_empty)) in chunks.iter().enumerate() {
        let first = chunk * POINTS_PER_CHUNK;
        let len = part.len() / (v_count * f);
        for (v, view) in d_samples.iter_mut().enumerate() {
            view[first * f..(first + len) * f].copy_from_slice(&part[v * len * f..(v + 1) * len * f]);
        }
        for (acc, x) in d_empty.iter_mut().zip(part_empty) {
            *acc += x;
        }
    }
    let volume = shape.volume();
    let per_view = shape.height * shape.width * f;
    let mut features = Vec::with_capacity(inputs.features.len());
    for (v, d) in d_samples.iter().enumerate() {
        let map = &inputs.features[v * per_view..(v + 1) * per_view];
        let points = &inputs.points[v * n * 3..(v + 1) * n * 3];
        features.extend(trilinear_backward(map, volume, points, d, false)?.volume);
    }
    Ok(LiftGrads { features, empty: d_empty.into_iter().map(|x| x as f32).collect() })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    /// Random inputs with some voxels seen by no view, some points outside the map.
    fn inputs(shape: &LiftShape, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut rng = StdRng::seed_from_u64(seed);
        let LiftShape { views, points, channels, height, width } = *shape;
        let features = (0..views * height * width * channels).map(|_| rng.random_range(-1.0..1.0)).collect();
        let pts = (0..views * points * 3).map(|_| rng.random_range(-1.2f32..1.2)).collect();
        let mask = (0..views * points).map(|_| if rng.random_bool(0.4) { 1.0 } else { 0.0 }).collect();
        let empty = (0..2 * channels).map(|_| rng.random_range(-1.0..1.0)).collect();
        (features, pts, mask, empty)
    }

    /// Bilinear lookup in f64 (the trilinear kernel's conventions on a one-cell-high map).
    fn sample64(map: &[f64], shape: &LiftShape, x: f32, y: f32, c: usize) -> f64 {
        let axis = |u: f32, n: usize| {
            let pos = ((f64::from(u) + 1.0) * n as f64 / 2.0 - 0.5).clamp(0.0, (n - 1) as f64);
            let lo = pos.floor() as usize;
            (lo, (lo + 1).min(n - 1), pos - lo as f64)
        };
        let (x0, x1, fx) = axis(x, shape.width);
        let (y0, y1, fy) = axis(y, shape.height);
        let at = |yy: usize, xx: usize| map[(yy * shape.width + xx) * shape.channels + c];
        at(y0, x0) * (1.0 - fy) * (1.0 - fx)
            + at(y0, x1) * (1.0 - fy) * fx
            + at(y1, x0) * fy * (1.0 - fx)
            + at(y1, x1) * fy * fx
    }

    /// The module docs' formulas in f64: `[N, 2 F]`.
    fn forward64(
        shape: &LiftShape,
        features: &[f64],
        points: &[f32],
        mask: &[f32],
        empty: &[f64],
    ) -> Vec<f64> {
        let LiftShape { views, points: n, channels: f, height, width } = *shape;
        let per_view = height * width * f;
        let mut out = vec![0.0; n * 2 * f];
        for p in 0..n {
            let count: f64 = (0..views).map(|v| f64::from(mask[v * n + p])).sum();
            if count <= 0.5 {
                out[p * 2 * f..(p + 1) * 2 * f].copy_from_slice(empty);
                continue;
            }
            for c in 0..f {
                let s: Vec<f64> = (0..views)
                    .map(|v| {
                        let q = &points[(v * n + p) * 3..];
                        sample64(&features[v * per_view..(v + 1) * per_view], shape, q[0], q[1], c)
                    })
                    .collect();
                let m = |v: usize| f64::from(mask[v * n + p]);
                let mean = (0..views).map(|v| s[v] * m(v)).sum::<f64>() / count;
                let var = (0..views).map(|v| (s[v] - mean).powi(2) * m(v)).sum::<f64>() / count;
                out[p * 2 * f + c] = mean;
                out[p * 2 * f + f + c] = var;
            }
        }
        out
    }

    fn widen(x: &[f32]) -> Vec<f64> {
        x.iter().map(|v| f64::from(*v)).collect()
    }

    #[test]
    fn forward_equals_the_f64_transcription() {
        let shape =
            LiftShape { views: 3, points: 2 * POINTS_PER_CHUNK + 37, channels: 5, height: 6, width: 7 };
        let (features, points, mask, empty) = inputs(&shape, 1);
        let out = lift_forward(
            &shape,
            &LiftInputs { features: &features, points: &points, mask: &mask, empty: &empty },
        )
        .unwrap();
        let reference = forward64(&shape, &widen(&features), &points, &mask, &widen(&empty));
        let unseen = (0..shape.points).filter(|p| (0..3).all(|v| mask[v * shape.points + p] == 0.0)).count();
        assert!(unseen > 10 && unseen < shape.points / 2, "{unseen} unseen voxels");
        for (i, (a, b)) in out.iter().zip(&reference).enumerate() {
            assert!((f64::from(*a) - b).abs() < 1e-5, "entry {i}: {a} vs {b}");
        }
    }

    /// Gradients against central differences of the f64 transcription (exact up to rounding:
    /// the output is quadratic in the features and linear in the empty feature).
    #[test]
    fn backward_equals_finite_differences() {
        let shape = LiftShape { views: 3, points: POINTS_PER_CHUNK + 90, channels: 2, height: 3, width: 5 };
        let (features, points, mask, empty) = inputs(&shape, 2);
        let mut rng = StdRng::seed_from_u64(3);
        let probe: Vec<f32> =
            (0..shape.points * 2 * shape.channels).map(|_| rng.random_range(-1.0..1.0)).collect();
        let inputs = LiftInputs { features: &features, points: &points, mask: &mask, empty: &empty };
        let grads = lift_backward(&shape, &inputs, &probe).unwrap();
        let loss = |f: &[f64], e: &[f64]| -> f64 {
            forward64(&shape, f, &points, &mask, e).iter().zip(&probe).map(|(o, g)| o * f64::from(*g)).sum()
        };
        let (f64s, e64s) = (widen(&features), widen(&empty));
        let h = 1e-4;
        for j in 0..features.len() {
            let (mut plus, mut minus) = (f64s.clone(), f64s.clone());
            plus[j] += h;
            minus[j] -= h;
            let fd = (loss(&plus, &e64s) - loss(&minus, &e64s)) / (2.0 * h);
            assert!(
                (f64::from(grads.features[j]) - fd).abs() < 1e-3 * fd.abs().max(1.0),
                "feature {j}: {} vs {fd}",
                grads.features[j]
            );
        }
        for j in 0..empty.len() {
            let (mut plus, mut minus) = (e64s.clone(), e64s.clone());
            plus[j] += h;
            minus[j] -= h;
            let fd = (loss(&f64s, &plus) - loss(&f64s, &minus)) / (2.0 * h);
            assert!((f64::from(grads.empty[j]) - fd).abs() < 1e-4 * fd.abs().max(1.0), "empty {j}");
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let shape =
            LiftShape { views: 2, points: 3 * POINTS_PER_CHUNK + 5, channels: 4, height: 4, width: 6 };
        let (features, points, mask, empty) = inputs(&shape, 4);
        let probe: Vec<f32> = (0..shape.points * 8).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
        let run = || {
            let inputs = LiftInputs { features: &features, points: &points, mask: &mask, empty: &empty };
            (lift_forward(&shape, &inputs).unwrap(), lift_backward(&shape, &inputs, &probe).unwrap())
        };
        let first = run();
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            assert_eq!(first, pool.install(run), "{threads} threads");
        }
    }

    #[test]
    fn lengths_and_shapes_are_checked() {
        let shape = LiftShape { views: 2, points: 4, channels: 3, height: 2, width: 2 };
        let (features, points, mask, empty) = inputs(&shape, 5);
        let ok = LiftInputs { features: &features, points: &points, mask: &mask, empty: &empty };
        assert!(lift_forward(&shape, &ok).is_ok());
        let short = LiftInputs { mask: &mask[1..], ..ok };
        assert!(matches!(lift_forward(&shape, &short), Err(KernelError::Length { what: "mask", .. })));
        let no_views = LiftShape { views: 0, ..shape };
        assert!(matches!(lift_forward(&no_views, &ok), Err(KernelError::Invalid { .. })));
        assert!(matches!(
            lift_backward(&shape, &ok, &[0.0; 3]),
            Err(KernelError::Length { what: "grad_out", .. })
        ));
        // No channels: empty rows, zero feature gradient.
        let none = LiftShape { channels: 0, ..shape };
        let z = LiftInputs { features: &[], points: &points, mask: &mask, empty: &[] };
        assert!(lift_forward(&none, &z).unwrap().is_empty());
        assert!(lift_backward(&none, &z, &[]).unwrap().features.is_empty());
    }
}
