//! NumPy `.npy` files holding `float32` arrays, through the `npyz` crate, with the project's
//! checks on top.
//!
//! Written files are format version 1.0, little-endian `<f4`, C order, the header padded so that
//! the data starts at a multiple of 64 bytes (what NumPy itself writes). `npyz` parses the
//! header (versions 1.0, 2.0 and 3.0) and decodes the values; on top of it the reader accepts
//! only `float32` and `float64` (either byte order; `float64` converted to `f32`, so that maps
//! saved with NumPy's default dtype load too), C order only, and checks that the data length
//! matches the shape exactly (no truncated or padded payload) and that every value is finite.
//! Every error names the file and the manifest field.

use std::io::Write;
use std::path::Path;

use npyz::{DType, NpyFile, NpyHeader, Order, TypeChar, WriterBuilder};

use crate::array::{Map2, Volume3};
use crate::error::DataError;

/// Encodes a C-order `float32` array as `.npy` bytes.
///
/// `shape` is the array's shape (row-major), `data` its `shape.iter().product()` values; a
/// length that does not match the shape is an error (`path` and `field` label it).
pub fn encode_f32(shape: &[usize], data: &[f32], path: &Path, field: &str) -> Result<Vec<u8>, DataError> {
    let bad = |detail: String| DataError::Npy { path: path.to_path_buf(), field: field.to_string(), detail };
    let count = shape.iter().try_fold(1usize, |acc, &s| acc.checked_mul(s));
    if count != Some(data.len()) {
        return Err(bad(format!("shape {shape:?} does not hold {} values", data.len())));
    }
    let dims: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    let mut out = Vec::with_capacity(128 + data.len() * 4);
    let io = |e: std::io::Error| bad(format!("cannot encode: {e}"));
    let mut writer =
        npyz::WriteOptions::new().default_dtype().shape(&dims).writer(&mut out).begin_nd().map_err(io)?;
    writer.extend(data.iter().copied()).map_err(io)?;
    writer.finish().map_err(io)?;
    Ok(out)
}

/// Writes a C-order `float32` array to `path` as `.npy`.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), DataError> {
    let bytes = encode_f32(shape, data, path, "npy")?;
    let mut file = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    file.write_all(&bytes).map_err(|e| DataError::io(path, e))
}

/// Decodes `.npy` bytes into `(shape, values)`; `path` and `field` only label errors.
///
/// Fails on a bad magic string, an unsupported version, dtype or memory order, a malformed
/// header, data shorter or longer than the shape says, and on any NaN or infinity.
pub fn decode_f32(bytes: &[u8], path: &Path, field: &str) -> Result<(Vec<usize>, Vec<f32>), DataError> {
    let bad = |detail: String| DataError::Npy { path: path.to_path_buf(), field: field.to_string(), detail };
    if bytes.len() < 6 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("missing the \\x93NUMPY magic string".into()));
    }
    let mut payload = bytes;
    // `from_reader` leaves `payload` at the first data byte.
    let header = NpyHeader::from_reader(&mut payload).map_err(|e| bad(format!("malformed header: {e}")))?;
    let DType::Plain(dtype) = header.dtype() else {
        return Err(bad("structured arrays are not supported (expected float32 or float64)".into()));
    };
    let elem = match (dtype.type_char(), dtype.size_field()) {
        (TypeChar::Float, 4) => 4,
        (TypeChar::Float, 8) => 8,
        _ => return Err(bad(format!("dtype '{dtype}' is not supported (expected '<f4' or '<f8')"))),
    };
    if header.order() == Order::Fortran {
        return Err(bad("Fortran-order arrays are not supported; save a C-order array".into()));
    }
    let shape = header
        .shape()
        .iter()
        .map(|&s| usize::try_from(s).map_err(|_| bad(format!("shape {:?} overflows", header.shape()))))
        .collect::<Result<Vec<_>, _>>()?;
    let count = shape.iter().try_fold(1usize, |acc, &s| acc.checked_mul(s));
    let expected =
        count.and_then(|c| c.checked_mul(elem)).ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
    if payload.len() != expected {
        return Err(bad(format!(
            "shape {shape:?} needs {expected} data bytes, file has {} (truncated or padded)",
            payload.len()
        )));
    }
    let file = NpyFile::with_header(header, payload);
    let decoded = if elem == 4 {
        file.into_vec::<f32>()
    } else {
        file.into_vec::<f64>().map(|v| v.into_iter().map(|x| x as f32).collect())
    };
    let values = decoded.map_err(|e| bad(format!("cannot decode the data: {e}")))?;
    if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(DataError::NonFinite {
            path: path.to_path_buf(),
            field: field.to_string(),
            index,
            value,
        });
    }
    Ok((shape, values))
}

/// Reads a `.npy` file into `(shape, values)`, validating it as [`decode_f32`] does.
pub fn read_f32(path: &Path, field: &str) -> Result<(Vec<usize>, Vec<f32>), DataError> {
    if !path.exists() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), field: field.to_string() });
    }
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode_f32(&bytes, path, field)
}

/// Reads a `[H, W]` map and checks its shape against `expected` (`[H, W]`) when given.
pub fn read_map2(path: &Path, field: &str, expected: Option<[usize; 2]>) -> Result<Map2, DataError> {
    let (shape, data) = read_f32(path, field)?;
    let wrong = |expected: Vec<usize>| DataError::WrongShape {
        path: path.to_path_buf(),
        field: field.to_string(),
        expected,
        found: shape.clone(),
    };
    if shape.len() != 2 {
        return Err(wrong(expected.map(|e| e.to_vec()).unwrap_or_default()));
    }
    if let Some(e) = expected {
        if shape[..] != e[..] {
            return Err(wrong(e.to_vec()));
        }
    }
    Map2::from_vec(shape[0], shape[1], data).ok_or_else(|| wrong(shape.clone()))
}

/// Reads a `[Z, Y, X]` volume and checks its shape against `expected` (`[Z, Y, X]`).
pub fn read_volume3(path: &Path, field: &str, expected: [usize; 3]) -> Result<Volume3, DataError> {
    let (shape, data) = read_f32(path, field)?;
    if shape[..] != expected[..] {
        return Err(DataError::WrongShape {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected: expected.to_vec(),
            found: shape,
        });
    }
    Volume3::from_vec(expected[0], expected[1], expected[2], data).ok_or_else(|| DataError::WrongShape {
        path: path.to_path_buf(),
        field: field.to_string(),
        expected: expected.to_vec(),
        found: shape.clone(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_preserves_shape_and_bits() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.1 - 1.0).collect();
        let bytes = encode_f32(&[2, 3, 4], &data, Path::new("x.npy"), "f").unwrap();
        assert_eq!((bytes.len() - data.len() * 4) % 64, 0, "data must start 64-byte aligned");
        let (shape, back) = decode_f32(&bytes, Path::new("x.npy"), "f").unwrap();
        assert_eq!(shape, vec![2, 3, 4]);
        assert_eq!(back, data);
    }

    #[test]
    fn header_matches_numpy_layout() {
        let bytes = encode_f32(&[5], &[0.0; 5], Path::new("x.npy"), "f").unwrap();
        let text = std::str::from_utf8(&bytes[10..bytes.len() - 20]).unwrap();
        assert!(text.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (5, ), }"), "{text}");
        assert!(text.ends_with('\n'));
    }

    #[test]
    fn reads_float64_written_by_numpy() {
        // Header as NumPy 1.x writes it for np.save(f, np.array([[1.5, -2.0]])).
        let mut header = "{'descr': '<f8', 'fortran_order': False, 'shape': (1, 2), }".to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        for v in [1.5f64, -2.0] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let (shape, data) = decode_f32(&bytes, Path::new("a.npy"), "f").unwrap();
        assert_eq!(shape, vec![1, 2]);
        assert_eq!(data, vec![1.5, -2.0]);
    }

    #[test]
    fn rejects_truncated_data() {
        let bytes = encode_f32(&[4, 4], &[1.0; 16], Path::new("d.npy"), "density").unwrap();
        let err = decode_f32(&bytes[..bytes.len() - 3], Path::new("d.npy"), "density").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("d.npy") && msg.contains("density") && msg.contains("truncated"), "{msg}");
    }

    #[test]
    fn rejects_nan_naming_the_index() {
        let bytes = encode_f32(&[3], &[0.0, f32::NAN, 1.0], Path::new("m.npy"), "f").unwrap();
        let err = decode_f32(&bytes, Path::new("m.npy"), "ground_density").unwrap_err();
        assert!(matches!(err, DataError::NonFinite { index: 1, .. }), "{err}");
    }

    #[test]
    fn rejects_wrong_dtype_and_magic() {
        let mut bytes = encode_f32(&[1], &[0.0], Path::new("m.npy"), "f").unwrap();
        let pos = bytes.windows(3).position(|w| w == b"<f4").unwrap();
        bytes[pos + 1] = b'i';
        let err = decode_f32(&bytes, Path::new("m.npy"), "f").unwrap_err();
        assert!(err.to_string().contains("dtype '<i4'"), "{err}");
        let err = decode_f32(b"not an npy file", Path::new("m.npy"), "f").unwrap_err();
        assert!(err.to_string().contains("magic"), "{err}");
    }

    /// A version 1.0 file with `header` (a dict literal), padded as NumPy pads it, and `payload`.
    fn npy_bytes(header: &str, payload: &[u8]) -> Vec<u8> {
        let mut header = header.to_string();
        while !(10 + header.len() + 1).is_multiple_of(64) {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(payload);
        bytes
    }

    #[test]
    fn reads_big_endian_and_refuses_fortran_order_and_padding() {
        let be: Vec<u8> = [0.25f32, -3.0].iter().flat_map(|v| v.to_be_bytes()).collect();
        let bytes = npy_bytes("{'descr': '>f4', 'fortran_order': False, 'shape': (2,), }", &be);
        assert_eq!(decode_f32(&bytes, Path::new("b.npy"), "f").unwrap(), (vec![2], vec![0.25, -3.0]));
        let le: Vec<u8> = [1.0f32; 4].iter().flat_map(|v| v.to_le_bytes()).collect();
        let bytes = npy_bytes("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 2), }", &le);
        let err = decode_f32(&bytes, Path::new("f.npy"), "density").unwrap_err().to_string();
        assert!(err.contains("f.npy") && err.contains("density") && err.contains("Fortran"), "{err}");
        let mut padded = le.clone();
        padded.extend_from_slice(&[0; 4]);
        let bytes = npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }", &padded);
        let err = decode_f32(&bytes, Path::new("p.npy"), "f").unwrap_err().to_string();
        assert!(err.contains("padded"), "{err}");
        let bytes = npy_bytes("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2 }", &le);
        let err = decode_f32(&bytes, Path::new("h.npy"), "f").unwrap_err().to_string();
        assert!(err.contains("h.npy") && err.contains("header"), "{err}");
    }

    #[test]
    fn a_length_that_does_not_fit_the_shape_is_refused_on_write() {
        let err = encode_f32(&[2, 3], &[0.0; 5], Path::new("w.npy"), "volume").unwrap_err().to_string();
        assert!(err.contains("w.npy") && err.contains("volume"), "{err}");
    }

    #[test]
    fn map_shape_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.npy");
        write_f32(&p, &[2, 3], &[0.0; 6]).unwrap();
        assert!(read_map2(&p, "m", Some([2, 3])).is_ok());
        let err = read_map2(&p, "m", Some([3, 2])).unwrap_err();
        assert!(matches!(err, DataError::WrongShape { .. }), "{err}");
        let err = read_map2(&dir.path().join("nope.npy"), "views[0].density", None).unwrap_err();
        assert!(matches!(err, DataError::MissingFile { .. }), "{err}");
    }
}
