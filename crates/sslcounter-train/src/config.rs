//! The training configuration: one serialisable tree, saved once per run.

use clap::ArgAction;
use serde::{Deserialize, Serialize};
use sslcounter_data::DepthPriorKind;
use sslcounter_model::ModelPreset;

use crate::error::TrainError;
use crate::terms::LossTerm;

/// How the depth term compares rendered depth with the prior. Chosen from the dataset's
/// declared prior kind ([`DepthLoss::for_prior`]), never guessed: a relative (affine-invariant)
/// prior must be compared up to scale and shift, in the space it is affine in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum DepthLoss {
    /// The prior is relative disparity (Depth Anything, the synthetic generator): align
    /// `1 / Z_r` to it per view with a closed-form scale and shift, then MSE.
    SsiDisparity,
    /// The prior is relative depth: align `Z_r` to it per view with a closed-form scale and
    /// shift, then MSE.
    SsiDepth,
    /// The prior is metric depth: plain MSE between `Z_r` and it, as the paper writes it.
    MetricMse,
}

impl DepthLoss {
    /// The loss that matches a prior kind: metric depth -> [`DepthLoss::MetricMse`], relative
    /// depth -> [`DepthLoss::SsiDepth`], relative disparity -> [`DepthLoss::SsiDisparity`].
    pub fn for_prior(kind: DepthPriorKind) -> Self {
        match kind {
            DepthPriorKind::MetricDepth => DepthLoss::MetricMse,
            DepthPriorKind::RelativeDepth => DepthLoss::SsiDepth,
            DepthPriorKind::RelativeDisparity => DepthLoss::SsiDisparity,
        }
    }

    /// Whether this loss can compare rendered depth with a prior of `kind`: the scale-and-shift
    /// invariant forms need the prior affine in their space (a metric depth prior is affine in
    /// depth, so [`DepthLoss::SsiDepth`] fits it too); plain MSE needs a metric prior.
    pub fn fits(self, kind: DepthPriorKind) -> bool {
        match self {
            DepthLoss::MetricMse => kind == DepthPriorKind::MetricDepth,
            DepthLoss::SsiDepth => kind != DepthPriorKind::RelativeDisparity,
            DepthLoss::SsiDisparity => kind == DepthPriorKind::RelativeDisparity,
        }
    }
}

/// How the self-supervised density consistency compares the rendered density with the
/// encoder's image density (`crate::losses`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum DensityConsistency {
    /// Both in people per map cell: the point density integrated along each ray over the cone of
    /// its map cell (`losses::density_per_cell`), on the rays whose pixel can only show people
    /// inside the box (`batch::shows_only_the_box`). The default.
    #[default]
    PerCell,
    /// The composited `sum_i w_i d_i` (people per voxel at the first surface) aligned to the
    /// encoder's cells by one least-squares scale per view, on every ray that hits the box (the
    /// form before `PerCell`; `losses::scaled_density_consistency`).
    ScaledComposite,
}

impl DensityConsistency {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

/// Weights of every loss term (0 turns a term off).
///
/// On the command line each weight is a `--weight-<term>` flag of `train` (see [`TrainConfig`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    /// Weight of the supervised image density, `MSE(D_bar, D_hat)` on labeled frames.
    #[arg(long = "weight-image-density", value_name = "W")]
    pub image_density: f64,
    /// Weight of the supervised point density, `MSE(d_i, d_bar_i)` at the ray samples.
    #[arg(long = "weight-point-density", value_name = "W")]
    pub point_density: f64,
    /// Weight of the supervised density volume at every voxel centre (what the scene count is
    /// read from).
    #[arg(long = "weight-volume-density", value_name = "W")]
    pub volume_density: f64,
    /// Weight of the self-supervised density consistency, `D_r` against the encoder's image
    /// density.
    ///
    /// The default, 0.01, was chosen for the earlier form of the term
    /// ([`DensityConsistency::ScaledComposite`]) on the validation split of the `small`
    /// citystreet demo set of the earlier twins (scene MAE 15.4 at 0.1, 0.97 at 0.01, 1.00 at 0;
    /// docs/reproduction.md); docs/experiments.md measures the present form.
    #[arg(long = "weight-ssl-density", value_name = "W")]
    pub ssl_density: f64,
    /// Weight of the self-supervised depth, `Z_r` against the depth prior.
    #[arg(long = "weight-ssl-depth", value_name = "W")]
    pub ssl_depth: f64,
    /// Weight of the self-supervised colour, `C_r` against the input pixel.
    #[arg(long = "weight-ssl-colour", value_name = "W")]
    pub ssl_colour: f64,
    /// Weight of a supervised scene count, the squared error of the volume's count in people
    /// (not a term of the paper; 0, off, by default).
    ///
    /// [`LossTerm::SceneCount`]. At 0 it is left out of the saved config, so that configs
    /// without it keep their hash.
    #[serde(default, skip_serializing_if = "is_zero")]
    #[arg(long = "weight-scene-count", value_name = "W")]
    pub scene_count: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl LossWeights {
    /// The weight of `term`.
    pub fn get(&self, term: LossTerm) -> f64 {
        match term {
            LossTerm::ImageDensity => self.image_density,
            LossTerm::VolumeDensity => self.volume_density,
            LossTerm::PointDensity => self.point_density,
            LossTerm::SceneCount => self.scene_count,
            LossTerm::SslColour => self.ssl_colour,
            LossTerm::SslDepth => self.ssl_depth,
            LossTerm::SslDensity => self.ssl_density,
        }
    }

    /// Whether `term` is on (weight above 0).
    pub fn on(&self, term: LossTerm) -> bool {
        self.get(term) > 0.0
    }
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            image_density: 1.0,
            point_density: 1.0,
            volume_density: 1.0,
            ssl_density: 0.01,
            ssl_depth: 0.1,
            ssl_colour: 1.0,
            scene_count: 0.0,
        }
    }
}

/// Everything that defines a training run: the saved `config.json` of a run directory and the
/// flags of `sslcounter train`, one tree.
///
/// Each field is also a command-line flag (clap's derive; `--weight-<term>` for the loss
/// weights). The flags carry no defaults of their own: a command line starts from a preset
/// ([`TrainConfig::preset`]) or a config file and the flags it names override those fields only
/// (parse with [`clap::Args::augment_args_for_update`] and apply with
/// [`clap::FromArgMatches::update_from_arg_matches`]). A boolean flag given alone means `true`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Model preset: tiny, small or paper.
    #[arg(long)]
    pub model: ModelPreset,
    /// Optimiser steps (each on `batch_size` multi-view frames).
    #[arg(long)]
    pub steps: usize,
    /// Frames per optimiser step, over all data-parallel peers together; the loss is their mean.
    ///
    /// Each peer takes `batch_size / peers` of them. Default 1, and left out of the JSON (and so
    /// of [`TrainConfig::hash`]) when 1, so configs written before it keep their hash.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    #[arg(long)]
    pub batch_size: usize,
    /// Peak learning rate (AdamW).
    #[arg(long)]
    pub learning_rate: f64,
    /// Linear warm-up steps.
    #[arg(long)]
    pub warmup_steps: usize,
    /// Final learning rate as a fraction of the peak (cosine decay).
    #[arg(long)]
    pub final_lr_fraction: f64,
    /// AdamW weight decay.
    #[arg(long)]
    pub weight_decay: f64,
    /// Per-parameter gradient norm clip (burn's `GradientClipping::Norm`); 0 disables.
    #[arg(long)]
    pub grad_clip: f64,
    /// Fraction of training frames that keep their labels, in (0, 1].
    #[arg(long)]
    pub labeled_fraction: f64,
    /// Self-supervised terms on the (labeled and unlabeled) training frames.
    #[arg(long, action = ArgAction::Set, num_args = 0..=1, default_missing_value = "true", value_name = "BOOL")]
    pub ssl_on_train: bool,
    /// Self-supervised terms also on the validation frames, without their labels (transductive).
    #[arg(long, action = ArgAction::Set, num_args = 0..=1, default_missing_value = "true", value_name = "BOOL")]
    pub ssl_on_val: bool,
    /// Make as many supervised updates as the supervised-only run (same labeled frames, order
    /// and rays) and add the unlabeled frames' steps between them; `steps` then counts the
    /// supervised-only run's steps.
    ///
    /// Off: `steps` is the run's length, shared by labeled and unlabeled frames. Left out of the
    /// JSON (and so of [`TrainConfig::hash`]) when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    #[arg(long, action = ArgAction::Set, num_args = 0..=1, default_missing_value = "true", value_name = "BOOL")]
    pub equal_supervised_updates: bool,
    /// With `equal_supervised_updates`: at most this many unlabeled samples per labeled one (a
    /// budget; the unlabeled frames are still drawn in their own seeded order, each fewer
    /// times). Unset: the pool's own share, `unlabeled / labeled` per labeled sample, so at 10 %
    /// labels a run makes about 10 times the supervised-only run's steps.
    ///
    /// Left out of the JSON (and so of [`TrainConfig::hash`]) when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[arg(long, value_name = "RATIO")]
    pub max_unlabeled_per_labeled: Option<f64>,
    /// Train each sample in one of the four symmetries of its scene box, drawn uniformly from
    /// the sample's seed: as it is, mirrored through the box's x or y mid-plane (cameras
    /// mirrored, images flipped), or turned half a turn about its vertical axis
    /// ([`sslcounter_data::BoxSymmetry`]). Evaluation never mirrors.
    ///
    /// Left out of the JSON (and so of [`TrainConfig::hash`]) when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    #[arg(long, action = ArgAction::Set, num_args = 0..=1, default_missing_value = "true", value_name = "BOOL")]
    pub mirror: bool,
    /// Loss weights.
    #[command(flatten)]
    pub weights: LossWeights,
    /// How the depth term compares depth with the prior (default: what the dataset's prior kind
    /// needs).
    ///
    /// Absent (the default) follows the dataset's declared prior kind ([`DepthLoss::for_prior`]);
    /// an explicit value overrides it and must fit the kind ([`TrainConfig::depth_loss_for`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[arg(long, value_enum)]
    pub depth_loss: Option<DepthLoss>,
    /// How the density consistency compares the two densities (default per_cell).
    ///
    /// Left out of the JSON (and so of [`TrainConfig::hash`]) at its default,
    /// [`DensityConsistency::PerCell`].
    #[serde(default, skip_serializing_if = "DensityConsistency::is_default")]
    #[arg(long, value_enum)]
    pub density_consistency: DensityConsistency,
    /// Ground-truth density maps and volumes are multiplied by this for training; predictions
    /// are divided by it before counting.
    #[arg(long)]
    pub density_scale: f64,
    /// Rays per view per step.
    #[arg(long)]
    pub rays_per_view: usize,
    /// Samples per ray.
    #[arg(long)]
    pub samples_per_ray: usize,
    /// Write a checkpoint every this many steps (and at the end).
    #[arg(long)]
    pub checkpoint_every: usize,
    /// Log metrics every this many steps.
    #[arg(long)]
    pub log_every: usize,
    /// Master seed: model initialisation, labeled subset, data order, rays.
    #[arg(long)]
    pub seed: u64,
}

impl TrainConfig {
    /// A configuration for the `tiny` presets: seconds per run, for tests.
    pub fn tiny() -> Self {
        Self {
            model: ModelPreset::Tiny,
            steps: 20,
            batch_size: 1,
            learning_rate: 2e-3,
            warmup_steps: 4,
            final_lr_fraction: 0.1,
            weight_decay: 1e-4,
            grad_clip: 1.0,
            labeled_fraction: 0.7,
            ssl_on_train: true,
            ssl_on_val: false,
            equal_supervised_updates: false,
            max_unlabeled_per_labeled: None,
            mirror: false,
            weights: LossWeights::default(),
            depth_loss: None,
            density_consistency: DensityConsistency::PerCell,
            density_scale: 100.0,
            rays_per_view: 64,
            samples_per_ray: 16,
            checkpoint_every: 10,
            log_every: 1,
            seed: 0,
        }
    }

    /// A configuration for the `small` presets: a few CPU minutes.
    pub fn small() -> Self {
        Self {
            model: ModelPreset::Small,
            steps: 300,
            learning_rate: 1e-3,
            warmup_steps: 30,
            rays_per_view: 256,
            samples_per_ray: 32,
            checkpoint_every: 100,
            log_every: 10,
            ..Self::tiny()
        }
    }

    /// The preset of a model size: [`TrainConfig::tiny`] for the tiny model, else
    /// [`TrainConfig::small`]'s training with that model.
    pub fn preset(model: ModelPreset) -> Self {
        match model {
            ModelPreset::Tiny => Self::tiny(),
            model => Self { model, ..Self::small() },
        }
    }

    /// The same run without any self-supervised term (the paper's "no SSL" rows).
    pub fn without_ssl(mut self) -> Self {
        self.ssl_on_train = false;
        self.ssl_on_val = false;
        self
    }

    /// Checks every value; names the field on error.
    pub fn validate(&self) -> Result<(), TrainError> {
        if !(self.labeled_fraction > 0.0 && self.labeled_fraction <= 1.0) {
            return Err(TrainError::config(
                "labeled_fraction",
                format!("must be in (0, 1], got {}", self.labeled_fraction),
            ));
        }
        if self.steps == 0 {
            return Err(TrainError::config("steps", "must be at least 1"));
        }
        if self.batch_size == 0 {
            return Err(TrainError::config("batch_size", "must be at least 1"));
        }
        for (name, v) in [("learning_rate", self.learning_rate), ("density_scale", self.density_scale)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(TrainError::config(name, format!("must be finite and > 0, got {v}")));
            }
        }
        let weights = LossTerm::ALL.map(|t| (format!("weights.{t}"), self.weights.get(t)));
        let others = [
            ("weight_decay", self.weight_decay),
            ("grad_clip", self.grad_clip),
            ("final_lr_fraction", self.final_lr_fraction),
        ]
        .map(|(name, v)| (name.to_string(), v));
        for (name, v) in others.into_iter().chain(weights) {
            if !(v.is_finite() && v >= 0.0) {
                return Err(TrainError::config(&name, format!("must be finite and >= 0, got {v}")));
            }
        }
        if self.rays_per_view == 0 || self.samples_per_ray < 2 {
            return Err(TrainError::config(
                "rays_per_view / samples_per_ray",
                "need at least 1 ray and 2 samples",
            ));
        }
        if self.checkpoint_every == 0 || self.log_every == 0 {
            return Err(TrainError::config("checkpoint_every / log_every", "must be at least 1"));
        }
        if let Some(ratio) = self.max_unlabeled_per_labeled {
            if !(ratio.is_finite() && ratio >= 0.0) {
                return Err(TrainError::config(
                    "max_unlabeled_per_labeled",
                    format!("must be finite and >= 0, got {ratio}"),
                ));
            }
            if !self.equal_supervised_updates {
                return Err(TrainError::config(
                    "max_unlabeled_per_labeled",
                    "caps the unlabeled samples added between supervised updates: it needs \
                     equal_supervised_updates",
                ));
            }
        }
        Ok(())
    }

    /// The depth loss for a dataset whose priors are of `kind`: the explicit `depth_loss` when
    /// set (refused when it does not fit the kind), else [`DepthLoss::for_prior`].
    pub fn depth_loss_for(&self, kind: DepthPriorKind) -> Result<DepthLoss, TrainError> {
        match self.depth_loss {
            None => Ok(DepthLoss::for_prior(kind)),
            Some(loss) if loss.fits(kind) => Ok(loss),
            Some(loss) => Err(TrainError::config(
                "depth_loss",
                format!(
                    "{} does not fit the dataset's {kind} priors (use {} or leave depth_loss out)",
                    serde_json::to_string(&loss).unwrap_or_default(),
                    serde_json::to_string(&DepthLoss::for_prior(kind)).unwrap_or_default()
                ),
            )),
        }
    }

    /// The same config with `depth_loss` resolved against a prior kind (what the training steps
    /// use; the run keeps the config as given, so its hash does not change).
    pub fn resolved_for(&self, kind: DepthPriorKind) -> Result<Self, TrainError> {
        Ok(Self { depth_loss: Some(self.depth_loss_for(kind)?), ..self.clone() })
    }

    /// Whether any self-supervised term can run.
    pub fn any_ssl(&self) -> bool {
        (self.ssl_on_train || self.ssl_on_val)
            && LossTerm::ALL.into_iter().any(|t| t.is_ssl() && self.weights.on(t))
    }

    /// A stable hash of the config, naming the run in its directory: FNV-1a over its canonical
    /// JSON ([`canonical_json`]: keys sorted at every level, no spaces), so it depends on the
    /// values alone, not on the order in which the struct declares its fields. Options left out
    /// of the saved config at their defaults stay out of the hash.
    pub fn hash(&self) -> String {
        let value = serde_json::to_value(self).unwrap_or_default();
        fnv1a_hex(canonical_json(&value).as_bytes())
    }

    /// The hash of the first run-directory format: FNV-1a over the JSON in declaration order.
    /// Run directories and checkpoints written under it still open
    /// ([`crate::RunDir::open_config`], [`crate::trainer::load_model`]).
    pub fn legacy_hash(&self) -> String {
        fnv1a_hex(serde_json::to_string(self).unwrap_or_default().as_bytes())
    }

    /// Whether `hash` names this config, in the canonical or the legacy form.
    pub fn is_named_by(&self, hash: &str) -> bool {
        hash == self.hash() || hash == self.legacy_hash()
    }

    /// Parses a config from JSON, rejecting unknown keys with the file name.
    pub fn from_json_file(path: &std::path::Path) -> Result<Self, TrainError> {
        let config: Self = crate::run_dir::read_json(path)?;
        config.validate().map_err(|e| match e {
            TrainError::Config { field, detail } => {
                TrainError::Invalid { path: path.to_path_buf(), field, detail }
            }
            other => other,
        })?;
        Ok(config)
    }
}

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

/// `value` as compact JSON with every object's keys in sorted order: one text per value, whatever
/// order a serialiser (or serde_json's `preserve_order` feature, anywhere in the dependency
/// tree) emits the keys in. Scalars are written by serde_json (shortest round-trip floats).
pub fn canonical_json(value: &serde_json::Value) -> String {
    match value {
        serde_json::Value::Object(map) => {
            let mut entries: Vec<(&String, &serde_json::Value)> = map.iter().collect();
            entries.sort_by(|a, b| a.0.cmp(b.0));
            let body: Vec<String> = entries
                .into_iter()
                .map(|(k, v)| format!("{}:{}", serde_json::Value::from(k.as_str()), canonical_json(v)))
                .collect();
            format!("{{{}}}", body.join(","))
        }
        serde_json::Value::Array(items) => {
            format!("[{}]", items.iter().map(canonical_json).collect::<Vec<_>>().join(","))
        }
        scalar => scalar.to_string(),
    }
}

/// FNV-1a (64 bit) of `bytes` as 16 hex digits: the fingerprint behind [`TrainConfig::hash`],
/// also used to name results by the data they came from (a stable, dependency-free hash; it
/// identifies, it does not protect against tampering).
pub fn fnv1a_hex(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100000001b3);
    }
    format!("{h:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_published_test_vectors() {
        // From the FNV reference test suite (64-bit FNV-1a); run names depend on these staying put.
        assert_eq!(fnv1a_hex(b""), "cbf29ce484222325");
        assert_eq!(fnv1a_hex(b"a"), "af63dc4c8601ec8c");
        assert_eq!(fnv1a_hex(b"foobar"), "85944171f73967e8");
        let c = TrainConfig::tiny();
        assert_eq!(c.legacy_hash(), fnv1a_hex(serde_json::to_string(&c).unwrap().as_bytes()));
    }

    #[test]
    fn the_hash_is_over_sorted_keys_and_the_legacy_one_still_names_the_config() {
        let value = serde_json::json!({"b": 1, "a": {"y": [1.5, {"d": true, "c": null}], "x": "s"}});
        assert_eq!(canonical_json(&value), r#"{"a":{"x":"s","y":[1.5,{"c":null,"d":true}]},"b":1}"#);
        let tiny = TrainConfig::tiny();
        // Reordering the JSON's keys (as another declaration order would) keeps the hash.
        let mut reordered = serde_json::Map::new();
        for (k, v) in serde_json::to_value(&tiny).unwrap().as_object().unwrap().iter().rev() {
            reordered.insert(k.clone(), v.clone());
        }
        let text = serde_json::to_string(&serde_json::Value::Object(reordered)).unwrap();
        let back: TrainConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(back.hash(), tiny.hash());
        assert_eq!(tiny.hash(), TINY_CANONICAL_HASH);
        assert_eq!(tiny.legacy_hash(), TINY_HASH);
        assert!(tiny.is_named_by(TINY_HASH) && tiny.is_named_by(TINY_CANONICAL_HASH));
        assert!(!TrainConfig { seed: 9, ..tiny }.is_named_by(TINY_HASH));
    }

    #[test]
    fn rejects_bad_fraction_and_unknown_keys() {
        let mut c = TrainConfig::tiny();
        c.labeled_fraction = 1.5;
        assert!(c.validate().unwrap_err().to_string().contains("labeled_fraction"));
        c.labeled_fraction = 0.0;
        assert!(c.validate().is_err());
        let mut json = serde_json::to_value(TrainConfig::tiny()).unwrap();
        json["learnig_rate"] = serde_json::json!(1.0);
        let err = serde_json::from_value::<TrainConfig>(json).unwrap_err().to_string();
        assert!(err.contains("unknown field `learnig_rate`"), "{err}");
    }

    #[test]
    fn the_depth_loss_follows_the_prior_kind_unless_overridden() {
        let c = TrainConfig::tiny();
        assert_eq!(c.depth_loss_for(DepthPriorKind::MetricDepth).unwrap(), DepthLoss::MetricMse);
        assert_eq!(c.depth_loss_for(DepthPriorKind::RelativeDepth).unwrap(), DepthLoss::SsiDepth);
        assert_eq!(c.depth_loss_for(DepthPriorKind::RelativeDisparity).unwrap(), DepthLoss::SsiDisparity);
        let ssi_depth = TrainConfig { depth_loss: Some(DepthLoss::SsiDepth), ..TrainConfig::tiny() };
        assert_eq!(ssi_depth.depth_loss_for(DepthPriorKind::MetricDepth).unwrap(), DepthLoss::SsiDepth);
        let metric = TrainConfig { depth_loss: Some(DepthLoss::MetricMse), ..TrainConfig::tiny() };
        let err = metric.depth_loss_for(DepthPriorKind::RelativeDisparity).unwrap_err().to_string();
        assert!(err.contains("depth_loss") && err.contains("relative_disparity"), "{err}");
        // Configs written before the kind existed name the loss explicitly and still parse.
        let mut old = serde_json::to_value(TrainConfig::tiny()).unwrap();
        assert!(old.get("depth_loss").is_none());
        old["depth_loss"] = serde_json::json!("ssi_disparity");
        let parsed: TrainConfig = serde_json::from_value(old).unwrap();
        assert_eq!(parsed.depth_loss, Some(DepthLoss::SsiDisparity));
    }

    #[test]
    fn hash_changes_with_the_config() {
        let a = TrainConfig::tiny();
        let b = TrainConfig { seed: 1, ..TrainConfig::tiny() };
        assert_ne!(a.hash(), b.hash());
        assert_eq!(a.hash(), TrainConfig::tiny().hash());
        assert!(TrainConfig::tiny().validate().is_ok() && TrainConfig::small().validate().is_ok());
    }

    /// `TrainConfig::tiny().legacy_hash()`, unchanged since before `batch_size` existed.
    const TINY_HASH: &str = "cbf8e8422fc34342";
    /// `TrainConfig::tiny().hash()`: a new option left at its default must not change it.
    const TINY_CANONICAL_HASH: &str = "e5e890dab383e1c4";

    #[test]
    fn batch_size_one_is_left_out_so_older_hashes_stay() {
        let tiny = TrainConfig::tiny();
        let json = serde_json::to_value(&tiny).unwrap();
        assert!(json.get("batch_size").is_none(), "{json}");
        // The hash of the tiny preset as it was before batch_size existed.
        assert_eq!(tiny.legacy_hash(), TINY_HASH);
        assert_eq!(tiny.hash(), TINY_CANONICAL_HASH);
        let parsed: TrainConfig = serde_json::from_value(json).unwrap();
        assert_eq!(parsed.batch_size, 1);
        let two = TrainConfig { batch_size: 2, ..TrainConfig::tiny() };
        assert_ne!(two.hash(), tiny.hash());
        assert_eq!(serde_json::to_value(&two).unwrap()["batch_size"], 2);
        assert!(TrainConfig { batch_size: 0, ..TrainConfig::tiny() }.validate().is_err());
    }

    #[test]
    fn the_scene_count_weight_is_off_unsaved_by_default_and_checked_by_name() {
        let tiny = TrainConfig::tiny();
        let json = serde_json::to_value(&tiny).unwrap();
        assert!(json["weights"].get("scene_count").is_none(), "{json}");
        assert_eq!(tiny.hash(), TINY_CANONICAL_HASH);
        let mut counted = TrainConfig::tiny();
        counted.weights.scene_count = 0.1;
        assert_eq!(serde_json::to_value(&counted).unwrap()["weights"]["scene_count"], 0.1);
        assert_ne!(counted.hash(), tiny.hash());
        assert_eq!(counted.weights.get(LossTerm::SceneCount), 0.1);
        let parsed: TrainConfig = serde_json::from_value(serde_json::to_value(&counted).unwrap()).unwrap();
        assert_eq!(parsed, counted);
        counted.weights.scene_count = -1.0;
        let err = counted.validate().unwrap_err().to_string();
        assert!(err.contains("weights.scene_count") && err.contains(">= 0"), "{err}");
        for term in LossTerm::ALL {
            assert_eq!(TrainConfig::tiny().weights.on(term), term != LossTerm::SceneCount, "{term}");
        }
    }
}
