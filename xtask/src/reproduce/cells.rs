//! Cells (one trained and evaluated run each) and the context that trains, caches and reads
//! them: data sets, real-data imports, constant baselines.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use sslcounter_data::{Preset, Size, SynthConfig, GENERATOR};
use sslcounter_train::{config::fnv1a_hex as fnv1a, Evaluation, TrainConfig};

use super::profile::{Profile, Variant};
use super::spec::tables;
use super::{path_str, read_json, write_file};
use crate::jobs;

/// One finished cell: a trained variant on a benchmark with a seed, and its test evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct CellResult {
    pub(crate) profile: String,
    pub(crate) benchmark: String,
    pub(crate) variant: Variant,
    pub(crate) seed: u64,
    pub(crate) config_hash: String,
    pub(crate) config: TrainConfig,
    /// Test-split evaluation of the trained model.
    pub(crate) eval: Evaluation,
    /// Test-split evaluation of the late-fusion baseline on this run (supervised-only cells).
    pub(crate) late_fusion: Option<Evaluation>,
    /// Seconds of training: as the run's last checkpoint records them (summed over the
    /// invocations that trained it, so a resumed cell counts its earlier part too), else (older
    /// binaries) the wall time of the invocation that finished it.
    pub(crate) train_seconds: f64,
    pub(crate) eval_seconds: f64,
    pub(crate) backend: String,
    /// The real dataset the cell was trained and evaluated on; absent for the synthetic preset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) data: Option<RealData>,
    /// The FNV-1a hash of the dataset's manifest (synthetic or imported): a cell is reused only
    /// on the very data it was computed on (absent in cells of earlier versions: never reused).
    #[serde(default)]
    pub(crate) data_hash: Option<String>,
    /// Optimiser steps the run made, and how many of them were supervised (on labeled frames).
    #[serde(default)]
    pub(crate) steps: Option<StepCounts>,
    /// Cells the invocation trained at once (`--jobs`): with more than one, `train_seconds` is
    /// this cell's wall time while it shared the machine (1 in cells of earlier versions).
    #[serde(default = "one_job")]
    pub(crate) jobs: usize,
}

/// `jobs` of a cell written before `--jobs` existed.
pub(crate) const fn one_job() -> usize {
    1
}

/// A run's optimiser steps, and how many of them were on labeled frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct StepCounts {
    pub(crate) total: usize,
    pub(crate) supervised: usize,
}

/// A real benchmark imported for a reproduction (`--data-root BENCHMARK=DIR`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct RealData {
    /// The released layout's root directory.
    pub(crate) root: PathBuf,
    /// FNV-1a of the imported `manifest.json`: cameras, splits and every frame's labels, so a
    /// cell is reused only on the very data it was computed on.
    pub(crate) manifest_hash: String,
}

impl RealData {
    /// The tag that keeps this data's cells and runs apart from the synthetic preset's.
    pub(crate) fn tag(&self) -> String {
        format!("real-{}", &self.manifest_hash[..8])
    }
}

/// The validation frames (CityStreet, PETS2009) or scenes (CVCS) held out of a real
/// benchmark's training split on import: those of the `full` synthetic presets, which follow
/// the paper's splits (the released datasets define no validation split).
pub(crate) fn real_val_count(benchmark: &str) -> usize {
    match benchmark {
        "pets" => 105,
        "cvcs" => 3,
        _ => 30,
    }
}

/// Refuses an earlier import in `dir` that came from another root than `root` (the loaders
/// record `<dataset> layout at <root>` as the manifest's `source`), rather than reusing it
/// under the new root's name.
pub(crate) fn check_import_source(manifest: &serde_json::Value, root: &Path, dir: &Path) -> Result<()> {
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
    pub(crate) real: Option<RealData>,
}

/// What a synthetic benchmark's generated data was, recorded beside the cells
/// (`data-<benchmark>.json`, committed) so that a report on a fresh clone knows which cells
/// belong to the current twins without generating them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct DataIdentity {
    pub(crate) benchmark: String,
    pub(crate) size: String,
    pub(crate) manifest_hash: String,
    /// The splits' count distributions, as the manifest records them.
    pub(crate) count_stats: serde_json::Value,
    /// The generator configuration the twin was made from ([`SynthConfig::preset`] of the
    /// benchmark at the profile's size, seed 0, as JSON); null in a record written before it
    /// was kept, which no preset matches. A preset that changes makes the record stale, so
    /// its cells are not used on twins the code no longer generates.
    #[serde(default)]
    pub(crate) generator: serde_json::Value,
}

pub(crate) struct Context_ {
    pub(crate) root: PathBuf,
    pub(crate) profile: Profile,
    /// The `sslcounter` binary; `None` in a report-only run given no `--binary`, which then
    /// fails with a clear message wherever the binary would be needed (missing synthetic data).
    pub(crate) binary: Option<PathBuf>,
    /// Train nothing: cells that are not on disk (or are stale) stay "not run".
    pub(crate) report_only: bool,
    /// With `report_only`: write nothing (no report, no constant baseline, no data identity, no
    /// data), and compare the generated region of [`REGION_DOC`] with the report instead.
    pub(crate) check: bool,
    /// Real datasets by benchmark (`--data-root`); the others use the synthetic presets.
    pub(crate) real_roots: BTreeMap<String, PathBuf>,
    /// Cells trained at once (`--jobs`, at least 1).
    pub(crate) jobs: usize,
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
    pub(crate) fn report_in_docs(&self, selected: usize) -> bool {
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
    pub(crate) fn data(&self, benchmark: &str) -> PathBuf {
        let name = if self.real_roots.contains_key(benchmark) {
            format!("{benchmark}-real")
        } else {
            benchmark.to_string()
        };
        self.dir().join("data").join(name)
    }
    /// `<benchmark>-<manifest hash>` or, on real data, `<benchmark>-real-<manifest hash>`.
    pub(crate) fn data_key(benchmark: &str, data: &DataSet) -> String {
        match &data.real {
            Some(real) => format!("{benchmark}-{}", real.tag()),
            None => format!("{benchmark}-{}", &data.hash[..data.hash.len().min(8)]),
        }
    }
    pub(crate) fn identity_path(&self, benchmark: &str) -> PathBuf {
        self.dir().join(format!("data-{benchmark}.json"))
    }
    pub(crate) fn run_dir(&self, benchmark: &str, data: &DataSet, config: &TrainConfig) -> PathBuf {
        self.dir().join("runs").join(format!("{}-{}", Self::data_key(benchmark, data), config.hash()))
    }
    pub(crate) fn cell_path(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
        config: &TrainConfig,
    ) -> PathBuf {
        self.cell_file(benchmark, data, variant, seed, &config.hash())
    }

    /// The cell file named by the first eight digits of `config_hash`.
    fn cell_file(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
        config_hash: &str,
    ) -> PathBuf {
        let key = Self::data_key(benchmark, data);
        self.dir().join("cells").join(format!("{key}-{}-s{seed}-{}.json", variant.label(), &config_hash[..8]))
    }

    /// Runs `sslcounter args`. `in_cell`: a cell's training or evaluation, which with `--jobs`
    /// above 1 runs beside other cells and is limited to its share of the cores (data
    /// generation and figures run alone and keep them all).
    pub(crate) fn sslcounter(&self, args: &[&str], in_cell: bool) -> Result<()> {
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
    pub(crate) fn dataset(&self, benchmark: &str) -> Result<DataSet> {
        let dir = self.data(benchmark);
        if !self.reads_records(benchmark)? {
            return self.ensure_data(benchmark);
        }
        // A report on a fresh clone (or beside a stale twin it cannot regenerate): the recorded
        // identity of the twins the cells were made on, if the current preset still makes them.
        let hash = match self.current_record(benchmark)? {
            Some(identity) => identity.manifest_hash,
            None => {
                let record = self.identity_path(benchmark);
                if record.exists() {
                    eprintln!(
                        "{}: recorded for another `{benchmark}` preset than the current one (or with \
                         no generator configuration); its cells are not used",
                        record.display()
                    );
                }
                String::new()
            }
        };
        Ok(DataSet { dir, hash, real: None })
    }

    /// The benchmark's recorded identity if it names the generator configuration of the
    /// current preset.
    fn current_record(&self, benchmark: &str) -> Result<Option<DataIdentity>> {
        let current = self.preset_config(benchmark)?;
        Ok(self.recorded_identity(benchmark)?.filter(|id| id.generator == current))
    }

    /// Whether a report reads the benchmark's recorded identity and constant instead of its
    /// data: a report-only run on synthetic data with no usable twin here (none, or a stale one
    /// and no binary to generate it again).
    fn reads_records(&self, benchmark: &str) -> Result<bool> {
        if !self.report_only || self.real_roots.contains_key(benchmark) {
            return Ok(false);
        }
        if !self.data(benchmark).join("manifest.json").exists() {
            return Ok(true);
        }
        Ok(self.binary.is_none() && self.stale_twin(benchmark)?.is_some())
    }

    /// Why the synthetic twin generated here cannot stand for the current preset's, if it
    /// cannot: its record is missing, has no generator configuration or another one than the
    /// current preset's, or names another manifest. `None` for real data and where no twin is.
    fn stale_twin(&self, benchmark: &str) -> Result<Option<String>> {
        let manifest = self.data(benchmark).join("manifest.json");
        if self.real_roots.contains_key(benchmark) || !manifest.exists() {
            return Ok(None);
        }
        self.stale_reason(benchmark, &fnv1a(&read_bytes(&manifest)?))
    }

    /// [`Self::stale_twin`] for a twin whose manifest hashes to `manifest_hash`.
    fn stale_reason(&self, benchmark: &str, manifest_hash: &str) -> Result<Option<String>> {
        let record = self.identity_path(benchmark);
        let Some(identity) = self.recorded_identity(benchmark)? else {
            return Ok(Some(format!("not recorded in {}", record.display())));
        };
        if identity.generator.is_null() {
            return Ok(Some(format!("{} records no generator configuration", record.display())));
        }
        if identity.generator != self.preset_config(benchmark)? {
            return Ok(Some(format!(
                "{} records another `{benchmark}` preset than the current one",
                record.display()
            )));
        }
        if manifest_hash != identity.manifest_hash {
            return Ok(Some(format!(
                "its manifest's hash is {manifest_hash}, not the {} that {} records",
                identity.manifest_hash,
                record.display()
            )));
        }
        Ok(None)
    }

    /// The recorded identity of the benchmark's synthetic twin (`data-<benchmark>.json`), if any.
    fn recorded_identity(&self, benchmark: &str) -> Result<Option<DataIdentity>> {
        let path = self.identity_path(benchmark);
        if path.exists() {
            Ok(Some(read_json(&path)?))
        } else {
            Ok(None)
        }
    }

    /// The generator configuration of the benchmark's synthetic twin at this profile's size, as
    /// `sslcounter synth --preset BENCHMARK --size SIZE --seed 0` makes it, as JSON.
    pub(crate) fn preset_config(&self, benchmark: &str) -> Result<serde_json::Value> {
        let preset: Preset = benchmark.parse()?;
        let size: Size = self.profile.size.parse()?;
        Ok(serde_json::to_value(SynthConfig::preset(preset, size, 0))?)
    }

    /// Checks that the twin the binary just wrote in `dir` came from this xtask's preset (its
    /// [`GENERATOR`] file), so that the recorded generator is the one that made the data: a
    /// binary built from another checkout may make another preset. A twin that fails is removed.
    pub(crate) fn check_generator(&self, benchmark: &str, dir: &Path) -> Result<()> {
        let file = dir.join(GENERATOR);
        let binary = self.binary.as_deref().map_or_else(|| "sslcounter".into(), |b| b.display().to_string());
        // Compared as JSON values: exact for the f64 fields because serde_json's
        // `float_roundtrip` (enabled by sslcounter-data) parses what it wrote back to the same bits.
        let problem = if !file.exists() {
            Some(format!("{binary} wrote no {GENERATOR} (it is older than this xtask)"))
        } else if read_json::<serde_json::Value>(&file)? != self.preset_config(benchmark)? {
            Some(format!(
                "{binary} made it from another configuration than this xtask's `{benchmark}` preset"
            ))
        } else {
            None
        };
        if let Some(problem) = problem {
            std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
            bail!(
                "{}: {problem}; removed it: build the binary from this checkout \
                 (`cargo build --release -p sslcounter`) or leave out --binary",
                dir.display()
            );
        }
        Ok(())
    }

    /// The benchmark's dataset, generated (synthetic preset) or imported (`--data-root`) on
    /// first use.
    pub(crate) fn ensure_data(&self, benchmark: &str) -> Result<DataSet> {
        let dir = self.data(benchmark);
        let manifest = dir.join("manifest.json");
        let real_root = self.real_roots.get(benchmark);
        // The manifest is read once (tens of MB): for the staleness check and the identity.
        let mut read = if real_root.is_none() && manifest.exists() {
            let bytes = read_bytes(&manifest)?;
            let hash = fnv1a(&bytes);
            Some((bytes, hash))
        } else {
            None
        };
        let stale = match &read {
            Some((_, hash)) => self.stale_reason(benchmark, hash)?,
            None => None,
        };
        if let Some(reason) = stale {
            if self.check {
                bail!(
                    "{}: {reason}, and --check generates nothing: run the report once without --check",
                    dir.display()
                );
            }
            if self.binary.is_none() {
                bail!(
                    "{}: {reason}; generating it again needs an `sslcounter` binary (--binary)",
                    dir.display()
                );
            }
            eprintln!("{}: {reason}; generating it again", dir.display());
            std::fs::remove_dir_all(&dir).with_context(|| format!("clearing {}", dir.display()))?;
            read = None;
        }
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
                None => {
                    let size = self.profile.size;
                    let args = ["synth", "--preset", benchmark, "--size", size, "--seed", "0", "--out", d];
                    self.sslcounter(&args, false)?;
                    self.check_generator(benchmark, &dir)?;
                }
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
        let (bytes, hash) = match read {
            Some(read) => read,
            None => {
                let bytes = read_bytes(&manifest)?;
                let hash = fnv1a(&bytes);
                (bytes, hash)
            }
        };
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", manifest.display()))?;
        let real = match real_root {
            None => {
                let identity = DataIdentity {
                    benchmark: benchmark.into(),
                    size: self.profile.size.into(),
                    manifest_hash: hash.clone(),
                    count_stats: value["count_stats"].clone(),
                    generator: self.preset_config(benchmark)?,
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
    pub(crate) fn cached_cell(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
    ) -> Result<Option<CellResult>> {
        let config = variant.config(&self.profile.base, seed);
        let path = self.cell_path(benchmark, data, variant, seed, &config);
        // A cell written before the config hash was canonical carries the legacy hash.
        let legacy = self.cell_file(benchmark, data, variant, seed, &config.legacy_hash());
        let found = if path.exists() {
            path.clone()
        } else if legacy.exists() {
            legacy
        } else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(&found).with_context(|| format!("reading {}", found.display()))?;
        let mut cell: CellResult =
            serde_json::from_str(&text).with_context(|| format!("{}: not a cell result", found.display()))?;
        let same_data = cell.data == data.real && cell.data_hash.as_deref() == Some(data.hash.as_str());
        if !(config.is_named_by(&cell.config_hash) && same_data) {
            return Ok(None);
        }
        if found != path {
            // Renamed to the canonical hash, unless this invocation writes nothing.
            cell.config_hash = config.hash();
            if !self.check {
                write_file(&path, &serde_json::to_string_pretty(&cell)?)?;
                std::fs::remove_file(&found).with_context(|| format!("removing {}", found.display()))?;
            }
        }
        Ok(Some(cell))
    }

    /// Runs (or reads back) one cell.
    pub(crate) fn cell(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
    ) -> Result<CellResult> {
        if let Some(cell) = self.cached_cell(benchmark, data, variant, seed)? {
            return Ok(cell);
        }
        let config = variant.config(&self.profile.base, seed);
        let path = self.cell_path(benchmark, data, variant, seed, &config);
        eprintln!("cell {benchmark} {} seed {seed}: training {} steps", variant.label(), config.steps);
        let start = Instant::now();
        let run = self.train(benchmark, data, variant, seed)?;
        let train_seconds = recorded_train_seconds(&run).unwrap_or_else(|| start.elapsed().as_secs_f64());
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
    pub(crate) fn train(
        &self,
        benchmark: &str,
        data: &DataSet,
        variant: &Variant,
        seed: u64,
    ) -> Result<PathBuf> {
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
        // A cell begun before the hash was canonical continues in its directory, renamed.
        let legacy = self.dir().join("runs").join(format!("{key}-{}", config.legacy_hash()));
        if legacy.is_dir() && !run.exists() {
            std::fs::rename(&legacy, &run)
                .with_context(|| format!("renaming {} to {}", legacy.display(), run.display()))?;
        }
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
    pub(crate) fn constant(&self, benchmark: &str) -> Result<Evaluation> {
        let path = self.dir().join(format!("constant-{benchmark}.json"));
        let real = self.real_roots.contains_key(benchmark);
        let from_file = if real {
            self.report_only && !self.data(benchmark).join("manifest.json").exists()
        } else {
            self.reads_records(benchmark)?
        };
        if from_file && path.exists() {
            if !real && self.current_record(benchmark)?.is_none() {
                bail!(
                    "{}: computed on twins that {} does not record as the current `{benchmark}` \
                     preset's; give --binary to generate them and compute it again",
                    path.display(),
                    self.identity_path(benchmark).display()
                );
            }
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

/// The bytes of `path`, with an error that names it.
fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// The training seconds that the last checkpoint of `run` records (`train_seconds` in its
/// `timing.json`, summed by `sslcounter train` over the invocations that made it); `None` when
/// there is no checkpoint or it records none (binaries from before it did, or a run resumed from
/// such a checkpoint).
pub(crate) fn recorded_train_seconds(run: &Path) -> Option<f64> {
    use sslcounter_train::trainer::{checkpoint_train_seconds, latest_checkpoint_in};
    let (_, last) = latest_checkpoint_in(&run.join("checkpoints")).ok()??;
    checkpoint_train_seconds(&last).ok()?.filter(|s| *s > 0.0)
}
