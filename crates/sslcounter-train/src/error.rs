//! The training crate's error type.

use std::path::{Path, PathBuf};

/// Everything that can stop training or evaluation. Every variant names the file or the step.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file or value was present but wrong.
    #[error("{}: {field}: {detail}", path.display())]
    Invalid {
        /// The file (or directory) concerned.
        path: PathBuf,
        /// The field that was wrong.
        field: String,
        /// What was expected.
        detail: String,
    },
    /// Another process writes into the run directory.
    #[error("{} is locked by process {holder}: another command is writing this run", path.display())]
    Locked {
        /// The run directory.
        path: PathBuf,
        /// The process id recorded in the lock.
        holder: String,
    },
    /// A loss or gradient became NaN or infinite; training stopped before applying the step.
    #[error("non-finite {what} at step {step} (loss terms: {terms}); training stopped, {kept}")]
    NonFinite {
        /// The step at which it happened.
        step: usize,
        /// What was non-finite: `loss`, or `gradient of <parameter>`.
        what: String,
        /// Every loss term with its value.
        terms: String,
        /// Which checkpoint is kept (the last good one), or that there is none yet.
        kept: String,
    },
    /// A configuration value is out of range.
    #[error("config: {field}: {detail}")]
    Config {
        /// The config field.
        field: String,
        /// What was expected.
        detail: String,
    },
    /// A data-parallel peer could not go on: the others did not join or answer in time, or they
    /// disagree on the run.
    #[error("peer {rank} of {peers}: {detail}")]
    Parallel {
        /// This peer's global rank.
        rank: usize,
        /// The peers in the run.
        peers: usize,
        /// What happened.
        detail: String,
    },
    /// An error from the data crate.
    #[error(transparent)]
    Data(#[from] sslcounter_data::DataError),
    /// An error from the geometry crate.
    #[error(transparent)]
    Geometry(#[from] sslcounter_geometry::GeometryError),
    /// A figure could not be drawn or encoded.
    #[error("{}: figure: {detail}", path.display())]
    Figure {
        /// The PNG being written.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
    /// A checkpoint could not be loaded.
    #[error("{}: checkpoint: {detail}", path.display())]
    Checkpoint {
        /// The checkpoint path.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
}

impl TrainError {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        TrainError::Io { path: path.to_path_buf(), source }
    }

    /// An invalid value in `path` at `field`.
    pub fn invalid(path: &Path, field: &str, detail: String) -> Self {
        TrainError::Invalid { path: path.to_path_buf(), field: field.to_string(), detail }
    }

    /// A config value out of range.
    pub fn config(field: &str, detail: impl Into<String>) -> Self {
        TrainError::Config { field: field.to_string(), detail: detail.into() }
    }
}

impl TrainError {
    /// Wraps a model error.
    pub fn model(e: impl std::fmt::Display) -> Self {
        TrainError::Config { field: "model".into(), detail: e.to_string() }
    }

    /// Wraps a renderer error.
    pub fn render(e: impl std::fmt::Display) -> Self {
        TrainError::Config { field: "render".into(), detail: e.to_string() }
    }
}
