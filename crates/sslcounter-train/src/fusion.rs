//! The late-fusion baseline (MVMS-style): each view's predicted image density map is projected
//! onto a horizontal plane at person height and the views are fused on the ground grid.
//!
//! MVMS (CVPR 2019) projects per-view feature maps to the ground plane at 1.75 m and learns a
//! fusion decoder. This baseline keeps its geometry and replaces the learned fusion with a fixed
//! rule, so that it needs no training of its own and isolates what multi-view *geometry* alone
//! gives over per-view counting:
//! 1. the mass of every density-map cell is carried along the ray through the cell centre to
//!    the plane `z = plane_height` and added to the ground cell it lands in (cells whose ray
//!    does not reach the plane inside the scene box are dropped);
//! 2. a ground cell is *covered* by a view when its centre at `plane_height` projects inside
//!    that view's image;
//! 3. the fused map is, per ground cell, the sum of the views' projected masses divided by the
//!    number of views covering it (a person seen by two views is counted once, on average).
//!
//! The scene count is the fused map's sum. The rule under-counts people that only some of the
//! covering views see (occlusion), which is the weakness learned fusion and SSLCounter's 3D
//! reasoning address.

use nalgebra::{Point2, Point3};
use sslcounter_data::{Dataset, Frame, Split};
use sslcounter_geometry::{Camera, GroundGrid};
use sslcounter_render::RenderOps;

use crate::batch::frame_inputs;
use crate::error::TrainError;
use crate::inspect::BirdsEye;
use crate::metrics::Evaluation;
use crate::system::System;
use crate::trainer::frame_grid;

/// Person height of the fusion plane, metres (MVMS's choice).
pub const DEFAULT_PLANE_HEIGHT: f64 = 1.75;

/// Fuses per-view image density maps (people per cell, `[h, w]` row-major, one per camera) on
/// `ground`. Returns the fused bird's-eye map `[ny, nx]`.
pub fn fuse_density_maps(
    cameras: &[Camera],
    maps: &[Vec<f32>],
    map_hw: [usize; 2],
    ground: &GroundGrid,
    plane_height: f64,
) -> Result<BirdsEye, TrainError> {
    if cameras.len() != maps.len() {
        return Err(TrainError::config(
            "late fusion",
            format!("{} cameras, {} maps", cameras.len(), maps.len()),
        ));
    }
    let [mh, mw] = map_hw;
    let (nx, ny) = (ground.nx(), ground.ny());
    let mut mass = vec![0.0f64; nx * ny];
    let mut cover = vec![0u32; nx * ny];
    for (camera, map) in cameras.iter().zip(maps) {
        if map.len() != mh * mw {
            return Err(TrainError::config(
                "late fusion",
                format!("a map of {} cells, not {mh} x {mw}", map.len()),
            ));
        }
        // Pixels per map cell along each axis (maps are `ceil(H / stride)` cells tall).
        let sy = f64::from(camera.height) / mh as f64;
        let sx = f64::from(camera.width) / mw as f64;
        for (i, &m) in map.iter().enumerate() {
            if !(m > 0.0) {
                continue;
            }
            let (cy, cx) = ((i / mw) as f64, (i % mw) as f64);
            // Cell j is centred on pixel `stride * j` (the encoder's and the ground truth's
            // convention); `sx`, `sy` are the stride when the image is a multiple of it.
            let pixel = Point2::new(cx * sx, cy * sy);
            let ray = camera.pixel_to_ray(pixel);
            if ray.direction.z.abs() < 1e-9 {
                continue;
            }
            let t = (plane_height - ray.origin.z) / ray.direction.z;
            if t <= 0.0 {
                continue;
            }
            let p = ray.at(t);
            if let Some((ix, iy)) = ground.cell_of(p.x, p.y) {
                mass[iy * nx + ix] += f64::from(m);
            }
        }
        for iy in 0..ny {
            for ix in 0..nx {
                let c = ground.cell_centre(ix, iy);
                if camera.project(&Point3::new(c.x, c.y, plane_height)).is_ok() {
                    cover[iy * nx + ix] += 1;
                }
            }
        }
    }
    let data = mass.iter().zip(&cover).map(|(m, c)| (m / f64::from((*c).max(1))) as f32).collect();
    Ok(BirdsEye { nx, ny, data })
}

/// The late-fusion bird's-eye map of one frame from `system`'s image density maps (divided by
/// `density_scale`), on a ground grid of `cell_m` over the frame's scene box.
pub fn late_fusion_birds_eye<B: RenderOps>(
    system: &System<B>,
    frame: &Frame,
    grid: &sslcounter_geometry::VoxelGrid,
    cell_m: f64,
    plane_height: f64,
    density_scale: f64,
    device: &B::Device,
) -> Result<BirdsEye, TrainError> {
    let inputs = frame_inputs::<B>(frame, device)?;
    let out = system.network.forward(inputs.images, &inputs.cameras, grid).map_err(TrainError::model)?;
    let [v, _, mh, mw] = out.image_density.dims();
    let flat: Vec<f32> = out
        .image_density
        .clamp_min(0.0)
        .into_data()
        .convert::<f32>()
        .to_vec()
        .map_err(|e| TrainError::model(format!("{e:?}")))?;
    let scale = density_scale as f32;
    let maps: Vec<Vec<f32>> =
        (0..v).map(|i| flat[i * mh * mw..(i + 1) * mh * mw].iter().map(|x| x / scale).collect()).collect();
    let ground = GroundGrid::new(frame.scene_box, cell_m)?;
    fuse_density_maps(&inputs.cameras, &maps, [mh, mw], &ground, plane_height)
}

/// Evaluates the late-fusion baseline built on `system`'s encoder on a split: scene counts from
/// the fused ground map, per-view counts from the image density maps (as for the model itself).
pub fn evaluate_late_fusion<B: RenderOps>(
    system: &System<B>,
    dataset: &Dataset,
    split: Split,
    plane_height: f64,
    density_scale: f64,
    device: &B::Device,
) -> Result<Evaluation, TrainError> {
    let mut scene = Vec::new();
    let mut views: Vec<Vec<(f64, f64)>> = Vec::new();
    for sample in dataset.split(split) {
        let (frame, labels) = (sample.frame(), sample.labels());
        let grid = frame_grid(dataset, frame)?;
        let fused = late_fusion_birds_eye(
            system,
            frame,
            &grid,
            dataset.density.ground_cell_m,
            plane_height,
            density_scale,
            device,
        )?;
        scene.push((fused.sum(), labels.scene_count as f64));
        let counts = crate::eval::predict_counts(system, frame, &grid, density_scale, device)?;
        views.resize(views.len().max(counts.views.len()), Vec::new());
        for (v, (p, l)) in counts.views.iter().zip(&labels.views).enumerate() {
            views[v].push((*p, l.count as f64));
        }
    }
    if scene.is_empty() {
        return Err(TrainError::config("split", format!("the {split:?} split has no frames")));
    }
    Ok(Evaluation::new(scene, &views))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use sslcounter_data::{generate, Preset, Size, SynthConfig};

    /// Splats each labelled head of a view as one unit of mass in its map cell: the fused count
    /// must recover the people that every covering view sees.
    #[test]
    fn fusing_exact_head_maps_recovers_the_count() {
        let dataset = generate(&SynthConfig::preset(Preset::CityStreet, Size::Tiny, 5)).unwrap();
        let sample = &dataset.samples[0];
        let (frame, labels) = (sample.frame(), sample.labels());
        let cameras: Vec<Camera> = frame.views.iter().map(|v| v.camera.clone()).collect();
        let stride = dataset.density.image_stride as usize;
        let mut maps = Vec::new();
        let mut hw = [0, 0];
        for (view, vl) in frame.views.iter().zip(&labels.views) {
            let (w, h) = (view.camera.width as usize, view.camera.height as usize);
            hw = [h.div_ceil(stride), w.div_ceil(stride)];
            let mut map = vec![0.0f32; hw[0] * hw[1]];
            for head in vl.heads.iter().filter(|h| h.in_image) {
                let (u, v) = (head.pixel[0].round() as usize, head.pixel[1].round() as usize);
                map[(v / stride).min(hw[0] - 1) * hw[1] + (u / stride).min(hw[1] - 1)] += 1.0;
            }
            maps.push(map);
        }
        let ground = GroundGrid::new(frame.scene_box, dataset.density.ground_cell_m).unwrap();
        let mean_head_z =
            labels.heads_world.iter().map(|p| p.z).sum::<f64>() / labels.heads_world.len() as f64;
        let fused = fuse_density_maps(&cameras, &maps, hw, &ground, mean_head_z).unwrap();
        let truth = labels.scene_count as f64;
        assert!(truth > 3.0);
        // Heads seen by fewer views than cover their cell pull the fused count down; cell
        // quantisation and head-height spread move mass across cells but not out of the box.
        let rel = (fused.sum() - truth).abs() / truth;
        assert!(rel < 0.35, "fused {} vs {truth}", fused.sum());
        assert!(fused.data.iter().all(|v| v.is_finite() && *v >= 0.0));
    }

    #[test]
    fn a_single_view_keeps_the_mass_that_lands_in_the_box() {
        let dataset = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 2)).unwrap();
        let frame = dataset.samples[0].frame();
        let cam = frame.views[0].camera.clone();
        let ground = GroundGrid::new(frame.scene_box, 1.0).unwrap();
        let stride = dataset.density.image_stride;
        let hw = [cam.height.div_ceil(stride) as usize, cam.width.div_ceil(stride) as usize];
        let map = vec![0.01f32; hw[0] * hw[1]];
        let fused =
            fuse_density_maps(std::slice::from_ref(&cam), std::slice::from_ref(&map), hw, &ground, 1.75)
                .unwrap();
        let total = map.iter().map(|v| f64::from(*v)).sum::<f64>();
        let landed = fused.sum();
        assert!(landed > 0.0 && landed <= total + 1e-6, "{landed} of {total}");
        assert!(fuse_density_maps(&[cam], &[map], [hw[0] + 1, hw[1]], &ground, 1.75).is_err());
    }
}
