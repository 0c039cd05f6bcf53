//! Benchmarks of the SSLCounter workspace, outside the method's crates: the harnesses in
//! `benches/` (run by `cargo xtask bench`, which writes their JSON under `bench/`) and what they
//! share.
//!
//! - [`decoder`]: the decoder step at one fixed shape (`benches/decoder.rs`): stratified samples,
//!   trilinear lookup, positional encodings, three MLP heads, NeuS compositing, forward and
//!   backward, generic over the backend.
//! - [`generator`]: the synthetic generator's throughput (`benches/generator.rs`).
//! - [`timing`]: repeated timed runs and their statistics, the benchmarks' command line, one
//!   process per backend, log-log slopes of sweeps and report timestamps.
//!
//! `benches/pipeline.rs` (the lifting step and full training and inference steps of the `small`
//! model) uses the model and training crates directly.
#![deny(missing_docs)]

pub mod decoder;
pub mod error;
pub mod generator;
pub mod timing;

pub use error::{BenchError, Result};
pub use timing::{
    ab_args, bench_args, loglog_slope, runs_in_own_processes, selected_backends, time_runs, utc_now,
    write_report, SplitTimes, SplitTiming, Timing,
};
