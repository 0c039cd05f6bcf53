//! The prior crate's error type: every variant names the model or prior file involved, and the
//! shape ones name the shapes.

use std::path::PathBuf;

use sslcounter_data::DataError;

/// Everything that can go wrong when loading a depth network or writing priors with it.
#[derive(Debug, thiserror::Error)]
pub enum PriorError {
    /// The ONNX file is missing or cannot be parsed, typed or optimised.
    #[error("{}: cannot load the ONNX model: {detail}", path.display())]
    Model {
        /// The model file.
        path: PathBuf,
        /// What went wrong (tract's message).
        detail: String,
    },
    /// The model's input is not a single `[1, 3, H, W]` float32 image.
    #[error("{}: model input {found} does not fit: expected {expected}", path.display())]
    InputShape {
        /// The model file.
        path: PathBuf,
        /// The input shape (or count) found, `?` for a free dimension.
        found: String,
        /// What is expected.
        expected: String,
    },
    /// The model's output is not a single-channel map.
    #[error(
        "{}: for input {input:?} the model outputs {found:?}: expected [1, h, w], [1, 1, h, w] or [h, w]",
        path.display()
    )]
    OutputShape {
        /// The model file.
        path: PathBuf,
        /// The input shape that was run.
        input: Vec<usize>,
        /// The output shape found.
        found: Vec<usize>,
    },
    /// Running the model failed.
    #[error("{}: inference on {input:?} failed: {detail}", path.display())]
    Inference {
        /// The model file.
        path: PathBuf,
        /// The input shape that was run.
        input: Vec<usize>,
        /// tract's message.
        detail: String,
    },
    /// The model produced NaN or an infinity.
    #[error("{}: the model output holds the non-finite value {value} at flat index {index} ({what})", path.display())]
    NonFinite {
        /// The model file.
        path: PathBuf,
        /// Flat index of the first bad value.
        index: usize,
        /// The value.
        value: f32,
        /// Which image it was run on.
        what: String,
    },
    /// A preprocessing setting was invalid.
    #[error("invalid configuration: {field}: {detail}")]
    Config {
        /// The offending setting.
        field: String,
        /// What was wrong.
        detail: String,
    },
    /// Reading the dataset or writing the prior files failed.
    #[error(transparent)]
    Data(#[from] DataError),
}

impl PriorError {
    pub(crate) fn config(field: impl Into<String>, detail: impl Into<String>) -> Self {
        PriorError::Config { field: field.into(), detail: detail.into() }
    }
}
