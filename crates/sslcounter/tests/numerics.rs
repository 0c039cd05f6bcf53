//! Numerical safety, end to end: a run whose loss or gradients stop being finite is stopped at
//! that step with the step and every loss term named, and keeps its last good checkpoint.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use std::path::Path;
use std::process::Output;

use burn::backend::NdArray;
use common::{path, stderr, tiny_dataset, train};
use sslcounter_train::{load_model, read_model_config, TrainConfig};

/// Trains `data` into `run` with `config` (every step checkpointed and logged) and checks the
/// refusal: exit 1, the step and loss terms named, the checkpoint of the step before kept and
/// loadable, nothing of the failed step logged. Returns the failed step.
fn stops_cleanly(data: &Path, run: &Path, config: TrainConfig, what: &str) -> usize {
    let file = run.with_extension("json");
    let config = TrainConfig { checkpoint_every: 1, log_every: 1, steps: 10, ..config };
    std::fs::write(&file, serde_json::to_string(&config).unwrap()).unwrap();
    let o: Output = train(data, run, &["--config", path(&file)]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert!(e.contains(&format!("non-finite {what}")), "{e}");
    assert!(e.contains("loss terms: ") && e.contains(" = "), "the terms are named: {e}");
    let step: usize = e.split("at step ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    let kept = run.join(format!("checkpoints/step-{:06}", step - 1));
    if step > 1 {
        assert!(e.contains(&format!("the last good checkpoint {} is kept", kept.display())), "{e}");
        let network = read_model_config(run).unwrap();
        load_model::<NdArray>(&kept, &config, &network, &Default::default()).unwrap();
    } else {
        assert!(e.contains("no checkpoint had been written yet"), "{e}");
    }
    let newer = run.join(format!("checkpoints/step-{step:06}"));
    assert!(!newer.exists(), "a checkpoint of the failed step was written");
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap_or_default();
    for line in metrics.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!((v["step"].as_u64().unwrap() as usize) < step, "the failed step was logged: {line}");
        assert!(v["loss"].as_f64().unwrap().is_finite());
    }
    step
}

/// An absurd learning rate: after the first update the weights are ~1e29, and the next step's
/// loss or its gradients overflow (which of the two depends on the fields' values along the
/// rays: with midpoint compositing it is the loss's volume and point terms). Caught before AdamW
/// applies anything.
#[test]
fn an_exploding_learning_rate_stops_at_the_first_non_finite_step() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let config = TrainConfig { learning_rate: 1e30, ..TrainConfig::tiny() };
    let step = stops_cleanly(&data, &dir.path().join("run"), config, "");
    assert!(step >= 2, "the first step itself is finite");
}

/// Density maps of finite but huge values (3e30 people per cell): the squared error overflows.
#[test]
fn huge_label_values_stop_at_a_non_finite_loss() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let manifest = common::manifest(&data);
    for frame in manifest["frames"].as_array().unwrap() {
        for view in frame["views"].as_array().unwrap() {
            let p = data.join(view["density"].as_str().unwrap());
            let (shape, values) = sslcounter_data::npy::read_f32(&p, "density").unwrap();
            sslcounter_data::npy::write_f32(&p, &shape, &vec![3e30; values.len()]).unwrap();
        }
    }
    stops_cleanly(&data, &dir.path().join("run"), TrainConfig::tiny(), "loss");
}
