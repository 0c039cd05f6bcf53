//! End to end on the tiny synthetic preset: train, evaluate, resume, determinism.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use sslcounter_data::{generate, Dataset, Preset, Size, Split, SynthConfig};
use sslcounter_suite::{TestBackend, TrainBackend};
use sslcounter_train::step::{frame_losses, StepKind};
use sslcounter_train::trainer::frame_grid;
use sslcounter_train::{
    evaluate, init_system, model_config, predict_counts, train, LossTerm, RunDir, System, TrainConfig,
    TrainOptions,
};

fn dataset() -> Dataset {
    generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 3)).expect("tiny dataset")
}

fn config(steps: usize) -> TrainConfig {
    TrainConfig { steps, checkpoint_every: 4, rays_per_view: 32, samples_per_ray: 12, ..TrainConfig::tiny() }
}

fn run(
    config: &TrainConfig,
    data: &Dataset,
    dir: &std::path::Path,
    options: TrainOptions,
) -> System<TrainBackend> {
    let run = RunDir::open(dir, &config.hash()).expect("run dir");
    train::<TrainBackend>(config, data, &run, &options, &Default::default(), &mut |_| {}).expect("training")
}

fn losses(dir: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json")["loss"].as_f64().expect("loss"))
        .collect()
}

/// Multi-threaded ndarray kernels (the default build) sum in a scheduling-dependent order, so
/// repeated runs agree to float rounding rather than bit for bit, and a few optimiser steps
/// amplify the rounding: on a loaded machine two same-seed runs differed by 2.3e-6 (relative) in
/// the fourth step's loss. A seed that is not honoured changes the losses by far more
/// (`same_seed_gives_the_same_losses` checks that another seed moves them by over 1e-3).
fn assert_close(a: &[f64], b: &[f64]) {
    assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= 1e-5 * x.abs().max(y.abs()).max(1e-3), "{a:?} vs {b:?}");
    }
}

/// The supervised loss terms of the first training frame, with fixed rays: `(total, volume term)`.
fn supervised_loss(system: &System<TrainBackend>, config: &TrainConfig, data: &Dataset) -> (f64, f64) {
    let sample = data.split(Split::Train).next().expect("a training frame");
    let grid = frame_grid(data, sample.frame()).expect("grid");
    let kind = StepKind { supervised: true, ssl: false, seed: 7 };
    let terms =
        frame_losses(system, config, sample.frame(), Some(sample.labels()), &grid, kind, &Default::default())
            .expect("losses");
    let volume = terms.get(LossTerm::VolumeDensity).expect("volume term").clone();
    (terms.total().expect("a term").into_scalar() as f64, volume.into_scalar() as f64)
}

#[test]
fn training_lowers_the_supervised_loss_and_evaluates() {
    let data = dataset();
    let config = TrainConfig { labeled_fraction: 1.0, learning_rate: 3e-3, ..config(60) }.without_ssl();
    let dir = tempfile::tempdir().unwrap();
    let network = model_config(&config, &data).unwrap();
    let initial = init_system::<TrainBackend>(&network, config.seed, &Default::default()).unwrap();
    let before = supervised_loss(&initial, &config, &data);
    let trained = run(&config, &data, dir.path(), TrainOptions::default());
    let after = supervised_loss(&trained, &config, &data);
    // The dense volume term (what the scene count is read from) falls fast; the image density
    // head, trained from scratch, more slowly (its ground truth now sits on the encoder's cell
    // centres: 1243 -> 1140 in these 60 steps, measured): the total must fall by 5 %, the volume
    // term by 30 %.
    assert!(after.0 < 0.95 * before.0, "supervised loss {before:?} -> {after:?}");
    assert!(after.1 < 0.7 * before.1, "volume term {before:?} -> {after:?}");

    use burn::module::AutodiffModule;
    let eval = evaluate::<TestBackend>(
        &trained.valid(),
        &data,
        Split::Test,
        config.density_scale,
        &Default::default(),
    )
    .unwrap();
    assert!(eval.scene.mae.is_finite() && eval.scene.frames > 0);
    assert_eq!(eval.per_view.len(), data.samples[0].frame().views.len());
}

/// The optional scene-count term is the squared error of the very count evaluation reports
/// (`predict_counts`, clamped volume sum over the density scale), absent at weight 0, and sits
/// after the point term in the log's order.
#[test]
fn the_scene_count_term_reads_the_evaluated_count() {
    let data = dataset();
    let mut config = config(1).without_ssl();
    let network = model_config(&config, &data).unwrap();
    let system = init_system::<TrainBackend>(&network, config.seed, &Default::default()).unwrap();
    let sample = data.split(Split::Train).next().expect("a training frame");
    let grid = frame_grid(&data, sample.frame()).expect("grid");
    let kind = StepKind { supervised: true, ssl: false, seed: 7 };
    let step = |config: &TrainConfig| {
        frame_losses(&system, config, sample.frame(), Some(sample.labels()), &grid, kind, &Default::default())
            .expect("losses")
    };
    assert!(step(&config).get(LossTerm::SceneCount).is_none());
    config.weights.scene_count = 0.5;
    let terms = step(&config);
    let order: Vec<LossTerm> = terms.terms.iter().map(|(t, _)| *t).collect();
    assert_eq!(
        order,
        [LossTerm::ImageDensity, LossTerm::VolumeDensity, LossTerm::PointDensity, LossTerm::SceneCount]
    );
    let value = f64::from(terms.get(LossTerm::SceneCount).expect("count term").clone().into_scalar());
    let predicted = predict_counts(&system, sample.frame(), &grid, config.density_scale, &Default::default())
        .expect("counts")
        .scene;
    let error = predicted - sample.labels().scene_count as f64;
    assert!(error.abs() > 0.1, "an untrained model misses the count ({predicted})");
    assert!((value - 0.5 * error * error).abs() <= 1e-3 * value.max(1.0), "{value} vs 0.5 x {error}^2");
}

#[test]
fn same_seed_gives_the_same_losses() {
    let data = dataset();
    let config = config(4);
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    run(&config, &data, a.path(), TrainOptions::default());
    run(&config, &data, b.path(), TrainOptions::default());
    assert_close(&losses(a.path()), &losses(b.path()));
    assert_eq!(losses(a.path()).len(), 4);
    // The tolerance is far below what a seed changes.
    let c = tempfile::tempdir().unwrap();
    run(&TrainConfig { seed: config.seed + 1, ..config }, &data, c.path(), TrainOptions::default());
    let moved = losses(a.path())
        .iter()
        .zip(losses(c.path()))
        .any(|(x, y)| (x - y).abs() > 1e-3 * x.abs().max(y.abs()));
    assert!(moved, "another seed gives the same losses: {:?} vs {:?}", losses(a.path()), losses(c.path()));
}

#[test]
fn resume_after_an_interruption_matches_an_uninterrupted_run() {
    let data = dataset();
    let config = config(8);
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let straight = run(&config, &data, a.path(), TrainOptions::default());
    run(&config, &data, b.path(), TrainOptions { resume: false, stop_after: Some(4) });
    assert_eq!(losses(b.path()).len(), 4, "interrupted after 4 steps");
    let resumed = run(&config, &data, b.path(), TrainOptions { resume: true, stop_after: None });
    assert_close(&losses(a.path()), &losses(b.path()));
    use burn::module::AutodiffModule;
    let device = Default::default();
    let ea = evaluate::<TestBackend>(&straight.valid(), &data, Split::Test, 1.0, &device).unwrap();
    let eb = evaluate::<TestBackend>(&resumed.valid(), &data, Split::Test, 1.0, &device).unwrap();
    let counts = |e: &sslcounter_train::Evaluation| e.scene_counts.iter().map(|c| c.0).collect::<Vec<_>>();
    assert_close(&counts(&ea), &counts(&eb));
}
