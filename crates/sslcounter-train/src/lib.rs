//! Losses, semi-supervised training, evaluation and checkpoints for SSLCounter.
//!
//! - [`losses`]: the paper's terms (MSE, masked MSE, scale-and-shift-invariant MSE) and which
//!   side of each consistency term receives gradient.
//! - [`terms`]: the objective's terms as a type ([`LossTerm`]) and one value per term
//!   ([`PerTerm`]).
//! - [`step`]: one frame's forward pass through encoder, lifting, fields and NeuS compositing,
//!   and its weighted loss terms.
//! - [`trainer`]: the semi-supervised protocol (labeled fraction, SSL on training and on
//!   validation frames), AdamW with warm-up and cosine decay, checkpoints and `--resume`.
//! - [`eval`] and [`metrics`]: scene-level and camera-view MAE / NAE, and the constant baseline.
//! - [`fusion`]: the MVMS-style late-fusion baseline (per-view maps projected to the ground
//!   plane at person height and fused).
//! - [`inspect`] and [`figures`]: full-image renders of a view and bird's-eye maps through a
//!   trained model, and PNG figures (titled panel strips, loss curves).
//! - [`parallel`]: data-parallel training over several devices and processes on burn's
//!   collective operations (one all-reduce of the gradients per step).
//! - [`gradients`]: each loss term's gradient norm per part of the system (what a term pulls on).
//! - [`run_dir`]: the run directory (locked, atomically written, JSON-lines metrics log).
#![deny(missing_docs)]

pub mod batch;
pub mod config;
pub mod error;
pub mod eval;
pub mod figures;
pub mod finite;
pub mod fusion;
pub mod gradients;
pub mod inspect;
pub mod losses;
pub mod metrics;
pub mod parallel;
pub mod run_dir;
pub mod schedule;
pub mod step;
pub mod system;
pub mod terms;
pub mod trainer;

pub use config::{DensityConsistency, DepthLoss, LossWeights, TrainConfig};
pub use error::TrainError;
pub use eval::{constant_baseline, evaluate, predict_counts, FrameCounts};
pub use fusion::{evaluate_late_fusion, fuse_density_maps, DEFAULT_PLANE_HEIGHT};
pub use gradients::{parameter_group, term_gradient_norms, TermGradient};
pub use inspect::{predicted_birds_eye, render_view, true_birds_eye, BirdsEye, RenderSettings, ViewRender};
pub use metrics::{CountErrors, Evaluation, LayerMass};
pub use parallel::{train_parallel, ParallelConfig, RunAccess};
pub use run_dir::RunDir;
/// The model sizes a [`TrainConfig`] names (`model`), from `sslcounter-model`.
pub use sslcounter_model::ModelPreset;
pub use system::System;
pub use terms::{LossTerm, PerTerm};
pub use trainer::{
    init_system, latest_checkpoint, load_model, model_config, read_model_config, step_plan, train, StepLog,
    StepPlan, TrainOptions,
};
