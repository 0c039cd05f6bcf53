//! Looking inside a trained model: full-image renders of one view through the decoder (colour,
//! depth and image-level density by NeuS compositing, paper Figure 3) and bird's-eye density
//! maps (the scene density volume summed over height, paper Figure 2).

use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use sslcounter_data::{Frame, Labels};
use sslcounter_geometry::VoxelGrid;
use sslcounter_render::trilinear::normalise_points_in_box;
use sslcounter_render::RenderOps;
use sslcounter_render::{composite, stratified_samples, HostRays, PixelSample, StratifiedConfig};

use crate::batch::frame_inputs;
use crate::error::TrainError;
use crate::system::System;

/// How [`render_view`] samples a view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RenderSettings {
    /// One ray every `stride` pixels in x and y (1 renders every pixel).
    pub stride: u32,
    /// Stratified samples per ray, without jitter (at interval centres).
    pub samples_per_ray: usize,
    /// Rays per decoder call; bounds the memory of one call.
    pub chunk_rays: usize,
}

impl Default for RenderSettings {
    fn default() -> Self {
        Self { stride: 1, samples_per_ray: 48, chunk_rays: 2048 }
    }
}

/// One view rendered through the decoder, every array row-major over `[height, width]`.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewRender {
    /// Rendered columns (`ceil(W / stride)`).
    pub width: usize,
    /// Rendered rows (`ceil(H / stride)`).
    pub height: usize,
    /// Rendered colour `C_r`, `[height, width, 3]` in `[0, 1]`.
    pub colour: Vec<f32>,
    /// Rendered depth `Z_r` (metres along the ray), `[height, width]`; 0 where the ray misses
    /// the scene box.
    pub depth: Vec<f32>,
    /// Rendered image-level density `D_r` (composited point density, training units),
    /// `[height, width]`.
    pub density: Vec<f32>,
    /// Accumulated opacity, `[height, width]`.
    pub opacity: Vec<f32>,
    /// Whether each ray meets the scene box, `[height, width]`.
    pub hit: Vec<bool>,
}

fn download<B: Backend, const D: usize>(t: Tensor<B, D>) -> Result<Vec<f32>, TrainError> {
    t.into_data().convert::<f32>().to_vec().map_err(|e| TrainError::model(format!("{e:?}")))
}

/// Renders view `view` of `frame` through `system`'s decoder: the frame's feature volume is
/// built once, then rays through every `stride`-th pixel (pixel centres) are sampled, their
/// fields queried and composited in chunks of `chunk_rays`.
pub fn render_view<B: RenderOps>(
    system: &System<B>,
    frame: &Frame,
    view: usize,
    grid: &VoxelGrid,
    settings: &RenderSettings,
    device: &B::Device,
) -> Result<ViewRender, TrainError> {
    let camera = &frame
        .views
        .get(view)
        .ok_or_else(|| {
            TrainError::config("view", format!("frame {} has {} views", frame.id, frame.views.len()))
        })?
        .camera;
    if settings.stride == 0 || settings.samples_per_ray == 0 || settings.chunk_rays == 0 {
        return Err(TrainError::config("render settings", "stride, samples and chunk must be >= 1"));
    }
    let inputs = frame_inputs::<B>(frame, device)?;
    let out = system.network.forward(inputs.images, &inputs.cameras, grid).map_err(TrainError::model)?;
    let s = settings.stride;
    let width = camera.width.div_ceil(s) as usize;
    let height = camera.height.div_ceil(s) as usize;
    let pixels: Vec<PixelSample> = (0..height as u32)
        .flat_map(|y| {
            (0..width as u32).map(move |x| PixelSample { view, x: x * s + s / 2, y: y * s + s / 2 })
        })
        .map(|p| PixelSample { x: p.x.min(camera.width - 1), y: p.y.min(camera.height - 1), ..p })
        .collect();
    let mut result = ViewRender {
        width,
        height,
        colour: Vec::with_capacity(3 * pixels.len()),
        depth: Vec::with_capacity(pixels.len()),
        density: Vec::with_capacity(pixels.len()),
        opacity: Vec::with_capacity(pixels.len()),
        hit: Vec::with_capacity(pixels.len()),
    };
    let sampling = StratifiedConfig { samples_per_ray: settings.samples_per_ray, jitter: false };
    for chunk in pixels.chunks(settings.chunk_rays) {
        let host =
            HostRays::from_cameras(&inputs.cameras, &frame.scene_box, chunk).map_err(TrainError::render)?;
        let rays = host.to_batch::<B>(device).map_err(TrainError::render)?;
        let samples = stratified_samples(&rays, &sampling, 0).map_err(TrainError::render)?;
        let [k, m, _] = samples.points.dims();
        let points = normalise_points_in_box(samples.points.clone().reshape([k * m, 3]), &frame.scene_box)
            .map_err(TrainError::render)?;
        let dirs = samples.expanded_directions().reshape([k * m, 3]);
        let fields =
            system.network.query_fields(out.volume.clone(), points, dirs).map_err(TrainError::model)?;
        let comp = composite(
            &samples,
            fields.sdf.reshape([k, m]),
            fields.rgb.reshape([k, m, 3]),
            fields.density.reshape([k, m]),
            system.sharpness.beta(),
        )
        .map_err(TrainError::render)?
        .masked(rays.valid_weights());
        result.colour.extend(download(comp.colour)?);
        result.depth.extend(download(comp.depth)?);
        result.density.extend(download(comp.density)?);
        result.opacity.extend(download(comp.opacity)?);
        result.hit.extend(host.rays.iter().map(|r| r.valid));
    }
    Ok(result)
}

/// A bird's-eye map `[ny, nx]` (row `y`, column `x` of the scene grid, row 0 at the box's
/// minimum y): people per ground cell.
#[derive(Debug, Clone, PartialEq)]
pub struct BirdsEye {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// `ny * nx` values, `data[y * nx + x]`.
    pub data: Vec<f32>,
}

impl BirdsEye {
    /// The map's total (the count it implies).
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|v| f64::from(*v)).sum()
    }

    /// The map with rows flipped, so that +y points up when drawn as an image.
    pub fn flipped_rows(&self) -> Vec<f32> {
        self.data.chunks(self.nx.max(1)).rev().flatten().copied().collect()
    }
}

/// The predicted bird's-eye density: the scene density volume `[1, 1, Z, Y, X]` clamped at 0,
/// summed over height and divided by `density_scale`.
pub fn predicted_birds_eye<B: RenderOps>(
    system: &System<B>,
    frame: &Frame,
    grid: &VoxelGrid,
    density_scale: f64,
    device: &B::Device,
) -> Result<BirdsEye, TrainError> {
    let inputs = frame_inputs::<B>(frame, device)?;
    let out = system.network.forward(inputs.images, &inputs.cameras, grid).map_err(TrainError::model)?;
    let [_, _, _, ny, nx] = out.scene_density.dims();
    let map = out.scene_density.clamp_min(0.0).sum_dim(2).reshape([ny * nx]) / density_scale;
    Ok(BirdsEye { nx, ny, data: download(map)? })
}

/// The ground-truth bird's-eye density: the labels' 3D volume summed over height.
pub fn true_birds_eye(labels: &Labels) -> BirdsEye {
    let v = &labels.volume_density;
    let mut data = vec![0.0f32; v.ny * v.nx];
    for z in 0..v.nz {
        for (d, x) in data.iter_mut().zip(&v.data[z * v.ny * v.nx..(z + 1) * v.ny * v.nx]) {
            *d += x;
        }
    }
    BirdsEye { nx: v.nx, ny: v.ny, data }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{init_system, model_config, TrainConfig};
    use burn::backend::NdArray;
    use sslcounter_data::{generate, Preset, Size, SynthConfig};

    type B = NdArray<f32>;

    #[test]
    fn render_and_birds_eye_have_the_advertised_shapes() {
        let dataset = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 3)).unwrap();
        let config = TrainConfig::tiny();
        let network = model_config(&config, &dataset).unwrap();
        let device = Default::default();
        let system = init_system::<B>(&network, 1, &device).unwrap();
        let sample = &dataset.samples[0];
        let frame = sample.frame();
        let grid = crate::trainer::frame_grid(&dataset, frame).unwrap();
        let settings = RenderSettings { stride: 4, samples_per_ray: 8, chunk_rays: 37 };
        let r = render_view(&system, frame, 1, &grid, &settings, &device).unwrap();
        let cam = &frame.views[1].camera;
        assert_eq!((r.width, r.height), (cam.width.div_ceil(4) as usize, cam.height.div_ceil(4) as usize));
        let n = r.width * r.height;
        assert_eq!((r.colour.len(), r.depth.len(), r.density.len(), r.hit.len()), (3 * n, n, n, n));
        assert!(r.colour.iter().chain(&r.depth).chain(&r.density).all(|v| v.is_finite()));
        // Rays that miss the box render nothing; rays that hit render a depth inside it.
        for (d, hit) in r.depth.iter().zip(&r.hit) {
            if !hit {
                assert_eq!(*d, 0.0);
            }
        }
        assert!(r.hit.iter().any(|h| *h));
        assert!(render_view(&system, frame, 9, &grid, &settings, &device).is_err());

        let pred = predicted_birds_eye(&system, frame, &grid, config.density_scale, &device).unwrap();
        let [nx, ny, _] = grid.dims;
        assert_eq!((pred.nx, pred.ny, pred.data.len()), (nx, ny, nx * ny));
        let truth = true_birds_eye(sample.labels());
        assert!((truth.sum() - sample.labels().volume_density.sum()).abs() < 1e-3);
        let flipped = truth.flipped_rows();
        assert_eq!(flipped[..truth.nx], truth.data[(truth.ny - 1) * truth.nx..]);
    }
}
