//! Small building blocks shared by the encoder, the volume network and the fields: convolution
//! with group normalisation, residual blocks, nearest upsampling, a numerically stable softplus,
//! the positional encoding and a plain MLP.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, Conv3d, Conv3dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig2d, PaddingConfig3d};
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::ops::PadMode;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};
use sslcounter_render::columns::{conv_columns_reference, ColumnSpec};
use sslcounter_render::RenderOps;

/// The number of normalisation groups for `channels`: the largest divisor of `channels` that is at
/// most `preferred` (at least 1), so every channel count gets a valid [`GroupNorm`].
pub fn norm_groups(channels: usize, preferred: usize) -> usize {
    let top = preferred.clamp(1, channels.max(1));
    (1..=top).rev().find(|g| channels.is_multiple_of(*g)).unwrap_or(1)
}

/// Spatial size after a `k = 3` (or any odd `k`, padding `d (k - 1) / 2`) convolution of stride
/// `stride`: `ceil(size / stride)`.
pub fn strided_size(size: usize, stride: usize) -> usize {
    size.div_ceil(stride.max(1))
}

/// Numerically stable softplus, `log(1 + exp(x)) = max(x, 0) + log1p(exp(-|x|))`: never
/// overflows and is strictly positive. Same shape as the input.
pub fn softplus<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    x.clone().clamp_min(0.0) + x.abs().neg().exp().log1p()
}

/// Inverse of [`softplus`] for a positive target: the pre-activation whose softplus is `y`.
pub fn inverse_softplus(y: f64) -> f64 {
    // log(exp(y) - 1), written to stay accurate for small and large y.
    y + (-(-y).exp_m1()).ln()
}

/// Nearest-neighbour upsampling by 2 followed by a crop to `size = [H, W]`.
///
/// `x` is `[B, C, h, w]` with `2 h >= H` and `2 w >= W` (the feature map one level coarser, whose
/// sizes are `ceil(H / 2)`, `ceil(W / 2)`); returns `[B, C, H, W]`. Written as a broadcast and a
/// reshape so that its backward is a plain sum on every backend (burn-ndarray has no backward for
/// bilinear interpolation).
pub fn upsample2x_nearest<B: Backend>(x: Tensor<B, 4>, size: [usize; 2]) -> Tensor<B, 4> {
    let [b, c, h, w] = x.dims();
    let up = x.reshape([b, c, h, 1, w, 1]).expand([b, c, h, 2, w, 2]).reshape([b, c, 2 * h, 2 * w]); // [B, C, 2h, 2w]
    up.slice([0..b, 0..c, 0..size[0].min(2 * h), 0..size[1].min(2 * w)]) // [B, C, H, W]
}

/// How the convolutions of the network are computed.
///
/// All read the same weights (burn's `Conv2d` / `Conv3d` layout), so records load into any.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum ConvKernel {
    /// The input's column matrix times the weights in one matrix product ([`conv2d_im2col`],
    /// [`conv3d_im2col`]), which is what CPU backends do fast: burn-ndarray computes the backward
    /// of its native convolution with direct loops (a transposed convolution for the input and a
    /// full-image kernel for the weights). The 2D columns come from
    /// [`RenderOps::conv_columns`] (a fused kernel, forward and backward, on the CPU backends;
    /// strided slices elsewhere), the 3D columns from strided slices.
    #[default]
    Im2col,
    /// [`ConvKernel::Im2col`] with the 2D columns always gathered by burn's strided slices
    /// ([`conv_columns_reference`]): the fused columns' reference, for benchmarks and parity
    /// tests.
    Im2colSlices,
    /// The backend's own convolution ops (the choice on GPU backends).
    Native,
}

/// 2D convolution (one group, square kernel, symmetric zero padding) as im2col and a GEMM.
///
/// - `x`: `[B, C_in, H, W]`; `weight`: `[C_out, C_in, k, k]`; `bias`: `[C_out]`.
/// - `columns`: the column matrix, `[B, C_in, H, W]` to `[B, C_in k k, H_out W_out]`:
///   [`RenderOps::conv_columns`] (fused where the backend has the kernel) or
///   [`conv_columns_reference`] (burn's slices); not called for a 1x1 kernel of stride 1 without
///   padding, whose columns are the input itself.
/// - returns `[B, C_out, H_out, W_out]` with `H_out = (H + 2 p - d (k - 1) - 1) / s + 1`, equal to
///   burn's `conv2d` with the same options.
pub fn conv2d_im2col<B: Backend>(
    x: Tensor<B, 4>,
    weight: Tensor<B, 4>,
    bias: Option<Tensor<B, 1>>,
    stride: usize,
    padding: usize,
    dilation: usize,
    columns: impl FnOnce(Tensor<B, 4>, ColumnSpec) -> Tensor<B, 3>,
) -> Tensor<B, 4> {
    let [b, c_in, h, w] = x.dims();
    let [c_out, _, k, _] = weight.dims();
    let spec = ColumnSpec { kernel: k, stride, padding, dilation };
    let (ho, wo) = (spec.out_len(h), spec.out_len(w));
    let cols = if k == 1 && stride == 1 && padding == 0 {
        x.reshape([b, c_in, h * w]) // [B, C_in, H W]
    } else {
        columns(x, spec) // [B, C_in k k, H_out W_out]
    };
    let wm = weight.reshape([1, c_out, c_in * k * k]).expand([b, c_out, c_in * k * k]);
    let mut out = wm.matmul(cols); // [B, C_out, H_out W_out]
    if let Some(bias) = bias {
        out = out + bias.reshape([1, c_out, 1]);
    }
    out.reshape([b, c_out, ho, wo])
}

/// 3D convolution (one group, cubic kernel, stride 1, symmetric zero padding) as im2col and a
/// GEMM.
///
/// - `x`: `[B, C_in, Z, Y, X]`; `weight`: `[C_out, C_in, k, k, k]`; `bias`: `[C_out]`.
/// - returns `[B, C_out, Z', Y', X']` with `Z' = Z + 2 p - k + 1`, equal to burn's `conv3d`.
pub fn conv3d_im2col<B: Backend>(
    x: Tensor<B, 5>,
    weight: Tensor<B, 5>,
    bias: Option<Tensor<B, 1>>,
    padding: usize,
) -> Tensor<B, 5> {
    let [b, c_in, z, y, xs] = x.dims();
    let [c_out, _, k, _, _] = weight.dims();
    let spec = ColumnSpec { kernel: k, stride: 1, padding, dilation: 1 };
    let (zo, yo, xo) = (spec.out_len(z), spec.out_len(y), spec.out_len(xs));
    let xp = if padding > 0 {
        let p = (padding, padding);
        x.pad([p, p, p], PadMode::Constant(0.0))
    } else {
        x
    };
    let n = zo * yo * xo;
    let mut taps = Vec::with_capacity(k * k * k);
    for kz in 0..k {
        for ky in 0..k {
            for kx in 0..k {
                let t = xp.clone().slice([0..b, 0..c_in, kz..kz + zo, ky..ky + yo, kx..kx + xo]); // [B, C_in, Z', Y', X']
                taps.push(t.reshape([b, c_in, 1, n]));
            }
        }
    }
    let cols = Tensor::cat(taps, 2).reshape([b, c_in * k * k * k, n]); // [B, C_in k^3, N]
    let kk = c_in * k * k * k;
    let wm = weight.reshape([1, c_out, kk]).expand([b, c_out, kk]);
    let mut out = wm.matmul(cols); // [B, C_out, N]
    if let Some(bias) = bias {
        out = out + bias.reshape([1, c_out, 1]);
    }
    out.reshape([b, c_out, zo, yo, xo])
}

/// Symmetric padding of a burn padding config, if it has one.
fn symmetric_padding(padding: &PaddingConfig2d) -> Option<usize> {
    match padding {
        PaddingConfig2d::Valid => Some(0),
        PaddingConfig2d::Explicit(t, l, b, r) if t == l && t == b && t == r => Some(*t),
        _ => None,
    }
}

/// A column-matrix operation, `[B, C_in, H, W]` to `[B, C_in k k, H_out W_out]`.
type ColumnsFn<B> = fn(Tensor<B, 4>, ColumnSpec) -> Tensor<B, 3>;

/// Runs a burn [`Conv2d`] with the chosen kernel; `x [B, C_in, H, W]` to `[B, C_out, H', W']`.
/// Layers im2col cannot express (groups, non-square kernels or strides, asymmetric or `Same`
/// padding) use the native op.
pub fn apply_conv2d<B: RenderOps>(conv: &Conv2d<B>, x: Tensor<B, 4>, kernel: ConvKernel) -> Tensor<B, 4> {
    let square = conv.kernel_size[0] == conv.kernel_size[1]
        && conv.stride[0] == conv.stride[1]
        && conv.dilation[0] == conv.dilation[1]
        && conv.groups == 1;
    let columns: Option<ColumnsFn<B>> = match kernel {
        ConvKernel::Im2col => Some(B::conv_columns),
        ConvKernel::Im2colSlices => Some(conv_columns_reference::<B>),
        ConvKernel::Native => None,
    };
    match (columns, symmetric_padding(&conv.padding)) {
        (Some(columns), Some(p)) if square => {
            let bias = conv.bias.as_ref().map(|b| b.val());
            conv2d_im2col(x, conv.weight.val(), bias, conv.stride[0], p, conv.dilation[0], columns)
        }
        _ => conv.forward(x),
    }
}

/// The positional encoding and its width, shared with the renderer's field network (one
/// definition: `sslcounter_render::fields`).
pub use sslcounter_render::fields::{encoded_width, positional_encoding};

/// A 2D convolution (no bias) followed by [`GroupNorm`] and an optional ReLU.
#[derive(Config, Debug)]
pub struct ConvNormConfig {
    /// Input and output channels.
    pub channels: [usize; 2],
    /// Square kernel size (odd); padding keeps `ceil(size / stride)`.
    #[config(default = 3)]
    pub kernel: usize,
    /// Stride on both axes.
    #[config(default = 1)]
    pub stride: usize,
    /// Dilation on both axes.
    #[config(default = 1)]
    pub dilation: usize,
    /// Preferred number of normalisation groups (see [`norm_groups`]).
    #[config(default = 8)]
    pub groups: usize,
    /// Whether a ReLU follows the normalisation.
    #[config(default = true)]
    pub relu: bool,
    /// How the convolution is computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
}

/// Convolution, group normalisation (batch-size independent) and ReLU.
#[derive(Module, Debug)]
pub struct ConvNorm<B: Backend> {
    /// The convolution.
    pub conv: Conv2d<B>,
    /// The normalisation.
    pub norm: GroupNorm<B>,
    /// Whether a ReLU follows.
    pub relu: bool,
    /// How the convolution is computed.
    #[module(skip)]
    pub kernel: ConvKernel,
}

impl ConvNormConfig {
    /// Builds the block with random convolution weights.
    pub fn init<B: Backend>(&self, device: &B::Device) -> ConvNorm<B> {
        let pad = self.dilation * (self.kernel.saturating_sub(1)) / 2;
        let conv = Conv2dConfig::new(self.channels, [self.kernel, self.kernel])
            .with_stride([self.stride, self.stride])
            .with_dilation([self.dilation, self.dilation])
            .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
            .with_bias(false)
            .init(device);
        let out = self.channels[1];
        ConvNorm {
            conv,
            norm: GroupNormConfig::new(norm_groups(out, self.groups), out).init(device),
            relu: self.relu,
            kernel: self.conv,
        }
    }

    /// Parameters of the block.
    pub fn num_params(&self) -> usize {
        self.channels[0] * self.channels[1] * self.kernel * self.kernel + 2 * self.channels[1]
    }

    /// Multiply-accumulates of the convolution for an output map of `out_hw` pixels.
    pub fn macs(&self, out_hw: [usize; 2]) -> u64 {
        (self.channels[0] * self.channels[1] * self.kernel * self.kernel) as u64
            * (out_hw[0] * out_hw[1]) as u64
    }
}

impl<B: RenderOps> ConvNorm<B> {
    /// `x [B, C_in, H, W]` to `[B, C_out, ceil(H / s), ceil(W / s)]`.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let y = self.norm.forward(apply_conv2d(&self.conv, x, self.kernel));
        if self.relu {
            relu(y)
        } else {
            y
        }
    }
}

/// A residual block of two 3x3 [`ConvNorm`]s: `relu(x + norm(conv(relu(norm(conv(x))))))`.
#[derive(Config, Debug)]
pub struct ResidualConfig {
    /// Channels in and out.
    pub channels: usize,
    /// Preferred number of normalisation groups.
    #[config(default = 8)]
    pub groups: usize,
    /// How the convolutions are computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
}

/// Two-convolution residual block at constant resolution.
#[derive(Module, Debug)]
pub struct Residual<B: Backend> {
    /// First convolution (with ReLU).
    pub first: ConvNorm<B>,
    /// Second convolution (ReLU after the skip sum).
    pub second: ConvNorm<B>,
}

impl ResidualConfig {
    fn conv(&self, relu: bool) -> ConvNormConfig {
        ConvNormConfig::new([self.channels, self.channels])
            .with_groups(self.groups)
            .with_relu(relu)
            .with_conv(self.conv)
    }

    /// Builds the block.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Residual<B> {
        Residual { first: self.conv(true).init(device), second: self.conv(false).init(device) }
    }

    /// Parameters of the block.
    pub fn num_params(&self) -> usize {
        2 * self.conv(true).num_params()
    }

    /// Multiply-accumulates on a map of `hw` pixels.
    pub fn macs(&self, hw: [usize; 2]) -> u64 {
        2 * self.conv(true).macs(hw)
    }
}

impl<B: RenderOps> Residual<B> {
    /// `x [B, C, H, W]` to `[B, C, H, W]`.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let y = self.second.forward(self.first.forward(x.clone()));
        relu(x + y)
    }
}

/// A 3x3x3 convolution (no bias) with group normalisation and a residual ReLU:
/// `relu(x + norm(conv3d(x)))`.
#[derive(Config, Debug)]
pub struct Residual3dConfig {
    /// Channels in and out.
    pub channels: usize,
    /// Preferred number of normalisation groups.
    #[config(default = 8)]
    pub groups: usize,
    /// How the convolution is computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
}

/// One-convolution residual block on a volume.
#[derive(Module, Debug)]
pub struct Residual3d<B: Backend> {
    /// The 3x3x3 convolution.
    pub conv: Conv3d<B>,
    /// The normalisation.
    pub norm: GroupNorm<B>,
    /// How the convolution is computed.
    #[module(skip)]
    pub kernel: ConvKernel,
}

impl Residual3dConfig {
    /// Builds the block.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Residual3d<B> {
        let c = self.channels;
        Residual3d {
            conv: Conv3dConfig::new([c, c], [3, 3, 3])
                .with_padding(PaddingConfig3d::Explicit(1, 1, 1))
                .with_bias(false)
                .init(device),
            norm: GroupNormConfig::new(norm_groups(c, self.groups), c).init(device),
            kernel: self.conv,
        }
    }

    /// Parameters of the block.
    pub fn num_params(&self) -> usize {
        27 * self.channels * self.channels + 2 * self.channels
    }

    /// Multiply-accumulates on a volume of `cells` voxels.
    pub fn macs(&self, cells: usize) -> u64 {
        (27 * self.channels * self.channels) as u64 * cells as u64
    }
}

impl<B: Backend> Residual3d<B> {
    /// `x [B, C, Z, Y, X]` to `[B, C, Z, Y, X]`.
    pub fn forward(&self, x: Tensor<B, 5>) -> Tensor<B, 5> {
        let y = match self.kernel {
            ConvKernel::Im2col | ConvKernel::Im2colSlices => {
                conv3d_im2col(x.clone(), self.conv.weight.val(), self.conv.bias.as_ref().map(|b| b.val()), 1)
            }
            ConvKernel::Native => self.conv.forward(x.clone()),
        };
        relu(x + self.norm.forward(y))
    }
}

/// A multi-layer perceptron: `hidden_layers` ReLU layers of width `hidden`, then a linear output.
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// Input width.
    pub d_input: usize,
    /// Hidden width.
    pub hidden: usize,
    /// Number of hidden (ReLU) layers; 0 makes the MLP a single linear map.
    pub hidden_layers: usize,
    /// Output width.
    pub d_output: usize,
}

/// See [`MlpConfig`].
#[derive(Module, Debug)]
pub struct Mlp<B: Backend> {
    /// Hidden layers, each followed by a ReLU.
    pub hidden: Vec<Linear<B>>,
    /// The output layer (no activation).
    pub output: Linear<B>,
}

impl MlpConfig {
    /// Builds the MLP with burn's default (Kaiming-uniform) initialisation.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Mlp<B> {
        let mut hidden = Vec::with_capacity(self.hidden_layers);
        let mut width = self.d_input;
        for _ in 0..self.hidden_layers {
            hidden.push(LinearConfig::new(width, self.hidden).init(device));
            width = self.hidden;
        }
        Mlp { hidden, output: LinearConfig::new(width, self.d_output).init(device) }
    }

    /// Width feeding the output layer.
    fn last_width(&self) -> usize {
        if self.hidden_layers == 0 {
            self.d_input
        } else {
            self.hidden
        }
    }

    /// Parameters (weights and biases).
    pub fn num_params(&self) -> usize {
        let mut n = 0;
        let mut width = self.d_input;
        for _ in 0..self.hidden_layers {
            n += width * self.hidden + self.hidden;
            width = self.hidden;
        }
        n + self.last_width() * self.d_output + self.d_output
    }

    /// Multiply-accumulates per input row.
    pub fn macs_per_row(&self) -> u64 {
        let mut n = 0;
        let mut width = self.d_input;
        for _ in 0..self.hidden_layers {
            n += width * self.hidden;
            width = self.hidden;
        }
        (n + self.last_width() * self.d_output) as u64
    }
}

impl<B: Backend> Mlp<B> {
    /// `x [N, d_input]` to `[N, d_output]`.
    pub fn forward(&self, x: Tensor<B, 2>) -> Tensor<B, 2> {
        let mut h = x;
        for layer in &self.hidden {
            h = relu(layer.forward(h));
        }
        self.output.forward(h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use burn::tensor::Distribution;

    type TestBackend = NdArray;

    fn values<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
        t.into_data().convert::<f32>().to_vec().unwrap()
    }

    fn max_diff(a: Vec<f32>, b: Vec<f32>) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn im2col_conv2d_matches_the_native_op_and_its_gradients() {
        type Ad = burn::backend::Autodiff<NdArray>;
        let d = Default::default();
        for (k, stride, dilation, pad, size) in
            [(3, 1, 1, 1, [7, 9]), (3, 2, 1, 1, [7, 10]), (3, 1, 2, 2, [8, 8]), (1, 1, 1, 0, [5, 6])]
        {
            let conv = Conv2dConfig::new([3, 4], [k, k])
                .with_stride([stride, stride])
                .with_dilation([dilation, dilation])
                .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
                .init::<Ad>(&d);
            let x = Tensor::<Ad, 4>::random([2, 3, size[0], size[1]], Distribution::Normal(0.0, 1.0), &d)
                .require_grad();
            let native = conv.forward(x.clone());
            let target = native.clone().detach() * 0.5 + 0.1;
            let g_native = (native.clone() - target.clone()).powi_scalar(2).sum().backward();
            let gx =
                |g: &<Ad as burn::tensor::backend::AutodiffBackend>::Gradients| values(x.grad(g).unwrap());
            let gw = |g: &<Ad as burn::tensor::backend::AutodiffBackend>::Gradients| {
                values(conv.weight.val().grad(g).unwrap())
            };
            // The fused columns (ndarray f32 has the CPU kernel) and burn's slices.
            for kernel in [ConvKernel::Im2col, ConvKernel::Im2colSlices] {
                let ours = apply_conv2d(&conv, x.clone(), kernel);
                assert_eq!(native.dims(), ours.dims());
                let g_ours = (ours.clone() - target.clone()).powi_scalar(2).sum().backward();
                assert!(max_diff(values(native.clone().inner()), values(ours.inner())) < 1e-4);
                assert!(max_diff(gx(&g_native), gx(&g_ours)) < 1e-3, "{kernel:?} k {k} s {stride}");
                assert!(max_diff(gw(&g_native), gw(&g_ours)) < 1e-3, "{kernel:?} k {k} s {stride}");
            }
        }
    }

    #[test]
    fn im2col_conv3d_matches_the_native_op() {
        let d = Default::default();
        let conv = Conv3dConfig::new([3, 5], [3, 3, 3])
            .with_padding(PaddingConfig3d::Explicit(1, 1, 1))
            .init::<TestBackend>(&d);
        let x = Tensor::<TestBackend, 5>::random([1, 3, 4, 5, 6], Distribution::Normal(0.0, 1.0), &d);
        let native = conv.forward(x.clone());
        let ours = conv3d_im2col(x, conv.weight.val(), conv.bias.as_ref().map(|b| b.val()), 1);
        assert_eq!(native.dims(), [1, 5, 4, 5, 6]);
        assert_eq!(ours.dims(), native.dims());
        assert!(max_diff(values(native), values(ours)) < 1e-4);
    }

    #[test]
    fn norm_groups_divide_the_channels() {
        assert_eq!(norm_groups(32, 8), 8);
        assert_eq!(norm_groups(12, 8), 6);
        assert_eq!(norm_groups(7, 8), 7);
        assert_eq!(norm_groups(3, 2), 1);
        assert_eq!(strided_size(47, 4), 12);
    }

    #[test]
    fn softplus_is_stable_and_inverse_round_trips() {
        let d = Default::default();
        let x = Tensor::<TestBackend, 1>::from_floats([-100.0, -1.0, 0.0, 1.0, 100.0], &d);
        let y = values(softplus(x));
        let want = [0.0f32, 0.313_261_7, std::f32::consts::LN_2, 1.313_261_7, 100.0];
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        assert!(y[0] >= 0.0);
        for target in [1e-4, 0.01, 0.5, 3.0] {
            let x = inverse_softplus(target);
            let back = (1.0 + x.exp()).ln();
            assert!((back - target).abs() < 1e-9 * target.max(1.0), "{target}");
        }
    }

    #[test]
    fn nearest_upsampling_repeats_and_crops() {
        let d = Default::default();
        let x = Tensor::<TestBackend, 1>::from_floats([1.0, 2.0, 3.0, 4.0], &d).reshape([1, 1, 2, 2]);
        let up = upsample2x_nearest(x, [3, 4]);
        assert_eq!(up.dims(), [1, 1, 3, 4]);
        assert_eq!(values(up), vec![1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0]);
    }

    #[test]
    fn analytic_parameter_counts_match_modules() {
        let d = Default::default();
        let c = ConvNormConfig::new([3, 8]).with_stride(2);
        assert_eq!(c.init::<TestBackend>(&d).num_params(), c.num_params());
        let r = ResidualConfig::new(8);
        assert_eq!(r.init::<TestBackend>(&d).num_params(), r.num_params());
        let r3 = Residual3dConfig::new(4);
        assert_eq!(r3.init::<TestBackend>(&d).num_params(), r3.num_params());
        for layers in [0, 2] {
            let m = MlpConfig::new(39, 16, layers, 3);
            assert_eq!(m.init::<TestBackend>(&d).num_params(), m.num_params());
        }
    }

    #[test]
    fn strided_conv_output_size() {
        let d = Default::default();
        let c = ConvNormConfig::new([3, 4]).with_stride(2).init::<TestBackend>(&d);
        let y = c.forward(Tensor::zeros([1, 3, 47, 64], &d));
        assert_eq!(y.dims(), [1, 4, 24, 32]);
        let dil = ConvNormConfig::new([4, 4]).with_dilation(2).init::<TestBackend>(&d);
        assert_eq!(dil.forward(y).dims(), [1, 4, 24, 32]);
    }
}
