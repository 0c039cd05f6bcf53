//! `sslcounter import`: a benchmark in its released layout to the project's dataset format.

use std::time::Instant;

use anyhow::{Context, Result};
use sslcounter_data::{load_benchmark, load_mvdet, write_dataset, LoadOptions, SynthConfig};

use crate::args::{ImportArgs, Layout};

impl ImportArgs {
    /// The loader options these arguments ask for.
    pub(crate) fn options(&self) -> LoadOptions {
        let mut options = LoadOptions {
            prior_dir: self.prior_dir.clone(),
            prior_kind: self.prior_kind,
            val_count: self.val_count,
            views_per_item: self.views_per_item,
            seed: self.seed,
            cvcs_world_unit_m: self.cvcs_world_unit_m,
            person_height_m: self.person_height,
            reprojection_warn_px: self.reprojection_warn_px,
            ..LoadOptions::default()
        };
        if let Some(size) = self.size {
            let like = SynthConfig::preset(self.layout.like(), size, 0);
            options.width = Some(like.width);
            options.density = like.density;
        }
        if let Some(scale) = self.scale {
            options.scale = scale;
            options.width = None;
        }
        if self.width.is_some() {
            options.width = self.width;
        }
        options
    }
}

/// `sslcounter import`: loads a released layout and writes it in the on-disk format.
pub(crate) fn import(a: &ImportArgs) -> Result<()> {
    // Checked before the (long) load, so that a wrong --out costs nothing.
    if a.out.join("manifest.json").exists() {
        anyhow::bail!(
            "{}: already holds a dataset (manifest.json); import into a new directory",
            a.out.display()
        );
    }
    let start = Instant::now();
    let context = || format!("loading {} from {}", a.layout.name(), a.root.display());
    let (dataset, check) = match a.layout {
        Layout::Benchmark(p) => (load_benchmark(p, &a.root, &a.options()).with_context(context)?, None),
        Layout::Mvdet(d) => {
            let (dataset, check) = load_mvdet(&a.root, d, &a.options()).with_context(context)?;
            (dataset, Some(check))
        }
    };
    let manifest = write_dataset(&dataset, &a.out)?;
    let views = dataset.samples.first().map(|s| &s.frame().views);
    println!(
        "imported {} frames ({} train, {} val, {} test) of {} views ({}x{}) into {} in {:.1} s",
        dataset.samples.len(),
        dataset.splits.train.len(),
        dataset.splits.val.len(),
        dataset.splits.test.len(),
        views.map_or(0, Vec::len),
        views.and_then(|v| v.first()).map_or(0, |v| v.camera.width),
        views.and_then(|v| v.first()).map_or(0, |v| v.camera.height),
        manifest.display(),
        start.elapsed().as_secs_f64()
    );
    if let Some(check) = check {
        println!("{}", check.summary());
        for w in check.warnings() {
            tracing::warn!("{w}");
        }
    }
    Ok(())
}
