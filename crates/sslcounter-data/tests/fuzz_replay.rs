//! Replays every saved fuzz input of the dataset readers (`fuzz/corpus/<target>/`, and any
//! crash kept under `fuzz/artifacts/<target>/`) through the harness functions the cargo-fuzz
//! targets call (`fuzz/harness/`, included here), so that they are held to "never panic" without a fuzzing toolchain.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::PathBuf;

#[path = "../../../fuzz/harness/data.rs"]
mod fuzzing;
#[path = "../../../fuzz/harness/replay.rs"]
mod replay;

use replay::replay_saved_inputs;

/// This crate's directory, read when the test runs (cargo sets `CARGO_MANIFEST_DIR` for it), so
/// that a test binary reused from another checkout of the workspace looks in this one; the
/// compile-time value is the fallback when the binary is run by hand.
fn manifest_dir() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
}

fn replay(target: &str, harness: fn(&[u8])) {
    let fuzz = manifest_dir().join("../../fuzz");
    let (count, panicked) = replay_saved_inputs(&fuzz, target, harness).unwrap();
    assert!(count > 0, "no saved inputs for fuzz target {target}");
    assert_eq!(panicked, None, "fuzz target {target} panics on this input");
}

#[test]
fn manifest_corpus() {
    replay("manifest", fuzzing::manifest);
}

#[test]
fn via_corpus() {
    replay("via", fuzzing::via);
}

#[test]
fn npy_corpus() {
    replay("npy", fuzzing::npy);
}
