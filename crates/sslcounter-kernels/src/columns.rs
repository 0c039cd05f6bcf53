//! The column matrix of a 2D convolution (im2col), forward and backward (col2im).
//!
//! The spec is `sslcounter_render::columns::conv_columns_reference`: zero padding, then one
//! strided slice of the padded input per kernel tap, stacked tap-major under each channel. For
//! an input `x` `[B, C, H, W]` and a square kernel of size `k`, stride `s`, padding `p` and
//! dilation `d`, the output is `[B, C k k, H_out W_out]` with
//!
//! `cols[b, (c k + i) k + j, oh W_out + ow] = x[b, c, oh s + i d - p, ow s + j d - p]`
//!
//! (0 where the input index falls outside the image), `H_out = (H + 2 p - d (k - 1) - 1) / s + 1`
//! and likewise `W_out`. The row order is that of burn's convolution weights `[C_out, C_in, k,
//! k]` flattened to `[C_out, C_in k k]`, so a convolution is that matrix times the columns.
//!
//! The backward adds every column entry's gradient into the input pixel it was read from:
//! `d x[b, c, ih, iw] = sum` over the taps and output positions that read `(ih, iw)`.
//!
//! Why hand-written: burn's CPU backends build the columns from `k^2` strided slices, each copied
//! element by element into a contiguous tensor, then concatenated, and the backward scatters each
//! slice's gradient into a zero tensor of the padded input's size (`k^2` of them) before summing
//! them. Here each channel plane is read once per tap with contiguous row copies (stride 1) and
//! the backward writes each input plane once.
//!
//! # Determinism
//! Work is split by `(b, c)` planes: the forward writes the `k^2` rows of one plane's columns and
//! the backward owns one plane of `d x`, summing its contributions in a fixed order (taps, then
//! output rows, then columns). No sum depends on the number of threads.

use rayon::prelude::*;

use crate::error::{check_len, checked_product, KernelError, Result};

/// The shape of one column-matrix call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ColumnsShape {
    /// Batch entries `B`.
    pub batch: usize,
    /// Input channels `C`.
    pub channels: usize,
    /// Input height `H`.
    pub height: usize,
    /// Input width `W`.
    pub width: usize,
    /// Square kernel size `k >= 1`.
    pub kernel: usize,
    /// Stride `s >= 1` on both axes.
    pub stride: usize,
    /// Zero padding `p` on every side.
    pub padding: usize,
    /// Dilation `d >= 1` on both axes.
    pub dilation: usize,
}

/// A convolution's output size along an axis of `size` input cells,
/// `(size + 2 padding - dilation (kernel - 1) - 1) / stride + 1`; `None` if the dilated kernel
/// does not fit the padded axis, `kernel` is 0 or a product overflows (`stride` must be at least
/// 1).
pub fn conv_out_len(
    size: usize,
    kernel: usize,
    stride: usize,
    padding: usize,
    dilation: usize,
) -> Option<usize> {
    let span = dilation.checked_mul(kernel.checked_sub(1)?)?.checked_add(1)?;
    let padded = size.checked_add(padding.checked_mul(2)?)?;
    padded.checked_sub(span).map(|r| r / stride + 1)
}

impl ColumnsShape {
    /// Output size along an axis of `size` input cells, if the dilated kernel fits the padded
    /// axis.
    fn out_len(&self, size: usize) -> Option<usize> {
        conv_out_len(size, self.kernel, self.stride, self.padding, self.dilation)
    }

    /// `H_out`; 0 if the dilated kernel is taller than the padded input.
    pub fn out_height(&self) -> usize {
        self.out_len(self.height).unwrap_or(0)
    }

    /// `W_out`; 0 if the dilated kernel is wider than the padded input.
    pub fn out_width(&self) -> usize {
        self.out_len(self.width).unwrap_or(0)
    }

    /// Values of the input `B C H W`.
    pub fn input_len(&self) -> Result<usize> {
        checked_product("input", &[self.batch, self.channels, self.height, self.width])
    }

    /// Values of the columns `B C k k H_out W_out`.
    pub fn columns_len(&self) -> Result<usize> {
        checked_product(
            "columns",
            &[self.batch, self.channels, self.kernel, self.kernel, self.out_height(), self.out_width()],
        )
    }

    fn describe(&self) -> String {
        format!(
            "B={}, C={}, H={}, W={}, k={}, s={}, p={}, d={}",
            self.batch,
            self.channels,
            self.height,
            self.width,
            self.kernel,
            self.stride,
            self.padding,
            self.dilation
        )
    }

    /// Checks the shape arguments: a kernel, stride and dilation of at least 1, and a dilated
    /// kernel that fits the padded input.
    fn validate(&self) -> Result<()> {
        let invalid = |detail: String| Err(KernelError::Invalid { what: "columns shape", detail });
        if self.kernel == 0 || self.stride == 0 || self.dilation == 0 {
            return invalid(format!("kernel, stride and dilation must be at least 1 ({})", self.describe()));
        }
        if self.out_len(self.height).is_none() || self.out_len(self.width).is_none() {
            return invalid(format!(
                "the dilated kernel does not fit the padded input ({})",
                self.describe()
            ));
        }
        self.columns_len().map(|_| ())
    }
}

/// The output positions `lo..hi` of one axis whose input index `o s + offset` lies in
/// `0..size`.
fn valid_range(out: usize, size: usize, stride: usize, offset: isize) -> (usize, usize) {
    let (size, stride) = (size as isize, stride as isize);
    let lo = if offset >= 0 { 0 } else { (-offset + stride - 1) / stride };
    let last = size - 1 - offset; // o s <= last
    let hi = if last < 0 { 0 } else { (last / stride + 1).min(out as isize) };
    let lo = lo.min(out as isize);
    (lo as usize, hi.max(lo) as usize)
}

/// Calls `row(col, input, len)` for every run of one channel plane's columns that reads inside
/// the image, taps in order, then output rows: the `len` column entries from offset `col` of the
/// plane's columns `[k k, H_out W_out]` read the input pixels `input + o s` (`o < len`) of the
/// plane `[H, W]`. Column entries of no run read the zero padding.
fn for_each_run(shape: &ColumnsShape, mut row: impl FnMut(usize, usize, usize)) {
    let (h, w) = (shape.height, shape.width);
    let (ho, wo) = (shape.out_height(), shape.out_width());
    let (s, d, p) = (shape.stride, shape.dilation, shape.padding as isize);
    for tap in 0..shape.kernel * shape.kernel {
        let (i, j) = (tap / shape.kernel, tap % shape.kernel);
        let (y_off, x_off) = ((i * d) as isize - p, (j * d) as isize - p);
        let (oy_lo, oy_hi) = valid_range(ho, h, s, y_off);
        let (ox_lo, ox_hi) = valid_range(wo, w, s, x_off);
        if ox_lo == ox_hi {
            continue;
        }
        let ix0 = ((ox_lo * s) as isize + x_off) as usize;
        for oy in oy_lo..oy_hi {
            let iy = ((oy * s) as isize + y_off) as usize;
            row(tap * ho * wo + oy * wo + ox_lo, iy * w + ix0, ox_hi - ox_lo);
        }
    }
}

/// One input plane's taps: `plane` `[H, W]` into `cols` `[k k, H_out W_out]` (zero on entry).
fn gather_plane(shape: &ColumnsShape, plane: &[f32], cols: &mut [f32]) {
    let s = shape.stride;
    for_each_run(shape, |col, input, len| {
        let dst = &mut cols[col..col + len];
        if s == 1 {
            dst.copy_from_slice(&plane[input..input + len]);
        } else {
            for (o, v) in dst.iter_mut().enumerate() {
                *v = plane[input + o * s];
            }
        }
    });
}

/// One input plane's gradient: `grad` `[k k, H_out W_out]` added into `d_plane` `[H, W]` (zero
/// on entry), taps in order, then output rows, then output columns.
fn scatter_plane(shape: &ColumnsShape, grad: &[f32], d_plane: &mut [f32]) {
    let s = shape.stride;
    for_each_run(shape, |col, input, len| {
        let src = &grad[col..col + len];
        if s == 1 {
            for (a, g) in d_plane[input..input + len].iter_mut().zip(src) {
                *a += g;
            }
        } else {
            for (o, g) in src.iter().enumerate() {
                d_plane[input + o * s] += g;
            }
        }
    });
}

/// The column matrix `[B, C k k, H_out W_out]` of `x` `[B, C, H, W]` (row-major).
///
/// Errors name the argument: a length that does not match `shape`, or a shape whose dilated
/// kernel does not fit the padded input.
pub fn columns_forward(shape: &ColumnsShape, x: &[f32]) -> Result<Vec<f32>> {
    shape.validate()?;
    check_len("input", x.len(), shape.input_len()?, || shape.describe())?;
    let plane_in = shape.height * shape.width;
    let plane_out = shape.kernel * shape.kernel * shape.out_height() * shape.out_width();
    let mut cols = vec![0.0_f32; shape.columns_len()?];
    if plane_in == 0 || plane_out == 0 {
        return Ok(cols);
    }
    cols.par_chunks_mut(plane_out)
        .zip(x.par_chunks(plane_in))
        .for_each(|(cols, plane)| gather_plane(shape, plane, cols));
    Ok(cols)
}

/// `d x` `[B, C, H, W]` from the columns' gradient `grad` `[B, C k k, H_out W_out]`
/// (row-major): the adjoint of [`columns_forward`].
pub fn columns_backward(shape: &ColumnsShape, grad: &[f32]) -> Result<Vec<f32>> {
    shape.validate()?;
    check_len("grad", grad.len(), shape.columns_len()?, || shape.describe())?;
    let plane_in = shape.height * shape.width;
    let plane_out = shape.kernel * shape.kernel * shape.out_height() * shape.out_width();
    let mut d_x = vec![0.0_f32; shape.input_len()?];
    if plane_in == 0 || plane_out == 0 {
        return Ok(d_x);
    }
    d_x.par_chunks_mut(plane_in)
        .zip(grad.par_chunks(plane_out))
        .for_each(|(d_plane, grad)| scatter_plane(shape, grad, d_plane));
    Ok(d_x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn shape(
        batch: usize,
        channels: usize,
        hw: [usize; 2],
        ksp: [usize; 3],
        dilation: usize,
    ) -> ColumnsShape {
        let [kernel, stride, padding] = ksp;
        ColumnsShape { batch, channels, height: hw[0], width: hw[1], kernel, stride, padding, dilation }
    }

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// The formula of the module docs, one entry at a time.
    fn naive(shape: &ColumnsShape, x: &[f32]) -> Vec<f32> {
        let (ho, wo, k) = (shape.out_height(), shape.out_width(), shape.kernel);
        let mut out = Vec::new();
        for b in 0..shape.batch {
            for c in 0..shape.channels {
                for i in 0..k {
                    for j in 0..k {
                        for oy in 0..ho {
                            for ox in 0..wo {
                                let iy = (oy * shape.stride + i * shape.dilation) as isize
                                    - shape.padding as isize;
                                let ix = (ox * shape.stride + j * shape.dilation) as isize
                                    - shape.padding as isize;
                                let inside = (0..shape.height as isize).contains(&iy)
                                    && (0..shape.width as isize).contains(&ix);
                                out.push(if inside {
                                    x[((b * shape.channels + c) * shape.height + iy as usize) * shape.width
                                        + ix as usize]
                                } else {
                                    0.0
                                });
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// `(B, C, [H, W], [k, s, p], d)`.
    type Case = (usize, usize, [usize; 2], [usize; 3], usize);

    const SHAPES: [Case; 7] = [
        (2, 3, [7, 9], [3, 1, 1], 1),
        (1, 2, [8, 10], [3, 2, 1], 1),
        (2, 1, [9, 7], [3, 2, 1], 1),
        (1, 2, [6, 6], [5, 1, 2], 1),
        (1, 2, [9, 11], [3, 1, 2], 2),
        (3, 2, [5, 4], [1, 2, 0], 1),
        (1, 1, [2, 3], [3, 1, 1], 1),
    ];

    #[test]
    fn forward_equals_the_formula() {
        for (seed, &(b, c, hw, ksp, d)) in SHAPES.iter().enumerate() {
            let s = shape(b, c, hw, ksp, d);
            let x = random(s.input_len().unwrap(), seed as u64);
            assert_eq!(columns_forward(&s, &x).unwrap(), naive(&s, &x), "{}", s.describe());
        }
    }

    #[test]
    fn backward_is_the_adjoint_of_the_forward() {
        // <cols(x), g> = <x, cols^T(g)> for random x and g: the backward is the forward's exact
        // transpose. In f64 over the f32 values, so only the sums' rounding differs.
        for (seed, &(b, c, hw, ksp, d)) in SHAPES.iter().enumerate() {
            let s = shape(b, c, hw, ksp, d);
            let x = random(s.input_len().unwrap(), 10 + seed as u64);
            let g = random(s.columns_len().unwrap(), 20 + seed as u64);
            let cols = columns_forward(&s, &x).unwrap();
            let dx = columns_backward(&s, &g).unwrap();
            let lhs: f64 = cols.iter().zip(&g).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
            let rhs: f64 = x.iter().zip(&dx).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum();
            assert!((lhs - rhs).abs() <= 1e-5 * lhs.abs().max(1.0), "{}: {lhs} vs {rhs}", s.describe());
        }
    }

    #[test]
    fn backward_counts_how_often_each_pixel_is_read() {
        // With a gradient of ones, d x is the number of (tap, output) pairs reading each pixel:
        // for a 3x3 kernel, stride 1, padding 1, 9 inside, 6 on an edge, 4 in a corner.
        let s = shape(1, 1, [4, 5], [3, 1, 1], 1);
        let dx = columns_backward(&s, &vec![1.0; s.columns_len().unwrap()]).unwrap();
        assert_eq!(dx[0], 4.0);
        assert_eq!(dx[2], 6.0);
        assert_eq!(dx[5 + 2], 9.0);
        assert_eq!(dx[19], 4.0);
    }

    #[test]
    fn results_do_not_depend_on_the_number_of_threads() {
        let s = shape(2, 5, [12, 17], [3, 2, 1], 1);
        let x = random(s.input_len().unwrap(), 3);
        let g = random(s.columns_len().unwrap(), 4);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| (columns_forward(&s, &x).unwrap(), columns_backward(&s, &g).unwrap()))
        };
        let one = run(1);
        for threads in [2, 3] {
            let other = run(threads);
            assert!(one.0.iter().zip(&other.0).all(|(a, b)| a.to_bits() == b.to_bits()));
            assert!(one.1.iter().zip(&other.1).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn bad_shapes_and_lengths_are_errors_naming_the_argument() {
        let s = shape(1, 2, [4, 4], [3, 1, 1], 1);
        let err = columns_forward(&s, &[0.0; 31]).unwrap_err();
        assert!(matches!(err, KernelError::Length { what: "input", got: 31, .. }), "{err}");
        let err = columns_backward(&s, &[0.0; 3]).unwrap_err();
        assert!(matches!(err, KernelError::Length { what: "grad", got: 3, .. }), "{err}");
        let too_big = shape(1, 1, [2, 2], [5, 1, 0], 1);
        let err = columns_forward(&too_big, &[0.0; 4]).unwrap_err();
        assert!(err.to_string().contains("does not fit"), "{err}");
        let zero_stride = shape(1, 1, [4, 4], [3, 0, 1], 1);
        assert!(matches!(columns_forward(&zero_stride, &[0.0; 16]), Err(KernelError::Invalid { .. })));
    }

    #[test]
    fn valid_ranges_cover_exactly_the_inside_positions() {
        for (out, size, stride, offset) in
            [(5, 5, 1, -1), (5, 5, 1, 1), (4, 8, 2, -1), (4, 8, 2, 1), (3, 2, 1, 3), (3, 9, 3, -5)]
        {
            let (lo, hi) = valid_range(out, size, stride, offset);
            for o in 0..out {
                let i = (o * stride) as isize + offset;
                assert_eq!(
                    (lo..hi).contains(&o),
                    (0..size as isize).contains(&i),
                    "{out} {size} {stride} {offset}"
                );
            }
        }
    }
}
