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

/// An OpenCV FileStorage calibration (XML or YAML) read both as intrinsics and as extrinsics,
/// as the MVDet layout's loader does, at 1920x1080.
pub fn opencv_storage(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(fs) = crate::filestorage::FileStorage::parse(text, Path::new("fuzz.xml")) {
        for node in ["camera_matrix", "distortion_coefficients", "rvec", "tvec"] {
            let _ = fs.numbers(node);
            let _ = fs.matrix(node, 3, 3);
            let _ = fs.matrix(node, 3, 1);
        }
        if let Ok(camera) = crate::calib::opencv_storage(&fs, &fs, 1920, 1080, 1.0) {
            exercise(&camera);
        }
    }
}

/// The saved inputs of fuzz target `target` under the `fuzz/` directory `fuzz_dir`: its corpus
/// (`corpus/<target>/`) and any crash kept from a run (`artifacts/<target>/`), sorted. The
/// replay tests of this crate and of `sslcounter-data` run them through the harnesses.
pub fn saved_inputs(fuzz_dir: &Path, target: &str) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut files = Vec::new();
    for kind in ["corpus", "artifacts"] {
        let dir = fuzz_dir.join(kind).join(target);
        if !dir.exists() {
            continue;
        }
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            if path.is_file() {
                files.push(path);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Runs every saved input of `target` through `harness`; the first input that panics is
/// returned (`Ok(None)` when none does). Only for tests: it catches panics.
pub fn replay_saved_inputs(
    fuzz_dir: &Path,
    target: &str,
    harness: fn(&[u8]),
) -> std::io::Result<(usize, Option<std::path::PathBuf>)> {
    let files = saved_inputs(fuzz_dir, target)?;
    for file in &files {
        let bytes = std::fs::read(file)?;
        if std::panic::catch_unwind(|| harness(&bytes)).is_err() {
            return Ok((files.len(), Some(file.clone())));
        }
    }
    Ok((files.len(), None))
}
