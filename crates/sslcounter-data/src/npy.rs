//! A small, strict reader and writer for NumPy `.npy` files holding `float32` arrays.
//!
//! Written files use format version 1.0, little-endian `<f4`, C order, with the header padded
//! so that the data starts at a multiple of 64 bytes (what NumPy itself writes). The reader
//! accepts versions 1.0, 2.0 and 3.0, dtypes `<f4` and `<f8` (converted to `f32`, so that maps
//! saved with NumPy's default `float64` load too), C order only, and checks that the data length
//! matches the shape exactly and that every value is finite.
//!
//! Hand-written rather than `npyz`: npyz 0.9 parses the header as a Python literal with a
//! backtracking parser, and a 262-byte header of nested `{` kept it busy past the fuzzer's 10 s
//! timeout (the `npy` fuzz target found it). This reader parses only the three keys it needs.

use std::io::Write;
use std::path::Path;

use crate::array::{Map2, Volume3};
use crate::error::DataError;

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Encodes a C-order `float32` array as `.npy` bytes.
///
/// `shape` is the array's shape (row-major), `data` its `shape.iter().product()` values.
pub fn encode_f32(shape: &[usize], data: &[f32]) -> Vec<u8> {
    let shape_str = match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_str}, }}");
    // magic (6) + version (2) + header length (2) + header + '\n' must be a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    header.extend(std::iter::repeat_n(' ', pad));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Writes a C-order `float32` array to `path` as `.npy`.
pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), DataError> {
    let bytes = encode_f32(shape, data);
    let mut file = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    file.write_all(&bytes).map_err(|e| DataError::io(path, e))
}

/// Decodes `.npy` bytes into `(shape, values)`; `path` and `field` only label errors.
///
/// Fails on a bad magic string, an unsupported version, dtype or memory order, a malformed
/// header, data shorter or longer than the shape says, and on any NaN or infinity.
pub fn decode_f32(bytes: &[u8], path: &Path, field: &str) -> Result<(Vec<usize>, Vec<f32>), DataError> {
    let bad = |detail: String| DataError::Npy { path: path.to_path_buf(), field: field.to_string(), detail };
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("missing the \\x93NUMPY magic string".into()));
    }
    let major = bytes[6];
    let (header_len, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("file ends inside the header length".into()));
            }
            (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
        }
        v => return Err(bad(format!("unsupported format version {v}.{}", bytes[7]))),
    };
    let data_start = header_start + header_len;
    if bytes.len() < data_start {
        return Err(bad("file ends inside the header".into()));
    }
    let header = std::str::from_utf8(&bytes[header_start..data_start])
        .map_err(|_| bad("header is not valid text".into()))?;
    let descr =
        header_value(header, "descr").ok_or_else(|| bad(format!("header has no 'descr': {header}")))?;
    let descr = descr.trim().trim_matches(|c| c == '\'' || c == '"');
    let elem = match descr {
        "<f4" => 4,
        "<f8" => 8,
        other => return Err(bad(format!("dtype '{other}' is not supported (expected '<f4' or '<f8')"))),
    };
    let fortran =
        header_value(header, "fortran_order").ok_or_else(|| bad("header has no 'fortran_order'".into()))?;
    match fortran.trim() {
        "False" => {}
        "True" => return Err(bad("Fortran-order arrays are not supported; save a C-order array".into())),
        other => return Err(bad(format!("fortran_order must be True or False, got '{other}'"))),
    }
    let shape_text = header_value(header, "shape").ok_or_else(|| bad("header has no 'shape'".into()))?;
    let shape = parse_shape(shape_text).ok_or_else(|| bad(format!("malformed shape '{shape_text}'")))?;
    let count = shape.iter().try_fold(1usize, |acc, &s| acc.checked_mul(s));
    let count = count.ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
    let payload = &bytes[data_start..];
    let expected = count.checked_mul(elem).ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
    if payload.len() != expected {
        return Err(bad(format!(
            "shape {shape:?} needs {expected} data bytes, file has {} (truncated or padded)",
            payload.len()
        )));
    }
    let values: Vec<f32> = if elem == 4 {
        payload.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
    } else {
        payload
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect()
    };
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

/// The raw text of `key`'s value in a Python dict literal header (up to the next top-level `,`
/// or `}`; a tuple value is returned whole).
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let quoted = [format!("'{key}'"), format!("\"{key}\"")];
    let start = quoted.iter().find_map(|q| header.find(q.as_str()).map(|i| i + q.len()))?;
    let rest = header[start..].trim_start();
    let rest = rest.strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') { rest.find(')')? + 1 } else { rest.find([',', '}'])? };
    Some(&rest[..end])
}

/// Parses a Python tuple of non-negative integers such as `(3, 4)`, `(5,)` or `()`.
fn parse_shape(text: &str) -> Option<Vec<usize>> {
    let inner = text.trim().strip_prefix('(')?.strip_suffix(')')?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches('L').parse::<usize>().ok())
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_preserves_shape_and_bits() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.1 - 1.0).collect();
        let bytes = encode_f32(&[2, 3, 4], &data);
        assert_eq!((bytes.len() - data.len() * 4) % 64, 0, "data must start 64-byte aligned");
        let (shape, back) = decode_f32(&bytes, Path::new("x.npy"), "f").unwrap();
        assert_eq!(shape, vec![2, 3, 4]);
        assert_eq!(back, data);
    }

    #[test]
    fn header_matches_numpy_layout() {
        let bytes = encode_f32(&[5], &[0.0; 5]);
        let text = std::str::from_utf8(&bytes[10..bytes.len() - 20]).unwrap();
        assert!(text.starts_with("{'descr': '<f4', 'fortran_order': False, 'shape': (5,), }"));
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
        let bytes = encode_f32(&[4, 4], &[1.0; 16]);
        let err = decode_f32(&bytes[..bytes.len() - 3], Path::new("d.npy"), "density").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("d.npy") && msg.contains("density") && msg.contains("truncated"), "{msg}");
    }

    #[test]
    fn rejects_nan_naming_the_index() {
        let bytes = encode_f32(&[3], &[0.0, f32::NAN, 1.0]);
        let err = decode_f32(&bytes, Path::new("m.npy"), "ground_density").unwrap_err();
        assert!(matches!(err, DataError::NonFinite { index: 1, .. }), "{err}");
    }

    #[test]
    fn rejects_wrong_dtype_and_magic() {
        let mut bytes = encode_f32(&[1], &[0.0]);
        let pos = bytes.windows(3).position(|w| w == b"<f4").unwrap();
        bytes[pos + 1] = b'i';
        let err = decode_f32(&bytes, Path::new("m.npy"), "f").unwrap_err();
        assert!(err.to_string().contains("dtype '<i4'"), "{err}");
        let err = decode_f32(b"not an npy file", Path::new("m.npy"), "f").unwrap_err();
        assert!(err.to_string().contains("magic"), "{err}");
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
