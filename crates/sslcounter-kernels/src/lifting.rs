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
//! [`POINTS_PER_CHUNK`] points in order) and none to the samples. Each sample gradient goes to
//! its view's map as the adjoint of the bilinear lookup (`d s_v` times each corner's weight, to
//! that corner), scattered by work items of [`SCATTER_POINTS`] voxels into map-sized buffers of
//! their own, which are then summed in item order: a map is small (a few hundred KiB at the
//! `small` size) against the voxels that sample it, so the buffers stay in cache and the voxels
//! are read once, in order. The split depends on the shape alone, so any number of threads gives
//! the same bits. The sampling points are constant data (the lifting plan): they get no gradient.
//!
//! [`lift_pyramid_forward`] and [`lift_pyramid_backward`] run every level of a pyramid (the same
//! voxels, each level its own maps, points and mask) in one pass over the voxels, with the output
//! channels first (`[sum_l 2 F_l, N]`, the layout the model's volume network reads) and the same
//! bits as the per-level functions: each work item computes its voxel rows into a small buffer
//! and writes each channel's run of values into its output row (and the backward reads each
//! channel's run into such a buffer), so that every store and load stream is sequential.
//!
//! Why not [`crate::trilinear::trilinear_backward`] per view (the kernel before): its owner-row
//! gather sorts the points by map row and revisits each voxel's gradient out of order; it
//! measured slower than the scatter, most at the largest grid (docs/performance.md, "Per-voxel
//! sampling"; the `[V, N, F]` intermediates, 9 MiB per view at 96 x 96 x 8 voxels, leaving the
//! cache is the likely cause, not measured).

use rayon::prelude::*;

use crate::error::{check_len, checked_product, KernelError, Result};
use crate::trilinear::{lookup_point, point_axes, scatter_point, Axis, VolumeShape};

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

/// Voxels per work item of the backward pass's gradient scatter: each item adds its voxels'
/// sample gradients into a zeroed map-sized buffer of its own, and the buffers are summed in item
/// order, so the split (which depends on the shape alone, see [`scatter_points`]) fixes every
/// sum's order whatever the number of threads. A multiple of [`POINTS_PER_CHUNK`].
pub const SCATTER_POINTS: usize = 4 * POINTS_PER_CHUNK;

/// The most values the backward's per-item map buffers may hold together (64 MiB of `f32`):
/// with large maps the items grow (fewer, longer) to stay within it.
pub const SCATTER_BUDGET: usize = 16 << 20;

/// Voxels per work item of the backward scatter for `points` voxels and maps of `maps_len`
/// values (`V H_l W_l F`): [`SCATTER_POINTS`], or more when that many items' buffers would pass
/// [`SCATTER_BUDGET`]; always a multiple of [`POINTS_PER_CHUNK`].
fn scatter_points(points: usize, maps_len: usize) -> usize {
    let wanted = points.div_ceil(SCATTER_POINTS).max(1);
    let items = wanted.min((SCATTER_BUDGET / maps_len.max(1)).max(1));
    points.div_ceil(items).div_ceil(POINTS_PER_CHUNK).max(1) * POINTS_PER_CHUNK
}

/// The views' maps and sampling points of one level, read voxel by voxel.
struct Maps<'a> {
    shape: LiftShape,
    volume: VolumeShape,
    inputs: &'a LiftInputs<'a>,
}

impl<'a> Maps<'a> {
    fn new(shape: &LiftShape, inputs: &'a LiftInputs<'a>) -> Self {
        Self { shape: *shape, volume: shape.volume(), inputs }
    }

    /// Values in one view's map, `H_l W_l F`.
    fn per_view(&self) -> usize {
        self.shape.height * self.shape.width * self.shape.channels
    }

    /// View `v`'s map, `[H_l, W_l, F]`.
    fn map(&self, v: usize) -> &'a [f32] {
        let len = self.per_view();
        &self.inputs.features[v * len..(v + 1) * len]
    }

    /// The map corners of voxel `n` in view `v`.
    #[inline]
    fn axes(&self, v: usize, n: usize) -> [Axis; 3] {
        point_axes(&self.inputs.points[(v * self.shape.points + n) * 3..][..3], &self.volume)
    }

    /// Voxel `n`'s visibility in every view into `m` (`[V]`); returns `(count, denom)`:
    /// `sum_v m_v` and `max(count, 1)`.
    #[inline]
    fn visibility(&self, n: usize, m: &mut [f32]) -> (f32, f32) {
        let mut count = 0.0f32;
        for (v, m) in m.iter_mut().enumerate() {
            *m = self.inputs.mask[v * self.shape.points + n];
            count += *m;
        }
        (count, count.max(1.0))
    }

    /// Voxel `n`'s sample in every view into `samples` (`[V, F]`): the trilinear kernel's
    /// lookup of the view's map as a one-cell-high volume.
    #[inline]
    fn sample(&self, n: usize, samples: &mut [f32]) {
        let f = self.shape.channels;
        for (v, s) in samples.chunks_exact_mut(f).enumerate() {
            lookup_point(self.map(v), &self.volume, &self.axes(v, n), s);
        }
    }
}

/// Writes the masked mean over the views of `samples` (`[V, F]`, visibility `m`, `[V]`) into
/// `mean` (`[F]`).
#[inline]
fn masked_mean(samples: &[f32], m: &[f32], denom: f32, mean: &mut [f32]) {
    mean.fill(0.0);
    for (s, m) in samples.chunks_exact(mean.len()).zip(m) {
        for (acc, x) in mean.iter_mut().zip(s) {
            *acc += x * m;
        }
    }
    for acc in mean.iter_mut() {
        *acc /= denom;
    }
}

/// Writes `[mean, var]` of `samples` (`[V, F]`, visibility `m`) into `row` (`[2 F]`).
#[inline]
fn statistics(samples: &[f32], m: &[f32], denom: f32, row: &mut [f32]) {
    let f = row.len() / 2;
    let (mean, var) = row.split_at_mut(f);
    masked_mean(samples, m, denom, mean);
    var.fill(0.0);
    for (s, m) in samples.chunks_exact(f).zip(m) {
        for ((acc, x), mu) in var.iter_mut().zip(s).zip(mean.iter()) {
            let c = x - mu;
            *acc += c * c * m;
        }
    }
    for acc in var.iter_mut() {
        *acc /= denom;
    }
}

/// Voxel `p`'s output row (`[2 F]`) into `row`: `[mean, var]` of its views' samples if a view
/// sees it, else the empty feature. `samples` (`[V, F]`) and `m` (`[V]`) are scratch.
#[inline]
fn voxel_row(maps: &Maps<'_>, p: usize, samples: &mut [f32], m: &mut [f32], row: &mut [f32]) {
    let (count, denom) = maps.visibility(p, m);
    if count > 0.5 {
        maps.sample(p, samples);
        statistics(samples, m, denom, row);
    } else {
        row.copy_from_slice(maps.inputs.empty);
    }
}

/// One level's lifting: `[N, 2 F]`, per voxel the masked mean then the masked variance of the
/// views' samples, or the empty feature where no view sees it (see the module docs). Each voxel
/// samples the views' maps itself (a map is small and stays in cache), so no `[V, N, F]`
/// intermediate is written.
///
/// Errors: no views, an empty map, a slice whose length does not match `shape`.
pub fn lift_forward(shape: &LiftShape, inputs: &LiftInputs<'_>) -> Result<Vec<f32>> {
    check_inputs(shape, inputs)?;
    let (v_count, n, f) = (shape.views, shape.points, shape.channels);
    let mut out = vec![0.0f32; n * 2 * f];
    if f == 0 {
        return Ok(out);
    }
    let maps = Maps::new(shape, inputs);
    out.par_chunks_mut(POINTS_PER_CHUNK * 2 * f).enumerate().for_each(|(chunk, rows)| {
        let (mut samples, mut m) = (vec![0.0f32; v_count * f], vec![0.0f32; v_count]);
        for (i, row) in rows.chunks_exact_mut(2 * f).enumerate() {
            voxel_row(&maps, chunk * POINTS_PER_CHUNK + i, &mut samples, &mut m, row);
        }
    });
    Ok(out)
}

/// One level of a pyramid lifting: its shape and inputs. Every level of a pyramid has the same
/// voxels (`points`); views, channels and map sizes may differ.
#[derive(Debug, Clone, Copy)]
pub struct LiftLevel<'a> {
    /// The level's shape.
    pub shape: LiftShape,
    /// The level's maps, points, mask and empty feature.
    pub inputs: LiftInputs<'a>,
}

/// Checks every level and that they share the voxels; returns `(N, R)`: the voxels and the
/// output rows `R = sum_l 2 F_l`.
fn check_pyramid(levels: &[LiftLevel<'_>]) -> Result<(usize, usize)> {
    let first = levels
        .first()
        .ok_or_else(|| KernelError::Invalid { what: "pyramid lifting", detail: "no levels".to_string() })?;
    let n = first.shape.points;
    let mut rows = 0usize;
    for (l, level) in levels.iter().enumerate() {
        check_inputs(&level.shape, &level.inputs)?;
        if level.shape.points != n {
            return Err(KernelError::Invalid {
                what: "pyramid lifting",
                detail: format!("level {l} has {} voxels, level 0 has {n}", level.shape.points),
            });
        }
        rows = rows.checked_add(2 * level.shape.channels).ok_or_else(|| KernelError::Invalid {
            what: "pyramid lifting",
            detail: "the output rows overflow usize".to_string(),
        })?;
    }
    checked_product("pyramid lifting", &[rows, n])?;
    Ok((n, rows))
}

/// Every level's lifting in one pass, channels first: `[R, N]` with `R = sum_l 2 F_l`, level
/// `l`'s mean and variance of voxel `n` in rows `r_l .. r_l + 2 F_l` of column `n` (`r_l = sum_{k
/// < l} 2 F_k`). The layout the model's convolutions read (`[1, 2 F L, Z, Y, X]`), so that no
/// concatenation and transposition of the levels' `[N, 2 F]` outputs is needed. Each value is
/// the bits of [`lift_forward`]'s (the same per-voxel code).
///
/// Errors: no levels, levels with different voxel counts, and those of [`lift_forward`].
pub fn lift_pyramid_forward(levels: &[LiftLevel<'_>]) -> Result<Vec<f32>> {
    let (n, rows) = check_pyramid(levels)?;
    let mut out = vec![0.0f32; rows * n];
    if n == 0 || rows == 0 {
        return Ok(out);
    }
    // Each work item owns the columns of `POINTS_PER_CHUNK` voxels in every row.
    let mut tiles: Vec<Vec<&mut [f32]>> =
        (0..n.div_ceil(POINTS_PER_CHUNK)).map(|_| Vec::with_capacity(rows)).collect();
    for row in out.chunks_exact_mut(n) {
        for (tile, part) in tiles.iter_mut().zip(row.chunks_mut(POINTS_PER_CHUNK)) {
            tile.push(part);
        }
    }
    let maps: Vec<Maps<'_>> = levels.iter().map(|level| Maps::new(&level.shape, &level.inputs)).collect();
    tiles.into_par_iter().enumerate().for_each(|(chunk, mut columns)| {
        let (mut first_row, mut tile) = (0, Vec::new());
        for maps in &maps {
            let (v_count, f) = (maps.shape.views, maps.shape.channels);
            let (mut samples, mut m) = (vec![0.0f32; v_count * f], vec![0.0f32; v_count]);
            let level_rows = &mut columns[first_row..first_row + 2 * f];
            let len = level_rows.first().map_or(0, |r| r.len());
            // The chunk's rows `[len, 2 F]` first, then each channel's run of `len` values into
            // its output row: every store stream is sequential.
            tile.resize(len * 2 * f, 0.0);
            for (i, row) in tile.chunks_exact_mut(2 * f).enumerate() {
                voxel_row(maps, chunk * POINTS_PER_CHUNK + i, &mut samples, &mut m, row);
            }
            for (c, column) in level_rows.iter_mut().enumerate() {
                for (out, row) in column.iter_mut().zip(tile.chunks_exact(2 * f)) {
                    *out = row[c];
                }
            }
            first_row += 2 * f;
        }
    });
    Ok(out)
}

/// Where a level's output gradient is read from, a chunk of voxels at a time.
#[derive(Clone, Copy)]
enum GradSource<'a> {
    /// `[N, 2 F]`, voxel rows ([`lift_backward`]).
    Rows(&'a [f32]),
    /// Rows `first_row .. first_row + 2 F` of a channels-first `[R, N]`
    /// ([`lift_pyramid_backward`]).
    Columns { grad: &'a [f32], first_row: usize, points: usize },
}

impl GradSource<'_> {
    /// The output gradients `[len, 2 F]` of voxels `first .. first + len` (`tile` holds them
    /// where they are strided: each channel's run of `len` values is read in order).
    #[inline]
    fn chunk<'b>(&'b self, first: usize, len: usize, width: usize, tile: &'b mut Vec<f32>) -> &'b [f32] {
        match *self {
            GradSource::Rows(grad) => &grad[first * width..(first + len) * width],
            GradSource::Columns { grad, first_row, points } => {
                tile.resize(len * width, 0.0);
                for c in 0..width {
                    let run = &grad[(first_row + c) * points + first..][..len];
                    for (row, g) in tile.chunks_exact_mut(width).zip(run) {
                        row[c] = *g;
                    }
                }
                tile
            }
        }
    }
}

/// The backward of one level from its output gradient (see [`lift_backward`]).
fn level_backward(maps: &Maps<'_>, grad: GradSource<'_>) -> LiftGrads {
    let (v_count, n, f) = (maps.shape.views, maps.shape.points, maps.shape.channels);
    let maps_len = maps.inputs.features.len();
    if f == 0 {
        return LiftGrads { features: vec![0.0; maps_len], empty: Vec::new() };
    }
    let item_points = scatter_points(n, maps_len);
    // Per work item: its voxels' share of `d features` (`[V, H_l, W_l, F]`) and its
    // `POINTS_PER_CHUNK`-voxel chunks' shares of `d e` (`[chunks, 2 F]`).
    let items: Vec<(Vec<f32>, Vec<f64>)> = (0..n.div_ceil(item_points))
        .into_par_iter()
        .map(|item| {
            let first = item * item_points;
            let len = item_points.min(n - first);
            let mut d_maps = vec![0.0f32; maps_len];
            let mut d_empty = Vec::with_capacity(len.div_ceil(POINTS_PER_CHUNK) * 2 * f);
            let (mut samples, mut d_samples) = (vec![0.0f32; v_count * f], vec![0.0f32; v_count * f]);
            let (mut m, mut mean, mut a) = (vec![0.0f32; v_count], vec![0.0f32; f], vec![0.0f32; f]);
            let mut tile = Vec::new();
            for chunk_first in (first..first + len).step_by(POINTS_PER_CHUNK) {
                let mut chunk_empty = vec![0.0f64; 2 * f];
                let chunk_len = POINTS_PER_CHUNK.min(first + len - chunk_first);
                let grads = grad.chunk(chunk_first, chunk_len, 2 * f, &mut tile);
                for (p, g) in (chunk_first..).zip(grads.chunks_exact(2 * f)) {
                    let (count, denom) = maps.visibility(p, &mut m);
                    if count <= 0.5 {
                        for (acc, x) in chunk_empty.iter_mut().zip(g) {
                            *acc += f64::from(*x);
                        }
                        continue;
                    }
                    // The backward needs the mean only (the variance's gradient is in closed
                    // form).
                    maps.sample(p, &mut samples);
                    masked_mean(&samples, &m, denom, &mut mean);
                    let (g_mean, g_var) = g.split_at(f);
                    a.fill(0.0);
                    for (s, m) in samples.chunks_exact(f).zip(&m) {
                        for ((acc, x), mu) in a.iter_mut().zip(s).zip(&mean) {
                            *acc += (x - mu) * m;
                        }
                    }
                    let views = samples.chunks_exact(f).zip(d_samples.chunks_exact_mut(f)).zip(&m);
                    for (v, ((s, out), &m)) in views.enumerate() {
                        if m == 0.0 {
                            // Its sample gradient is zero: nothing to scatter.
                            continue;
                        }
                        let terms = out.iter_mut().zip(s).zip(&mean).zip(g_mean).zip(g_var);
                        for (((((d, x), mu), gm), gv), av) in terms.zip(&a) {
                            let (gm, gv) = (gm / denom, gv / denom);
                            *d = m * gm + 2.0 * m * (x - mu) * gv - 2.0 * av * gv * m / denom;
                        }
                        let len = maps.per_view();
                        scatter_point(
                            &maps.volume,
                            &maps.axes(v, p),
                            out,
                            &mut d_maps[v * len..(v + 1) * len],
                        );
                    }
                }
                d_empty.extend(chunk_empty);
            }
            (d_maps, d_empty)
        })
        .collect();
    // Sum the items' map gradients in item order (in parallel over blocks of the maps; the block
    // size only splits the work), and `d e` over the chunks in order.
    let mut features = vec![0.0f32; maps_len];
    features.par_chunks_mut(POINTS_PER_CHUNK * f).enumerate().for_each(|(block, out)| {
        let at = block * POINTS_PER_CHUNK * f;
        for (item, _) in &items {
            for (acc, x) in out.iter_mut().zip(&item[at..]) {
                *acc += x;
            }
        }
    });
    let mut d_empty = vec![0.0f64; 2 * f];
    for part in items.iter().flat_map(|(_, e)| e.chunks_exact(2 * f)) {
        for (acc, x) in d_empty.iter_mut().zip(part) {
            *acc += x;
        }
    }
    LiftGrads { features, empty: d_empty.into_iter().map(|x| x as f32).collect() }
}

/// Backward of [`lift_forward`] from `grad_out` (`d out`, `[N, 2 F]`): the gradients of the
/// feature maps and of the empty feature (see the module docs for the formulas and the order of
/// the sums). Deterministic: the same bits under any number of threads.
///
/// Errors: those of [`lift_forward`] and a `grad_out` length other than `N 2 F`.
pub fn lift_backward(shape: &LiftShape, inputs: &LiftInputs<'_>, grad_out: &[f32]) -> Result<LiftGrads> {
    check_inputs(shape, inputs)?;
    let (n, f) = (shape.points, shape.channels);
    check_len("grad_out", grad_out.len(), n * 2 * f, || format!("[N, 2 F] with {}", shape.describe()))?;
    Ok(level_backward(&Maps::new(shape, inputs), GradSource::Rows(grad_out)))
}

/// Backward of [`lift_pyramid_forward`] from `grad_out` (`[R, N]`, channels first): each level's
/// gradients, the bits of [`lift_backward`] on that level's rows of `grad_out` transposed to
/// `[N, 2 F_l]`.
///
/// Errors: those of [`lift_pyramid_forward`] and a `grad_out` length other than `R N`.
pub fn lift_pyramid_backward(levels: &[LiftLevel<'_>], grad_out: &[f32]) -> Result<Vec<LiftGrads>> {
    let (n, rows) = check_pyramid(levels)?;
    check_len("grad_out", grad_out.len(), rows * n, || format!("[R, N] with R={rows}, N={n}"))?;
    let mut first_row = 0;
    Ok(levels
        .iter()
        .map(|level| {
            let source = GradSource::Columns { grad: grad_out, first_row, points: n };
            first_row += 2 * level.shape.channels;
            level_backward(&Maps::new(&level.shape, &level.inputs), source)
        })
        .collect())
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

    /// The corners `(lo, hi)` and the fraction towards `hi` of coordinate `u` on an axis of `n`
    /// cells, in f64 (the trilinear kernel's conventions).
    fn axis64(u: f32, n: usize) -> (usize, usize, f64) {
        let pos = ((f64::from(u) + 1.0) * n as f64 / 2.0 - 0.5).clamp(0.0, (n - 1) as f64);
        let lo = pos.floor() as usize;
        (lo, (lo + 1).min(n - 1), pos - lo as f64)
    }

    /// The four corners `(y, x)` of map point `(x, y)` with their bilinear weights, in f64.
    fn corners64(shape: &LiftShape, x: f32, y: f32) -> [((usize, usize), f64); 4] {
        let (x0, x1, fx) = axis64(x, shape.width);
        let (y0, y1, fy) = axis64(y, shape.height);
        [
            ((y0, x0), (1.0 - fy) * (1.0 - fx)),
            ((y0, x1), (1.0 - fy) * fx),
            ((y1, x0), fy * (1.0 - fx)),
            ((y1, x1), fy * fx),
        ]
    }

    /// Channel `c` of voxel `p`'s sample in every view, in f64: `[V]`.
    fn samples64(shape: &LiftShape, features: &[f64], points: &[f32], p: usize, c: usize) -> Vec<f64> {
        let LiftShape { views, points: n, channels: f, height, width } = *shape;
        let per_view = height * width * f;
        (0..views)
            .map(|v| {
                let q = &points[(v * n + p) * 3..];
                let map = &features[v * per_view..(v + 1) * per_view];
                corners64(shape, q[0], q[1])
                    .iter()
                    .map(|&((yy, xx), w)| map[(yy * width + xx) * f + c] * w)
                    .sum()
            })
            .collect()
    }

    /// The module docs' formulas in f64: `[N, 2 F]`.
    fn forward64(
        shape: &LiftShape,
        features: &[f64],
        points: &[f32],
        mask: &[f32],
        empty: &[f64],
    ) -> Vec<f64> {
        let LiftShape { views, points: n, channels: f, .. } = *shape;
        let mut out = vec![0.0; n * 2 * f];
        for p in 0..n {
            let count: f64 = (0..views).map(|v| f64::from(mask[v * n + p])).sum();
            if count <= 0.5 {
                out[p * 2 * f..(p + 1) * 2 * f].copy_from_slice(empty);
                continue;
            }
            for c in 0..f {
                let s = samples64(shape, features, points, p, c);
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

    /// The per-voxel samples are the trilinear kernel's lookups, bit for bit: the forward equals
    /// `trilinear_forward` per view followed by the statistics in the module docs' order.
    #[test]
    fn forward_is_the_trilinear_kernel_then_the_statistics_bit_for_bit() {
        let shape = LiftShape { views: 3, points: POINTS_PER_CHUNK + 300, channels: 6, height: 5, width: 9 };
        let (features, points, mask, empty) = inputs(&shape, 8);
        let inputs = LiftInputs { features: &features, points: &points, mask: &mask, empty: &empty };
        let out = lift_forward(&shape, &inputs).unwrap();
        let LiftShape { views, points: n, channels: f, height, width } = shape;
        let per_view = height * width * f;
        let samples: Vec<Vec<f32>> = (0..views)
            .map(|v| {
                let map = &features[v * per_view..(v + 1) * per_view];
                let pts = &points[v * n * 3..(v + 1) * n * 3];
                crate::trilinear::trilinear_forward(map, shape.volume(), pts).unwrap()
            })
            .collect();
        for p in 0..n {
            let m: Vec<f32> = (0..views).map(|v| mask[v * n + p]).collect();
            let count = m.iter().fold(0.0f32, |acc, x| acc + x);
            let mut row = vec![0.0f32; 2 * f];
            if count > 0.5 {
                let s: Vec<f32> = samples.iter().flat_map(|s| s[p * f..(p + 1) * f].to_vec()).collect();
                statistics(&s, &m, count.max(1.0), &mut row);
            } else {
                row.copy_from_slice(&empty);
            }
            assert_eq!(&out[p * 2 * f..(p + 1) * 2 * f], &row[..], "voxel {p}");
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

    /// The backward's formulas in f64 (`d features`, `[V, H, W, F]`): each seen voxel's sample
    /// gradients, times the bilinear weights, added to the four corners of each view's map.
    fn backward64(
        shape: &LiftShape,
        features: &[f64],
        points: &[f32],
        mask: &[f32],
        grad: &[f32],
    ) -> Vec<f64> {
        let LiftShape { views, points: n, channels: f, height, width } = *shape;
        let per_view = height * width * f;
        let mut d = vec![0.0; features.len()];
        for p in 0..n {
            let m = |v: usize| f64::from(mask[v * n + p]);
            let count: f64 = (0..views).map(m).sum();
            if count <= 0.5 {
                continue;
            }
            for c in 0..f {
                let s = samples64(shape, features, points, p, c);
                let mean = (0..views).map(|v| s[v] * m(v)).sum::<f64>() / count;
                let (gm, gv) = (f64::from(grad[p * 2 * f + c]), f64::from(grad[p * 2 * f + f + c]));
                for v in 0..views {
                    let ds = m(v) * gm / count + 2.0 * m(v) * (s[v] - mean) * gv / count;
                    let q = &points[(v * n + p) * 3..];
                    for ((yy, xx), w) in corners64(shape, q[0], q[1]) {
                        d[v * per_view + (yy * width + xx) * f + c] += ds * w;
                    }
                }
            }
        }
        d
    }

    /// Many scatter items (and, with a small map, their buffers summed in order): the backward
    /// still equals the f64 formulas.
    #[test]
    fn backward_over_many_scatter_items_equals_the_f64_formulas() {
        let shape = LiftShape { views: 3, points: 3 * SCATTER_POINTS + 77, channels: 3, height: 5, width: 6 };
        assert!(scatter_points(shape.points, shape.views * 5 * 6 * 3) == SCATTER_POINTS);
        let (features, points, mask, empty) = inputs(&shape, 6);
        let mut rng = StdRng::seed_from_u64(7);
        let probe: Vec<f32> =
            (0..shape.points * 2 * shape.channels).map(|_| rng.random_range(-1.0..1.0)).collect();
        let inputs = LiftInputs { features: &features, points: &points, mask: &mask, empty: &empty };
        let grads = lift_backward(&shape, &inputs, &probe).unwrap();
        let reference = backward64(&shape, &widen(&features), &points, &mask, &probe);
        for (j, (a, b)) in grads.features.iter().zip(&reference).enumerate() {
            assert!((f64::from(*a) - b).abs() < 1e-4 * b.abs().max(1.0), "feature {j}: {a} vs {b}");
        }
    }

    #[test]
    fn scatter_items_grow_to_keep_their_buffers_within_the_budget() {
        // Small maps: the default item size, or one item for fewer voxels.
        assert_eq!(scatter_points(10 * SCATTER_POINTS, 1000), SCATTER_POINTS);
        assert_eq!(scatter_points(100, 1000), POINTS_PER_CHUNK);
        // Maps of a quarter of the budget: at most four items, each a whole number of chunks.
        let n = 100 * SCATTER_POINTS + 3;
        let size = scatter_points(n, SCATTER_BUDGET / 4);
        assert_eq!(size % POINTS_PER_CHUNK, 0);
        assert!(n.div_ceil(size) <= 4 && size < n, "{size}");
        // Maps past the budget: one item.
        assert!(scatter_points(n, 2 * SCATTER_BUDGET) >= n);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let shape = LiftShape { views: 2, points: 2 * SCATTER_POINTS + 5, channels: 4, height: 4, width: 6 };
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

    /// Three levels of different channels and map sizes over one set of voxels.
    fn pyramid_shapes() -> [LiftShape; 3] {
        let n = 2 * POINTS_PER_CHUNK + 41;
        [
            LiftShape { views: 3, points: n, channels: 4, height: 6, width: 8 },
            LiftShape { views: 3, points: n, channels: 2, height: 3, width: 4 },
            LiftShape { views: 2, points: n, channels: 3, height: 1, width: 2 },
        ]
    }

    /// The pyramid's forward is each level's `lift_forward` transposed into its rows, and its
    /// backward each level's `lift_backward` on its rows transposed back, bit for bit.
    #[test]
    fn pyramid_equals_the_levels_transposed_bit_for_bit() {
        let shapes = pyramid_shapes();
        let data: Vec<_> = shapes.iter().enumerate().map(|(l, s)| inputs(s, 20 + l as u64)).collect();
        let levels: Vec<LiftLevel<'_>> = shapes
            .iter()
            .zip(&data)
            .map(|(shape, (f, p, m, e))| LiftLevel {
                shape: *shape,
                inputs: LiftInputs { features: f, points: p, mask: m, empty: e },
            })
            .collect();
        let n = shapes[0].points;
        let rows: usize = shapes.iter().map(|s| 2 * s.channels).sum();
        let out = lift_pyramid_forward(&levels).unwrap();
        assert_eq!(out.len(), rows * n);
        let probe: Vec<f32> = (0..rows * n).map(|i| ((i * 7919) % 17) as f32 / 4.0 - 2.0).collect();
        let grads = lift_pyramid_backward(&levels, &probe).unwrap();
        let mut first_row = 0;
        for (l, level) in levels.iter().enumerate() {
            let c = 2 * level.shape.channels;
            let single = lift_forward(&level.shape, &level.inputs).unwrap(); // [N, 2 F]
            let transposed: Vec<f32> =
                (0..c).flat_map(|r| (0..n).map(move |p| (r, p))).map(|(r, p)| single[p * c + r]).collect();
            assert_eq!(&out[first_row * n..(first_row + c) * n], &transposed[..], "level {l} forward");
            let g: Vec<f32> = (0..n * c).map(|i| probe[(first_row + i % c) * n + i / c]).collect();
            assert_eq!(
                grads[l],
                lift_backward(&level.shape, &level.inputs, &g).unwrap(),
                "level {l} backward"
            );
            first_row += c;
        }
        // Some voxels of the first level are unseen, so its empty feature gets a gradient.
        assert!(grads[0].empty.iter().any(|x| *x != 0.0));
        // The same bits under any number of threads.
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let again = pool.install(|| {
                (lift_pyramid_forward(&levels).unwrap(), lift_pyramid_backward(&levels, &probe).unwrap())
            });
            assert_eq!((out.clone(), grads.clone()), again, "{threads} threads");
        }
    }

    #[test]
    fn pyramid_levels_must_share_the_voxels() {
        let shapes = pyramid_shapes();
        let (f0, p0, m0, e0) = inputs(&shapes[0], 1);
        let other = LiftShape { points: 5, ..shapes[1] };
        let (f1, p1, m1, e1) = inputs(&other, 2);
        let levels = [
            LiftLevel {
                shape: shapes[0],
                inputs: LiftInputs { features: &f0, points: &p0, mask: &m0, empty: &e0 },
            },
            LiftLevel {
                shape: other,
                inputs: LiftInputs { features: &f1, points: &p1, mask: &m1, empty: &e1 },
            },
        ];
        let err = lift_pyramid_forward(&levels).unwrap_err();
        assert!(err.to_string().contains("level 1 has 5 voxels"), "{err}");
        assert!(matches!(lift_pyramid_forward(&[]), Err(KernelError::Invalid { .. })));
        assert!(matches!(
            lift_pyramid_backward(&levels[..1], &[0.0; 3]),
            Err(KernelError::Length { what: "grad_out", .. })
        ));
        // A level's own lengths are checked as in `lift_forward`.
        let short = [LiftLevel { inputs: LiftInputs { mask: &m0[1..], ..levels[0].inputs }, ..levels[0] }];
        assert!(matches!(lift_pyramid_forward(&short), Err(KernelError::Length { what: "mask", .. })));
        // No voxels: an empty output, zero gradients.
        let none = LiftShape { points: 0, ..shapes[0] };
        let level =
            [LiftLevel { shape: none, inputs: LiftInputs { points: &[], mask: &[], ..levels[0].inputs } }];
        assert!(lift_pyramid_forward(&level).unwrap().is_empty());
        let g = lift_pyramid_backward(&level, &[]).unwrap();
        assert!(g[0].features.iter().all(|x| *x == 0.0) && g[0].empty.iter().all(|x| *x == 0.0));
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
