//! Fuzz harnesses of the dataset readers: one function per reader of untrusted bytes, each of
//! which must return (with an error or a value) and never panic, whatever the input.
//!
//! Included with `#[path]` by the cargo-fuzz targets and by `sslcounter-data`'s
//! `tests/fuzz_replay.rs` (see `geometry.rs` beside it for why a file and not a crate).

use std::path::Path;

/// A dataset manifest (`manifest.json`): parsing and every check [`DatasetReader::open`]
/// makes (format version, density spec, scene boxes, cameras, frames, splits).
///
/// [`DatasetReader::open`]: sslcounter_data::DatasetReader::open
pub fn manifest(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(reader) =
        sslcounter_data::DatasetReader::from_manifest_text(Path::new("/nonexistent/fuzz"), text)
    {
        let _ = (reader.len(), reader.splits());
    }
}

/// A VIA (VGG Image Annotator) project file of head points.
pub fn via(data: &[u8]) {
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(data) else { return };
    let _ = sslcounter_data::loaders::parse_via(&value, Path::new("fuzz-via.json"));
}

/// A `.npy` file: header, dtype, shape and data checks.
pub fn npy(data: &[u8]) {
    if let Ok((shape, values)) = sslcounter_data::npy::decode_f32(data, Path::new("fuzz.npy"), "fuzz") {
        if let [h, w] = shape[..] {
            let _ = sslcounter_data::Map2::from_vec(h, w, values);
        }
    }
}
