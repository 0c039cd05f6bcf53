//! Write a small directory in each MVDet layout (Wildtrack, MultiviewX), then load each back as
//! `sslcounter import --layout wildtrack | multiviewx` does, printing the calibration check.
//!
//! ```text
//! cargo run --example mvdet_layouts -- OUT
//! sslcounter import --layout multiviewx --root OUT/multiviewx --out data/mx --size tiny
//! ```
//! The directories are what a user with their own calibrated cameras produces (see
//! docs/datasets.md, "Counting on your own cameras"): `Image_subsets/C<k>/`,
//! `annotations_positions/`, and OpenCV FileStorage calibrations under `calibrations/`. Images are
//! grey; five people per frame.

use std::path::PathBuf;

use sslcounter_data::loaders::mvdet::{load_mvdet, write_example_layout, MvdetDataset};
use sslcounter_data::LoadOptions;

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).map_or_else(|| PathBuf::from("mvdet-examples"), PathBuf::from);
    for (dataset, cameras) in [(MvdetDataset::Wildtrack, 7), (MvdetDataset::MultiviewX, 6)] {
        let root = out.join(dataset.name());
        if root.exists() {
            anyhow::bail!("{}: exists; choose a new directory", root.display());
        }
        // 20 frames of 1920 x 1080 calibration pixels, stored at 480 x 270.
        write_example_layout(&root, dataset, cameras, 20, 480)?;
        let (loaded, check) = load_mvdet(&root, dataset, &LoadOptions::default())?;
        println!(
            "{}: wrote {} ({} frames of {} views: {} train, {} test)",
            dataset.name(),
            root.display(),
            loaded.samples.len(),
            cameras,
            loaded.splits.train.len(),
            loaded.splits.test.len()
        );
        println!("  {}", check.summary());
        for w in check.warnings() {
            println!("  warning: {w}");
        }
    }
    Ok(())
}
