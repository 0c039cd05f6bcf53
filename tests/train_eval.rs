//! End to end on the tiny synthetic preset: train, evaluate, resume, determinism.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use sslcounter_data::{generate, Dataset, Preset, Size, Split, SynthConfig};
use sslcounter_suite::{TestBackend, TrainBackend};
use sslcounter_train::step::{frame_losses, StepKind};
use sslcounter_train::trainer::frame_grid;
use sslcounter_train::{
    evaluate, init_system, model_config, predict_counts, term_gradient_norms, train, DensityConsistency,
    LossTerm, RunDir, System, TrainConfig, TrainOptions,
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

/// An SSL step computes the SSL terms whose weights are on, and only those: a step with every SSL
/// weight at 0 is the supervised step, and the density term alone (which needs no compositing,
/// so the SDF and colour heads do not run) has the value it has beside the other two.
#[test]
fn an_ssl_step_computes_the_terms_its_weights_ask_for() {
    let data = dataset();
    let config = config(1);
    let network = model_config(&config, &data).unwrap();
    let system = init_system::<TrainBackend>(&network, config.seed, &Default::default()).unwrap();
    let sample = data.split(Split::Train).next().expect("a training frame");
    let grid = frame_grid(&data, sample.frame()).expect("grid");
    let step = |config: &TrainConfig, ssl: bool| {
        let config = config.resolved_for(data.depth_prior).expect("depth loss");
        let kind = StepKind { supervised: true, ssl, seed: 7 };
        let terms = frame_losses(
            &system,
            &config,
            sample.frame(),
            Some(sample.labels()),
            &grid,
            kind,
            &Default::default(),
        )
        .expect("losses");
        terms.terms.into_iter().map(|(t, v)| (t, f64::from(v.into_scalar()))).collect::<Vec<_>>()
    };
    let names = |terms: &[(LossTerm, f64)]| terms.iter().map(|(t, _)| *t).collect::<Vec<_>>();
    let supervised = [LossTerm::ImageDensity, LossTerm::VolumeDensity, LossTerm::PointDensity];
    let all = step(&config, true);
    assert_eq!(
        names(&all),
        [&supervised[..], &[LossTerm::SslColour, LossTerm::SslDepth, LossTerm::SslDensity]].concat()
    );
    let mut off = config.clone();
    (off.weights.ssl_colour, off.weights.ssl_depth, off.weights.ssl_density) = (0.0, 0.0, 0.0);
    let none = step(&off, true);
    assert_eq!(names(&none), supervised);
    let mut density_only = off.clone();
    density_only.weights.ssl_density = config.weights.ssl_density;
    let density = step(&density_only, true);
    assert_eq!(names(&density), [&supervised[..], &[LossTerm::SslDensity]].concat());
    // Same rays (same seed), same density field: the values agree with the all-terms step (to the
    // rounding of ndarray's threaded matrix products, see `assert_close`).
    let value = |terms: &[(LossTerm, f64)], t: LossTerm| terms.iter().find(|(n, _)| *n == t).expect("term").1;
    for t in supervised.into_iter().chain([LossTerm::SslDensity]) {
        assert_close(&[value(&density, t)], &[value(&all, t)]);
    }
    for t in supervised {
        assert_close(&[value(&none, t)], &[value(&step(&config, false), t)]);
    }
    // The composited form of the density term composites even alone, and agrees too.
    let scaled = |c: &TrainConfig| TrainConfig {
        density_consistency: DensityConsistency::ScaledComposite,
        ..c.clone()
    };
    let (all_scaled, alone_scaled) = (step(&scaled(&config), true), step(&scaled(&density_only), true));
    assert_eq!(names(&alone_scaled), [&supervised[..], &[LossTerm::SslDensity]].concat());
    let (a, b) = (value(&alone_scaled, LossTerm::SslDensity), value(&all_scaled, LossTerm::SslDensity));
    assert_close(&[a], &[b]);
    assert!((a - value(&density, LossTerm::SslDensity)).abs() > 1e-6 * a.abs(), "the two forms differ");
}

/// Each term's gradient reaches the parts of the system its formula depends on, and no other:
/// the image density term the encoder alone, the colour term not the density head, the per-cell
/// density term neither the SDF nor the colour head nor the NeuS sharpness.
#[test]
fn term_gradients_reach_the_parts_each_term_depends_on() {
    let data = dataset();
    let config = config(1).resolved_for(data.depth_prior).expect("depth loss");
    let network = model_config(&config, &data).unwrap();
    let system = init_system::<TrainBackend>(&network, config.seed, &Default::default()).unwrap();
    let sample = data.split(Split::Train).next().expect("a training frame");
    let grid = frame_grid(&data, sample.frame()).expect("grid");
    let kind = StepKind { supervised: true, ssl: true, seed: 7 };
    let terms = term_gradient_norms(
        &system,
        &config,
        sample.frame(),
        Some(sample.labels()),
        &grid,
        kind,
        &Default::default(),
    )
    .expect("gradients");
    let norm = |term: LossTerm, group: &str| {
        let t = terms.iter().find(|t| t.term == term).unwrap_or_else(|| panic!("{term} computed"));
        t.norms.iter().find(|(g, _)| g == group).unwrap_or_else(|| panic!("group {group}")).1
    };
    let groups = [
        "encoder",
        "lifting",
        "volume_net",
        "fields.trunk",
        "fields.sdf",
        "fields.rgb",
        "fields.density",
        "sharpness",
    ];
    for t in &terms {
        assert_eq!(t.norms.iter().map(|(g, _)| g.as_str()).collect::<Vec<_>>(), groups, "{}", t.term);
        assert!(t.value.is_finite() && t.norms.iter().all(|(_, n)| n.is_finite()), "{t:?}");
    }
    assert!(norm(LossTerm::ImageDensity, "encoder") > 0.0);
    for g in &groups[1..] {
        assert_eq!(norm(LossTerm::ImageDensity, g), 0.0, "image density term on {g}");
    }
    for g in ["fields.trunk", "fields.rgb", "fields.sdf", "sharpness", "volume_net"] {
        assert!(norm(LossTerm::SslColour, g) > 0.0, "colour term on {g}");
    }
    assert_eq!(norm(LossTerm::SslColour, "fields.density"), 0.0);
    for g in ["fields.trunk", "fields.density", "volume_net", "encoder"] {
        assert!(norm(LossTerm::SslDensity, g) > 0.0, "density term on {g}");
        assert!(norm(LossTerm::VolumeDensity, g) > 0.0, "volume term on {g}");
    }
    for g in ["fields.sdf", "fields.rgb", "sharpness"] {
        assert_eq!(norm(LossTerm::SslDensity, g), 0.0, "density term on {g}");
        assert_eq!(norm(LossTerm::VolumeDensity, g), 0.0, "volume term on {g}");
    }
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
fn mirrored_training_is_seeded_and_trains_on_other_frames() {
    let data = dataset();
    let off = config(4);
    let on = TrainConfig { mirror: true, ..off.clone() };
    let (a, b, c) =
        (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    run(&on, &data, a.path(), TrainOptions::default());
    run(&on, &data, b.path(), TrainOptions::default());
    run(&off, &data, c.path(), TrainOptions::default());
    let (mirrored, plain) = (losses(a.path()), losses(c.path()));
    assert!(mirrored.iter().all(|l| l.is_finite()), "{mirrored:?}");
    assert_close(&mirrored, &losses(b.path()));
    // The first step is the same initial model on the same frame: as it is, or in another
    // symmetry (seed 0's first samples draw at least one mirror in four steps).
    let moved = mirrored.iter().zip(&plain).any(|(x, y)| (x - y).abs() > 1e-3 * x.abs().max(y.abs()));
    assert!(moved, "mirroring changed no loss: {mirrored:?} vs {plain:?}");
}

#[test]
fn resume_after_an_interruption_matches_an_uninterrupted_run() {
    let data = dataset();
    let config = config(8);
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let straight = run(&config, &data, a.path(), TrainOptions::default());
    run(&config, &data, b.path(), TrainOptions { resume: false, stop_after: Some(4) });
    assert_eq!(losses(b.path()).len(), 4, "interrupted after 4 steps");
    let seconds = |step: usize| {
        let path = b.path().join(format!("checkpoints/step-{step:06}/timing.json"));
        let timing: sslcounter_train::trainer::CheckpointTiming =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        timing.train_seconds
    };
    let before = seconds(4);
    let resumed = run(&config, &data, b.path(), TrainOptions { resume: true, stop_after: None });
    assert_close(&losses(a.path()), &losses(b.path()));
    // The training time adds up over the two invocations.
    assert!(before > 0.0 && seconds(8) > before, "{before} then {}", seconds(8));
    use burn::module::AutodiffModule;
    let device = Default::default();
    let ea = evaluate::<TestBackend>(&straight.valid(), &data, Split::Test, 1.0, &device).unwrap();
    let eb = evaluate::<TestBackend>(&resumed.valid(), &data, Split::Test, 1.0, &device).unwrap();
    let counts = |e: &sslcounter_train::Evaluation| e.scene_counts.iter().map(|c| c.0).collect::<Vec<_>>();
    assert_close(&counts(&ea), &counts(&eb));
}
