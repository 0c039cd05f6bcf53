//! `predict` and `render`: a trained run applied to new images, and the paper's qualitative
//! figures (rendered colour, depth and density of a view; bird's-eye density maps).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use burn::tensor::backend::Backend;
use clap::Args;
use sslcounter_data::{Frame, Labels, Rig};
use sslcounter_geometry::VoxelGrid;
use sslcounter_model::SslCounterConfig;
use sslcounter_render::{RenderAutodiff, RenderOps};
use sslcounter_train::figures::{heatmap, panel_strip, rgb_image, save_png, Panel};
use sslcounter_train::{
    latest_checkpoint, load_model, predict_counts, predicted_birds_eye, read_model_config, render_view,
    true_birds_eye, BirdsEye, RenderSettings, RunDir, System, TrainConfig,
};

use crate::args::{DataSource, SplitArg};
use crate::backend::{BackendChoice, BackendJob};
use crate::eval::split_name;

/// A trained run loaded for inference.
pub struct LoadedRun<B: Backend> {
    /// The run's training config (`RUN/config.json`).
    pub config: TrainConfig,
    /// The run's network config (`RUN/model.json`).
    pub network: SslCounterConfig,
    /// The model of the last complete checkpoint.
    pub system: System<B>,
    /// The locked run directory.
    pub run: RunDir,
    /// Steps of the checkpoint loaded.
    pub step: usize,
}

/// Loads the last complete checkpoint of the run at `root`.
pub fn load_run<B: Backend>(root: &Path, device: &B::Device) -> Result<LoadedRun<B>> {
    let (config, network, run) = open_run(root)?;
    let (step, checkpoint) =
        latest_checkpoint(&run)?.with_context(|| format!("{} holds no checkpoint", root.display()))?;
    let system = load_model::<B>(&checkpoint, &config, &network, device)?;
    Ok(LoadedRun { config, network, system, run, step })
}

/// Opens (and locks) the run at `root`: its training config, network config and directory.
pub fn open_run(root: &Path) -> Result<(TrainConfig, SslCounterConfig, RunDir)> {
    let config_path = root.join("config.json");
    if !config_path.exists() {
        anyhow::bail!(
            "{} is not a run directory (no config.json; `sslcounter train` writes one)",
            root.display()
        );
    }
    let config = TrainConfig::from_json_file(&config_path)?;
    let run = RunDir::open_config(root, &config)?;
    let network = read_model_config(root)?;
    Ok((config, network, run))
}

#[derive(Args)]
pub struct PredictArgs {
    /// Run directory written by `train`.
    #[arg(long)]
    pub run: PathBuf,
    /// Rig file: the cameras and scene box, as a scene record `{"scene_box", "cameras"}` or a
    /// dataset manifest (see docs/datasets.md, "Rig files").
    #[arg(long)]
    pub rig: PathBuf,
    /// Scene of a manifest given as --rig (default: its only scene).
    #[arg(long)]
    pub scene: Option<String>,
    /// One image per camera, in the rig's camera order; each must have its camera's size.
    #[arg(long, num_args = 1.., required = true)]
    pub images: Vec<PathBuf>,
    /// Bird's-eye density PNG to write.
    #[arg(long, default_value = "prediction.png")]
    pub out: PathBuf,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    pub backend: BackendChoice,
}

pub struct PredictJob {
    pub args: PredictArgs,
}

impl BackendJob for PredictJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, _backend_name: &str) -> Result<()> {
        let a = self.args;
        let rig = Rig::read(&a.rig, a.scene.as_deref())?;
        let frame = rig.frame("prediction", &a.images)?;
        let loaded = load_run::<B::InnerBackend>(&a.run, &device)?;
        tracing::info!(step = loaded.step, "predicting with the last checkpoint");
        let grid = VoxelGrid::new(rig.scene_box, loaded.network.grid_dims)?;
        let scale = loaded.config.density_scale;
        let counts = predict_counts(&loaded.system, &frame, &grid, scale, &device)?;
        let bev = predicted_birds_eye(&loaded.system, &frame, &grid, scale, &device)?;
        let title = format!("predicted density, count {:.1}", counts.scene);
        let panel = Panel::new(title, heatmap(&bev.flipped_rows(), bev.nx, bev.ny, None)?);
        save_png(&panel_strip(&[panel], 320)?, &a.out)?;
        println!("scene count: {:.2}", counts.scene);
        for ((id, _), c) in rig.cameras.iter().zip(&counts.views) {
            println!("view {id}: {c:.2}");
        }
        println!("wrote {} (bird's-eye density, +y up)", a.out.display());
        Ok(())
    }
}

#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub data: DataSource,
    /// Run directory written by `train`.
    #[arg(long)]
    pub run: PathBuf,
    /// Split the frame is taken from.
    #[arg(long, default_value = "test")]
    pub split: SplitArg,
    /// Index of the frame within the split.
    #[arg(long, default_value_t = 0)]
    pub index: usize,
    /// View to render (default: every view).
    #[arg(long)]
    pub view: Option<usize>,
    /// Render one ray every this many pixels (1: full resolution).
    #[arg(long, default_value_t = 1)]
    pub stride: u32,
    /// Samples per ray.
    #[arg(long, default_value_t = 48)]
    pub samples: usize,
    /// Output directory (default: RUN/figures).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A baseline run (e.g. trained with --no-ssl) whose bird's-eye prediction, and the late
    /// fusion of its per-view maps, join the bird's-eye panel.
    #[arg(long)]
    pub baseline: Option<PathBuf>,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    pub backend: BackendChoice,
}

pub struct RenderJob {
    pub args: RenderArgs,
}

impl BackendJob for RenderJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, _backend_name: &str) -> Result<()> {
        let a = self.args;
        let dataset = a.data.load()?;
        let split = a.split.into();
        let sample = dataset.split(split).nth(a.index).with_context(|| {
            format!(
                "the {} split has {} frames; --index {} is out of range",
                split_name(split),
                dataset.split(split).count(),
                a.index
            )
        })?;
        let loaded = load_run::<B::InnerBackend>(&a.run, &device)?;
        tracing::info!(step = loaded.step, "rendering with the last checkpoint");
        let out = a.out.clone().unwrap_or_else(|| a.run.join("figures"));
        let settings =
            RenderSettings { stride: a.stride, samples_per_ray: a.samples, ..RenderSettings::default() };
        let frame = sample.frame();
        let grid = sslcounter_train::trainer::frame_grid(&dataset, frame)?;
        let views: Vec<usize> = match a.view {
            Some(v) => vec![v],
            None => (0..frame.views.len()).collect(),
        };
        let written = write_view_figures(&loaded.system, frame, &grid, &views, &settings, &out, &device)?;
        let pred = predicted_birds_eye(&loaded.system, frame, &grid, loaded.config.density_scale, &device)?;
        let mut predictions = vec![("SSLCounter", pred)];
        if let Some(base) = &a.baseline {
            let base = load_run::<B::InnerBackend>(base, &device)?;
            let scale = base.config.density_scale;
            predictions.push(("no SSL", predicted_birds_eye(&base.system, frame, &grid, scale, &device)?));
            let fused = sslcounter_train::fusion::late_fusion_birds_eye(
                &base.system,
                frame,
                &grid,
                dataset.density.ground_cell_m,
                sslcounter_train::DEFAULT_PLANE_HEIGHT,
                scale,
                &device,
            )?;
            predictions.push(("late fusion", fused));
        }
        let bev = write_birds_eye(frame, Some(sample.labels()), &predictions, &out)?;
        for p in written.iter().chain(std::iter::once(&bev)) {
            println!("wrote {}", p.display());
        }
        Ok(())
    }
}

/// Writes `render-<frame>-view<k>.png` for each view in `views`: the reference image, and the
/// rendered colour, depth and density (paper Figure 3). Returns the paths written.
pub fn write_view_figures<B: RenderOps>(
    system: &System<B>,
    frame: &Frame,
    grid: &VoxelGrid,
    views: &[usize],
    settings: &RenderSettings,
    out: &Path,
    device: &B::Device,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    for &v in views {
        let r = render_view(system, frame, v, grid, settings, device)?;
        let view = &frame.views[v];
        let reference =
            image::RgbImage::from_raw(view.image.width, view.image.height, view.image.data.clone())
                .context("reference image buffer")?;
        let masked = |values: &[f32]| -> Vec<f32> {
            values.iter().zip(&r.hit).map(|(x, h)| if *h { *x } else { f32::NAN }).collect()
        };
        let depth = masked(&r.depth);
        let density = masked(&r.density);
        let (_, dmax) = sslcounter_train::figures::finite_range(&density);
        let panels = [
            Panel::new(format!("reference ({})", view.camera_id), reference),
            Panel::new("rendered colour", rgb_image(&r.colour, r.width, r.height)?),
            Panel::new("rendered depth", heatmap(&depth, r.width, r.height, None)?),
            Panel::new(
                "rendered density",
                heatmap(&density, r.width, r.height, Some((0.0, dmax.max(1e-6))))?,
            ),
        ];
        let path = out.join(format!("render-{}-view{v}.png", frame.id));
        save_png(&panel_strip(&panels, 240)?, &path)?;
        written.push(path);
    }
    Ok(written)
}

/// Writes `birds-eye-<frame>.png`: the ground truth (when labels are given) and each named
/// prediction, on one colour scale, +y up (paper Figure 2). Returns the path written.
pub fn write_birds_eye(
    frame: &Frame,
    labels: Option<&Labels>,
    predictions: &[(&str, BirdsEye)],
    out: &Path,
) -> Result<PathBuf> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let truth = labels.map(true_birds_eye);
    let mut maps: Vec<(String, &BirdsEye)> = Vec::new();
    if let (Some(t), Some(l)) = (&truth, labels) {
        maps.push((format!("ground truth: {}", l.scene_count), t));
    }
    for (name, m) in predictions {
        maps.push((format!("{name}: {:.1}", m.sum()), m));
    }
    let hi = maps
        .iter()
        .flat_map(|(_, m)| m.data.iter().copied())
        .filter(|v| v.is_finite())
        .fold(1e-6f32, f32::max);
    let panels = maps
        .iter()
        .map(|(title, m)| {
            Ok(Panel::new(title.clone(), heatmap(&m.flipped_rows(), m.nx, m.ny, Some((0.0, hi)))?))
        })
        .collect::<Result<Vec<_>>>()?;
    let path = out.join(format!("birds-eye-{}.png", frame.id));
    save_png(&panel_strip(&panels, 240)?, &path)?;
    Ok(path)
}
