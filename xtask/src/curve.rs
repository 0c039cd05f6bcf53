//! `cargo xtask learning-curve`: validation error against training steps, to choose a budget.
//!
//! One supervised-only run (100 % labels, the profile's base config with `--steps`) of a
//! benchmark's synthetic preset at the profile's size is trained in chunks of `--every` steps
//! (`sslcounter train --resume --stop-after K`); after each chunk the latest checkpoint is
//! evaluated on the validation split (`sslcounter eval --split val`). The constant baseline
//! (mean training count) on the same split is the reference. Output:
//! `results/<profile>/learning-curve-<benchmark>.{json,md}`.
//!
//! The points are checkpoints of one run under one cosine schedule (over `--steps`), not runs of
//! their own length: an intermediate point is trained at a higher learning rate than a run that
//! ends there, so the curve is a conservative guide to where more steps stop helping.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use sslcounter_train::Evaluation;

use crate::reproduce::{self, Context_, Variant};

/// One evaluated checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Point {
    step: usize,
    /// Seconds of training up to this checkpoint (summed over the invocations that trained it).
    train_seconds: f64,
    eval: Evaluation,
}

/// Trains the curve's run and writes the curve (see the module docs).
pub fn learning_curve(
    root: &std::path::Path,
    profile: &str,
    benchmark: &str,
    steps: usize,
    every: usize,
    seed: u64,
    binary: PathBuf,
) -> Result<()> {
    if every == 0 || steps == 0 || !steps.is_multiple_of(every) {
        bail!("--steps ({steps}) must be a positive multiple of --every ({every})");
    }
    let mut profile = reproduce::Profile::named(profile)?;
    profile.base.steps = steps;
    profile.base.checkpoint_every = every;
    let ctx = Context_::new(root, profile, Some(binary));
    let data = ctx.ensure_data(benchmark)?;
    let variant = Variant::no_ssl(1.0);
    let constant = ctx.constant_on(benchmark, sslcounter_data::Split::Val)?;
    let config = variant.config(&ctx.profile.base, seed);
    let file = ctx.dir().join(format!("learning-curve-{benchmark}.json"));
    let earlier = earlier_points(&file, &config, &data.hash)?;
    let mut points = Vec::new();
    let mut train_seconds = 0.0;
    if !earlier.is_empty() {
        // The report of the kept points, before the next chunk (hours, perhaps) is trained.
        let kept: Vec<Point> =
            earlier.iter().filter(|p| p.step % every == 0 && p.step <= steps).cloned().collect();
        write_curve(&ctx, benchmark, steps, every, seed, &data, &constant, &kept)?;
    }
    for k in (every..=steps).step_by(every) {
        // A resumed curve keeps the points it measured: the run is past them, and `sslcounter
        // eval` evaluates the latest checkpoint only.
        if let Some(p) = earlier.iter().find(|p| p.step == k) {
            eprintln!("learning curve {benchmark}: steps {k} of {steps} measured earlier");
            train_seconds = p.train_seconds;
            points.push(p.clone());
            continue;
        }
        eprintln!("learning curve {benchmark}: steps {k} of {steps}");
        let start = Instant::now();
        let run = ctx.train_until(benchmark, &data, &variant, seed, Some(k))?;
        train_seconds += start.elapsed().as_secs_f64();
        if let Some(done) = latest_checkpoint(&run)? {
            if done > k {
                bail!(
                    "{}: the run is at step {done}, past the curve's point {k}, which {} does not \
                     hold; delete the run directory to measure the curve again",
                    run.display(),
                    file.display()
                );
            }
        }
        let eval = ctx.eval(&data, &run, "val", false)?;
        eprintln!(
            "  val scene MAE {:.2} (bias {:+.2}, r {}), constant {:.2}",
            eval.scene.mae,
            eval.scene.bias,
            eval.scene.r.map_or("-".into(), |r| format!("{r:.3}")),
            constant.scene.mae
        );
        points.push(Point { step: k, train_seconds, eval });
        // Written after every point, so an interrupted curve keeps what it measured (the run
        // itself resumes from its last checkpoint when the same command is given again).
        write_curve(&ctx, benchmark, steps, every, seed, &data, &constant, &points)?;
    }
    println!("wrote {}", ctx.dir().join(format!("learning-curve-{benchmark}.md")).display());
    Ok(())
}

/// The points of an earlier invocation's `file` for the same config and data (none when the
/// file is absent or belongs to another curve).
fn earlier_points(
    file: &std::path::Path,
    config: &sslcounter_train::TrainConfig,
    data_hash: &str,
) -> Result<Vec<Point>> {
    #[derive(Deserialize)]
    struct Earlier {
        config: sslcounter_train::TrainConfig,
        data_hash: String,
        points: Vec<Point>,
    }
    if !file.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(file)?;
    let earlier: Earlier = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not a learning curve: {e}", file.display()))?;
    Ok(if earlier.config == *config && earlier.data_hash == data_hash { earlier.points } else { Vec::new() })
}

/// The step of the latest checkpoint in `run` (`checkpoints/step-NNNNNN`), if any.
fn latest_checkpoint(run: &std::path::Path) -> Result<Option<usize>> {
    let dir = run.join("checkpoints");
    if !dir.exists() {
        return Ok(None);
    }
    let mut latest = None;
    for entry in std::fs::read_dir(&dir)? {
        let name = entry?.file_name();
        let step = name.to_str().and_then(|n| n.strip_prefix("step-")).and_then(|n| n.parse::<usize>().ok());
        latest = latest.max(step);
    }
    Ok(latest)
}

/// Writes `learning-curve-<benchmark>.{json,md}` from the points so far.
#[allow(clippy::too_many_arguments)]
fn write_curve(
    ctx: &Context_,
    benchmark: &str,
    steps: usize,
    every: usize,
    seed: u64,
    data: &reproduce::DataSet,
    constant: &Evaluation,
    points: &[Point],
) -> Result<()> {
    let dir = ctx.dir();
    let name = format!("learning-curve-{benchmark}");
    let config = Variant::no_ssl(1.0).config(&ctx.profile.base, seed);
    reproduce::write_file(
        &dir.join(format!("{name}.json")),
        &serde_json::to_string_pretty(&serde_json::json!({
            "benchmark": benchmark, "profile": ctx.profile.name, "size": ctx.profile.size,
            "seed": seed, "config": config, "data_hash": data.hash, "machine": reproduce::machine(),
            "written": sslcounter_bench::utc_now(),
            "constant_val": constant, "points": points,
        }))?,
    )?;
    let mut md = format!(
        "# Learning curve: `{benchmark}`, profile `{}` (size `{}`), supervised only, seed {seed}\n\n\
         Validation split, one run of {steps} steps (model `{}`, learning rate {} with {} warm-up \
         steps and cosine decay over the whole run), evaluated every {every} steps ({} of {} \
         points so far). Constant baseline (mean training count) on the same split: scene MAE \
         {:.2}, per-view MAE {:.2}. Machine: {}.\n\n\
         | steps | scene MAE | / constant | bias | r | per-view MAE | / constant | train s |\n\
         |---:|---:|---:|---:|---:|---:|---:|---:|\n",
        ctx.profile.name,
        ctx.profile.size,
        config.model,
        config.learning_rate,
        config.warmup_steps,
        points.len(),
        steps / every,
        constant.scene.mae,
        constant.view_mean.mae,
        reproduce::machine()
    );
    let ratio = |a: f64, b: f64| if b > 0.0 { format!("{:.2}", a / b) } else { "-".into() };
    for p in points {
        let e = &p.eval;
        md.push_str(&format!(
            "| {} | {:.2} | {} | {:+.2} | {} | {:.2} | {} | {:.0} |\n",
            p.step,
            e.scene.mae,
            ratio(e.scene.mae, constant.scene.mae),
            e.scene.bias,
            e.scene.r.map_or("-".into(), |r| format!("{r:.3}")),
            e.view_mean.mae,
            ratio(e.view_mean.mae, constant.view_mean.mae),
            p.train_seconds
        ));
    }
    reproduce::write_file(&dir.join(format!("{name}.md")), &md)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_resumed_curve_keeps_its_points_and_knows_where_the_run_is() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("learning-curve-pets.json");
        let config = sslcounter_train::TrainConfig::tiny();
        let eval = Evaluation::new(vec![(3.0, 4.0), (5.0, 5.0)], &[vec![(1.0, 2.0), (2.0, 2.0)]]);
        let point = Point { step: 250, train_seconds: 12.5, eval };
        let json = serde_json::json!({ "config": config, "data_hash": "abc", "points": [point] });
        std::fs::write(&file, json.to_string()).unwrap();
        let kept = earlier_points(&file, &config, "abc").unwrap();
        assert_eq!(kept.len(), 1);
        assert_eq!((kept[0].step, kept[0].train_seconds), (250, 12.5));
        // Another config or other data: a curve of its own.
        let other = sslcounter_train::TrainConfig { steps: 21, ..config.clone() };
        assert!(earlier_points(&file, &other, "abc").unwrap().is_empty());
        assert!(earlier_points(&file, &config, "abd").unwrap().is_empty());
        assert!(earlier_points(&tmp.path().join("absent.json"), &config, "abc").unwrap().is_empty());
        std::fs::write(&file, "{}").unwrap();
        let err = earlier_points(&file, &config, "abc").unwrap_err().to_string();
        assert!(err.contains("learning-curve-pets.json"), "{err}");

        let run = tmp.path().join("run");
        assert_eq!(latest_checkpoint(&run).unwrap(), None);
        for step in ["step-000250", "step-000500", "other"] {
            std::fs::create_dir_all(run.join("checkpoints").join(step)).unwrap();
        }
        assert_eq!(latest_checkpoint(&run).unwrap(), Some(500));
    }
}
