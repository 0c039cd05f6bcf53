//! Fuzz harnesses: one function per calibration parser, each of which must return (with an
//! error or a camera) and never panic, whatever the input. `fuzz/` drives them with cargo-fuzz;
//! the crate's tests replay every saved corpus input and crash through them, so that a fixed
//! crash stays fixed without a fuzzing toolchain.

use std::path::Path;

use nalgebra::{Point2, Point3};

use crate::camera::Camera;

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
    if let Ok(params) = crate::calib::parse_tsai_xml(text, Path::new("fuzz.xml")) {
        if let Ok(camera) = crate::calib::tsai(&params, 1e-3) {
            exercise(&camera);
        }
    }
}

/// A CVCS `json_paras` calibration at 1920x1080.
pub fn cvcs_json(data: &[u8]) {
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(data) else { return };
    if let Ok(camera) = crate::calib::cvcs_json(&value, 1920, 1080, 1.0, Path::new("fuzz.json")) {
        exercise(&camera);
    }
}
