//! `cargo xtask reproduce-tables`: the paper's six tables and two qualitative figures,
//! regenerated end to end with the project's own command line.
//!
//! Every table cell is one training run (a [`Variant`] of the profile's base config, on one
//! benchmark, with one seed), trained with `sslcounter train --resume` and evaluated with
//! `sslcounter eval`; its result is written to `results/<profile>/cells/<cell>.json` and reused
//! by later invocations (the file name carries the config hash, so a changed config is a new
//! cell). An interrupted reproduction continues where it stopped; the runs themselves live under
//! `results/<profile>/runs/` (not committed) and resume from their last checkpoint.
//!
//! Output: `results/<profile>/tables.md` (tables, the paper's numbers beside ours, a claims
//! section) and `tables.json`, `constant-<benchmark>.json`, and `figures/*.png`. The full report
//! of the synthetic `cpu` profile is also spliced into the generated region of
//! `docs/reproduction.md`; `--report-only --check` compares that region with the report the
//! cells on disk give, and writes nothing.
//!
//! Data: each benchmark's synthetic preset at the profile's size, or, with `--data-root
//! BENCHMARK=DIR`, the real dataset in its released layout, imported once with `sslcounter
//! import` (at the preset's image width and density grids, the validation split of the `full`
//! preset held out). A reproduction with any real data writes to `results/<profile>-real/`, and
//! its cells carry the imported manifest's hash in their name and content, so they are never
//! confused with synthetic cells or with cells of another copy of the data.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sslcounter_bench::utc_now;
use sslcounter_train::{config::fnv1a_hex as fnv1a, Evaluation, TrainConfig};

use crate::jobs;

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
                    model: "paper".into(),
                    steps: 3000,
                    warmup_steps: 200,
                    checkpoint_every: 250,
                    ..TrainConfig::small()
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
    const fn ssl(fraction: f64, ssl_val: bool) -> Self {
        Variant { fraction, ssl_train: true, ssl_val, depth: true, density: true, colour: true }
    }
    const fn terms(fraction: f64, depth: bool, density: bool, colour: bool) -> Self {
        Variant { fraction, ssl_train: true, ssl_val: false, depth, density, colour }
    }

    fn any_ssl(&self) -> bool {
        (self.ssl_train || self.ssl_val) && (self.depth || self.density || self.colour)
    }

    /// A short label: `f070-nossl`, `f100-ssl-train-val`, `f070-ssl-train-d-`.
    fn label(&self) -> String {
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
    /// unlabeled steps added between them, so the pair differs in the SSL terms only.
    pub(crate) fn config(&self, base: &TrainConfig, seed: u64) -> TrainConfig {
        let mut c = base.clone();
        c.labeled_fraction = self.fraction;
        c.seed = seed;
        if !self.any_ssl() {
            return c.without_ssl();
        }
        c.equal_supervised_updates = true;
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

/// A row of a table: a name, how it is computed, and the paper's number for the same row.
#[derive(Debug, Clone)]
struct Row {
    name: String,
    source: Source,
    /// The paper's scene MAE / NAE for this row, on the real dataset.
    paper: Option<(f64, Option<f64>)>,
}

#[derive(Debug, Clone, Copy)]
enum Source {
    /// The constant baseline (mean training count; all labels).
    Constant,
    /// A trained variant.
    Run(Variant),
    /// The late-fusion baseline built on a supervised-only variant.
    LateFusion(Variant),
}

#[derive(Debug, Clone)]
struct Table {
    id: &'static str,
    title: String,
    benchmark: &'static str,
    /// Whether per-camera columns are shown (not for CVCS, whose views are sampled per frame).
    per_view: bool,
    rows: Vec<Row>,
}

fn row(name: &str, source: Source, paper: Option<(f64, Option<f64>)>) -> Row {
    Row { name: name.into(), source, paper }
}

/// The labeled fractions of Tables 4 and 5 (the paper's 70 % and 100 %, and 10 % and 30 %).
const LABEL_FRACTIONS: [f64; 4] = [0.1, 0.3, 0.7, 1.0];

/// The six tables, with the paper's numbers (reported on the real datasets).
fn tables() -> Vec<Table> {
    use Source::*;
    let v = Variant::no_ssl;
    let benchmark_table = |id, title: &str, benchmark, per_view, paper: [(f64, Option<f64>); 3]| Table {
        id,
        title: title.into(),
        benchmark,
        per_view,
        rows: vec![
            row("constant (mean training count)", Constant, None),
            row("late fusion (MVMS-style)", LateFusion(v(1.0)), Some(paper[0])),
            row("no SSL (supervised only, CountFormer-style)", Run(v(1.0)), Some(paper[1])),
            row("SSLCounter (SSL on training)", Run(Variant::ssl(1.0, false)), Some(paper[2])),
        ],
    };
    let labels_table = |id, title: &str, benchmark, paper: [(f64, f64); 5]| {
        let p = |i: usize| Some((paper[i].0, Some(paper[i].1)));
        let mut rows = Vec::new();
        // The paper reports 70 % and 100 %; 10 % and 30 % ask its label-efficiency question
        // further down.
        for f in LABEL_FRACTIONS {
            let pct = (f * 100.0).round();
            let (no, on_train, on_val) = match pct as u32 {
                70 => (p(0), p(1), None),
                100 => (p(2), p(3), p(4)),
                _ => (None, None, None),
            };
            rows.push(row(&format!("{pct} %, no SSL"), Run(v(f)), no));
            rows.push(row(&format!("{pct} %, SSL on training"), Run(Variant::ssl(f, false)), on_train));
            if pct >= 70.0 {
                rows.push(row(
                    &format!("{pct} %, SSL on training + validation"),
                    Run(Variant::ssl(f, true)),
                    on_val,
                ));
            }
        }
        Table { id, title: title.into(), benchmark, per_view: false, rows }
    };
    let terms_rows = |paper: [(f64, f64); 4]| {
        vec![
            row("none", Run(v(0.7)), Some((paper[0].0, Some(paper[0].1)))),
            row("depth", Run(Variant::terms(0.7, true, false, false)), Some((paper[1].0, Some(paper[1].1)))),
            row(
                "depth + density",
                Run(Variant::terms(0.7, true, true, false)),
                Some((paper[2].0, Some(paper[2].1))),
            ),
            row(
                "depth + density + colour",
                Run(Variant::ssl(0.7, false)),
                Some((paper[3].0, Some(paper[3].1))),
            ),
        ]
    };
    vec![
        benchmark_table(
            "table1",
            "Table 1: PETS2009, `pets`",
            "pets",
            true,
            [(3.49, Some(0.124)), (0.74, Some(0.030)), (1.13, Some(0.041))],
        ),
        benchmark_table(
            "table2",
            "Table 2: CityStreet, `citystreet`",
            "citystreet",
            true,
            [(7.36, Some(0.096)), (4.72, Some(0.058)), (3.97, Some(0.051))],
        ),
        benchmark_table(
            "table3",
            "Table 3: CVCS, `cvcs`, cross-scene test",
            "cvcs",
            false,
            [(9.30, Some(0.080)), (4.79, Some(0.039)), (4.01, Some(0.032))],
        ),
        labels_table(
            "table4",
            "Table 4: labels and where SSL runs, `citystreet`",
            "citystreet",
            [(7.17, 0.095), (5.48, 0.071), (4.72, 0.058), (3.97, 0.051), (2.81, 0.034)],
        ),
        labels_table(
            "table5",
            "Table 5: labels and where SSL runs, `cvcs`",
            "cvcs",
            [(8.17, 0.072), (5.02, 0.043), (4.79, 0.039), (4.01, 0.032), (2.97, 0.024)],
        ),
        Table {
            id: "table6",
            title: "Table 6: SSL regularisers added one at a time (70 % labels), `citystreet`".into(),
            benchmark: "citystreet",
            per_view: false,
            rows: terms_rows([(7.17, 0.095), (6.71, 0.092), (5.72, 0.075), (5.48, 0.071)]),
        },
        Table {
            id: "table6-cvcs",
            title: "Table 6 (continued): SSL regularisers added one at a time (70 % labels), `cvcs`".into(),
            benchmark: "cvcs",
            per_view: false,
            rows: terms_rows([(8.17, 0.072), (7.63, 0.069), (5.80, 0.051), (5.02, 0.043)]),
        },
    ]
}

/// One finished cell: a trained variant on a benchmark with a seed, and its test evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CellResult {
    profile: String,
    benchmark: String,
    variant: Variant,
    seed: u64,
    config_hash: String,
    config: TrainConfig,
    /// Test-split evaluation of the trained model.
    eval: Evaluation,
    /// Test-split evaluation of the late-fusion baseline on this run (supervised-only cells).
    late_fusion: Option<Evaluation>,
    train_seconds: f64,
    eval_seconds: f64,
    backend: String,
    /// The real dataset the cell was trained and evaluated on; absent for the synthetic preset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    data: Option<RealData>,
    /// The FNV-1a hash of the dataset's manifest (synthetic or imported): a cell is reused only
    /// on the very data it was computed on (absent in cells of earlier versions: never reused).
    #[serde(default)]
    data_hash: Option<String>,
    /// Optimiser steps the run made, and how many of them were supervised (on labeled frames).
    #[serde(default)]
    steps: Option<StepCounts>,
    /// Cells the invocation trained at once (`--jobs`): with more than one, `train_seconds` is
    /// this cell's wall time while it shared the machine (1 in cells of earlier versions).
    #[serde(default = "one_job")]
    jobs: usize,
}

/// `jobs` of a cell written before `--jobs` existed.
const fn one_job() -> usize {
    1
}

/// A run's optimiser steps, and how many of them were on labeled frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct StepCounts {
    total: usize,
    supervised: usize,
}

/// A real benchmark imported for a reproduction (`--data-root BENCHMARK=DIR`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct RealData {
    /// The released layout's root directory.
    root: PathBuf,
    /// FNV-1a of the imported `manifest.json`: cameras, splits and every frame's labels, so a
    /// cell is reused only on the very data it was computed on.
    manifest_hash: String,
}

impl RealData {
    /// The tag that keeps this data's cells and runs apart from the synthetic preset's.
    fn tag(&self) -> String {
        format!("real-{}", &self.manifest_hash[..8])
    }
}

/// The validation frames (CityStreet, PETS2009) or scenes (CVCS) held out of a real
/// benchmark's training split on import: those of the `full` synthetic presets, which follow
/// the paper's splits (the released datasets define no validation split).
fn real_val_count(benchmark: &str) -> usize {
    match benchmark {
        "pets" => 105,
        "cvcs" => 3,
        _ => 30,
    }
}

/// Refuses an earlier import in `dir` that came from another root than `root` (the loaders
/// record `<dataset> layout at <root>` as the manifest's `source`), rather than reusing it
/// under the new root's name.
fn check_import_source(manifest: &serde_json::Value, root: &Path, dir: &Path) -> Result<()> {
    let source = manifest["source"].as_str().unwrap_or_default();
    if !source.ends_with(&format!(" layout at {}", root.display())) {
        bail!(
            "{} holds an earlier import ({source:?}), not one of {}; remove the directory to import anew",
            dir.display(),
            root.display()
        );
    }
    Ok(())
}

/// Parses `--data-root` values `BENCHMARK=DIR` (benchmarks: pets, citystreet, cvcs).
pub fn parse_data_roots(values: &[String]) -> Result<BTreeMap<String, PathBuf>> {
    let mut roots = BTreeMap::new();
    for v in values {
        let Some((name, dir)) = v.split_once('=') else {
            bail!("--data-root {v:?}: expected BENCHMARK=DIR (for example citystreet=/data/CityStreet)");
        };
        let name = name.trim().to_ascii_lowercase();
        if !["pets", "citystreet", "cvcs"].contains(&name.as_str()) {
            bail!("--data-root {v:?}: unknown benchmark '{name}' (pets, citystreet, cvcs)");
        }
        let dir = PathBuf::from(dir);
        if !dir.is_dir() {
            bail!("--data-root {v:?}: {} is not a directory", dir.display());
        }
        if roots.insert(name.clone(), dir).is_some() {
            bail!("--data-root: '{name}' given twice");
        }
    }
    Ok(roots)
}

/// The dataset a benchmark's cells use: its directory, its manifest's hash and, for real data,
/// what it is.
pub(crate) struct DataSet {
    pub(crate) dir: PathBuf,
    /// FNV-1a of the manifest (empty when the data is neither on disk nor recorded).
    pub(crate) hash: String,
    real: Option<RealData>,
}

/// What a synthetic benchmark's generated data was, recorded beside the cells
/// (`data-<benchmark>.json`, committed) so that a report on a fresh clone knows which cells
/// belong to the current twins without generating them.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct DataIdentity {
    benchmark: String,
    size: String,
    manifest_hash: String,
    /// The splits' count distributions, as the manifest records them.
    count_stats: serde_json::Value,
}

pub(crate) struct Context_ {
    root: PathBuf,
    pub(crate) profile: Profile,
    /// The `sslcounter` binary; `None` in a report-only run given no `--binary`, which then
    /// fails with a clear message wherever the binary would be needed (missing synthetic data).
    binary: Option<PathBuf>,
    /// Train nothing: cells that are not on disk (or are stale) stay "not run".
    report_only: bool,
    /// With `report_only`: write nothing (no report, no constant baseline, no data identity, no
    /// data), and compare the generated region of [`REGION_DOC`] with the report instead.
    check: bool,
    /// Real datasets by benchmark (`--data-root`); the others use the synthetic presets.
    real_roots: BTreeMap<String, PathBuf>,
    /// Cells trained at once (`--jobs`, at least 1).
    jobs: usize,
}

impl Context_ {
    /// A context that trains on synthetic data with `binary`.
    pub(crate) fn new(root: &Path, profile: Profile, binary: Option<PathBuf>) -> Self {
        Context_ {
            root: root.to_path_buf(),
            profile,
            binary,
            report_only: false,
            check: false,
            real_roots: BTreeMap::new(),
            jobs: 1,
        }
    }

    /// Whether a report of `selected` tables is the one [`REGION_DOC`] shows: the full report of
    /// the synthetic `cpu` profile (a partial `--only` or a real-data report leaves it alone).
    fn report_in_docs(&self, selected: usize) -> bool {
        self.profile.name == "cpu" && self.real_roots.is_empty() && selected == tables().len()
    }

    /// `results/<profile>/`, or `results/<profile>-real/` when any benchmark is real data (so a
    /// reproduction on real datasets never mixes with the committed synthetic one).
    pub(crate) fn dir(&self) -> PathBuf {
        let name = if self.real_roots.is_empty() {
            self.profile.name.to_string()
        } else {
            format!("{}-real", self.profile.name)
        };
        self.root.join("results").join(name)
    }
    fn data(&self, benchmark: &str) -> PathBuf {
        let name = if self.real_roots.contains_key(benchmark) {
            format!("{benchmark}-real")
        } else {
            benchmark.to_string()
        };
        self.dir().join("data").join(name)
    }
    /// `<benchmark>-<manifest hash>` or, on real data, `<benchmark>-real-<manifest hash>`.
    fn data_key(benchmark: &str, data: &DataSet) -> String {
        match &data.real {
            Some(real) => format!("{benchmark}-{}", real.tag()),
            None => format!("{benchmark}-{}", &data.hash[..data.hash.len().min(8)]),
        }
    }
    fn identity_path(&self, benchmark: &str) -> PathBuf {
        self.dir().join(format!("data-{benchmark}.json"))
    }
    fn run_dir(&self, benchmark: &str, data: &DataSet, config: &TrainConfig) -> PathBuf {
        self.dir().join("runs").join(format!("{}-{}", Self::data_key(benchmark, data), config.hash()))
    }
    fn cell_path(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
        config: &TrainConfig,
    ) -> PathBuf {
        let hash = config.hash();
        let key = Self::data_key(benchmark, data);
        self.dir().join("cells").join(format!("{key}-{}-s{seed}-{}.json", variant.label(), &hash[..8]))
    }

    /// Runs `sslcounter args`. `in_cell`: a cell's training or evaluation, which with `--jobs`
    /// above 1 runs beside other cells and is limited to its share of the cores (data
    /// generation and figures run alone and keep them all).
    fn sslcounter(&self, args: &[&str], in_cell: bool) -> Result<()> {
        let Some(binary) = &self.binary else {
            bail!(
                "`sslcounter {}` is needed, but --report-only was given no --binary (pass one, or \
                 run without --report-only)",
                args.join(" ")
            );
        };
        let mut command = Command::new(binary);
        command.args(args).env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()));
        if in_cell && self.jobs > 1 {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            command.envs(jobs::thread_env(jobs::threads_per_job(cores, self.jobs)));
        }
        let status = command.status().with_context(|| format!("running {}", binary.display()))?;
        if !status.success() {
            bail!("`sslcounter {}` failed ({status})", args.join(" "));
        }
        Ok(())
    }

    /// The benchmark's dataset without generating a synthetic preset (a real one is imported
    /// now: its identity is the imported manifest's hash).
    fn dataset(&self, benchmark: &str) -> Result<DataSet> {
        let dir = self.data(benchmark);
        if self.real_roots.contains_key(benchmark) || !self.report_only || dir.join("manifest.json").exists()
        {
            return self.ensure_data(benchmark);
        }
        // A report on a fresh clone: the recorded identity of the twins the cells were made on.
        let identity = self.identity_path(benchmark);
        let hash = if identity.exists() {
            read_json::<DataIdentity>(&identity)?.manifest_hash
        } else {
            String::new()
        };
        Ok(DataSet { dir, hash, real: None })
    }

    /// The benchmark's dataset, generated (synthetic preset) or imported (`--data-root`) on
    /// first use.
    pub(crate) fn ensure_data(&self, benchmark: &str) -> Result<DataSet> {
        let dir = self.data(benchmark);
        let manifest = dir.join("manifest.json");
        let real_root = self.real_roots.get(benchmark);
        if !manifest.exists() {
            if self.check {
                bail!(
                    "{}: no dataset, and --check generates none (it writes nothing): run the report \
                     once without --check",
                    dir.display()
                );
            }
            if dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
            }
            let d = path_str(&dir)?;
            match real_root {
                None => self.sslcounter(
                    &["synth", "--preset", benchmark, "--size", self.profile.size, "--seed", "0", "--out", d],
                    false,
                )?,
                Some(root) => {
                    eprintln!("importing {benchmark} from {} into {d}", root.display());
                    let val = real_val_count(benchmark).to_string();
                    self.sslcounter(
                        &[
                            "import",
                            "--layout",
                            benchmark,
                            "--root",
                            path_str(root)?,
                            "--out",
                            d,
                            "--size",
                            self.profile.size,
                            "--val-count",
                            &val,
                        ],
                        false,
                    )?
                }
            }
        }
        let bytes = std::fs::read(&manifest).with_context(|| format!("reading {}", manifest.display()))?;
        let hash = fnv1a(&bytes);
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", manifest.display()))?;
        let real = match real_root {
            None => {
                let identity = DataIdentity {
                    benchmark: benchmark.into(),
                    size: self.profile.size.into(),
                    manifest_hash: hash.clone(),
                    count_stats: value["count_stats"].clone(),
                };
                if !self.check {
                    write_file(&self.identity_path(benchmark), &serde_json::to_string_pretty(&identity)?)?;
                }
                None
            }
            Some(root) => {
                check_import_source(&value, root, &dir)?;
                let count = |split: &str| value["splits"][split].as_array().map_or(0, Vec::len);
                if count("train") == 0 {
                    bail!(
                        "{benchmark} from {}: no training frames are left after holding out {} for \
                         validation ({} imported into {}); the reproduction needs the full dataset",
                        root.display(),
                        count("val"),
                        count("val") + count("test"),
                        dir.display()
                    );
                }
                Some(RealData { root: root.clone(), manifest_hash: hash.clone() })
            }
        };
        Ok(DataSet { dir, hash, real })
    }

    /// The cell's result on disk, when there is one for this config and data.
    fn cached_cell(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
    ) -> Result<Option<CellResult>> {
        let config = variant.config(&self.profile.base, seed);
        let path = self.cell_path(benchmark, data, variant, seed, &config);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let cell: CellResult =
            serde_json::from_str(&text).with_context(|| format!("{}: not a cell result", path.display()))?;
        let same_data = cell.data == data.real && cell.data_hash.as_deref() == Some(data.hash.as_str());
        Ok((cell.config_hash == config.hash() && same_data).then_some(cell))
    }

    /// Runs (or reads back) one cell.
    fn cell(&self, benchmark: &str, data: &DataSet, variant: &Variant, seed: u64) -> Result<CellResult> {
        if let Some(cell) = self.cached_cell(benchmark, data, variant, seed)? {
            return Ok(cell);
        }
        let config = variant.config(&self.profile.base, seed);
        let path = self.cell_path(benchmark, data, variant, seed, &config);
        eprintln!("cell {benchmark} {} seed {seed}: training {} steps", variant.label(), config.steps);
        let start = Instant::now();
        let run = self.train(benchmark, data, variant, seed)?;
        let train_seconds = start.elapsed().as_secs_f64();
        let start = Instant::now();
        let eval = self.eval(data, &run, "test", !variant.any_ssl())?;
        let eval_seconds = start.elapsed().as_secs_f64();
        let late_fusion =
            if variant.any_ssl() { None } else { Some(read_json(&run.join("eval-test-late-fusion.json"))?) };
        // Written by the run's first invocation (absent in runs begun by an earlier version).
        let plan = read_json::<sslcounter_train::StepPlan>(&run.join("schedule.json")).ok();
        let cell = CellResult {
            profile: self.profile.name.into(),
            benchmark: benchmark.into(),
            variant: *variant,
            seed,
            config_hash: config.hash(),
            config,
            eval,
            late_fusion,
            train_seconds,
            eval_seconds,
            backend: self.profile.backend.into(),
            data: data.real.clone(),
            data_hash: Some(data.hash.clone()),
            steps: plan.map(|p| StepCounts { total: p.total_steps, supervised: p.supervised_samples }),
            jobs: self.jobs,
        };
        write_file(&path, &serde_json::to_string_pretty(&cell)?)?;
        Ok(cell)
    }

    /// Evaluates a run's latest checkpoint on `split` (and the late-fusion baseline on it) and
    /// returns the model's evaluation.
    pub(crate) fn eval(
        &self,
        data: &DataSet,
        run: &Path,
        split: &str,
        late_fusion: bool,
    ) -> Result<Evaluation> {
        let (d, r) = (path_str(&data.dir)?, path_str(run)?);
        let mut args =
            vec!["eval", "--data", d, "--run", r, "--split", split, "--backend", self.profile.backend];
        if late_fusion {
            args.push("--late-fusion");
        }
        self.sslcounter(&args, true)?;
        read_json(&run.join(format!("eval-{split}.json")))
    }

    /// Trains (or, with `--resume`, finishes; a finished run is left as it is) the cell's run and
    /// returns its directory.
    fn train(&self, benchmark: &str, data: &DataSet, variant: &Variant, seed: u64) -> Result<PathBuf> {
        self.train_until(benchmark, data, variant, seed, None)
    }

    /// [`Context_::train`], stopping once `stop_after` steps are done when given. `data` is the
    /// benchmark's dataset as [`Context_::ensure_data`] (or [`Context_::dataset`] outside
    /// `--report-only`) returned it, so it is on disk already.
    pub(crate) fn train_until(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
        stop_after: Option<usize>,
    ) -> Result<PathBuf> {
        let config = variant.config(&self.profile.base, seed);
        let run = self.run_dir(benchmark, data, &config);
        std::fs::create_dir_all(run.parent().unwrap_or(&run))?;
        let key = Self::data_key(benchmark, data);
        let config_file = self.dir().join("runs").join(format!("{key}-{}.config.json", config.hash()));
        std::fs::write(&config_file, serde_json::to_string_pretty(&config)?)?;
        let (d, r, c) = (path_str(&data.dir)?, path_str(&run)?, path_str(&config_file)?);
        let stop = stop_after.map(|s| s.to_string());
        let mut args = vec![
            "train",
            "--data",
            d,
            "--out",
            r,
            "--config",
            c,
            "--resume",
            "--backend",
            self.profile.backend,
        ];
        if let Some(stop) = &stop {
            args.extend(["--stop-after", stop.as_str()]);
        }
        self.sslcounter(&args, true)?;
        Ok(run)
    }

    /// The constant baseline of a benchmark (all training labels), written beside the cells.
    /// A report-only run whose data was never generated here (a fresh clone) reads the one
    /// written beside the committed cells instead.
    fn constant(&self, benchmark: &str) -> Result<Evaluation> {
        let path = self.dir().join(format!("constant-{benchmark}.json"));
        let generated = self.data(benchmark).join("manifest.json").exists();
        if self.report_only && !generated && path.exists() {
            return read_json(&path);
        }
        let eval = self.constant_on(benchmark, sslcounter_data::Split::Test)?;
        if !self.check {
            write_file(&path, &serde_json::to_string_pretty(&eval)?)?;
        }
        Ok(eval)
    }

    /// The constant baseline (mean training count, all labels) evaluated on `split`.
    pub(crate) fn constant_on(&self, benchmark: &str, split: sslcounter_data::Split) -> Result<Evaluation> {
        let data = self.ensure_data(benchmark)?;
        let dataset = sslcounter_data::read_dataset(&data.dir)?;
        Ok(sslcounter_train::constant_baseline(&dataset, 1.0, 0, split)?)
    }
}

fn path_str(p: &Path) -> Result<&str> {
    p.to_str().with_context(|| format!("{} is not valid UTF-8", p.display()))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Writes through a temporary file and a rename, so that an interrupted run never leaves a
/// half-written cell that a later run would trust.
pub(crate) fn write_file(path: &Path, text: &str) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Mean and sample standard deviation (0 for a single value).
fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// Aggregated errors of one row over seeds.
#[derive(Debug, Clone, Serialize)]
struct Aggregate {
    seeds: usize,
    scene_mae: (f64, f64),
    scene_nae: (f64, f64),
    /// Mean signed error of the scene count (mean, sd over seeds).
    scene_bias: (f64, f64),
    /// Pearson r of predicted and true scene counts (mean, sd over the seeds where defined).
    scene_r: Option<(f64, f64)>,
    /// Per view: (MAE mean, sd), (NAE mean, sd).
    per_view: Vec<((f64, f64), (f64, f64))>,
    /// Scene MAE of each seed, for the paired comparisons of the claims.
    scene_mae_by_seed: BTreeMap<u64, f64>,
}

fn aggregate(evals: &[(u64, &Evaluation)]) -> Aggregate {
    let pick = |f: &dyn Fn(&Evaluation) -> f64| evals.iter().map(|(_, e)| f(e)).collect::<Vec<_>>();
    let views = evals.iter().map(|(_, e)| e.per_view.len()).min().unwrap_or(0);
    let per_view = (0..views)
        .map(|v| {
            let mae: Vec<f64> = evals.iter().map(|(_, e)| e.per_view[v].mae).collect();
            let nae: Vec<f64> = evals.iter().map(|(_, e)| e.per_view[v].nae).collect();
            (mean_sd(&mae), mean_sd(&nae))
        })
        .collect();
    let rs: Vec<f64> = evals.iter().filter_map(|(_, e)| e.scene.r).collect();
    Aggregate {
        seeds: evals.len(),
        scene_mae: mean_sd(&pick(&|e| e.scene.mae)),
        scene_nae: mean_sd(&pick(&|e| e.scene.nae)),
        scene_bias: mean_sd(&pick(&|e| e.scene.bias)),
        scene_r: (!rs.is_empty()).then(|| mean_sd(&rs)),
        per_view,
        scene_mae_by_seed: evals.iter().map(|(s, e)| (*s, e.scene.mae)).collect(),
    }
}

/// A paired comparison of two rows over the seeds both have: per seed, `worse - better` scene
/// MAE (positive: the claim's direction).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Paired {
    /// Seeds in both rows.
    n: usize,
    /// Mean of the paired differences.
    mean: f64,
    /// Its standard error, `sd / sqrt(n)` (NaN below two seeds).
    se: f64,
    /// Student-t 95 % interval of the mean (t with `n - 1` degrees of freedom).
    interval: (f64, f64),
}

impl Paired {
    fn of(better: &Aggregate, worse: &Aggregate) -> Self {
        let diffs: Vec<f64> = better
            .scene_mae_by_seed
            .iter()
            .filter_map(|(seed, b)| worse.scene_mae_by_seed.get(seed).map(|w| w - b))
            .collect();
        let n = diffs.len();
        let (mean, sd) = mean_sd(&diffs);
        if n < 2 {
            return Paired { n, mean, se: f64::NAN, interval: (f64::NAN, f64::NAN) };
        }
        let se = sd / (n as f64).sqrt();
        let half = t_quantile_975(n - 1) * se;
        Paired { n, mean, se, interval: (mean - half, mean + half) }
    }

    /// "supported" when the interval excludes zero in the claim's direction, "contradicted" when
    /// it excludes zero the other way, else "cannot tell".
    fn verdict(&self) -> &'static str {
        if self.n < 2 {
            "cannot tell (fewer than two paired seeds)"
        } else if self.interval.0 > 0.0 {
            "supported"
        } else if self.interval.1 < 0.0 {
            "contradicted"
        } else {
            "cannot tell"
        }
    }

    /// The smallest number of seeds at which the observed mean and spread would give an
    /// interval excluding zero (`t_{n-1} sd / sqrt(n) < |mean|`); `None` when the mean is 0 or
    /// more than 1000 would be needed.
    fn seeds_to_decide(&self) -> Option<usize> {
        if self.n < 2 || self.mean == 0.0 || !self.mean.is_finite() {
            return None;
        }
        let sd = self.se * (self.n as f64).sqrt();
        (2..=1000).find(|&n| t_quantile_975(n - 1) * sd / (n as f64).sqrt() < self.mean.abs())
    }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom.
fn t_quantile_975(df: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    StudentsT::new(0.0, 1.0, df as f64).map_or(f64::NAN, |t| t.inverse_cdf(0.975))
}

fn fmt_pm((m, s): (f64, f64), digits: usize, seeds: usize) -> String {
    if seeds > 1 {
        format!("{m:.digits$} ± {s:.digits$}")
    } else {
        format!("{m:.digits$}")
    }
}

/// How [`reproduce`] runs (the command line's `reproduce-tables` flags).
#[derive(Debug, Clone)]
pub struct Options {
    /// Only these tables (ids by prefix: `table1` .. `table6`, `figures`); empty for all.
    pub only: Vec<String>,
    /// The `sslcounter` binary that trains and evaluates.
    pub binary: Option<PathBuf>,
    /// Train nothing: report the cells on disk (missing ones show as "not run"), draw no figures
    /// (link those on disk).
    pub report_only: bool,
    /// With `report_only`: write nothing, and compare the report with the generated region of
    /// `docs/reproduction.md` (an out-of-date region is an error naming the file).
    pub check: bool,
    /// Real datasets by benchmark (`--data-root`).
    pub real_roots: BTreeMap<String, PathBuf>,
    /// Cells trained at once, each child on an equal share of the cores.
    pub jobs: usize,
    /// Train only the cells of these seeds (each one of the profile's); empty for all. Cells of
    /// other seeds already on disk are still reported.
    pub seeds: Vec<u64>,
}

/// Every table, no binary, training missing cells one at a time on the synthetic presets.
impl Default for Options {
    fn default() -> Self {
        Options {
            only: Vec::new(),
            binary: None,
            report_only: false,
            check: false,
            real_roots: BTreeMap::new(),
            jobs: 1,
            seeds: Vec::new(),
        }
    }
}

/// Runs the profile's cells (or `only`'s part of them) and writes the report (see [`Options`]).
pub fn reproduce(root: &Path, profile: &str, options: Options) -> Result<()> {
    let Options { only, binary, report_only, check, real_roots, jobs, seeds } = options;
    let started = Instant::now();
    let profile = Profile::named(profile)?;
    if check && !report_only {
        bail!("--check needs --report-only (a check trains nothing and writes nothing)");
    }
    if jobs == 0 {
        bail!("--jobs 0: at least one cell must train at a time");
    }
    if report_only && !seeds.is_empty() {
        bail!("--seeds chooses the cells to train; --report-only trains none");
    }
    if let Some(s) = seeds.iter().find(|s| !profile.seeds.contains(s)) {
        bail!("--seeds {s}: the {} profile's seeds are {:?}", profile.name, profile.seeds);
    }
    let train_seed = |seed: u64| seeds.is_empty() || seeds.contains(&seed);
    let ctx = Context_ { root: root.to_path_buf(), profile, binary, report_only, check, real_roots, jobs };
    let mut datasets: BTreeMap<String, DataSet> = BTreeMap::new();
    let wanted = |id: &str| only.is_empty() || only.iter().any(|o| id.starts_with(o.as_str()));
    let selected: Vec<Table> = tables().into_iter().filter(|t| wanted(t.id)).collect();
    if selected.is_empty() && !wanted("figures") {
        bail!("--only {only:?} selects nothing (table1 .. table6, figures)");
    }
    if check && !ctx.report_in_docs(selected.len()) {
        bail!(
            "--check compares the generated region of {REGION_DOC}, which only the full report of \
             the synthetic `cpu` profile writes (--profile cpu, no --only, no --data-root)"
        );
    }
    let mut cells: BTreeMap<(String, String, u64), CellResult> = BTreeMap::new();
    let mut constants: BTreeMap<String, Evaluation> = BTreeMap::new();
    // The cells to train, in the tables' order (each once).
    let mut todo: Vec<(String, Variant, u64)> = Vec::new();
    let mut seen: BTreeSet<(String, String, u64)> = BTreeSet::new();
    for table in &selected {
        for r in &table.rows {
            let variant = match r.source {
                Source::Constant => {
                    if !constants.contains_key(table.benchmark) {
                        constants.insert(table.benchmark.into(), ctx.constant(table.benchmark)?);
                    }
                    continue;
                }
                Source::Run(v) | Source::LateFusion(v) => v,
            };
            if !datasets.contains_key(table.benchmark) {
                datasets.insert(table.benchmark.into(), ctx.dataset(table.benchmark)?);
            }
            let data = &datasets[table.benchmark];
            for &seed in &ctx.profile.seeds {
                let key = (table.benchmark.to_string(), variant.label(), seed);
                if !seen.insert(key.clone()) {
                    continue;
                }
                match ctx.cached_cell(table.benchmark, data, &variant, seed)? {
                    Some(cell) => {
                        cells.insert(key, cell);
                    }
                    None if report_only || !train_seed(seed) => {}
                    None => todo.push((table.benchmark.to_string(), variant, seed)),
                }
            }
        }
    }
    // Each cell writes its result as it finishes, so an error loses none that finished.
    let trained = jobs::run_all(&todo, jobs, |(benchmark, variant, seed)| {
        ctx.cell(benchmark, &datasets[benchmark.as_str()], variant, *seed)
    });
    let ran = trained.iter().filter(|r| matches!(r, Some(Ok(_)))).count();
    for ((benchmark, variant, seed), result) in todo.iter().zip(trained) {
        match result {
            Some(Ok(cell)) => {
                cells.insert((benchmark.clone(), variant.label(), *seed), cell);
            }
            Some(Err(e)) => return Err(e),
            None => {}
        }
    }
    // The figures come from the first seed's runs: drawn only when that seed trains.
    let figure_seed = ctx.profile.seeds.first().is_some_and(|&s| train_seed(s));
    let figures = match (wanted("figures"), report_only || !figure_seed) {
        (false, _) => Vec::new(),
        (true, true) => existing_figures(&ctx.dir().join("figures"))?,
        (true, false) => make_figures(&ctx)?,
    };
    write_report(&ctx, &selected, &cells, &constants, &figures, ran, started.elapsed().as_secs_f64())
}

/// The benchmarks the figures are drawn for.
const FIGURE_BENCHMARKS: [&str; 2] = ["citystreet", "pets"];

/// The PNGs already under `figures/<benchmark>/` (what a report-only run links to), sorted.
fn existing_figures(out: &Path) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for benchmark in FIGURE_BENCHMARKS {
        let dir = out.join(benchmark);
        if !dir.is_dir() {
            continue;
        }
        for entry in std::fs::read_dir(&dir).with_context(|| format!("listing {}", dir.display()))? {
            let p = entry?.path();
            if p.extension().is_some_and(|e| e == "png") {
                found.push(p);
            }
        }
    }
    found.sort();
    Ok(found)
}

/// The qualitative figures: rendering panels and bird's-eye comparisons (paper Figures 2 and
/// 3) for the first test frame of `citystreet` and `pets`, from seed 0's 100 % runs.
fn make_figures(ctx: &Context_) -> Result<Vec<PathBuf>> {
    let out = ctx.dir().join("figures");
    for benchmark in FIGURE_BENCHMARKS {
        let seed = ctx.profile.seeds.first().copied().unwrap_or(0);
        let ssl = Variant::ssl(1.0, false);
        let base = Variant::no_ssl(1.0);
        let data = ctx.dataset(benchmark)?;
        ctx.cell(benchmark, &data, &ssl, seed)?;
        ctx.cell(benchmark, &data, &base, seed)?;
        // A committed cell whose run directory is gone (another machine, a cleaned checkout) is
        // trained again for its figure; a run that is there is only checked.
        eprintln!("figures {benchmark}: the seed {seed} runs of {} and {}", ssl.label(), base.label());
        let ssl_run = ctx.train(benchmark, &data, &ssl, seed)?;
        let base_run = ctx.train(benchmark, &data, &base, seed)?;
        let bench_out = out.join(benchmark);
        let stride = ctx.profile.render_stride.to_string();
        ctx.sslcounter(
            &[
                "render",
                "--data",
                path_str(&data.dir)?,
                "--run",
                path_str(&ssl_run)?,
                "--baseline",
                path_str(&base_run)?,
                "--view",
                "0",
                "--stride",
                &stride,
                "--out",
                path_str(&bench_out)?,
                "--backend",
                ctx.profile.backend,
            ],
            false,
        )?;
    }
    existing_figures(&out)
}

/// The generated region of a markdown file, between these two lines.
const REGION_BEGIN: &str = "<!-- reproduce-tables cpu: begin (written by `cargo xtask reproduce-tables`) -->";
const REGION_END: &str = "<!-- reproduce-tables cpu: end -->";

/// The markdown file, relative to the repository root, whose generated region shows the full
/// report of the synthetic `cpu` profile.
const REGION_DOC: &str = "docs/reproduction.md";

/// What makes the report's links (relative to `results/cpu/`) relative to [`REGION_DOC`].
const REGION_LINK_PREFIX: &str = "../results/cpu/";

/// `text` (the contents of the markdown file `doc`, named in errors) with the region between
/// [`REGION_BEGIN`] and [`REGION_END`] replaced by the report `md`: its title dropped, headings
/// two levels down, and its links to `figures/` prefixed with `prefix`, which makes them
/// relative to `doc` (`"../results/cpu/"` for a file in `docs/`). `None` when `text` has no
/// markers.
fn with_generated_region(doc: &Path, text: &str, md: &str, prefix: &str) -> Result<Option<String>> {
    let (Some(begin), Some(end)) = (text.find(REGION_BEGIN), text.find(REGION_END)) else {
        return Ok(None);
    };
    if end < begin {
        bail!("{}: `{REGION_END}` comes before `{REGION_BEGIN}`", doc.display());
    }
    let mut region = String::new();
    for line in md.lines().skip_while(|l| l.starts_with("# ") || l.is_empty()) {
        let line = match line.strip_prefix("## ") {
            Some(heading) => format!("#### {heading}"),
            None => line.replace("](figures/", &format!("]({prefix}figures/")),
        };
        region.push_str(&line);
        region.push('\n');
    }
    Ok(Some(format!("{}{REGION_BEGIN}\n\n{region}\n{}", &text[..begin], &text[end..])))
}

/// Replaces the generated region of the markdown file `doc` with the report `md` (see
/// [`with_generated_region`]). A file that is missing or has no markers is left as it is.
fn update_generated_region(doc: &Path, md: &str, prefix: &str) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(doc) else {
        return Ok(());
    };
    match with_generated_region(doc, &text, md, prefix)? {
        Some(updated) => write_file(doc, &updated),
        None => {
            eprintln!("{}: no generated region, not updated", doc.display());
            Ok(())
        }
    }
}

/// Checks, writing nothing, that the generated region of `doc` holds what
/// [`update_generated_region`] would write for the report `md`; an error naming the file when
/// it does not, or when the file or its markers are missing.
fn check_generated_region(doc: &Path, md: &str, prefix: &str) -> Result<()> {
    let text = std::fs::read_to_string(doc).with_context(|| format!("reading {}", doc.display()))?;
    let Some(expected) = with_generated_region(doc, &text, md, prefix)? else {
        bail!("{}: no generated region (`{REGION_BEGIN}` ... `{REGION_END}`)", doc.display());
    };
    if expected != text {
        bail!(
            "{}: the generated region differs from the report of the cells on disk; run `cargo \
             xtask reproduce-tables --profile cpu --report-only` and commit the result",
            doc.display()
        );
    }
    Ok(())
}

fn write_report(
    ctx: &Context_,
    tables: &[Table],
    cells: &BTreeMap<(String, String, u64), CellResult>,
    constants: &BTreeMap<String, Evaluation>,
    figures: &[PathBuf],
    ran: usize,
    seconds: f64,
) -> Result<()> {
    let p = &ctx.profile;
    let lookup = |benchmark: &str, source: &Source| -> Option<Aggregate> {
        match source {
            Source::Constant => constants.get(benchmark).map(|e| aggregate(&[(0, e)])),
            Source::Run(v) | Source::LateFusion(v) => {
                let evals: Vec<(u64, &Evaluation)> = p
                    .seeds
                    .iter()
                    .filter_map(|s| cells.get(&(benchmark.to_string(), v.label(), *s)))
                    .filter_map(|c| match source {
                        Source::LateFusion(_) => c.late_fusion.as_ref().map(|e| (c.seed, e)),
                        _ => Some((c.seed, &c.eval)),
                    })
                    .collect();
                (!evals.is_empty()).then(|| aggregate(&evals))
            }
        }
    };
    let mut md = String::new();
    // From +0.0: an empty float sum is -0.0, which would print as "-0 s".
    let train_total: f64 = cells.values().fold(0.0, |t, c| t + c.train_seconds + c.eval_seconds);
    let data_text = if ctx.real_roots.is_empty() {
        format!("Synthetic presets at size `{}`", p.size)
    } else {
        let real: Vec<String> = ctx
            .real_roots
            .iter()
            .map(|(b, root)| format!("`{b}` the real dataset at `{}`", root.display()))
            .collect();
        format!(
            "Data: {} (imported with `sslcounter import` at the image width and density grids of \
             the synthetic size `{}`); other benchmarks: their synthetic presets at that size; \
             throughout",
            real.join(", "),
            p.size
        )
    };
    let paper_text = if ctx.real_roots.is_empty() {
        "ours come from the synthetic presets that imitate them, so compare directions, not values"
    } else {
        "on real data ours differ from them in model size, training length and image resolution"
    };
    md.push_str(&format!(
        "# Reproduction: profile `{}`\n\n{data_text}, model `{}`, {} steps per run, seeds {:?}, \
         backend `{}`. Every number is the test split's, as mean ± standard deviation over the seeds \
         (no ± with one seed). Self-supervised runs make the supervised-only run's {} supervised \
         updates (same labeled frames, order and rays per seed) and their unlabeled steps besides. \
         Bias is the mean signed error of the scene count (predicted - true), r Pearson's \
         correlation of predicted and true scene counts over the test frames. Paper columns are the numbers the paper reports **on the real datasets**; \
         {paper_text}.\n\n",
        p.name,
        p.base.model,
        p.base.steps,
        p.seeds,
        p.backend,
        p.base.steps,
    ));
    // When, how long and on which machine: in tables.md only, so that the generated region of
    // the docs is the same for the same cells (what `--check` compares).
    let stamp_at = md.len();
    let most_jobs = cells.values().map(|c| c.jobs).max().unwrap_or(1);
    let overlap = if most_jobs > 1 {
        format!(" (up to {most_jobs} cells trained at once, so these times overlap)")
    } else {
        String::new()
    };
    let stamp = format!(
        "Written {}. This invocation trained {ran} new cells and took {seconds:.0} s; the {} cells \
         used took {train_total:.0} s of training and evaluation in all{overlap}. Machine: {}.\n\n",
        utc_now(),
        cells.len(),
        machine()
    );
    let mut json_tables = Vec::new();
    for t in tables {
        let source =
            if ctx.real_roots.contains_key(t.benchmark) { " (real data)" } else { " (synthetic stand-in)" };
        md.push_str(&format!("## {}{source}\n\n", t.title));
        let views = if t.per_view {
            t.rows
                .iter()
                .filter_map(|r| lookup(t.benchmark, &r.source))
                .map(|a| a.per_view.len())
                .max()
                .unwrap_or(0)
        } else {
            0
        };
        let mut header = "| method | scene MAE | scene NAE | bias | r |".to_string();
        for v in 0..views {
            header.push_str(&format!(" C{} MAE/NAE |", v + 1));
        }
        header.push_str(" paper (real data) MAE/NAE |\n");
        md.push_str(&header);
        md.push_str(&format!("|---|---:|---:|---:|---:|{}---:|\n", "---:|".repeat(views)));
        let mut json_rows = Vec::new();
        for r in &t.rows {
            let agg = lookup(t.benchmark, &r.source);
            let paper = match r.paper {
                Some((mae, Some(nae))) => format!("{mae:.2}/{nae:.3}"),
                Some((mae, None)) => format!("{mae:.2}/-"),
                None => "-".into(),
            };
            match &agg {
                Some(a) => {
                    let r_text = a.scene_r.map_or("-".into(), |r| fmt_pm(r, 2, a.seeds));
                    let mut line = format!(
                        "| {} | {} | {} | {} | {r_text} |",
                        r.name,
                        fmt_pm(a.scene_mae, 2, a.seeds),
                        fmt_pm(a.scene_nae, 3, a.seeds),
                        fmt_pm(a.scene_bias, 2, a.seeds),
                    );
                    for v in 0..views {
                        match a.per_view.get(v) {
                            Some((mae, nae)) => line.push_str(&format!(" {:.2}/{:.3} |", mae.0, nae.0)),
                            None => line.push_str(" - |"),
                        }
                    }
                    line.push_str(&format!(" {paper} |\n"));
                    md.push_str(&line);
                }
                None => {
                    md.push_str(&format!("| {} | not run | | | |{} {paper} |\n", r.name, " |".repeat(views)))
                }
            }
            json_rows.push(serde_json::json!({ "method": r.name, "ours": agg, "paper_real_data": r.paper }));
        }
        md.push('\n');
        json_tables.push(
            serde_json::json!({ "id": t.id, "title": t.title, "benchmark": t.benchmark, "rows": json_rows }),
        );
    }
    md.push_str(&claims(&lookup));
    if !figures.is_empty() {
        md.push_str("## Figures\n\n");
        for f in figures {
            let rel = f.strip_prefix(ctx.dir()).unwrap_or(f);
            md.push_str(&format!("![{}]({})\n\n", rel.display(), rel.display()));
        }
    }
    let doc = ctx.root.join(REGION_DOC);
    if ctx.check {
        // `reproduce` refused a check of any other report.
        check_generated_region(&doc, &md, REGION_LINK_PREFIX)?;
        println!("{}: the generated region is up to date", doc.display());
        return Ok(());
    }
    let mut report = md.clone();
    report.insert_str(stamp_at, &stamp);
    let dir = ctx.dir();
    std::fs::create_dir_all(&dir)?;
    write_file(&dir.join("tables.md"), &report)?;
    if ctx.report_in_docs(tables.len()) {
        update_generated_region(&doc, &md, REGION_LINK_PREFIX)?;
    }
    let cells_json: Vec<&CellResult> = cells.values().collect();
    write_file(
        &dir.join("tables.json"),
        &serde_json::to_string_pretty(&serde_json::json!({
            "profile": p.name, "size": p.size, "model": p.base.model, "steps": p.base.steps,
            "seeds": p.seeds, "backend": p.backend, "machine": machine(),
            "tables": json_tables, "cells": cells_json, "constant": constants,
        }))?,
    )?;
    println!("wrote {} and tables.json", dir.join("tables.md").display());
    Ok(())
}

/// The claims section: each qualitative claim of the paper, the measured difference of scene
/// MAE (positive: the claim's direction) with its standard error, and a verdict.
fn claims(lookup: &dyn Fn(&str, &Source) -> Option<Aggregate>) -> String {
    use Source::Run;
    let v = Variant::no_ssl;
    let ssl = Variant::ssl;
    let t = Variant::terms;
    let mut list: Vec<(String, &str, Source, Source)> = Vec::new();
    for b in ["citystreet", "cvcs"] {
        for f in LABEL_FRACTIONS {
            let pct = (f * 100.0).round();
            list.push((
                format!("SSL beats no SSL at {pct} % labels ({b})"),
                b,
                Run(ssl(f, false)),
                Run(v(f)),
            ));
        }
        list.push((
            format!("SSL on validation too beats SSL on training only, 100 % ({b})"),
            b,
            Run(ssl(1.0, true)),
            Run(ssl(1.0, false)),
        ));
        list.push((
            format!("the depth term adds ({b}, 70 %)"),
            b,
            Run(t(0.7, true, false, false)),
            Run(v(0.7)),
        ));
        list.push((
            format!("the density term adds to depth ({b}, 70 %)"),
            b,
            Run(t(0.7, true, true, false)),
            Run(t(0.7, true, false, false)),
        ));
        list.push((
            format!("the colour term adds to depth + density ({b}, 70 %)"),
            b,
            Run(ssl(0.7, false)),
            Run(t(0.7, true, true, false)),
        ));
    }
    for b in ["pets", "citystreet", "cvcs"] {
        list.push((
            format!("SSLCounter beats the supervised-only model ({b}, 100 %)"),
            b,
            Run(ssl(1.0, false)),
            Run(v(1.0)),
        ));
    }
    let mut md = String::from(
        "## Claims\n\nFor each claim of the paper, paired by seed (the two runs of a seed share the \
         labeled frames, initial weights and supervised rays): the mean over seeds of the scene-MAE \
         difference in the claim's direction (positive: the claim's better method is better here), \
         its standard error, the Student-t 95 % interval (n - 1 degrees of freedom) and the verdict: \
         supported when the interval excludes zero in the claim's direction, contradicted when it \
         excludes zero the other way, else cannot tell. The last column is the number of seeds at \
         which the observed mean and spread would decide it.\n\n\
         | claim | seeds | difference | std. error | 95 % interval | verdict | seeds to decide |\n\
         |---|---:|---:|---:|---|---|---:|\n",
    );
    let num = |x: f64, digits: usize| if x.is_finite() { format!("{x:.digits$}") } else { "-".into() };
    for (name, b, better, worse) in list {
        match (lookup(b, &better), lookup(b, &worse)) {
            (Some(x), Some(y)) => {
                let p = Paired::of(&x, &y);
                let interval = if p.interval.0.is_finite() {
                    format!("[{:+.2}, {:+.2}]", p.interval.0, p.interval.1)
                } else {
                    "-".into()
                };
                let decide = match (p.verdict(), p.seeds_to_decide()) {
                    ("supported" | "contradicted", _) => "decided".into(),
                    (_, Some(n)) => n.to_string(),
                    (_, None) => "-".into(),
                };
                md.push_str(&format!(
                    "| {name} | {} | {:+.2} | {} | {interval} | {} | {decide} |\n",
                    p.n,
                    p.mean,
                    num(p.se, 2),
                    p.verdict()
                ));
            }
            _ => md.push_str(&format!("| {name} | | | | | not run (select its tables) | |\n")),
        }
    }
    md.push('\n');
    md
}

/// The CPU model and core count, from `/proc/cpuinfo` where there is one.
pub(crate) fn machine() -> String {
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{}, {cpus} threads", cpu_model())
}

/// This machine's CPU model from `/proc/cpuinfo` ("unknown CPU" elsewhere).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn data_roots_are_benchmark_equals_directory() {
        let here = env!("CARGO_MANIFEST_DIR");
        let roots = parse_data_roots(&[format!("CityStreet={here}"), format!("pets={here}")]).unwrap();
        assert_eq!(roots.keys().collect::<Vec<_>>(), ["citystreet", "pets"]);
        assert_eq!(roots["citystreet"], PathBuf::from(here));
        for (bad, needle) in [
            (here.to_string(), "expected BENCHMARK=DIR"),
            (format!("mall={here}"), "unknown benchmark 'mall'"),
            ("cvcs=/no/such/dir".to_string(), "is not a directory"),
        ] {
            let err = parse_data_roots(&[bad]).unwrap_err().to_string();
            assert!(err.contains(needle), "{err}");
        }
        let twice = parse_data_roots(&[format!("cvcs={here}"), format!("cvcs={here}")]).unwrap_err();
        assert!(twice.to_string().contains("given twice"), "{twice}");
    }

    #[test]
    fn an_import_from_another_root_is_not_reused() {
        let manifest = serde_json::json!({"source": "CityStreet layout at /data/CityStreet"});
        let dir = Path::new("results/cpu-real/data/citystreet-real");
        check_import_source(&manifest, Path::new("/data/CityStreet"), dir).unwrap();
        let err = check_import_source(&manifest, Path::new("/other/CityStreet"), dir).unwrap_err();
        assert!(err.to_string().contains("holds an earlier import"), "{err}");
        let synthetic = serde_json::json!({"source": "sslcounter synthetic generator: preset cvcs"});
        assert!(check_import_source(&synthetic, Path::new("/data/CityStreet"), dir).is_err());
    }

    /// A finished cell of `variant` on `benchmark` with `seed`, on data of `data_hash`, whose
    /// test predictions are `truth + offset` (so its scene MAE is `|offset|`).
    fn fake_cell(benchmark: &str, variant: &Variant, seed: u64, data_hash: &str, offset: f64) -> CellResult {
        let profile = Profile::named("cpu").unwrap();
        let config = variant.config(&profile.base, seed);
        let pairs: Vec<(f64, f64)> =
            (0..6).map(|i| (20.0 + 3.0 * i as f64 + offset, 20.0 + 3.0 * i as f64)).collect();
        let eval = Evaluation::new(pairs.clone(), &[pairs]);
        CellResult {
            profile: "cpu".into(),
            benchmark: benchmark.into(),
            variant: *variant,
            seed,
            config_hash: config.hash(),
            config,
            late_fusion: (!variant.any_ssl()).then(|| eval.clone()),
            eval,
            train_seconds: 1.0,
            eval_seconds: 1.0,
            backend: "ndarray".into(),
            data: None,
            data_hash: Some(data_hash.into()),
            steps: Some(StepCounts { total: 10, supervised: 10 }),
            jobs: 1,
        }
    }

    #[test]
    fn real_data_cells_are_named_and_matched_apart_from_synthetic_ones() {
        let hash = fnv1a(b"synthetic manifest");
        let synthetic = DataSet { dir: PathBuf::from("d"), hash: hash.clone(), real: None };
        let real = RealData { root: PathBuf::from("/data/CityStreet"), manifest_hash: fnv1a(b"manifest") };
        let imported =
            DataSet { dir: PathBuf::from("d"), hash: fnv1a(b"manifest"), real: Some(real.clone()) };
        assert_eq!(Context_::data_key("citystreet", &synthetic), format!("citystreet-{}", &hash[..8]));
        assert_eq!(Context_::data_key("citystreet", &imported), format!("citystreet-{}", real.tag()));
        assert_eq!(real.tag(), format!("real-{}", &fnv1a(b"manifest")[..8]));
        assert_ne!(fnv1a(b"manifest"), fnv1a(b"manifesu"));

        let cell = fake_cell("citystreet", &Variant::no_ssl(1.0), 0, &hash, 1.0);
        let text = serde_json::to_string(&CellResult { data: Some(real.clone()), ..cell.clone() }).unwrap();
        let back: CellResult = serde_json::from_str(&text).unwrap();
        assert_eq!(back.data, Some(real));
        // A cell of an earlier version (no data hash) reads, and is never taken for current data.
        let mut old: serde_json::Value = serde_json::to_value(&cell).unwrap();
        old.as_object_mut().unwrap().remove("data_hash");
        old.as_object_mut().unwrap().remove("steps");
        let old: CellResult = serde_json::from_value(old).unwrap();
        assert_eq!(old.data_hash, None);
    }

    #[test]
    fn paired_intervals_and_verdicts() {
        let mk = |values: &[(u64, f64)]| Aggregate {
            seeds: values.len(),
            scene_mae: (0.0, 0.0),
            scene_nae: (0.0, 0.0),
            scene_bias: (0.0, 0.0),
            scene_r: None,
            per_view: vec![],
            scene_mae_by_seed: values.iter().copied().collect(),
        };
        // Differences 1.0, 1.2, 1.4 (seed 9 is in one row only and is not paired): mean 1.2,
        // sd 0.2, se 0.2 / sqrt(3); t(0.975, 2) = 4.303, so the interval is [0.70, 1.70].
        let better = mk(&[(0, 1.0), (1, 1.0), (2, 1.0), (9, 5.0)]);
        let worse = mk(&[(0, 2.0), (1, 2.2), (2, 2.4)]);
        let p = Paired::of(&better, &worse);
        assert_eq!(p.n, 3);
        assert!((p.mean - 1.2).abs() < 1e-12);
        assert!((p.se - 0.2 / 3f64.sqrt()).abs() < 1e-12);
        assert!((t_quantile_975(2) - 4.302_652_7).abs() < 1e-5);
        assert!((p.interval.0 - (1.2 - 4.302_652_7 * 0.2 / 3f64.sqrt())).abs() < 1e-5);
        assert_eq!(p.verdict(), "supported");
        // Differences 1, 2, 3: the same sign, but at n = 3 the interval [-0.48, 4.48] holds zero
        // (two standard errors would have called it).
        let wide = Paired::of(&better, &mk(&[(0, 2.0), (1, 3.0), (2, 4.0)]));
        assert_eq!(wide.verdict(), "cannot tell");
        assert!(wide.mean > 2.0 * wide.se);
        assert_eq!(Paired::of(&worse, &better).verdict(), "contradicted");
        // Same means, larger spread: cannot tell, and the seeds it would take.
        let noisy = mk(&[(0, 0.0), (1, 5.0), (2, 1.0)]);
        let q = Paired::of(&better, &noisy);
        assert_eq!(q.verdict(), "cannot tell");
        let n = q.seeds_to_decide().unwrap();
        let sd = q.se * 3f64.sqrt();
        assert!(t_quantile_975(n - 1) * sd / (n as f64).sqrt() < q.mean.abs());
        assert!(t_quantile_975(n - 2) * sd / ((n - 1) as f64).sqrt() >= q.mean.abs());
        assert_eq!(
            Paired::of(&mk(&[(0, 1.0)]), &mk(&[(0, 2.0)])).verdict(),
            "cannot tell (fewer than two paired seeds)"
        );
        // The normal limit.
        assert!((t_quantile_975(100_000) - 1.959_964).abs() < 1e-4);
    }

    #[test]
    fn report_only_needs_no_binary_and_trains_nothing() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("results/cpu");
        let hash = fnv1a(b"pets twins");
        let ctx = Context_ {
            root: tmp.path().to_path_buf(),
            profile: Profile::named("cpu").unwrap(),
            binary: None,
            report_only: true,
            check: false,
            real_roots: BTreeMap::new(),
            jobs: 1,
        };
        let data = DataSet { dir: ctx.data("pets"), hash: hash.clone(), real: None };
        let (base, ssl) = (Variant::no_ssl(1.0), Variant::ssl(1.0, false));
        let mut written = 0;
        for seed in ctx.profile.seeds.clone() {
            for (variant, offset) in [(base, 2.0 + seed as f64 * 0.1), (ssl, 1.0)] {
                let cell = fake_cell("pets", &variant, seed, &hash, offset);
                let path = ctx.cell_path("pets", &data, &variant, seed, &cell.config);
                write_file(&path, &serde_json::to_string(&cell).unwrap()).unwrap();
                written += 1;
            }
        }
        // A cell of other twins (another data hash) is not used, and not retrained.
        let other = DataSet { dir: ctx.data("pets"), hash: fnv1a(b"old twins"), real: None };
        let stale = fake_cell("pets", &base, 0, &other.hash, 9.0);
        write_file(
            &ctx.cell_path("pets", &other, &base, 0, &stale.config),
            &serde_json::to_string(&stale).unwrap(),
        )
        .unwrap();
        // Without the constant, the data or its recorded identity, the binary would be needed.
        let table1 = ["table1".to_string()];
        let report = Options { only: table1.to_vec(), report_only: true, ..Options::default() };
        let err = reproduce(tmp.path(), "cpu", report.clone()).unwrap_err();
        assert!(err.to_string().contains("--report-only was given no --binary"), "{err:#}");
        assert!(!dir.join("tables.md").exists());

        let constant = fake_cell("pets", &base, 0, &hash, 5.0).eval;
        write_file(&dir.join("constant-pets.json"), &serde_json::to_string(&constant).unwrap()).unwrap();
        let identity = DataIdentity {
            benchmark: "pets".into(),
            size: "small".into(),
            manifest_hash: hash,
            count_stats: serde_json::Value::Null,
        };
        write_file(&ctx.identity_path("pets"), &serde_json::to_string(&identity).unwrap()).unwrap();
        let figure = dir.join("figures/pets/birds-eye.png");
        std::fs::create_dir_all(figure.parent().unwrap()).unwrap();
        std::fs::write(&figure, b"png").unwrap();
        // A seed outside the profile's is refused before anything runs, and so are seeds with a
        // report that trains nothing.
        let err = reproduce(tmp.path(), "cpu", Options { seeds: vec![0], ..report.clone() }).unwrap_err();
        assert!(err.to_string().contains("--report-only trains none"), "{err:#}");
        let train = Options { report_only: false, ..report.clone() };
        let err = reproduce(tmp.path(), "cpu", Options { seeds: vec![7], ..train }).unwrap_err();
        assert!(
            err.to_string().contains("--seeds 7: the cpu profile's seeds are [0, 1, 2, 3, 4]"),
            "{err:#}"
        );
        assert!(!dir.join("tables.md").exists());
        // A check compares the docs' region, which only the full report fills: refused, unwritten.
        let err = reproduce(tmp.path(), "cpu", Options { check: true, ..report.clone() }).unwrap_err();
        assert!(err.to_string().contains("--check compares the generated region"), "{err:#}");
        assert!(!dir.join("tables.md").exists());
        reproduce(tmp.path(), "cpu", report).unwrap();
        let tables = std::fs::read_to_string(dir.join("tables.md")).unwrap();
        assert!(tables.contains("Table 1: PETS2009"), "{tables}");
        assert!(tables.contains("trained 0 new cells"), "{tables}");
        assert!(!dir.join("runs").exists() && !dir.join("data").exists());
        // The supervised-only row: MAE 2.2 on average over the 5 seeds; bias as signed; r = 1.
        assert!(
            tables.contains("| no SSL (supervised only, CountFormer-style) | 2.20 ± 0.16 | "),
            "{tables}"
        );
        // The claim is paired over 5 seeds: differences 1.0 .. 1.4, supported.
        let claim =
            tables.lines().find(|l| l.contains("SSLCounter beats the supervised-only model (pets")).unwrap();
        assert!(claim.contains("| 5 | +1.20 |") && claim.contains("| supported |"), "{claim}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("tables.json")).unwrap()).unwrap();
        assert_eq!(json["cells"].as_array().unwrap().len(), written, "the other twins' cell is left out");
    }

    #[test]
    fn the_generated_region_is_replaced_and_the_rest_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let doc = tmp.path().join("reproduction.md");
        std::fs::write(&doc, format!("intro\n{REGION_BEGIN}\nold tables\n{REGION_END}\nafter\n")).unwrap();
        let md = "# Reproduction: profile `cpu`\n\nMeasured.\n\n## Table 1\n\n![figures/pets/a.png](figures/pets/a.png)\n";
        update_generated_region(&doc, md, "../results/cpu/").unwrap();
        let text = std::fs::read_to_string(&doc).unwrap();
        assert_eq!(
            text,
            format!(
                "intro\n{REGION_BEGIN}\n\nMeasured.\n\n#### Table 1\n\n\
                 ![figures/pets/a.png](../results/cpu/figures/pets/a.png)\n\n{REGION_END}\nafter\n"
            )
        );
        // Idempotent, and a file without markers is left alone.
        update_generated_region(&doc, md, "../results/cpu/").unwrap();
        assert_eq!(std::fs::read_to_string(&doc).unwrap(), text);
        std::fs::write(&doc, "no markers\n").unwrap();
        update_generated_region(&doc, md, "../results/cpu/").unwrap();
        assert_eq!(std::fs::read_to_string(&doc).unwrap(), "no markers\n");
    }

    #[test]
    fn the_check_passes_on_an_up_to_date_region_and_names_the_file_otherwise() {
        let tmp = tempfile::tempdir().unwrap();
        let doc = tmp.path().join("reproduction.md");
        let name = doc.display().to_string();
        let md = "# Reproduction: profile `cpu`\n\nMeasured.\n\n## Table 1\n\n![figures/pets/a.png](figures/pets/a.png)\n";
        let stale = format!("intro\n{REGION_BEGIN}\nold tables\n{REGION_END}\nafter\n");
        std::fs::write(&doc, &stale).unwrap();
        // Different: an error naming the file, and the file is not touched.
        let err = check_generated_region(&doc, md, "../results/cpu/").unwrap_err().to_string();
        assert!(err.contains(&name) && err.contains("differs"), "{err}");
        assert_eq!(std::fs::read_to_string(&doc).unwrap(), stale);
        // Equal: what the update writes passes the check.
        update_generated_region(&doc, md, "../results/cpu/").unwrap();
        check_generated_region(&doc, md, "../results/cpu/").unwrap();
        // Another report, or links relative to another place, differ again.
        let more = format!("{md}\nOne more line.\n");
        let err = check_generated_region(&doc, &more, "../results/cpu/").unwrap_err().to_string();
        assert!(err.contains(&name), "{err}");
        assert!(check_generated_region(&doc, md, "results/cpu/").is_err());
        // A file without the markers, or no file, fails too, named.
        std::fs::write(&doc, "no markers\n").unwrap();
        let err = check_generated_region(&doc, md, "../results/cpu/").unwrap_err().to_string();
        assert!(err.contains(&name) && err.contains("no generated region"), "{err}");
        let missing = tmp.path().join("missing.md");
        let err = format!("{:#}", check_generated_region(&missing, md, "../results/cpu/").unwrap_err());
        assert!(err.contains("missing.md"), "{err}");
    }
}
