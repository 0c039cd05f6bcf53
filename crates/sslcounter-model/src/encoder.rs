//! The multi-view 2D encoder (CountFormer-style, scaled to what CPUs can train): a convolutional
//! [`Backbone`] shared by all views, an FPN-like [`Fpn`] neck giving a feature pyramid at strides
//! 4, 8 and 16, and a CSRNet-like [`DensityHead`] predicting the image-level density map of every
//! view at stride 4.
//!
//! The backbone is a separate module with its own config and record ([`BackboneRecord`]): that is
//! the seam where pretrained weights go (see [`crate::SslCounter::load_backbone_record`]).

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use sslcounter_render::RenderOps;

use crate::blocks::{
    apply_conv2d, inverse_softplus, softplus, strided_size, upsample2x_nearest, ConvKernel, ConvNorm,
    ConvNormConfig, Residual, ResidualConfig,
};
use crate::error::{invalid, ModelError, ModelResult};

/// Strides of the pyramid levels relative to the input image, finest first.
pub const STRIDES: [usize; 3] = [4, 8, 16];

/// Number of pyramid levels.
pub const LEVELS: usize = STRIDES.len();

/// ImageNet channel means, applied by [`Backbone::forward`] (the convention a pretrained
/// backbone expects).
pub const IMAGE_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (see [`IMAGE_MEAN`]).
pub const IMAGE_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The one pixel-to-feature convention of the pyramid: the continuous feature-map coordinate
/// `x_l = u / s` of image pixel coordinate `u` (OpenCV convention: pixel `u` has its centre at
/// `u`) at a level of stride `s`, per axis. Feature cell `j` is therefore centred on pixel `s j`.
///
/// This is where the encoder's convolutions put their outputs. Every stride-2 convolution has a
/// 3x3 kernel and padding 1, so its output `j` reads inputs `2 j - 1, 2 j, 2 j + 1` and is centred
/// on input `2 j`; every stride-1 convolution (odd kernel `k`, dilation `d`, padding
/// `d (k - 1) / 2`) keeps centres. The `log2 s` stride-2 convolutions down to a level compose to
/// a centre at `s j`, not at `s j + (s - 1) / 2`, the centre of the pixel block `[s j, s j + s)`
/// that an average pooling (or an image resize, [`sslcounter_geometry::Intrinsics::scaled`])
/// would give; the two differ by 1.5, 3.5 and 7.5 pixels at strides 4, 8 and 16. The lifting
/// ([`crate::lifting::LiftingPlan`]) projects voxel centres with it, and the image density map of
/// [`DensityHead`] (stride 4) sits on the same cells.
pub fn pixel_to_feature(pixel: f64, stride: usize) -> f64 {
    pixel / stride.max(1) as f64
}

/// The inverse of [`pixel_to_feature`]: the pixel coordinate `s x_l` on which feature coordinate
/// `x_l` of a level of stride `s` is centred.
pub fn feature_to_pixel(feature: f64, stride: usize) -> f64 {
    feature * stride.max(1) as f64
}

/// Feature-map sizes `[H_l, W_l]` of the pyramid levels for an `[H, W]` image: `ceil(H / s)`
/// for `s` in [`STRIDES`] (what stride-2, padding-1 convolutions produce).
pub fn pyramid_sizes(image_hw: [usize; 2]) -> [[usize; 2]; LEVELS] {
    STRIDES.map(|s| [strided_size(image_hw[0], s), strided_size(image_hw[1], s)])
}

/// The shared 2D backbone: a two-convolution stem to stride 4, then one stage per pyramid level
/// (a stride-2 convolution between levels, `blocks` residual blocks in each).
#[derive(Config, Debug)]
pub struct BackboneConfig {
    /// Channels of the first stem convolution (stride 2).
    pub stem_channels: usize,
    /// Channels of the stages at strides 4, 8 and 16.
    pub channels: [usize; 3],
    /// Residual blocks per stage.
    #[config(default = 1)]
    pub blocks: usize,
    /// Preferred number of normalisation groups.
    #[config(default = 8)]
    pub groups: usize,
    /// How the convolutions are computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
}

/// See [`BackboneConfig`].
#[derive(Module, Debug)]
pub struct Backbone<B: Backend> {
    /// First stem convolution (stride 2).
    pub stem1: ConvNorm<B>,
    /// Second stem convolution (stride 4 overall).
    pub stem2: ConvNorm<B>,
    /// Residual blocks at stride 4.
    pub stage4: Vec<Residual<B>>,
    /// Stride-2 convolution from stride 4 to stride 8.
    pub down8: ConvNorm<B>,
    /// Residual blocks at stride 8.
    pub stage8: Vec<Residual<B>>,
    /// Stride-2 convolution from stride 8 to stride 16.
    pub down16: ConvNorm<B>,
    /// Residual blocks at stride 16.
    pub stage16: Vec<Residual<B>>,
}

impl BackboneConfig {
    fn stem_configs(&self) -> [ConvNormConfig; 2] {
        [
            ConvNormConfig::new([3, self.stem_channels])
                .with_stride(2)
                .with_groups(self.groups)
                .with_conv(self.conv),
            ConvNormConfig::new([self.stem_channels, self.channels[0]])
                .with_stride(2)
                .with_groups(self.groups)
                .with_conv(self.conv),
        ]
    }

    fn down_configs(&self) -> [ConvNormConfig; 2] {
        [0, 1].map(|i| {
            ConvNormConfig::new([self.channels[i], self.channels[i + 1]])
                .with_stride(2)
                .with_groups(self.groups)
                .with_conv(self.conv)
        })
    }

    fn block_config(&self, level: usize) -> ResidualConfig {
        ResidualConfig::new(self.channels[level]).with_groups(self.groups).with_conv(self.conv)
    }

    /// Builds the backbone with random weights.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Backbone<B> {
        let [stem1, stem2] = self.stem_configs();
        let [down8, down16] = self.down_configs();
        let stage = |level: usize| -> Vec<Residual<B>> {
            (0..self.blocks).map(|_| self.block_config(level).init(device)).collect()
        };
        Backbone {
            stem1: stem1.init(device),
            stem2: stem2.init(device),
            stage4: stage(0),
            down8: down8.init(device),
            stage8: stage(1),
            down16: down16.init(device),
            stage16: stage(2),
        }
    }

    /// Parameters of the backbone.
    pub fn num_params(&self) -> usize {
        let stem: usize = self.stem_configs().iter().map(ConvNormConfig::num_params).sum();
        let down: usize = self.down_configs().iter().map(ConvNormConfig::num_params).sum();
        let blocks: usize = (0..LEVELS).map(|l| self.blocks * self.block_config(l).num_params()).sum();
        stem + down + blocks
    }

    /// Multiply-accumulates for one `[H, W]` image.
    pub fn macs(&self, image_hw: [usize; 2]) -> u64 {
        let half = [strided_size(image_hw[0], 2), strided_size(image_hw[1], 2)];
        let sizes = pyramid_sizes(image_hw);
        let [s1, s2] = self.stem_configs();
        let mut macs = s1.macs(half) + s2.macs(sizes[0]);
        for (i, c) in self.down_configs().iter().enumerate() {
            macs += c.macs(sizes[i + 1]);
        }
        for (l, size) in sizes.iter().enumerate() {
            macs += self.blocks as u64 * self.block_config(l).macs(*size);
        }
        macs
    }
}

impl<B: RenderOps> Backbone<B> {
    /// Images `[V, 3, H, W]` (RGB in `[0, 1]`; normalised here with [`IMAGE_MEAN`] and
    /// [`IMAGE_STD`]) to the stage outputs `[V, C_l, ceil(H / s_l), ceil(W / s_l)]` for `s_l` in
    /// [`STRIDES`].
    pub fn forward(&self, images: Tensor<B, 4>) -> [Tensor<B, 4>; LEVELS] {
        let device = images.device();
        let mean = Tensor::<B, 1>::from_floats(IMAGE_MEAN, &device).reshape([1, 3, 1, 1]);
        let std = Tensor::<B, 1>::from_floats(IMAGE_STD, &device).reshape([1, 3, 1, 1]);
        let x = (images - mean) / std; // [V, 3, H, W]
        let x = self.stem2.forward(self.stem1.forward(x)); // [V, C_0, H/4, W/4]
        let run =
            |blocks: &[Residual<B>], x: Tensor<B, 4>| blocks.iter().fold(x, |x, block| block.forward(x));
        let f4 = run(&self.stage4, x);
        let f8 = run(&self.stage8, self.down8.forward(f4.clone())); // [V, C_1, H/8, W/8]
        let f16 = run(&self.stage16, self.down16.forward(f8.clone())); // [V, C_2, H/16, W/16]
        [f4, f8, f16]
    }
}

/// The FPN-like neck: 1x1 lateral projections to a common width, a top-down pathway with nearest
/// upsampling, and a 3x3 smoothing convolution per level.
#[derive(Config, Debug)]
pub struct FpnConfig {
    /// Input channels per level (the backbone's `channels`).
    pub in_channels: [usize; 3],
    /// Output channels of every level.
    pub channels: usize,
    /// Preferred number of normalisation groups.
    #[config(default = 8)]
    pub groups: usize,
    /// How the convolutions are computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
}

/// See [`FpnConfig`].
#[derive(Module, Debug)]
pub struct Fpn<B: Backend> {
    /// 1x1 lateral convolutions at strides 4, 8 and 16.
    pub lateral: [Conv2d<B>; LEVELS],
    /// 3x3 smoothing convolutions at strides 4, 8 and 16.
    pub smooth: [ConvNorm<B>; LEVELS],
    /// How the lateral convolutions are computed.
    #[module(skip)]
    pub kernel: ConvKernel,
}

impl FpnConfig {
    fn smooth_config(&self) -> ConvNormConfig {
        ConvNormConfig::new([self.channels, self.channels]).with_groups(self.groups).with_conv(self.conv)
    }

    /// Builds the neck.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Fpn<B> {
        Fpn {
            lateral: self.in_channels.map(|c| Conv2dConfig::new([c, self.channels], [1, 1]).init(device)),
            smooth: [0; LEVELS].map(|_| self.smooth_config().init(device)),
            kernel: self.conv,
        }
    }

    /// Parameters of the neck.
    pub fn num_params(&self) -> usize {
        let lateral: usize = self.in_channels.iter().map(|c| c * self.channels + self.channels).sum();
        lateral + LEVELS * self.smooth_config().num_params()
    }

    /// Multiply-accumulates for one `[H, W]` image.
    pub fn macs(&self, image_hw: [usize; 2]) -> u64 {
        pyramid_sizes(image_hw)
            .iter()
            .zip(self.in_channels)
            .map(|(s, c)| {
                let px = (s[0] * s[1]) as u64;
                (c * self.channels) as u64 * px + self.smooth_config().macs(*s)
            })
            .sum()
    }
}

impl<B: RenderOps> Fpn<B> {
    /// Backbone maps `[V, C_l, H_l, W_l]` to pyramid features `[V, F, H_l, W_l]`, finest first.
    pub fn forward(&self, levels: [Tensor<B, 4>; LEVELS]) -> [Tensor<B, 4>; LEVELS] {
        let [f4, f8, f16] = levels;
        let [l4, l8, l16] = &self.lateral;
        let [s4, s8, s16] = &self.smooth;
        // Top-down: each finer level adds the nearest-upsampled coarser one.
        let p16 = apply_conv2d(l16, f16, self.kernel); // [V, F, H/16, W/16]
        let p8 = apply_conv2d(l8, f8, self.kernel);
        let [_, _, h8, w8] = p8.dims();
        let p8 = p8 + upsample2x_nearest(p16.clone(), [h8, w8]); // [V, F, H/8, W/8]
        let p4 = apply_conv2d(l4, f4, self.kernel);
        let [_, _, h4, w4] = p4.dims();
        let p4 = p4 + upsample2x_nearest(p8.clone(), [h4, w4]); // [V, F, H/4, W/4]
        [s4.forward(p4), s8.forward(p8), s16.forward(p16)]
    }
}

/// CSRNet-like image density head: dilated 3x3 convolutions on the stride-4 features, then a
/// 1x1 convolution and a softplus.
#[derive(Config, Debug)]
pub struct DensityHeadConfig {
    /// Input channels (the FPN width).
    pub in_channels: usize,
    /// Hidden channels.
    pub hidden: usize,
    /// Number of dilated convolutions.
    #[config(default = 3)]
    pub layers: usize,
    /// Dilation of the hidden convolutions.
    #[config(default = 2)]
    pub dilation: usize,
    /// Preferred number of normalisation groups.
    #[config(default = 8)]
    pub groups: usize,
    /// How the convolutions are computed.
    #[config(default = "ConvKernel::Im2col")]
    pub conv: ConvKernel,
    /// Density per cell at initialisation (sets the output bias through the inverse softplus);
    /// small, so an untrained model predicts a sparse crowd rather than hundreds of people.
    #[config(default = 1e-3)]
    pub init_density: f64,
}

/// See [`DensityHeadConfig`].
#[derive(Module, Debug)]
pub struct DensityHead<B: Backend> {
    /// Dilated convolutions.
    pub hidden: Vec<ConvNorm<B>>,
    /// Output 1x1 convolution to one channel.
    pub output: Conv2d<B>,
    /// How the output convolution is computed.
    #[module(skip)]
    pub kernel: ConvKernel,
}

impl DensityHeadConfig {
    fn layer(&self, i: usize) -> ConvNormConfig {
        let c_in = if i == 0 { self.in_channels } else { self.hidden };
        ConvNormConfig::new([c_in, self.hidden])
            .with_dilation(self.dilation)
            .with_groups(self.groups)
            .with_conv(self.conv)
    }

    fn last_width(&self) -> usize {
        if self.layers == 0 {
            self.in_channels
        } else {
            self.hidden
        }
    }

    /// Builds the head.
    pub fn init<B: Backend>(&self, device: &B::Device) -> DensityHead<B> {
        let mut output = Conv2dConfig::new([self.last_width(), 1], [1, 1]).init(device);
        let bias = inverse_softplus(self.init_density);
        output.bias = Some(Param::from_tensor(Tensor::full([1], bias, device)));
        DensityHead {
            hidden: (0..self.layers).map(|i| self.layer(i).init(device)).collect(),
            output,
            kernel: self.conv,
        }
    }

    /// Parameters of the head.
    pub fn num_params(&self) -> usize {
        let hidden: usize = (0..self.layers).map(|i| self.layer(i).num_params()).sum();
        hidden + self.last_width() + 1
    }

    /// Multiply-accumulates for one `[H, W]` image.
    pub fn macs(&self, image_hw: [usize; 2]) -> u64 {
        let s = pyramid_sizes(image_hw)[0];
        let hidden: u64 = (0..self.layers).map(|i| self.layer(i).macs(s)).sum();
        hidden + (self.last_width() * s[0] * s[1]) as u64
    }
}

impl<B: RenderOps> DensityHead<B> {
    /// Stride-4 features `[V, F, H/4, W/4]` to density maps `[V, 1, H/4, W/4]`, non-negative, in
    /// people per map cell (a map sums to the view's count).
    pub fn forward(&self, features: Tensor<B, 4>) -> Tensor<B, 4> {
        let mut x = features;
        for layer in &self.hidden {
            x = layer.forward(x);
        }
        softplus(apply_conv2d(&self.output, x, self.kernel))
    }
}

/// The whole 2D encoder.
#[derive(Config, Debug)]
pub struct EncoderConfig {
    /// The shared backbone.
    pub backbone: BackboneConfig,
    /// The pyramid neck; its `in_channels` must equal the backbone's `channels`.
    pub fpn: FpnConfig,
    /// The image density head; its `in_channels` must equal the neck's `channels`.
    pub density: DensityHeadConfig,
}

/// See [`EncoderConfig`].
#[derive(Module, Debug)]
pub struct Encoder<B: Backend> {
    /// Shared backbone (the pretrained-weights seam).
    pub backbone: Backbone<B>,
    /// Feature pyramid neck.
    pub fpn: Fpn<B>,
    /// Image-level density head.
    pub density: DensityHead<B>,
}

/// What the encoder gives for one multi-view frame.
#[derive(Debug, Clone)]
pub struct EncoderOutput<B: Backend> {
    /// Pyramid features `[V, F, ceil(H / s), ceil(W / s)]` for `s` in [`STRIDES`], finest first.
    pub pyramid: [Tensor<B, 4>; LEVELS],
    /// Image density maps `[V, 1, ceil(H / 4), ceil(W / 4)]`, people per cell, non-negative.
    pub density: Tensor<B, 4>,
}

impl EncoderConfig {
    /// Checks that the channel counts chain.
    pub fn validate(&self) -> ModelResult<()> {
        if self.fpn.in_channels != self.backbone.channels {
            return Err(invalid(
                "encoder.fpn.in_channels",
                format!(
                    "{:?} differs from the backbone's channels {:?}",
                    self.fpn.in_channels, self.backbone.channels
                ),
            ));
        }
        if self.density.in_channels != self.fpn.channels {
            return Err(invalid(
                "encoder.density.in_channels",
                format!("{} differs from the FPN width {}", self.density.in_channels, self.fpn.channels),
            ));
        }
        let zero = self.backbone.stem_channels == 0
            || self.backbone.channels.contains(&0)
            || self.fpn.channels == 0
            || self.density.hidden == 0;
        if zero {
            return Err(invalid("encoder", "every channel count must be at least 1"));
        }
        if !(self.density.init_density > 0.0 && self.density.init_density.is_finite()) {
            return Err(invalid(
                "encoder.density.init_density",
                format!("{} is not a positive density", self.density.init_density),
            ));
        }
        Ok(())
    }

    /// Builds the encoder (call [`EncoderConfig::validate`] first; [`crate::SslCounterConfig`]
    /// does).
    pub fn init<B: Backend>(&self, device: &B::Device) -> Encoder<B> {
        Encoder {
            backbone: self.backbone.init(device),
            fpn: self.fpn.init(device),
            density: self.density.init(device),
        }
    }

    /// Parameters of the encoder.
    pub fn num_params(&self) -> usize {
        self.backbone.num_params() + self.fpn.num_params() + self.density.num_params()
    }

    /// Multiply-accumulates for one `[H, W]` image (one view).
    pub fn macs(&self, image_hw: [usize; 2]) -> u64 {
        self.backbone.macs(image_hw) + self.fpn.macs(image_hw) + self.density.macs(image_hw)
    }
}

impl<B: RenderOps> Encoder<B> {
    /// Images `[V, 3, H, W]` (RGB in `[0, 1]`, `H, W >= 16`) to pyramid features and image
    /// density maps.
    pub fn forward(&self, images: Tensor<B, 4>) -> ModelResult<EncoderOutput<B>> {
        let dims = images.dims();
        if dims[1] != 3 || dims[0] == 0 || dims[2] < STRIDES[2] || dims[3] < STRIDES[2] {
            return Err(ModelError::Shape {
                what: "images",
                expected: "[V >= 1, 3, H >= 16, W >= 16]".into(),
                got: dims.to_vec(),
            });
        }
        let pyramid = self.fpn.forward(self.backbone.forward(images));
        let density = self.density.forward(pyramid[0].clone());
        Ok(EncoderOutput { pyramid, density })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    type TestBackend = NdArray;

    fn config() -> EncoderConfig {
        EncoderConfig::new(
            BackboneConfig::new(4, [8, 8, 16]),
            FpnConfig::new([8, 8, 16], 8),
            DensityHeadConfig::new(8, 8),
        )
    }

    #[test]
    fn pyramid_shapes_for_odd_sizes() {
        assert_eq!(pyramid_sizes([48, 64]), [[12, 16], [6, 8], [3, 4]]);
        assert_eq!(pyramid_sizes([50, 70]), [[13, 18], [7, 9], [4, 5]]);
        let d = Default::default();
        let enc = config().init::<TestBackend>(&d);
        let out = enc.forward(Tensor::zeros([2, 3, 50, 70], &d)).unwrap();
        assert_eq!(out.pyramid[0].dims(), [2, 8, 13, 18]);
        assert_eq!(out.pyramid[1].dims(), [2, 8, 7, 9]);
        assert_eq!(out.pyramid[2].dims(), [2, 8, 4, 5]);
        assert_eq!(out.density.dims(), [2, 1, 13, 18]);
        assert_eq!(enc.num_params(), config().num_params());
    }

    #[test]
    fn untrained_density_is_small_and_non_negative() {
        let d = Default::default();
        let enc = config().init::<TestBackend>(&d);
        let images = Tensor::<TestBackend, 4>::full([1, 3, 32, 32], 0.5, &d);
        let density: Vec<f32> =
            enc.forward(images).unwrap().density.into_data().convert::<f32>().to_vec().unwrap();
        assert!(density.iter().all(|v| *v >= 0.0 && v.is_finite()));
        let mean = density.iter().sum::<f32>() / density.len() as f32;
        assert!(mean < 0.1, "mean initial density {mean}");
    }

    /// The claim behind [`pixel_to_feature`], checked on the encoder's own convolution modules
    /// (their strides, kernels, paddings and dilations, with the weights set to one and no bias
    /// so that no path cancels): the pixels that reach feature cell `j` of the level of stride
    /// `s` span a window centred on pixel `s j` on both axes, for every pyramid level (backbone
    /// and neck) and for the stride-4 density map.
    #[test]
    fn feature_cell_j_is_centred_on_pixel_s_j() {
        use burn::backend::Autodiff;
        type Grad = Autodiff<NdArray>;
        let d = Default::default();
        let enc = config().init::<Grad>(&d);
        let ones = |c: &Conv2d<Grad>| {
            let mut c = c.clone();
            c.weight = Param::from_tensor(c.weight.val().ones_like());
            c.bias = None;
            c
        };
        let residual = |blocks: &[Residual<Grad>]| -> Vec<Conv2d<Grad>> {
            blocks.iter().flat_map(|r| [ones(&r.first.conv), ones(&r.second.conv)]).collect()
        };
        let b = &enc.backbone;
        let mut chain4 = vec![ones(&b.stem1.conv), ones(&b.stem2.conv)];
        chain4.extend(residual(&b.stage4));
        let mut chain8 = chain4.clone();
        chain8.push(ones(&b.down8.conv));
        chain8.extend(residual(&b.stage8));
        let mut chain16 = chain8.clone();
        chain16.push(ones(&b.down16.conv));
        chain16.extend(residual(&b.stage16));
        let neck = |l: usize| [ones(&enc.fpn.lateral[l]), ones(&enc.fpn.smooth[l].conv)];
        let mut density = chain4.clone();
        density.extend(neck(0));
        density.extend(enc.density.hidden.iter().map(|h| ones(&h.conv)));
        density.push(ones(&enc.density.output));
        let mut levels: Vec<(String, usize, Vec<Conv2d<Grad>>)> = Vec::new();
        for (l, chain) in [chain4, chain8, chain16].into_iter().enumerate() {
            let mut with_neck = chain.clone();
            with_neck.extend(neck(l));
            levels.push((format!("backbone stride {}", STRIDES[l]), STRIDES[l], chain));
            levels.push((format!("pyramid stride {}", STRIDES[l]), STRIDES[l], with_neck));
        }
        levels.push(("density map".into(), STRIDES[0], density));

        let (h, w) = (224usize, 240usize); // neither a multiple of 16 in cells per side
        let sizes = pyramid_sizes([h, w]);
        for (name, s, chain) in &levels {
            // Cells centred on pixels (96, 128) and (112, 144): receptive fields clear of the border.
            for [py, px] in [[96usize, 128usize], [112, 144]] {
                let (jy, jx) = (py / s, px / s);
                let image = Tensor::<Grad, 4>::zeros([1, 3, h, w], &d).require_grad();
                let out = chain.iter().fold(image.clone(), |x, c| c.forward(x));
                let level = STRIDES.iter().position(|v| v == s).unwrap();
                assert_eq!(out.dims()[2..], sizes[level], "{name}");
                let channels = out.dims()[1];
                let cell = out.slice([0..1, 0..channels, jy..jy + 1, jx..jx + 1]).sum();
                let grad = image.grad(&cell.backward()).unwrap();
                let reach: Vec<f32> = grad.sum_dim(1).into_data().convert::<f32>().to_vec().unwrap();
                let rows: Vec<usize> = (0..h).filter(|y| (0..w).any(|x| reach[y * w + x] > 0.0)).collect();
                let cols: Vec<usize> = (0..w).filter(|x| (0..h).any(|y| reach[y * w + x] > 0.0)).collect();
                let (r0, r1, c0, c1) = (rows[0], rows[rows.len() - 1], cols[0], cols[cols.len() - 1]);
                assert!(r0 > 0 && c0 > 0 && r1 < h - 1 && c1 < w - 1, "{name}: field clipped by the border");
                let centre = [(r0 + r1) as f64 / 2.0, (c0 + c1) as f64 / 2.0];
                let want = [feature_to_pixel(jy as f64, *s), feature_to_pixel(jx as f64, *s)];
                assert_eq!(
                    centre, want,
                    "{name}: cell ({jy}, {jx}) reads rows {r0}..={r1}, cols {c0}..={c1}"
                );
                assert_eq!(pixel_to_feature(want[0], *s), jy as f64);
            }
        }
    }

    #[test]
    fn mismatched_channels_and_tiny_images_are_rejected() {
        let mut c = config();
        c.fpn.in_channels = [8, 8, 8];
        assert!(c.validate().is_err());
        assert!(config().validate().is_ok());
        let d = Default::default();
        let enc = config().init::<TestBackend>(&d);
        assert!(enc.forward(Tensor::zeros([1, 3, 8, 64], &d)).is_err());
        assert!(enc.forward(Tensor::zeros([1, 1, 32, 32], &d)).is_err());
    }
}
