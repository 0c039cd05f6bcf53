//! `sslcounter import` end to end: directories in CityStreet's released layout and in the MVDet
//! layout (written by the loaders' `write_example_layout`) become datasets that `train` reads;
//! bad roots and occupied output directories are refused without touching anything.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use std::path::Path;
use std::process::Output;

use common::{path, snapshot, sslcounter, stderr, tiny_dataset, train};
use sslcounter_data::loaders::citystreet::write_example_layout;
use sslcounter_data::{read_dataset, Preset, Size, SynthConfig};

/// `sslcounter import --layout LAYOUT --root ROOT --out OUT EXTRA...`.
fn import(layout: &str, root: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["import", "--layout", layout, "--root", path(root), "--out", path(out)];
    args.extend_from_slice(extra);
    sslcounter(&args)
}

#[test]
fn a_citystreet_layout_imports_at_a_synthetic_size_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("CityStreet");
    // Two training frames and one test frame (test frames start after 1234).
    let truth = write_example_layout(&root, &[636, 638, 1236], 676).unwrap();
    let data = dir.path().join("imported");
    let o = import("citystreet", &root, &data, &["--size", "tiny"]);
    assert!(o.status.success(), "import: {}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("imported 3 frames (2 train, 0 val, 1 test) of 3 views"), "{stdout}");

    let dataset = read_dataset(&data).unwrap();
    let like = SynthConfig::preset(Preset::CityStreet, Size::Tiny, 0);
    assert_eq!(dataset.density, like.density);
    for (sample, heads) in dataset.samples.iter().zip(&truth) {
        assert_eq!(sample.labels().scene_count, heads.len());
        for view in &sample.frame().views {
            assert_eq!(view.camera.width, like.width);
            assert_eq!(view.image.width, like.width);
        }
    }
    let o = train(&data, &dir.path().join("run"), &["--steps", "2"]);
    assert!(o.status.success(), "training on the import: {}", stderr(&o));
}

#[test]
fn bad_roots_and_occupied_outputs_are_refused_and_nothing_is_changed() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-root");
    let out = dir.path().join("out");
    let o = import("citystreet", &missing, &out, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(!e.contains("panicked") && e.contains("no-such-root") && e.contains("image directory"), "{e}");
    assert!(!out.exists(), "a refused import created its output directory");

    // An existing dataset is never written over, by import or by synth.
    let data = tiny_dataset(dir.path());
    let before = snapshot(&data);
    let root = dir.path().join("CityStreet");
    write_example_layout(&root, &[636], 169).unwrap();
    let o = import("citystreet", &root, &data, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("already holds a dataset"), "{}", stderr(&o));
    let o = sslcounter(&["synth", "--preset", "pets", "--size", "tiny", "--out", path(&data)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("manifest.json") && e.contains("already holds a dataset"), "{e}");
    assert_eq!(snapshot(&data), before, "a refused command changed the dataset");
}

/// Both MVDet layouts (written by `sslcounter_data::loaders::mvdet::write_example_layout`)
/// import: per-view counts are the visible boxes, the import report holds the feet-to-box
/// reprojection check, and the MultiviewX import trains, evaluates and predicts.
#[test]
fn mvdet_layouts_import_with_a_calibration_check_and_train() {
    use sslcounter_data::loaders::mvdet::{write_example_layout, MvdetDataset};
    let dir = tempfile::tempdir().unwrap();
    for dataset in [MvdetDataset::Wildtrack, MvdetDataset::MultiviewX] {
        let root = dir.path().join(dataset.name());
        write_example_layout(&root, dataset, 3, 10, 320).unwrap();
        let data = dir.path().join(format!("{}-imported", dataset.name()));
        let o = import(dataset.name(), &root, &data, &["--size", "tiny", "--val-count", "1"]);
        assert!(o.status.success(), "import: {}", stderr(&o));
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(stdout.contains("imported 10 frames (8 train, 1 val, 1 test) of 3 views"), "{stdout}");
        assert!(stdout.contains("feet-to-box reprojection: median"), "{stdout}");
        assert!(!stderr(&o).contains("WARN"), "{}", stderr(&o));
        let dataset_read = read_dataset(&data).unwrap();
        let first = std::fs::read_to_string(root.join(if dataset == MvdetDataset::Wildtrack {
            "annotations_positions/00000000.json"
        } else {
            "annotations_positions/00000.json"
        }))
        .unwrap();
        let people: serde_json::Value = serde_json::from_str(&first).unwrap();
        let labels = dataset_read.samples[0].labels();
        assert_eq!(labels.scene_count, people.as_array().unwrap().len());
        for (k, view) in labels.views.iter().enumerate() {
            let visible = people
                .as_array()
                .unwrap()
                .iter()
                .filter(|p| p["views"][k]["xmin"].as_f64() != Some(-1.0))
                .count();
            assert_eq!(view.count, visible, "{} view {k}", dataset.name());
        }
    }
    let data = dir.path().join("multiviewx-imported");
    let run = dir.path().join("run");
    let o = train(&data, &run, &["--steps", "2"]);
    assert!(o.status.success(), "training on the import: {}", stderr(&o));
    let o = sslcounter(&["eval", "--data", path(&data), "--run", path(&run), "--split", "test"]);
    assert!(o.status.success(), "eval: {}", stderr(&o));
    let manifest = data.join("manifest.json");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    let images: Vec<String> = m["frames"][0]["views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| data.join(v["image"].as_str().unwrap()).to_string_lossy().into_owned())
        .collect();
    let png = dir.path().join("prediction.png");
    let mut args =
        vec!["predict", "--run", path(&run), "--rig", path(&manifest), "--out", path(&png), "--images"];
    args.extend(images.iter().map(String::as_str));
    let o = sslcounter(&args);
    assert!(o.status.success(), "predict: {}", stderr(&o));
    assert!(png.exists());
}

/// A calibration that does not fit the boxes is imported with a warning naming the camera.
#[test]
fn a_calibration_that_misses_the_boxes_is_warned_about() {
    use sslcounter_data::loaders::mvdet::{write_example_layout, MvdetDataset};
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("mine");
    write_example_layout(&root, MvdetDataset::MultiviewX, 2, 3, 160).unwrap();
    // Camera 2's focal length a third too long.
    let intr = root.join("calibrations/intrinsic/intr_Camera2.xml");
    let text = std::fs::read_to_string(&intr).unwrap();
    std::fs::write(&intr, text.replacen("1.1e3", "1.5e3", 2)).unwrap();
    let data = dir.path().join("out");
    let o = import("multiviewx", &root, &data, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("camera C2: labelled feet project") && e.contains("check the calibration"), "{e}");
    assert!(!e.contains("camera C1"), "{e}");
}
