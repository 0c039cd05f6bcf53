//! The data crate's error type.
//!
//! Every variant that comes from reading a file names that file and, where it applies, the
//! manifest field or array that was wrong, so that a user converting their own data can fix it
//! without reading the source.

use std::path::PathBuf;

use sslcounter_geometry::GeometryError;

/// Everything that can go wrong when generating, writing, reading or loading a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or directory could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file involved.
        path: PathBuf,
        /// The underlying I/O error.
        source: std::io::Error,
    },
    /// A file that the manifest (or a real layout) refers to does not exist.
    #[error("{}: missing file (referenced by {field})", path.display())]
    MissingFile {
        /// The file that was expected.
        path: PathBuf,
        /// The manifest field or layout rule that refers to it.
        field: String,
    },
    /// A JSON file could not be parsed.
    #[error("{}: invalid JSON: {source}", path.display())]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// The parser error (it carries line and column).
        source: serde_json::Error,
    },
    /// A JSON file could not be parsed; `near` quotes the line the parser stopped on.
    #[error("{}: invalid JSON: {source}, near `{near}`{hint}", path.display())]
    JsonAt {
        /// The JSON file.
        path: PathBuf,
        /// The line (trimmed, shortened) where the parser stopped: it names the field.
        near: String,
        /// A hint for common mistakes (empty when none applies).
        hint: String,
        /// The parser error (it carries line and column).
        source: serde_json::Error,
    },
    /// The manifest was written by an unknown version of the format.
    #[error(
        "{}: format_version: unknown format version {found} (this build reads versions 1 to {supported})",
        path.display()
    )]
    UnknownFormatVersion {
        /// The manifest file.
        path: PathBuf,
        /// The version found.
        found: u64,
        /// The version this build reads.
        supported: u64,
    },
    /// A field of a manifest, label or calibration file had an invalid value.
    #[error("{}: {field}: {detail}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The offending field, e.g. `frames[3].views[1].camera`.
        field: String,
        /// What was wrong.
        detail: String,
    },
    /// An image could not be decoded (corrupt or truncated file, unsupported encoding).
    #[error("{}: {field}: cannot decode image: {detail}", path.display())]
    ImageDecode {
        /// The image file.
        path: PathBuf,
        /// The manifest field that refers to it.
        field: String,
        /// The decoder's message.
        detail: String,
    },
    /// An image or map has a size that does not match its camera or grid.
    #[error(
        "{}: {field}: wrong size: expected {expected_width}x{expected_height} (WxH), found {found_width}x{found_height}",
        path.display()
    )]
    WrongImageSize {
        /// The file.
        path: PathBuf,
        /// The manifest field that refers to it.
        field: String,
        /// Expected width, pixels.
        expected_width: u32,
        /// Expected height, pixels.
        expected_height: u32,
        /// Width found.
        found_width: u32,
        /// Height found.
        found_height: u32,
    },
    /// A `.npy` file is malformed (bad magic, header, dtype or truncated data).
    #[error("{}: {field}: bad .npy file: {detail}", path.display())]
    Npy {
        /// The `.npy` file.
        path: PathBuf,
        /// The manifest field that refers to it.
        field: String,
        /// What was wrong.
        detail: String,
    },
    /// An array has the wrong shape.
    #[error("{}: {field}: wrong shape: expected {expected:?}, found {found:?}", path.display())]
    WrongShape {
        /// The file.
        path: PathBuf,
        /// The manifest field that refers to it.
        field: String,
        /// Expected shape.
        expected: Vec<usize>,
        /// Shape found.
        found: Vec<usize>,
    },
    /// An array holds NaN or an infinity.
    #[error("{}: {field}: non-finite value {value} at flat index {index}", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The manifest field that refers to it.
        field: String,
        /// Flat (row-major) index of the first bad value.
        index: usize,
        /// The value found.
        value: f32,
    },
    /// A camera sees none of the scene box (no sampled point of the box projects into its image).
    #[error(
        "{}: {field}: camera '{camera}' sees none of the scene box of scene '{scene}'",
        path.display()
    )]
    CameraSeesNoSceneBox {
        /// The manifest or calibration file.
        path: PathBuf,
        /// The manifest field of the camera.
        field: String,
        /// The camera id.
        camera: String,
        /// The scene name.
        scene: String,
    },
    /// A path read from a manifest or prior set leads outside the directory it must stay in
    /// (absolute, climbing out with `..`, or through a symbolic link that points elsewhere).
    #[error("{}: {field}: {detail}", path.display())]
    PathOutside {
        /// The manifest (or prior set manifest) that holds the path.
        path: PathBuf,
        /// The field holding it, e.g. `frames[0].views[1].image`.
        field: String,
        /// The path as written, why it is refused, and the directory it must stay inside.
        detail: String,
    },
    /// A geometry value (camera, pose, box) read from a file was invalid.
    #[error("{}: {field}: {source}", path.display())]
    Geometry {
        /// The file.
        path: PathBuf,
        /// The manifest field.
        field: String,
        /// The geometry error.
        source: GeometryError,
    },
    /// A configuration value (generator preset, split fraction, density spec) was invalid.
    #[error("invalid configuration: {field}: {detail}")]
    Config {
        /// The offending field.
        field: String,
        /// What was wrong.
        detail: String,
    },
}

impl DataError {
    /// An [`DataError::Io`] for `path`.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io { path: path.into(), source }
    }

    /// An [`DataError::Invalid`] for `path` and `field`.
    pub(crate) fn invalid(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        detail: impl Into<String>,
    ) -> Self {
        DataError::Invalid { path: path.into(), field: field.into(), detail: detail.into() }
    }

    /// A [`DataError::Config`].
    pub(crate) fn config(field: impl Into<String>, detail: impl Into<String>) -> Self {
        DataError::Config { field: field.into(), detail: detail.into() }
    }

    /// A [`DataError::Geometry`] raised while building `field` of `path`.
    pub(crate) fn geometry(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        source: GeometryError,
    ) -> Self {
        DataError::Geometry { path: path.into(), field: field.into(), source }
    }
}
