//! Load a real benchmark from its released layout and write it in the on-disk format (what
//! `sslcounter import` does), printing what was loaded.
//!
//! ```text
//! cargo run --example load_real_dataset -- citystreet ~/data/CityStreet OUT   # your copy
//! cargo run --example load_real_dataset -- citystreet EXAMPLE OUT             # writes EXAMPLE first
//! ```
//! With a root that does not exist yet and the `citystreet` layout, a small example directory
//! in CityStreet's layout (grey images, four heads per frame) is written there first.

use std::path::PathBuf;

use sslcounter_data::loaders::citystreet::write_example_layout;
use sslcounter_data::{load_benchmark, write_dataset, LoadOptions, Preset, Size, SynthConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [layout, root, out] = args.as_slice() else {
        anyhow::bail!("usage: load_real_dataset LAYOUT ROOT OUT (LAYOUT: pets, citystreet, cvcs)");
    };
    let layout: Preset = layout.parse()?;
    let (root, out) = (PathBuf::from(root), PathBuf::from(out));
    if layout == Preset::CityStreet && !root.exists() {
        // 40 training frames (numbers up to 1234) and 5 test frames.
        let frames: Vec<u32> = (636..716).step_by(2).chain((1236..1246).step_by(2)).collect();
        write_example_layout(&root, &frames, 676)?;
        println!("wrote an example CityStreet layout to {}", root.display());
    }
    // At the image width and density grids of the `small` synthetic preset, the last four
    // training frames held out for validation.
    let like = SynthConfig::preset(layout, Size::Small, 0);
    let options = LoadOptions {
        width: Some(like.width),
        density: like.density,
        val_count: 4,
        ..LoadOptions::default()
    };
    let dataset = load_benchmark(layout, &root, &options)?;
    for sample in dataset.samples.iter().take(3) {
        let frame = sample.frame();
        let views: Vec<String> = frame
            .views
            .iter()
            .map(|v| format!("{} {}x{}", v.camera_id, v.camera.width, v.camera.height))
            .collect();
        println!("{}: {}", frame.id, views.join(", "));
    }
    let splits = &dataset.splits;
    println!(
        "{} frames: {} train, {} val, {} test",
        dataset.samples.len(),
        splits.train.len(),
        splits.val.len(),
        splits.test.len()
    );
    let manifest = write_dataset(&dataset, &out)?;
    println!("wrote {}", manifest.display());
    Ok(())
}
