#![no_main]

// The harness bodies are shared with the crate's replay test (see `harness/geometry.rs`).
#[allow(dead_code)]
#[path = "../harness/data.rs"]
mod harness;

libfuzzer_sys::fuzz_target!(|data: &[u8]| harness::npy(data));
