//! Shared helpers of the end-to-end tests in `tests/` and the programs in `examples/`.
//!
//! The backend the tests and examples run on is named here, once. [`parity`] holds the passes
//! the backend parity suite (`tests/backend_parity.rs`) runs on every backend.

pub mod parity;

/// The CPU backend the end-to-end tests and examples use.
pub type TestBackend = burn::backend::NdArray<f32>;

/// [`TestBackend`] with automatic differentiation, for training.
pub type TrainBackend = burn::backend::Autodiff<TestBackend>;
