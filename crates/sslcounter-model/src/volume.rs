//! The small 3D network that turns fused voxel features into the scene volume `V [B, C, Z, Y, X]`.
//!
//! Two interchangeable bodies ([`VolumeNetKind`]):
//! - [`VolumeNetKind::HeightStacked`] (default): the volume is viewed as a bird's-eye image whose
//!   channels are the `C Z` (channel, height) pairs, `[B, C Z, Y, X]`, and processed with 3x3 2D
//!   convolutions. Every layer mixes all heights. Its weights depend on the grid height `Z`
//!   ([`VolumeNetConfig::depth`]). It does more multiply-accumulates than the 3D body but as one
//!   well-shaped matrix product per layer, and measured faster on CPU (the `volume_timing`
//!   example, forward + backward on the `small` shape with burn-ndarray on a shared 2-core
//!   machine: 0.33 s height-stacked against 0.78 s for `Conv3d`, both with im2col; 30 to 60 s with
//!   the backend's native convolutions).
//! - [`VolumeNetKind::Conv3d`]: 3x3x3 convolutions, independent of the grid size; the choice for
//!   GPU backends (the `paper` preset).
//!
//! Both start with a per-voxel 1x1 projection of the fused features to `C` channels and end with
//! a per-voxel 1x1 projection to the output channels (no activation: V is read by trilinear
//! lookup). Convolutions run as [`ConvKernel`] says (im2col by default).

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};
use sslcounter_render::RenderOps;

use crate::blocks::{apply_conv2d, ConvKernel, ConvNorm, ConvNormConfig, Residual3d, Residual3dConfig};
use crate::error::{invalid, ModelError, ModelResult};

/// Which body the volume network uses (see the module documentation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum VolumeNetKind {
    /// 3x3 2D convolutions over `[B, C Z, Y, X]` (height stacked into channels).
    #[default]
    HeightStacked,
    /// 3x3x3 convolutions over `[B, C, Z, Y, X]`.
    Conv3d,
}

/// The 3D network.
#[derive(Config, Debug)]
pub struct VolumeNetConfig {
    /// Channels of the fused voxel features (the lifting's `2 F L`).
    pub in_channels: usize,
    /// Working channels `C` per voxel.
    pub channels: usize,
    /// Output channels of the volume V.
    pub out_channels: usize,
    /// Number of residual convolution blocks.
    #[config(default = 2)]
    pub blocks: usize,
    /// Grid height `Z` (cells along world z). The height-stacked body's weights are sized for it;
    /// the 3D body ignores it.
    pub depth: usize,
    /// Which body.
    #[config(default = "VolumeNetKind::HeightStacked")]
    pub kind: VolumeNetKind,
    /// Preferred number of normalisation groups.
    #[config(default = 8)]
    pub groups: usize,
    /// How the convolutions are computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
}

/// A residual block of either body.
#[derive(Module, Debug)]
pub enum VolumeBlock<B: Backend> {
    /// `relu(x + norm(conv2d(x)))` on `[B, C Z, Y, X]`.
    HeightStacked(ConvNorm<B>),
    /// `relu(x + norm(conv3d(x)))` on `[B, C, Z, Y, X]`.
    Conv3d(Residual3d<B>),
}

/// See [`VolumeNetConfig`].
#[derive(Module, Debug)]
pub struct VolumeNet<B: Backend> {
    /// Per-voxel projection of the fused features to `C` channels (1x1, normalised, ReLU).
    pub input: ConvNorm<B>,
    /// Residual blocks.
    pub blocks: Vec<VolumeBlock<B>>,
    /// Per-voxel projection to the output channels (1x1, linear).
    pub output: Conv2d<B>,
    /// Grid height the height-stacked blocks are sized for.
    pub depth: usize,
    /// How the output convolution is computed.
    #[module(skip)]
    pub kernel: ConvKernel,
}

impl VolumeNetConfig {
    fn input_config(&self) -> ConvNormConfig {
        ConvNormConfig::new([self.in_channels, self.channels])
            .with_kernel(1)
            .with_groups(self.groups)
            .with_conv(self.conv)
    }

    fn stacked_config(&self) -> ConvNormConfig {
        let c = self.channels * self.depth;
        ConvNormConfig::new([c, c]).with_groups(self.groups).with_relu(false).with_conv(self.conv)
    }

    fn conv3d_config(&self) -> Residual3dConfig {
        Residual3dConfig::new(self.channels).with_groups(self.groups).with_conv(self.conv)
    }

    /// Checks the sizes.
    pub fn validate(&self) -> ModelResult<()> {
        if self.in_channels == 0 || self.channels == 0 || self.out_channels == 0 || self.depth == 0 {
            return Err(invalid("volume", "channel counts and the grid depth must be at least 1"));
        }
        Ok(())
    }

    /// Builds the network.
    pub fn init<B: Backend>(&self, device: &B::Device) -> VolumeNet<B> {
        let blocks = (0..self.blocks)
            .map(|_| match self.kind {
                VolumeNetKind::HeightStacked => {
                    VolumeBlock::HeightStacked(self.stacked_config().init(device))
                }
                VolumeNetKind::Conv3d => VolumeBlock::Conv3d(self.conv3d_config().init(device)),
            })
            .collect();
        VolumeNet {
            input: self.input_config().init(device),
            blocks,
            output: Conv2dConfig::new([self.channels, self.out_channels], [1, 1]).init(device),
            depth: self.depth,
            kernel: self.conv,
        }
    }

    /// Parameters of the network.
    pub fn num_params(&self) -> usize {
        let block = match self.kind {
            VolumeNetKind::HeightStacked => self.stacked_config().num_params(),
            VolumeNetKind::Conv3d => self.conv3d_config().num_params(),
        };
        self.input_config().num_params()
            + self.blocks * block
            + self.channels * self.out_channels
            + self.out_channels
    }

    /// Multiply-accumulates for a grid of `dims = [nx, ny, nz]` cells.
    pub fn macs(&self, dims: [usize; 3]) -> u64 {
        let [nx, ny, nz] = dims;
        let cells = nx * ny * nz;
        let block = match self.kind {
            VolumeNetKind::HeightStacked => self.stacked_config().macs([ny, nx]),
            VolumeNetKind::Conv3d => self.conv3d_config().macs(cells),
        };
        self.input_config().macs([cells, 1])
            + self.blocks as u64 * block
            + (self.channels * self.out_channels * cells) as u64
    }
}

impl<B: RenderOps> VolumeNet<B> {
    /// Fused voxel features `[B, C_in, N]` (`N = Z Y X`, `[Z, Y, X]` row-major) for a grid of
    /// `dims = [nx, ny, nz]` cells to the volume `[B, C_out, Z, Y, X]`.
    pub fn forward(&self, fused: Tensor<B, 3>, dims: [usize; 3]) -> ModelResult<Tensor<B, 5>> {
        let [nx, ny, nz] = dims;
        let [b, c_in, n] = fused.dims();
        if n != nx * ny * nz {
            return Err(ModelError::Shape {
                what: "fused voxel features",
                expected: format!("[B, C, {}] for a {:?} grid", nx * ny * nz, dims),
                got: vec![b, c_in, n],
            });
        }
        let stacked = self.blocks.iter().any(|blk| matches!(blk, VolumeBlock::HeightStacked(_)));
        if stacked && nz != self.depth {
            return Err(invalid(
                "grid",
                format!(
                    "the height-stacked volume network is sized for {} cells along z, the grid has {nz}",
                    self.depth
                ),
            ));
        }
        let x = self.input.forward(fused.reshape([b, c_in, nz * ny, nx])); // [B, C, Z Y, X]
        let c = x.dims()[1];
        let mut x = x.reshape([b, c, nz, ny, nx]); // [B, C, Z, Y, X]
        for block in &self.blocks {
            x = match block {
                VolumeBlock::HeightStacked(conv) => {
                    let flat = x.reshape([b, c * nz, ny, nx]); // [B, C Z, Y, X]
                    let y = burn::tensor::activation::relu(flat.clone() + conv.forward(flat));
                    y.reshape([b, c, nz, ny, nx])
                }
                VolumeBlock::Conv3d(conv) => conv.forward(x),
            };
        }
        let out = apply_conv2d(&self.output, x.reshape([b, c, nz * ny, nx]), self.kernel); // [B, C_out, Z Y, X]
        let c_out = out.dims()[1];
        Ok(out.reshape([b, c_out, nz, ny, nx]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    type TestBackend = NdArray;

    #[test]
    fn both_bodies_give_the_volume_shape_and_their_parameter_counts() {
        let d = Default::default();
        for kind in [VolumeNetKind::HeightStacked, VolumeNetKind::Conv3d] {
            let cfg = VolumeNetConfig::new(12, 4, 6, 3).with_kind(kind);
            let net = cfg.init::<TestBackend>(&d);
            assert_eq!(net.num_params(), cfg.num_params(), "{kind:?}");
            let v = net.forward(Tensor::ones([1, 12, 3 * 5 * 7], &d), [7, 5, 3]).unwrap();
            assert_eq!(v.dims(), [1, 6, 3, 5, 7]);
        }
    }

    #[test]
    fn stacked_body_rejects_another_grid_height() {
        let d = Default::default();
        let net = VolumeNetConfig::new(12, 4, 6, 3).init::<TestBackend>(&d);
        assert!(net.forward(Tensor::ones([1, 12, 2 * 5 * 7], &d), [7, 5, 2]).is_err());
        assert!(net.forward(Tensor::ones([1, 12, 10], &d), [7, 5, 3]).is_err());
        let net3d =
            VolumeNetConfig::new(12, 4, 6, 3).with_kind(VolumeNetKind::Conv3d).init::<TestBackend>(&d);
        assert!(net3d.forward(Tensor::ones([1, 12, 2 * 5 * 7], &d), [7, 5, 2]).is_ok());
    }
}
