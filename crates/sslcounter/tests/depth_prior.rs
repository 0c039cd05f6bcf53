//! `sslcounter depth-prior` end to end: an ONNX network (the committed fixture of
//! sslcounter-prior) and the geometric prior write prior sets that `train` then uses.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use std::path::{Path, PathBuf};

use common::{manifest, path, sslcounter, stderr, tiny_dataset, train};

/// This crate's directory, read when the test runs (cargo sets `CARGO_MANIFEST_DIR` for it), so
/// that a test binary reused from another checkout of the workspace looks in this one; the
/// compile-time value is the fallback when the binary is run by hand.
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn fixture(name: &str) -> PathBuf {
    manifest_dir().join("../sslcounter-prior/tests/fixtures").join(name)
}

/// Trains two steps and returns the logged depth terms.
fn train_depth_terms(data: &Path, run: &Path) -> Vec<f64> {
    let o = train(data, run, &["--steps", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .flat_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["terms"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|t| t[0] == "ssl_depth")
                .map(|t| t[1].as_f64().unwrap())
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn an_onnx_network_writes_priors_that_train_uses() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let model = fixture("tiny_depth.onnx");
    let o = sslcounter(&[
        "depth-prior",
        "--model",
        path(&model),
        "--data",
        path(&data),
        "--input-size",
        "28",
        "--mean",
        "0.5,0.5,0.5",
        "--std",
        "0.25,0.25,0.25",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(json(&data.join("priors/tiny_depth/prior.json"))["kind"], "relative_disparity");
    assert_eq!(manifest(&data)["prior_set"], "priors/tiny_depth");
    let terms = train_depth_terms(&data, &dir.path().join("run"));
    assert!(!terms.is_empty() && terms.iter().all(|t| t.is_finite()), "{terms:?}");
}

#[test]
fn the_geometric_prior_is_written_as_metric_png_files() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let o = sslcounter(&["depth-prior", "--geometric", "--data", path(&data), "--encoding", "png16"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let set = json(&data.join("priors/geometric/prior.json"));
    assert_eq!(set["kind"], "metric_depth");
    assert_eq!(set["encoding"], "png16");
    let terms = train_depth_terms(&data, &dir.path().join("run"));
    assert!(!terms.is_empty() && terms.iter().all(|t| t.is_finite()), "{terms:?}");
}

#[test]
fn bad_models_and_arguments_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let o =
        sslcounter(&["depth-prior", "--model", path(&fixture("wrong_input.onnx")), "--data", path(&data)]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("wrong_input.onnx") && e.contains("[1, 1, H, W]"), "{e}");
    assert!(!data.join("priors/wrong_input/prior.json").exists());
    let o = sslcounter(&["depth-prior", "--data", path(&data)]);
    assert!(!o.status.success(), "a provider is required");
    let model = fixture("tiny_depth.onnx");
    let o = sslcounter(&["depth-prior", "--model", path(&model), "--data", path(&data), "--mean", "0.5,0.5"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--mean needs three values"), "{}", stderr(&o));
    let o = sslcounter(&["depth-prior", "--geometric", "--data", path(&dir.path().join("nothing"))]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("manifest.json"), "{}", stderr(&o));
    // The refusals left the dataset on its own (synthetic) priors.
    assert!(manifest(&data).get("prior_set").is_none());
}
