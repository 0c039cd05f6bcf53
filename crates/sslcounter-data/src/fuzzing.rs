//! Fuzz harnesses: one function per reader of untrusted bytes, each of which must return (with
//! an error or a value) and never panic, whatever the input. `fuzz/` drives them with
//! cargo-fuzz; the crate's tests replay every saved corpus input and crash through them, so
//! that a fixed crash stays fixed without a fuzzing toolchain.

use std::path::Path;

/// A dataset manifest (`manifest.json`): parsing and every check [`DatasetReader::open`]
/// makes (format version, density spec, scene boxes, cameras, frames, splits).
///
/// [`DatasetReader::open`]: crate::DatasetReader::open
pub fn manifest(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(reader) = crate::DatasetReader::from_manifest_text(Path::new("/nonexistent/fuzz"), text) {
        let _ = (reader.len(), reader.splits());
    }
}

/// A VIA (VGG Image Annotator) project file of head points.
pub fn via(data: &[u8]) {
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(data) else { return };
    let _ = crate::loaders::parse_via(&value, Path::new("fuzz-via.json"));
}

/// A `.npy` file: header, dtype, shape and data checks.
pub fn npy(data: &[u8]) {
    if let Ok((shape, values)) = crate::npy::decode_f32(data, Path::new("fuzz.npy"), "fuzz") {
        if let [h, w] = shape[..] {
            let _ = crate::Map2::from_vec(h, w, values);
        }
    }
}
