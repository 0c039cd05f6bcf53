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
use crate::config::DensityConsistency;
use crate::config::{DepthLoss, TrainConfig};
use crate::error::TrainError;
use crate::losses::{
    density_consistency, density_per_cell, expected_depth, masked_mse, mean_over_views, mse,
    scaled_density_consistency, ssi_mse,
};

/// Every loss term [`frame_losses`] can compute, in the order it computes them (the order the
/// metrics log lists them in).
pub const TERM_NAMES: [&str; 6] =
    ["image_density", "volume_density", "point_density", "ssl_colour", "ssl_depth", "ssl_density"];

/// The loss terms of one frame, each a `[1]` tensor (absent terms are not computed).
#[derive(Debug, Clone)]
pub struct LossTerms<B: Backend> {
    /// `(name, weighted value)` of every computed term.
    pub terms: Vec<(&'static str, Tensor<B, 1>)>,
}

impl<B: Backend> LossTerms<B> {
    /// The weighted sum of all terms (`[1]`), or `None` when no term ran.
    pub fn total(&self) -> Option<Tensor<B, 1>> {
        self.terms.iter().map(|(_, t)| t.clone()).reduce(|a, b| a + b)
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
        if w.image_density > 0.0 {
            terms.push((
                "image_density",
                mse(out.image_density.clone(), t.density_maps.clone()) * w.image_density,
            ));
        }
        if w.volume_density > 0.0 {
            terms.push((
                "volume_density",
                mse(out.scene_density.clone(), t.volume.clone()) * w.volume_density,
            ));
        }
    }
    let need_rays = (targets.is_some() && w.point_density > 0.0)
        || (kind.ssl && (w.ssl_density > 0.0 || w.ssl_depth > 0.0 || w.ssl_colour > 0.0));
    if !need_rays {
        return Ok(LossTerms { terms });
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
    let dirs = rays.samples.expanded_directions().reshape([k * m, 3]);
    let fields = model.query_fields(out.volume.clone(), points.clone(), dirs).map_err(TrainError::model)?;
    let density = fields.density.reshape([k, m]);
    // Samples inside the box: the rays that leave through the floor are sampled past it
    // (sslcounter_render::rays::FLOOR_MARGIN), where the ground-truth volume has no value of its
    // own (the lookup would repeat the floor layer).
    let inside = points.clone().abs().max_dim(1).lower_equal_elem(1.0 + 1e-6).float().reshape([k, m]);
    if let Some(t) = &targets {
        if w.point_density > 0.0 {
            let gt = trilinear(t.volume.clone(), points.unsqueeze_dim::<3>(0), TrilinearMethod::default())
                .map_err(TrainError::render)?
                .reshape([k, m]);
            let mask = rays.valid.clone().unsqueeze_dim::<2>(1).expand([k, m]) * inside.clone();
            terms.push(("point_density", masked_mse(density.clone(), gt, mask) * w.point_density));
        }
    }
    if kind.ssl {
        let comp = composite(
            &rays.samples,
            fields.sdf.reshape([k, m]),
            fields.rgb.reshape([k, m, 3]),
            density.clone(),
            system.sharpness.beta(),
        )
        .map_err(TrainError::render)?;
        if w.ssl_colour > 0.0 {
            let mask = rays.valid.clone().unsqueeze_dim::<2>(1).expand([k, 3]);
            terms
                .push(("ssl_colour", masked_mse(comp.colour.clone(), rays.rgb.clone(), mask) * w.ssl_colour));
        }
        if w.ssl_depth > 0.0 {
            let depth_loss = config.depth_loss.ok_or_else(|| {
                TrainError::config(
                    "depth_loss",
                    "not resolved against the dataset's prior kind (TrainConfig::resolved_for)",
                )
            })?;
            let depth_term = per_view_depth_loss(
                depth_loss,
                expected_depth(comp.depth.clone(), comp.opacity.clone()),
                rays.prior.clone(),
                rays.prior_mask.clone(),
                config.rays_per_view,
            );
            terms.push(("ssl_depth", depth_term * w.ssl_depth));
        }
        if w.ssl_density > 0.0 {
            // The encoder's density at each ray's cell is the target (detached, see losses.rs).
            let [v, _, _, _] = out.image_density.dims();
            let flat = out.image_density.clone().detach().reshape([v * mh * mw]);
            let target = flat.select(0, rays.density_cell.clone());
            let term = match config.density_consistency {
                DensityConsistency::PerCell => {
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
                DensityConsistency::ScaledComposite => {
                    scaled_density_consistency(comp.density, target, rays.valid.clone(), config.rays_per_view)
                }
            };
            terms.push(("ssl_density", term * w.ssl_density));
        }
    }
    Ok(LossTerms { terms })
}

/// Depth term, per view (the prior's unknown scale and shift differ between images).
///
/// `depth` `[K]` is each ray's expected depth given that it stops ([`expected_depth`]: the
/// composited depth divided by the opacity), so that neither the disparity `1 / Z` nor the
/// depth carries a per-ray opacity factor; `prior` and `prior_mask` are `[K]`, `per_view` rays
/// per view in view order.
fn per_view_depth_loss<B: Backend>(
    kind: DepthLoss,
    depth: Tensor<B, 1>,
    prior: Tensor<B, 1>,
    prior_mask: Tensor<B, 1>,
    per_view: usize,
) -> Tensor<B, 1> {
    let zero = depth.clone().sum() * 0.0;
    mean_over_views(depth.dims()[0], per_view, zero, |rays| {
        let d = depth.clone().slice([rays.clone()]);
        let y = prior.clone().slice([rays.clone()]);
        let m = prior_mask.clone().slice([rays]);
        match kind {
            DepthLoss::SsiDisparity => ssi_mse(d.clamp_min(1e-3).recip(), y, m),
            DepthLoss::SsiDepth => ssi_mse(d, y, m),
            DepthLoss::MetricMse => masked_mse(d, y, m),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::losses::tests::{scalar, t};

    /// One view whose rays stop at known depths with different opacities, against an exact
    /// affine disparity prior: the disparity term vanishes once the depth is normalised by the
    /// opacity, and does not when `1 / Z` is taken of the composited depth itself.
    #[test]
    fn the_disparity_term_sees_the_depth_not_the_opacity() {
        let surface = [2.0f32, 3.0, 4.0, 6.0, 9.0];
        let opacity = [0.35f32, 0.9, 0.5, 1.0, 0.7];
        let composited: Vec<f32> = surface.iter().zip(&opacity).map(|(z, o)| z * o).collect();
        let prior: Vec<f32> = surface.iter().map(|z| 3.0 / z + 0.2).collect();
        let mask = t(&[1.0; 5]);
        let normalised = expected_depth(t(&composited), t(&opacity));
        for kind in [DepthLoss::SsiDisparity, DepthLoss::SsiDepth] {
            let y = match kind {
                DepthLoss::SsiDisparity => t(&prior),
                _ => t(&surface) * 0.5 + 1.0,
            };
            let fixed = scalar(per_view_depth_loss(kind, normalised.clone(), y.clone(), mask.clone(), 5));
            assert!(fixed < 1e-8, "{kind:?}: {fixed}");
            let raw = scalar(per_view_depth_loss(kind, t(&composited), y, mask.clone(), 5));
            assert!(raw > 1e-3, "{kind:?}: the composited depth alone gives {raw}");
        }
    }
}
