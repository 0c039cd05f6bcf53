//! Evaluation: scene-level and camera-view MAE / NAE (conventions in [`crate::metrics`]).

use crate::system::System;
use sslcounter_data::{Dataset, Split};
use sslcounter_render::RenderOps;

use crate::batch::frame_inputs;
use crate::error::TrainError;
use crate::metrics::{Evaluation, LayerMass};
use crate::trainer::frame_grid;

/// Per-frame counts of one prediction.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameCounts {
    /// Predicted scene count: sum of the scene density volume, clamped at 0.
    pub scene: f64,
    /// Predicted per-view counts: sums of the image density maps.
    pub views: Vec<f64>,
    /// Predicted people per z layer of the scene volume, floor first (`[Z]`, clamped at 0 like
    /// `scene`).
    pub layers: Vec<f64>,
}

/// Predicts the counts of one frame. `density_scale` is the training scale of density targets.
pub fn predict_counts<B: RenderOps>(
    system: &System<B>,
    frame: &sslcounter_data::Frame,
    grid: &sslcounter_geometry::VoxelGrid,
    density_scale: f64,
    device: &B::Device,
) -> Result<FrameCounts, TrainError> {
    let inputs = frame_inputs::<B>(frame, device)?;
    let out = system.network.forward(inputs.images, &inputs.cameras, grid).map_err(TrainError::model)?;
    let [_, _, nz, _, _] = out.scene_density.dims();
    let layers: Vec<f32> = out
        .scene_density
        .clone()
        .clamp_min(0.0)
        .reshape([nz as i32, -1])
        .sum_dim(1)
        .into_data()
        .convert::<f32>()
        .to_vec()
        .map_err(|e| TrainError::model(format!("{e:?}")))?;
    let scene: f32 = out.scene_density.clone().clamp_min(0.0).sum().into_scalar().elem();
    let sums: Vec<f32> = out
        .view_counts()
        .into_data()
        .convert::<f32>()
        .to_vec()
        .map_err(|e| TrainError::model(format!("{e:?}")))?;
    Ok(FrameCounts {
        scene: f64::from(scene) / density_scale,
        views: sums.into_iter().map(|s| f64::from(s.max(0.0)) / density_scale).collect(),
        layers: layers.into_iter().map(|s| f64::from(s) / density_scale).collect(),
    })
}

use burn::tensor::ElementConversion;

/// Evaluates `model` on a split of `dataset`.
pub fn evaluate<B: RenderOps>(
    system: &System<B>,
    dataset: &Dataset,
    split: Split,
    density_scale: f64,
    device: &B::Device,
) -> Result<Evaluation, TrainError> {
    let mut scene = Vec::new();
    let mut views: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut layers = Vec::new();
    for sample in dataset.split(split) {
        let frame = sample.frame();
        let labels = sample.labels();
        let grid = frame_grid(dataset, frame)?;
        let counts = predict_counts(system, frame, &grid, density_scale, device)?;
        scene.push((counts.scene, labels.scene_count as f64));
        let vol = &labels.volume_density;
        let per_layer = vol.nx * vol.ny;
        let truth: Vec<f64> =
            vol.data.chunks(per_layer.max(1)).map(|l| l.iter().map(|v| f64::from(*v)).sum()).collect();
        layers.push((counts.layers.clone(), truth));
        if views.len() < counts.views.len() {
            views.resize(counts.views.len(), Vec::new());
        }
        for (v, (p, l)) in counts.views.iter().zip(&labels.views).enumerate() {
            views[v].push((*p, l.count as f64));
        }
    }
    if scene.is_empty() {
        return Err(TrainError::config("split", format!("the {split:?} split has no frames")));
    }
    // The true volume is on the dataset's grid, which is the model's (`frame_grid`); a model
    // with another layer count gives no comparison (`None`).
    Ok(Evaluation { layer_mass: LayerMass::mean(&layers), ..Evaluation::new(scene, &views) })
}

/// The constant baseline: always predicts the mean scene count of the training frames whose
/// labels may be used (and the mean per-view counts likewise).
pub fn constant_baseline(
    dataset: &Dataset,
    labeled_fraction: f64,
    seed: u64,
    split: Split,
) -> Result<Evaluation, TrainError> {
    let set = dataset.training_set(labeled_fraction, seed)?;
    let n = set.labeled.len().max(1) as f64;
    let mean_scene = set.labeled.iter().map(|l| l.labels().scene_count as f64).sum::<f64>() / n;
    let nviews = set.labeled.first().map_or(0, |l| l.labels().views.len());
    let mean_view: Vec<f64> = (0..nviews)
        .map(|v| {
            set.labeled.iter().map(|l| l.labels().views.get(v).map_or(0.0, |x| x.count as f64)).sum::<f64>()
                / n
        })
        .collect();
    let mut scene = Vec::new();
    let mut views: Vec<Vec<(f64, f64)>> = vec![Vec::new(); nviews];
    for sample in dataset.split(split) {
        let labels = sample.labels();
        scene.push((mean_scene, labels.scene_count as f64));
        for (v, l) in labels.views.iter().enumerate().take(nviews) {
            views[v].push((mean_view[v], l.count as f64));
        }
    }
    Ok(Evaluation::new(scene, &views))
}
