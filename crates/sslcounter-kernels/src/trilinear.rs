//! Trilinear sampling of a channels-last feature volume at normalised points, forward and
//! backward.
//!
//! The spec is `sslcounter_render::trilinear::trilinear_gather` (and its helper `axis_corners`);
//! see the crate docs for the shapes and the points where a choice had to be made.
//!
//! Per axis with `n` cells and normalised coordinate `u` (float32, the reference's operation
//! order):
//! - `n == 1`: one corner, index 0, weight 1; the coordinate is not read and gets no gradient;
//! - `n >= 2`: `pos = (u + 1) (n / 2) - 0.5`, NaN replaced by 0, clamped to `[0, n - 1]`;
//!   `lo = floor(pos)`, `hi = min(lo + 1, n - 1)`, `frac = pos - lo`; corners `lo` (weight
//!   `1 - frac`) and `hi` (weight `frac`).
//!
//! The value is `sum` over the corners in the order z-major, then y, then x (lower corner
//! first) of `corner * ((w_z w_y) w_x)`, accumulated in that order, which is how the reference
//! adds its row selects (a missing weight of a single-cell axis is 1, which is exact).

use rayon::prelude::*;

use crate::error::{check_len, checked_product, KernelError, Result};

/// Points per parallel work item of the forward pass and of the per-point part of the backward
/// pass. Results do not depend on it (each point is computed on its own).
pub const POINTS_PER_CHUNK: usize = 512;

/// `(z, y)` rows of the volume gradient per parallel work item of the backward pass. Results do
/// not depend on it: every voxel's gradient is summed in an order fixed by the data alone (see
/// [`trilinear_backward`]).
pub const ROWS_PER_TASK: usize = 4;

/// Lanes of the partial sums of [`dot`] (a fixed number, so the rounding does not depend on the
/// machine's vector width).
const DOT_LANES: usize = 8;

/// The shape of a channels-last volume `[Z, Y, X, C]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct VolumeShape {
    /// Cells along z (height), `Z >= 1`.
    pub z: usize,
    /// Cells along y, `Y >= 1`.
    pub y: usize,
    /// Cells along x, `X >= 1`.
    pub x: usize,
    /// Channels `C` (may be 0).
    pub channels: usize,
}

impl VolumeShape {
    /// `[Z, Y, X, C]`.
    pub fn new(z: usize, y: usize, x: usize, channels: usize) -> Self {
        Self { z, y, x, channels }
    }

    /// Checks the axes and returns the number of values `Z Y X C`.
    fn validate(&self) -> Result<usize> {
        if self.z == 0 || self.y == 0 || self.x == 0 {
            return Err(KernelError::Invalid {
                what: "volume shape",
                detail: format!("{self:?}: every spatial axis needs at least one cell"),
            });
        }
        checked_product("volume shape", &[self.z, self.y, self.x, self.channels])
    }

    fn describe(&self) -> String {
        format!("[Z={}, Y={}, X={}, C={}]", self.z, self.y, self.x, self.channels)
    }
}

/// The corners of one axis of one point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Axis {
    /// Lower corner index.
    lo: usize,
    /// Upper corner index, `min(lo + 1, n - 1)`.
    hi: usize,
    /// Fraction towards the upper corner, in `[0, 1)`.
    frac: f32,
    /// `d frac / d u`: `n / 2` where the clamp lets the gradient through, 0 where it clamps
    /// (strictly outside `[0, n - 1]`), where the coordinate is NaN, and on single-cell axes.
    dfrac_du: f32,
    /// Whether the axis has two corners (`n >= 2`).
    two: bool,
}

impl Axis {
    /// The corners of normalised coordinate `u` on an axis of `n >= 1` cells.
    #[inline]
    fn new(u: f32, n: usize) -> Self {
        if n == 1 {
            return Self { lo: 0, hi: 0, frac: 0.0, dfrac_du: 0.0, two: false };
        }
        let last = (n - 1) as f32;
        let scale = (n as f64 * 0.5) as f32;
        let raw = (u + 1.0) * scale - 0.5;
        // The reference replaces NaN by 0 with `mask_fill` (gradient 0 there), then clamps with
        // burn's `clamp_max` then `clamp_min`, each a `mask_fill` of a strict comparison: the
        // gradient passes on the boundary itself and stops strictly outside.
        let passes = raw >= 0.0 && raw <= last;
        let pos = if raw.is_nan() { 0.0 } else { raw.clamp(0.0, last) };
        // `pos` is in `[0, n - 1]` (not NaN), so truncation is `floor`: without SSE4.1 in the
        // target, `floor` is a call to libm's `floorf`, a few per cent of the lifting.
        let lo = (pos as usize).min(n - 1);
        let hi = (lo + 1).min(n - 1);
        let frac = pos - lo as f32;
        Self { lo, hi, frac, dfrac_du: if passes { scale } else { 0.0 }, two: true }
    }

    /// The corner indices and weights: `[(lo, 1 - frac), (hi, frac)]`, or `[(0, 1)]` on a
    /// single-cell axis; the second return value is how many are used.
    #[inline]
    fn terms(&self) -> ([(usize, f32); 2], usize) {
        if self.two {
            ([(self.lo, 1.0 - self.frac), (self.hi, self.frac)], 2)
        } else {
            ([(0, 1.0), (0, 0.0)], 1)
        }
    }
}

/// The corners of point `p` (`[x, y, z]`) in a volume of `shape`, as `[x, y, z]` axes.
#[inline]
pub(crate) fn point_axes(p: &[f32], shape: &VolumeShape) -> [Axis; 3] {
    [Axis::new(p[0], shape.x), Axis::new(p[1], shape.y), Axis::new(p[2], shape.z)]
}

/// `sum_i a_i b_i` over equal-length slices with `DOT_LANES` partial sums (vectorisable, and
/// the same rounding on every machine).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; DOT_LANES];
    let (a_chunks, b_chunks) = (a.chunks_exact(DOT_LANES), b.chunks_exact(DOT_LANES));
    let (a_rest, b_rest) = (a_chunks.remainder(), b_chunks.remainder());
    for (ca, cb) in a_chunks.zip(b_chunks) {
        for ((s, x), y) in acc.iter_mut().zip(ca).zip(cb) {
            *s += x * y;
        }
    }
    for ((s, x), y) in acc.iter_mut().zip(a_rest).zip(b_rest) {
        *s += x * y;
    }
    acc.iter().sum()
}

/// Checks the volume and points and returns `(values in the volume, N)`.
fn check_inputs(volume: &[f32], shape: &VolumeShape, points: &[f32]) -> Result<(usize, usize)> {
    let len = shape.validate()?;
    check_len("volume", volume.len(), len, || shape.describe())?;
    if !points.len().is_multiple_of(3) {
        return Err(KernelError::Length {
            what: "points",
            expected: "a multiple of 3 ([N, 3])".to_string(),
            got: points.len(),
        });
    }
    Ok((len, points.len() / 3))
}

/// Trilinear lookup of `volume` at `points`.
///
/// - `volume`: `[Z, Y, X, C]` (channels last, row-major: value `(z, y, x, c)` at
///   `((z Y + y) X + x) C + c`), with `shape` giving `Z, Y, X, C`.
/// - `points`: `[N, 3]`, normalised `(x, y, z)` per point (box faces at `-1` and `+1`, voxel
///   centre `i` of an axis of `n` cells at `(2 i + 1) / n - 1`, border-clamped outside, NaN
///   reads the lower border cell along that axis).
/// - returns `[N, C]`.
///
/// Errors: a spatial axis of 0 cells, a `volume` length other than `Z Y X C`, a `points` length
/// that is not a multiple of 3.
pub fn trilinear_forward(volume: &[f32], shape: VolumeShape, points: &[f32]) -> Result<Vec<f32>> {
    let (_, n) = check_inputs(volume, &shape, points)?;
    let c = shape.channels;
    let mut out = vec![0.0f32; n * c];
    if c == 0 || n == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(POINTS_PER_CHUNK * c).zip(points.par_chunks(POINTS_PER_CHUNK * 3)).for_each(
        |(out, points)| {
            for (row, p) in out.chunks_exact_mut(c).zip(points.chunks_exact(3)) {
                lookup_point(volume, &shape, &point_axes(p, &shape), row);
            }
        },
    );
    Ok(out)
}

/// Calls `corner(cell, weight)` for each corner of a point with corners `axes` (`cell` the
/// corner's index in the volume's `Z Y X` cells), in the order z-major, then y, then x, lower
/// corner first, with the weight `(w_z w_y) w_x`.
#[inline]
fn for_each_corner(shape: &VolumeShape, axes: &[Axis; 3], mut corner: impl FnMut(usize, f32)) {
    let ((xs, nx), (ys, ny), (zs, nz)) = (axes[0].terms(), axes[1].terms(), axes[2].terms());
    for &(zi, wz) in &zs[..nz] {
        for &(yi, wy) in &ys[..ny] {
            let base = (zi * shape.y + yi) * shape.x;
            let wzy = wz * wy;
            for &(xi, wx) in &xs[..nx] {
                corner(base + xi, wzy * wx);
            }
        }
    }
}

/// Writes the lookup of one point with corners `axes` into `out` (`[C]`).
#[inline]
pub(crate) fn lookup_point(volume: &[f32], shape: &VolumeShape, axes: &[Axis; 3], out: &mut [f32]) {
    let c = shape.channels;
    let mut first = true;
    for_each_corner(shape, axes, |cell, w| {
        let corner = &volume[cell * c..][..c];
        if first {
            for (o, v) in out.iter_mut().zip(corner) {
                *o = v * w;
            }
            first = false;
        } else {
            for (o, v) in out.iter_mut().zip(corner) {
                *o += v * w;
            }
        }
    });
}

/// Adds the adjoint of [`lookup_point`] at one point with corners `axes` into `d_volume`
/// (`[Z, Y, X, C]`): `g * w` (`g` is `d out`, `[C]`) to each corner with its weight `w`, corners
/// in [`lookup_point`]'s order.
#[inline]
pub(crate) fn scatter_point(shape: &VolumeShape, axes: &[Axis; 3], g: &[f32], d_volume: &mut [f32]) {
    let c = shape.channels;
    for_each_corner(shape, axes, |cell, w| {
        for (d, g) in d_volume[cell * c..][..c].iter_mut().zip(g) {
            *d += g * w;
        }
    });
}

/// `d points` `[3]` of one point: the derivative of the corner weights (the reference's
/// autodiff through `frac`, with the clamp and NaN masks of [`Axis`]).
#[inline]
fn point_gradient(volume: &[f32], shape: &VolumeShape, axes: &[Axis; 3], g: &[f32]) -> [f32; 3] {
    let c = shape.channels;
    let ((xs, nx), (ys, ny), (zs, nz)) = (axes[0].terms(), axes[1].terms(), axes[2].terms());
    // d loss / d weight of each axis's corners.
    let (mut dwx, mut dwy, mut dwz) = ([0.0f32; 2], [0.0f32; 2], [0.0f32; 2]);
    for (iz, &(zi, wz)) in zs[..nz].iter().enumerate() {
        for (iy, &(yi, wy)) in ys[..ny].iter().enumerate() {
            let base = (zi * shape.y + yi) * shape.x;
            let wzy = wz * wy;
            let mut dwzy = 0.0f32;
            for (ix, &(xi, wx)) in xs[..nx].iter().enumerate() {
                let s = dot(g, &volume[(base + xi) * c..][..c]); // d loss / d ((w_z w_y) w_x)
                dwx[ix] += s * wzy;
                dwzy += s * wx;
            }
            dwz[iz] += dwzy * wy;
            dwy[iy] += dwzy * wz;
        }
    }
    // weight_lo = 1 - frac, weight_hi = frac.
    let du = |a: &Axis, dw: [f32; 2]| if a.two { (dw[1] - dw[0]) * a.dfrac_du } else { 0.0 };
    [du(&axes[0], dwx), du(&axes[1], dwy), du(&axes[2], dwz)]
}

/// `d points` `[N, 3]` of every point into `gp`, in parallel over chunks of points.
fn point_gradients(volume: &[f32], shape: &VolumeShape, points: &[f32], grad_out: &[f32], gp: &mut [f32]) {
    let c = shape.channels;
    gp.par_chunks_mut(POINTS_PER_CHUNK * 3)
        .zip(points.par_chunks(POINTS_PER_CHUNK * 3))
        .zip(grad_out.par_chunks(POINTS_PER_CHUNK * c))
        .for_each(|((gp, ps), g)| {
            for ((d, p), g) in gp.chunks_exact_mut(3).zip(ps.chunks_exact(3)).zip(g.chunks_exact(c)) {
                d.copy_from_slice(&point_gradient(volume, shape, &point_axes(p, shape), g));
            }
        });
}

/// The points sorted by the `(z, y)` row of their lower corner: the sorted keys (`row << 32 |
/// point index`) and `starts` (`[rows + 1]`; `starts[r]..starts[r + 1]` are the keys of row
/// `r`). At most `2^32 - 1` points and rows (checked by the caller).
fn points_by_row(points: &[f32], shape: &VolumeShape) -> (Vec<u64>, Vec<usize>) {
    let n = points.len() / 3;
    let rows = shape.z * shape.y;
    let mut keys: Vec<u64> = points
        .par_chunks_exact(3)
        .enumerate()
        .map(|(p, pt)| {
            let a = point_axes(pt, shape);
            (((a[2].lo * shape.y + a[1].lo) as u64) << 32) | p as u64
        })
        .collect();
    keys.par_sort_unstable();
    let mut starts = vec![0usize; rows + 1];
    let mut at = 0usize;
    for (r, start) in starts.iter_mut().enumerate().skip(1) {
        while at < n && (keys[at] >> 32) < r as u64 {
            at += 1;
        }
        *start = at;
    }
    starts[rows] = n;
    (keys, starts)
}

/// What the volume gradient's rows are gathered from (see [`trilinear_backward`]).
struct RowSources<'a> {
    shape: &'a VolumeShape,
    points: &'a [f32],
    grad_out: &'a [f32],
    keys: &'a [u64],
    starts: &'a [usize],
}

impl RowSources<'_> {
    /// Adds to `row` (`[X, C]`, the gradient's `(z, y)` row number `r`) the contributions of
    /// the points of the (up to) four rows whose corners reach it, in the fixed order.
    fn accumulate(&self, r: usize, row: &mut [f32]) {
        let (shape, c) = (self.shape, self.shape.channels);
        let (z, y) = (r / shape.y, r % shape.y);
        // (source row along the axis, whether the target is that row's upper corner).
        let sources = |t: usize, n: usize| {
            let mut s = [(t, false), (0, true)];
            let count = if n >= 2 && t >= 1 {
                s[1].0 = t - 1;
                2
            } else {
                1
            };
            (s, count)
        };
        let ((zsrc, nzs), (ysrc, nys)) = (sources(z, shape.z), sources(y, shape.y));
        for &(sz, z_upper) in &zsrc[..nzs] {
            for &(sy, y_upper) in &ysrc[..nys] {
                let b = sz * shape.y + sy;
                for &key in &self.keys[self.starts[b]..self.starts[b + 1]] {
                    let p = (key & 0xFFFF_FFFF) as usize;
                    let [ax, ay, az] = point_axes(&self.points[3 * p..3 * p + 3], shape);
                    let (xs, nx) = ax.terms();
                    let (ys, _) = ay.terms();
                    let (zs, _) = az.terms();
                    let wzy = zs[usize::from(z_upper)].1 * ys[usize::from(y_upper)].1;
                    let g = &self.grad_out[p * c..][..c];
                    for &(xi, wx) in &xs[..nx] {
                        let w = wzy * wx;
                        for (o, g) in row[xi * c..][..c].iter_mut().zip(g) {
                            *o += g * w;
                        }
                    }
                }
            }
        }
    }
}

/// Gradients of [`trilinear_forward`].
#[derive(Debug, Clone, PartialEq)]
pub struct TrilinearGrads {
    /// `d volume`, `[Z, Y, X, C]`.
    pub volume: Vec<f32>,
    /// `d points`, `[N, 3]` (`(x, y, z)`), when asked for.
    pub points: Option<Vec<f32>>,
}

/// Backward of [`trilinear_forward`].
///
/// - `volume`: `[Z, Y, X, C]` with `shape` (read only for the point gradient).
/// - `points`: `[N, 3]`, normalised `(x, y, z)`.
/// - `grad_out`: `d out`, `[N, C]`.
/// - `want_points`: whether to compute `d points`.
/// - returns `d volume` `[Z, Y, X, C]` and, if asked, `d points` `[N, 3]`.
///
/// The point gradient is that of the interpolation weights: along an axis, `n / 2` times the
/// difference of the upper and lower corner's contributions where the reference's clamp lets
/// the gradient through (inside `[0, n - 1]` in continuous index, boundary included), 0 where it
/// clamps, for NaN coordinates and on single-cell axes. At a voxel centre (`frac = 0`) it is the
/// derivative towards the upper neighbour, as `floor` gives.
///
/// **Determinism.** The volume gradient is computed by its owner rows, not by scattering: the
/// points are sorted by the `(z, y)` row of their lower corner (a sort of `(row, point index)`
/// keys, which are all different, so its result is unique), and each `(z, y)` row of the
/// gradient adds the contributions of the four rows of points that can reach it, in the fixed
/// order (lower corner in z and y, upper in y, upper in z, upper in both) and by point index
/// within each. Every sum therefore has one fixed order whatever the number of threads or the
/// work split, and no per-thread buffers of the volume's size are needed.
///
/// Errors: those of [`trilinear_forward`], a `grad_out` length other than `N C`, and more than
/// `2^32 - 1` points or `(z, y)` rows.
pub fn trilinear_backward(
    volume: &[f32],
    shape: VolumeShape,
    points: &[f32],
    grad_out: &[f32],
    want_points: bool,
) -> Result<TrilinearGrads> {
    let (len, n) = check_inputs(volume, &shape, points)?;
    let c = shape.channels;
    check_len("grad_out", grad_out.len(), n * c, || format!("[N={n}, C={c}]"))?;
    let rows = shape.z * shape.y;
    let limit = u32::MAX as usize;
    if n > limit || rows > limit {
        return Err(KernelError::Invalid {
            what: "points",
            detail: format!("{n} points over {rows} (z, y) rows: at most {limit} of each"),
        });
    }
    let mut grad_points = want_points.then(|| vec![0.0f32; n * 3]);
    let mut grad_volume = vec![0.0f32; len];
    if n == 0 {
        return Ok(TrilinearGrads { volume: grad_volume, points: grad_points });
    }

    // The per-point part: `d points`, then the sort keys (lower-corner row << 32 | point
    // index). The corners are recomputed from the points wherever they are needed, rather than
    // stored (a few flops against `C`-long row updates).
    if let Some(gp) = grad_points.as_mut() {
        if c > 0 {
            point_gradients(volume, &shape, points, grad_out, gp);
        }
    }
    if c == 0 {
        return Ok(TrilinearGrads { volume: grad_volume, points: grad_points });
    }
    let (keys, starts) = points_by_row(points, &shape);
    let sources = RowSources { shape: &shape, points, grad_out, keys: &keys, starts: &starts };
    let row_len = shape.x * c;
    grad_volume.par_chunks_mut(ROWS_PER_TASK * row_len).enumerate().for_each(|(task, block)| {
        for (i, row) in block.chunks_exact_mut(row_len).enumerate() {
            sources.accumulate(task * ROWS_PER_TASK + i, row);
        }
    });
    Ok(TrilinearGrads { volume: grad_volume, points: grad_points })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    // ---- The f64 reference, transcribed from `trilinear_gather` / `axis_corners`. ----

    /// The corner terms of one axis, and the kink signature (lower index, clamp state) that
    /// finite differences must not cross.
    fn ref_axis(u: f64, n: usize) -> (Vec<(usize, f64)>, (usize, i8)) {
        if n == 1 {
            return (vec![(0, 1.0)], (0, 0));
        }
        let last = (n - 1) as f64;
        let pos = (u + 1.0) * (n as f64 * 0.5) - 0.5;
        let state = if pos.is_nan() {
            2
        } else if pos < 0.0 {
            -1
        } else if pos > last {
            1
        } else {
            0
        };
        let pos = if pos.is_nan() { 0.0 } else { pos }.clamp(0.0, last);
        // `pos` is in `[0, n - 1]` (not NaN), so truncation is `floor`: without SSE4.1 in the
        // target, `floor` is a call to libm's `floorf`, a few per cent of the lifting.
        let lo = (pos as usize).min(n - 1);
        let hi = (lo + 1).min(n - 1);
        let frac = pos - lo as f64;
        (vec![(lo, 1.0 - frac), (hi, frac)], (lo, state))
    }

    type Signature = Vec<(usize, i8)>;

    fn ref_forward(volume: &[f64], s: &VolumeShape, points: &[f64]) -> (Vec<f64>, Signature) {
        let c = s.channels;
        let mut out = vec![0.0; points.len() / 3 * c];
        let mut sig = Vec::new();
        for (p, row) in points.chunks_exact(3).zip(out.chunks_exact_mut(c.max(1))) {
            let (xs, sx) = ref_axis(p[0], s.x);
            let (ys, sy) = ref_axis(p[1], s.y);
            let (zs, sz) = ref_axis(p[2], s.z);
            sig.extend([sx, sy, sz]);
            for &(zi, wz) in &zs {
                for &(yi, wy) in &ys {
                    for &(xi, wx) in &xs {
                        let base = ((zi * s.y + yi) * s.x + xi) * c;
                        for ch in 0..c {
                            row[ch] += wz * wy * wx * volume[base + ch];
                        }
                    }
                }
            }
        }
        (out, sig)
    }

    fn to64(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| f64::from(x)).collect()
    }

    fn random(rng: &mut StdRng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    /// Normalised coordinate of continuous index `pos` on an axis of `n` cells (exact for
    /// power-of-two `n` and dyadic `pos`).
    fn coord(pos: f32, n: usize) -> f32 {
        (2.0 * pos + 1.0) / n as f32 - 1.0
    }

    /// Points covering the special cases on a volume of `s`: random ones inside and outside the
    /// box, voxel centres, the clamp boundaries, the box faces, beyond them, infinities, NaN.
    fn test_points(rng: &mut StdRng, s: &VolumeShape, n_random: usize) -> Vec<f32> {
        let mut p = random(rng, 3 * n_random, -1.4, 1.4);
        let dims = [s.x, s.y, s.z];
        let special = |n: usize| {
            let last = (n - 1) as f32;
            let mut v = vec![-1.0, 1.0, -1.7, 2.5, f32::INFINITY, f32::NEG_INFINITY, f32::NAN];
            // Kinks (clamp boundaries, voxel centres) only where they are exact in f32 as in
            // f64, so the reference and the kernel see the point on the same side.
            if n.is_power_of_two() {
                v.extend([coord(0.0, n), coord(last, n), coord(last.min(1.0), n), coord(0.5, n)]);
            }
            v
        };
        for a in 0..3 {
            for v in special(dims[a]) {
                let mut q = random(rng, 3, -0.9, 0.9);
                q[a] = v;
                p.extend(q);
            }
        }
        p
    }

    fn close(a: f64, b: f64, rel: f64, scale: f64) -> bool {
        (a - b).abs() <= rel * (b.abs().max(scale))
    }

    const SHAPES: [VolumeShape; 6] = [
        VolumeShape { z: 3, y: 4, x: 5, channels: 3 },
        VolumeShape { z: 4, y: 2, x: 8, channels: 11 },
        VolumeShape { z: 1, y: 4, x: 8, channels: 9 },
        VolumeShape { z: 2, y: 1, x: 4, channels: 2 },
        VolumeShape { z: 1, y: 1, x: 1, channels: 4 },
        VolumeShape { z: 4, y: 8, x: 1, channels: 17 },
    ];

    #[test]
    fn forward_matches_the_f64_reference() {
        let mut rng = StdRng::seed_from_u64(1);
        for s in SHAPES {
            let vol = random(&mut rng, s.z * s.y * s.x * s.channels, -1.0, 1.0);
            let pts = test_points(&mut rng, &s, 200);
            let out = trilinear_forward(&vol, s, &pts).unwrap();
            let (want, _) = ref_forward(&to64(&vol), &s, &to64(&pts));
            assert_eq!(out.len(), want.len());
            for (i, (&o, &w)) in out.iter().zip(&want).enumerate() {
                assert!(o.is_finite(), "{s:?} {i}");
                assert!(close(f64::from(o), w, 1e-5, 1.0), "{s:?} value {i}: {o} vs {w}");
            }
        }
    }

    #[test]
    fn voxel_centres_read_voxels_and_outside_clamps_to_the_border() {
        let s = VolumeShape::new(2, 4, 8, 2);
        let vol: Vec<f32> = (0..s.z * s.y * s.x * s.channels).map(|v| v as f32).collect();
        let at = |z: usize, y: usize, x: usize, ch: usize| vol[((z * s.y + y) * s.x + x) * 2 + ch];
        let pts = [
            coord(3.0, 8),
            coord(2.0, 4),
            coord(1.0, 2),
            -5.0,
            9.0,
            f32::NAN,
            // Between the last voxel centre and the box face: the border centre's value.
            0.99,
            -0.99,
            1.0,
        ];
        let out = trilinear_forward(&vol, s, &pts).unwrap();
        assert_eq!(
            out,
            vec![
                at(1, 2, 3, 0),
                at(1, 2, 3, 1),
                at(0, 3, 0, 0),
                at(0, 3, 0, 1),
                at(1, 0, 7, 0),
                at(1, 0, 7, 1)
            ]
        );
    }

    /// d loss / d inputs of `loss = sum(out * probe)` against central finite differences of the
    /// f64 reference; where a kink lies within the step (voxel centres, clamp boundaries) the
    /// reference's autodiff takes the derivative towards larger coordinates, checked against a
    /// forward difference.
    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = StdRng::seed_from_u64(2);
        for s in SHAPES {
            let vol = random(&mut rng, s.z * s.y * s.x * s.channels, -1.0, 1.0);
            let pts = test_points(&mut rng, &s, 60);
            let n = pts.len() / 3;
            let probe = random(&mut rng, n * s.channels, -1.0, 1.0);
            let grads = trilinear_backward(&vol, s, &pts, &probe, true).unwrap();
            let (vol64, pts64, probe64) = (to64(&vol), to64(&pts), to64(&probe));
            let loss = |v: &[f64], p: &[f64]| -> (f64, Signature) {
                let (out, sig) = ref_forward(v, &s, p);
                (out.iter().zip(&probe64).map(|(a, b)| a * b).sum(), sig)
            };
            // Volume: the lookup is linear in it, so differences are exact up to rounding.
            let h = 1e-3;
            for i in 0..vol.len() {
                let (mut up, mut down) = (vol64.clone(), vol64.clone());
                up[i] += h;
                down[i] -= h;
                let fd = (loss(&up, &pts64).0 - loss(&down, &pts64).0) / (2.0 * h);
                let g = f64::from(grads.volume[i]);
                assert!(close(g, fd, 1e-4, 1e-2), "{s:?} d volume {i}: {g} vs {fd}");
            }
            // Points.
            let gp = grads.points.as_ref().unwrap();
            let h = 1e-6;
            let (_, sig0) = loss(&vol64, &pts64);
            let mut kinks = 0;
            for i in 0..pts.len() {
                let g = f64::from(gp[i]);
                if !pts64[i].is_finite() {
                    assert_eq!(g, 0.0, "{s:?} d point {i} at {}", pts64[i]);
                    continue;
                }
                let at = |d: f64| {
                    let mut p = pts64.clone();
                    p[i] += d;
                    loss(&vol64, &p)
                };
                let ((lu, su), (ld, sd)) = (at(h), at(-h));
                let fd = if su == sig0 && sd == sig0 {
                    (lu - ld) / (2.0 * h)
                } else {
                    // A kink at the point itself: the slope just above it, from two steps
                    // beyond the kink.
                    kinks += 1;
                    let (lu2, su2) = at(2.0 * h);
                    assert_eq!(su, su2, "{s:?} point {i}: a second kink within two steps");
                    (lu2 - lu) / h
                };
                assert!(close(g, fd, 1e-4, 0.1), "{s:?} d point {i} at {}: {g} vs {fd}", pts64[i]);
            }
            if [s.x, s.y, s.z].iter().any(|&n| n >= 2 && n.is_power_of_two()) {
                assert!(kinks > 0, "{s:?}: the special points should sit on kinks");
            }
        }
    }

    #[test]
    fn gradients_at_the_borders_follow_the_reference_clamp() {
        // One channel, x axis of 4 cells: values 0, 1, 3, 6 (steps 1, 2, 3).
        let s = VolumeShape::new(1, 1, 4, 1);
        let vol = [0.0f32, 1.0, 3.0, 6.0];
        let pts: Vec<f32> = [
            coord(0.0, 4), // on the lower clamp boundary: passes, towards the upper neighbour
            coord(1.0, 4), // a voxel centre: the step to the right
            coord(3.0, 4), // on the upper clamp boundary: both corners are the last cell
            -1.0,          // clamped below
            1.0,           // clamped above
            coord(1.5, 4), // interior
            f32::NAN,      // NaN
        ]
        .iter()
        .flat_map(|&u| [u, 0.3, -0.2])
        .collect();
        let g = trilinear_backward(&vol, s, &pts, &[1.0; 7], true).unwrap();
        let dx: Vec<f32> = g.points.unwrap().chunks(3).map(|p| p[0]).collect();
        assert_eq!(dx, vec![2.0, 4.0, 0.0, 0.0, 0.0, 4.0, 0.0]);
        // NaN reads cell 0; the volume gradient is the weights.
        assert_eq!(g.volume, vec![3.0, 1.5, 0.5, 2.0]);
    }

    fn run_all(vol: &[f32], s: VolumeShape, pts: &[f32], probe: &[f32]) -> Vec<u32> {
        let out = trilinear_forward(vol, s, pts).unwrap();
        let g = trilinear_backward(vol, s, pts, probe, true).unwrap();
        out.iter().chain(&g.volume).chain(g.points.as_ref().unwrap()).map(|v| v.to_bits()).collect()
    }

    #[test]
    fn results_are_bitwise_identical_across_runs_and_thread_counts() {
        let mut rng = StdRng::seed_from_u64(3);
        for s in [VolumeShape::new(6, 5, 7, 8), VolumeShape::new(1, 9, 13, 5)] {
            let n = 7 * POINTS_PER_CHUNK + 37;
            let vol = random(&mut rng, s.z * s.y * s.x * s.channels, -1.0, 1.0);
            // Concentrated points, so many of them share corners.
            let pts = random(&mut rng, 3 * n, -0.6, 0.8);
            let probe = random(&mut rng, n * s.channels, -1.0, 1.0);
            let first = run_all(&vol, s, &pts, &probe);
            assert_eq!(first, run_all(&vol, s, &pts, &probe));
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                assert_eq!(first, pool.install(|| run_all(&vol, s, &pts, &probe)), "{threads} threads");
            }
        }
    }

    #[test]
    fn degenerate_sizes() {
        let s = VolumeShape::new(2, 3, 4, 5);
        let vol = vec![1.0f32; 120];
        assert!(trilinear_forward(&vol, s, &[]).unwrap().is_empty());
        let g = trilinear_backward(&vol, s, &[], &[], true).unwrap();
        assert_eq!(g.volume, vec![0.0; 120]);
        assert_eq!(g.points, Some(vec![]));
        assert_eq!(trilinear_backward(&vol, s, &[], &[], false).unwrap().points, None);
        // No channels.
        let s0 = VolumeShape::new(2, 3, 4, 0);
        assert!(trilinear_forward(&[], s0, &[0.1, 0.2, 0.3]).unwrap().is_empty());
        let g = trilinear_backward(&[], s0, &[0.1, 0.2, 0.3], &[], true).unwrap();
        assert!(g.volume.is_empty());
        assert_eq!(g.points, Some(vec![0.0; 3]));
    }

    #[test]
    fn shape_errors_name_the_argument() {
        let s = VolumeShape::new(2, 3, 4, 5);
        let vol = vec![0.0f32; 120];
        let what = |r: Result<Vec<f32>>| match r {
            Err(KernelError::Length { what, .. } | KernelError::Invalid { what, .. }) => what,
            Ok(_) => "ok",
        };
        assert_eq!(what(trilinear_forward(&vol[..119], s, &[0.0; 3])), "volume");
        assert_eq!(what(trilinear_forward(&vol, s, &[0.0; 4])), "points");
        assert_eq!(what(trilinear_forward(&vol, VolumeShape::new(0, 3, 4, 5), &[0.0; 3])), "volume shape");
        let r = trilinear_backward(&vol, s, &[0.0; 6], &[0.0; 9], false).map(|g| g.volume);
        assert_eq!(what(r), "grad_out");
    }
}
