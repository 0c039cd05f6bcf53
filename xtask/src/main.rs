//! Project tasks, run as `cargo xtask <task>` (an alias in `.cargo/config.toml`).
//!
//! - `bench`: runs the benchmark harnesses in release mode (the decoder of `sslcounter-render`;
//!   lifting, training step and inference of `sslcounter-train`; the synthetic generator of
//!   `sslcounter-data`), writes their JSON under `bench/`, all of it merged with the machine into
//!   `bench/results.json`, and `bench/results.md`, the tables of the numbers.
//!
//! - `reproduce-tables`: the paper's six tables and two figures from the project's own code
//!   (see [`reproduce`]), under `results/<profile>/`; the `cpu` profile's report also goes into the
//!   generated region of `docs/reproduction.md`, which `--report-only --check` verifies.
//!
//! - `learning-curve`: validation error against training steps of a supervised-only run (see
//!   [`curve`]), to choose a profile's budget.
//!
//! Tasks call `cargo` rather than reimplementing it.

mod curve;
mod jobs;
mod reproduce;

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use serde_json::Value;

#[derive(Parser)]
#[command(about = "SSLCounter-rs project tasks")]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

#[derive(Subcommand)]
enum Task {
    /// Run the benchmarks (release build) and write bench/*.json and bench/results.md.
    Bench {
        /// Fewer repetitions and a smaller sweep: a smoke run, not numbers to quote.
        #[arg(long)]
        quick: bool,
        /// Also measure burn-flex (compiles it: several minutes on 2 cores).
        #[arg(long)]
        flex: bool,
        /// Also measure burn-wgpu (needs a GPU adapter or Mesa's software Vulkan driver).
        #[arg(long)]
        wgpu: bool,
        /// Only rewrite bench/results.md from the JSON already in bench/.
        #[arg(long)]
        report_only: bool,
        /// Re-measure only these backends of the pipeline harness (comma-separated: ndarray,
        /// flex, wgpu), keeping the other backends' runs in bench/pipeline.json; the decoder and
        /// generator harnesses are not run. Implies --flex / --wgpu for the backends named.
        #[arg(long, value_delimiter = ',', value_name = "LIST")]
        backends: Vec<String>,
        /// Also run the PyTorch peer (bench/torch_peer.py: the decoder and lifting steps at the
        /// same shapes) after the Rust harnesses, writing bench/peer.json. Runs the Python named
        /// by SSLCOUNTER_PYTHON (default python3), which needs torch (`pip install torch`).
        #[arg(long)]
        peer: bool,
    },
    /// Regenerate the paper's tables and figures under results/<profile>/ (cached per cell,
    /// resumable).
    ReproduceTables {
        /// smoke (tiny, one seed, a few steps: CI), cpu (small presets, 5 seeds, release build;
        /// long, resumable) or gpu (full presets, paper-sized model, wgpu).
        #[arg(long, default_value = "smoke")]
        profile: String,
        /// Only these parts, comma-separated: table1 .. table6, figures.
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// Train nothing: write the tables from the cells already under results/<profile>/ (builds
        /// nothing either, unless data must be generated, which then needs --binary).
        #[arg(long)]
        report_only: bool,
        /// With --report-only and the full cpu profile: write nothing, and fail, naming
        /// docs/reproduction.md, when its generated region differs from the report the cells on
        /// disk give (for CI; run without --check to update it).
        #[arg(long)]
        check: bool,
        /// Use this already-built `sslcounter` binary instead of building one, so that builds in
        /// the same target directory cannot swap the binary under a long reproduction. It must be
        /// built with the profile's settings (release for cpu and gpu; `--features wgpu` for gpu).
        #[arg(long)]
        binary: Option<PathBuf>,
        /// A real benchmark in its released layout, `BENCHMARK=DIR` (pets, citystreet, cvcs;
        /// repeatable): imported once with `sslcounter import` at the profile's size and used
        /// instead of that benchmark's synthetic preset. Results then go to
        /// results/<profile>-real/.
        #[arg(long = "data-root", value_name = "BENCHMARK=DIR")]
        data_roots: Vec<String>,
        /// Train this many cells at once, each with an equal share of the cores (on 2 cores two
        /// one-thread runs make more steps per second in all than one two-thread run; see
        /// docs/reproduction.md). Each cell trains as it would alone, on fewer threads.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Train only the cells of these of the profile's seeds, comma-separated (for example
        /// `--seeds 0` for a first look at every table); the report still shows every cell on
        /// disk. Default: all of the profile's seeds.
        #[arg(long, value_delimiter = ',')]
        seeds: Vec<u64>,
    },
    /// Validation scene MAE against steps of one supervised-only run (100 % labels) of a
    /// benchmark's synthetic preset, evaluated every --every steps; writes
    /// results/<profile>/learning-curve-<benchmark>.{json,md}.
    LearningCurve {
        /// Profile whose size and base config are used (smoke, cpu, gpu).
        #[arg(long, default_value = "cpu")]
        profile: String,
        /// pets, citystreet or cvcs.
        #[arg(long)]
        benchmark: String,
        /// Steps of the run.
        #[arg(long)]
        steps: usize,
        /// Evaluate every this many steps (must divide --steps).
        #[arg(long)]
        every: usize,
        /// Seed of the run.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// An already-built `sslcounter` binary (default: build the profile's).
        #[arg(long)]
        binary: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    match Cli::parse().task {
        Task::Bench { quick, flex, wgpu, report_only, backends, peer } => {
            bench(&BenchPlan { quick, flex, wgpu, report_only, backends, peer })
        }
        Task::ReproduceTables { profile, only, report_only, check, binary, data_roots, jobs, seeds } => {
            if check && !report_only {
                bail!("--check needs --report-only (a check trains nothing and writes nothing)");
            }
            let real_roots = reproduce::parse_data_roots(&data_roots)?;
            // A report-only run trains nothing, so it builds nothing unless given a binary.
            let binary = match binary {
                Some(path) if path.is_file() => Some(path),
                Some(path) => bail!("--binary {}: no such file", path.display()),
                None if report_only => None,
                None => Some(build_cli(&reproduce::Profile::named(&profile)?)?),
            };
            let options = reproduce::Options { only, binary, report_only, check, real_roots, jobs, seeds };
            reproduce::reproduce(&root(), &profile, options)
        }
        Task::LearningCurve { profile, benchmark, steps, every, seed, binary } => {
            let binary = match binary {
                Some(path) if path.is_file() => path,
                Some(path) => bail!("--binary {}: no such file", path.display()),
                None => build_cli(&reproduce::Profile::named(&profile)?)?,
            };
            curve::learning_curve(&root(), &profile, &benchmark, steps, every, seed, binary)
        }
    }
}

/// Builds the `sslcounter` binary for a profile and returns its path.
fn build_cli(profile: &reproduce::Profile) -> Result<PathBuf> {
    let root = root();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(&root).args(["build", "-p", "sslcounter"]);
    if profile.release {
        cmd.arg("--release");
    }
    if !profile.features.is_empty() {
        cmd.args(["--features", &profile.features.join(",")]);
    }
    let status = cmd.status().context("running cargo build")?;
    if !status.success() {
        bail!("building sslcounter failed ({status})");
    }
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root.join("target"), PathBuf::from);
    let target = if target.is_absolute() { target } else { root.join(target) };
    let binary = target.join(if profile.release { "release" } else { "debug" }).join("sslcounter");
    if !binary.exists() {
        bail!("{} was not built", binary.display());
    }
    Ok(binary)
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Runs one benchmark target in release mode with `features`, passing it `out`, `--quick` when
/// asked and `extra`.
fn cargo_bench(
    package: &str,
    bench: &str,
    features: &[&str],
    out: &Path,
    quick: bool,
    extra: &[String],
) -> Result<()> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(root()).args(["bench", "-p", package, "--bench", bench]);
    if !features.is_empty() {
        cmd.args(["--features", &features.join(",")]);
    }
    cmd.arg("--").arg(out);
    if quick {
        cmd.arg("--quick");
    }
    cmd.args(extra);
    let status = cmd.status().context("running cargo bench")?;
    if !status.success() {
        bail!("the {bench} benchmark of {package} failed ({status})");
    }
    Ok(())
}

/// What `cargo xtask bench` was asked to do.
struct BenchPlan {
    quick: bool,
    flex: bool,
    wgpu: bool,
    report_only: bool,
    /// Pipeline backends to re-measure alone; empty: every harness, every backend compiled in.
    backends: Vec<String>,
    /// Run the PyTorch peer too.
    peer: bool,
}

/// The Python that runs the PyTorch peer: `SSLCOUNTER_PYTHON`, else `python3`.
fn peer_python() -> String {
    std::env::var("SSLCOUNTER_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Runs `bench/torch_peer.py`, writing `out`; a Python without torch is an error that says how
/// to get one, before anything is timed.
fn run_peer_script(root: &Path, out: &Path, quick: bool) -> Result<()> {
    let python = peer_python();
    let probe = Command::new(&python).args(["-c", "import torch"]).output();
    match probe {
        Ok(o) if o.status.success() => {}
        Ok(_) => bail!(
            "--peer: `{python} -c \"import torch\"` failed: install torch for that Python (`pip install \
             torch`) or set SSLCOUNTER_PYTHON to a Python that has it"
        ),
        Err(e) => bail!("--peer: cannot run `{python}` ({e}); set SSLCOUNTER_PYTHON to a Python with torch"),
    }
    let mut cmd = Command::new(&python);
    cmd.current_dir(root).arg(root.join("bench").join("torch_peer.py")).arg(out);
    if quick {
        cmd.arg("--quick");
    }
    let status = cmd.status().context("running bench/torch_peer.py")?;
    if !status.success() {
        bail!("bench/torch_peer.py failed ({status})");
    }
    Ok(())
}

/// The pipeline harness's backends.
const PIPELINE_BACKENDS: [&str; 3] = ["ndarray", "flex", "wgpu"];

fn bench(plan: &BenchPlan) -> Result<()> {
    // Checked here as well as by the harness, so that a typo fails before a release build.
    if let Some(unknown) = plan.backends.iter().find(|b| !PIPELINE_BACKENDS.contains(&b.as_str())) {
        bail!("--backends: unknown backend '{unknown}' (ndarray, flex, wgpu)");
    }
    let root = root();
    let dir = root.join("bench");
    std::fs::create_dir_all(&dir)?;
    let decoder_json = dir.join("decoder.json");
    let flex = plan.flex || plan.backends.iter().any(|b| b == "flex");
    let wgpu = plan.wgpu || plan.backends.iter().any(|b| b == "wgpu");
    if !plan.report_only {
        // ndarray always, as the command line builds it (SIMD kernels, threaded matmul).
        let mut features = vec![];
        if flex {
            features.push("flex");
        }
        let all = plan.backends.is_empty();
        if all {
            cargo_bench("sslcounter-bench", "decoder", &features, &decoder_json, plan.quick, &[])?;
        }
        // The generator uses no backend: built with the decoder's features, it needs no build of
        // its own.
        let generator_features = features.clone();
        if wgpu {
            features.push("wgpu");
        }
        let only = if all { vec![] } else { vec![format!("--backends={}", plan.backends.join(","))] };
        cargo_bench(
            "sslcounter-bench",
            "pipeline",
            &features,
            &dir.join("pipeline.json"),
            plan.quick,
            &only,
        )?;
        if all {
            cargo_bench(
                "sslcounter-bench",
                "generator",
                &generator_features,
                &dir.join("generator.json"),
                plan.quick,
                &[],
            )?;
            // Recorded when the numbers are measured, so a later report names the right machine
            // (pipeline runs also carry their own date, as a partial re-run keeps older ones).
            std::fs::write(dir.join("machine.txt"), machine())?;
        }
        // Last, so that it runs in the same sitting as the harnesses, on a quiet machine.
        if plan.peer {
            run_peer_script(&root, &dir.join("peer.json"), plan.quick)?;
        }
    }
    let merged = merged_results(&dir)?;
    std::fs::write(dir.join("results.json"), format!("{}\n", serde_json::to_string_pretty(&merged)?))?;
    let report = report(&decoder_json)?;
    std::fs::write(dir.join("results.md"), &report)?;
    print!("{report}");
    Ok(())
}

/// `bench/results.json`: the machine and every harness's JSON under one object.
fn merged_results(dir: &Path) -> Result<Value> {
    let mut out = serde_json::Map::new();
    let machine = std::fs::read_to_string(dir.join("machine.txt")).unwrap_or_else(|_| "not recorded".into());
    out.insert("machine".into(), Value::String(machine.trim().to_string()));
    for name in ["decoder", "pipeline", "generator", "peer"] {
        let path = dir.join(format!("{name}.json"));
        if let Ok(text) = std::fs::read_to_string(&path) {
            let v: Value =
                serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
            out.insert(name.into(), v);
        }
    }
    Ok(Value::Object(out))
}

/// The machine a report describes: CPU model, logical cores, date.
fn machine() -> String {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{}, {cores} logical cores, {}", reproduce::cpu_model(), sslcounter_bench::utc_now())
}

/// A JSON file next to the benchmark results, if it exists.
fn read_json_if_present(path: &Path) -> Result<Option<Value>> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            Ok(Some(serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?))
        }
        Err(_) => Ok(None),
    }
}

/// `bench/results.md` from `decoder_json` and the other benchmark files beside it.
fn report(decoder_json: &Path) -> Result<String> {
    let text = std::fs::read_to_string(decoder_json)
        .with_context(|| format!("reading {}", decoder_json.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", decoder_json.display()))?;
    let mut out = String::new();
    out.push_str("# Benchmark results\n\n");
    let machine_file = decoder_json.with_file_name("machine.txt");
    let measured_on = std::fs::read_to_string(&machine_file).unwrap_or_else(|_| "not recorded".into());
    out.push_str(&format!(
        "Written by `cargo xtask bench` from `bench/decoder.json`; measured on: {}. \
         Medians after warm-up; a concurrent build on the same machine inflates every number.\n\n",
        measured_on.trim()
    ));
    out.push_str(&decoder_report(&v));
    let pipeline = read_json_if_present(&decoder_json.with_file_name("pipeline.json"))?;
    if let Some(p) = &pipeline {
        out.push_str(&pipeline_report(p));
    }
    if let Some(peer) = read_json_if_present(&decoder_json.with_file_name("peer.json"))? {
        out.push_str(&peer_report(&peer, &v, pipeline.as_ref().unwrap_or(&Value::Null)));
    }
    if let Some(g) = read_json_if_present(&decoder_json.with_file_name("generator.json"))? {
        out.push_str(&generator_report(&g));
    }
    Ok(out)
}

/// The decoder benchmark's sections: the step per variant and its scaling.
fn decoder_report(v: &Value) -> String {
    let mut out = String::new();
    let s = &v["shape"];
    out.push_str(&format!(
        "## Decoder step (forward + backward)\n\nK = {} rays, M = {} samples, C = {} channels, volume {} x {} x {}, \
         the model's fields ({}-wide trunk layer, SDF, density and colour heads with one hidden layer each), \
         NeuS compositing, MSE losses. Reference = burn tensor ops, fused = the CPU kernels.\n\n",
        s["rays"], s["samples"], s["channels"], s["z"], s["y"], s["x"], s["hidden"]
    ));
    out.push_str("| backend | variant | median ms | samples / s |\n|---|---|---|---|\n");
    let runs = v["runs"].as_array().cloned().unwrap_or_default();
    for run in &runs {
        let backend = run["backend"].as_str().unwrap_or("?");
        for d in run["decoder"].as_array().into_iter().flatten() {
            out.push_str(&format!(
                "| {backend} | fields {}, lookup {} | {:.1} | {:.0} |\n",
                d["fields"].as_str().unwrap_or("Fused"),
                d["method"].as_str().unwrap_or("?"),
                d["median_ms"].as_f64().unwrap_or(f64::NAN),
                d["samples_per_s"].as_f64().unwrap_or(f64::NAN)
            ));
        }
        for d in run["decoder_chunked"].as_array().into_iter().flatten() {
            out.push_str(&format!(
                "| {backend} | fused, chunks of {} rays | {:.1} | {:.0} |\n",
                d["chunk_rays"],
                d["median_ms"].as_f64().unwrap_or(f64::NAN),
                d["samples_per_s"].as_f64().unwrap_or(f64::NAN)
            ));
        }
    }
    out.push_str("\n## Scaling with rays x samples\n\n| backend | log-log slope (1 = linear) |\n|---|---|\n");
    for run in &runs {
        out.push_str(&format!(
            "| {} | {} |\n",
            run["backend"].as_str().unwrap_or("?"),
            run["sweep"]["loglog_slope"].as_f64().map_or("n/a".into(), |x| format!("{x:.2}"))
        ));
    }
    out
}

/// The synthetic generator's section (`bench/generator.json`).
fn generator_report(g: &Value) -> String {
    let mut out = String::from(
        "\n## Synthetic generator (`bench/generator.json`)\n\n| preset | size | image | views | frames / s |\n|---|---|---|---|---|\n",
    );
    for r in g["results"].as_array().into_iter().flatten() {
        out.push_str(&format!(
            "| {} | {} | {}x{} | {} | {:.2} |\n",
            r["preset"].as_str().unwrap_or("?"),
            r["size"].as_str().unwrap_or("?"),
            r["image_size"][0],
            r["image_size"][1],
            r["views_per_frame"],
            r["frames_per_second"].as_f64().unwrap_or(f64::NAN)
        ));
    }
    out
}

/// The fastest CPU run of a variant: `(median ms, backend)` over `runs` (wgpu excluded), where
/// `pick` returns the variant's median in a run.
fn best_cpu(runs: &[Value], pick: impl Fn(&Value) -> Option<f64>) -> Option<(f64, String)> {
    runs.iter()
        .filter(|r| !r["backend"].as_str().unwrap_or("").contains("Wgpu"))
        .filter_map(|r| pick(r).map(|ms| (ms, r["backend"].as_str().unwrap_or("?").to_string())))
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// The PyTorch peer beside our fastest CPU backend: decoder and lifting, forward + backward.
fn peer_report(peer: &Value, decoder: &Value, pipeline: &Value) -> String {
    let runs = |v: &Value| v["runs"].as_array().cloned().unwrap_or_default();
    let fused_decoder = best_cpu(&runs(decoder), |r| {
        r["decoder"].as_array()?.iter().find_map(|d| {
            (d["fields"] == "Fused" && d["method"] == "Fused").then(|| d["median_ms"].as_f64()).flatten()
        })
    });
    let fused_lifting = best_cpu(&runs(pipeline), |r| {
        r["lifting"].as_array()?.iter().find_map(|l| {
            (l["sampler"] == "Trilinear" && l["method"] == "Fused").then(|| l["median_ms"].as_f64()).flatten()
        })
    });
    let mut out = format!(
        "\n## PyTorch peer (`bench/peer.json`)\n\n`bench/torch_peer.py`: the decoder and lifting steps above \
         at the same shapes in PyTorch {} ({} threads), measured {}. Ratio = our fastest CPU backend's \
         fused step / PyTorch's (below 1: ours is faster).\n\n\
         | step | PyTorch ms | ours ms | our backend | ratio |\n|---|---|---|---|---|\n",
        peer["torch"].as_str().unwrap_or("?"),
        peer["threads"],
        peer["measured"].as_str().unwrap_or("?"),
    );
    for (what, torch, ours) in [
        ("decoder (forward + backward)", peer["decoder"]["median_ms"].as_f64(), fused_decoder),
        ("lifting (forward + backward)", peer["lifting"]["median_ms"].as_f64(), fused_lifting),
    ] {
        let (ours_ms, backend) = ours.map_or((None, "n/a".to_string()), |(ms, b)| (Some(ms), b));
        let cell = |x: Option<f64>| x.map_or("n/a".into(), |x| format!("{x:.1}"));
        let ratio = match (ours_ms, torch) {
            (Some(a), Some(b)) if b > 0.0 => format!("{:.2}", a / b),
            _ => "n/a".into(),
        };
        out.push_str(&format!("| {what} | {} | {} | {backend} | {ratio} |\n", cell(torch), cell(ours_ms)));
    }
    out
}

/// The sections of `bench/pipeline.json`: lifting, training step and inference, sweeps.
fn pipeline_report(p: &Value) -> String {
    let f = |v: &Value, digits: usize| v.as_f64().map_or("n/a".into(), |x| format!("{x:.digits$}"));
    let runs = p["runs"].as_array().cloned().unwrap_or_default();
    let peak = p["cpu_peak"]["gflops"].as_f64();
    let mut out = String::new();
    // Runs carry their own date since `--backends` re-measures some backends and keeps others.
    let dates: Vec<String> = runs
        .iter()
        .map(|r| {
            let when = r["measured"].as_str().unwrap_or("as in bench/machine.txt");
            format!("{}: {when}", r["backend"].as_str().unwrap_or("?"))
        })
        .collect();
    if !dates.is_empty() {
        out.push_str(&format!("\n`bench/pipeline.json` runs measured at: {}.\n", dates.join("; ")));
    }
    out.push_str(
        "\n## Lifting (forward + backward)\n\n3 views, 32-channel features at strides 4, 8, 16 of 96 x 128 \
         images, 48 x 48 x 8 voxel centres, bilinear sampling per level, masked mean and variance.\n\n\
         Fused = the CPU kernel, reference = burn tensor ops.\n\n\
         | backend | sampler | method | median ms | voxel-views / s |\n|---|---|---|---|---|\n",
    );
    for run in &runs {
        for l in run["lifting"].as_array().into_iter().flatten() {
            out.push_str(&format!(
                "| {} | {} | {} | {} | {:.3e} |\n",
                run["backend"].as_str().unwrap_or("?"),
                l["sampler"].as_str().unwrap_or("?"),
                l["method"].as_str().unwrap_or(if l["sampler"] == "GridSample" { "burn ops" } else { "n/a" }),
                f(&l["median_ms"], 1),
                l["voxel_views_per_s"].as_f64().unwrap_or(f64::NAN)
            ));
        }
    }
    out.push_str(
        "\n## Training step and inference per multi-view frame (`small` config, synthetic CityStreet)\n\n\
         FLOPs from the analytic cost model (forward of the frame plus the decoded ray samples; a \
         training step counts 3 x forward).",
    );
    match (peak, p["cpu_peak"]["how"].as_str()) {
        (Some(g), Some(how)) => out.push_str(&format!(" Nominal CPU peak: {g:.0} GFLOP/s ({how}).\n\n")),
        _ => out.push_str(" Nominal CPU peak: not known.\n\n"),
    }
    out.push_str(
        "| backend | train step ms | the same, reference fields | the same, reference lifting | the same, slice columns | frames / s | GFLOP/s | % of CPU peak | inference ms | inference GFLOP/s |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    for run in &runs {
        let t = &run["train_step"];
        let share = match (t["achieved_gflops"].as_f64(), peak) {
            (Some(a), Some(p)) if p > 0.0 => format!("{:.1}", 100.0 * a / p),
            _ => "n/a".into(),
        };
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {share} | {} | {} |\n",
            run["backend"].as_str().unwrap_or("?"),
            f(&t["median_ms"], 1),
            f(&run["train_step_reference_fields"]["median_ms"], 1),
            f(&run["train_step_reference_lifting"]["median_ms"], 1),
            f(&run["train_step_reference_columns"]["median_ms"], 1),
            f(&t["frames_per_s"], 2),
            f(&t["achieved_gflops"], 2),
            f(&run["inference"]["median_ms"], 1),
            f(&run["inference"]["achieved_gflops"], 2),
        ));
    }
    out.push_str(
        "\n## Scaling sweeps (log-log slopes; 1 = linear)\n\n\
         | backend | lifting vs voxels x views | training step vs image pixels |\n|---|---|---|\n",
    );
    for run in &runs {
        out.push_str(&format!(
            "| {} | {} | {} |\n",
            run["backend"].as_str().unwrap_or("?"),
            f(&run["lifting_sweep_loglog_slope"], 2),
            f(&run["image_sweep_loglog_slope"], 2),
        ));
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    /// The peer table compares PyTorch with the fastest CPU run of the fused variants only: the
    /// reference variants and the wgpu run are ignored even when they are faster.
    #[test]
    fn peer_report_compares_the_fastest_fused_cpu_run() {
        let decoder = json!({"runs": [
            {"backend": "ndarray", "decoder": [
                {"fields": "Fused", "method": "Fused", "median_ms": 120.0},
                {"fields": "Reference", "method": "Gather", "median_ms": 1.0}]},
            {"backend": "flex", "decoder": [{"fields": "Fused", "method": "Fused", "median_ms": 90.0}]},
        ]});
        let pipeline = json!({"runs": [
            {"backend": "flex", "lifting": [
                {"sampler": "Trilinear", "method": "Fused", "median_ms": 60.0},
                {"sampler": "Trilinear", "method": "Reference", "median_ms": 5.0}]},
            {"backend": "Autodiff<Wgpu<f32>>", "lifting": [
                {"sampler": "Trilinear", "method": "Fused", "median_ms": 1.0}]},
        ]});
        let peer = json!({"torch": "2.x", "threads": 2, "measured": "today",
            "decoder": {"median_ms": 45.0}, "lifting": {"median_ms": 120.0}});
        let table = peer_report(&peer, &decoder, &pipeline);
        assert!(table.contains("| decoder (forward + backward) | 45.0 | 90.0 | flex | 2.00 |"), "{table}");
        assert!(table.contains("| lifting (forward + backward) | 120.0 | 60.0 | flex | 0.50 |"), "{table}");
        // No pipeline file: the lifting row says so instead of failing.
        let table = peer_report(&peer, &decoder, &Value::Null);
        assert!(table.contains("| lifting (forward + backward) | 120.0 | n/a | n/a | n/a |"), "{table}");
    }
}
