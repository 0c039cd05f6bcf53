//! The `xtask` command line refuses bad arguments with a message that names them, before it
//! builds, trains or writes anything.
//!
//! These run the real binary (`CARGO_BIN_EXE_xtask`), which also makes `cargo test --workspace`
//! build it with the workspace's test features: `.ci/run` then runs the smoke reproduction with
//! that binary instead of building another one.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::process::{Command, Output};

fn xtask(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask")).args(args).output().expect("running xtask")
}

/// Fails, and says `needle` on stderr.
fn assert_refused(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "succeeded; stderr: {stderr}");
    assert!(stderr.contains(needle), "stderr does not say {needle:?}: {stderr}");
}

#[test]
fn an_unknown_profile_is_named() {
    let out = xtask(&["reproduce-tables", "--profile", "laptop"]);
    assert_refused(&out, "unknown profile 'laptop' (smoke, cpu, gpu)");
}

#[test]
fn a_missing_binary_is_named() {
    let missing = tempfile::tempdir().unwrap().path().join("sslcounter");
    let out = xtask(&["reproduce-tables", "--profile", "smoke", "--binary", missing.to_str().unwrap()]);
    assert_refused(&out, &format!("--binary {}: no such file", missing.display()));
}

#[test]
fn an_unknown_bench_backend_is_named_before_anything_runs() {
    let out = xtask(&["bench", "--report-only", "--backends", "ndarray,cuda"]);
    assert_refused(&out, "--backends: unknown backend 'cuda' (ndarray, flex, wgpu)");
}
