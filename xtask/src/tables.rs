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
//! section) and `tables.json`, `constant-<benchmark>.json`, and `figures/*.png`.
//!
//! Data: each benchmark's synthetic preset at the profile's size, or, with `--data-root
//! BENCHMARK=DIR`, the real dataset in its released layout, imported once with `sslcounter
//! import` (at the preset's image width and density grids, the validation split of the `full`
//! preset held out). A reproduction with any real data writes to `results/<profile>-real/`, and
//! its cells carry the imported manifest's hash in their name and content, so they are never
//! confused with synthetic cells or with cells of another copy of the data.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sslcounter_render::bench::utc_now;
use sslcounter_train::{config::fnv1a_hex as fnv1a, Evaluation, TrainConfig};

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
            // Small presets and model, three seeds: meant for about two hours on 2 CPU cores, measured
            // at about six (a `cvcs` cell takes 11-12 min; see the README).
            "cpu" => Profile {
                name: "cpu",
                size: "small",
                base: TrainConfig {
                    steps: 120,
                    warmup_steps: 12,
                    checkpoint_every: 40,
                    ..TrainConfig::small()
                },
                seeds: vec![0, 1, 2],
                release: true,
                backend: "ndarray",
                features: &[],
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
pub struct Variant {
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
    const fn no_ssl(fraction: f64) -> Self {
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

    /// The base config with this variant and `seed` applied.
    fn config(&self, base: &TrainConfig, seed: u64) -> TrainConfig {
        let mut c = base.clone();
        c.labeled_fraction = self.fraction;
        c.seed = seed;
        if !self.any_ssl() {
            return c.without_ssl();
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
    let labels_table = |id, title: &str, benchmark, paper: [(f64, f64); 5]| Table {
        id,
        title: title.into(),
        benchmark,
        per_view: false,
        rows: vec![
            row("70 %, no SSL", Run(v(0.7)), Some((paper[0].0, Some(paper[0].1)))),
            row("70 %, SSL on training", Run(Variant::ssl(0.7, false)), Some((paper[1].0, Some(paper[1].1)))),
            row("70 %, SSL on training + validation", Run(Variant::ssl(0.7, true)), None),
            row("100 %, no SSL", Run(v(1.0)), Some((paper[2].0, Some(paper[2].1)))),
            row(
                "100 %, SSL on training",
                Run(Variant::ssl(1.0, false)),
                Some((paper[3].0, Some(paper[3].1))),
            ),
            row(
                "100 %, SSL on training + validation",
                Run(Variant::ssl(1.0, true)),
                Some((paper[4].0, Some(paper[4].1))),
            ),
        ],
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

/// The dataset a benchmark's cells use: its directory and, for real data, what it is.
struct DataSet {
    dir: PathBuf,
    real: Option<RealData>,
}

struct Context_ {
    root: PathBuf,
    profile: Profile,
    /// The `sslcounter` binary; `None` in a report-only run given no `--binary`, which then
    /// fails with a clear message wherever the binary would be needed (missing synthetic data).
    binary: Option<PathBuf>,
    /// Train nothing: cells that are not on disk (or are stale) stay "not run".
    report_only: bool,
    /// Real datasets by benchmark (`--data-root`); the others use the synthetic presets.
    real_roots: BTreeMap<String, PathBuf>,
}

impl Context_ {
    /// `results/<profile>/`, or `results/<profile>-real/` when any benchmark is real data (so a
    /// reproduction on real datasets never mixes with the committed synthetic one).
    fn dir(&self) -> PathBuf {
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
    /// `<benchmark>` or, on real data, `<benchmark>-real-<manifest hash>`.
    fn data_key(benchmark: &str, data: &DataSet) -> String {
        match &data.real {
            Some(real) => format!("{benchmark}-{}", real.tag()),
            None => benchmark.to_string(),
        }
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

    fn sslcounter(&self, args: &[&str]) -> Result<()> {
        let Some(binary) = &self.binary else {
            bail!(
                "`sslcounter {}` is needed, but --report-only was given no --binary (pass one, or \
                 run without --report-only)",
                args.join(" ")
            );
        };
        let status = Command::new(binary)
            .args(args)
            .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()))
            .status()
            .with_context(|| format!("running {}", binary.display()))?;
        if !status.success() {
            bail!("`sslcounter {}` failed ({status})", args.join(" "));
        }
        Ok(())
    }

    /// The benchmark's dataset without generating a synthetic preset (a real one is imported
    /// now: its identity is the imported manifest's hash).
    fn dataset(&self, benchmark: &str) -> Result<DataSet> {
        if self.real_roots.contains_key(benchmark) {
            self.ensure_data(benchmark)
        } else {
            Ok(DataSet { dir: self.data(benchmark), real: None })
        }
    }

    /// The benchmark's dataset, generated (synthetic preset) or imported (`--data-root`) on
    /// first use.
    fn ensure_data(&self, benchmark: &str) -> Result<DataSet> {
        let dir = self.data(benchmark);
        let manifest = dir.join("manifest.json");
        let real_root = self.real_roots.get(benchmark);
        if !manifest.exists() {
            if dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
            }
            let d = path_str(&dir)?;
            match real_root {
                None => self.sslcounter(&[
                    "synth",
                    "--preset",
                    benchmark,
                    "--size",
                    self.profile.size,
                    "--seed",
                    "0",
                    "--out",
                    d,
                ])?,
                Some(root) => {
                    eprintln!("importing {benchmark} from {} into {d}", root.display());
                    let val = real_val_count(benchmark).to_string();
                    self.sslcounter(&[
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
                    ])?
                }
            }
        }
        let real = match real_root {
            None => None,
            Some(root) => {
                let bytes =
                    std::fs::read(&manifest).with_context(|| format!("reading {}", manifest.display()))?;
                let value: serde_json::Value = serde_json::from_slice(&bytes)
                    .with_context(|| format!("parsing {}", manifest.display()))?;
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
                Some(RealData { root: root.clone(), manifest_hash: fnv1a(&bytes) })
            }
        };
        Ok(DataSet { dir, real })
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
        Ok((cell.config_hash == config.hash() && cell.data == data.real).then_some(cell))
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
        let (d, r) = (path_str(&data.dir)?, path_str(&run)?);
        let start = Instant::now();
        let mut args =
            vec!["eval", "--data", d, "--run", r, "--split", "test", "--backend", self.profile.backend];
        if !variant.any_ssl() {
            args.push("--late-fusion");
        }
        self.sslcounter(&args)?;
        let eval_seconds = start.elapsed().as_secs_f64();
        let eval: Evaluation = read_json(&run.join("eval-test.json"))?;
        let late_fusion =
            if variant.any_ssl() { None } else { Some(read_json(&run.join("eval-test-late-fusion.json"))?) };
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
        };
        write_file(&path, &serde_json::to_string_pretty(&cell)?)?;
        Ok(cell)
    }

    /// Trains (or, with `--resume`, finishes; a finished run is left as it is) the cell's run and
    /// returns its directory.
    fn train(&self, benchmark: &str, data: &DataSet, variant: &Variant, seed: u64) -> Result<PathBuf> {
        let config = variant.config(&self.profile.base, seed);
        // Generates the synthetic preset on first use (real data was imported, and its manifest
        // read, by `dataset`, so it is not read again for every cell).
        if data.real.is_none() {
            self.ensure_data(benchmark)?;
        }
        let run = self.run_dir(benchmark, data, &config);
        std::fs::create_dir_all(run.parent().unwrap_or(&run))?;
        let key = Self::data_key(benchmark, data);
        let config_file = self.dir().join("runs").join(format!("{key}-{}.config.json", config.hash()));
        std::fs::write(&config_file, serde_json::to_string_pretty(&config)?)?;
        let (d, r, c) = (path_str(&data.dir)?, path_str(&run)?, path_str(&config_file)?);
        self.sslcounter(&[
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
        ])?;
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
        let data = self.ensure_data(benchmark)?;
        let dataset = sslcounter_data::read_dataset(&data.dir)?;
        let eval = sslcounter_train::constant_baseline(&dataset, 1.0, 0, sslcounter_data::Split::Test)?;
        write_file(&path, &serde_json::to_string_pretty(&eval)?)?;
        Ok(eval)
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
fn write_file(path: &Path, text: &str) -> Result<()> {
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
    /// Per view: (MAE mean, sd), (NAE mean, sd).
    per_view: Vec<((f64, f64), (f64, f64))>,
    scene_mae_values: Vec<f64>,
}

fn aggregate(evals: &[&Evaluation]) -> Aggregate {
    let pick = |f: &dyn Fn(&Evaluation) -> f64| evals.iter().map(|e| f(e)).collect::<Vec<_>>();
    let views = evals.iter().map(|e| e.per_view.len()).min().unwrap_or(0);
    let per_view = (0..views)
        .map(|v| {
            let mae: Vec<f64> = evals.iter().map(|e| e.per_view[v].mae).collect();
            let nae: Vec<f64> = evals.iter().map(|e| e.per_view[v].nae).collect();
            (mean_sd(&mae), mean_sd(&nae))
        })
        .collect();
    let scene_mae_values = pick(&|e| e.scene.mae);
    Aggregate {
        seeds: evals.len(),
        scene_mae: mean_sd(&scene_mae_values),
        scene_nae: mean_sd(&pick(&|e| e.scene.nae)),
        per_view,
        scene_mae_values,
    }
}

fn fmt_pm((m, s): (f64, f64), digits: usize, seeds: usize) -> String {
    if seeds > 1 {
        format!("{m:.digits$} ± {s:.digits$}")
    } else {
        format!("{m:.digits$}")
    }
}

/// Runs the profile's cells (or `only`'s part of them) and writes the report.
///
/// With `report_only`, nothing is trained: the report is written from the cells already on disk
/// (missing ones show as "not run"), and no figures are drawn (the report links those on disk).
pub fn reproduce(
    root: &Path,
    profile: &str,
    only: &[String],
    binary: Option<PathBuf>,
    report_only: bool,
    real_roots: BTreeMap<String, PathBuf>,
) -> Result<()> {
    let started = Instant::now();
    let profile = Profile::named(profile)?;
    let ctx = Context_ { root: root.to_path_buf(), profile, binary, report_only, real_roots };
    let mut datasets: BTreeMap<String, DataSet> = BTreeMap::new();
    let wanted = |id: &str| only.is_empty() || only.iter().any(|o| id.starts_with(o.as_str()));
    let selected: Vec<Table> = tables().into_iter().filter(|t| wanted(t.id)).collect();
    if selected.is_empty() && !wanted("figures") {
        bail!("--only {only:?} selects nothing (table1 .. table6, figures)");
    }
    let mut cells: BTreeMap<(String, String, u64), CellResult> = BTreeMap::new();
    let mut constants: BTreeMap<String, Evaluation> = BTreeMap::new();
    let mut ran = 0usize;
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
                if cells.contains_key(&key) {
                    continue;
                }
                let cell = match ctx.cached_cell(table.benchmark, data, &variant, seed)? {
                    Some(cell) => cell,
                    None if report_only => continue,
                    None => {
                        ran += 1;
                        ctx.cell(table.benchmark, data, &variant, seed)?
                    }
                };
                cells.insert(key, cell);
            }
        }
    }
    let figures = match (wanted("figures"), report_only) {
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
        ctx.sslcounter(&[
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
        ])?;
    }
    existing_figures(&out)
}

/// The README's generated region, between these two lines.
const README_BEGIN: &str = "<!-- reproduce-tables cpu: begin (written by `cargo xtask reproduce-tables`) -->";
const README_END: &str = "<!-- reproduce-tables cpu: end -->";

/// Replaces the region between [`README_BEGIN`] and [`README_END`] of `readme` with the report
/// `md` (its title dropped, headings two levels down, links made relative to the README by
/// `prefix`). A README without the markers is left as it is.
fn update_readme(readme: &Path, md: &str, prefix: &str) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(readme) else {
        return Ok(());
    };
    let (Some(begin), Some(end)) = (text.find(README_BEGIN), text.find(README_END)) else {
        eprintln!("{}: no generated region, not updated", readme.display());
        return Ok(());
    };
    if end < begin {
        bail!("{}: `{README_END}` comes before `{README_BEGIN}`", readme.display());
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
    let updated = format!("{}{README_BEGIN}\n\n{region}\n{}", &text[..begin], &text[end..]);
    write_file(readme, &updated)
}

/// Whether a difference `a - b` of means (positive: `b` is better) is supported at about two
/// standard errors.
fn verdict(better: &Aggregate, worse: &Aggregate) -> (f64, f64, &'static str) {
    let diff = worse.scene_mae.0 - better.scene_mae.0;
    let n = better.seeds.min(worse.seeds);
    if n < 2 {
        return (diff, f64::NAN, "cannot tell (one seed)");
    }
    let se = (better.scene_mae.1.powi(2) / better.seeds as f64
        + worse.scene_mae.1.powi(2) / worse.seeds as f64)
        .sqrt();
    let v = if diff > 2.0 * se {
        "supported"
    } else if diff < -2.0 * se {
        "not supported (the opposite holds)"
    } else {
        "cannot tell at this number of seeds"
    };
    (diff, se, v)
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
            Source::Constant => constants.get(benchmark).map(|e| aggregate(&[e])),
            Source::Run(v) | Source::LateFusion(v) => {
                let evals: Vec<&Evaluation> = p
                    .seeds
                    .iter()
                    .filter_map(|s| cells.get(&(benchmark.to_string(), v.label(), *s)))
                    .filter_map(|c| match source {
                        Source::LateFusion(_) => c.late_fusion.as_ref(),
                        _ => Some(&c.eval),
                    })
                    .collect();
                (!evals.is_empty()).then(|| aggregate(&evals))
            }
        }
    };
    let mut md = String::new();
    let train_total: f64 = cells.values().map(|c| c.train_seconds + c.eval_seconds).sum();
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
         (no ± with one seed). Paper columns are the numbers the paper reports **on the real datasets**; \
         {paper_text}.\n\n\
         Written {}. This invocation trained {ran} new cells and took {seconds:.0} s; the {} cells \
         used took {train_total:.0} s of training and evaluation in all. Machine: {}.\n\n",
        p.name,
        p.base.model,
        p.base.steps,
        p.seeds,
        p.backend,
        utc_now(),
        cells.len(),
        machine()
    ));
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
        let mut header = "| method | scene MAE | scene NAE |".to_string();
        for v in 0..views {
            header.push_str(&format!(" C{} MAE/NAE |", v + 1));
        }
        header.push_str(" paper (real data) MAE/NAE |\n");
        md.push_str(&header);
        md.push_str(&format!("|---|---:|---:|{}---:|\n", "---:|".repeat(views)));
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
                    let mut line = format!(
                        "| {} | {} | {} |",
                        r.name,
                        fmt_pm(a.scene_mae, 2, a.seeds),
                        fmt_pm(a.scene_nae, 3, a.seeds)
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
                None => md.push_str(&format!("| {} | not run | |{} {paper} |\n", r.name, " |".repeat(views))),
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
    let dir = ctx.dir();
    std::fs::create_dir_all(&dir)?;
    write_file(&dir.join("tables.md"), &md)?;
    // The README shows the committed synthetic `cpu` run; a partial (`--only`) or real-data
    // report leaves it alone.
    if p.name == "cpu" && ctx.real_roots.is_empty() && tables.len() == self::tables().len() {
        update_readme(&ctx.root.join("README.md"), &md, "results/cpu/")?;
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
        list.push((format!("SSL beats no SSL at 70 % labels ({b})"), b, Run(ssl(0.7, false)), Run(v(0.7))));
        list.push((format!("SSL beats no SSL at 100 % labels ({b})"), b, Run(ssl(1.0, false)), Run(v(1.0))));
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
        "## Claims\n\nFor each claim of the paper: the scene-MAE difference in the claim's direction \
         (positive means the claim's better method is better here), its standard error over seeds, \
         and whether this run supports it (difference beyond two standard errors).\n\n\
         | claim | difference | std. error | verdict |\n|---|---:|---:|---|\n",
    );
    for (name, b, better, worse) in list {
        match (lookup(b, &better), lookup(b, &worse)) {
            (Some(x), Some(y)) => {
                let (diff, se, verdict) = verdict(&x, &y);
                let se = if se.is_finite() { format!("{se:.2}") } else { "-".into() };
                md.push_str(&format!("| {name} | {diff:+.2} | {se} | {verdict} |\n"));
            }
            _ => md.push_str(&format!("| {name} | | | not run (select its tables) |\n")),
        }
    }
    md.push('\n');
    md
}

/// The CPU model and core count, from `/proc/cpuinfo` where there is one.
fn machine() -> String {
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

    #[test]
    fn real_data_cells_are_named_and_matched_apart_from_synthetic_ones() {
        let synthetic = DataSet { dir: PathBuf::from("d"), real: None };
        let real = RealData { root: PathBuf::from("/data/CityStreet"), manifest_hash: fnv1a(b"manifest") };
        let imported = DataSet { dir: PathBuf::from("d"), real: Some(real.clone()) };
        assert_eq!(Context_::data_key("citystreet", &synthetic), "citystreet");
        assert_eq!(Context_::data_key("citystreet", &imported), format!("citystreet-{}", real.tag()));
        assert_eq!(real.tag(), format!("real-{}", &fnv1a(b"manifest")[..8]));
        assert_ne!(fnv1a(b"manifest"), fnv1a(b"manifesu"));

        // Cells written before real data existed carry no `data` and stay synthetic cells.
        let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/cpu/cells");
        let any = std::fs::read_dir(&committed).unwrap().next().unwrap().unwrap().path();
        let cell: CellResult = serde_json::from_str(&std::fs::read_to_string(&any).unwrap()).unwrap();
        assert_eq!(cell.data, synthetic.real);
        let text = serde_json::to_string(&CellResult { data: Some(real.clone()), ..cell }).unwrap();
        let back: CellResult = serde_json::from_str(&text).unwrap();
        assert_eq!(back.data, Some(real));
    }

    #[test]
    fn report_only_needs_no_binary_and_trains_nothing() {
        let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/cpu");
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("results/cpu");
        std::fs::create_dir_all(dir.join("cells")).unwrap();
        let mut stale = None;
        for entry in std::fs::read_dir(committed.join("cells")).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_str().unwrap().to_string();
            let mut text = std::fs::read_to_string(&path).unwrap();
            // One pets cell goes stale: a report-only run must not retrain it.
            if stale.is_none() && name.starts_with("pets-") {
                let mut cell: serde_json::Value = serde_json::from_str(&text).unwrap();
                cell["config_hash"] = "stale".into();
                text = cell.to_string();
                stale = Some(name.clone());
            }
            std::fs::write(dir.join("cells").join(name), text).unwrap();
        }
        assert!(stale.is_some(), "no committed pets cells");
        // Without the pets constant and without data, the binary would be needed: a clear error.
        let table1 = ["table1".to_string()];
        let err = reproduce(tmp.path(), "cpu", &table1, None, true, BTreeMap::new()).unwrap_err();
        assert!(err.to_string().contains("--report-only was given no --binary"), "{err:#}");
        assert!(!dir.join("tables.md").exists());

        for benchmark in ["pets", "citystreet", "cvcs"] {
            let name = format!("constant-{benchmark}.json");
            std::fs::copy(committed.join(&name), dir.join(&name)).unwrap();
        }
        let figure = dir.join("figures/pets/birds-eye.png");
        std::fs::create_dir_all(figure.parent().unwrap()).unwrap();
        std::fs::write(&figure, b"png").unwrap();
        reproduce(tmp.path(), "cpu", &[], None, true, BTreeMap::new()).unwrap();
        let tables = std::fs::read_to_string(dir.join("tables.md")).unwrap();
        assert!(tables.contains("Table 1: PETS2009") && tables.contains("Table 6"), "{tables}");
        assert!(tables.contains("trained 0 new cells"), "{tables}");
        assert!(tables.contains("(figures/pets/birds-eye.png)"), "{tables}");
        assert!(!dir.join("runs").exists() && !dir.join("data").exists());
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("tables.json")).unwrap()).unwrap();
        let used = json["cells"].as_array().unwrap().len();
        assert_eq!(
            used + 1,
            std::fs::read_dir(dir.join("cells")).unwrap().count(),
            "the stale cell is left out"
        );
    }

    #[test]
    fn the_readme_region_is_replaced_and_the_rest_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let readme = tmp.path().join("README.md");
        std::fs::write(&readme, format!("intro\n{README_BEGIN}\nold tables\n{README_END}\nafter\n")).unwrap();
        let md = "# Reproduction: profile `cpu`\n\nMeasured.\n\n## Table 1\n\n![figures/pets/a.png](figures/pets/a.png)\n";
        update_readme(&readme, md, "results/cpu/").unwrap();
        let text = std::fs::read_to_string(&readme).unwrap();
        assert_eq!(
            text,
            format!(
                "intro\n{README_BEGIN}\n\nMeasured.\n\n#### Table 1\n\n\
                 ![figures/pets/a.png](results/cpu/figures/pets/a.png)\n\n{README_END}\nafter\n"
            )
        );
        // Idempotent, and a README without markers is left alone.
        update_readme(&readme, md, "results/cpu/").unwrap();
        assert_eq!(std::fs::read_to_string(&readme).unwrap(), text);
        std::fs::write(&readme, "no markers\n").unwrap();
        update_readme(&readme, md, "results/cpu/").unwrap();
        assert_eq!(std::fs::read_to_string(&readme).unwrap(), "no markers\n");
    }
}
