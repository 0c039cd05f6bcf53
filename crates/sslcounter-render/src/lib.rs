//! The differentiable decoder's rendering side (SSLCounter section 2.2): rays from the views,
//! points along them, features from the scene volume, and NeuS-style compositing of per-point
//! SDF, colour and density into per-ray depth `Z_r`, colour `C_r` and image-level density `D_r`.
//!
//! Data flows through typed carriers, each tensor's shape documented on its field:
//!
//! 1. [`pixels::sample_pixels`] picks pixels (uniform or weighted by a [`pixels::WeightMap`]),
//!    [`rays::HostRays`] turns them into rays clipped to the scene box (f64, host), uploaded as a
//!    [`rays::RayBatch`] (`K` rays; rays that miss the box are kept but masked).
//! 2. [`sampling::stratified_samples`] places `M` points per ray ([`sampling::RaySamples`]);
//!    [`sampling::upsample`] adds weight-guided samples (inverse-CDF, no gradient).
//! 3. [`trilinear::trilinear`] reads features `[B, N, C]` from a volume `[B, C, Z, Y, X]` at
//!    normalised points (border-clamped, `align_corners = false`).
//! 4. The model predicts SDF, colour and density per point with the field network of [`fields`]
//!    (one operation over the flat parameters of its layers); [`composite::composite`] turns them
//!    into a [`composite::Composited`] with the NeuS opacity of [`neus`] and a learnable
//!    [`neus::Sharpness`].
//!
//! The model's lifting of the views' feature pyramid into the scene volume runs one
//! [`lifting::lift_views`] per level (an operation of the same backend extension, so that it
//! can be fused with the lookups it is made of), and its encoder's convolutions read their
//! column matrices with [`columns`]' [`ops::RenderOps::conv_columns`] (fused on the CPU
//! backends).
//!
//! Everything is generic over `B: Backend`, except what reads the volume, which is generic over
//! [`ops::RenderOps`], the crate's backend extension (fused kernels where a backend has them:
//! the CPU kernels of `sslcounter-kernels` on ndarray and flex, the GPU lookup kernels of the
//! private `cube` module on wgpu).
//! Randomness (pixels, sample offsets) comes from seeded host streams uploaded with `from_data`,
//! so a seed means the same samples on every backend.

pub mod columns;
pub mod composite;
#[cfg(feature = "wgpu")]
mod cube;
pub mod error;
pub mod fields;
pub mod lifting;
pub mod neus;
pub mod ops;
pub mod pixels;
pub mod rays;
pub mod sampling;
pub mod trilinear;

pub use columns::ColumnSpec;
pub use composite::{composite, Composited};
pub use error::{RenderError, Result};
pub use neus::{neus_alpha, Sharpness, SharpnessConfig};
pub use ops::{RenderAutodiff, RenderOps};
pub use pixels::{sample_pixels, PixelSample, PixelSampling, ViewSize, WeightMap};
pub use rays::{HostRay, HostRays, RayBatch};
pub use sampling::{stratified_samples, RaySamples, StratifiedConfig};
pub use trilinear::{trilinear, TrilinearMethod};
