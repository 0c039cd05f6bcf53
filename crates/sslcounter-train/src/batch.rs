//! Host frames to device tensors: the model's inputs, the supervised targets, and the rays of a
//! step with their self-supervised targets.

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};
use nalgebra::Point2;
use sslcounter_data::{Frame, Labels};
use sslcounter_geometry::{Aabb, Camera, VoxelGrid};
use sslcounter_render::{
    sample_pixels, stratified_samples, HostRay, HostRays, PixelSampling, RayBatch, RaySamples,
};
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
    /// `[K]`: the solid angle (steradians) of a `stride x stride` map cell at each ray's pixel
    /// ([`patch_solid_angle`]), which turns people per cubic metre along the ray into people
    /// per map cell.
    pub footprint: Tensor<B, 1>,
    /// `[K]`: 1 where the ray's pixel can only show people inside the box
    /// ([`shows_only_the_box`]), else 0.
    pub box_only: Tensor<B, 1>,
}

/// The solid angle, in steradians, that a `stride x stride` patch of pixels centred on pixel
/// `(x, y)` of `camera` sees: `stride^2 |dd/du x dd/dv|`, with `d(u, v)` the unit ray direction
/// ([`Camera::pixel_to_ray`], so lens distortion is included) and its derivatives taken by
/// central differences over one pixel. For an undistorted pinhole it is
/// `stride^2 cos^3(theta) / (fx fy)`, `theta` the angle off the optical axis. A cone of that
/// solid angle holds `Omega t^2 dt` cubic metres between distances `t` and `t + dt`.
pub fn patch_solid_angle(camera: &Camera, x: f64, y: f64, stride: f64) -> f64 {
    let d = |u: f64, v: f64| camera.pixel_to_ray(Point2::new(u, v)).direction;
    let du = d(x + 0.5, y) - d(x - 0.5, y);
    let dv = d(x, y + 0.5) - d(x, y - 0.5);
    du.cross(&dv).norm() * stride * stride
}

/// Whether every head the ray's pixel can show lies inside `aabb`: the ray starts inside the box
/// or enters it through its top face, and leaves it through the floor. Before entering through the
/// top the ray is above the box (above every head, when the box is at least as tall as the
/// people in it, as the datasets' boxes are), and past the floor it is under ground; a ray that
/// enters or leaves through a side face also passes places outside the box where people may
/// stand, whom the image density counts and the volume cannot hold. Masked rays give `false`.
pub fn shows_only_the_box(ray: &HostRay, aabb: &Aabb) -> bool {
    if !ray.valid {
        return false;
    }
    let z = |t: f64| ray.origin[2] + t * ray.direction[2];
    let eps = 1e-6 * (aabb.max.z - aabb.min.z).abs().max(1.0);
    let from_above_or_inside = ray.near <= 0.0 || z(ray.near) >= aabb.max.z - eps;
    let through_the_floor = z(ray.far) <= aabb.min.z + eps;
    from_above_or_inside && through_the_floor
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
    let mut footprint = Vec::with_capacity(k);
    let mut box_only = Vec::with_capacity(k);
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
        let solid_angle =
            patch_solid_angle(&cameras[p.view], f64::from(p.x), f64::from(p.y), spec.map_stride as f64);
        footprint.push(if solid_angle.is_finite() { solid_angle as f32 } else { 0.0 });
        box_only.push(if shows_only_the_box(ray, &frame.scene_box) { 1.0f32 } else { 0.0 });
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
        footprint: Tensor::from_data(TensorData::new(footprint, [k]), device),
        box_only: Tensor::from_data(TensorData::new(box_only, [k]), device),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::losses::density_per_cell;
    use burn::backend::NdArray;
    use nalgebra::{Point3, Vector3};
    use sslcounter_data::density::{image_density, volume_density};
    use sslcounter_data::DensitySpec;
    use sslcounter_geometry::{Distortion, Intrinsics, Pose};
    use sslcounter_render::{trilinear, trilinear::normalise_points_in_box, PixelSample, TrilinearMethod};

    type B = NdArray<f32>;

    fn camera(eye: Point3<f64>, target: Point3<f64>) -> Camera {
        let k = Intrinsics::new(300.0, 320.0, 159.5, 119.5).unwrap();
        let pose = Pose::look_at(eye, target, Vector3::z()).unwrap();
        Camera::new(k, Distortion::None, pose, 320, 240).unwrap()
    }

    fn scene_box() -> Aabb {
        Aabb::new(Point3::new(0.0, 0.0, 0.0), Point3::new(8.0, 8.0, 2.0)).unwrap()
    }

    #[test]
    fn a_cells_solid_angle_is_stride_squared_cos_cubed_over_the_focal_lengths() {
        let cam = camera(Point3::new(4.0, -2.0, 10.0), Point3::new(4.0, 4.0, 0.0));
        let (fx, fy, cx, cy) = (300.0, 320.0, 159.5, 119.5);
        for (x, y) in [(cx, cy), (10.0, 30.0), (300.0, 200.0)] {
            let (xn, yn) = ((x - cx) / fx, (y - cy) / fy);
            let cos = 1.0 / (1.0f64 + xn * xn + yn * yn).sqrt();
            let want = 16.0 * cos.powi(3) / (fx * fy);
            let got = patch_solid_angle(&cam, x, y, 4.0);
            assert!((got / want - 1.0).abs() < 1e-5, "({x}, {y}): {got} vs {want}");
        }
    }

    #[test]
    fn only_rays_from_above_to_the_floor_show_the_box_alone() {
        let aabb = scene_box();
        let ray = |origin: [f64; 3], to: [f64; 3]| {
            let d = [to[0] - origin[0], to[1] - origin[1], to[2] - origin[2]];
            let r = sslcounter_geometry::Ray {
                origin: Point3::from(origin),
                direction: Vector3::from(d).normalize(),
            };
            let hit = aabb.intersect(&r).map(|(n, f)| {
                let o = [r.origin.x, r.origin.y, r.origin.z];
                let dir = [r.direction.x, r.direction.y, r.direction.z];
                (n, sslcounter_render::rays::extend_through_floor(o, dir, f, &aabb, 0.25))
            });
            HostRay::new(PixelSample { view: 0, x: 0, y: 0 }, origin, d, hit).unwrap()
        };
        // From above, through the top to the floor (and past it).
        assert!(shows_only_the_box(&ray([4.0, -2.0, 10.0], [4.0, 4.0, 0.0]), &aabb));
        // Through a side face at head height, to the floor: people may stand before the box.
        assert!(!shows_only_the_box(&ray([4.0, -10.0, 1.5], [4.0, 4.0, 0.0]), &aabb));
        // From above, out through a side face.
        assert!(!shows_only_the_box(&ray([4.0, 4.0, 10.0], [20.0, 4.0, 0.5]), &aabb));
        // A miss.
        assert!(!shows_only_the_box(&ray([-4.0, -4.0, 10.0], [-8.0, -8.0, 0.0]), &aabb));
        // A camera inside the box, looking down.
        assert!(shows_only_the_box(&ray([4.0, 4.0, 1.9], [5.0, 5.0, 0.0]), &aabb));
    }

    /// The analytic case of the density consistency: one person at a known place, the
    /// ground-truth volume (people per voxel) rendered along a ray through every map cell with
    /// [`density_per_cell`] and the image density map of the same person: both count one person,
    /// and the rendered one puts them in the cell the map does.
    #[test]
    fn one_person_counts_once_on_both_sides_of_the_density_consistency() {
        let aabb = scene_box();
        let spec = DensitySpec {
            image_stride: 4,
            image_sigma_cells: 1.0,
            ground_cell_m: 0.5,
            ground_sigma_cells: 1.0,
            volume_cells: [32, 32, 8],
            volume_sigma_cells: 1.0,
        };
        let grid = VoxelGrid::new(aabb, spec.volume_cells).unwrap();
        let cam = camera(Point3::new(4.0, -2.0, 10.0), Point3::new(4.0, 4.0, 0.0));
        for head in [Point3::new(4.0, 4.0, 1.7), Point3::new(2.5, 5.5, 1.6)] {
            let map = image_density(&[cam.project(&head).unwrap()], cam.width, cam.height, &spec);
            let [mh, mw] = map.shape();
            let vol = volume_density(&[head], &aabb, &spec);
            let [nz, ny, nx] = vol.shape();
            let device = Default::default();
            let volume =
                Tensor::<B, 5>::from_data(TensorData::new(vol.data.clone(), [1, 1, nz, ny, nx]), &device);
            let pixels: Vec<PixelSample> = (0..mh)
                .flat_map(|i| (0..mw).map(move |j| PixelSample { view: 0, x: 4 * j as u32, y: 4 * i as u32 }))
                .collect();
            let host = HostRays::from_cameras(std::slice::from_ref(&cam), &aabb, &pixels).unwrap();
            let rays = host.to_batch::<B>(&device).unwrap();
            let m = 256;
            let samples =
                stratified_samples(&rays, &StratifiedConfig { samples_per_ray: m, jitter: false }, 0)
                    .unwrap();
            let k = pixels.len();
            let points = normalise_points_in_box(samples.points.clone().reshape([k * m, 3]), &aabb).unwrap();
            let inside = points.clone().abs().max_dim(1).lower_equal_elem(1.0 + 1e-6).float().reshape([k, m]);
            let density = trilinear(volume, points.unsqueeze_dim::<3>(0), TrilinearMethod::Gather)
                .unwrap()
                .reshape([k, m]);
            let footprint: Vec<f32> = pixels
                .iter()
                .map(|p| patch_solid_angle(&cam, f64::from(p.x), f64::from(p.y), 4.0) as f32)
                .collect();
            let box_only: Vec<f32> =
                host.rays.iter().map(|r| if shows_only_the_box(r, &aabb) { 1.0 } else { 0.0 }).collect();
            let rendered = density_per_cell(
                density,
                samples.t.clone(),
                samples.deltas.clone(),
                inside,
                Tensor::from_data(TensorData::new(footprint, [k]), &device),
                grid.voxel_volume(),
            );
            let rendered: Vec<f32> = rendered.into_data().to_vec().unwrap();
            let total: f64 = rendered.iter().map(|v| f64::from(*v)).sum();
            let in_box_only: f64 =
                rendered.iter().zip(&box_only).map(|(v, m)| f64::from(*v) * f64::from(*m)).sum();
            assert!((map.sum() - 1.0).abs() < 1e-5, "the map counts the person once: {}", map.sum());
            assert!((total - 1.0).abs() < 0.03, "{head}: rendered count {total}");
            // (The kernel's far tail reaches rays that leave through a side face: 0.14 % of the
            // mass for the second head.)
            assert!(
                (in_box_only - total).abs() < 5e-3,
                "{head}: the rays that see the person show the box alone: {in_box_only} of {total}"
            );
            let argmax = |v: &[f32]| (0..v.len()).max_by(|a, b| v[*a].total_cmp(&v[*b])).unwrap();
            let (ri, mi) = (argmax(&rendered), argmax(&map.data));
            let (dy, dx) = ((ri / mw) as i64 - (mi / mw) as i64, (ri % mw) as i64 - (mi % mw) as i64);
            assert!(dy.abs() <= 1 && dx.abs() <= 1, "{head}: peaks at cells {ri} and {mi}");
        }
    }
}
