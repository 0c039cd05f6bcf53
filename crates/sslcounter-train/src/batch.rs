//! Host frames to device tensors: the model's inputs, the supervised targets, and the rays of a
//! step with their self-supervised targets.

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};
use sslcounter_data::{Frame, Labels};
use sslcounter_geometry::{Aabb, Camera, VoxelGrid};
use sslcounter_render::{sample_pixels, stratified_samples, HostRays, PixelSampling, RayBatch, RaySamples};
use sslcounter_render::{StratifiedConfig, ViewSize};

use crate::error::TrainError;

/// One multi-view frame's model inputs.
#[derive(Debug, Clone)]
pub struct FrameInputs<B: Backend> {
    /// Images `[V, 3, H, W]` in `[0, 1]`.
    pub images: Tensor<B, 4>,
    /// The V cameras, in view order.
    pub cameras: Vec<Camera>,
    /// The scene box.
    pub scene_box: Aabb,
}

/// Uploads a frame's images. Every view must have the same image size.
pub fn frame_inputs<B: Backend>(frame: &Frame, device: &B::Device) -> Result<FrameInputs<B>, TrainError> {
    let first =
        frame.views.first().ok_or_else(|| TrainError::config("frame.views", "a frame has no views"))?;
    let (w, h) = (first.image.width as usize, first.image.height as usize);
    let mut data = Vec::with_capacity(frame.views.len() * 3 * w * h);
    for (i, view) in frame.views.iter().enumerate() {
        if (view.image.width as usize, view.image.height as usize) != (w, h) {
            return Err(TrainError::config(
                &format!("frame {}.views[{i}].image", frame.id),
                format!("is {}x{}, the first view is {w}x{h}", view.image.width, view.image.height),
            ));
        }
        data.extend(view.image.to_chw_f32());
    }
    let images = Tensor::from_data(TensorData::new(data, [frame.views.len(), 3, h, w]), device);
    Ok(FrameInputs {
        images,
        cameras: frame.views.iter().map(|v| v.camera.clone()).collect(),
        scene_box: frame.scene_box,
    })
}

/// Supervised targets of a labeled frame, multiplied by `density_scale` (the usual x100 of
/// crowd counting, so that targets are not vanishingly small; predictions are divided by it
/// before counting).
#[derive(Debug, Clone)]
pub struct FrameTargets<B: Backend> {
    /// Image density maps `[V, 1, h, w]`, scaled.
    pub density_maps: Tensor<B, 4>,
    /// The 3D density volume `[1, 1, Z, Y, X]`, scaled (people per voxel times the scale).
    pub volume: Tensor<B, 5>,
    /// The voxel grid of `volume`.
    pub grid: VoxelGrid,
}

/// Uploads a frame's labels as scaled targets.
pub fn frame_targets<B: Backend>(
    labels: &Labels,
    scene_box: &Aabb,
    density_scale: f32,
    device: &B::Device,
) -> Result<FrameTargets<B>, TrainError> {
    let first = labels.views.first().ok_or_else(|| TrainError::config("labels.views", "no view labels"))?;
    let [h, w] = first.density.shape();
    let mut maps = Vec::with_capacity(labels.views.len() * h * w);
    for v in &labels.views {
        if v.density.shape() != [h, w] {
            return Err(TrainError::config("labels.views.density", "density maps of different sizes"));
        }
        maps.extend(v.density.data.iter().map(|x| x * density_scale));
    }
    let vol = &labels.volume_density;
    let [nz, ny, nx] = vol.shape();
    let grid = VoxelGrid::new(*scene_box, [nx, ny, nz])?;
    Ok(FrameTargets {
        density_maps: Tensor::from_data(TensorData::new(maps, [labels.views.len(), 1, h, w]), device),
        volume: Tensor::from_data(
            TensorData::new(
                vol.data.iter().map(|x| x * density_scale).collect::<Vec<f32>>(),
                [1, 1, nz, ny, nx],
            ),
            device,
        ),
        grid,
    })
}

/// The rays of one step and what the self-supervised terms compare them with.
#[derive(Debug, Clone)]
pub struct RayTargets<B: Backend> {
    /// The rays (`K = V * rays_per_view`), masked where they miss the box.
    pub rays: RayBatch<B>,
    /// `M` stratified samples per ray.
    pub samples: RaySamples<B>,
    /// The input pixel colour of each ray `[K, 3]` in `[0, 1]`.
    pub rgb: Tensor<B, 2>,
    /// The depth prior at each ray's pixel `[K]` (0 where there is none).
    pub prior: Tensor<B, 1>,
    /// `[K]`: 1 where the ray hits the box and a finite, positive prior exists, else 0.
    pub prior_mask: Tensor<B, 1>,
    /// `[K]`: 1 where the ray hits the box, else 0.
    pub valid: Tensor<B, 1>,
    /// `[K]`: index of each ray's density-map cell in the flattened `[V * h * w]` maps.
    pub density_cell: Tensor<B, 1, Int>,
}

/// How a step's rays are drawn.
#[derive(Debug, Clone, Copy)]
pub struct RaySpec {
    /// Rays per view.
    pub rays_per_view: usize,
    /// Samples per ray.
    pub samples_per_ray: usize,
    /// Density-map stride (pixels per map cell).
    pub map_stride: usize,
    /// Density-map size `[h, w]`.
    pub map_hw: [usize; 2],
}

/// Draws uniform pixels in every view of `frame`, builds their rays against the scene box, and
/// gathers their colour, depth-prior and density-cell targets. Deterministic in `seed`.
pub fn sample_rays<B: Backend>(
    frame: &Frame,
    spec: &RaySpec,
    seed: u64,
    device: &B::Device,
) -> Result<RayTargets<B>, TrainError> {
    let render = |e: sslcounter_render::RenderError| TrainError::config("rays", e.to_string());
    let cameras: Vec<Camera> = frame.views.iter().map(|v| v.camera.clone()).collect();
    let sizes: Vec<ViewSize> =
        cameras.iter().map(|c| ViewSize { width: c.width, height: c.height }).collect();
    let pixels = sample_pixels(&sizes, spec.rays_per_view, &PixelSampling::Uniform, seed).map_err(render)?;
    let host = HostRays::from_cameras(&cameras, &frame.scene_box, &pixels).map_err(render)?;
    let k = pixels.len();
    let [mh, mw] = spec.map_hw;
    let mut rgb = Vec::with_capacity(3 * k);
    let mut prior = Vec::with_capacity(k);
    let mut prior_mask = Vec::with_capacity(k);
    let mut valid = Vec::with_capacity(k);
    let mut cells = Vec::with_capacity(k);
    for (ray, p) in host.rays.iter().zip(&pixels) {
        let view = &frame.views[p.view];
        let c = view.image.pixel(p.x, p.y);
        rgb.extend(c.iter().map(|v| f32::from(*v) / 255.0));
        let value = view
            .depth_prior
            .as_ref()
            .filter(|m| m.width == view.image.width as usize && m.height == view.image.height as usize)
            .map(|m| m.get(p.y as usize, p.x as usize))
            .unwrap_or(0.0);
        let usable = ray.valid && value.is_finite() && value > 0.0;
        prior.push(if usable { value } else { 0.0 });
        prior_mask.push(if usable { 1.0f32 } else { 0.0 });
        valid.push(if ray.valid { 1.0f32 } else { 0.0 });
        // The map cell whose centre (pixel `stride * j`, the encoder's convention) is nearest.
        let nearest = |u: usize, n: usize| ((u + spec.map_stride / 2) / spec.map_stride).min(n - 1);
        let (cy, cx) = (nearest(p.y as usize, mh), nearest(p.x as usize, mw));
        cells.push((p.view * mh * mw + cy * mw + cx) as i64);
    }
    let rays = host.to_batch::<B>(device).map_err(render)?;
    let samples = stratified_samples(
        &rays,
        &StratifiedConfig { samples_per_ray: spec.samples_per_ray, jitter: true },
        seed ^ 0x5eed,
    )
    .map_err(render)?;
    Ok(RayTargets {
        rays,
        samples,
        rgb: Tensor::from_data(TensorData::new(rgb, [k, 3]), device),
        prior: Tensor::from_data(TensorData::new(prior, [k]), device),
        prior_mask: Tensor::from_data(TensorData::new(prior_mask, [k]), device),
        valid: Tensor::from_data(TensorData::new(valid, [k]), device),
        density_cell: Tensor::from_data(TensorData::new(cells, [k]), device),
    })
}
