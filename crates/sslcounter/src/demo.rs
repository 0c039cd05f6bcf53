//! `sslcounter demo`: synthesise, train, evaluate and draw figures in one command.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use sslcounter_data::{read_dataset, write_synthetic, Dataset, Preset, Size, Split, SynthConfig};
use sslcounter_render::RenderAutodiff;
use sslcounter_train::{constant_baseline, evaluate, TrainConfig, TrainOptions};

use crate::args::DemoArgs;
use crate::backend::BackendJob;
use crate::eval::print_table;
use crate::inspect;
use crate::train::{train_run, Meter};

pub(crate) struct DemoJob {
    pub(crate) args: DemoArgs,
}

impl BackendJob for DemoJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, backend_name: &str) -> Result<()> {
        let a = self.args;
        let start = Instant::now();
        let dataset = demo_dataset(&a, backend_name)?;
        let mut config = if a.size == Size::Tiny { TrainConfig::tiny() } else { TrainConfig::small() };
        if let Some(s) = a.steps {
            config.steps = s;
        }
        config.labeled_fraction = 0.7;
        // SSLCounter makes the supervised-only run's supervised updates (same labeled frames,
        // order and rays), with its unlabeled steps besides, so the two differ in the SSL terms.
        let ssl = TrainConfig { equal_supervised_updates: true, ..config.clone() };
        let no_ssl = config.clone().without_ssl();
        let (ssl_model, ssl_eval) =
            train_and_test::<B>(&ssl, &dataset, &a.out.join("run-ssl"), "SSLCounter", &device)?;
        let (base_model, base_eval) =
            train_and_test::<B>(&no_ssl, &dataset, &a.out.join("run-no-ssl"), "no SSL", &device)?;
        // The late-fusion baseline reads the supervised-only model's per-view density maps.
        let fusion_eval = sslcounter_train::evaluate_late_fusion(
            &base_model,
            &dataset,
            Split::Test,
            sslcounter_train::DEFAULT_PLANE_HEIGHT,
            no_ssl.density_scale,
            &device,
        )?;
        let constant = constant_baseline(&dataset, config.labeled_fraction, config.seed, Split::Test)?;
        let figures =
            demo_figures(&dataset, &ssl_model, &base_model, &config, &a.out.join("figures"), &device)?;
        let ssl_steps = sslcounter_train::step_plan(&ssl, &dataset)?.total_steps;
        let results = serde_json::json!({
            "sslcounter": ssl_eval, "no_ssl": base_eval, "late_fusion": fusion_eval, "constant": constant,
            "steps": config.steps, "ssl_steps": ssl_steps,
            "labeled_fraction": config.labeled_fraction,
            "backend": backend_name, "seconds": start.elapsed().as_secs_f64(),
        });
        sslcounter_train::run_dir::write_json_atomic(&a.out.join("results.json"), &results)?;
        println!(
            "\ntest split, {} labels, {} supervised steps each (SSLCounter: {ssl_steps} steps in all):",
            config.labeled_fraction, config.steps,
        );
        print_table(&[
            ("SSLCounter", &ssl_eval),
            ("no SSL (supervised only)", &base_eval),
            ("late fusion (MVMS-style)", &fusion_eval),
            ("constant (mean count)", &constant),
        ]);
        for f in &figures {
            println!("figure: {}", f.display());
        }
        println!(
            "\nwrote {} in {:.0} s",
            a.out.join("results.json").display(),
            start.elapsed().as_secs_f64()
        );
        Ok(())
    }
}

/// The demo's synthetic CityStreet twin under `OUT/data`, written on first use and read back.
fn demo_dataset(a: &DemoArgs, backend_name: &str) -> Result<Dataset> {
    let synth = SynthConfig::preset(Preset::CityStreet, a.size, 0);
    let data_dir = a.out.join("data");
    if !data_dir.join("manifest.json").exists() {
        write_synthetic(&synth, &data_dir)?;
    }
    let dataset = read_dataset(&data_dir)?;
    println!(
        "dataset: {} frames of {} views ({}x{}), backend {backend_name}",
        dataset.samples.len(),
        dataset.samples.first().map_or(0, |s| s.frame().views.len()),
        synth.width,
        synth.height
    );
    Ok(dataset)
}

/// Trains (or resumes) `config` in `dir` with the command line's own training entry point, then
/// evaluates the model on the test split.
fn train_and_test<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    dir: &Path,
    name: &str,
    device: &B::Device,
) -> Result<(sslcounter_train::System<B::InnerBackend>, sslcounter_train::Evaluation)> {
    let resume = TrainOptions { resume: true, stop_after: None };
    let model = train_run::<B>(config, dataset, dir, resume, device, name, &mut Meter::default())?;
    let eval = evaluate(&model, dataset, Split::Test, config.density_scale, device)?;
    Ok((model, eval))
}

/// The demo's figures for the first test frame: SSLCounter's renders of every view, and the
/// bird's-eye maps of ground truth, SSLCounter, the supervised-only model and late fusion.
pub(crate) fn demo_figures<B: sslcounter_render::RenderOps>(
    dataset: &Dataset,
    ssl: &sslcounter_train::System<B>,
    base: &sslcounter_train::System<B>,
    config: &TrainConfig,
    out: &Path,
    device: &B::Device,
) -> Result<Vec<PathBuf>> {
    let Some(sample) = dataset.split(Split::Test).next() else { return Ok(Vec::new()) };
    let frame = sample.frame();
    let grid = sslcounter_train::trainer::frame_grid(dataset, frame)?;
    let views: Vec<usize> = (0..frame.views.len()).collect();
    let settings = sslcounter_train::RenderSettings::default();
    let mut written = inspect::write_view_figures(ssl, frame, &grid, &views, &settings, out, device)?;
    let scale = config.density_scale;
    let predictions = [
        ("SSLCounter", sslcounter_train::predicted_birds_eye(ssl, frame, &grid, scale, device)?),
        ("no SSL", sslcounter_train::predicted_birds_eye(base, frame, &grid, scale, device)?),
        (
            "late fusion",
            sslcounter_train::fusion::late_fusion_birds_eye(
                base,
                frame,
                &grid,
                dataset.density.ground_cell_m,
                sslcounter_train::DEFAULT_PLANE_HEIGHT,
                scale,
                device,
            )?,
        ),
    ];
    written.push(inspect::write_birds_eye(frame, Some(sample.labels()), &predictions, out)?);
    Ok(written)
}
