//! `sslcounter`: synthesise multi-view crowd data, train SSLCounter, evaluate it.
//!
//! A thin layer over the library crates; the only place (with benches and tests) that names a
//! concrete burn backend, chosen at run time with `--backend`.

mod backend;
mod depth_prior;
mod gradients;
mod inspect;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use burn::module::AutodiffModule;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use sslcounter_data::synth::SplitMode;
use sslcounter_data::{
    generate, load_benchmark, load_mvdet, read_dataset, write_dataset, write_synthetic, Dataset,
    DepthPriorKind, LoadOptions, MvdetDataset, Preset, Size, Split, SynthConfig,
};
use sslcounter_render::RenderAutodiff;
use sslcounter_train::{
    constant_baseline, evaluate, train, train_parallel, Evaluation, ParallelConfig, RunAccess, RunDir,
    TrainConfig, TrainOptions,
};

use backend::{dispatch, BackendChoice, BackendJob};

/// Multi-view crowd counting with self-supervised neural rendering (SSLCounter).
#[derive(Parser)]
#[command(version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate a synthetic multi-view crowd dataset in the on-disk format.
    Synth(SynthArgs),
    /// Convert a real benchmark (PETS2009, CityStreet, CVCS, or Wildtrack / MultiviewX in the
    /// MVDet layout) from its released layout into the on-disk format that --data reads.
    Import(ImportArgs),
    /// Train SSLCounter (or, with --no-ssl, the supervised-only baseline) into a run directory.
    Train(TrainArgs),
    /// Evaluate a trained run on a split; writes RUN/eval-<split>.json.
    Eval(EvalArgs),
    /// Count people in one multi-view frame (one image per camera of a rig file) with a trained
    /// run; prints the scene and per-view counts and writes a bird's-eye density PNG.
    Predict(inspect::PredictArgs),
    /// Render a frame through a trained run: for each view the reference image, rendered
    /// colour, depth and density side by side, and a bird's-eye panel of ground truth and
    /// prediction (PNG files).
    Render(inspect::RenderArgs),
    /// Each loss term's gradient norm per part of the system (encoder, lifting, 3D network, the
    /// fields' trunk and heads) on a run's last checkpoint or initial weights, averaged over a
    /// few frames; prints a table and writes RUN/gradients-<split>-step<N>.json.
    Gradients(gradients::GradientsArgs),
    /// The main job: synthesise a small CityStreet-like set, train SSLCounter with 70 % labels
    /// and SSL on, train the supervised-only baseline, and compare both with the constant
    /// baseline on the test split.
    Demo(DemoArgs),
    /// Write depth priors for a dataset directory, from a monocular depth network in an ONNX
    /// file (run on the CPU) or from the calibration alone (--geometric).
    DepthPrior(depth_prior::DepthPriorArgs),
    /// Run burn-collective's orchestrator, which the processes of a several-node `train --nodes N`
    /// register with (it listens on every interface; stop it with Ctrl-C once the run is over).
    Orchestrator(OrchestratorArgs),
    /// List the backends compiled into this binary.
    Backends,
}

#[derive(Args)]
struct SynthArgs {
    /// Which benchmark to imitate: pets, citystreet or cvcs.
    #[arg(long, default_value = "citystreet")]
    preset: Preset,
    /// Dataset size: tiny (tests), small (CPU reproduction) or full.
    #[arg(long, default_value = "small")]
    size: Size,
    /// Master seed; everything is deterministic given it.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (created; must not hold another dataset).
    #[arg(long)]
    out: PathBuf,
    /// Frames per split instead of the preset's, as TRAIN,VAL,TEST (for cvcs: per scene).
    #[arg(long, value_delimiter = ',', value_name = "TRAIN,VAL,TEST")]
    frames: Option<Vec<usize>>,
    /// Clips (separately simulated crowds) per split instead of the preset's, as TRAIN,VAL,TEST;
    /// pets and citystreet only (cvcs splits by scene).
    #[arg(long, value_delimiter = ',', value_name = "TRAIN,VAL,TEST")]
    clips: Option<Vec<usize>>,
}

impl SynthArgs {
    /// The preset's configuration with `--frames` and `--clips` applied.
    fn config(&self) -> Result<SynthConfig> {
        let mut config = SynthConfig::preset(self.preset, self.size, self.seed);
        let triple = |flag: &str, v: &[usize]| -> Result<[usize; 3]> {
            <[usize; 3]>::try_from(v)
                .map_err(|_| anyhow::anyhow!("--{flag} takes three numbers TRAIN,VAL,TEST, got {v:?}"))
        };
        if let Some(frames) = &self.frames {
            config.frames = triple("frames", frames)?;
        }
        if let Some(clips) = &self.clips {
            let clips = triple("clips", clips)?;
            match &mut config.split_mode {
                SplitMode::Clips { clips: c } => *c = clips,
                other => anyhow::bail!(
                    "--clips applies to presets split into clips (pets, citystreet); {} splits as {other:?}",
                    self.preset.name()
                ),
            }
        }
        config.validate()?;
        Ok(config)
    }
}

/// A released layout `import` reads: a benchmark's own (pets, citystreet, cvcs) or the MVDet
/// layout of Wildtrack and MultiviewX.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    /// PETS2009, CityStreet or CVCS.
    Benchmark(Preset),
    /// Wildtrack or MultiviewX.
    Mvdet(MvdetDataset),
}

impl std::str::FromStr for Layout {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if let Ok(d) = s.parse::<MvdetDataset>() {
            return Ok(Layout::Mvdet(d));
        }
        s.parse::<Preset>()
            .map(Layout::Benchmark)
            .map_err(|_| format!("unknown layout '{s}' (pets, citystreet, cvcs, wildtrack, multiviewx)"))
    }
}

impl Layout {
    /// The name used on the command line.
    fn name(self) -> &'static str {
        match self {
            Layout::Benchmark(p) => p.name(),
            Layout::Mvdet(d) => d.name(),
        }
    }

    /// The synthetic preset whose sizes `--size` takes: the benchmark's own, and CityStreet's
    /// (16:9 images, like the MVDet datasets' 1920 x 1080) for the MVDet layouts.
    fn like(self) -> Preset {
        match self {
            Layout::Benchmark(p) => p,
            Layout::Mvdet(_) => Preset::CityStreet,
        }
    }
}

#[derive(Args)]
struct ImportArgs {
    /// Which released layout --root holds: pets, citystreet, cvcs, or the MVDet layout's
    /// wildtrack or multiviewx (also the layout for your own cameras, see docs/datasets.md).
    #[arg(long)]
    layout: Layout,
    /// The dataset's root directory, in its released layout (see docs/datasets.md).
    #[arg(long)]
    root: PathBuf,
    /// Output directory (created; must not hold another dataset).
    #[arg(long)]
    out: PathBuf,
    /// Import at the image width and density grids of this synthetic size (tiny, small or
    /// full) of the same benchmark (CityStreet's for wildtrack and multiviewx), so that a model
    /// config sized for it fits; without it,
    /// images keep their stored size and the grids are CountFormer's (0.4 m ground cells,
    /// 128 x 128 x 8 scene volume).
    #[arg(long)]
    size: Option<Size>,
    /// Resize every image to this width in pixels (overrides the width --size gives).
    #[arg(long, conflicts_with = "scale")]
    width: Option<u32>,
    /// Resize factor for the stored images (instead of a width).
    #[arg(long)]
    scale: Option<f64>,
    /// Directory of precomputed depth priors, in the loader's layout (see docs/datasets.md).
    #[arg(long)]
    prior_dir: Option<PathBuf>,
    /// What those priors mean: relative_disparity (Depth Anything; the default),
    /// relative_depth or metric_depth.
    #[arg(long, default_value = "relative_disparity")]
    prior_kind: DepthPriorKind,
    /// Training frames (PETS2009, CityStreet, Wildtrack, MultiviewX: the last ones in time
    /// order) or training scenes (CVCS) held out as the validation split.
    #[arg(long, default_value_t = 0)]
    val_count: usize,
    /// Views sampled per item (CVCS).
    #[arg(long, default_value_t = 5)]
    views_per_item: usize,
    /// Seed of the per-item view sampling (CVCS).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Metres per CVCS world unit (for its `world` coordinates and `tvec`).
    #[arg(long, default_value_t = 1.0)]
    cvcs_world_unit_m: f64,
    /// Height of each person's head above their ground position (wildtrack, multiviewx),
    /// metres.
    #[arg(long, default_value_t = 1.8)]
    person_height: f64,
    /// Warn when labelled feet project further than this from the bottoms of their boxes
    /// (median per camera, 1920 x 1080 pixels; wildtrack, multiviewx).
    #[arg(long, default_value_t = 20.0)]
    reprojection_warn_px: f64,
}

impl ImportArgs {
    /// The loader options these arguments ask for.
    fn options(&self) -> LoadOptions {
        let mut options = LoadOptions {
            prior_dir: self.prior_dir.clone(),
            prior_kind: self.prior_kind,
            val_count: self.val_count,
            views_per_item: self.views_per_item,
            seed: self.seed,
            cvcs_world_unit_m: self.cvcs_world_unit_m,
            person_height_m: self.person_height,
            reprojection_warn_px: self.reprojection_warn_px,
            ..LoadOptions::default()
        };
        if let Some(size) = self.size {
            let like = SynthConfig::preset(self.layout.like(), size, 0);
            options.width = Some(like.width);
            options.density = like.density;
        }
        if let Some(scale) = self.scale {
            options.scale = scale;
            options.width = None;
        }
        if self.width.is_some() {
            options.width = self.width;
        }
        options
    }
}

/// `sslcounter import`: loads a released layout and writes it in the on-disk format.
fn import(a: &ImportArgs) -> Result<()> {
    // Checked before the (long) load, so that a wrong --out costs nothing.
    if a.out.join("manifest.json").exists() {
        anyhow::bail!(
            "{}: already holds a dataset (manifest.json); import into a new directory",
            a.out.display()
        );
    }
    let start = Instant::now();
    let context = || format!("loading {} from {}", a.layout.name(), a.root.display());
    let (dataset, check) = match a.layout {
        Layout::Benchmark(p) => (load_benchmark(p, &a.root, &a.options()).with_context(context)?, None),
        Layout::Mvdet(d) => {
            let (dataset, check) = load_mvdet(&a.root, d, &a.options()).with_context(context)?;
            (dataset, Some(check))
        }
    };
    let manifest = write_dataset(&dataset, &a.out)?;
    let views = dataset.samples.first().map(|s| &s.frame().views);
    println!(
        "imported {} frames ({} train, {} val, {} test) of {} views ({}x{}) into {} in {:.1} s",
        dataset.samples.len(),
        dataset.splits.train.len(),
        dataset.splits.val.len(),
        dataset.splits.test.len(),
        views.map_or(0, Vec::len),
        views.and_then(|v| v.first()).map_or(0, |v| v.camera.width),
        views.and_then(|v| v.first()).map_or(0, |v| v.camera.height),
        manifest.display(),
        start.elapsed().as_secs_f64()
    );
    if let Some(check) = check {
        println!("{}", check.summary());
        for w in check.warnings() {
            tracing::warn!("{w}");
        }
    }
    Ok(())
}

#[derive(Args, Clone)]
struct DataSource {
    /// A dataset directory in the on-disk format (see docs/datasets.md). Without it, a synthetic
    /// dataset is generated in memory from --preset and --size.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Synthetic preset when --data is absent: pets, citystreet or cvcs.
    #[arg(long, default_value = "citystreet")]
    preset: Preset,
    /// Synthetic size when --data is absent: tiny, small or full.
    #[arg(long, default_value = "tiny")]
    size: Size,
    /// Seed of the synthetic dataset.
    #[arg(long, default_value_t = 0)]
    data_seed: u64,
}

impl DataSource {
    fn load(&self) -> Result<Dataset> {
        match &self.data {
            Some(dir) => read_dataset(dir).with_context(|| format!("reading dataset {}", dir.display())),
            None => Ok(generate(&SynthConfig::preset(self.preset, self.size, self.data_seed))?),
        }
    }
}

#[derive(Args, Clone)]
struct TrainArgs {
    #[command(flatten)]
    data: DataSource,
    /// Run directory (created; refused if it holds another run).
    #[arg(long)]
    out: PathBuf,
    /// A JSON training config (unknown keys are errors). Flags below override its values.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Model and training preset: tiny, small or paper (default: small with --data, else the
    /// one matching --size).
    #[arg(long)]
    model: Option<String>,
    /// Optimiser steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Fraction of training frames whose labels are used, in (0, 1].
    #[arg(long)]
    labeled_fraction: Option<f64>,
    /// Train without any self-supervised term (the supervised-only baseline).
    #[arg(long)]
    no_ssl: bool,
    /// Also run the self-supervised terms on the validation frames (transductive).
    #[arg(long)]
    ssl_on_val: bool,
    /// Make as many supervised updates as the supervised-only run (same labeled frames, order
    /// and rays) and add the unlabeled frames' steps between them; --steps then counts the
    /// supervised-only run's steps.
    #[arg(long)]
    equal_supervised_updates: bool,
    /// Master seed of the run.
    #[arg(long)]
    seed: Option<u64>,
    /// Continue from the run's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Stop once this many steps are done (continue later with --resume).
    #[arg(long)]
    stop_after: Option<usize>,
    /// Backend: ndarray (default build), flex or wgpu (when compiled in).
    #[arg(long, default_value = "ndarray")]
    backend: BackendChoice,
    /// Frames per optimiser step, over all peers together (the config's batch_size).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Data-parallel peers in this process: GPUs 0..N (wgpu), or N threads on the CPU backends.
    #[arg(long, default_value_t = 1)]
    devices: usize,
    /// Processes (machines) in a data-parallel run; each runs `train` with its own --node-rank
    /// (node 0 writes the run directory) and the same config, data and --devices.
    #[arg(long, default_value_t = 1)]
    nodes: usize,
    /// This process's rank among the --nodes, from 0.
    #[arg(long, default_value_t = 0)]
    node_rank: usize,
    /// The orchestrator's HOST:PORT (see `sslcounter orchestrator`), with --nodes above 1.
    #[arg(long)]
    orchestrator: Option<String>,
    /// This node's HOST:PORT as the other nodes reach it, with --nodes above 1 (the port is
    /// opened here for their tensor downloads).
    #[arg(long)]
    node_address: Option<String>,
    /// Seconds a peer waits for the others, to join and at each step, before it stops the run.
    #[arg(long, default_value_t = sslcounter_train::parallel::DEFAULT_TIMEOUT.as_secs_f64())]
    peer_timeout: f64,
}

impl TrainArgs {
    /// The data-parallel layout beyond this process's devices.
    fn parallel(&self) -> Result<ParallelConfig> {
        if !(self.peer_timeout.is_finite() && self.peer_timeout > 0.0) {
            anyhow::bail!("--peer-timeout must be a positive number of seconds, got {}", self.peer_timeout);
        }
        Ok(ParallelConfig {
            nodes: self.nodes,
            node_rank: self.node_rank,
            orchestrator: self.orchestrator.clone(),
            node_address: self.node_address.clone(),
            timeout: std::time::Duration::from_secs_f64(self.peer_timeout),
        })
    }
}

#[derive(Args)]
struct OrchestratorArgs {
    /// TCP port to listen on (burn's orchestrator binds it on every interface).
    #[arg(long)]
    port: u16,
}

#[derive(Args)]
struct EvalArgs {
    #[command(flatten)]
    data: DataSource,
    /// Run directory written by `train`.
    #[arg(long)]
    run: PathBuf,
    /// Split to evaluate: train, val or test.
    #[arg(long, default_value = "test")]
    split: SplitArg,
    /// Also evaluate the late-fusion baseline (MVMS-style) built on this run's per-view density
    /// maps; writes RUN/eval-<split>-late-fusion.json.
    #[arg(long)]
    late_fusion: bool,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    backend: BackendChoice,
}

#[derive(Args)]
struct DemoArgs {
    /// Output directory for the demo's dataset, runs and results.
    #[arg(long, default_value = "demo-output")]
    out: PathBuf,
    /// Synthetic size: small (the numbers in docs/reproduction.md) or tiny (a quick look).
    #[arg(long, default_value = "small")]
    size: Size,
    /// Optimiser steps per model (default: the size's config).
    #[arg(long)]
    steps: Option<usize>,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    backend: BackendChoice,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum SplitArg {
    Train,
    Val,
    Test,
}

impl From<SplitArg> for Split {
    fn from(s: SplitArg) -> Split {
        match s {
            SplitArg::Train => Split::Train,
            SplitArg::Val => Split::Val,
            SplitArg::Test => Split::Test,
        }
    }
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(log_colours())
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {}", error_message(&e));
        std::process::exit(1);
    }
}

/// Whether log lines carry ANSI colour codes: only when standard error is a terminal and
/// `NO_COLOR` is unset or empty (<https://no-color.org>), so that logs piped to a file or a CI
/// log stay plain text.
fn log_colours() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// The error and its causes joined by `: `, skipping a cause whose text the message already
/// holds (the library errors print their source in their own message).
fn error_message(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let part = cause.to_string();
        if !text.contains(&part) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&part);
        }
    }
    text
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Synth(a) => {
            let config = a.config()?;
            let start = Instant::now();
            let manifest = write_synthetic(&config, &a.out)?;
            println!("wrote {} in {:.1} s", manifest.display(), start.elapsed().as_secs_f64());
            let text = std::fs::read_to_string(&manifest)?;
            let written: sslcounter_data::format::Manifest = serde_json::from_str(&text)?;
            print!("{}", written.compute_count_stats().table());
            Ok(())
        }
        Command::Import(a) => import(&a),
        Command::Train(a) => {
            let backend = a.backend;
            dispatch(backend, TrainJob { args: a }).map(|_| ())
        }
        Command::Eval(a) => {
            let backend = a.backend;
            dispatch(backend, EvalJob { args: a })
        }
        Command::Predict(a) => {
            let backend = a.backend;
            dispatch(backend, inspect::PredictJob { args: a })
        }
        Command::Render(a) => {
            let backend = a.backend;
            dispatch(backend, inspect::RenderJob { args: a })
        }
        Command::Gradients(a) => {
            let backend = a.backend;
            dispatch(backend, gradients::GradientsJob { args: a })
        }
        Command::Demo(a) => {
            let backend = a.backend;
            dispatch(backend, DemoJob { args: a })
        }
        Command::DepthPrior(a) => depth_prior::run(a),
        Command::Orchestrator(a) => {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("starting the orchestrator's runtime")?;
            println!("orchestrator: listening on port {} (every interface); Ctrl-C stops it", a.port);
            runtime.block_on(burn_collective::start_global_orchestrator(a.port));
            Ok(())
        }
        Command::Backends => {
            for b in BackendChoice::compiled() {
                println!("{}", b.name());
            }
            Ok(())
        }
    }
}

fn train_config(a: &TrainArgs) -> Result<TrainConfig> {
    let mut config = match &a.config {
        Some(path) => TrainConfig::from_json_file(path)?,
        // With a dataset directory the `small` preset is the default; with a synthetic set, the
        // preset matching its size.
        None => match a.model.as_deref().unwrap_or(if a.data.data.is_some() {
            "small"
        } else {
            a.data.size.name()
        }) {
            "tiny" => TrainConfig::tiny(),
            _ => TrainConfig::small(),
        },
    };
    if let Some(m) = &a.model {
        config.model = m.clone();
    }
    if let Some(s) = a.steps {
        config.steps = s;
    }
    if let Some(f) = a.labeled_fraction {
        config.labeled_fraction = f;
    }
    if let Some(s) = a.seed {
        config.seed = s;
    }
    if a.no_ssl {
        config = config.without_ssl();
    }
    if a.ssl_on_val {
        config.ssl_on_val = true;
    }
    if a.equal_supervised_updates {
        config.equal_supervised_updates = true;
    }
    if let Some(b) = a.batch_size {
        config.batch_size = b;
    }
    config.validate()?;
    Ok(config)
}

fn progress_bar(steps: usize, label: &str) -> ProgressBar {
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
fn train_run<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    out: &Path,
    options: TrainOptions,
    device: &B::Device,
    label: &str,
    meter: &mut Meter,
) -> Result<sslcounter_train::System<B::InnerBackend>> {
    let run = RunDir::open(out, &config.hash())?;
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
struct Meter {
    first: Option<(usize, Instant)>,
    last: Option<(usize, Instant)>,
}

impl Meter {
    fn record(&mut self, step: usize) {
        let now = Some((step, Instant::now()));
        if self.first.is_none() {
            self.first = now;
        }
        self.last = now;
    }

    /// Steps per second, when at least two steps were seen.
    fn steps_per_second(&self) -> Option<f64> {
        let ((a, ta), (b, tb)) = (self.first?, self.last?);
        let secs = tb.duration_since(ta).as_secs_f64();
        (b > a && secs > 0.0).then(|| (b - a) as f64 / secs)
    }
}

/// Data-parallel training: node 0 opens (and locks) the run directory and writes it; the other
/// nodes only read it (to resume).
fn parallel_run<B: RenderAutodiff>(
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
        let run = RunDir::open(&args.out, &config.hash())?;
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
fn write_loss_curve(run: &RunDir) {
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

struct TrainJob {
    args: TrainArgs,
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

struct EvalJob {
    args: EvalArgs,
}

impl BackendJob for EvalJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, _backend_name: &str) -> Result<()> {
        let loaded = inspect::load_run::<B::InnerBackend>(&self.args.run, &device)?;
        let (config, model, run) = (loaded.config, loaded.system, loaded.run);
        tracing::info!(step = loaded.step, "evaluating the last checkpoint");
        let dataset = self.args.data.load()?;
        let split: Split = self.args.split.into();
        let eval = evaluate(&model, &dataset, split, config.density_scale, &device)?;
        let name = format!("eval-{}.json", split_name(split));
        sslcounter_train::run_dir::write_json_atomic(&run.path(&name), &eval)?;
        if self.args.late_fusion {
            let fusion = sslcounter_train::evaluate_late_fusion(
                &model,
                &dataset,
                split,
                sslcounter_train::DEFAULT_PLANE_HEIGHT,
                config.density_scale,
                &device,
            )?;
            let name = format!("eval-{}-late-fusion.json", split_name(split));
            sslcounter_train::run_dir::write_json_atomic(&run.path(&name), &fusion)?;
            print_table(&[("model", &eval), ("late fusion (MVMS-style)", &fusion)]);
        } else {
            print_table(&[("model", &eval)]);
        }
        Ok(())
    }
}

fn split_name(split: Split) -> &'static str {
    match split {
        Split::Train => "train",
        Split::Val => "val",
        Split::Test => "test",
    }
}

struct DemoJob {
    args: DemoArgs,
}

impl BackendJob for DemoJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, backend_name: &str) -> Result<()> {
        let a = self.args;
        let start = Instant::now();
        let synth = SynthConfig::preset(Preset::CityStreet, a.size, 0);
        let data_dir = a.out.join("data");
        if !data_dir.join("manifest.json").exists() {
            write_synthetic(&synth, &data_dir)?;
        }
        let dataset = read_dataset(&data_dir)?;
        println!(
            "dataset: {} frames of {} views ({}x{}), backend {backend_name}",
            dataset.samples.len(),
            dataset.samples.first().map_or(0, |s| s.frame().views.len()),
            synth.width,
            synth.height
        );
        let mut config = if a.size == Size::Tiny { TrainConfig::tiny() } else { TrainConfig::small() };
        if let Some(s) = a.steps {
            config.steps = s;
        }
        config.labeled_fraction = 0.7;
        // SSLCounter makes the supervised-only run's supervised updates (same labeled frames,
        // order and rays), with its unlabeled steps besides, so the two differ in the SSL terms.
        let ssl = TrainConfig { equal_supervised_updates: true, ..config.clone() };
        let no_ssl = config.clone().without_ssl();
        let inner = device.clone();
        let resume = TrainOptions { resume: true, stop_after: None };
        let ssl_model = train_run::<B>(
            &ssl,
            &dataset,
            &a.out.join("run-ssl"),
            resume,
            &device,
            "SSLCounter",
            &mut Meter::default(),
        )?;
        let ssl_eval = evaluate(&ssl_model, &dataset, Split::Test, ssl.density_scale, &inner)?;
        let base_model = train_run::<B>(
            &no_ssl,
            &dataset,
            &a.out.join("run-no-ssl"),
            resume,
            &device,
            "no SSL",
            &mut Meter::default(),
        )?;
        let base_eval = evaluate(&base_model, &dataset, Split::Test, no_ssl.density_scale, &inner)?;
        // The late-fusion baseline reads the supervised-only model's per-view density maps.
        let fusion_eval = sslcounter_train::evaluate_late_fusion(
            &base_model,
            &dataset,
            Split::Test,
            sslcounter_train::DEFAULT_PLANE_HEIGHT,
            no_ssl.density_scale,
            &inner,
        )?;
        let constant = constant_baseline(&dataset, config.labeled_fraction, config.seed, Split::Test)?;
        let figures =
            demo_figures(&dataset, &ssl_model, &base_model, &config, &a.out.join("figures"), &inner)?;
        let results = serde_json::json!({
            "sslcounter": ssl_eval, "no_ssl": base_eval, "late_fusion": fusion_eval, "constant": constant,
            "steps": config.steps, "ssl_steps": sslcounter_train::step_plan(&ssl, &dataset)?.total_steps,
            "labeled_fraction": config.labeled_fraction,
            "backend": backend_name, "seconds": start.elapsed().as_secs_f64(),
        });
        sslcounter_train::run_dir::write_json_atomic(&a.out.join("results.json"), &results)?;
        println!(
            "\ntest split, {} labels, {} supervised steps each (SSLCounter: {} steps in all):",
            config.labeled_fraction,
            config.steps,
            sslcounter_train::step_plan(&ssl, &dataset)?.total_steps
        );
        print_table(&[
            ("SSLCounter", &ssl_eval),
            ("no SSL (supervised only)", &base_eval),
            ("late fusion (MVMS-style)", &fusion_eval),
            ("constant (mean count)", &constant),
        ]);
        for f in &figures {
            println!("figure: {}", f.display());
        }
        println!(
            "\nwrote {} in {:.0} s",
            a.out.join("results.json").display(),
            start.elapsed().as_secs_f64()
        );
        Ok(())
    }
}

/// The demo's figures for the first test frame: SSLCounter's renders of every view, and the
/// bird's-eye maps of ground truth, SSLCounter, the supervised-only model and late fusion.
fn demo_figures<B: sslcounter_render::RenderOps>(
    dataset: &Dataset,
    ssl: &sslcounter_train::System<B>,
    base: &sslcounter_train::System<B>,
    config: &TrainConfig,
    out: &Path,
    device: &B::Device,
) -> Result<Vec<PathBuf>> {
    let Some(sample) = dataset.split(Split::Test).next() else { return Ok(Vec::new()) };
    let frame = sample.frame();
    let grid = sslcounter_train::trainer::frame_grid(dataset, frame)?;
    let views: Vec<usize> = (0..frame.views.len()).collect();
    let settings = sslcounter_train::RenderSettings::default();
    let mut written = inspect::write_view_figures(ssl, frame, &grid, &views, &settings, out, device)?;
    let scale = config.density_scale;
    let predictions = [
        ("SSLCounter", sslcounter_train::predicted_birds_eye(ssl, frame, &grid, scale, device)?),
        ("no SSL", sslcounter_train::predicted_birds_eye(base, frame, &grid, scale, device)?),
        (
            "late fusion",
            sslcounter_train::fusion::late_fusion_birds_eye(
                base,
                frame,
                &grid,
                dataset.density.ground_cell_m,
                sslcounter_train::DEFAULT_PLANE_HEIGHT,
                scale,
                device,
            )?,
        ),
    ];
    written.push(inspect::write_birds_eye(frame, Some(sample.labels()), &predictions, out)?);
    Ok(written)
}

fn print_table(rows: &[(&str, &Evaluation)]) {
    let views = rows.first().map_or(0, |(_, e)| e.per_view.len());
    let mut header = format!("{:<28} {:>14}", "method", "scene MAE/NAE");
    for v in 0..views {
        header.push_str(&format!(" {:>14}", format!("view {} MAE/NAE", v + 1)));
    }
    println!("{header}");
    for (name, e) in rows {
        let mut line = format!("{:<28} {:>14}", name, format!("{:.2}/{:.3}", e.scene.mae, e.scene.nae));
        for v in &e.per_view {
            line.push_str(&format!(" {:>14}", format!("{:.2}/{:.3}", v.mae, v.nae)));
        }
        println!("{line}");
    }
}
