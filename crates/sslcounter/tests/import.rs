//! `sslcounter import` end to end: a directory in CityStreet's released layout (written by
//! `sslcounter_data::loaders::citystreet::write_example_layout`) becomes a dataset that `train`
//! reads; bad roots and occupied output directories are refused without touching anything.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use common::{path, snapshot, sslcounter, stderr, tiny_dataset, train};
use sslcounter_data::loaders::citystreet::write_example_layout;
use sslcounter_data::{read_dataset, Preset, Size, SynthConfig};

#[test]
fn a_citystreet_layout_imports_at_a_synthetic_size_and_trains() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("CityStreet");
    // Two training frames and one test frame (test frames start after 1234).
    let truth = write_example_layout(&root, &[636, 638, 1236], 676).unwrap();
    let data = dir.path().join("imported");
    let o = sslcounter(&[
        "import",
        "--layout",
        "citystreet",
        "--root",
        path(&root),
        "--out",
        path(&data),
        "--size",
        "tiny",
    ]);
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
    let o = sslcounter(&["import", "--layout", "citystreet", "--root", path(&missing), "--out", path(&out)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(!e.contains("panicked") && e.contains("no-such-root") && e.contains("image directory"), "{e}");
    assert!(!out.exists(), "a refused import created its output directory");

    // An existing dataset is never written over, by import or by synth.
    let data = tiny_dataset(dir.path());
    let before = snapshot(&data);
    let root = dir.path().join("CityStreet");
    write_example_layout(&root, &[636], 169).unwrap();
    let o = sslcounter(&["import", "--layout", "citystreet", "--root", path(&root), "--out", path(&data)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("already holds a dataset"), "{}", stderr(&o));
    let o = sslcounter(&["synth", "--preset", "pets", "--size", "tiny", "--out", path(&data)]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("manifest.json") && e.contains("already holds a dataset"), "{e}");
    assert_eq!(snapshot(&data), before, "a refused command changed the dataset");
}
