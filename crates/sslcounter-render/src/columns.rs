//! The column matrix of a 2D convolution (im2col) with burn's tensor ops: the reference of
//! [`crate::ops::RenderOps::conv_columns`].
//!
//! The model computes its 2D convolutions as the weights `[C_out, C_in k k]` times these columns
//! (`sslcounter_model::blocks::conv2d_im2col`). The operation lives beside the renderer's other
//! fused operations because [`crate::ops::RenderOps`] is the project's one backend extension.

use burn::tensor::{backend::Backend, ops::PadMode, Slice, Tensor};
use sslcounter_kernels::conv_out_len;

/// The options of a square 2D convolution kernel, as the column matrix needs them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ColumnSpec {
    /// Kernel size `k >= 1` on both axes.
    pub kernel: usize,
    /// Stride `s >= 1` on both axes.
    pub stride: usize,
    /// Zero padding `p` on every side.
    pub padding: usize,
    /// Dilation `d >= 1` on both axes.
    pub dilation: usize,
}

impl ColumnSpec {
    /// Output size along an axis of `size` input cells: `(size + 2 p - d (k - 1) - 1) / s + 1`.
    ///
    /// # Panics
    /// If the dilated kernel is larger than the padded axis (as burn's `conv2d` does).
    pub fn out_len(&self, size: usize) -> usize {
        let ColumnSpec { kernel: k, stride, padding: p, dilation: d } = *self;
        conv_out_len(size, k, stride, p, d).unwrap_or_else(|| {
            panic!("a {k}x{k} kernel of dilation {d} does not fit an axis of {size} cells padded by {p}")
        })
    }
}

/// One kernel tap along an axis: `out` positions starting at `start` with step `stride`.
fn tap(start: usize, out: usize, stride: usize) -> Slice {
    let end = start + (out - 1) * stride + 1;
    Slice::new(start as isize, Some(end as isize), stride as isize)
}

/// The column matrix of `x` with burn's ops: zero padding, one strided slice per kernel tap,
/// concatenated tap-major under each channel.
///
/// - `x`: `[B, C, H, W]`.
/// - returns `[B, C k k, H_out W_out]`, row `(c k + i) k + j` holding tap `(i, j)` of channel `c`
///   (the order of burn's weights `[C_out, C_in, k, k]` flattened), `H_out = spec.out_len(H)`.
///
/// # Panics
/// If the dilated kernel does not fit the padded input.
pub fn conv_columns_reference<B: Backend>(x: Tensor<B, 4>, spec: ColumnSpec) -> Tensor<B, 3> {
    let [b, c, h, w] = x.dims();
    let ColumnSpec { kernel: k, stride, padding, dilation } = spec;
    let (ho, wo) = (spec.out_len(h), spec.out_len(w));
    let xp =
        if padding > 0 { x.pad([(padding, padding), (padding, padding)], PadMode::Constant(0.0)) } else { x };
    let mut taps = Vec::with_capacity(k * k);
    for i in 0..k {
        for j in 0..k {
            let t = xp.clone().slice([
                Slice::from(0..b),
                Slice::from(0..c),
                tap(i * dilation, ho, stride),
                tap(j * dilation, wo, stride),
            ]); // [B, C, H_out, W_out]
            taps.push(t.reshape([b, c, 1, ho * wo]));
        }
    }
    Tensor::cat(taps, 2).reshape([b, c * k * k, ho * wo])
}
