//! The benchmarks' error type.

use sslcounter_data::DataError;
use sslcounter_render::RenderError;

/// What can go wrong while setting up or running a benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A render operation failed.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// The synthetic generator failed.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A benchmark parameter or an intermediate result is unusable.
    #[error("{name}: {detail}")]
    Invalid {
        /// What was wrong.
        name: &'static str,
        /// Why.
        detail: String,
    },
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, BenchError>;
