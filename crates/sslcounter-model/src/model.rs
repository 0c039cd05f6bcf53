//! The assembled SSLCounter network: encoder, lifting, volume network and fields, with one
//! nested config and the `tiny`, `small` and `paper` presets.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use sslcounter_geometry::{Camera, VoxelGrid};
use sslcounter_render::{trilinear, RenderOps, TrilinearMethod};

use crate::blocks::ConvKernel;
use crate::encoder::{
    pyramid_sizes, Backbone, BackboneConfig, BackboneRecord, DensityHeadConfig, Encoder, EncoderConfig,
    FpnConfig,
};
use crate::error::{invalid, ModelError, ModelResult};
use crate::fields::{FieldOutputs, Fields, FieldsConfig};
use crate::lifting::{Lifting, LiftingConfig, LiftingPlan};
use crate::volume::{VolumeNet, VolumeNetConfig, VolumeNetKind};

/// A named network size: what a training config's `model` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelPreset {
    /// Seconds per run on a CPU: the test suite's size.
    Tiny,
    /// The CPU reproduction's size.
    Small,
    /// The paper's widths and input size.
    Paper,
}

impl ModelPreset {
    /// Every preset, smallest first.
    pub const ALL: [ModelPreset; 3] = [ModelPreset::Tiny, ModelPreset::Small, ModelPreset::Paper];

    /// The name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ModelPreset::Tiny => "tiny",
            ModelPreset::Small => "small",
            ModelPreset::Paper => "paper",
        }
    }
}

impl std::fmt::Display for ModelPreset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ModelPreset {
    type Err = ModelError;

    fn from_str(s: &str) -> ModelResult<Self> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| invalid("preset", format!("unknown preset {s:?}; expected tiny, small or paper")))
    }
}

/// The whole network's configuration.
///
/// The sub-configs must chain: the lifting's `channels` equal the FPN width, the volume
/// network's `in_channels` equal the lifting's `2 F L` output, and the fields' `feature_channels`
/// equal the volume's `out_channels` ([`SslCounterConfig::validate`] checks it). `image_size` and
/// `grid_dims` are the nominal frame shape the preset is meant for (used by
/// [`SslCounterConfig::cost`]); the network itself runs on any image size (at least 16 pixels a
/// side) and any grid, except that the height-stacked volume network needs the grid height it was
/// built for.
#[derive(Config, Debug)]
pub struct SslCounterConfig {
    /// The 2D encoder.
    pub encoder: EncoderConfig,
    /// The multi-view fusion.
    pub lifting: LiftingConfig,
    /// The 3D network producing V.
    pub volume: VolumeNetConfig,
    /// The SDF, colour and density fields.
    pub fields: FieldsConfig,
    /// Trilinear lookup implementation used to read V at query points.
    #[config(default = "TrilinearMethod::Fused")]
    pub trilinear: TrilinearMethod,
    /// Nominal input image size `[H, W]`.
    pub image_size: [usize; 2],
    /// Nominal voxel grid `[nx, ny, nz]`.
    pub grid_dims: [usize; 3],
}

/// Sizes that differ between presets.
struct PresetSizes {
    stem: usize,
    backbone: [usize; 3],
    blocks: usize,
    fpn: usize,
    density_hidden: usize,
    density_layers: usize,
    volume_channels: usize,
    volume_out: usize,
    volume_blocks: usize,
    kind: VolumeNetKind,
    field_hidden: usize,
    trunk_layers: usize,
    groups: usize,
    conv: ConvKernel,
    image_size: [usize; 2],
    grid_dims: [usize; 3],
}

impl PresetSizes {
    fn config(&self) -> SslCounterConfig {
        let encoder = EncoderConfig::new(
            BackboneConfig::new(self.stem, self.backbone)
                .with_blocks(self.blocks)
                .with_groups(self.groups)
                .with_conv(self.conv),
            FpnConfig::new(self.backbone, self.fpn).with_groups(self.groups).with_conv(self.conv),
            DensityHeadConfig::new(self.fpn, self.density_hidden)
                .with_layers(self.density_layers)
                .with_groups(self.groups)
                .with_conv(self.conv),
        );
        let lifting = LiftingConfig::new(self.fpn);
        let volume = VolumeNetConfig::new(
            lifting.out_channels(),
            self.volume_channels,
            self.volume_out,
            self.grid_dims[2],
        )
        .with_blocks(self.volume_blocks)
        .with_kind(self.kind)
        .with_groups(self.groups)
        .with_conv(self.conv);
        let fields =
            FieldsConfig::new(self.volume_out, self.field_hidden).with_trunk_layers(self.trunk_layers);
        SslCounterConfig::new(encoder, lifting, volume, fields, self.image_size, self.grid_dims)
    }
}

impl SslCounterConfig {
    /// The same network with every convolution (encoder and volume network) computed as `conv`
    /// says; the weights' shapes do not change, so records load either way.
    pub fn with_conv_kernel(mut self, conv: ConvKernel) -> Self {
        self.encoder.backbone.conv = conv;
        self.encoder.fpn.conv = conv;
        self.encoder.density.conv = conv;
        self.volume.conv = conv;
        self
    }

    /// Test scale: 48x64 images, a 16x16x4 grid, channel counts of 4 to 16; im2col convolutions
    /// and the height-stacked volume network (the fast combination on CPU).
    pub fn tiny() -> Self {
        PresetSizes {
            stem: 4,
            backbone: [8, 8, 16],
            blocks: 1,
            fpn: 8,
            density_hidden: 8,
            density_layers: 2,
            volume_channels: 8,
            volume_out: 8,
            volume_blocks: 1,
            kind: VolumeNetKind::HeightStacked,
            field_hidden: 16,
            trunk_layers: 1,
            groups: 4,
            conv: ConvKernel::Im2col,
            image_size: [48, 64],
            grid_dims: [16, 16, 4],
        }
        .config()
    }

    /// CPU reproduction scale: 96x128 images, a 48x48x8 grid, 32-channel pyramid, 16-channel
    /// volume, 64-wide fields; im2col convolutions and the height-stacked volume network.
    pub fn small() -> Self {
        PresetSizes {
            stem: 16,
            backbone: [16, 32, 64],
            blocks: 1,
            fpn: 32,
            density_hidden: 32,
            density_layers: 3,
            volume_channels: 16,
            volume_out: 16,
            volume_blocks: 2,
            kind: VolumeNetKind::HeightStacked,
            field_hidden: 64,
            trunk_layers: 1,
            groups: 8,
            conv: ConvKernel::Im2col,
            image_size: [96, 128],
            grid_dims: [48, 48, 8],
        }
        .config()
    }

    /// GPU scale, nearer CountFormer's sizes: 576x768 images (PETS2009's native size), a
    /// 160x160x16 grid, a 64-128-256 backbone with a 128-wide pyramid, a 32-channel volume built
    /// with 3D convolutions, 128-wide fields; the backend's native convolutions (GPU kernels).
    pub fn paper() -> Self {
        PresetSizes {
            stem: 32,
            backbone: [64, 128, 256],
            blocks: 2,
            fpn: 128,
            density_hidden: 128,
            density_layers: 3,
            volume_channels: 32,
            volume_out: 32,
            volume_blocks: 4,
            kind: VolumeNetKind::Conv3d,
            field_hidden: 128,
            trunk_layers: 2,
            groups: 8,
            conv: ConvKernel::Native,
            image_size: [576, 768],
            grid_dims: [160, 160, 16],
        }
        .config()
    }

    /// The configuration of a preset.
    pub fn preset(preset: ModelPreset) -> Self {
        match preset {
            ModelPreset::Tiny => Self::tiny(),
            ModelPreset::Small => Self::small(),
            ModelPreset::Paper => Self::paper(),
        }
    }

    /// Checks every sub-config and that their channel counts chain.
    pub fn validate(&self) -> ModelResult<()> {
        self.encoder.validate()?;
        self.volume.validate()?;
        self.fields.validate()?;
        if self.lifting.channels != self.encoder.fpn.channels {
            return Err(invalid(
                "lifting.channels",
                format!("{} differs from the FPN width {}", self.lifting.channels, self.encoder.fpn.channels),
            ));
        }
        if self.volume.in_channels != self.lifting.out_channels() {
            return Err(invalid(
                "volume.in_channels",
                format!(
                    "{} differs from the lifting's output {}",
                    self.volume.in_channels,
                    self.lifting.out_channels()
                ),
            ));
        }
        if self.fields.feature_channels != self.volume.out_channels {
            return Err(invalid(
                "fields.feature_channels",
                format!(
                    "{} differs from the volume's channels {}",
                    self.fields.feature_channels, self.volume.out_channels
                ),
            ));
        }
        if self.volume.kind == VolumeNetKind::HeightStacked && self.volume.depth != self.grid_dims[2] {
            return Err(invalid(
                "volume.depth",
                format!("{} differs from the grid height {}", self.volume.depth, self.grid_dims[2]),
            ));
        }
        Ok(())
    }

    /// Validates and builds the network with random weights (the geometric SDF initialisation and
    /// the small initial densities included).
    pub fn init<B: Backend>(&self, device: &B::Device) -> ModelResult<SslCounter<B>> {
        self.validate()?;
        Ok(SslCounter {
            encoder: self.encoder.init(device),
            lifting: self.lifting.init(device),
            volume_net: self.volume.init(device),
            fields: self.fields.init(device),
            trilinear: self.trilinear,
        })
    }

    /// Parameters of the network (analytic; equals burn's `num_params` of the built module).
    pub fn num_params(&self) -> usize {
        self.encoder.num_params()
            + self.lifting.num_params()
            + self.volume.num_params()
            + self.fields.num_params()
    }
}

/// The SSLCounter network (see the crate documentation for the data flow).
#[derive(Module, Debug)]
pub struct SslCounter<B: Backend> {
    /// Shared 2D encoder with the image density head.
    pub encoder: Encoder<B>,
    /// Multi-view fusion into voxel features.
    pub lifting: Lifting<B>,
    /// 3D network producing V.
    pub volume_net: VolumeNet<B>,
    /// SDF, colour and density fields.
    pub fields: Fields<B>,
    /// Trilinear lookup implementation.
    #[module(skip)]
    pub trilinear: TrilinearMethod,
}

/// The network's outputs for one multi-view frame.
#[derive(Debug, Clone)]
pub struct SslCounterOutput<B: Backend> {
    /// Image density maps `[V, 1, ceil(H / 4), ceil(W / 4)]`, people per map cell (a view's map
    /// sums to that view's count), non-negative.
    pub image_density: Tensor<B, 4>,
    /// Scene feature volume `V [1, C, Z, Y, X]` over the grid's box.
    pub volume: Tensor<B, 5>,
    /// Scene density `[1, 1, Z, Y, X]`: `phi_Density` at the voxel centres, people per voxel,
    /// non-negative; its sum is the scene count.
    pub scene_density: Tensor<B, 5>,
}

impl<B: Backend> SslCounterOutput<B> {
    /// Predicted number of people in the scene box, `[1]` (the sum of `scene_density`).
    pub fn scene_count(&self) -> Tensor<B, 1> {
        self.scene_density.clone().sum()
    }

    /// Predicted count of every view, `[V]` (the sums of the image density maps).
    pub fn view_counts(&self) -> Tensor<B, 1> {
        let v = self.image_density.dims()[0];
        self.image_density.clone().reshape([v as i32, -1]).sum_dim(1).reshape([v])
    }
}

impl<B: RenderOps> SslCounter<B> {
    /// Projection plan for `cameras` and `grid` with `[H, W]` images (see [`LiftingPlan::new`]).
    pub fn plan(
        &self,
        cameras: &[Camera],
        grid: &VoxelGrid,
        image_size: [usize; 2],
        device: &B::Device,
    ) -> ModelResult<LiftingPlan<B>> {
        LiftingPlan::new(cameras, grid, image_size, device)
    }

    /// Runs one multi-view frame: images `[V, 3, H, W]` (RGB in `[0, 1]`, any V >= 1, in the
    /// same order as `cameras`), the cameras (any resolution; the images are their views
    /// resampled to `H x W`) and the voxel grid over the scene box.
    pub fn forward(
        &self,
        images: Tensor<B, 4>,
        cameras: &[Camera],
        grid: &VoxelGrid,
    ) -> ModelResult<SslCounterOutput<B>> {
        let [_, _, h, w] = images.dims();
        let plan = self.plan(cameras, grid, [h, w], &images.device())?;
        self.forward_with_plan(images, &plan)
    }

    /// [`SslCounter::forward`] with a prebuilt plan (cameras fixed across frames).
    pub fn forward_with_plan(
        &self,
        images: Tensor<B, 4>,
        plan: &LiftingPlan<B>,
    ) -> ModelResult<SslCounterOutput<B>> {
        let [v, c, h, w] = images.dims();
        if v != plan.views || [h, w] != plan.image_size {
            return Err(ModelError::Shape {
                what: "images",
                expected: format!(
                    "[{}, 3, {}, {}] (the plan's views and image size)",
                    plan.views, plan.image_size[0], plan.image_size[1]
                ),
                got: vec![v, c, h, w],
            });
        }
        let encoded = self.encoder.forward(images)?; // pyramid [V, F, H/s, W/s], density [V, 1, H/4, W/4]
        let fused = self.lifting.forward(&encoded.pyramid, plan)?; // [1, 2 F L, N]
        let volume = self.volume_net.forward(fused, plan.grid.dims)?; // [1, C, Z, Y, X]
        let scene_density = self.scene_density(volume.clone(), plan)?; // [1, 1, Z, Y, X]
        Ok(SslCounterOutput { image_density: encoded.density, volume, scene_density })
    }

    /// `phi_Density` at every voxel centre of the plan's grid: `[1, 1, Z, Y, X]`, people per
    /// voxel. The feature at a voxel centre is the voxel's own value of V (what trilinear lookup
    /// returns there), read directly.
    pub fn scene_density(&self, volume: Tensor<B, 5>, plan: &LiftingPlan<B>) -> ModelResult<Tensor<B, 5>> {
        let [b, c, z, y, x] = volume.dims();
        let [nx, ny, nz] = plan.grid.dims;
        if b != 1 || [z, y, x] != [nz, ny, nx] {
            return Err(ModelError::Shape {
                what: "volume",
                expected: format!("[1, C, {nz}, {ny}, {nx}]"),
                got: volume.dims().to_vec(),
            });
        }
        let n = z * y * x;
        let features = volume.reshape([c, n]).swap_dims(0, 1); // [N, C]
        let density = self.fields.density(plan.centres_normalised.clone(), features)?; // [N, 1]
        Ok(density.reshape([1, 1, z, y, x]))
    }

    /// Features of V `[1, C, Z, Y, X]` at normalised points `[N, 3]`: `[N, C]`.
    pub fn sample_volume(&self, volume: Tensor<B, 5>, points: Tensor<B, 2>) -> ModelResult<Tensor<B, 2>> {
        let [b, c, ..] = volume.dims();
        let [n, k] = points.dims();
        if b != 1 || k != 3 {
            return Err(ModelError::Shape {
                what: "volume and points",
                expected: "volume [1, C, Z, Y, X] and points [N, 3]".into(),
                got: vec![b, c, n, k],
            });
        }
        let f = trilinear(volume, points.reshape([1, n, 3]), self.trilinear)?; // [1, N, C]
        Ok(f.reshape([n, c]))
    }

    /// The three fields at normalised points `[N, 3]` (for example ray samples, `N = K M`) with
    /// unit world directions `[N, 3]`, reading features from V `[1, C, Z, Y, X]`.
    pub fn query_fields(
        &self,
        volume: Tensor<B, 5>,
        points: Tensor<B, 2>,
        directions: Tensor<B, 2>,
    ) -> ModelResult<FieldOutputs<B>> {
        let [n, _] = points.dims();
        if directions.dims() != [n, 3] {
            return Err(ModelError::Shape {
                what: "directions",
                expected: format!("[{n}, 3]"),
                got: directions.dims().to_vec(),
            });
        }
        let features = self.sample_volume(volume, points.clone())?;
        self.fields.forward(points, features, directions)
    }

    /// The SDF alone at normalised points `[N, 3]`: `[N, 1]` (for finite-difference eikonal
    /// terms, which need no colour).
    pub fn query_sdf(&self, volume: Tensor<B, 5>, points: Tensor<B, 2>) -> ModelResult<Tensor<B, 2>> {
        let features = self.sample_volume(volume, points.clone())?;
        self.fields.sdf(points, features)
    }

    /// The density alone at normalised points `[N, 3]`: `[N, 1]`, people per voxel of the
    /// model's grid.
    pub fn query_density(&self, volume: Tensor<B, 5>, points: Tensor<B, 2>) -> ModelResult<Tensor<B, 2>> {
        let features = self.sample_volume(volume, points.clone())?;
        self.fields.density(points, features)
    }

    /// Replaces the backbone's weights with a record (the pretrained-weights seam): for example
    /// one loaded with burn's recorders from a file saved by `Backbone::save_file`, or converted
    /// from another framework. The record must come from a backbone of the same
    /// [`BackboneConfig`].
    pub fn load_backbone_record(mut self, record: BackboneRecord<B>) -> Self {
        self.encoder.backbone = self.encoder.backbone.load_record(record);
        self
    }

    /// Replaces the whole backbone module (same channel counts as the config it was built for).
    pub fn with_backbone(mut self, backbone: Backbone<B>) -> Self {
        self.encoder.backbone = backbone;
        self
    }

    /// Pyramid feature-map sizes `[H_l, W_l]` for `[H, W]` images.
    pub fn pyramid_sizes(image_size: [usize; 2]) -> [[usize; 2]; 3] {
        pyramid_sizes(image_size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::{Autodiff, NdArray};
    use burn::module::{ModuleVisitor, Param, ParamId};
    use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
    use burn::tensor::TensorData;
    use nalgebra::{Point3, Vector3};
    use sslcounter_geometry::{Aabb, Distortion, Intrinsics, Pose};

    type TestBackend = NdArray;
    type TrainBackend = Autodiff<NdArray>;

    const H: usize = 48;
    const W: usize = 64;

    /// `count` cameras on a circle of radius 10 m, 6 m up, looking at the box centre, with a
    /// narrow field of view so that the box's corners are outside every view.
    fn cameras(count: usize) -> Vec<Camera> {
        let k = Intrinsics::new(140.0, 140.0, 31.5, 23.5).unwrap();
        (0..count)
            .map(|i| {
                let a = 2.0 * std::f64::consts::PI * i as f64 / count as f64 + 0.3;
                let eye = Point3::new(10.0 * a.cos(), 10.0 * a.sin(), 6.0);
                let pose = Pose::look_at(eye, Point3::new(0.0, 0.0, 0.5), Vector3::z()).unwrap();
                Camera::new(k, Distortion::None, pose, W as u32, H as u32).unwrap()
            })
            .collect()
    }

    fn grid() -> VoxelGrid {
        let aabb = Aabb::new(Point3::new(-4.0, -4.0, 0.0), Point3::new(4.0, 4.0, 2.0)).unwrap();
        VoxelGrid::new(aabb, [16, 16, 4]).unwrap()
    }

    /// Deterministic pseudo-random values in `[0, 1)`.
    fn noise(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32) / (1u64 << 24) as f32
            })
            .collect()
    }

    fn images<B: Backend>(views: usize, device: &B::Device) -> Tensor<B, 4> {
        let data = noise(views * 3 * H * W, 7);
        Tensor::from_data(TensorData::new(data, [views, 3, H, W]), device)
    }

    fn values<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
        t.into_data().convert::<f32>().to_vec().unwrap()
    }

    fn tiny<B: Backend>(device: &B::Device) -> SslCounter<B> {
        SslCounterConfig::tiny().init(device).unwrap()
    }

    #[test]
    fn presets_validate_and_their_analytic_parameter_counts_match() {
        let d = Default::default();
        for preset in ModelPreset::ALL {
            let name = preset.name();
            // The name is the config's, on the command line and in JSON.
            assert_eq!(name.parse::<ModelPreset>().unwrap(), preset);
            assert_eq!(serde_json::to_string(&preset).unwrap(), format!("\"{name}\""));
            let cfg = SslCounterConfig::preset(preset);
            cfg.validate().unwrap();
            let model = cfg.init::<TestBackend>(&d).unwrap();
            assert_eq!(model.num_params(), cfg.num_params(), "{name}");
            assert_eq!(model.encoder.backbone.num_params(), cfg.encoder.backbone.num_params(), "{name}");
            let text = cfg.to_string();
            let back = SslCounterConfig::load_binary(text.as_bytes()).unwrap();
            assert_eq!(back.to_string(), text);
        }
        assert!("huge".parse::<ModelPreset>().is_err());
        let mut broken = SslCounterConfig::tiny();
        broken.fields.feature_channels += 1;
        assert!(broken.init::<TestBackend>(&d).is_err());
        let mut broken = SslCounterConfig::tiny();
        broken.volume.depth = 3;
        assert!(broken.validate().is_err());
    }

    #[test]
    fn forward_with_three_views_has_the_documented_shapes() {
        let d = Default::default();
        let model = tiny::<TestBackend>(&d);
        let cams = cameras(3);
        let out = model.forward(images(3, &d), &cams, &grid()).unwrap();
        assert_eq!(out.image_density.dims(), [3, 1, H / 4, W / 4]);
        assert_eq!(out.volume.dims(), [1, 8, 4, 16, 16]);
        assert_eq!(out.scene_density.dims(), [1, 1, 4, 16, 16]);
        assert_eq!(out.view_counts().dims(), [3]);
        let count = values(out.scene_count())[0];
        assert!(count.is_finite() && count > 0.0, "{count}");
        // The untrained model predicts a sparse scene (1e-4 people per voxel at init, order 1).
        assert!(count < 10.0, "{count}");
        // The plan of this scene has voxels seen by several views and voxels seen by none.
        let plan = model.plan(&cams, &grid(), [H, W], &d).unwrap();
        let counts = values(plan.view_counts().unwrap());
        assert!(counts.contains(&0.0), "some voxel must be unseen");
        assert!(counts.iter().any(|c| *c >= 2.0), "some voxel must be seen twice");
        let with_plan = model.forward_with_plan(images(3, &d), &plan).unwrap();
        assert_eq!(values(with_plan.scene_density), values(out.scene_density));
    }

    #[test]
    fn one_and_five_views_run() {
        let d = Default::default();
        let model = tiny::<TestBackend>(&d);
        for views in [1, 5] {
            let out = model.forward(images(views, &d), &cameras(views), &grid()).unwrap();
            assert_eq!(out.image_density.dims(), [views, 1, H / 4, W / 4]);
            assert_eq!(out.scene_density.dims(), [1, 1, 4, 16, 16]);
            assert!(values(out.scene_density).iter().all(|v| v.is_finite() && *v >= 0.0));
        }
        // Images and cameras must agree on the view count.
        assert!(model.forward(images(2, &d), &cameras(3), &grid()).is_err());
    }

    #[test]
    fn permuting_the_views_permutes_only_the_image_outputs() {
        let d = Default::default();
        let model = tiny::<TestBackend>(&d);
        let cams = cameras(3);
        let imgs = images::<TestBackend>(3, &d);
        let out = model.forward(imgs.clone(), &cams, &grid()).unwrap();
        let order = [2usize, 0, 1];
        let cams_p: Vec<Camera> = order.iter().map(|&i| cams[i].clone()).collect();
        let index = Tensor::<TestBackend, 1, burn::tensor::Int>::from_ints(
            [order[0] as i32, order[1] as i32, order[2] as i32],
            &d,
        );
        let imgs_p = imgs.select(0, index.clone());
        let out_p = model.forward(imgs_p, &cams_p, &grid()).unwrap();
        let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
            assert_eq!(a.len(), b.len());
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(worst <= 1e-5, "{what}: max difference {worst}");
        };
        close(values(out.volume), values(out_p.volume), "volume");
        close(values(out.scene_density), values(out_p.scene_density), "scene density");
        close(values(out.image_density.select(0, index)), values(out_p.image_density), "image density");
    }

    /// Normalised points spread over the box, `[N, 3]`.
    fn box_points<B: Backend>(n: usize, device: &B::Device) -> Tensor<B, 2> {
        let data: Vec<f32> = noise(3 * n, 11).iter().map(|v| 2.0 * v - 1.0).collect();
        Tensor::from_data(TensorData::new(data, [n, 3]), device)
    }

    #[test]
    fn sdf_starts_as_the_ground_plane() {
        let d = Default::default();
        let model = tiny::<TestBackend>(&d);
        let out = model.forward(images(3, &d), &cameras(3), &grid()).unwrap();
        let points = box_points::<TestBackend>(400, &d);
        let sdf = values(model.query_sdf(out.volume, points.clone()).unwrap());
        let p = values(points);
        let ground = SslCounterConfig::tiny().fields.ground_z as f32;
        let worst =
            sdf.iter().enumerate().map(|(i, s)| (s - (p[3 * i + 2] - ground)).abs()).fold(0.0f32, f32::max);
        assert!(worst < 0.05, "SDF departs from the plane by {worst}");
    }

    /// At the initial parameters (the SDF is the floor plane plus a small residual, the NeuS
    /// sharpness at its initial value), rays from the views that meet the floor inside the box
    /// are opaque and render the distance to the floor, with the preset-sized 32 samples a ray.
    ///
    /// Depth tolerance, per ray: the weights are the logistic masses of the intervals, each read
    /// at its midpoint, so the error is at most half the longest interval; the residual moves
    /// the zero level by at most `max |s - (u_z + 1)| / |ds/dt|` along the ray; plus the `1e-5`
    /// opacity guard's leak in front of the surface and f32 rounding.
    #[test]
    fn the_initial_model_renders_floor_rays_opaque_at_the_floor_distance() {
        use sslcounter_render::trilinear::normalise_points_in_box;
        use sslcounter_render::{
            composite, stratified_samples, HostRay, HostRays, PixelSample, SharpnessConfig, StratifiedConfig,
        };
        let d = Default::default();
        let model = tiny::<TestBackend>(&d);
        let cams = cameras(3);
        let grid = grid();
        let out = model.forward(images(3, &d), &cams, &grid).unwrap();
        let pixels: Vec<PixelSample> = (0..3)
            .flat_map(|v| {
                (0..4).flat_map(move |i| {
                    (0..3).map(move |j| PixelSample { view: v, x: 8 + 16 * i, y: 12 + 12 * j })
                })
            })
            .collect();
        let host = HostRays::from_cameras(&cams, &grid.aabb, &pixels).unwrap();
        let floor: Vec<HostRay> = host
            .rays
            .iter()
            .filter(|r| {
                let t = -r.origin[2] / r.direction[2];
                let (x, y) = (r.origin[0] + t * r.direction[0], r.origin[1] + t * r.direction[1]);
                r.valid && r.direction[2] < 0.0 && x.abs() < 4.0 && y.abs() < 4.0
            })
            .copied()
            .collect();
        assert!(floor.len() >= 20, "{} floor rays", floor.len());
        let (k, m) = (floor.len(), 32);
        let batch = HostRays { rays: floor.clone() }.to_batch::<TestBackend>(&d).unwrap();
        let s =
            stratified_samples(&batch, &StratifiedConfig { samples_per_ray: m, jitter: true }, 3).unwrap();
        let points = normalise_points_in_box(s.points.clone().reshape([k * m, 3]), &grid.aabb).unwrap();
        let dirs = s.expanded_directions().reshape([k * m, 3]);
        let fields = model.query_fields(out.volume, points.clone(), dirs).unwrap();
        let sdf = fields.sdf.reshape([k, m]);
        let plane = values(points.narrow(1, 2, 1).reshape([k, m]) + 1.0);
        let residual: Vec<f32> = values(sdf.clone()).iter().zip(&plane).map(|(s, p)| (s - p).abs()).collect();
        let beta = SharpnessConfig::new().init::<TestBackend>(&d).beta();
        let comp =
            composite(&s, sdf, fields.rgb.reshape([k, m, 3]), fields.density.reshape([k, m]), beta).unwrap();
        let (opacity, depth, t) = (values(comp.opacity), values(comp.depth), values(s.t));
        let height = grid.aabb.max.z - grid.aabb.min.z;
        for (i, r) in floor.iter().enumerate() {
            assert!(opacity[i] > 0.95, "ray {i}: opacity {}", opacity[i]);
            let t_floor = -r.origin[2] / r.direction[2];
            let ts = &t[i * m..(i + 1) * m];
            let dt_max = f64::from(ts.windows(2).map(|w| w[1] - w[0]).fold(0.0f32, f32::max));
            let slope = 2.0 * r.direction[2].abs() / height; // |ds/dt| of the plane, per metre
            let shift = f64::from(residual[i * m..(i + 1) * m].iter().fold(0.0f32, |a, v| a.max(*v))) / slope;
            let tol = dt_max / 2.0 + shift + 1e-5 * m as f64 * (t_floor - r.near) + 1e-5 * t_floor;
            let err = (f64::from(depth[i]) - t_floor).abs();
            assert!(err < tol, "ray {i}: depth {} vs floor at {t_floor}: error {err} >= {tol}", depth[i]);
        }
    }

    #[test]
    fn densities_and_colours_are_in_range() {
        let d = Default::default();
        let model = tiny::<TestBackend>(&d);
        // Images far outside [0, 1] drive the pre-activations to large magnitudes.
        let imgs = (images::<TestBackend>(3, &d) - 0.5) * 200.0;
        let out = model.forward(imgs, &cameras(3), &grid()).unwrap();
        assert!(values(out.image_density).iter().all(|v| v.is_finite() && *v >= 0.0));
        assert!(values(out.scene_density).iter().all(|v| v.is_finite() && *v >= 0.0));
        let points = box_points::<TestBackend>(200, &d);
        let dirs = box_points::<TestBackend>(200, &d);
        let fields = model.query_fields(out.volume.clone(), points.clone(), dirs).unwrap();
        assert!(values(fields.density).iter().all(|v| v.is_finite() && *v >= 0.0));
        assert!(values(fields.rgb).iter().all(|c| (0.0..=1.0).contains(c)));
        let density = values(model.query_density(out.volume, points).unwrap());
        assert!(density.iter().all(|v| *v >= 0.0));
    }

    #[test]
    fn loading_a_backbone_record_transfers_its_weights() {
        let d = Default::default();
        let source = tiny::<TestBackend>(&d);
        let target = tiny::<TestBackend>(&d);
        let imgs = images::<TestBackend>(1, &d);
        let before = values(target.encoder.backbone.forward(imgs.clone())[2].clone());
        let want = values(source.encoder.backbone.forward(imgs.clone())[2].clone());
        assert_ne!(before, want);
        let target = target.load_backbone_record(source.encoder.backbone.clone().into_record());
        assert_eq!(values(target.encoder.backbone.forward(imgs)[2].clone()), want);
    }

    /// Collects every float parameter's dotted path, id and values.
    struct Snapshot<B: Backend> {
        path: Vec<String>,
        params: Vec<(String, ParamId, Vec<f32>)>,
        _backend: std::marker::PhantomData<B>,
    }

    impl<B: Backend> ModuleVisitor<B> for Snapshot<B> {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
            self.params.push((self.path.join("."), param.id, values(param.val())));
        }
    }

    fn snapshot<B: Backend, M: Module<B>>(module: &M) -> Vec<(String, ParamId, Vec<f32>)> {
        let mut s =
            Snapshot::<B> { path: Vec::new(), params: Vec::new(), _backend: std::marker::PhantomData };
        module.visit(&mut s);
        s.params
    }

    #[test]
    fn one_optimiser_step_changes_every_parameter() {
        let d = Default::default();
        TrainBackend::seed(&d, 3);
        let model = tiny::<TrainBackend>(&d);
        let out = model.forward(images(3, &d), &cameras(3), &grid()).unwrap();
        let points = box_points::<TrainBackend>(64, &d);
        let dirs = box_points::<TrainBackend>(64, &d);
        let fields = model.query_fields(out.volume.clone(), points, dirs).unwrap();
        // A synthetic batch: targets for every output the trainer supervises.
        let image_target = out.image_density.zeros_like() + 0.01;
        let loss = (out.image_density.clone() - image_target).powi_scalar(2).mean()
            + (out.scene_count() - 5.0).powi_scalar(2).mean()
            + (fields.sdf - 0.1).powi_scalar(2).mean()
            + (fields.rgb - 0.3).powi_scalar(2).mean()
            + (fields.density - 0.02).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &model);

        let before = snapshot::<TrainBackend, _>(&model);
        assert_eq!(
            before.iter().map(|(_, _, v)| v.len()).sum::<usize>(),
            SslCounterConfig::tiny().num_params()
        );
        for (path, id, _) in &before {
            // Ranks differ per parameter; try each one this model uses.
            let norm = grads
                .get::<TestBackend, 1>(*id)
                .map(|g| values(g.abs().sum())[0])
                .or_else(|| grads.get::<TestBackend, 2>(*id).map(|g| values(g.abs().sum())[0]))
                .or_else(|| grads.get::<TestBackend, 4>(*id).map(|g| values(g.abs().sum())[0]))
                .or_else(|| grads.get::<TestBackend, 5>(*id).map(|g| values(g.abs().sum())[0]));
            let norm = norm.unwrap_or_else(|| panic!("{path}: no gradient"));
            assert!(norm > 0.0 && norm.is_finite(), "{path}: gradient norm {norm}");
        }

        let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
        let model = optim.step(1e-3, model, grads);
        let after = snapshot::<TrainBackend, _>(&model);
        assert_eq!(before.len(), after.len());
        for ((path, _, a), (_, _, b)) in before.iter().zip(&after) {
            let moved = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
            assert!(moved > 0.0, "{path} did not change");
        }
    }
}
