//! SSLCounter's network (the paper's section 2): the multi-view encoder, the lifting of its
//! features into a scene volume, and the SDF / colour / density fields the decoder renders.
//!
//! Data flow for one multi-view frame (V views, any V >= 1):
//!
//! 1. [`encoder::Encoder`]: a 2D convolutional [`encoder::Backbone`] shared by the views, an
//!    FPN-like neck giving features `[V, F, H/s, W/s]` at strides 4, 8 and 16 (group
//!    normalisation, so batch size 1 is fine; nearest upsampling, so ndarray can train it), and
//!    a CSRNet-like head predicting image density maps `[V, 1, H/4, W/4]` in people per cell.
//!    Convolutions run as im2col plus a matrix product by default ([`ConvKernel`]): on
//!    burn-ndarray that is orders of magnitude faster in the backward pass than the native ops.
//! 2. [`lifting`]: voxel centres of a [`sslcounter_geometry::VoxelGrid`] projected into every
//!    view at every level (a [`lifting::LiftingPlan`], built from the cameras), features sampled
//!    bilinearly (the render crate's lookup on a one-cell-high volume, or burn's
//!    `grid_sample_2d`: [`lifting::FeatureSampler`]) and fused with a masked mean and variance over
//!    the views that see each voxel; unseen voxels get a learned empty feature. The fusion is
//!    symmetric in the views. No camera embedding is used.
//! 3. [`volume::VolumeNet`]: a small 3D network (height-stacked 2D convolutions by default, 3D
//!    convolutions optionally) producing the scene volume `V [1, C, Z, Y, X]`.
//! 4. [`fields::Fields`]: `phi_SDF(p, f)`, `phi_RGB(p, f, d)` and `phi_Density(p, f)` at normalised
//!    points, `f` read from V by [`sslcounter_render::trilinear()`]; the SDF starts as the ground
//!    plane. The scene density volume is `phi_Density` at the voxel centres, in people per voxel,
//!    so its sum is the scene count.
//!
//! [`SslCounterConfig`] nests every component's config and has the presets
//! [`SslCounterConfig::tiny`] (tests), [`SslCounterConfig::small`] (CPU reproduction) and
//! [`SslCounterConfig::paper`] (GPU scale); [`SslCounterConfig::cost`] reports parameters and
//! forward FLOPs per frame. Everything is generic over `B: Backend`.
//!
//! ```
//! use burn::backend::NdArray;
//! use burn::tensor::Tensor;
//! use nalgebra::{Point3, Vector3};
//! use sslcounter_geometry::{Aabb, Camera, Distortion, Intrinsics, Pose, VoxelGrid};
//! use sslcounter_model::SslCounterConfig;
//!
//! let device = Default::default();
//! let model = SslCounterConfig::tiny().init::<NdArray>(&device)?;
//! let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5)?;
//! let pose = Pose::look_at(Point3::new(0.0, -10.0, 6.0), Point3::origin(), Vector3::z())?;
//! let camera = Camera::new(k, Distortion::None, pose, 64, 48)?;
//! let aabb = Aabb::new(Point3::new(-4.0, -4.0, 0.0), Point3::new(4.0, 4.0, 2.0))?;
//! let grid = VoxelGrid::new(aabb, [16, 16, 4])?;
//! let images = Tensor::<NdArray, 4>::full([1, 3, 48, 64], 0.5, &device);
//! let out = model.forward(images, &[camera], &grid)?;
//! assert_eq!(out.image_density.dims(), [1, 1, 12, 16]);
//! assert_eq!(out.volume.dims(), [1, 8, 4, 16, 16]);
//! assert_eq!(out.scene_density.dims(), [1, 1, 4, 16, 16]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod blocks;
pub mod cost;
pub mod encoder;
mod error;
pub mod fields;
pub mod lifting;
mod model;
pub mod volume;

pub use blocks::ConvKernel;
pub use cost::ModelCost;
pub use encoder::{Backbone, BackboneConfig, BackboneRecord, Encoder, EncoderConfig};
pub use error::{ModelError, ModelResult};
pub use fields::{FieldOutputs, Fields, FieldsConfig};
pub use lifting::{FeatureSampler, Lifting, LiftingConfig, LiftingPlan};
pub use model::{ModelPreset, SslCounter, SslCounterConfig, SslCounterOutput};
pub use volume::{VolumeNet, VolumeNetConfig, VolumeNetKind};
