//! Generator speed: `cargo bench -p sslcounter-bench --bench generator [-- OUT.json] [--quick]`.
//!
//! Renders frames of every preset at the `tiny` and `small` sizes (and `full` without
//! `--quick`) and writes frames per second (all views of a frame) as JSON to `OUT.json`
//! (default `bench/generator.json` at the workspace root).
#![allow(missing_docs)]

use std::path::PathBuf;

use sslcounter_bench::generator::measure_generator_speed;
use sslcounter_data::{Preset, Size};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let out = args
        .iter()
        .find(|a| !a.starts_with("--"))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../bench/generator.json"));
    let sizes: &[(Size, usize)] = if quick {
        &[(Size::Tiny, 4), (Size::Small, 2)]
    } else {
        &[(Size::Tiny, 16), (Size::Small, 8), (Size::Full, 2)]
    };
    let mut results = Vec::new();
    for preset in Preset::ALL {
        for &(size, frames) in sizes {
            let speed = measure_generator_speed(preset, size, frames, 0)?;
            println!(
                "{:<10} {:<5} {:>4}x{:<4} {:>7.2} frames/s",
                preset.name(),
                size.name(),
                speed.image_size.0,
                speed.image_size.1,
                speed.frames_per_second
            );
            results.push(speed);
        }
    }
    let report = serde_json::json!({
        "schema": "sslcounter-data/generator-bench/v1",
        "threads": std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0),
        "results": results,
    });
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(&out, serde_json::to_string_pretty(&report)?)?;
    println!("wrote {}", out.display());
    Ok(())
}
