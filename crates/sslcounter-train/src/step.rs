//! One frame's forward pass and loss terms (paper section 2.3).

use crate::system::System;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use sslcounter_data::{Frame, Labels};
use sslcounter_geometry::VoxelGrid;
use sslcounter_render::{
    composite, trilinear, trilinear::normalise_points_in_box, RenderOps, TrilinearMethod,
};

use crate::batch::{frame_inputs, frame_targets, sample_rays, RaySpec};
use crate::config::{DensityConsistency, TrainConfig};
use crate::error::TrainError;
use crate::losses::{
    density_consistency, density_per_cell, depth_term, expected_depth, masked_mse, mse,
    scaled_density_consistency, scene_count_term,
};
use crate::terms::LossTerm;

/// The loss terms of one frame, each a `[1]` tensor (absent terms are not computed).
#[derive(Debug, Clone)]
pub struct LossTerms<B: Backend> {
    /// `(term, weighted value)` of every computed term, in [`LossTerm::ALL`] order.
    pub terms: Vec<(LossTerm, Tensor<B, 1>)>,
    /// The per-view scales `[1]` each, in view order, of the density consistency in its
    /// [`DensityConsistency::ScaledComposite`] form (detached), when that form ran; else empty.
    pub density_scales: Vec<Tensor<B, 1>>,
}

impl<B: Backend> LossTerms<B> {
    /// The weighted sum of all terms (`[1]`), or `None` when no term ran.
    pub fn total(&self) -> Option<Tensor<B, 1>> {
        self.terms.iter().map(|(_, t)| t.clone()).reduce(|a, b| a + b)
    }

    /// The weighted value of `term`, if it was computed.
    pub fn get(&self, term: LossTerm) -> Option<&Tensor<B, 1>> {
        self.terms.iter().find(|(t, _)| *t == term).map(|(_, v)| v)
    }
}

/// What a step does with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepKind {
    /// Compute the supervised terms (the frame's labels are given).
    pub supervised: bool,
    /// Compute the self-supervised terms.
    pub ssl: bool,
    /// Seed of the step's pixels and sample offsets.
    pub seed: u64,
}

/// Runs the model on `frame` and computes the loss terms `kind` asks for. `labels` must be
/// given when `kind.supervised` is set; unlabeled frames never pass their labels here. The depth
/// term needs `config.depth_loss` resolved against the dataset's prior kind
/// ([`TrainConfig::resolved_for`]); it is an error otherwise.
pub fn frame_losses<B: RenderOps>(
    system: &System<B>,
    config: &TrainConfig,
    frame: &Frame,
    labels: Option<&Labels>,
    grid: &VoxelGrid,
    kind: StepKind,
    device: &B::Device,
) -> Result<LossTerms<B>, TrainError> {
    let w = &config.weights;
    let inputs = frame_inputs::<B>(frame, device)?;
    let model = &system.network;
    let out = model.forward(inputs.images, &inputs.cameras, grid).map_err(TrainError::model)?;
    let mut terms = Vec::new();
    let scale = config.density_scale as f32;
    let targets = match (kind.supervised, labels) {
        (true, Some(l)) => Some(frame_targets::<B>(l, &frame.scene_box, scale, device)?),
        (true, None) => return Err(TrainError::config("labels", "a supervised step needs labels")),
        _ => None,
    };
    if let Some(t) = &targets {
        if t.density_maps.dims() != out.image_density.dims() {
            return Err(TrainError::config(
                "density maps",
                format!(
                    "model predicts {:?}, labels hold {:?}",
                    out.image_density.dims(),
                    t.density_maps.dims()
                ),
            ));
        }
        if w.on(LossTerm::ImageDensity) {
            let term = mse(out.image_density.clone(), t.density_maps.clone());
            terms.push((LossTerm::ImageDensity, term * w.image_density));
        }
        if w.on(LossTerm::VolumeDensity) {
            let term = mse(out.scene_density.clone(), t.volume.clone());
            terms.push((LossTerm::VolumeDensity, term * w.volume_density));
        }
    }
    // The scene count comes after the point term in the log's order, but needs no rays.
    let count_term = match (&targets, labels) {
        (Some(_), Some(l)) if w.on(LossTerm::SceneCount) => {
            let term =
                scene_count_term(out.scene_density.clone(), l.scene_count as f64, config.density_scale);
            Some((LossTerm::SceneCount, term * w.scene_count))
        }
        _ => None,
    };
    // The SSL terms this step computes (none without `kind.ssl`, or when their weights are 0).
    let ssl_on = |t: LossTerm| kind.ssl && w.on(t);
    let need_rays = (targets.is_some() && w.on(LossTerm::PointDensity))
        || LossTerm::ALL.into_iter().any(|t| t.is_ssl() && ssl_on(t));
    // Compositing (and so the SDF and colour fields) serves the colour and depth terms, and the
    // density term only in its composited form; the per-cell density term integrates the density
    // field alone.
    let need_composite = ssl_on(LossTerm::SslColour)
        || ssl_on(LossTerm::SslDepth)
        || (ssl_on(LossTerm::SslDensity)
            && config.density_consistency == DensityConsistency::ScaledComposite);
    if !need_rays {
        terms.extend(count_term);
        return Ok(LossTerms { terms, density_scales: Vec::new() });
    }
    let [_, _, mh, mw] = out.image_density.dims();
    let spec = RaySpec {
        rays_per_view: config.rays_per_view,
        samples_per_ray: config.samples_per_ray,
        map_stride: (frame.views[0].image.height as usize).div_ceil(mh).max(1),
        map_hw: [mh, mw],
    };
    let rays = sample_rays::<B>(frame, &spec, kind.seed, device)?;
    let [k, m, _] = rays.samples.points.dims();
    let points = normalise_points_in_box(rays.samples.points.clone().reshape([k * m, 3]), &frame.scene_box)
        .map_err(TrainError::render)?;
    // A step that composites nothing needs the density field alone, and skips the SDF and colour
    // heads (two of the three heads' forward, and the direction encoding).
    let (density, rendered) = if need_composite {
        let dirs = rays.samples.expanded_directions().reshape([k * m, 3]);
        let fields =
            model.query_fields(out.volume.clone(), points.clone(), dirs).map_err(TrainError::model)?;
        (fields.density.reshape([k, m]), Some((fields.sdf.reshape([k, m]), fields.rgb.reshape([k, m, 3]))))
    } else {
        let density = model.query_density(out.volume.clone(), points.clone()).map_err(TrainError::model)?;
        (density.reshape([k, m]), None)
    };
    // Samples inside the box: the rays that leave through the floor are sampled past it
    // (sslcounter_render::rays::FLOOR_MARGIN), where the ground-truth volume has no value of its
    // own (the lookup would repeat the floor layer).
    let inside = points.clone().abs().max_dim(1).lower_equal_elem(1.0 + 1e-6).float().reshape([k, m]);
    if let Some(t) = &targets {
        if w.on(LossTerm::PointDensity) {
            let gt = trilinear(t.volume.clone(), points.unsqueeze_dim::<3>(0), TrilinearMethod::default())
                .map_err(TrainError::render)?
                .reshape([k, m]);
            let mask = rays.valid.clone().unsqueeze_dim::<2>(1).expand([k, m]) * inside.clone();
            terms.push((LossTerm::PointDensity, masked_mse(density.clone(), gt, mask) * w.point_density));
        }
    }
    terms.extend(count_term);
    let comp = match rendered {
        Some((sdf, rgb)) => Some(
            composite(&rays.samples, sdf, rgb, density.clone(), system.sharpness.beta())
                .map_err(TrainError::render)?,
        ),
        None => None,
    };
    if let Some(comp) = &comp {
        if ssl_on(LossTerm::SslColour) {
            let mask = rays.valid.clone().unsqueeze_dim::<2>(1).expand([k, 3]);
            let term = masked_mse(comp.colour.clone(), rays.rgb.clone(), mask);
            terms.push((LossTerm::SslColour, term * w.ssl_colour));
        }
        if ssl_on(LossTerm::SslDepth) {
            let depth_loss = config.depth_loss.ok_or_else(|| {
                TrainError::config(
                    "depth_loss",
                    "not resolved against the dataset's prior kind (TrainConfig::resolved_for)",
                )
            })?;
            let term = depth_term(
                depth_loss,
                expected_depth(comp.depth.clone(), comp.opacity.clone()),
                rays.prior.clone(),
                rays.prior_mask.clone(),
                config.rays_per_view,
            );
            terms.push((LossTerm::SslDepth, term * w.ssl_depth));
        }
    }
    let mut density_scales = Vec::new();
    if ssl_on(LossTerm::SslDensity) {
        // The encoder's density at each ray's cell is the target (detached, see losses.rs).
        let [v, _, _, _] = out.image_density.dims();
        let flat = out.image_density.clone().detach().reshape([v * mh * mw]);
        let target = flat.select(0, rays.density_cell.clone());
        let term = match (config.density_consistency, comp) {
            (DensityConsistency::PerCell, _) => {
                let rendered = density_per_cell(
                    density,
                    rays.samples.t.clone(),
                    rays.samples.deltas.clone(),
                    inside,
                    rays.footprint.clone(),
                    grid.voxel_volume(),
                );
                density_consistency(rendered, target, rays.box_only.clone())
            }
            (DensityConsistency::ScaledComposite, comp) => {
                // `need_composite` holds for this form, so the composite exists.
                let comp = comp.ok_or_else(|| TrainError::config("ssl_density", "no composite"))?;
                let (term, scales) = scaled_density_consistency(
                    comp.density,
                    target,
                    rays.valid.clone(),
                    config.rays_per_view,
                );
                density_scales = scales;
                term
            }
        };
        terms.push((LossTerm::SslDensity, term * w.ssl_density));
    }
    Ok(LossTerms { terms, density_scales })
}
