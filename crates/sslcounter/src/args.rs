//! The command line's arguments: subcommands and their flags (clap derive).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use sslcounter_data::synth::SplitMode;
use sslcounter_data::{
    generate, read_dataset, Dataset, DepthPriorKind, MvdetDataset, Preset, Size, Split, SynthConfig,
};
use sslcounter_train::{ModelPreset, ParallelConfig, TrainConfig};

use crate::backend::BackendChoice;
use crate::{depth_prior, gradients, inspect};

/// Multi-view crowd counting with self-supervised neural rendering (SSLCounter).
#[derive(Parser)]
#[command(version, about, long_about = None)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Subcommand)]
pub(crate) enum Command {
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
pub(crate) struct SynthArgs {
    /// Which benchmark to imitate: pets, citystreet or cvcs.
    #[arg(long, default_value = "citystreet")]
    pub(crate) preset: Preset,
    /// Dataset size: tiny (tests), small (CPU reproduction) or full.
    #[arg(long, default_value = "small")]
    pub(crate) size: Size,
    /// Master seed; everything is deterministic given it.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Output directory (created; must not hold another dataset).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Frames per split instead of the preset's, as TRAIN,VAL,TEST (for cvcs: per scene).
    #[arg(long, value_delimiter = ',', value_name = "TRAIN,VAL,TEST")]
    pub(crate) frames: Option<Vec<usize>>,
    /// Clips (separately simulated crowds) per split instead of the preset's, as TRAIN,VAL,TEST;
    /// pets and citystreet only (cvcs splits by scene).
    #[arg(long, value_delimiter = ',', value_name = "TRAIN,VAL,TEST")]
    pub(crate) clips: Option<Vec<usize>>,
    /// Scenes per split instead of the preset's, as TRAIN,VAL,TEST; cvcs only (its splits are
    /// disjoint scenes). Scenes are built from --seed and their place in the list (training
    /// scenes first), so another count changes the validation and test scenes too.
    #[arg(long, value_delimiter = ',', value_name = "TRAIN,VAL,TEST")]
    pub(crate) scenes: Option<Vec<usize>>,
    /// Clips (separately simulated crowds) per scene instead of the preset's; cvcs only. Each
    /// scene's frames (--frames) are cut into this many clips.
    #[arg(long, value_name = "N")]
    pub(crate) clips_per_scene: Option<usize>,
}

impl SynthArgs {
    /// The preset's configuration with `--frames`, `--clips`, `--scenes` and `--clips-per-scene`
    /// applied.
    pub(crate) fn config(&self) -> Result<SynthConfig> {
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
        if self.scenes.is_some() || self.clips_per_scene.is_some() {
            let scenes = self.scenes.as_deref().map(|v| triple("scenes", v)).transpose()?;
            match &mut config.split_mode {
                SplitMode::CrossScene { scenes: s, clips_per_scene: c } => {
                    if let Some(scenes) = scenes {
                        *s = scenes;
                    }
                    if let Some(n) = self.clips_per_scene {
                        *c = n;
                    }
                }
                other => anyhow::bail!(
                    "--scenes and --clips-per-scene apply to presets split by scene (cvcs); {} splits as {other:?}",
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
pub(crate) enum Layout {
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
    pub(crate) fn name(self) -> &'static str {
        match self {
            Layout::Benchmark(p) => p.name(),
            Layout::Mvdet(d) => d.name(),
        }
    }

    /// The synthetic preset whose sizes `--size` takes: the benchmark's own, and CityStreet's
    /// (16:9 images, like the MVDet datasets' 1920 x 1080) for the MVDet layouts.
    pub(crate) fn like(self) -> Preset {
        match self {
            Layout::Benchmark(p) => p,
            Layout::Mvdet(_) => Preset::CityStreet,
        }
    }
}

#[derive(Args)]
pub(crate) struct ImportArgs {
    /// Which released layout --root holds: pets, citystreet, cvcs, or the MVDet layout's
    /// wildtrack or multiviewx (also the layout for your own cameras, see docs/datasets.md).
    #[arg(long)]
    pub(crate) layout: Layout,
    /// The dataset's root directory, in its released layout (see docs/datasets.md).
    #[arg(long)]
    pub(crate) root: PathBuf,
    /// Output directory (created; must not hold another dataset).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Import at the image width and density grids of this synthetic size (tiny, small or
    /// full) of the same benchmark (CityStreet's for wildtrack and multiviewx), so that a model
    /// config sized for it fits; without it,
    /// images keep their stored size and the grids are CountFormer's (0.4 m ground cells,
    /// 128 x 128 x 8 scene volume).
    #[arg(long)]
    pub(crate) size: Option<Size>,
    /// Resize every image to this width in pixels (overrides the width --size gives).
    #[arg(long, conflicts_with = "scale")]
    pub(crate) width: Option<u32>,
    /// Resize factor for the stored images (instead of a width).
    #[arg(long)]
    pub(crate) scale: Option<f64>,
    /// Directory of precomputed depth priors, in the loader's layout (see docs/datasets.md).
    #[arg(long)]
    pub(crate) prior_dir: Option<PathBuf>,
    /// What those priors mean: relative_disparity (Depth Anything; the default),
    /// relative_depth or metric_depth.
    #[arg(long, default_value = "relative_disparity")]
    pub(crate) prior_kind: DepthPriorKind,
    /// Training frames (PETS2009, CityStreet, Wildtrack, MultiviewX: the last ones in time
    /// order) or training scenes (CVCS) held out as the validation split.
    #[arg(long, default_value_t = 0)]
    pub(crate) val_count: usize,
    /// Views sampled per item (CVCS).
    #[arg(long, default_value_t = 5)]
    pub(crate) views_per_item: usize,
    /// Seed of the per-item view sampling (CVCS).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Metres per CVCS world unit (for its `world` coordinates and `tvec`).
    #[arg(long, default_value_t = 1.0)]
    pub(crate) cvcs_world_unit_m: f64,
    /// Height of each person's head above their ground position (wildtrack, multiviewx),
    /// metres.
    #[arg(long, default_value_t = 1.8)]
    pub(crate) person_height: f64,
    /// Warn when labelled feet project further than this from the bottoms of their boxes
    /// (median per camera, 1920 x 1080 pixels; wildtrack, multiviewx).
    #[arg(long, default_value_t = 20.0)]
    pub(crate) reprojection_warn_px: f64,
}

#[derive(Args, Clone)]
pub(crate) struct DataSource {
    /// A dataset directory in the on-disk format (see docs/datasets.md). Without it, a synthetic
    /// dataset is generated in memory from --preset and --size.
    #[arg(long)]
    pub(crate) data: Option<PathBuf>,
    /// Synthetic preset when --data is absent: pets, citystreet or cvcs.
    #[arg(long, default_value = "citystreet")]
    pub(crate) preset: Preset,
    /// Synthetic size when --data is absent: tiny, small or full.
    #[arg(long, default_value = "tiny")]
    pub(crate) size: Size,
    /// Seed of the synthetic dataset.
    #[arg(long, default_value_t = 0)]
    pub(crate) data_seed: u64,
}

impl DataSource {
    pub(crate) fn load(&self) -> Result<Dataset> {
        match &self.data {
            Some(dir) => read_dataset(dir).with_context(|| format!("reading dataset {}", dir.display())),
            None => Ok(generate(&SynthConfig::preset(self.preset, self.size, self.data_seed))?),
        }
    }
}

#[derive(Args, Clone)]
pub(crate) struct TrainArgs {
    #[command(flatten)]
    pub(crate) data: DataSource,
    /// Run directory (created; refused if it holds another run).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// A JSON training config (unknown keys are errors). The config's flags override its values.
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Train without any self-supervised term (the supervised-only baseline): sets
    /// ssl_on_train and ssl_on_val to false before the other flags apply.
    #[arg(long)]
    pub(crate) no_ssl: bool,
    /// The training config's fields, each a flag (`TrainConfig`); without --config they
    /// override the --model preset (default: small with --data, else the one matching --size).
    #[command(flatten, next_help_heading = "Training config (override the preset or --config)")]
    pub(crate) overrides: ConfigFlags,
    /// Continue from the run's last checkpoint.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Stop once this many steps are done (continue later with --resume).
    #[arg(long)]
    pub(crate) stop_after: Option<usize>,
    /// Backend: ndarray (default build), flex or wgpu (when compiled in).
    #[arg(long, default_value = "ndarray")]
    pub(crate) backend: BackendChoice,
    /// Data-parallel peers in this process: GPUs 0..N (wgpu), or N threads on the CPU backends.
    #[arg(long, default_value_t = 1)]
    pub(crate) devices: usize,
    /// Processes (machines) in a data-parallel run; each runs `train` with its own --node-rank
    /// (node 0 writes the run directory) and the same config, data and --devices.
    #[arg(long, default_value_t = 1)]
    pub(crate) nodes: usize,
    /// This process's rank among the --nodes, from 0.
    #[arg(long, default_value_t = 0)]
    pub(crate) node_rank: usize,
    /// The orchestrator's HOST:PORT (see `sslcounter orchestrator`), with --nodes above 1.
    #[arg(long)]
    pub(crate) orchestrator: Option<String>,
    /// This node's HOST:PORT as the other nodes reach it, with --nodes above 1 (the port is
    /// opened here for their tensor downloads).
    #[arg(long)]
    pub(crate) node_address: Option<String>,
    /// Seconds a peer waits for the others, to join and at each step, before it stops the run.
    #[arg(long, default_value_t = sslcounter_train::parallel::DEFAULT_TIMEOUT.as_secs_f64())]
    pub(crate) peer_timeout: f64,
}

impl TrainArgs {
    /// The data-parallel layout beyond this process's devices.
    pub(crate) fn parallel(&self) -> Result<ParallelConfig> {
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

/// The training config's flags as given on a command line: [`TrainConfig`]'s own clap
/// arguments, without defaults, applied over a preset or a config file by
/// [`ConfigFlags::apply`] (only the fields that were named change).
#[derive(Clone, Debug)]
pub(crate) struct ConfigFlags(clap::ArgMatches);

impl clap::FromArgMatches for ConfigFlags {
    fn from_arg_matches(matches: &clap::ArgMatches) -> std::result::Result<Self, clap::Error> {
        Ok(Self(matches.clone()))
    }

    fn update_from_arg_matches(
        &mut self,
        matches: &clap::ArgMatches,
    ) -> std::result::Result<(), clap::Error> {
        self.0 = matches.clone();
        Ok(())
    }
}

impl Args for ConfigFlags {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        TrainConfig::augment_args_for_update(cmd).mut_args(plain_help)
    }

    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        TrainConfig::augment_args_for_update(cmd).mut_args(plain_help)
    }
}

/// The config's help comes from its rustdoc, whose links (``[`TrainConfig::hash`]``) read as
/// code in `--help` (`` `TrainConfig::hash` ``).
fn plain_help(arg: clap::Arg) -> clap::Arg {
    let plain = |s: &clap::builder::StyledStr| s.to_string().replace("[`", "`").replace("`]", "`");
    let (help, long) = (arg.get_help().map(plain), arg.get_long_help().map(plain));
    let arg = match help {
        Some(h) => arg.help(h),
        None => arg,
    };
    match long {
        Some(h) => arg.long_help(h),
        None => arg,
    }
}

impl ConfigFlags {
    /// The `--model` given, if any.
    pub(crate) fn model(&self) -> Option<ModelPreset> {
        self.0.get_one::<ModelPreset>("model").copied()
    }

    /// Overrides the fields of `config` that the command line named.
    pub(crate) fn apply(&self, config: &mut TrainConfig) -> Result<()> {
        use clap::FromArgMatches;
        config.update_from_arg_matches(&self.0)?;
        Ok(())
    }
}

#[derive(Args)]
pub(crate) struct OrchestratorArgs {
    /// TCP port to listen on (burn's orchestrator binds it on every interface).
    #[arg(long)]
    pub(crate) port: u16,
}

#[derive(Args)]
pub(crate) struct EvalArgs {
    #[command(flatten)]
    pub(crate) data: DataSource,
    /// Run directory written by `train`.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// Split to evaluate: train, val or test.
    #[arg(long, default_value = "test")]
    pub(crate) split: SplitArg,
    /// Also evaluate the late-fusion baseline (MVMS-style) built on this run's per-view density
    /// maps; writes RUN/eval-<split>-late-fusion.json.
    #[arg(long)]
    pub(crate) late_fusion: bool,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    pub(crate) backend: BackendChoice,
}

#[derive(Args)]
pub(crate) struct DemoArgs {
    /// Output directory for the demo's dataset, runs and results.
    #[arg(long, default_value = "demo-output")]
    pub(crate) out: PathBuf,
    /// Synthetic size: small (the numbers in docs/reproduction.md) or tiny (a quick look).
    #[arg(long, default_value = "small")]
    pub(crate) size: Size,
    /// Optimiser steps per model (default: the size's config).
    #[arg(long)]
    pub(crate) steps: Option<usize>,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    pub(crate) backend: BackendChoice,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub(crate) enum SplitArg {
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
