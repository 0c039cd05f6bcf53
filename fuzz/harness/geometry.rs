//! Fuzz harnesses of the calibration parsers: one function per parser, each of which must
//! return (with an error or a camera) and never panic, whatever the input.
//!
//! One source, compiled twice: the cargo-fuzz targets (`fuzz_targets/`) include it with
//! `#[path]`, and so does `sslcounter-geometry`'s `tests/fuzz_replay.rs`, which replays every
//! saved input through the same functions without a fuzzing toolchain. A module file rather than
//! a crate because `fuzz/` is its own workspace (it builds with the fuzzing toolchain's flags):
//! a crate under it could not also be a member of the main one.

use std::path::Path;

use nalgebra::{Point2, Point3};

use sslcounter_geometry::{calib, filestorage::FileStorage, Camera};

/// Projects and back-projects a few points with a camera that passed validation: a validated
/// camera must not panic on them either.
fn exercise(camera: &Camera) {
    let (w, h) = camera.size();
    for px in [Point2::new(0.0, 0.0), Point2::new(f64::from(w) / 2.0, f64::from(h) / 2.0)] {
        let ray = camera.pixel_to_ray(px);
        let _ = camera.project(&ray.at(10.0));
    }
    let _ = camera.project(&Point3::new(1.0, 2.0, 0.5));
}

/// PETS2009's Tsai XML: parsing, then building the camera.
pub fn tsai_xml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(params) = calib::parse_tsai_xml(text, Path::new("fuzz.xml")) {
        if let Ok(camera) = calib::tsai(&params, 1e-3) {
            exercise(&camera);
        }
    }
}

/// A CVCS `json_paras` calibration at 1920x1080.
pub fn cvcs_json(data: &[u8]) {
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(data) else { return };
    if let Ok(camera) = calib::cvcs_json(&value, 1920, 1080, 1.0, Path::new("fuzz.json")) {
        exercise(&camera);
    }
}

/// An OpenCV FileStorage calibration (XML or YAML) read both as intrinsics and as extrinsics,
/// as the MVDet layout's loader does, at 1920x1080.
pub fn opencv_storage(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(fs) = FileStorage::parse(text, Path::new("fuzz.xml")) {
        for node in ["camera_matrix", "distortion_coefficients", "rvec", "tvec"] {
            let _ = fs.numbers(node);
            let _ = fs.matrix(node, 3, 3);
            let _ = fs.matrix(node, 3, 1);
        }
        if let Ok(camera) = calib::opencv_storage(&fs, &fs, 1920, 1080, 1.0) {
            exercise(&camera);
        }
    }
}
