//! Training on the tiny preset with each of the four prior providers: the synthetic generator's
//! prior, prior files beside the dataset, the geometric prior, and an ONNX depth network
//! (the committed fixture). Each run's depth term must follow the dataset's declared kind.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::PathBuf;

use burn::backend::{Autodiff, NdArray};
use sslcounter_data::{
    generate, geometric_prior, read_dataset, with_geometric_priors, write_synthetic, Dataset, DepthPriorKind,
    Preset, PriorEncoding, PriorSetManifest, Size, SynthConfig,
};
use sslcounter_prior::{write_network_priors, write_prior_set, DepthNet, DepthNetConfig, PriorSetSpec};
use sslcounter_train::{train, DepthLoss, RunDir, TrainConfig, TrainOptions};

/// This crate's directory, read when the test runs (cargo sets `CARGO_MANIFEST_DIR` for it), so
/// that a test binary reused from another checkout of the workspace looks in this one; the
/// compile-time value is the fallback when the binary is run by hand.
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}

type B = Autodiff<NdArray<f32>>;

fn config() -> TrainConfig {
    TrainConfig {
        steps: 3,
        rays_per_view: 24,
        samples_per_ray: 8,
        checkpoint_every: 100,
        labeled_fraction: 0.5,
        ..TrainConfig::tiny()
    }
}

fn synth() -> SynthConfig {
    SynthConfig::preset(Preset::Pets, Size::Tiny, 2)
}

/// Trains a few steps and returns the depth term of every step that computed one.
fn depth_terms(config: &TrainConfig, data: &Dataset) -> Vec<f64> {
    let dir = tempfile::tempdir().unwrap();
    let run = RunDir::open(dir.path(), &config.hash()).unwrap();
    let mut terms = Vec::new();
    train::<B>(config, data, &run, &TrainOptions::default(), &Default::default(), &mut |log| {
        terms.extend(log.terms.iter().filter(|(n, _)| n == "ssl_depth").map(|(_, v)| *v));
    })
    .unwrap();
    assert!(!terms.is_empty(), "the depth term ran");
    assert!(terms.iter().all(|t| t.is_finite() && *t >= 0.0), "{terms:?}");
    terms
}

/// Checks the declared kind, the loss chosen from it and that every view has a prior, then
/// trains (see [`depth_terms`]).
fn trains_with(data: &Dataset, kind: DepthPriorKind, loss: DepthLoss) -> Vec<f64> {
    assert_eq!(data.depth_prior, kind);
    assert_eq!(config().depth_loss_for(data.depth_prior).unwrap(), loss);
    for s in &data.samples {
        for v in &s.frame().views {
            let p = v.depth_prior.as_ref().expect("every view has a prior");
            assert!(p.data.iter().any(|x| *x > 0.0));
        }
    }
    depth_terms(&config(), data)
}

#[test]
fn provider_1_the_synthetic_prior_trains_with_ssi_in_disparity() {
    trains_with(&generate(&synth()).unwrap(), DepthPriorKind::RelativeDisparity, DepthLoss::SsiDisparity);
}

#[test]
fn provider_2_prior_files_beside_the_dataset_train_with_their_declared_kind() {
    let dir = tempfile::tempdir().unwrap();
    write_synthetic(&synth(), dir.path()).unwrap();
    // Relative depth (the geometric depth times an arbitrary 3), as a 16-bit PNG with a stated scale.
    let spec = PriorSetSpec {
        name: "relative".into(),
        manifest: PriorSetManifest {
            encoding: PriorEncoding::Png16,
            scale: 1e-3,
            ..PriorSetManifest::npy(DepthPriorKind::RelativeDepth, "test")
        },
        activate: true,
    };
    write_prior_set(
        dir.path(),
        &spec,
        |frame, _, view| {
            let mut m = geometric_prior(&view.camera, &frame.scene_box);
            m.data.iter_mut().for_each(|v| *v *= 3.0);
            Ok(m)
        },
        &mut || {},
    )
    .unwrap();
    assert!(dir.path().join("priors/relative/prior.json").exists());
    trains_with(&read_dataset(dir.path()).unwrap(), DepthPriorKind::RelativeDepth, DepthLoss::SsiDepth);
}

#[test]
fn provider_3_the_geometric_prior_trains_with_metric_mse() {
    let data = with_geometric_priors(&generate(&synth()).unwrap()).unwrap();
    let metric = trains_with(&data, DepthPriorKind::MetricDepth, DepthLoss::MetricMse);
    // Metric MSE is in square metres: far larger than the SSI terms of a relative prior.
    let relative = depth_terms(&config(), &generate(&synth()).unwrap());
    assert!(metric[0] > relative[0], "metric {metric:?} vs relative {relative:?}");
}

#[test]
fn provider_4_an_onnx_network_writes_priors_that_training_consumes() {
    let dir = tempfile::tempdir().unwrap();
    write_synthetic(&synth(), dir.path()).unwrap();
    let model = manifest_dir().join("tests/fixtures/tiny_depth.onnx");
    let mut net =
        DepthNet::load(&model, DepthNetConfig { input_size: Some(28), ..DepthNetConfig::default() }).unwrap();
    let spec = PriorSetSpec {
        name: "tiny_depth".into(),
        manifest: PriorSetManifest::npy(DepthPriorKind::RelativeDisparity, "fixture"),
        activate: true,
    };
    write_network_priors(dir.path(), &mut net, &spec, &mut || {}).unwrap();
    let with_net = read_dataset(dir.path()).unwrap();
    // The synthetic set has inline priors of the same kind, so the kind alone cannot show that the
    // network's set is the one read: every view's prior must differ from the inline one, read
    // from a second copy of the set written without the network.
    let plain_dir = tempfile::tempdir().unwrap();
    write_synthetic(&synth(), plain_dir.path()).unwrap();
    let plain = read_dataset(plain_dir.path()).unwrap();
    assert_eq!(with_net.samples.len(), plain.samples.len());
    for (a, b) in with_net.samples.iter().zip(&plain.samples) {
        for (va, vb) in a.frame().views.iter().zip(&b.frame().views) {
            let (pa, pb) =
                (va.depth_prior.as_ref().expect("a prior"), vb.depth_prior.as_ref().expect("a prior"));
            assert_ne!(pa.data, pb.data, "frame {}: the network's prior is not the one read", a.frame().id);
        }
    }
    trains_with(&with_net, DepthPriorKind::RelativeDisparity, DepthLoss::SsiDisparity);
}

#[test]
fn an_override_that_does_not_fit_the_kind_is_refused() {
    let data = generate(&synth()).unwrap();
    let config = TrainConfig { depth_loss: Some(DepthLoss::MetricMse), ..config() };
    let dir = tempfile::tempdir().unwrap();
    let run = RunDir::open(dir.path(), &config.hash()).unwrap();
    let Err(err) =
        train::<B>(&config, &data, &run, &TrainOptions::default(), &Default::default(), &mut |_| {})
    else {
        panic!("an override that does not fit is refused");
    };
    let msg = err.to_string();
    assert!(msg.contains("depth_loss") && msg.contains("relative_disparity"), "{msg}");
}
