//! The semi-supervised training loop, checkpoints and resume.
//!
//! Each step takes one multi-view frame from a pool built from the protocol:
//! - labeled training frames (the seeded `labeled_fraction` subset): supervised terms, plus the
//!   self-supervised ones when `ssl_on_train`;
//! - the other training frames, as [`UnlabeledFrame`]s (their labels are unreachable by type):
//!   self-supervised terms only, when `ssl_on_train`;
//! - validation frames, unlabeled, when `ssl_on_val` (transductive).
//!
//! The pool is visited in a fresh seeded permutation each epoch, and a step's rays are seeded by
//! `(seed, step)`, so a resumed run sees exactly the frames and rays an uninterrupted one would.

use std::path::{Path, PathBuf};

use burn::module::{AutodiffModule, Module};
use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
use burn::record::{FullPrecisionSettings, NamedMpkFileRecorder, Recorder};
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::Tensor;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sslcounter_data::{BoxSymmetry, Dataset, Frame, Labels, TrainingSet, UnlabeledFrame};
use sslcounter_geometry::VoxelGrid;
use sslcounter_model::{ModelPreset, SslCounterConfig};
use sslcounter_render::RenderAutodiff;

use crate::system::System;

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::parallel::{Peer, RunAccess};
use crate::run_dir::{read_json, write_json_atomic, RunDir};
use crate::schedule::WarmupCosine;
use crate::step::{frame_losses, StepKind};
use crate::terms::{LossTerm, PerTerm};

/// Which part of the protocol a pool entry belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoolKind {
    /// A labeled training frame.
    Labeled,
    /// An unlabeled training frame.
    Unlabeled,
    /// A validation frame used without labels.
    Validation,
}

/// One logged step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepLog {
    /// 1-based step number.
    pub step: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Total loss.
    pub loss: f64,
    /// Each weighted term.
    pub terms: Vec<(String, f64)>,
    /// The kind of frame the step used.
    pub kind: PoolKind,
    /// The per-view scales of the density consistency in its `ScaledComposite` form, in view
    /// order, from the first frame of the step that computed them on the first peer (not
    /// averaged over frames or peers); empty (and left out of the log) otherwise.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub density_scales: Vec<f64>,
}

/// One step's loss statistics on a peer, before and after the peers average them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct StepStats {
    /// Per term: its weighted value summed over the peer's frames (then divided by the frames
    /// per peer, so a frame without the term counts as 0).
    sums: PerTerm<f64>,
    /// Per term: the number of frames that computed it.
    frames: PerTerm<f64>,
    /// The number of frames that computed any term.
    frames_with_terms: f64,
}

impl StepStats {
    /// The flat form the peers all-reduce: sums, then frames, then `frames_with_terms`.
    fn to_values(self) -> Vec<f32> {
        let flat = self.sums.0.into_iter().chain(self.frames.0).chain([self.frames_with_terms]);
        flat.map(|v| v as f32).collect()
    }

    /// The inverse of [`StepStats::to_values`].
    fn from_values(values: &[f32]) -> Result<Self, TrainError> {
        let n = LossTerm::COUNT;
        if values.len() != 2 * n + 1 {
            return Err(TrainError::config(
                "step statistics",
                format!("expected {} values from the peers, got {}", 2 * n + 1, values.len()),
            ));
        }
        let part = |offset: usize| PerTerm(std::array::from_fn(|i| f64::from(values[offset + i])));
        Ok(Self { sums: part(0), frames: part(n), frames_with_terms: f64::from(values[2 * n]) })
    }

    /// `(name, mean weighted value)` of every term some frame computed, in [`LossTerm::ALL`]
    /// order: the step's entry in the metrics log.
    fn logged(&self) -> Vec<(String, f64)> {
        self.sums
            .iter()
            .filter(|(t, _)| self.frames[*t] > 0.0)
            .map(|(t, v)| (t.name().to_string(), *v))
            .collect()
    }
}

/// What a checkpoint records besides the model and optimiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointState {
    /// Steps completed.
    pub step: usize,
    /// Hash of the training config that produced it.
    pub config_hash: String,
    /// The model preset.
    pub model: ModelPreset,
}

/// A checkpoint's `timing.json`: the training time that led to it. A file of its own, not a
/// field of `state.json`, whose readers refuse unknown fields (so binaries from before it still
/// read and resume these checkpoints).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CheckpointTiming {
    /// Wall-clock seconds of the training loop up to this checkpoint, summed over the
    /// invocations that made it (the steps an interrupted invocation made after its last
    /// checkpoint are not counted: they are made again). Only written when every invocation's
    /// time is known: a run resumed from a checkpoint without this file writes none.
    pub train_seconds: f64,
}

/// The network config of a run: the named preset, fitted to the dataset.
///
/// Two things depend on the data: the volume network's grid height (the dataset's voxel grid),
/// and the initial outputs of both density heads, set to the mean scaled density of the
/// labeled training targets (people per map cell and per voxel, times `density_scale`). The
/// heads end in a softplus; starting them at the data's mean keeps them out of its flat tail,
/// where a from-scratch run would otherwise spend thousands of steps just raising a bias.
/// The result is saved in the run directory (`model.json`) and read back from there.
pub fn model_config(config: &TrainConfig, dataset: &Dataset) -> Result<SslCounterConfig, TrainError> {
    let mut model = SslCounterConfig::preset(config.model);
    let [nx, ny, nz] = dataset.density.volume_cells;
    model.volume.depth = nz;
    model.grid_dims = [nx, ny, nz];
    let set = dataset.training_set(config.labeled_fraction, config.seed)?;
    let (mut image_sum, mut image_cells, mut voxel_sum, mut voxels) = (0.0f64, 0usize, 0.0f64, 0usize);
    for l in &set.labeled {
        for v in &l.labels().views {
            image_sum += v.density.sum();
            image_cells += v.density.data.len();
        }
        voxel_sum += l.labels().volume_density.sum();
        voxels += l.labels().volume_density.data.len();
    }
    let mean = |sum: f64, n: usize| (config.density_scale * sum / n.max(1) as f64).max(1e-3);
    model.encoder.density.init_density = mean(image_sum, image_cells);
    model.fields.init_density = mean(voxel_sum, voxels);
    Ok(model)
}

/// Serialises seeding and initialisation: burn's CPU backends draw initial weights from one
/// process-wide generator, so two runs initialising at once (parallel tests, several runs in one
/// process) would otherwise interleave their draws and lose determinism.
static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A freshly initialised system (network and renderer sharpness) from a network config, its
/// weights drawn from the backend's generator seeded with `seed`.
pub fn init_system<B: burn::tensor::backend::Backend>(
    model: &SslCounterConfig,
    seed: u64,
    device: &B::Device,
) -> Result<System<B>, TrainError> {
    let _guard = INIT_LOCK.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    B::seed(device, seed);
    let system = System::new(model, device)?;
    // burn initialises parameters lazily, on first access; draw them all now, under the lock.
    materialise(&system);
    Ok(system)
}

/// Draws every lazily initialised parameter of `module` now. burn initialises a parameter on its
/// first access, so a module cloned before that gives each copy its own random draw; after this
/// call clones share the values.
pub fn materialise<B: burn::tensor::backend::Backend, M: burn::module::Module<B>>(module: &M) {
    module.visit(&mut Materialise);
}

/// Touches every parameter so that lazily initialised ones are drawn.
struct Materialise;

impl<B: burn::tensor::backend::Backend> burn::module::ModuleVisitor<B> for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<burn::tensor::Tensor<B, D>>) {
        let _ = param.val();
    }
}

/// Reads the network config a run was trained with (`RUN/model.json`).
pub fn read_model_config(run_root: &Path) -> Result<SslCounterConfig, TrainError> {
    let path = run_root.join("model.json");
    let text = std::fs::read_to_string(&path).map_err(|e| TrainError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| TrainError::invalid(&path, "json", e.to_string()))
}

/// The voxel grid of a frame: the dataset's density-volume cells over the frame's scene box.
pub fn frame_grid(dataset: &Dataset, frame: &Frame) -> Result<VoxelGrid, TrainError> {
    Ok(VoxelGrid::new(frame.scene_box, dataset.density.volume_cells)?)
}

enum Entry<'a> {
    Labeled(&'a Frame, &'a Labels),
    Unlabeled(&'a UnlabeledFrame),
    Validation(&'a UnlabeledFrame),
}

fn build_pool<'a>(set: &'a TrainingSet, config: &TrainConfig) -> Vec<Entry<'a>> {
    let mut pool: Vec<Entry<'a>> =
        set.labeled.iter().map(|l| Entry::Labeled(l.frame(), l.labels())).collect();
    if config.any_ssl() && config.ssl_on_train {
        pool.extend(set.unlabeled.iter().map(Entry::Unlabeled));
    }
    if config.any_ssl() && config.ssl_on_val {
        pool.extend(set.val_unlabeled.iter().map(Entry::Validation));
    }
    pool
}

/// Which pool entry, and which ray seed, every sample of a run uses.
///
/// The pool holds the `labeled` entries first, then `extra` unlabeled (training and validation)
/// entries. By default sample `j` takes entry `pool_index(pool, seed, j)` and rays seeded by `j`.
/// With `equal_supervised_updates` the labeled samples are exactly those of the supervised-only
/// run of the same seed and fraction (its `k`-th labeled sample: entry `pool_index(labeled,
/// seed, k)`, rays seeded by `k`), and the extra entries are spread evenly between them, in
/// their own seeded order, `spread / labeled` of them per labeled sample (`spread` is `extra`,
/// or fewer under `max_unlabeled_per_labeled`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Schedule {
    labeled: usize,
    extra: usize,
    /// Extra samples per `labeled` labeled ones in equal mode: `extra`, capped at
    /// `floor(max_unlabeled_per_labeled * labeled)`.
    spread: usize,
    equal: bool,
    seed: u64,
}

/// How many optimiser steps a run makes, and how many of its frame samples are labeled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepPlan {
    /// Optimiser steps of the run (its learning-rate schedule spans them).
    pub total_steps: usize,
    /// Frame samples over the run (`total_steps * batch_size`).
    pub samples: usize,
    /// Of those, samples of labeled frames (supervised updates).
    pub supervised_samples: usize,
}

impl Schedule {
    fn pool_len(&self) -> usize {
        self.labeled + self.extra
    }

    /// Samples per `labeled` labeled ones in equal mode: `labeled + spread`.
    fn cycle_len(&self) -> usize {
        self.labeled + self.spread
    }

    /// Labeled samples among the first `j` (equal mode): `floor(j * labeled / cycle)`.
    fn labeled_before(&self, j: usize) -> usize {
        ((j as u128 * self.labeled as u128) / self.cycle_len() as u128) as usize
    }

    /// `(pool entry, ray sample index)` of sample `j`. Ray sample indices of extra entries start
    /// at `2^40`, apart from every labeled one.
    fn sample(&self, j: usize) -> (usize, u64) {
        if !self.equal || self.spread == 0 {
            return (pool_index(self.pool_len(), self.seed, j), j as u64);
        }
        let k = self.labeled_before(j);
        if self.labeled_before(j + 1) > k {
            (pool_index(self.labeled, self.seed, k), k as u64)
        } else {
            let m = j - k;
            (self.labeled + pool_index(self.extra, self.seed ^ 0x5eed_e47a, m), (1u64 << 40) + m as u64)
        }
    }

    /// The run's plan for `config` (`steps` supervised-only steps in equal mode).
    fn plan(&self, config: &TrainConfig) -> StepPlan {
        let global = config.batch_size;
        let base = config.steps * global;
        let samples = if self.equal && self.spread > 0 {
            // The first sample after the `base`-th labeled one is where the run may stop.
            let mut n = (base as u128 * self.cycle_len() as u128).div_ceil(self.labeled as u128) as usize;
            while self.labeled_before(n) < base {
                n += 1;
            }
            n
        } else {
            base
        };
        let total_steps = samples.div_ceil(global);
        let samples = total_steps * global;
        let supervised_samples = if self.equal && self.spread > 0 {
            self.labeled_before(samples)
        } else {
            (0..samples).filter(|&j| self.sample(j).0 < self.labeled).count()
        };
        StepPlan { total_steps, samples, supervised_samples }
    }
}

/// The step plan of training `config` on `dataset` (what [`train`] will do).
pub fn step_plan(config: &TrainConfig, dataset: &Dataset) -> Result<StepPlan, TrainError> {
    config.validate()?;
    let set = dataset.training_set(config.labeled_fraction, config.seed)?;
    let pool = build_pool(&set, config);
    Ok(schedule_of(&pool, config).plan(config))
}

fn schedule_of(pool: &[Entry<'_>], config: &TrainConfig) -> Schedule {
    let labeled = pool.iter().filter(|e| matches!(e, Entry::Labeled(..))).count();
    let extra = pool.len() - labeled;
    let spread = match config.max_unlabeled_per_labeled {
        // `validate` keeps the ratio finite and >= 0; the product saturates in the cast.
        Some(ratio) => extra.min((ratio * labeled as f64).floor() as usize),
        None => extra,
    };
    Schedule {
        labeled,
        extra,
        spread,
        equal: config.equal_supervised_updates && labeled > 0,
        seed: config.seed,
    }
}

/// The pool index used at (0-based) `step`: a seeded permutation per epoch.
fn pool_index(pool_len: usize, seed: u64, step: usize) -> usize {
    let epoch = step / pool_len;
    let mut order: Vec<usize> = (0..pool_len).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe90c_u64.wrapping_mul(epoch as u64 + 1));
    order.shuffle(&mut rng);
    order[step % pool_len]
}

fn recorder() -> NamedMpkFileRecorder<FullPrecisionSettings> {
    NamedMpkFileRecorder::<FullPrecisionSettings>::new()
}

/// The latest complete checkpoint directory of a run, if any.
pub fn latest_checkpoint(run: &RunDir) -> Result<Option<(usize, PathBuf)>, TrainError> {
    latest_checkpoint_in(&run.checkpoints())
}

/// The latest complete `step-*` directory in a run's `checkpoints` directory, if any.
pub fn latest_checkpoint_in(dir: &Path) -> Result<Option<(usize, PathBuf)>, TrainError> {
    let dir = dir.to_path_buf();
    if !dir.exists() {
        return Ok(None);
    }
    let mut best: Option<(usize, PathBuf)> = None;
    for entry in std::fs::read_dir(&dir).map_err(|e| TrainError::io(&dir, e))? {
        let entry = entry.map_err(|e| TrainError::io(&dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(step) = name.strip_prefix("step-").and_then(|s| s.parse::<usize>().ok()) {
            if best.as_ref().is_none_or(|(b, _)| step > *b) {
                best = Some((step, entry.path()));
            }
        }
    }
    Ok(best)
}

/// The training seconds a checkpoint directory's `timing.json` records ([`CheckpointTiming`]);
/// `None` when it has none (written by an earlier version, or resumed from such a checkpoint).
pub fn checkpoint_train_seconds(checkpoint: &Path) -> Result<Option<f64>, TrainError> {
    let timing = checkpoint.join("timing.json");
    if !timing.exists() {
        return Ok(None);
    }
    Ok(Some(read_json::<CheckpointTiming>(&timing)?.train_seconds))
}

/// Loads a system from a checkpoint directory, checking that it was written for `config`
/// (`model` is the run's network config, [`read_model_config`]).
pub fn load_model<B: burn::tensor::backend::Backend>(
    checkpoint: &Path,
    config: &TrainConfig,
    model: &SslCounterConfig,
    device: &B::Device,
) -> Result<System<B>, TrainError> {
    let state: CheckpointState = read_json(&checkpoint.join("state.json"))?;
    if state.model != config.model || !config.is_named_by(&state.config_hash) {
        return Err(TrainError::Checkpoint {
            path: checkpoint.join("state.json"),
            detail: format!(
                "config_hash / model: written by another run (model '{}', config {}), not by this one \
                 (model '{}', config {})",
                state.model,
                state.config_hash,
                config.model,
                config.hash()
            ),
        });
    }
    let system = init_system::<B>(model, config.seed, device)?;
    system
        .load_file(checkpoint.join("model"), &recorder(), device)
        .map_err(|e| TrainError::Checkpoint { path: checkpoint.join("model.mpk"), detail: e.to_string() })
}

/// How a call to [`train`] runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TrainOptions {
    /// Continue from the run's last complete checkpoint (a fresh start when there is none).
    pub resume: bool,
    /// Stop after this many completed steps (an interruption at a step boundary, e.g. a time
    /// budget); `None` runs to `config.steps`.
    pub stop_after: Option<usize>,
}

/// Trains SSLCounter on `dataset` into `run`. `on_step` sees every step (progress bars).
/// Returns the trained system. (Several devices or processes: [`crate::train_parallel`].)
pub fn train<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    run: &RunDir,
    options: &TrainOptions,
    device: &B::Device,
    on_step: &mut dyn FnMut(&StepLog),
) -> Result<System<B>, TrainError> {
    run_peer(config, dataset, RunAccess::Writer(run), options, device, &Peer::alone(), on_step)
}

/// What a step does with pool entry `entry` (ray seed `seed`).
fn entry_step<'a>(
    entry: &Entry<'a>,
    config: &TrainConfig,
    seed: u64,
) -> (&'a Frame, Option<&'a Labels>, StepKind, PoolKind) {
    match entry {
        Entry::Labeled(f, l) => (
            *f,
            Some(*l),
            StepKind { supervised: true, ssl: config.any_ssl() && config.ssl_on_train, seed },
            PoolKind::Labeled,
        ),
        Entry::Unlabeled(u) => {
            (u.frame(), None, StepKind { supervised: false, ssl: true, seed }, PoolKind::Unlabeled)
        }
        Entry::Validation(u) => {
            (u.frame(), None, StepKind { supervised: false, ssl: true, seed }, PoolKind::Validation)
        }
    }
}

/// The optimiser of a run: AdamW over the whole system.
type Optim<B> = burn::optim::adaptor::OptimizerAdaptor<burn::optim::AdamW, System<B>, B>;

/// One peer's training loop: the whole of it for a single device; with others, this peer's
/// slice of every step's batch and one all-reduce per step (see [`crate::parallel`]).
///
/// Step `s` of a run with `batch_size = G` uses the samples `s * G .. s * G + G` of the seeded
/// schedule (sample `j`: pool entry `pool_index(j)`, rays seeded by `j`); peer `r` of `P` takes
/// the `G / P` samples from `s * G + r * G / P`. With `G = 1` this is the single-frame schedule.
///
/// In four parts: open the run (config, pool, network), resume its state (weights, optimiser,
/// first step), agree with the other peers, then per step [`peer_batch`], the optimiser's step,
/// the log and the checkpoint.
pub(crate) fn run_peer<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    run: RunAccess<'_>,
    options: &TrainOptions,
    device: &B::Device,
    peer: &Peer,
    on_step: &mut dyn FnMut(&StepLog),
) -> Result<System<B>, TrainError> {
    config.validate()?;
    let per_peer = frames_per_peer(config, peer)?;
    let set = dataset.training_set(config.labeled_fraction, config.seed)?;
    let pool = build_pool(&set, config);
    // The depth term's form follows the dataset's declared prior kind (or the config's override).
    let step_config = config.resolved_for(dataset.depth_prior)?;
    if pool.is_empty() {
        return Err(TrainError::config("labeled_fraction", "no training frame is available"));
    }
    let checkpoints = run.root().join("checkpoints");
    let network = open_network(config, dataset, run, &checkpoints, options)?;
    let Resumed { mut model, mut optim, start, seconds: seconds_before } =
        resume_state::<B>(config, &network, run, &checkpoints, options, device)?;
    let samples = schedule_of(&pool, config);
    let plan = samples.plan(config);
    if let RunAccess::Writer(run) = run {
        if start == 0 {
            crate::run_dir::write_json_atomic(&run.path("schedule.json"), &plan)?;
        }
    }
    let total_steps = plan.total_steps;
    let schedule = WarmupCosine::of(config, total_steps);
    let end = options.stop_after.map_or(total_steps, |s| s.min(total_steps));
    if let Some(sync) = &peer.sync {
        agree_on_start(sync, config, &model, peer, start, end, device)?;
    }
    let started = std::time::Instant::now();
    let writer = match run {
        RunAccess::Writer(run) if peer.rank == 0 => Some(run),
        _ => None,
    };
    let batch =
        Batch { config, step_config: &step_config, dataset, pool: &pool, samples: &samples, peer, per_peer };
    for step in start..end {
        let lr = schedule.at(step);
        let Some((grads, stats, density_scales)) = peer_batch(&batch, &model, step, device)? else {
            // No frame of the batch computed any term: nothing to learn from.
            continue;
        };
        let values = stats.logged();
        let loss_value = checked_loss(&model, &grads, &values, &checkpoints, step)?;
        model = optim.step(lr, model, grads);
        let first = samples.sample(step * config.batch_size).0;
        let pool_kind = entry_step(&pool[first], config, 0).3;
        let log =
            StepLog { step: step + 1, lr, loss: loss_value, terms: values, kind: pool_kind, density_scales };
        if let Some(run) = writer {
            if (step + 1) % config.log_every == 0 || step + 1 == total_steps {
                run.append_metrics(&log)?;
            }
        }
        if peer.local == 0 {
            on_step(&log);
        }
        if let Some(run) = writer {
            if (step + 1) % config.checkpoint_every == 0 || step + 1 == total_steps {
                let seconds = seconds_before.map(|s| s + started.elapsed().as_secs_f64());
                save_checkpoint(run, config, step + 1, seconds, &model, &optim)?;
            }
        }
    }
    if let Some(sync) = &peer.sync {
        sync.leave::<B::InnerBackend>()?;
    }
    Ok(model)
}

/// The step's total loss (the sum of its logged terms), or the error naming what is not finite:
/// the loss, else the first parameter whose gradient is not (no update is made then).
fn checked_loss<B: RenderAutodiff>(
    model: &System<B>,
    grads: &GradientsParams,
    values: &[(String, f64)],
    checkpoints: &Path,
    step: usize,
) -> Result<f64, TrainError> {
    let loss: f64 = values.iter().map(|(_, v)| v).sum();
    if !loss.is_finite() {
        return Err(non_finite(checkpoints, step + 1, "loss".into(), values));
    }
    if let Some(param) = crate::finite::non_finite_gradient(model, grads) {
        return Err(non_finite(checkpoints, step + 1, format!("gradient of {param}"), values));
    }
    Ok(loss)
}

/// Frames each peer computes per step: `batch_size` over the peers, which must divide it.
fn frames_per_peer(config: &TrainConfig, peer: &Peer) -> Result<usize, TrainError> {
    let global = config.batch_size;
    if !global.is_multiple_of(peer.peers) {
        return Err(TrainError::config(
            "batch_size",
            format!("{global} frames per step cannot be split evenly over {} peers", peer.peers),
        ));
    }
    Ok(global / peer.peers)
}

/// The run's network config: read from `model.json` when resuming a run that has one, else
/// fitted to the dataset ([`model_config`]) and written there by the writing peer. Refuses a
/// run that holds checkpoints unless `options.resume`.
fn open_network(
    config: &TrainConfig,
    dataset: &Dataset,
    run: RunAccess<'_>,
    checkpoints: &Path,
    options: &TrainOptions,
) -> Result<SslCounterConfig, TrainError> {
    if !options.resume {
        if let Some((step, _)) = latest_checkpoint_in(checkpoints)? {
            return Err(TrainError::invalid(
                checkpoints,
                "checkpoints",
                format!(
                    "the run already holds a checkpoint at step {step}; pass --resume to continue it, \
                     or choose a new output directory"
                ),
            ));
        }
    }
    let model_path = run.root().join("model.json");
    if options.resume && model_path.exists() {
        return read_model_config(run.root());
    }
    let network = model_config(config, dataset)?;
    if let RunAccess::Writer(_) = run {
        let text = serde_json::to_string_pretty(&network)
            .map_err(|e| TrainError::invalid(&model_path, "json", e.to_string()))?;
        crate::run_dir::write_atomic(&model_path, text.as_bytes())?;
    }
    Ok(network)
}

/// Where a run's training loop starts: [`resume_state`]'s result.
struct Resumed<B: RenderAutodiff> {
    model: System<B>,
    optim: Optim<B>,
    /// The first step to run.
    start: usize,
    /// The training seconds the checkpoint records (0 for a fresh start; `None` when it records
    /// none).
    seconds: Option<f64>,
}

/// The initial system and optimiser (seeded by `config.seed`), replaced by the last checkpoint's
/// when resuming one, with the first step to run and the training time so far. A resumed run's
/// log loses the steps after that checkpoint (they are run again).
fn resume_state<B: RenderAutodiff>(
    config: &TrainConfig,
    network: &SslCounterConfig,
    run: RunAccess<'_>,
    checkpoints: &Path,
    options: &TrainOptions,
    device: &B::Device,
) -> Result<Resumed<B>, TrainError> {
    let mut model: System<B> = init_system::<B>(network, config.seed, device)?;
    let mut optim = AdamWConfig::new()
        .with_weight_decay(config.weight_decay as f32)
        .with_grad_clipping(
            (config.grad_clip > 0.0)
                .then_some(burn::grad_clipping::GradientClippingConfig::Norm(config.grad_clip as f32)),
        )
        .init::<B, System<B>>();
    let (mut start, mut seconds) = (0, Some(0.0));
    if options.resume {
        if let Some((step, dir)) = latest_checkpoint_in(checkpoints)? {
            model = load_model::<B>(&dir, config, network, device)?;
            seconds = checkpoint_train_seconds(&dir)?;
            let record = recorder()
                .load(dir.join("optim"), device)
                .map_err(|e| TrainError::Checkpoint { path: dir.join("optim.mpk"), detail: e.to_string() })?;
            optim = optim.load_record(record);
            start = step;
        }
        if let RunAccess::Writer(run) = run {
            // Steps logged after the last checkpoint (or before the first) are run again.
            run.truncate_metrics(start)?;
        }
    }
    Ok(Resumed { model, optim, start, seconds })
}

/// Joins the other peers and checks that all start alike: peer count, batch, first and last
/// step, initial weights and config hash (see [`crate::parallel`]).
fn agree_on_start<B: RenderAutodiff>(
    sync: &crate::parallel::Collective,
    config: &TrainConfig,
    model: &System<B>,
    peer: &Peer,
    start: usize,
    end: usize,
    device: &B::Device,
) -> Result<(), TrainError> {
    sync.join::<B::InnerBackend>(device)?;
    let (sum, squares) = crate::parallel::weight_checksum(&model.clone().valid());
    let hash = u64::from_str_radix(&config.hash(), 16).unwrap_or(0);
    let mut facts = vec![
        ("peer count", peer.peers as f64),
        ("batch_size", config.batch_size as f64),
        ("first step (checkpoint resumed)", start as f64),
        ("last step", end as f64),
        ("initial weights (sum)", sum),
        ("initial weights (sum of squares)", squares),
    ];
    facts.extend((0..4).map(|i| ("config hash", ((hash >> (16 * i)) & 0xffff) as f64)));
    sync.agree::<B::InnerBackend>(&facts, device)
}

/// What every step of a peer reads: the configs, the data, the pool and its schedule.
struct Batch<'a> {
    config: &'a TrainConfig,
    /// The config with the depth term resolved for the dataset.
    step_config: &'a TrainConfig,
    dataset: &'a Dataset,
    pool: &'a [Entry<'a>],
    samples: &'a Schedule,
    peer: &'a Peer,
    per_peer: usize,
}

/// This peer's frames of `step`: their losses, the gradients of their mean, and the step's
/// statistics, all-reduced with the other peers when there are any; with the density scales of
/// the first frame that logged them. `None` when no frame of the whole batch computed a term.
#[allow(clippy::type_complexity)]
fn peer_batch<B: RenderAutodiff>(
    batch: &Batch<'_>,
    model: &System<B>,
    step: usize,
    device: &B::Device,
) -> Result<Option<(GradientsParams, StepStats, Vec<f64>)>, TrainError> {
    let (config, peer, per_peer) = (batch.config, batch.peer, batch.per_peer);
    let mut stats = StepStats::default();
    let mut totals: Vec<Tensor<B, 1>> = Vec::new();
    let mut density_scales = Vec::new();
    for slot in peer.rank * per_peer..(peer.rank + 1) * per_peer {
        let (index, ray_sample) = batch.samples.sample(step * config.batch_size + slot);
        let step_seed = config.seed.wrapping_mul(0x9e37_79b9).wrapping_add(ray_sample);
        let (frame, labels, kind, _) = entry_step(&batch.pool[index], config, step_seed);
        let grid = frame_grid(batch.dataset, frame)?;
        let symmetry = sample_symmetry(config, step_seed);
        let mirrored;
        let (frame, labels) = if symmetry == BoxSymmetry::Identity {
            (frame, labels)
        } else {
            mirrored = symmetry.apply(frame, labels, &batch.dataset.density)?;
            (&mirrored.0, mirrored.1.as_ref())
        };
        let losses = frame_losses(model, batch.step_config, frame, labels, &grid, kind, device)?;
        for (term, t) in &losses.terms {
            stats.sums[*term] += f64::from(t.clone().into_scalar().to_f32_lossy());
            stats.frames[*term] += 1.0;
        }
        if density_scales.is_empty() {
            density_scales = losses
                .density_scales
                .iter()
                .map(|s| f64::from(s.clone().into_scalar().to_f32_lossy()))
                .collect();
        }
        totals.extend(losses.total());
    }
    stats.frames_with_terms = totals.len() as f64;
    let grads = match totals.into_iter().reduce(|a, b| a + b) {
        Some(total) => {
            // The batch loss is the mean over the peer's frames (a frame without terms adds 0).
            let total = if per_peer > 1 { total / per_peer as f64 } else { total };
            GradientsParams::from_grads(total.backward(), model)
        }
        None => GradientsParams::new(),
    };
    // Each term's mean over the peer's frames (a frame without it adds 0).
    stats.sums.0.iter_mut().for_each(|s| *s /= per_peer as f64);
    let (grads, stats) = match &peer.sync {
        None => (grads, stats),
        Some(sync) => {
            let (grads, mean) = sync.reduce_step(model, grads, &stats.to_values(), step + 1, device)?;
            (grads, StepStats::from_values(&mean)?)
        }
    };
    Ok((stats.frames_with_terms > 0.0).then_some((grads, stats, density_scales)))
}

/// The symmetry of its scene box that the sample with seed `step_seed` trains in: drawn
/// uniformly from the seed when `config.mirror`, else the identity. A function of the seed
/// alone, so the two runs of a pair (same seed, same supervised samples) mirror alike.
fn sample_symmetry(config: &TrainConfig, step_seed: u64) -> BoxSymmetry {
    if !config.mirror {
        return BoxSymmetry::Identity;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(step_seed ^ 0x6d69_7272_6f72);
    BoxSymmetry::ALL[rng.random_range(0..BoxSymmetry::ALL.len())]
}

/// The error for a non-finite loss or gradient at `step`, naming every loss term and the
/// checkpoint that is kept in `checkpoints` (nothing of the failed step is applied or written).
fn non_finite(checkpoints: &Path, step: usize, what: String, values: &[(String, f64)]) -> TrainError {
    let terms = values.iter().map(|(n, v)| format!("{n} = {v}")).collect::<Vec<_>>().join(", ");
    let kept = match latest_checkpoint_in(checkpoints) {
        Ok(Some((_, dir))) => format!("the last good checkpoint {} is kept", dir.display()),
        Ok(None) => "no checkpoint had been written yet".into(),
        Err(e) => format!("checkpoints unreadable: {e}"),
    };
    TrainError::NonFinite { step, what, terms, kept }
}

trait ToF32Lossy {
    fn to_f32_lossy(self) -> f32;
}

impl<E: burn::tensor::ElementConversion> ToF32Lossy for E {
    fn to_f32_lossy(self) -> f32 {
        self.elem::<f32>()
    }
}

/// Writes `checkpoints/step-NNNNNN/` through a temporary directory renamed when complete, and
/// keeps the two newest checkpoints.
fn save_checkpoint<B: AutodiffBackend, O: Optimizer<System<B>, B>>(
    run: &RunDir,
    config: &TrainConfig,
    step: usize,
    train_seconds: Option<f64>,
    model: &System<B>,
    optim: &O,
) -> Result<(), TrainError> {
    let root = run.checkpoints();
    std::fs::create_dir_all(&root).map_err(|e| TrainError::io(&root, e))?;
    remove_leftovers(&root)?;
    let name = format!("step-{step:06}");
    let tmp = root.join(format!(".tmp-{name}"));
    std::fs::create_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    let ck =
        |e: burn::record::RecorderError| TrainError::Checkpoint { path: tmp.clone(), detail: e.to_string() };
    model.clone().valid().save_file(tmp.join("model"), &recorder()).map_err(ck)?;
    recorder().record(optim.to_record(), tmp.join("optim")).map_err(ck)?;
    write_json_atomic(
        &tmp.join("state.json"),
        &CheckpointState { step, config_hash: config.hash(), model: config.model },
    )?;
    if let Some(train_seconds) = train_seconds {
        write_json_atomic(&tmp.join("timing.json"), &CheckpointTiming { train_seconds })?;
    }
    let dest = root.join(&name);
    if dest.exists() {
        // Moved aside first: a crash while deleting never leaves a partial `step-*`.
        let old = root.join(format!(".del-{name}"));
        std::fs::rename(&dest, &old).map_err(|e| TrainError::io(&dest, e))?;
    }
    std::fs::rename(&tmp, &dest).map_err(|e| TrainError::io(&dest, e))?;
    // Keep the two newest.
    let mut steps: Vec<(usize, PathBuf)> = std::fs::read_dir(&root)
        .map_err(|e| TrainError::io(&root, e))?
        .filter_map(Result::ok)
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.strip_prefix("step-").and_then(|s| s.parse().ok()).map(|s| (s, e.path()))
        })
        .collect();
    steps.sort();
    for (s, old) in steps.iter().rev().skip(2) {
        let aside = root.join(format!(".del-step-{s:06}"));
        std::fs::rename(old, &aside).map_err(|e| TrainError::io(old, e))?;
    }
    remove_leftovers(&root)
}

/// Deletes what earlier saves (or a killed process) left under temporary names in `root`.
fn remove_leftovers(root: &Path) -> Result<(), TrainError> {
    for entry in std::fs::read_dir(root).map_err(|e| TrainError::io(root, e))?.filter_map(Result::ok) {
        let n = entry.file_name().to_string_lossy().into_owned();
        if n.starts_with(".del-") || n.starts_with(".tmp-") {
            std::fs::remove_dir_all(entry.path()).map_err(|e| TrainError::io(&entry.path(), e))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_statistics_survive_the_peers_flat_form_and_log_computed_terms_only() {
        let mut stats = StepStats::default();
        stats.sums[LossTerm::ImageDensity] = 1.5;
        stats.sums[LossTerm::SceneCount] = 0.25;
        stats.frames[LossTerm::ImageDensity] = 2.0;
        stats.frames[LossTerm::SceneCount] = 1.0;
        stats.frames_with_terms = 2.0;
        let flat = stats.to_values();
        assert_eq!(flat.len(), 2 * LossTerm::COUNT + 1);
        assert_eq!(StepStats::from_values(&flat).unwrap(), stats);
        assert!(StepStats::from_values(&flat[1..]).is_err());
        let logged = stats.logged();
        assert_eq!(logged, [("image_density".to_string(), 1.5), ("scene_count".to_string(), 0.25)]);
    }

    #[test]
    fn mirroring_draws_each_box_symmetry_from_the_sample_seed_alone() {
        let on = TrainConfig { mirror: true, ..TrainConfig::tiny() };
        let draws: Vec<BoxSymmetry> = (0..400u64).map(|s| sample_symmetry(&on, s)).collect();
        for symmetry in BoxSymmetry::ALL {
            let n = draws.iter().filter(|d| **d == symmetry).count();
            assert!((70..=130).contains(&n), "{symmetry:?} drawn {n} times of 400");
        }
        let again: Vec<BoxSymmetry> = (0..400u64).map(|s| sample_symmetry(&on, s)).collect();
        assert_eq!(draws, again);
        let off = TrainConfig::tiny();
        assert!((0..50u64).all(|s| sample_symmetry(&off, s) == BoxSymmetry::Identity));
        // Off is left out of the saved config, so configs from before the option keep their hash.
        assert!(!serde_json::to_string(&off).unwrap().contains("mirror"));
        assert_ne!(on.hash(), off.hash());
    }

    #[test]
    fn equal_supervised_updates_repeat_the_supervised_only_schedule() {
        let (labeled, extra, seed) = (7, 10, 3);
        let supervised_only = Schedule { labeled, extra: 0, spread: 0, equal: false, seed };
        let ssl = Schedule { labeled, extra, spread: extra, equal: true, seed };
        let config = TrainConfig { steps: 50, ..TrainConfig::tiny() };
        let plan = ssl.plan(&config);
        assert_eq!(plan.supervised_samples, 50);
        assert_eq!(plan.total_steps, plan.samples);
        // 50 labeled samples with 10 extra per 7 labeled: ceil(50 * 17 / 7) = 122.
        assert_eq!(plan.total_steps, 122);
        let run: Vec<(usize, u64)> = (0..plan.samples).map(|j| ssl.sample(j)).collect();
        // Its labeled samples are the supervised-only run's, in order, with the same rays.
        let own: Vec<(usize, u64)> = run.iter().copied().filter(|(e, _)| *e < labeled).collect();
        let reference: Vec<(usize, u64)> = (0..50).map(|j| supervised_only.sample(j)).collect();
        assert_eq!(own, reference);
        // The extra entries come between them, evenly (at most two in a row for 10 per 7), each
        // visited, with ray seeds apart from every labeled one.
        let mut run_of_extra = 0;
        for (e, _) in &run {
            run_of_extra = if *e >= labeled { run_of_extra + 1 } else { 0 };
            assert!(run_of_extra <= 2);
        }
        let extras: std::collections::BTreeSet<usize> =
            run.iter().filter(|(e, _)| *e >= labeled).map(|(e, _)| *e).collect();
        assert_eq!(extras.len(), extra);
        assert!(run.iter().filter(|(e, _)| *e >= labeled).all(|(_, r)| *r >= 1 << 40));
        // Off, or without extra entries, the schedule is the plain one.
        let plain = Schedule { labeled, extra, spread: extra, equal: false, seed };
        assert_eq!(plain.plan(&config).total_steps, 50);
        assert_eq!(plain.sample(5), (pool_index(labeled + extra, seed, 5), 5));
        let no_extra = Schedule { labeled, extra: 0, spread: 0, equal: true, seed };
        assert_eq!(no_extra.plan(&config).total_steps, 50);
    }

    #[test]
    fn a_cap_on_unlabeled_samples_shortens_the_run_and_keeps_the_supervised_schedule() {
        // 10 % labels: 4 labeled, 36 unlabeled entries; at most one unlabeled per labeled.
        let (labeled, extra, seed) = (4, 36, 5);
        let config = TrainConfig {
            steps: 50,
            equal_supervised_updates: true,
            max_unlabeled_per_labeled: Some(1.0),
            ..TrainConfig::tiny()
        };
        config.validate().unwrap();
        let capped = Schedule { labeled, extra, spread: labeled, equal: true, seed };
        let plan = capped.plan(&config);
        assert_eq!((plan.supervised_samples, plan.total_steps), (50, 100));
        let uncapped = Schedule { spread: extra, ..capped };
        assert_eq!(uncapped.plan(&config).total_steps, 500);
        let run: Vec<(usize, u64)> = (0..plan.samples).map(|j| capped.sample(j)).collect();
        let supervised_only = Schedule { labeled, extra: 0, spread: 0, equal: false, seed };
        let own: Vec<(usize, u64)> = run.iter().copied().filter(|(e, _)| *e < labeled).collect();
        assert_eq!(own, (0..50).map(|j| supervised_only.sample(j)).collect::<Vec<_>>());
        // The unlabeled samples alternate with the labeled ones and run through all 36 entries
        // in their own order, as the uncapped run's do.
        assert!(run.chunks(2).all(|pair| (pair[0].0 < labeled) != (pair[1].0 < labeled)));
        let extras: Vec<(usize, u64)> = run.iter().copied().filter(|(e, _)| *e >= labeled).collect();
        let uncapped_extras: Vec<(usize, u64)> =
            (0..500).map(|j| uncapped.sample(j)).filter(|(e, _)| *e >= labeled).take(50).collect();
        assert_eq!(extras, uncapped_extras);
        assert_eq!(extras.iter().map(|(e, _)| *e).collect::<std::collections::BTreeSet<_>>().len(), extra);
        // Without equal updates the cap is refused, as is a negative one.
        let refused = TrainConfig { equal_supervised_updates: false, ..config.clone() };
        assert!(refused.validate().unwrap_err().to_string().contains("max_unlabeled_per_labeled"));
        let negative = TrainConfig { max_unlabeled_per_labeled: Some(-1.0), ..config };
        assert!(negative.validate().is_err());
    }
}
