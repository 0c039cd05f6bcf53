//! The bad-input table (docs/reliability.md, "Bad input"), end to end through the command line:
//! each row corrupts a tiny synthetic dataset, config, checkpoint or run directory, and checks that
//! the command fails with exit code 1 (an error, not a panic), that the message names the file and
//! the field, and that nothing is written to the run directory that could pass for a result.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use std::path::Path;
use std::process::Output;

use common::{edit_manifest, first_view_file, path, snapshot, sslcounter, stderr, tiny_dataset, train};

/// The command failed cleanly (exit code 1, no panic) and its message holds every `needle`.
fn assert_refused(o: &Output, needles: &[&str]) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(1), "expected a clean error exit, got {:?}: {e}", o.status);
    assert!(!e.contains("panicked"), "a panic reached the user: {e}");
    for n in needles {
        assert!(e.contains(n), "the message lacks `{n}`: {e}");
    }
}

/// Nothing that looks like a result: no run directory at all, or one without checkpoints,
/// metrics or evaluations.
fn assert_no_result(run: &Path) {
    for name in ["checkpoints", "metrics.jsonl", "eval-test.json", "eval-val.json", "eval-train.json"] {
        assert!(!run.join(name).exists(), "{} was written by a refused command", run.join(name).display());
    }
}

/// Trains `data` into `run` expecting a refusal that names `needles`, and no result.
fn refused_training(data: &Path, run: &Path, needles: &[&str]) {
    assert_refused(&train(data, run, &["--steps", "2"]), needles);
    assert_no_result(run);
}

#[test]
fn truncated_png() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let image = first_view_file(&data, "image");
    let bytes = std::fs::read(&image).unwrap();
    std::fs::write(&image, &bytes[..bytes.len() / 2]).unwrap();
    refused_training(
        &data,
        &dir.path().join("run"),
        &[path(&image), "frames[0].views[0].image", "cannot decode image"],
    );
}

#[test]
fn image_of_the_wrong_size() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let image = first_view_file(&data, "image");
    image::RgbImage::new(10, 7).save(&image).unwrap();
    refused_training(
        &data,
        &dir.path().join("run"),
        &[path(&image), "frames[0].views[0].image", "wrong size", "found 10x7"],
    );
}

#[test]
fn nan_and_overflowing_numbers_in_a_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let manifest_path = data.join("manifest.json");
    let run = dir.path().join("run");
    // Python's json module writes NaN for float('nan'); JSON has no such value.
    edit_manifest(&data, |m| m["scenes"][0]["cameras"][0]["intrinsics"]["fx"] = "__BAD__".into());
    let text = std::fs::read_to_string(&manifest_path).unwrap();
    std::fs::write(&manifest_path, text.replace("\"__BAD__\"", "NaN")).unwrap();
    refused_training(&data, &run, &[path(&manifest_path), "\"fx\": NaN", "JSON has no NaN"]);
    // A number beyond f64 is refused the same way.
    std::fs::write(&manifest_path, text.replace("\"__BAD__\"", "1e999")).unwrap();
    refused_training(&data, &run, &[path(&manifest_path), "\"fx\": 1e999", "out of range"]);
    // A negative focal length is a finite number but no camera.
    std::fs::write(&manifest_path, text.replace("\"__BAD__\"", "-50.0")).unwrap();
    refused_training(&data, &run, &[path(&manifest_path), "scenes[0].cameras[0]", "fx"]);
}

#[test]
fn non_orthonormal_rotation() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    edit_manifest(&data, |m| {
        let r = &mut m["scenes"][0]["cameras"][0]["rotation"][0][1];
        *r = (r.as_f64().unwrap() + 0.2).into();
    });
    refused_training(
        &data,
        &dir.path().join("run"),
        &["manifest.json", "scenes[0].cameras[0] ('cam00')", "pose.rotation", "not a proper rotation"],
    );
}

#[test]
fn camera_that_sees_none_of_the_scene_box() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    // Turn camera 0 around (flip its x and z axes: still a proper rotation).
    edit_manifest(&data, |m| {
        let cam = &mut m["scenes"][0]["cameras"][0];
        for row in [0, 2] {
            for col in 0..3 {
                let v = &mut cam["rotation"][row][col];
                *v = (-v.as_f64().unwrap()).into();
            }
            let t = &mut cam["translation"][row];
            *t = (-t.as_f64().unwrap()).into();
        }
    });
    refused_training(
        &data,
        &dir.path().join("run"),
        &["manifest.json", "scenes[0].cameras[0]", "camera 'cam00' sees none of the scene box"],
    );
}

#[test]
fn empty_view_list() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    edit_manifest(&data, |m| m["frames"][1]["views"] = serde_json::json!([]));
    refused_training(&data, &dir.path().join("run"), &["manifest.json", "frames[1].views", "has no views"]);
}

/// One view only is accepted: the model takes any number of views (the lifting averages over
/// them), so a single-camera dataset trains and evaluates.
#[test]
fn one_view_only_trains_and_evaluates() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    edit_manifest(&data, |m| {
        for f in m["frames"].as_array_mut().unwrap() {
            f["views"].as_array_mut().unwrap().truncate(1);
        }
    });
    let run = dir.path().join("run");
    let o = train(&data, &run, &["--steps", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = sslcounter(&["eval", "--data", path(&data), "--run", path(&run), "--split", "test"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval-test.json")).unwrap()).unwrap();
    assert_eq!(eval["per_view"].as_array().map(Vec::len), Some(1), "{eval}");
    assert!(eval["scene"]["mae"].as_f64().is_some_and(f64::is_finite), "{eval}");
}

#[test]
fn manifest_of_a_newer_format_version() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    edit_manifest(&data, |m| m["format_version"] = 99.into());
    refused_training(
        &data,
        &dir.path().join("run"),
        &["manifest.json", "format_version", "unknown format version 99"],
    );
}

#[test]
fn broken_maps() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    let density = first_view_file(&data, "density");
    let good = std::fs::read(&density).unwrap();
    // Truncated.
    std::fs::write(&density, &good[..good.len() - 3]).unwrap();
    refused_training(&data, &run, &[path(&density), "frames[0].views[0].density", "truncated"]);
    // A NaN in the data.
    let mut nan = good.clone();
    let at = nan.len() - 4;
    nan[at..].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&density, &nan).unwrap();
    refused_training(&data, &run, &[path(&density), "frames[0].views[0].density", "non-finite value NaN"]);
    // Not an .npy file at all.
    std::fs::write(&density, b"density as text").unwrap();
    refused_training(&data, &run, &[path(&density), "magic"]);
}

#[test]
fn checkpoint_from_another_config() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for (run, seed) in [(&a, "1"), (&b, "2")] {
        let o = train(&data, run, &["--steps", "2", "--seed", seed]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    // Run a's checkpoint copied into run b, newer than b's own.
    let foreign = b.join("checkpoints/step-000009");
    std::fs::create_dir_all(&foreign).unwrap();
    for f in std::fs::read_dir(a.join("checkpoints/step-000002")).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), foreign.join(f.file_name())).unwrap();
    }
    let before = snapshot(&b);
    let state = foreign.join("state.json");
    let o = sslcounter(&["eval", "--data", path(&data), "--run", path(&b)]);
    assert_refused(&o, &[path(&state), "config_hash", "written by another run"]);
    let o = train(&data, &b, &["--steps", "2", "--seed", "2", "--resume"]);
    assert_refused(&o, &[path(&state), "config_hash", "written by another run"]);
    assert_eq!(snapshot(&b), before, "the refused commands changed the run directory");
    // A checkpoint whose weights are cut short is refused, naming the file.
    std::fs::remove_dir_all(&foreign).unwrap();
    let model = b.join("checkpoints/step-000002/model.mpk");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let o = sslcounter(&["eval", "--data", path(&data), "--run", path(&b)]);
    assert_refused(&o, &[path(&model), "checkpoint"]);
    assert!(!b.join("eval-test.json").exists());
}

#[test]
fn config_with_an_unknown_key() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let config = dir.path().join("my-config.json");
    let mut value = serde_json::to_value(sslcounter_train::TrainConfig::tiny()).unwrap();
    value["weights"]["ssl_colour_weight"] = 1.0.into();
    std::fs::write(&config, value.to_string()).unwrap();
    let run = dir.path().join("run");
    let o = train(&data, &run, &["--config", path(&config)]);
    assert_refused(&o, &[path(&config), "unknown field `ssl_colour_weight`"]);
    assert_no_result(&run);
}

#[test]
fn labeled_fraction_outside_zero_one() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    for bad in ["0", "1.5", "-0.2", "NaN"] {
        let o = train(&data, &run, &["--steps", "2", &format!("--labeled-fraction={bad}")]);
        assert_refused(&o, &["labeled_fraction", "must be in (0, 1]"]);
        assert!(!run.exists(), "a refused run created its directory");
    }
    // In a config file, the message names the file too.
    let config = dir.path().join("fraction.json");
    let value = serde_json::to_value(sslcounter_train::TrainConfig {
        labeled_fraction: 0.0,
        ..sslcounter_train::TrainConfig::tiny()
    })
    .unwrap();
    std::fs::write(&config, value.to_string()).unwrap();
    let o = train(&data, &run, &["--config", path(&config)]);
    assert_refused(&o, &[path(&config), "labeled_fraction", "must be in (0, 1]"]);
    assert!(!run.exists());
}

#[test]
fn output_directory_that_holds_another_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    let o = train(&data, &run, &["--steps", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = snapshot(&run);
    // Another config (another seed) into the same directory.
    let o = train(&data, &run, &["--steps", "2", "--seed", "5"]);
    assert_refused(&o, &[path(&run.join("run.json")), "config_hash", "holds another run"]);
    // The same config again without --resume would restart over the finished run.
    let o = train(&data, &run, &["--steps", "2"]);
    assert_refused(&o, &[path(&run.join("checkpoints")), "already holds a checkpoint", "--resume"]);
    assert_eq!(snapshot(&run), before, "a refused command changed the run directory");
    // A directory holding something else than a run.
    let other = dir.path().join("photos");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("holiday.jpg"), b"not a run").unwrap();
    let o = train(&data, &other, &["--steps", "2"]);
    assert_refused(&o, &[path(&other), "not empty and holds no run.json"]);
    assert_no_result(&other);
}

#[test]
fn view_image_outside_the_dataset_directory() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let run = dir.path().join("run");
    let manifest_path = data.join("manifest.json");
    // Climbing out with `..`: refused before anything is opened.
    edit_manifest(&data, |m| m["frames"][0]["views"][0]["image"] = "../../../../etc/passwd".into());
    refused_training(
        &data,
        &run,
        &[path(&manifest_path), "frames[0].views[0].image", "`../../../../etc/passwd` climbs out"],
    );
    // An absolute path, even to a real image of the right size.
    let elsewhere = dir.path().join("elsewhere.png");
    let image = first_view_file(&data, "density").with_file_name("image.png");
    std::fs::copy(&image, &elsewhere).unwrap();
    edit_manifest(&data, |m| m["frames"][0]["views"][0]["image"] = path(&elsewhere).into());
    refused_training(&data, &run, &[path(&manifest_path), "frames[0].views[0].image", "is absolute"]);
}

#[cfg(unix)]
#[test]
fn symbolic_link_pointing_outside_the_dataset_directory() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let image = first_view_file(&data, "image");
    let outside = dir.path().join("outside.png");
    std::fs::rename(&image, &outside).unwrap();
    std::os::unix::fs::symlink(&outside, &image).unwrap();
    refused_training(
        &data,
        &dir.path().join("run"),
        &["manifest.json", "frames[0].views[0].image", "symbolic link", "outside.png"],
    );
}
