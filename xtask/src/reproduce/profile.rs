//! Reproduction profiles (data size, model, steps, seeds, backend) and the variants of the
//! base config that the tables' rows train.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use sslcounter_train::{ModelPreset, TrainConfig};

/// A reproduction profile: data size, model, steps, seeds and backend.
#[derive(Debug, Clone)]
pub struct Profile {
    /// `smoke`, `cpu` or `gpu`.
    pub name: &'static str,
    /// Synthetic dataset size.
    pub size: &'static str,
    /// The base training config of every cell.
    pub base: TrainConfig,
    /// Seeds of every cell.
    pub seeds: Vec<u64>,
    /// Build the binary in release mode.
    pub release: bool,
    /// `--backend` of every command.
    pub backend: &'static str,
    /// Cargo features of the binary.
    pub features: &'static [&'static str],
    /// Rays-per-pixel stride of the rendering figure.
    pub render_stride: u32,
}

impl Profile {
    /// The named profile.
    pub fn named(name: &str) -> Result<Self> {
        Ok(match name {
            // Structure, not claims: tiny data, a few steps, one seed.
            "smoke" => Profile {
                name: "smoke",
                size: "tiny",
                base: TrainConfig { steps: 3, checkpoint_every: 3, ..TrainConfig::tiny() },
                seeds: vec![0],
                release: false,
                backend: "ndarray",
                features: &[],
                render_stride: 2,
            },
            // Small presets and model, five seeds (paired comparisons need them; see the claims).
            // 3000 steps: the supervised model's validation MAE on the `pets` twin flattens
            // between 2500 and 3000 steps of this schedule (docs/experiments.md section 9).
            // flex: 1.6 x ndarray's training speed here (section 10).
            "cpu" => Profile {
                name: "cpu",
                size: "small",
                base: TrainConfig {
                    steps: 3000,
                    warmup_steps: 12,
                    checkpoint_every: 500,
                    ..TrainConfig::small()
                },
                seeds: vec![0, 1, 2, 3, 4],
                release: true,
                backend: "flex",
                features: &["flex"],
                render_stride: 1,
            },
            // Full presets, the paper-sized model, on wgpu.
            "gpu" => Profile {
                name: "gpu",
                size: "full",
                base: TrainConfig {
                    steps: 3000,
                    warmup_steps: 200,
                    checkpoint_every: 250,
                    ..TrainConfig::preset(ModelPreset::Paper)
                },
                seeds: vec![0, 1, 2],
                release: true,
                backend: "wgpu",
                features: &["wgpu"],
                render_stride: 1,
            },
            other => bail!("unknown profile '{other}' (smoke, cpu, gpu)"),
        })
    }
}

/// At most this many unlabeled steps per supervised one in a self-supervised cell below 100 %
/// labels (`max_unlabeled_per_labeled`). Without a cap a run at 10 % labels would make about ten
/// times the supervised-only run's steps (30000 at the `cpu` profile's 3000, about four hours
/// per cell on a 2-core machine); with one unlabeled step per supervised one it makes twice as
/// many, and each unlabeled `small` training frame is still visited about 11 (`citystreet`,
/// 270 of 300 frames) to 21 times (`cvcs`, 144 of 160). At 70 % labels the pool's own share (0.43) is below the cap, so nothing changes there.
pub(crate) const UNLABELED_PER_LABELED: f64 = 1.0;

/// What a cell changes in the base config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct Variant {
    /// Labeled fraction of the training frames.
    pub fraction: f64,
    /// Self-supervised terms on the training frames.
    pub ssl_train: bool,
    /// Self-supervised terms on the validation frames (transductive).
    pub ssl_val: bool,
    /// The depth regulariser.
    pub depth: bool,
    /// The density-consistency regulariser.
    pub density: bool,
    /// The colour regulariser.
    pub colour: bool,
}

impl Variant {
    /// Supervised only, at a labeled fraction.
    pub(crate) const fn no_ssl(fraction: f64) -> Self {
        Variant { fraction, ssl_train: false, ssl_val: false, depth: false, density: false, colour: false }
    }
    pub(crate) const fn ssl(fraction: f64, ssl_val: bool) -> Self {
        Variant { fraction, ssl_train: true, ssl_val, depth: true, density: true, colour: true }
    }
    pub(crate) const fn terms(fraction: f64, depth: bool, density: bool, colour: bool) -> Self {
        Variant { fraction, ssl_train: true, ssl_val: false, depth, density, colour }
    }

    pub(crate) fn any_ssl(&self) -> bool {
        (self.ssl_train || self.ssl_val) && (self.depth || self.density || self.colour)
    }

    /// A short label: `f070-nossl`, `f100-ssl-train-val`, `f070-ssl-train-d-`.
    pub(crate) fn label(&self) -> String {
        let f = format!("f{:03}", (self.fraction * 100.0).round() as u32);
        if !self.any_ssl() {
            return format!("{f}-nossl");
        }
        let mut s = format!(
            "{f}-ssl{}{}",
            if self.ssl_train { "-train" } else { "" },
            if self.ssl_val { "-val" } else { "" }
        );
        if !(self.depth && self.density && self.colour) {
            s.push('-');
            for (on, c) in [(self.depth, 'z'), (self.density, 'd'), (self.colour, 'c')] {
                s.push(if on { c } else { '_' });
            }
        }
        s
    }

    /// The base config with this variant and `seed` applied. A self-supervised variant makes
    /// as many supervised updates as the supervised-only run of its fraction, on the same
    /// labeled frames in the same order with the same rays (`equal_supervised_updates`), its
    /// unlabeled steps added between them, so the pair differs in the SSL terms only; below
    /// 100 % labels at most [`UNLABELED_PER_LABELED`] unlabeled steps per supervised one.
    pub(crate) fn config(&self, base: &TrainConfig, seed: u64) -> TrainConfig {
        let mut c = base.clone();
        c.labeled_fraction = self.fraction;
        c.seed = seed;
        if !self.any_ssl() {
            return c.without_ssl();
        }
        c.equal_supervised_updates = true;
        if self.fraction < 1.0 {
            c.max_unlabeled_per_labeled = Some(UNLABELED_PER_LABELED);
        }
        c.ssl_on_train = self.ssl_train;
        c.ssl_on_val = self.ssl_val;
        if !self.depth {
            c.weights.ssl_depth = 0.0;
        }
        if !self.density {
            c.weights.ssl_density = 0.0;
        }
        if !self.colour {
            c.weights.ssl_colour = 0.0;
        }
        c
    }
}
