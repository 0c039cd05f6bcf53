//! The ONNX path on the committed fixture models (`tests/fixtures/make_fixtures.py`): shapes,
//! Depth Anything's default input size, prior files, and refusals that name shapes and files.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::PathBuf;

use sslcounter_data::{
    read_dataset, write_synthetic, DepthPriorKind, Preset, PriorSet, PriorSetManifest, RgbImage, Size,
    SynthConfig,
};
use sslcounter_prior::{write_network_priors, DepthNet, DepthNetConfig, PriorError, PriorSetSpec};

/// This crate's directory, read when the test runs (cargo sets `CARGO_MANIFEST_DIR` for it), so
/// that a test binary reused from another checkout of the workspace looks in this one; the
/// compile-time value is the fallback when the binary is run by hand.
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}

fn fixture(name: &str) -> PathBuf {
    manifest_dir().join("tests/fixtures").join(name)
}

fn small() -> DepthNetConfig {
    DepthNetConfig { input_size: Some(28), ..DepthNetConfig::default() }
}

fn gradient_image(width: u32, height: u32) -> RgbImage {
    let mut data = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            data.extend([(x * 255 / width) as u8, (y * 255 / height) as u8, 128]);
        }
    }
    RgbImage { width, height, data }
}

#[test]
fn the_fixture_predicts_a_positive_map_at_image_resolution() {
    let image = gradient_image(40, 30);
    for name in ["tiny_depth.onnx", "tiny_depth_4d.onnx"] {
        let mut net = DepthNet::load(&fixture(name), small()).unwrap();
        assert_eq!(net.fixed_input(), None, "{name}: free H and W");
        // Shorter side 30 -> 28, longer 40 * 28 / 30 = 37.3 -> 42 (multiples of 14).
        assert_eq!(net.input_hw(40, 30), [28, 42]);
        let map = net.predict(&image, "test image").unwrap();
        assert_eq!(map.shape(), [30, 40]);
        assert!(map.data.iter().all(|v| v.is_finite() && *v > 0.0), "{name}: softplus output");
        let spread = map.data.iter().copied().fold(f32::MIN, f32::max)
            - map.data.iter().copied().fold(f32::MAX, f32::min);
        assert!(spread > 1e-3, "{name}: the map varies over the image");
    }
}

#[test]
fn depth_anything_defaults_run_at_518() {
    let mut net = DepthNet::load(&fixture("tiny_depth.onnx"), DepthNetConfig::default()).unwrap();
    // 64 x 518 / 48 = 690.7 rounds to 686 = 49 x 14 (Depth Anything rounds to the nearest multiple).
    assert_eq!(net.input_hw(64, 48), [518, 686]);
    assert_eq!(net.input_hw(518, 518), [518, 518]);
    let map = net.predict(&gradient_image(64, 48), "default size").unwrap();
    assert_eq!(map.shape(), [48, 64]);
}

#[test]
fn a_fixed_input_size_is_used_as_it_is() {
    let mut net = DepthNet::load(&fixture("tiny_depth_fixed28.onnx"), DepthNetConfig::default()).unwrap();
    assert_eq!(net.fixed_input(), Some([28, 28]));
    assert_eq!(net.input_hw(40, 30), [28, 28], "the image is stretched to the model's size");
    let map = net.predict(&gradient_image(40, 30), "fixed").unwrap();
    assert_eq!(map.shape(), [30, 40]);
    // The same size may be asked for; another is refused, naming both.
    DepthNet::load(&fixture("tiny_depth_fixed28.onnx"), small()).unwrap();
    let other = DepthNetConfig { input_size: Some(32), ..DepthNetConfig::default() };
    let err = DepthNet::load(&fixture("tiny_depth_fixed28.onnx"), other).unwrap_err().to_string();
    assert!(err.contains("[1, 3, 28, 28] (fixed)") && err.contains("input size of 32"), "{err}");
}

#[test]
fn models_that_do_not_fit_are_refused_with_their_shapes() {
    let err = DepthNet::load(&fixture("wrong_input.onnx"), small()).unwrap_err();
    assert!(matches!(err, PriorError::InputShape { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("wrong_input.onnx") && msg.contains("[1, 1, H, W]") && msg.contains("[1, 3, H, W]"),
        "{msg}"
    );

    let mut net = DepthNet::load(&fixture("wrong_output.onnx"), small()).unwrap();
    let err = net.predict(&gradient_image(28, 28), "img").unwrap_err();
    assert!(matches!(err, PriorError::OutputShape { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("[1, 3, 28, 28]") && msg.contains("wrong_output.onnx"), "{msg}");

    let mut net = DepthNet::load(&fixture("nan_output.onnx"), small()).unwrap();
    let err = net.predict(&gradient_image(28, 28), "frame f view 0").unwrap_err();
    assert!(matches!(err, PriorError::NonFinite { .. }), "{err}");
    assert!(err.to_string().contains("frame f view 0"), "{err}");

    let err = DepthNet::load(&fixture("no_such_model.onnx"), small()).unwrap_err();
    assert!(err.to_string().contains("no_such_model.onnx"), "{err}");
    let not_onnx = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(not_onnx.path(), b"not a model").unwrap();
    let err = DepthNet::load(not_onnx.path(), small()).unwrap_err();
    assert!(matches!(err, PriorError::Model { .. }), "{err}");

    let bad = DepthNetConfig { std: [0.2, 0.0, 0.2], ..small() };
    let err = DepthNet::load(&fixture("tiny_depth.onnx"), bad).unwrap_err();
    assert!(err.to_string().contains("std"), "{err}");
}

#[test]
fn network_priors_are_written_as_a_prior_set_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    write_synthetic(&SynthConfig::preset(Preset::Pets, Size::Tiny, 1), dir.path()).unwrap();
    let mut net = DepthNet::load(&fixture("tiny_depth.onnx"), small()).unwrap();
    let spec = PriorSetSpec {
        name: "tiny-net".into(),
        manifest: PriorSetManifest::npy(DepthPriorKind::RelativeDisparity, "tiny_depth.onnx"),
        activate: true,
    };
    let mut views = 0;
    let set = write_network_priors(dir.path(), &mut net, &spec, &mut || views += 1).unwrap();
    let data = read_dataset(dir.path()).unwrap();
    let total: usize = data.samples.iter().map(|s| s.frame().views.len()).sum();
    assert_eq!(views, total);
    assert_eq!(data.depth_prior, DepthPriorKind::RelativeDisparity);
    let s = &data.samples[0];
    let v = &s.frame().views[0];
    let expected = net.predict(&v.image, "again").unwrap();
    assert_eq!(v.depth_prior.as_ref(), Some(&expected));
    assert!(set.path_of(&s.frame().id, 0, &v.camera_id).exists());
    assert_eq!(PriorSet::open(&dir.path().join("priors/tiny-net")).unwrap(), set);
    // With the active set deleted the dataset no longer opens for training, but priors can be
    // computed again.
    std::fs::remove_dir_all(dir.path().join("priors/tiny-net")).unwrap();
    assert!(read_dataset(dir.path()).unwrap_err().to_string().contains("prior_set"));
    write_network_priors(dir.path(), &mut net, &spec, &mut || {}).unwrap();
    assert_eq!(read_dataset(dir.path()).unwrap().samples.len(), data.samples.len());
    // A bad set name is refused before anything is written.
    let bad = PriorSetSpec { name: "../x".into(), ..spec };
    assert!(write_network_priors(dir.path(), &mut net, &bad, &mut || {})
        .unwrap_err()
        .to_string()
        .contains("name"));
}
