//! Depth priors for SSLCounter datasets from a monocular depth network in an ONNX file, run on
//! the CPU with [tract](https://github.com/sonos/tract) (pure Rust: no native library, no
//! download at run time), and from the calibration alone.
//!
//! - [`DepthNet`]: loads an ONNX model whose input is a normalised RGB image `[1, 3, H, W]`
//!   float32 and whose output is one map (`[1, h, w]`, `[1, 1, h, w]` or `[h, w]`), checks the
//!   shapes (errors name them), resizes each image the way the model expects
//!   ([`DepthNetConfig`]; Depth Anything V2's defaults: shorter side 518 px rounded to
//!   multiples of 14, ImageNet mean and std) and resamples the output back to the image size.
//! - [`write_network_priors`], [`write_geometric_priors`], [`write_prior_set`]: write a
//!   dataset's prior set (`DATASET/priors/<name>/`, the layout of [`sslcounter_data::prior`])
//!   and optionally make it the dataset's active one, which training then reads.
//!
//! The kind of a network's output is declared by the caller (Depth Anything: relative
//! disparity); the training depth loss follows it.
//!
//! ```no_run
//! use sslcounter_data::{DepthPriorKind, PriorSetManifest};
//! use sslcounter_prior::{write_network_priors, DepthNet, DepthNetConfig, PriorSetSpec};
//!
//! let dir = std::path::Path::new("my-dataset");
//! let mut net = DepthNet::load("depth_anything_v2_vits.onnx".as_ref(), DepthNetConfig::default())?;
//! let spec = PriorSetSpec {
//!     name: "depth-anything".into(),
//!     manifest: PriorSetManifest::npy(DepthPriorKind::RelativeDisparity, "Depth Anything V2 small"),
//!     activate: true,
//! };
//! write_network_priors(dir, &mut net, &spec, &mut || {})?;
//! # Ok::<(), sslcounter_prior::PriorError>(())
//! ```

pub mod error;
pub mod net;
pub mod write;

pub use error::PriorError;
pub use net::{
    DepthNet, DepthNetConfig, DEPTH_ANYTHING_INPUT_SIZE, DEPTH_ANYTHING_MULTIPLE, IMAGENET_MEAN, IMAGENET_STD,
};
pub use write::{
    count_views, write_geometric_priors, write_network_priors, write_prior_set, PriorSetSpec, PRIORS_DIR,
};
