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
use serde::Serialize;
use sslcounter_train::Evaluation;

use crate::tables::{self, Context_, Variant};

/// One evaluated checkpoint.
#[derive(Debug, Clone, Serialize)]
struct Point {
    step: usize,
    /// Seconds of training up to this checkpoint (this invocation's chunks only).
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
    let mut profile = tables::Profile::named(profile)?;
    profile.base.steps = steps;
    profile.base.checkpoint_every = every;
    let ctx = Context_::new(root, profile, Some(binary));
    let data = ctx.ensure_data(benchmark)?;
    let variant = Variant::no_ssl(1.0);
    let constant = ctx.constant_on(benchmark, sslcounter_data::Split::Val)?;
    let mut points = Vec::new();
    let mut train_seconds = 0.0;
    for k in (every..=steps).step_by(every) {
        eprintln!("learning curve {benchmark}: steps {k} of {steps}");
        let start = Instant::now();
        let run = ctx.train_until(benchmark, &data, &variant, seed, Some(k))?;
        train_seconds += start.elapsed().as_secs_f64();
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

/// Writes `learning-curve-<benchmark>.{json,md}` from the points so far.
#[allow(clippy::too_many_arguments)]
fn write_curve(
    ctx: &Context_,
    benchmark: &str,
    steps: usize,
    every: usize,
    seed: u64,
    data: &tables::DataSet,
    constant: &Evaluation,
    points: &[Point],
) -> Result<()> {
    let dir = ctx.dir();
    let name = format!("learning-curve-{benchmark}");
    let config = Variant::no_ssl(1.0).config(&ctx.profile.base, seed);
    tables::write_file(
        &dir.join(format!("{name}.json")),
        &serde_json::to_string_pretty(&serde_json::json!({
            "benchmark": benchmark, "profile": ctx.profile.name, "size": ctx.profile.size,
            "seed": seed, "config": config, "data_hash": data.hash, "machine": tables::machine(),
            "written": sslcounter_render::bench::utc_now(),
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
        tables::machine()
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
    tables::write_file(&dir.join(format!("{name}.md")), &md)
}
