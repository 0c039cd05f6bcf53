//! `predict`, `render` and the loss curve end to end on the tiny preset.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::Path;
use std::process::{Command, Output};

fn sslcounter(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sslcounter")).args(args).env("RUST_LOG", "warn").output().expect("runs")
}

fn check(o: &Output) -> String {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

#[test]
fn train_then_predict_and_render() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let run = dir.path().join("run");
    check(&sslcounter(&["synth", "--preset", "citystreet", "--size", "tiny", "--out", path(&data)]));
    check(&sslcounter(&[
        "train",
        "--data",
        path(&data),
        "--out",
        path(&run),
        "--steps",
        "4",
        "--model",
        "tiny",
    ]));
    let curve = image::open(run.join("loss_curve.png")).unwrap();
    assert_eq!((curve.width(), curve.height()), (800, 480));

    // render: four panels per view and a bird's-eye panel, as PNG files that decode.
    let figures = dir.path().join("figures");
    let text = check(&sslcounter(&[
        "render",
        "--data",
        path(&data),
        "--run",
        path(&run),
        "--stride",
        "2",
        "--samples",
        "8",
        "--view",
        "1",
        "--out",
        path(&figures),
    ]));
    let written: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("wrote ")).collect();
    assert_eq!(written.len(), 2, "{text}");
    let panels = image::open(written[0]).unwrap().to_rgb8();
    assert!(written[0].contains("view1"));
    assert!(panels.width() > 4 * panels.height() / 2, "four panels side by side: {:?}", panels.dimensions());
    assert!(written[1].contains("birds-eye"));
    image::open(written[1]).unwrap();

    // gradients: one row per loss term, at the checkpoint and at the initial weights, in JSON.
    for (extra, step) in [(None, 4), (Some("--at-init"), 0)] {
        let mut args = vec!["gradients", "--data", path(&data), "--run", path(&run), "--frames", "1"];
        args.extend(extra);
        let text = check(&sslcounter(&args));
        let record: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(run.join(format!("gradients-train-step{step}.json"))).unwrap(),
        )
        .unwrap();
        let terms = record["terms"].as_array().unwrap();
        let names: Vec<&str> = terms.iter().map(|t| t["term"].as_str().unwrap()).collect();
        assert!(names.contains(&"image_density") && names.contains(&"ssl_colour"), "{names:?}");
        for t in terms {
            assert!(text.contains(t["term"].as_str().unwrap()), "{text}");
            let encoder = t["norms"]["encoder"].as_f64().unwrap();
            assert!(encoder.is_finite() && encoder >= 0.0, "{t}");
        }
        assert!(terms[0]["norms"]["encoder"].as_f64().unwrap() > 0.0, "{}", terms[0]);
    }
    let o = sslcounter(&["gradients", "--data", path(&data), "--run", path(&run), "--frames", "0"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--frames"));

    // predict: the first test frame's images with the dataset manifest as the rig file.
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap();
    let id = manifest["splits"]["test"][0].as_str().unwrap();
    let frame = manifest["frames"].as_array().unwrap().iter().find(|f| f["id"] == id).unwrap();
    let images: Vec<String> = frame["views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| data.join(v["image"].as_str().unwrap()).display().to_string())
        .collect();
    let out = dir.path().join("bev.png");
    let rig = data.join("manifest.json");
    let mut args = vec!["predict", "--run", path(&run), "--rig", path(&rig), "--out", path(&out), "--images"];
    args.extend(images.iter().map(String::as_str));
    let text = check(&sslcounter(&args));
    let count: f64 = text
        .lines()
        .find_map(|l| l.strip_prefix("scene count: "))
        .expect("prints the count")
        .parse()
        .unwrap();
    assert!(count.is_finite() && count >= 0.0);
    assert_eq!(text.lines().filter(|l| l.starts_with("view ")).count(), images.len(), "{text}");
    image::open(&out).unwrap();

    // The same images in the wrong number, or a missing one, are refused with the file named.
    let o = sslcounter(&["predict", "--run", path(&run), "--rig", path(&rig), "--images", &images[0]]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("images for a rig of"));
    let mut args = vec!["predict", "--run", path(&run), "--rig", path(&rig), "--images"];
    args.extend(images.iter().map(String::as_str));
    let missing = dir.path().join("missing.png");
    let last = args.len() - 1;
    args[last] = path(&missing);
    let o = sslcounter(&args);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("missing.png"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
