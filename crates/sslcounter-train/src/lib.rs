//! Losses, semi-supervised training, evaluation and checkpoints for SSLCounter.
//!
//! - [`losses`]: the paper's terms (MSE, masked MSE, scale-and-shift-invariant MSE) and which
//!   side of each consistency term receives gradient.
//! - [`step`]: one frame's forward pass through encoder, lifting, fields and NeuS compositing,
//!   and its weighted loss terms.
//! - [`trainer`]: the semi-supervised protocol (labeled fraction, SSL on training and on
//!   validation frames), AdamW with warm-up and cosine decay, checkpoints and `--resume`.
//! - [`eval`] and [`metrics`]: scene-level and camera-view MAE / NAE, and the constant baseline.
//! - [`run_dir`]: the run directory (locked, atomically written, JSON-lines metrics log).
#![deny(missing_docs)]

pub mod batch;
pub mod config;
pub mod error;
pub mod eval;
pub mod finite;
pub mod losses;
pub mod metrics;
pub mod run_dir;
pub mod schedule;
pub mod step;
pub mod system;
pub mod trainer;

pub use config::{DepthLoss, LossWeights, TrainConfig};
pub use error::TrainError;
pub use eval::{constant_baseline, evaluate, predict_counts, FrameCounts};
pub use metrics::{CountErrors, Evaluation};
pub use run_dir::RunDir;
pub use system::System;
pub use trainer::{
    init_system, latest_checkpoint, load_model, model_config, read_model_config, train, StepLog, TrainOptions,
};
