//! The geometry crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong when building or parsing geometry.
///
/// Every variant names the field (and, for parsed files, the file) that was wrong, so that a user
/// can fix their calibration without reading the source.
#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    /// A number that must be finite was NaN or infinite.
    #[error("{field} must be finite, got {value}")]
    NonFinite {
        /// The offending field, e.g. `intrinsics.fx`.
        field: String,
        /// The value found.
        value: f64,
    },
    /// A number that must be strictly positive was not.
    #[error("{field} must be positive, got {value}")]
    NonPositive {
        /// The offending field.
        field: String,
        /// The value found.
        value: f64,
    },
    /// A rotation matrix was not orthonormal with determinant +1.
    #[error("{field} is not a proper rotation: {detail}")]
    NotARotation {
        /// The offending field, e.g. `pose.rotation`.
        field: String,
        /// What failed (orthonormality error or determinant).
        detail: String,
    },
    /// A value had the wrong number of elements.
    #[error("{field} must have {expected} values, got {found}")]
    WrongLength {
        /// The offending field.
        field: String,
        /// Expected number of values.
        expected: usize,
        /// Number of values found.
        found: usize,
    },
    /// Any other invalid value, with an explanation.
    #[error("{field} is invalid: {detail}")]
    Invalid {
        /// The offending field.
        field: String,
        /// What was expected.
        detail: String,
    },
    /// A calibration file could not be parsed or lacked a field.
    #[error("{}: {field}: {detail}", path.display())]
    Calibration {
        /// The file being read (or a description of the source when not a file).
        path: PathBuf,
        /// The missing or malformed field, e.g. `Intrinsic.focal`.
        field: String,
        /// What was wrong.
        detail: String,
    },
    /// A file could not be read at all.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file being read.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
}

impl GeometryError {
    /// Attaches a file name to an error raised while validating a value read from that file.
    ///
    /// Errors that already carry a path are returned unchanged.
    pub fn in_file(self, path: impl Into<PathBuf>, prefix: &str) -> GeometryError {
        match self {
            GeometryError::Calibration { .. } | GeometryError::Io { .. } => self,
            other => {
                let field = match &other {
                    GeometryError::NonFinite { field, .. }
                    | GeometryError::NonPositive { field, .. }
                    | GeometryError::NotARotation { field, .. }
                    | GeometryError::WrongLength { field, .. }
                    | GeometryError::Invalid { field, .. } => field.clone(),
                    GeometryError::Calibration { .. } | GeometryError::Io { .. } => String::new(),
                };
                let full = if prefix.is_empty() { field } else { format!("{prefix}.{field}") };
                GeometryError::Calibration {
                    path: path.into(),
                    field: full,
                    detail: strip_field(&other.to_string()),
                }
            }
        }
    }
}

/// Removes the leading `field ` from a message so it is not repeated after the path.
fn strip_field(message: &str) -> String {
    match message.split_once(' ') {
        Some((_, rest)) => rest.to_string(),
        None => message.to_string(),
    }
}

/// Checks that `value` is finite.
pub(crate) fn finite(field: &str, value: f64) -> Result<f64, GeometryError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(GeometryError::NonFinite { field: field.to_string(), value })
    }
}

/// Checks that `value` is finite and strictly positive.
pub(crate) fn positive(field: &str, value: f64) -> Result<f64, GeometryError> {
    finite(field, value)?;
    if value > 0.0 {
        Ok(value)
    } else {
        Err(GeometryError::NonPositive { field: field.to_string(), value })
    }
}
