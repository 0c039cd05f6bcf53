//! One frame's forward pass and loss terms (paper section 2.3).

use crate::system::System;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use sslcounter_data::{Frame, Labels};
use sslcounter_geometry::VoxelGrid;
use sslcounter_model::SslCounterOutput;
use sslcounter_render::{
    composite, trilinear, trilinear::normalise_points_in_box, Composited, RenderOps, TrilinearMethod,
};

use crate::batch::{frame_inputs, frame_targets, sample_rays, FrameTargets, RaySpec, RayTargets};
use crate::config::{DensityConsistency, TrainConfig};
use crate::error::TrainError;
use crate::losses::{
    colour_term, density_consistency, density_per_cell, depth_term, expected_depth, image_density_term,
    point_density_term, scaled_density_consistency, scene_count_term, volume_density_term,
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
///
/// The composition of the paper's terms ([`crate::losses`]): the map terms on the network's
/// outputs, then, when a term needs rays, the fields at the rays' samples, the point term,
/// NeuS compositing for the colour and depth terms, and the density consistency.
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
    let out = system.network.forward(inputs.images, &inputs.cameras, grid).map_err(TrainError::model)?;
    let targets = supervised_targets(config, frame, labels, kind, &out, device)?;
    let mut terms = match &targets {
        Some(t) => map_terms(config, &out, t),
        None => Vec::new(),
    };
    // The scene count comes after the point term in the log's order, but needs no rays.
    let count_term = match (&targets, labels) {
        (Some(_), Some(l)) if w.on(LossTerm::SceneCount) => {
            let term =
                scene_count_term(out.scene_density.clone(), l.scene_count as f64, config.density_scale);
            Some((LossTerm::SceneCount, term * w.scene_count))
        }
        _ => None,
    };
    let needs = Needs::of(config, kind, targets.is_some());
    if !needs.rays {
        terms.extend(count_term);
        return Ok(LossTerms { terms, density_scales: Vec::new() });
    }
    let fields = RayFields::query(system, config, frame, &out, needs.composite, kind.seed, device)?;
    if let Some(t) = &targets {
        if w.on(LossTerm::PointDensity) {
            terms.push((LossTerm::PointDensity, fields.point_term(t)? * w.point_density));
        }
    }
    terms.extend(count_term);
    let comp = fields.composite(system)?;
    if let Some(comp) = &comp {
        terms.extend(rendering_terms(config, &needs, comp, &fields.rays)?);
    }
    let mut density_scales = Vec::new();
    if needs.ssl_on(LossTerm::SslDensity) {
        let (term, scales) = ssl_density(config, grid, &out, fields, comp)?;
        density_scales = scales;
        terms.push((LossTerm::SslDensity, term * w.ssl_density));
    }
    Ok(LossTerms { terms, density_scales })
}

/// The frame's scaled targets when `kind` is supervised (an error without labels), checked
/// against the shape of the network's density maps; `None` otherwise.
fn supervised_targets<B: Backend>(
    config: &TrainConfig,
    frame: &Frame,
    labels: Option<&Labels>,
    kind: StepKind,
    out: &SslCounterOutput<B>,
    device: &B::Device,
) -> Result<Option<FrameTargets<B>>, TrainError> {
    let targets = match (kind.supervised, labels) {
        (true, Some(l)) => frame_targets::<B>(l, &frame.scene_box, config.density_scale as f32, device)?,
        (true, None) => return Err(TrainError::config("labels", "a supervised step needs labels")),
        _ => return Ok(None),
    };
    if targets.density_maps.dims() != out.image_density.dims() {
        return Err(TrainError::config(
            "density maps",
            format!(
                "model predicts {:?}, labels hold {:?}",
                out.image_density.dims(),
                targets.density_maps.dims()
            ),
        ));
    }
    Ok(Some(targets))
}

/// The supervised terms on the network's outputs alone: image density and scene volume.
fn map_terms<B: Backend>(
    config: &TrainConfig,
    out: &SslCounterOutput<B>,
    targets: &FrameTargets<B>,
) -> Vec<(LossTerm, Tensor<B, 1>)> {
    let w = &config.weights;
    let mut terms = Vec::new();
    if w.on(LossTerm::ImageDensity) {
        let term = image_density_term(out.image_density.clone(), targets.density_maps.clone());
        terms.push((LossTerm::ImageDensity, term * w.image_density));
    }
    if w.on(LossTerm::VolumeDensity) {
        let term = volume_density_term(out.scene_density.clone(), targets.volume.clone());
        terms.push((LossTerm::VolumeDensity, term * w.volume_density));
    }
    terms
}

/// Which parts of the pipeline a frame's terms need.
struct Needs<'a> {
    weights: &'a crate::config::LossWeights,
    /// The step computes self-supervised terms.
    ssl: bool,
    /// Some term needs rays: the point term (supervised) or any SSL term.
    rays: bool,
    /// Some term needs compositing (and so the SDF and colour fields): the colour and depth
    /// terms, and the density term only in its composited form; the per-cell density term
    /// integrates the density field alone.
    composite: bool,
}

impl<'a> Needs<'a> {
    fn of(config: &'a TrainConfig, kind: StepKind, supervised: bool) -> Self {
        let w = &config.weights;
        let ssl_on = |t: LossTerm| kind.ssl && w.on(t);
        let rays = (supervised && w.on(LossTerm::PointDensity))
            || LossTerm::ALL.into_iter().any(|t| t.is_ssl() && ssl_on(t));
        let composite = ssl_on(LossTerm::SslColour)
            || ssl_on(LossTerm::SslDepth)
            || (ssl_on(LossTerm::SslDensity)
                && config.density_consistency == DensityConsistency::ScaledComposite);
        Self { weights: w, ssl: kind.ssl, rays, composite }
    }

    /// Whether the step computes the SSL term `t` (none without `kind.ssl`, or at weight 0).
    fn ssl_on(&self, t: LossTerm) -> bool {
        self.ssl && self.weights.on(t)
    }
}

/// The frame's sampled rays and the fields at their samples (`K` rays of `M` samples).
struct RayFields<B: Backend> {
    rays: RayTargets<B>,
    /// The samples in the box's normalised coordinates `[K * M, 3]`.
    points: Tensor<B, 2>,
    /// The density field at the samples `[K, M]`.
    density: Tensor<B, 2>,
    /// The SDF `[K, M]` and colour `[K, M, 3]` at the samples, when compositing is needed.
    rendered: Option<(Tensor<B, 2>, Tensor<B, 3>)>,
    /// 1 on the samples inside the box `[K, M]`: the rays that leave through the floor are
    /// sampled past it (`sslcounter_render::rays::FLOOR_MARGIN`), where the ground-truth volume
    /// has no value of its own (the lookup would repeat the floor layer).
    inside: Tensor<B, 2>,
}

impl<B: RenderOps> RayFields<B> {
    /// Samples the step's rays (seeded by `seed`) and queries the fields there. A step that
    /// composites nothing needs the density field alone, and skips the SDF and colour heads (two
    /// of the three heads' forward, and the direction encoding).
    fn query(
        system: &System<B>,
        config: &TrainConfig,
        frame: &Frame,
        out: &SslCounterOutput<B>,
        composite: bool,
        seed: u64,
        device: &B::Device,
    ) -> Result<Self, TrainError> {
        let model = &system.network;
        let [_, _, mh, mw] = out.image_density.dims();
        let spec = RaySpec {
            rays_per_view: config.rays_per_view,
            samples_per_ray: config.samples_per_ray,
            map_stride: (frame.views[0].image.height as usize).div_ceil(mh).max(1),
            map_hw: [mh, mw],
        };
        let rays = sample_rays::<B>(frame, &spec, seed, device)?;
        let [k, m, _] = rays.samples.points.dims();
        let points =
            normalise_points_in_box(rays.samples.points.clone().reshape([k * m, 3]), &frame.scene_box)
                .map_err(TrainError::render)?;
        let (density, rendered) = if composite {
            let dirs = rays.samples.expanded_directions().reshape([k * m, 3]);
            let fields =
                model.query_fields(out.volume.clone(), points.clone(), dirs).map_err(TrainError::model)?;
            (
                fields.density.reshape([k, m]),
                Some((fields.sdf.reshape([k, m]), fields.rgb.reshape([k, m, 3]))),
            )
        } else {
            let density =
                model.query_density(out.volume.clone(), points.clone()).map_err(TrainError::model)?;
            (density.reshape([k, m]), None)
        };
        let inside = points.clone().abs().max_dim(1).lower_equal_elem(1.0 + 1e-6).float().reshape([k, m]);
        Ok(Self { rays, points, density, rendered, inside })
    }

    /// The point term against the ground-truth volume sampled at the same points (valid rays'
    /// samples inside the box).
    fn point_term(&self, targets: &FrameTargets<B>) -> Result<Tensor<B, 1>, TrainError> {
        let [k, m] = self.density.dims();
        let gt = trilinear(
            targets.volume.clone(),
            self.points.clone().unsqueeze_dim::<3>(0),
            TrilinearMethod::default(),
        )
        .map_err(TrainError::render)?
        .reshape([k, m]);
        let mask = self.rays.valid.clone().unsqueeze_dim::<2>(1).expand([k, m]) * self.inside.clone();
        Ok(point_density_term(self.density.clone(), gt, mask))
    }

    /// NeuS compositing of the rays, when the fields for it were queried.
    fn composite(&self, system: &System<B>) -> Result<Option<Composited<B>>, TrainError> {
        let Some((sdf, rgb)) = &self.rendered else { return Ok(None) };
        composite(&self.rays.samples, sdf.clone(), rgb.clone(), self.density.clone(), system.sharpness.beta())
            .map(Some)
            .map_err(TrainError::render)
    }
}

/// The SSL terms on the composited rays: colour against the input pixels, depth against the
/// monocular prior.
fn rendering_terms<B: Backend>(
    config: &TrainConfig,
    needs: &Needs<'_>,
    comp: &Composited<B>,
    rays: &RayTargets<B>,
) -> Result<Vec<(LossTerm, Tensor<B, 1>)>, TrainError> {
    let w = &config.weights;
    let k = comp.colour.dims()[0];
    let mut terms = Vec::new();
    if needs.ssl_on(LossTerm::SslColour) {
        let mask = rays.valid.clone().unsqueeze_dim::<2>(1).expand([k, 3]);
        let term = colour_term(comp.colour.clone(), rays.rgb.clone(), mask);
        terms.push((LossTerm::SslColour, term * w.ssl_colour));
    }
    if needs.ssl_on(LossTerm::SslDepth) {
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
    Ok(terms)
}

/// The density consistency (unweighted) in the config's form, with the per-view scales of the
/// `ScaledComposite` form (empty for the per-cell form). The encoder's density at each ray's
/// cell is the target (detached, see [`crate::losses`]).
fn ssl_density<B: Backend>(
    config: &TrainConfig,
    grid: &VoxelGrid,
    out: &SslCounterOutput<B>,
    fields: RayFields<B>,
    comp: Option<Composited<B>>,
) -> Result<(Tensor<B, 1>, Vec<Tensor<B, 1>>), TrainError> {
    let [v, _, mh, mw] = out.image_density.dims();
    let flat = out.image_density.clone().detach().reshape([v * mh * mw]);
    let rays = fields.rays;
    let target = flat.select(0, rays.density_cell.clone());
    match (config.density_consistency, comp) {
        (DensityConsistency::PerCell, _) => {
            let rendered = density_per_cell(
                fields.density,
                rays.samples.t.clone(),
                rays.samples.deltas.clone(),
                fields.inside,
                rays.footprint.clone(),
                grid.voxel_volume(),
            );
            Ok((density_consistency(rendered, target, rays.box_only.clone()), Vec::new()))
        }
        (DensityConsistency::ScaledComposite, comp) => {
            // `Needs::composite` holds for this form, so the composite exists.
            let comp = comp.ok_or_else(|| TrainError::config("ssl_density", "no composite"))?;
            Ok(scaled_density_consistency(comp.density, target, rays.valid.clone(), config.rays_per_view))
        }
    }
}
