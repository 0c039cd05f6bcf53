//! Helpers shared by the command-line test suites: run the built binary, make a tiny synthetic
//! dataset, edit its manifest, and look at what a run directory holds.
#![allow(dead_code)] // each test file uses its own subset

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `sslcounter` binary with `args`, quiet logging.
pub fn command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sslcounter"));
    c.args(args).env("RUST_LOG", "warn");
    c
}

/// Runs `sslcounter args` to completion.
pub fn sslcounter(args: &[&str]) -> Output {
    command(args).output().expect("the binary runs")
}

/// Standard error as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A path as `&str`.
pub fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Writes a tiny synthetic CityStreet-like dataset (4 frames of 3 views) to `dir/data`.
pub fn tiny_dataset(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    let o = sslcounter(&["synth", "--preset", "citystreet", "--size", "tiny", "--out", path(&data)]);
    assert!(o.status.success(), "synth: {}", stderr(&o));
    data
}

/// The dataset's manifest.
pub fn manifest(data: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap()).unwrap()
}

/// Rewrites the manifest after `edit`.
pub fn edit_manifest(data: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let mut m = manifest(data);
    edit(&mut m);
    std::fs::write(data.join("manifest.json"), serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

/// A file of frame 0, view 0 named by the manifest (`image`, `density`, ...).
pub fn first_view_file(data: &Path, key: &str) -> PathBuf {
    data.join(manifest(data)["frames"][0]["views"][0][key].as_str().unwrap())
}

/// `sslcounter train` on `data` into `run`, tiny model, with extra flags.
pub fn train(data: &Path, run: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["train", "--data", path(data), "--out", path(run), "--model", "tiny"];
    args.extend_from_slice(extra);
    sslcounter(&args)
}

/// Every file below `dir` with its contents (empty when `dir` is absent).
pub fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            if e.file_type().unwrap().is_dir() {
                stack.push(e.path());
            } else {
                out.insert(e.path(), std::fs::read(e.path()).unwrap());
            }
        }
    }
    out
}

/// Whether a process holds the OS lock of the run directory `run` (its `LOCK` file).
pub fn run_is_locked(run: &Path) -> bool {
    let file = std::fs::File::open(run.join("LOCK")).expect("the run directory has a LOCK file");
    matches!(file.try_lock(), Err(std::fs::TryLockError::WouldBlock))
}
