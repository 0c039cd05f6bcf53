//! Replays every saved fuzz input of the calibration parsers (`fuzz/corpus/<target>/`, and any
//! crash kept under `fuzz/artifacts/<target>/`) through the harness functions the cargo-fuzz
//! targets call, so that they are held to "never panic" without a fuzzing toolchain.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::Path;

use sslcounter_geometry::fuzzing;

fn replay(target: &str, harness: fn(&[u8])) {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz");
    let (count, panicked) = fuzzing::replay_saved_inputs(&fuzz, target, harness).unwrap();
    assert!(count > 0, "no saved inputs for fuzz target {target}");
    assert_eq!(panicked, None, "fuzz target {target} panics on this input");
}

#[test]
fn tsai_xml_corpus() {
    replay("tsai_xml", fuzzing::tsai_xml);
}

#[test]
fn cvcs_json_corpus() {
    replay("cvcs_json", fuzzing::cvcs_json);
}

#[test]
fn a_panicking_harness_is_reported() {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz");
    let (_, panicked) = fuzzing::replay_saved_inputs(&fuzz, "tsai_xml", |_| panic!("harness bug")).unwrap();
    assert!(panicked.is_some());
}
