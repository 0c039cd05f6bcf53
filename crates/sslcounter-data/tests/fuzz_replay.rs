//! Replays every saved fuzz input of the dataset readers (`fuzz/corpus/<target>/`, and any
//! crash kept under `fuzz/artifacts/<target>/`) through the harness functions the cargo-fuzz
//! targets call, so that they are held to "never panic" without a fuzzing toolchain.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::Path;

use sslcounter_data::fuzzing;
use sslcounter_geometry::fuzzing::replay_saved_inputs;

fn replay(target: &str, harness: fn(&[u8])) {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz");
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
