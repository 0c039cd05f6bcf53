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
//!
//! One concept per file: [`profile`], [`spec`] (the tables), [`cells`], [`stats`] and
//! [`report`].

mod cells;
mod profile;
mod report;
mod spec;
mod stats;
#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Deserialize;
use sslcounter_train::Evaluation;

use crate::jobs;
pub(crate) use cells::*;
pub(crate) use profile::*;
pub(crate) use report::*;
pub(crate) use spec::*;

pub(crate) fn path_str(p: &Path) -> Result<&str> {
    p.to_str().with_context(|| format!("{} is not valid UTF-8", p.display()))
}

pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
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

/// A cell's key: benchmark, variant label, seed.
type CellKey = (String, String, u64);

/// What the selected tables need: each benchmark's constant baseline and dataset, the cells
/// already on disk, and the cells to train (in the tables' order, each once).
struct Needed {
    datasets: BTreeMap<String, DataSet>,
    cells: BTreeMap<CellKey, CellResult>,
    constants: BTreeMap<String, Evaluation>,
    todo: Vec<(String, Variant, u64)>,
}

/// The [`Needed`] of `selected`; a missing cell is to train when `train_seed` takes its seed
/// (and the run is not `--report-only`).
fn needed(ctx: &Context_, selected: &[Table], train_seed: &dyn Fn(u64) -> bool) -> Result<Needed> {
    let mut need = Needed {
        datasets: BTreeMap::new(),
        cells: BTreeMap::new(),
        constants: BTreeMap::new(),
        todo: Vec::new(),
    };
    let mut seen: BTreeSet<CellKey> = BTreeSet::new();
    for table in selected {
        for r in &table.rows {
            let variant = match r.source {
                Source::Constant => {
                    if !need.constants.contains_key(table.benchmark) {
                        need.constants.insert(table.benchmark.into(), ctx.constant(table.benchmark)?);
                    }
                    continue;
                }
                Source::Run(v) | Source::LateFusion(v) => v,
            };
            if !need.datasets.contains_key(table.benchmark) {
                need.datasets.insert(table.benchmark.into(), ctx.dataset(table.benchmark)?);
            }
            let data = &need.datasets[table.benchmark];
            for &seed in &ctx.profile.seeds {
                let key = (table.benchmark.to_string(), variant.label(), seed);
                if !seen.insert(key.clone()) {
                    continue;
                }
                match ctx.cached_cell(table.benchmark, data, &variant, seed)? {
                    Some(cell) => {
                        need.cells.insert(key, cell);
                    }
                    None if ctx.report_only || !train_seed(seed) => {}
                    None => need.todo.push((table.benchmark.to_string(), variant, seed)),
                }
            }
        }
    }
    Ok(need)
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
    let Needed { datasets, mut cells, constants, todo } = needed(&ctx, &selected, &train_seed)?;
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
