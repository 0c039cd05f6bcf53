//! The on-disk dataset format (version 2; version 1 still reads): a JSON manifest, PNG images
//! and `.npy` maps, and optional prior sets beside them ([`crate::prior`]).
//!
//! The layout, the manifest's fields and what is validated on read are documented in the crate
//! docs ([`crate`], section "On-disk format"). One concept per file: [`manifest`] (the records
//! and their parsing), [`write`] (the writer), [`read`] (the validating reader), [`images`]
//! (image and prior files) and [`paths`] (paths inside a dataset directory).

use nalgebra::Point3;
use sslcounter_geometry::{Aabb, Camera};

pub mod images;
pub mod manifest;
pub mod paths;
pub mod read;
pub mod write;

pub(crate) use images::decode_image;
pub use images::read_prior;
pub use images::read_rgb;
pub(crate) use manifest::json_error;
pub use manifest::{
    BoxRecord, CameraRecord, FrameRecord, HeadRecord, Manifest, SceneRecord, SplitsRecord, ViewRecord,
};
pub(crate) use paths::safe_component;
pub use paths::{check_relative, resolve_inside};
pub use read::{activate_prior_set, read_dataset, DatasetReader};
pub use write::{write_dataset, write_synthetic, DatasetWriter};

/// The format version this build writes (it also reads version 1, whose manifests have no
/// `depth_prior_kind`: their priors are relative disparity).
pub const FORMAT_VERSION: u64 = 2;
/// The oldest format version this build reads.
pub const OLDEST_FORMAT_VERSION: u64 = 1;
/// The manifest's file name inside a dataset directory.
pub const MANIFEST: &str = "manifest.json";
/// The file beside the manifest of a synthetic dataset that holds the [`crate::SynthConfig`] it
/// was generated from, as JSON ([`write_synthetic`] writes it; readers ignore it). It is not
/// part of the manifest, so a dataset's manifest (and any hash of it) does not depend on it.
pub const GENERATOR: &str = "generator.json";

/// Whether any sampled point of the scene box (a 9 x 9 grid on its bottom and top faces, a
/// 9-point vertical line through its centre, and its corners) projects into the camera's image.
pub fn camera_sees_box(camera: &Camera, scene_box: &Aabb) -> bool {
    let n = 9;
    let (lo, hi) = (scene_box.min, scene_box.max);
    let lerp = |a: f64, b: f64, i: usize| a + (b - a) * i as f64 / (n - 1) as f64;
    let mut points: Vec<Point3<f64>> = scene_box.corners().to_vec();
    for i in 0..n {
        for j in 0..n {
            for z in [lo.z, hi.z] {
                points.push(Point3::new(lerp(lo.x, hi.x, i), lerp(lo.y, hi.y, j), z));
            }
        }
        points.push(Point3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, lerp(lo.z, hi.z, i)));
    }
    points.iter().any(|p| camera.project(p).is_ok())
}

#[cfg(test)]
mod tests;
