//! The command line end to end on the tiny preset, and its refusals of bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::Path;
use std::process::{Command, Output};

fn sslcounter(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sslcounter")).args(args).env("RUST_LOG", "warn").output().expect("runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

#[test]
fn synth_train_eval_on_tiny() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let run = dir.path().join("run");
    let o = sslcounter(&["synth", "--preset", "pets", "--size", "tiny", "--out", path(&data)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(data.join("manifest.json").exists());
    let o =
        sslcounter(&["train", "--data", path(&data), "--out", path(&run), "--steps", "3", "--model", "tiny"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in ["run.json", "config.json", "model.json", "metrics.jsonl"] {
        assert!(run.join(f).exists(), "{f} written");
    }
    let o = sslcounter(&["eval", "--data", path(&data), "--run", path(&run), "--split", "test"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("scene MAE/NAE"), "{text}");
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval-test.json")).unwrap()).unwrap();
    assert!(eval["scene"]["mae"].as_f64().is_some_and(f64::is_finite));
}

/// The README's main job at the tiny size: both runs, the comparison table, `results.json` and
/// the figures.
#[test]
fn the_demo_trains_both_models_and_writes_its_results() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let o = sslcounter(&["demo", "--size", "tiny", "--steps", "2", "--out", path(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("late fusion (MVMS-style)"));
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    for key in ["sslcounter", "no_ssl", "late_fusion", "constant"] {
        assert!(results[key]["scene"]["mae"].as_f64().is_some_and(f64::is_finite), "{key}: {results}");
    }
    // SSLCounter makes the supervised-only run's two supervised steps and its unlabeled ones.
    assert!(results["ssl_steps"].as_u64().unwrap() > 2, "{results}");
    for run in ["run-ssl", "run-no-ssl"] {
        assert!(out.join(run).join("checkpoints").is_dir(), "{run}");
    }
    let figures = std::fs::read_dir(out.join("figures")).unwrap().count();
    assert!(figures >= 2, "{figures} figures");
}

/// Trains one step on the tiny synthetic set into `run` with `flags` and returns the run's saved
/// config.
fn train_one_step(run: &Path, flags: &[&str]) -> serde_json::Value {
    let mut args = vec!["train", "--size", "tiny", "--out", path(run), "--steps", "1"];
    args.extend(flags);
    let o = sslcounter(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap()
}

/// Every field of the training config is a flag of `train`; a flag overrides that field only, of
/// the preset or of a --config file, and --no-ssl applies before the flags.
#[test]
fn the_training_config_is_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let help = String::from_utf8_lossy(&sslcounter(&["train", "--help"]).stdout).into_owned();
    let fields = serde_json::to_value(sslcounter_train::TrainConfig {
        batch_size: 2,
        equal_supervised_updates: true,
        max_unlabeled_per_labeled: Some(1.0),
        mirror: true,
        depth_loss: Some(sslcounter_train::DepthLoss::SsiDepth),
        density_consistency: sslcounter_train::DensityConsistency::ScaledComposite,
        weights: sslcounter_train::LossWeights { scene_count: 1.0, ..Default::default() },
        ..sslcounter_train::TrainConfig::tiny()
    })
    .unwrap();
    for (key, value) in fields.as_object().unwrap() {
        let flags: Vec<String> = match value.as_object() {
            Some(weights) => weights.keys().map(|k| format!("--weight-{}", k.replace('_', "-"))).collect(),
            None => vec![format!("--{}", key.replace('_', "-"))],
        };
        for flag in flags {
            assert!(help.contains(&flag), "{key}: no {flag} in\n{help}");
        }
    }
    // The help is text, not rustdoc: links read as code.
    assert!(!help.contains("[`") && help.contains("`TrainConfig::hash`"), "{help}");

    // Flags over the tiny preset: the named fields change, the others keep the preset's values.
    let flags = [
        "--learning-rate",
        "0.005",
        "--weight-ssl-depth",
        "0",
        "--ssl-on-val",
        "--density-consistency",
        "scaled_composite",
    ];
    let c = train_one_step(&dir.path().join("flags"), &flags);
    let tiny = serde_json::to_value(sslcounter_train::TrainConfig::tiny()).unwrap();
    assert_eq!((c["steps"].as_u64(), c["learning_rate"].as_f64()), (Some(1), Some(0.005)));
    assert_eq!(c["weights"]["ssl_depth"].as_f64(), Some(0.0));
    assert_eq!(c["ssl_on_val"], true);
    assert_eq!(c["density_consistency"], "scaled_composite");
    for key in ["model", "warmup_steps", "rays_per_view", "seed", "ssl_on_train"] {
        assert_eq!(c[key], tiny[key], "{key} kept from the preset");
    }
    assert_eq!(c["weights"]["ssl_colour"], tiny["weights"]["ssl_colour"]);

    // Flags over a config file: the file's values stay where no flag names them.
    let file = dir.path().join("config.json");
    let from_file = sslcounter_train::TrainConfig {
        learning_rate: 0.007,
        seed: 5,
        ..sslcounter_train::TrainConfig::tiny()
    };
    std::fs::write(&file, serde_json::to_string(&from_file).unwrap()).unwrap();
    let c = train_one_step(&dir.path().join("file"), &["--config", path(&file), "--ssl-on-train", "false"]);
    assert_eq!((c["learning_rate"].as_f64(), c["seed"].as_u64()), (Some(0.007), Some(5)));
    assert_eq!((c["steps"].as_u64(), &c["ssl_on_train"]), (Some(1), &serde_json::json!(false)));

    // --no-ssl first, then the flags.
    let c = train_one_step(&dir.path().join("no-ssl"), &["--no-ssl", "--ssl-on-val"]);
    assert_eq!((&c["ssl_on_train"], &c["ssl_on_val"]), (&serde_json::json!(false), &serde_json::json!(true)));

    // A preset that does not exist, and a value of the wrong type, name the flag.
    for (flag, value) in [("--model", "huge"), ("--rays-per-view", "many")] {
        let o = sslcounter(&["train", "--size", "tiny", "--out", path(&dir.path().join("x")), flag, value]);
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(flag) && e.contains(value), "{e}");
    }
}

#[test]
fn synth_takes_frames_and_clips_per_split() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let args = ["synth", "--preset", "pets", "--size", "tiny", "--frames", "4,2,1", "--clips", "2,1,1"];
    let o = sslcounter(&[&args[..], &["--out", path(&data)]].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap();
    let source = manifest["source"].as_str().unwrap();
    assert!(source.contains("adjusted: frames (train, val, test) [4, 2, 1]"), "{source}");
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("train") && text.contains('4'), "{text}");
    // Three numbers or a clear refusal, and nothing written.
    let bad = dir.path().join("bad");
    let o =
        sslcounter(&["synth", "--preset", "cvcs", "--size", "tiny", "--clips", "2,1,1", "--out", path(&bad)]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--clips applies to presets split into clips"), "{}", stderr(&o));
    assert!(!bad.exists(), "nothing written for a refused configuration");
    let o = sslcounter(&["synth", "--size", "tiny", "--frames", "4,2", "--out", path(&bad)]);
    assert!(!o.status.success() && !bad.exists(), "{}", stderr(&o));
}

#[test]
fn synth_takes_scenes_and_clips_per_scene_for_cvcs() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let args = ["synth", "--preset", "cvcs", "--size", "tiny", "--scenes", "3,1,1", "--clips-per-scene", "2"];
    let o = sslcounter(&[&args[..], &["--out", path(&data)]].concat());
    assert!(o.status.success(), "{}", stderr(&o));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["scenes"].as_array().unwrap().len(), 5, "3 + 1 + 1 scenes");
    let frames = manifest["frames"].as_array().unwrap();
    let scene_of = |id: &serde_json::Value| {
        frames.iter().find(|f| &f["id"] == id).unwrap()["scene"].as_str().unwrap().to_string()
    };
    let train: std::collections::BTreeSet<String> =
        manifest["splits"]["train"].as_array().unwrap().iter().map(scene_of).collect();
    let test: std::collections::BTreeSet<String> =
        manifest["splits"]["test"].as_array().unwrap().iter().map(scene_of).collect();
    assert_eq!(train.len(), 3, "{train:?}");
    assert!(train.is_disjoint(&test), "{train:?} {test:?}");
    // The tiny preset's 2 frames per scene in 2 clips: 3 scenes x 2 frames for training.
    assert_eq!(manifest["splits"]["train"].as_array().unwrap().len(), 6);
    let source = manifest["source"].as_str().unwrap();
    assert!(source.contains("scenes: [3, 1, 1], clips_per_scene: 2"), "{source}");
    // Refused where the preset does not split by scene, or without a training scene; nothing
    // written.
    let bad = dir.path().join("bad");
    let o = sslcounter(&[
        "synth",
        "--preset",
        "pets",
        "--size",
        "tiny",
        "--scenes",
        "2,1,1",
        "--out",
        path(&bad),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--scenes and --clips-per-scene apply to presets split by scene"),
        "{}",
        stderr(&o)
    );
    let o = sslcounter(&[
        "synth",
        "--preset",
        "cvcs",
        "--size",
        "tiny",
        "--scenes",
        "0,1,1",
        "--out",
        path(&bad),
    ]);
    assert!(!o.status.success() && stderr(&o).contains("split_mode.scenes"), "{}", stderr(&o));
    assert!(!bad.exists(), "nothing written for a refused configuration");
}

#[test]
fn refuses_bad_input_with_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // A labeled fraction outside (0, 1].
    let o = sslcounter(&["train", "--size", "tiny", "--out", path(&run), "--labeled-fraction", "1.5"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("labeled_fraction: must be in (0, 1]"), "{}", stderr(&o));
    assert!(!run.join("run.json").exists(), "nothing written for a refused run");
    // A config with an unknown key, named with its file.
    let config = dir.path().join("config.json");
    let mut value = serde_json::to_value(sslcounter_train::TrainConfig::tiny()).unwrap();
    value["learnig_rate"] = serde_json::json!(0.1);
    std::fs::write(&config, value.to_string()).unwrap();
    let o = sslcounter(&["train", "--size", "tiny", "--out", path(&run), "--config", path(&config)]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("config.json") && e.contains("unknown field `learnig_rate`"), "{e}");
    // An output directory that already holds another run.
    let o = sslcounter(&["train", "--size", "tiny", "--out", path(&run), "--steps", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = sslcounter(&["train", "--size", "tiny", "--out", path(&run), "--steps", "2"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("holds another run"), "{}", stderr(&o));
    // A dataset directory that does not exist.
    let o = sslcounter(&["train", "--data", "/nonexistent/dataset", "--out", path(&dir.path().join("r2"))]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("/nonexistent/dataset"), "{}", stderr(&o));
}

#[test]
fn a_backend_that_was_not_compiled_in_is_a_clear_error() {
    let compiled = String::from_utf8_lossy(&sslcounter(&["backends"]).stdout).into_owned();
    assert!(compiled.lines().any(|l| l == "ndarray"), "{compiled}");
    if !compiled.lines().any(|l| l == "flex") {
        let dir = tempfile::tempdir().unwrap();
        let o = sslcounter(&["train", "--size", "tiny", "--backend", "flex", "--out", path(dir.path())]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("the flex backend was not compiled into this binary"), "{}", stderr(&o));
    }
}

/// Logs piped to a file or a CI log are plain text: no ANSI colour codes (ESC bytes) when
/// standard error is not a terminal, whatever `NO_COLOR` says.
#[test]
fn logs_to_a_pipe_carry_no_colour_codes() {
    let dir = tempfile::tempdir().unwrap();
    for no_color in [None, Some("1")] {
        let run = dir.path().join(format!("run-{}", no_color.is_some()));
        let mut c = Command::new(env!("CARGO_BIN_EXE_sslcounter"));
        c.args(["train", "--size", "tiny", "--model", "tiny", "--steps", "1", "--out", path(&run)])
            .env("RUST_LOG", "info")
            .env_remove("NO_COLOR");
        if let Some(v) = no_color {
            c.env("NO_COLOR", v);
        }
        let o = c.output().expect("runs");
        let e = stderr(&o);
        assert!(o.status.success(), "{e}");
        assert!(e.contains("INFO") && e.contains("training"), "an info line is logged: {e}");
        assert!(!o.stderr.contains(&0x1b), "an ANSI escape reached a pipe: {e:?}");
    }
}
