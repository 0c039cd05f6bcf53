//! `sslcounter train`: the config from a file and flags, single-process and data-parallel runs,
//! progress and the loss curve.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use burn::module::AutodiffModule;
use indicatif::{ProgressBar, ProgressStyle};
use sslcounter_data::{Dataset, Size};
use sslcounter_render::RenderAutodiff;
use sslcounter_train::{
    train, train_parallel, ModelPreset, ParallelConfig, RunAccess, RunDir, TrainConfig, TrainOptions,
};

use crate::args::TrainArgs;
use crate::backend::{self, BackendJob};

/// The run's config: the --config file, or the --model preset (default: `small` with a dataset
/// directory, else the one matching the synthetic --size), then --no-ssl, then the config's own
/// flags.
pub(crate) fn train_config(a: &TrainArgs) -> Result<TrainConfig> {
    let mut config = match &a.config {
        Some(path) => TrainConfig::from_json_file(path)?,
        None => TrainConfig::preset(a.overrides.model().unwrap_or(match (&a.data.data, a.data.size) {
            (None, Size::Tiny) => ModelPreset::Tiny,
            _ => ModelPreset::Small,
        })),
    };
    if a.no_ssl {
        config = config.without_ssl();
    }
    a.overrides.apply(&mut config)?;
    config.validate()?;
    Ok(config)
}

pub(crate) fn progress_bar(steps: usize, label: &str) -> ProgressBar {
    let bar = ProgressBar::new(steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(label.to_string());
    bar
}

/// Trains into `out` and returns the trained model on the inner backend.
pub(crate) fn train_run<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    out: &Path,
    options: TrainOptions,
    device: &B::Device,
    label: &str,
    meter: &mut Meter,
) -> Result<sslcounter_train::System<B::InnerBackend>> {
    let run = RunDir::open_config(out, config)?;
    sslcounter_train::run_dir::write_json_atomic(&run.path("config.json"), config)?;
    let bar = progress_bar(sslcounter_train::step_plan(config, dataset)?.total_steps, label);
    let model = train::<B>(config, dataset, &run, &options, device, &mut |log| {
        meter.record(log.step);
        bar.set_position(log.step as u64);
        bar.set_message(format!("loss {:.4}", log.loss));
    })?;
    bar.finish();
    write_loss_curve(&run);
    Ok(model.valid())
}

/// Training speed, measured between the ends of the first and the last step seen (so neither
/// start-up nor the first, slower, step counts).
#[derive(Default)]
pub(crate) struct Meter {
    pub(crate) first: Option<(usize, Instant)>,
    pub(crate) last: Option<(usize, Instant)>,
}

impl Meter {
    pub(crate) fn record(&mut self, step: usize) {
        let now = Some((step, Instant::now()));
        if self.first.is_none() {
            self.first = now;
        }
        self.last = now;
    }

    /// Steps per second, when at least two steps were seen.
    pub(crate) fn steps_per_second(&self) -> Option<f64> {
        let ((a, ta), (b, tb)) = (self.first?, self.last?);
        let secs = tb.duration_since(ta).as_secs_f64();
        (b > a && secs > 0.0).then(|| (b - a) as f64 / secs)
    }
}

/// Data-parallel training: node 0 opens (and locks) the run directory and writes it; the other
/// nodes only read it (to resume).
pub(crate) fn parallel_run<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    args: &TrainArgs,
    devices: &[B::Device],
    parallel: &ParallelConfig,
    meter: &mut Meter,
) -> Result<()> {
    let label = format!("train (node {} of {})", parallel.node_rank, parallel.nodes);
    let bar = progress_bar(sslcounter_train::step_plan(config, dataset)?.total_steps, &label);
    let options = TrainOptions { resume: args.resume, stop_after: args.stop_after };
    let mut on_step = |log: &sslcounter_train::StepLog| {
        meter.record(log.step);
        bar.set_position(log.step as u64);
        bar.set_message(format!("loss {:.4}", log.loss));
    };
    if parallel.node_rank == 0 {
        let run = RunDir::open_config(&args.out, config)?;
        sslcounter_train::run_dir::write_json_atomic(&run.path("config.json"), config)?;
        let access = RunAccess::Writer(&run);
        train_parallel::<B>(config, dataset, access, &options, devices, parallel, &mut on_step)?;
        bar.finish();
        write_loss_curve(&run);
    } else {
        let access = RunAccess::Reader(&args.out);
        train_parallel::<B>(config, dataset, access, &options, devices, parallel, &mut on_step)?;
        bar.finish();
    }
    Ok(())
}

/// Draws `RUN/loss_curve.png` from the run's metrics log. A figure that cannot be drawn is
/// reported and does not fail the run, whose checkpoints are already written.
pub(crate) fn write_loss_curve(run: &RunDir) {
    let path = run.path("loss_curve.png");
    let logs: Result<Vec<sslcounter_train::StepLog>> = run
        .read_metrics()
        .map_err(anyhow::Error::from)
        .and_then(|v| v.into_iter().map(|x| serde_json::from_value(x).map_err(Into::into)).collect());
    match logs.and_then(|logs| Ok(sslcounter_train::figures::loss_curve_png(&logs, &path)?)) {
        Ok(()) => tracing::info!(path = %path.display(), "wrote the loss curve"),
        Err(e) => tracing::warn!("could not draw {}: {e:#}", path.display()),
    }
}

pub(crate) struct TrainJob {
    pub(crate) args: TrainArgs,
}

impl BackendJob for TrainJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, backend_name: &str) -> Result<()> {
        let config = train_config(&self.args)?;
        let parallel = self.args.parallel()?;
        let devices = backend::peer_devices::<B>(self.args.backend, &device, self.args.devices)?;
        let dataset = self.args.data.load()?;
        tracing::info!(backend = backend_name, frames = dataset.samples.len(), "training");
        let mut meter = Meter::default();
        if devices.len() == 1 && parallel.nodes == 1 {
            let options = TrainOptions { resume: self.args.resume, stop_after: self.args.stop_after };
            train_run::<B>(&config, &dataset, &self.args.out, options, &device, "train", &mut meter)?;
        } else {
            parallel_run::<B>(&config, &dataset, &self.args, &devices, &parallel, &mut meter)?;
        }
        let total = sslcounter_train::step_plan(&config, &dataset)?.total_steps;
        let steps = self.args.stop_after.map_or(total, |s| s.min(total));
        println!("trained {steps} steps into {}", self.args.out.display());
        if let Some(rate) = meter.steps_per_second() {
            println!(
                "speed: {rate:.2} steps/s, {:.2} frames/s ({} frames per step on {} peer(s), after the first step)",
                rate * config.batch_size as f64,
                config.batch_size,
                devices.len() * parallel.nodes
            );
        }
        Ok(())
    }
}
