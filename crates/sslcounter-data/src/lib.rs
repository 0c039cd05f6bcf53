//! Multi-view crowd data for SSLCounter: a synthetic benchmark generator, the in-memory sample
//! type shared by synthetic and real data, an on-disk format and loaders for the real
//! benchmarks' layouts. Nothing here depends on a tensor library: images and maps are host
//! arrays ([`Map2`] `[H, W]`, [`Volume3`] `[Z, Y, X]`, [`RgbImage`] `[H, W, 3]`) that the
//! training crate converts to tensors at the batch boundary.
//!
//! - [`synth`]: the synthetic world (textured ground, boxes, poles, trees, people with a capsule
//!   body and a head sphere walking in groups), a rayon-parallel analytic ray caster (RGB, metric
//!   depth along the ray, instance mask), exact ground truth, a Depth Anything-like prior, and
//!   the presets `pets`, `citystreet`, `cvcs` at sizes `tiny`, `small`, `full`
//!   ([`SynthConfig::preset`], [`generate`], [`write_synthetic`]).
//! - [`sample`]: [`Frame`] (what a model may see: images, cameras, scene box, depth priors) and
//!   [`Labels`] (ground truth) kept apart; [`LabeledFrame`] pairs them, [`UnlabeledFrame`] holds a
//!   frame only, so code handed unlabeled frames cannot reach labels. [`Dataset`] has train / val
//!   / test [`Splits`] and a seeded labeled-fraction selector ([`Dataset::training_set`]).
//! - [`symmetry`]: a frame and its labels mirrored through the scene box's mid-planes, cameras
//!   mirrored with them ([`BoxSymmetry`]), for training-time augmentation.
//! - [`counts`]: how scene and view counts are distributed over each split ([`CountStats`]).
//! - [`density`]: normalised Gaussian density maps (image, ground plane, 3D volume).
//! - [`format`](mod@format): [`write_dataset`] / [`read_dataset`] (and the streaming [`DatasetWriter`],
//!   [`DatasetReader`]) for the on-disk format below; [`npy`] is a strict `.npy` reader/writer.
//! - [`rig`]: a scene's cameras and box from a JSON file, and a [`Frame`] from one image per
//!   camera (prediction on new images).
//! - [`loaders`]: CityStreet, PETS2009 and CVCS in their released layouts, and the MVDet layout
//!   of Wildtrack and MultiviewX (also the layout for counting on your own cameras).
//! - [`prior`]: what a depth prior means ([`DepthPriorKind`], declared per dataset), prior sets
//!   beside a dataset ([`PriorSet`], [`PriorSetWriter`]) and the geometric prior from the
//!   calibration alone ([`geometric_prior`], [`with_geometric_priors`]).
//!
//! # Counts
//! - **View count** (camera-view metrics): heads whose centre projects inside that view's image
//!   (occluded or not); the image density map sums to it.
//! - **Scene count** (scene-level MAE / NAE): heads inside the scene box; for CVCS (real or the
//!   `cvcs` preset) only those also visible in at least one of the item's sampled views. The
//!   ground-plane map and the 3D volume sum to it.
//!
//! # On-disk format (version 2)
//! Version 2 adds the depth prior's declared kind and prior sets; version 1 manifests still
//! read (their priors are relative disparity).
//! ## Layout
//! ```text
//! DIR/
//!   manifest.json
//!   generator.json                       synthetic datasets only: the SynthConfig they came from
//!   priors/<set name>/                   optional prior sets (see "Prior sets" below)
//!   frames/<frame id>/
//!     ground_density.npy                 float32 [ny, nx]
//!     volume_density.npy                 float32 [Z, Y, X]
//!     <view index>-<camera id>/
//!       image.png                        8-bit RGB, W x H of the camera
//!       density.npy                      float32 [ceil(H / stride), ceil(W / stride)]
//!       depth_prior.npy                  float32 [H, W]   (optional; a 16-bit PNG also reads)
//!       depth.npy                        float32 [H, W]   (optional, evaluation only)
//!       instance.png                     16-bit grey [H, W] (optional)
//! ```
//! Every file is named by a path in the manifest, relative to `DIR`, so a converter may put
//! files anywhere below `DIR`; the layout above is what [`write_dataset`] produces.
//!
//! ## Manifest
//! ```json
//! {
//!   "format_version": 2,
//!   "name": "synthetic-pets-tiny",
//!   "source": "free text",
//!   "depth_prior_kind": "relative_disparity" | "relative_depth" | "metric_depth",
//!   "prior_set": "priors/<set name>",    (optional: the active prior set)
//!   "count_stats": { "train": { "scene": { "n", "min", "mean", "max", "cv" }, "view": {...} },
//!                    "val": {...}, "test": {...} },   (written, informational; ignored on read)
//!   "density": { "image_stride": 4, "image_sigma_cells": 1.0, "ground_cell_m": 1.0,
//!                "ground_sigma_cells": 1.0, "volume_cells": [20, 16, 4], "volume_sigma_cells": 1.0 },
//!   "scenes": [{
//!     "name": "scene00",
//!     "scene_box": { "min": [-10, -8, 0], "max": [10, 8, 2.2] },
//!     "cameras": [{
//!       "id": "cam00", "width": 64, "height": 48,
//!       "intrinsics": { "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "skew": 0.0 },
//!       "distortion": { "model": "radial_tangential", "k1": -0.1, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0 },
//!       "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
//!       "translation": [0, 0, 0]
//!     }]
//!   }],
//!   "splits": { "train": ["frame id", ...], "val": [...], "test": [...] },
//!   "frames": [{
//!     "id": "scene00-c00-t00000", "scene": "scene00", "time_index": 0,
//!     "heads_world": [[x, y, z], ...],
//!     "scene_count": 23,
//!     "ground_density": "frames/<id>/ground_density.npy",
//!     "volume_density": "frames/<id>/volume_density.npy",
//!     "views": [{
//!       "camera": "cam00",
//!       "image": "frames/<id>/00-cam00/image.png",
//!       "density": "frames/<id>/00-cam00/density.npy",
//!       "depth_prior": "frames/<id>/00-cam00/depth_prior.npy" | null,
//!       "depth": "..." | null,
//!       "instance_mask": "..." | null,
//!       "count": 17,
//!       "heads": [{ "world_index": 0 | null, "pixel": [u, v], "in_image": true, "occluded": false | null }]
//!     }]
//!   }]
//! }
//! ```
//! Conventions: world coordinates in metres, z up; `rotation` / `translation` are the
//! world-to-camera `R_cw`, `t_cw` (`p_cam = R_cw p_world + t_cw`, OpenCV camera axes); pixels
//! in the OpenCV convention (integer coordinates are pixel centres). `distortion.model` is
//! `none`, `radial_tangential` (`k1 k2 p1 p2 k3`) or `division` (`kappa`). `count` is the view
//! count (heads with `in_image`); `scene_count` is the number of heads the scene-level metrics
//! count; the density maps are built as [`crate::density`] describes and should sum to those.
//!
//! `depth_prior_kind` declares what the views' `depth_prior` files mean (absent, as in
//! version 1: `relative_disparity`); the training depth loss is chosen from it (metric depth:
//! MSE; relative depth: scale-and-shift-invariant MSE in depth space; relative disparity: the
//! same in disparity space). A value that is not finite and positive means "no prior" at that
//! pixel.
//!
//! ## Prior sets
//! Priors a user computes (a monocular network, `sslcounter depth-prior`, or a geometric prior
//! from the calibration) live beside the dataset, one file per view per frame, with a small
//! manifest ([`prior`]):
//! ```text
//! DIR/priors/<set name>/
//!   prior.json
//!   <frame id>/<view index, 2 digits>-<camera id>.npy   float32 [h, w]
//!                                           or  .png    16-bit grey [h, w]
//! ```
//! ```json
//! {
//!   "prior_format_version": 1,
//!   "kind": "relative_disparity",
//!   "encoding": "npy" | "png16",
//!   "scale": 1.0,
//!   "resolution": "image" | { "fixed": { "width": 518, "height": 392 } },
//!   "source": "free text"
//! }
//! ```
//! A value is the stored number (the float, or the PNG's integer 0 ..= 65535) times `scale`
//! (metres per unit for metric depth). With `"resolution": "image"` each file has its view's
//! image size; with a fixed resolution every file has that size and is resampled bilinearly to
//! the image on read. Frame and camera ids are made path-safe as in the layout above
//! ([`prior::prior_file`]). The manifest's `prior_set` names the active set; its files then
//! replace the views' `depth_prior` and its `kind` applies ([`format::activate_prior_set`],
//! [`DatasetReader::with_prior_set`], [`PriorSet::apply`] for an in-memory dataset). A missing
//! or mis-sized file, or one holding NaN or infinity, is an error naming the file and the view.
//!
//! ## Validation on read
//! [`read_dataset`] fails with an error that names the file and the field for: an unknown
//! `format_version`, malformed JSON or a missing field, a referenced file that does not exist,
//! an image that cannot be decoded (corrupt or truncated) or whose size differs from its
//! camera's, a map of the wrong shape or holding NaN / infinity, a camera that sees none of its
//! scene box, an invalid camera (non-rotation, non-positive focal length), inconsistent counts,
//! split entries naming unknown frames, and a path that leads outside the dataset directory
//! (absolute, climbing out with `..`, or through a symbolic link pointing elsewhere:
//! [`format::resolve_inside`]).

pub mod array;
pub mod counts;
pub mod density;
pub mod error;
pub mod format;
pub mod loaders;
pub mod npy;
pub mod prior;
pub mod rig;
pub mod sample;
pub mod symmetry;
pub mod synth;

pub use array::{InstanceMask, Map2, RgbImage, Volume3};
pub use counts::{CountStats, CountSummary, SplitCounts};
pub use density::DensitySpec;
pub use error::DataError;
pub use format::{
    activate_prior_set, read_dataset, write_dataset, write_synthetic, DatasetReader, DatasetWriter,
    FORMAT_VERSION, GENERATOR,
};
pub use loaders::{
    load_benchmark, load_citystreet, load_cvcs, load_mvdet, load_pets, LoadOptions, MvdetDataset,
};
pub use prior::{
    geometric_prior, with_geometric_priors, DepthPriorKind, PriorEncoding, PriorResolution, PriorSet,
    PriorSetManifest, PriorSetWriter,
};
pub use rig::Rig;
pub use sample::{
    Dataset, Frame, HeadObservation, LabeledFrame, Labels, Split, Splits, TrainingSet, UnlabeledFrame, View,
    ViewLabels,
};
pub use symmetry::BoxSymmetry;
pub use synth::{generate, Generator, Preset, Size, SynthConfig};
