//! Lifting the multi-view feature pyramid into a scene-level feature volume (CountFormer-style).
//!
//! 1. [`LiftingPlan::new`] projects the voxel centres of a [`VoxelGrid`] into every view with the
//!    geometry crate's host projection ([`Camera::project`], in f64), once, with each camera
//!    resized to the input image size ([`Camera::resized`]). The image pixel `(u, v)` then maps to
//!    every level of stride `s` with the encoder's pixel-to-feature convention
//!    ([`pixel_to_feature`]: feature coordinate `(u / s, v / s)`, feature cell `j` centred on
//!    pixel `s j`, where the stride-2, padding-1 convolutions put it), and the feature coordinate
//!    `x` to the `grid_sample` coordinate `(x + 0.5) / W_l * 2 - 1` (`align_corners = false`,
//!    [`feature_to_grid`]). The plan depends only on the cameras and the grid, so a trainer with
//!    fixed cameras can build it once.
//! 2. [`Lifting::forward`] samples every level bilinearly at the projected centres (with the
//!    [`FeatureSampler`] of its config) and fuses the
//!    views that see a voxel with a masked mean and a masked variance (the variance tells the
//!    network where the views disagree); with the default sampler all levels are one
//!    [`RenderOps::lift_pyramid`] operation (a fused kernel on the CPU backends, which writes the
//!    channels-first volume directly), else the renderer's [`view_statistics`] after the sampling,
//!    per level. Both statistics are symmetric in the views, so the result
//!    does not depend on their order or count (1 to any number). Voxels that no view sees at a
//!    level get a learned empty feature for that level instead of zeros from the padding.
//!
//! No camera embedding is used: the fusion sees only the sampled features and their statistics.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::tensor::backend::Backend;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
use burn::tensor::{Tensor, TensorData};
use nalgebra::Point2;
use sslcounter_geometry::{Camera, Rejection, VoxelGrid};

use serde::{Deserialize, Serialize};
use sslcounter_render::lifting::{lift_pyramid, view_statistics, LiftLevelInputs, LiftMethod};
use sslcounter_render::{trilinear, RenderOps, TrilinearMethod};

use crate::encoder::{pixel_to_feature, pyramid_sizes, LEVELS, STRIDES};
use crate::error::{invalid, ModelError, ModelResult};

/// How the pyramid features are sampled at the projected voxel centres. Both are bilinear with
/// `align_corners = false` and agree inside the feature map; they differ only within half a cell
/// of its border, where `Trilinear` repeats the edge value and `GridSample` fades to zero.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum FeatureSampler {
    /// The render crate's [`trilinear()`] lookup (its default method: the backend's fused kernel
    /// where it has one, else four row selects) on the map viewed as a one-cell-high volume
    /// `[V, F, 1, H, W]`. In its row-select form about 1.4x faster than `GridSample` forward +
    /// backward on burn-ndarray at the lifting benchmark's shape (`bench/pipeline.json`: 1410
    /// against 1997 ms).
    #[default]
    Trilinear,
    /// burn's `grid_sample_2d` (zeros padding). Native on GPU backends in the forward pass;
    /// under autodiff burn decomposes it into gathers and masks.
    GridSample,
}

/// Projection of the voxel centres into the views at one pyramid level.
#[derive(Debug, Clone)]
pub struct LevelPlan<B: Backend> {
    /// Sampling coordinates `[V, N, 3]`: `(gx, gy, 0)` with `gx = (u / s + 0.5) / W_l * 2 - 1`,
    /// `gy = (v / s + 0.5) / H_l * 2 - 1` for the voxel centre's image pixel `(u, v)` and the
    /// level's stride `s` ([`pixel_to_feature`], then [`feature_to_grid`]); clamped to `[-2, 2]`
    /// (where the point is not visible; those entries are masked out).
    pub sample_points: Tensor<B, 3>,
    /// Visibility `[V, N, 1]`: 1 where the voxel centre is in front of the camera and inside the
    /// image, else 0 (the same at every level).
    pub mask: Tensor<B, 3>,
    /// Feature-map size `[H_l, W_l]` the projection was made for.
    pub size: [usize; 2],
}

/// Everything the lifting needs from the cameras and the voxel grid.
#[derive(Debug, Clone)]
pub struct LiftingPlan<B: Backend> {
    /// One projection per pyramid level, finest first.
    pub levels: Vec<LevelPlan<B>>,
    /// The voxel grid the volume covers.
    pub grid: VoxelGrid,
    /// Normalised voxel centres `[N, 3]`, `(x, y, z)` in `[-1, 1]`, in the `[Z, Y, X]` row-major
    /// order of a flattened volume (`u = (2 i + 1) / n - 1` per axis).
    pub centres_normalised: Tensor<B, 2>,
    /// Image size `[H, W]` the plan was made for.
    pub image_size: [usize; 2],
    /// Number of views V.
    pub views: usize,
}

/// Normalised voxel centres `[N, 3]` (see [`LiftingPlan::centres_normalised`]).
pub fn normalised_centres<B: Backend>(grid: &VoxelGrid, device: &B::Device) -> Tensor<B, 2> {
    let [nx, ny, nz] = grid.dims;
    let u = |i: usize, n: usize| ((2 * i + 1) as f64 / n as f64 - 1.0) as f32;
    let mut flat = Vec::with_capacity(3 * grid.len());
    for iz in 0..nz {
        for iy in 0..ny {
            for ix in 0..nx {
                flat.extend([u(ix, nx), u(iy, ny), u(iz, nz)]);
            }
        }
    }
    Tensor::from_data(TensorData::new(flat, [grid.len(), 3]), device)
}

/// The `grid_sample` coordinate (`align_corners = false`) of continuous feature coordinate `x`
/// on an axis of `size` cells: `(x + 0.5) / size * 2 - 1`, so cell `j`'s centre is at
/// `(2 j + 1) / size - 1` and the map's edges at `-1` and `1`.
pub fn feature_to_grid(feature: f64, size: usize) -> f64 {
    (feature + 0.5) * (2.0 / size.max(1) as f64) - 1.0
}

/// Appends the sampling coordinates (`[N, 3]`, see [`LevelPlan::sample_points`]) and the
/// visibility (`[N]`) of the voxel centres projected to image pixels `projected` (from a camera
/// at the input image size) at a level of stride `stride` and size `[H_l, W_l]`.
fn level_coordinates(
    projected: &[Result<Point2<f64>, Rejection>],
    stride: usize,
    [h, w]: [usize; 2],
    coords: &mut Vec<f32>,
    mask: &mut Vec<f32>,
) {
    let to_grid =
        |pixel: f64, size: usize| feature_to_grid(pixel_to_feature(pixel, stride), size).clamp(-2.0, 2.0);
    for projected in projected {
        let (pixel, visible) = match projected {
            Ok(pixel) => (Some(*pixel), true),
            Err(Rejection::OutsideImage { pixel }) => (Some(*pixel), false),
            Err(Rejection::BehindCamera | Rejection::BeyondDistortionRange) => (None, false),
        };
        // Points that do not project are parked outside the map so that the lookup stays
        // finite; they are masked out either way.
        let (gx, gy) = pixel
            .filter(|px| px.x.is_finite() && px.y.is_finite())
            .map_or((2.0, 2.0), |px| (to_grid(px.x, w), to_grid(px.y, h)));
        coords.extend([gx as f32, gy as f32, 0.0]);
        mask.push(if visible { 1.0 } else { 0.0 });
    }
}

impl<B: Backend> LiftingPlan<B> {
    /// Projects the centres of `grid` into `cameras` (any number of views, at least one) for
    /// images of size `image_size = [H, W]`.
    ///
    /// The cameras may be at any resolution (for example the dataset's native one): each is
    /// resized to `[H, W]` first, which assumes the `[H, W]` image is the camera's full view
    /// resampled (pixel-centre convention, [`Camera::resized`]). The projection runs on the host
    /// in f64 with the geometry crate's [`Camera::project_all`], the reference that the batched
    /// tensor projection is tested against: the plan is constant data (no gradient flows through
    /// it), and the tensor form cost one chain of about 60 element-wise ops per level on every
    /// forward pass (about 7 % of a `small` training step on burn-ndarray).
    pub fn new(
        cameras: &[Camera],
        grid: &VoxelGrid,
        image_size: [usize; 2],
        device: &B::Device,
    ) -> ModelResult<Self> {
        if cameras.is_empty() {
            return Err(invalid("cameras", "at least one view is needed"));
        }
        let centres = grid.centres();
        let n = centres.len();
        let v = cameras.len();
        let [h, w] = image_size.map(|side| side as u32);
        let projected = cameras
            .iter()
            .map(|camera| {
                if [camera.height, camera.width] == [h, w] {
                    Ok(camera.project_all(&centres))
                } else {
                    Ok(camera.resized(w, h)?.project_all(&centres))
                }
            })
            .collect::<ModelResult<Vec<_>>>()?;
        let mut levels = Vec::with_capacity(LEVELS);
        for (size, stride) in pyramid_sizes(image_size).into_iter().zip(STRIDES) {
            let mut coords = Vec::with_capacity(v * n * 3);
            let mut mask = Vec::with_capacity(v * n);
            for view in &projected {
                level_coordinates(view, stride, size, &mut coords, &mut mask);
            }
            levels.push(LevelPlan {
                sample_points: Tensor::from_data(TensorData::new(coords, [v, n, 3]), device),
                mask: Tensor::from_data(TensorData::new(mask, [v, n, 1]), device),
                size,
            });
        }
        Ok(Self {
            levels,
            grid: *grid,
            centres_normalised: normalised_centres(grid, device),
            image_size,
            views: v,
        })
    }

    /// How many views see each voxel centre at the finest level, `[N]`.
    pub fn view_counts(&self) -> Option<Tensor<B, 1>> {
        self.levels.first().map(|l| {
            let n = self.grid.len();
            l.mask.clone().sum_dim(0).reshape([n])
        })
    }
}

/// Fusion of the sampled pyramid features across the views.
#[derive(Config, Debug)]
pub struct LiftingConfig {
    /// Channels F of every pyramid level.
    pub channels: usize,
    /// How features are sampled at the projected voxel centres.
    #[config(default = "FeatureSampler::Trilinear")]
    pub sampler: FeatureSampler,
}

/// See [`LiftingConfig`]. Its output has `2 F L` channels: per level, the masked mean then the
/// masked variance.
#[derive(Module, Debug)]
pub struct Lifting<B: Backend> {
    /// Learned feature of voxels no view sees, `[L, 2 F]` (one row per level), zeros at init.
    pub empty: Param<Tensor<B, 2>>,
    /// How features are sampled.
    #[module(skip)]
    pub sampler: FeatureSampler,
    /// Implementation of a level with the [`FeatureSampler::Trilinear`] sampler ([`LiftMethod`];
    /// the same values to rounding). A run-time choice, not part of the config or the record:
    /// [`LiftingConfig::init`] picks the default (fused where the backend has the kernel); set
    /// it on the module to compare.
    #[module(skip)]
    pub method: LiftMethod,
}

impl LiftingConfig {
    /// Builds the fusion.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Lifting<B> {
        Lifting {
            empty: Param::from_tensor(Tensor::zeros([LEVELS, 2 * self.channels], device)),
            sampler: self.sampler,
            method: LiftMethod::default(),
        }
    }

    /// Output channels, `2 F L`.
    pub fn out_channels(&self) -> usize {
        2 * self.channels * LEVELS
    }

    /// Parameters of the fusion.
    pub fn num_params(&self) -> usize {
        self.out_channels()
    }

    /// Multiply-accumulates of the bilinear sampling (4 taps per channel per view and voxel, per
    /// level) for `views` views and `cells` voxels.
    pub fn macs(&self, views: usize, cells: usize) -> u64 {
        (4 * LEVELS * self.channels) as u64 * views as u64 * cells as u64
    }
}

/// Features `[V, F, H, W]` sampled at the points of `level`: `[V, N, F]`.
pub fn sample_level<B: RenderOps>(
    features: Tensor<B, 4>,
    level: &LevelPlan<B>,
    sampler: FeatureSampler,
) -> ModelResult<Tensor<B, 3>> {
    let [v, f, h, w] = features.dims();
    let n = level.sample_points.dims()[1];
    match sampler {
        FeatureSampler::Trilinear => Ok(trilinear(
            features.reshape([v, f, 1, h, w]),
            level.sample_points.clone(),
            TrilinearMethod::default(),
        )?), // [V, N, F]
        FeatureSampler::GridSample => {
            let grid = level.sample_points.clone().narrow(2, 0, 2).reshape([v, 1, n, 2]); // [V, 1, N, 2]
            let options = GridSampleOptions::new(InterpolateMode::Bilinear)
                .with_padding_mode(GridSamplePaddingMode::Zeros)
                .with_align_corners(false);
            Ok(features.grid_sample_2d(grid, options).reshape([v, f, n]).swap_dims(1, 2))
            // [V, N, F]
        }
    }
}

impl<B: RenderOps> Lifting<B> {
    /// Pyramid features `[V, F, H_l, W_l]` (finest first) and a plan for the same views to fused
    /// voxel features `[1, 2 F L, N]`, `N = Z Y X` in `[Z, Y, X]` row-major order.
    pub fn forward(
        &self,
        pyramid: &[Tensor<B, 4>; LEVELS],
        plan: &LiftingPlan<B>,
    ) -> ModelResult<Tensor<B, 3>> {
        let empty = self.empty.val(); // [L, 2 F]
        if plan.levels.len() != LEVELS {
            return Err(invalid("plan", "the plan does not cover every pyramid level"));
        }
        let mut levels = Vec::with_capacity(LEVELS);
        for (features, lp) in pyramid.iter().zip(&plan.levels) {
            let [v, f, h, w] = features.dims();
            if v != plan.views || [h, w] != lp.size || 2 * f != empty.dims()[1] {
                return Err(ModelError::Shape {
                    what: "pyramid level",
                    expected: format!(
                        "[{}, {}, {}, {}] (views and size of the plan)",
                        plan.views,
                        empty.dims()[1] / 2,
                        lp.size[0],
                        lp.size[1]
                    ),
                    got: vec![v, f, h, w],
                });
            }
            levels.push(LiftLevelInputs {
                features: features.clone(),
                points: lp.sample_points.clone(),
                mask: lp.mask.clone(),
            });
        }
        let fused = match self.sampler {
            // One fused operation where the backend has it: every level's lookups, statistics
            // and blend, written channels first.
            FeatureSampler::Trilinear => lift_pyramid(self.method, levels, empty)?, // [2 F L, N]
            FeatureSampler::GridSample => {
                let mut stats = Vec::with_capacity(LEVELS);
                for (level, (inputs, lp)) in levels.into_iter().zip(&plan.levels).enumerate() {
                    let f = inputs.features.dims()[1];
                    let e = empty.clone().narrow(0, level, 1).reshape([2 * f]);
                    let samples = sample_level(inputs.features, lp, self.sampler)?; // [V, N, F]
                    stats.push(view_statistics(samples, inputs.mask, e)?); // [N, 2 F]
                }
                Tensor::cat(stats, 1).swap_dims(0, 1) // [2 F L, N]
            }
        };
        Ok(fused.unsqueeze_dim(0)) // [1, 2 F L, N]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use nalgebra::{Point3, Vector3};
    use sslcounter_geometry::{Aabb, Distortion, Intrinsics, Pose};

    type TestBackend = NdArray;

    fn values<const D: usize>(t: Tensor<TestBackend, D>) -> Vec<f32> {
        t.into_data().convert::<f32>().to_vec().unwrap()
    }

    #[test]
    fn plan_maps_a_projected_pixel_centre_to_its_grid_coordinate() {
        let d = Default::default();
        let aabb = Aabb::new(Point3::new(-2.0, -2.0, 0.0), Point3::new(2.0, 2.0, 1.0)).unwrap();
        let grid = VoxelGrid::new(aabb, [4, 4, 2]).unwrap();
        let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5).unwrap();
        let pose = Pose::look_at(Point3::new(0.0, -8.0, 5.0), Point3::origin(), Vector3::z()).unwrap();
        let cam = Camera::new(k, Distortion::None, pose, 64, 48).unwrap();
        let plan = LiftingPlan::<TestBackend>::new(std::slice::from_ref(&cam), &grid, [48, 64], &d).unwrap();
        assert_eq!(plan.levels.len(), 3);
        assert_eq!(plan.levels[0].size, [12, 16]);
        let g = values(plan.levels[0].sample_points.clone());
        let centre = grid.centre(1, 2, 0);
        let idx = grid.flat_index(1, 2, 0);
        // Image pixel u is feature coordinate u / 4 at stride 4 (cell j centred on pixel 4 j).
        let px = cam.project(&centre).unwrap();
        assert!((g[3 * idx] - ((px.x / 4.0 + 0.5) / 16.0 * 2.0 - 1.0) as f32).abs() < 1e-4);
        assert!((g[3 * idx + 1] - ((px.y / 4.0 + 0.5) / 12.0 * 2.0 - 1.0) as f32).abs() < 1e-4);
        let c = values(plan.centres_normalised.clone());
        assert_eq!(&c[3 * idx..3 * idx + 3], &[-0.25, 0.25, -0.5]);
        assert!(LiftingPlan::<TestBackend>::new(&[], &grid, [48, 64], &d).is_err());
    }

    /// The plan against the camera's point-by-point projection ([`Camera::project`], where the
    /// plan uses the batched [`Camera::project_all`]) and the grid formula written out here: same
    /// coordinates on visible centres at every level, same visibility away from the borders, over
    /// lenses with both distortion models and a grid that reaches behind a camera.
    #[test]
    fn plan_agrees_with_point_by_point_projection() {
        let d = Default::default();
        let aabb = Aabb::new(Point3::new(-9.0, -9.0, 0.0), Point3::new(9.0, 9.0, 2.0)).unwrap();
        let grid = VoxelGrid::new(aabb, [12, 12, 3]).unwrap();
        let k = Intrinsics::new(300.0, 310.0, 159.5, 119.5).unwrap();
        let mk = |eye: Point3<f64>, dist: Distortion| {
            let pose = Pose::look_at(eye, Point3::origin(), Vector3::z()).unwrap();
            Camera::new(k, dist, pose, 320, 240).unwrap()
        };
        let cams = vec![
            mk(Point3::new(0.0, -6.0, 6.0), Distortion::None),
            mk(
                Point3::new(7.0, 3.0, 6.0),
                Distortion::RadialTangential { k1: -0.25, k2: 0.07, p1: 1e-3, p2: -1e-3, k3: 0.01 },
            ),
            mk(Point3::new(-5.0, 5.0, 9.0), Distortion::Division { kappa: -0.1 }),
        ];
        let plan = LiftingPlan::<TestBackend>::new(&cams, &grid, [240, 320], &d).unwrap();
        let centres = grid.centres();
        // Entry `v * N + n` of a level is view v's centre n. The cameras are at the image size:
        // one projection serves every level. Points that do not project are skipped below.
        let reference: Vec<(f64, f64, bool)> = cams
            .iter()
            .flat_map(|cam| centres.iter().map(move |c| cam.project(c)))
            .map(|p| match p {
                Ok(px) => (px.x, px.y, true),
                Err(Rejection::OutsideImage { pixel }) => (pixel.x, pixel.y, false),
                Err(_) => (f64::NAN, f64::NAN, false),
            })
            .collect();
        let (mut compared, mut hidden) = (0, 0);
        let (width, height) = (320.0, 240.0);
        for ((lp, [h, w]), s) in plan.levels.iter().zip(pyramid_sizes([240, 320])).zip(STRIDES) {
            let coords = values(lp.sample_points.clone());
            let mask = values(lp.mask.clone());
            assert_eq!(mask.len(), reference.len());
            for (j, &(u, v, visible)) in reference.iter().enumerate() {
                let near_border =
                    [u + 0.5, v + 0.5, width - 0.5 - u, height - 0.5 - v].iter().any(|m| m.abs() < 1e-3);
                if near_border {
                    continue;
                }
                assert_eq!(mask[j] == 1.0, visible, "visibility of entry {j} at level {w}x{h}");
                if visible {
                    let s = s as f64;
                    let gx = (u / s + 0.5) * 2.0 / w as f64 - 1.0;
                    let gy = (v / s + 0.5) * 2.0 / h as f64 - 1.0;
                    assert!((f64::from(coords[3 * j]) - gx).abs() < 1e-4, "gx of entry {j}");
                    assert!((f64::from(coords[3 * j + 1]) - gy).abs() < 1e-4, "gy of entry {j}");
                    compared += 1;
                } else {
                    hidden += 1;
                }
                assert!(coords[3 * j..3 * j + 3].iter().all(|c| c.is_finite() && c.abs() <= 2.0));
            }
        }
        assert!(compared > 100 && hidden > 100, "{compared} visible and {hidden} hidden entries compared");
    }

    /// A single bright feature cell, lifted through the real plan and fusion, lands in the voxel
    /// whose centre projects onto that cell's centre (pixel `s j`, [`pixel_to_feature`]), with
    /// its full value, at every stride and with both samplers. The image (100 x 76) is not a
    /// multiple of any stride, so a plan that scaled by `W_l / W` instead of `1 / s`, or used the
    /// pixel-block centre `s j + (s - 1) / 2`, would read the cell with bilinear weight well
    /// below one (about 0.39 at stride 4 and 0.57 at stride 16 for the old convention).
    #[test]
    fn a_bright_feature_cell_lifts_into_the_voxel_that_projects_onto_it() {
        use crate::encoder::feature_to_pixel;
        let d = Default::default();
        let aabb = Aabb::new(Point3::new(-2.0, -2.0, 0.0), Point3::new(2.0, 2.0, 1.0)).unwrap();
        let grid = VoxelGrid::new(aabb, [8, 8, 2]).unwrap();
        let (ix, iy, iz) = (3, 4, 0);
        let target = grid.centre(ix, iy, iz);
        let target_index = grid.flat_index(ix, iy, iz);
        // The camera looks straight at the target voxel's centre, so it projects onto the
        // principal point, pixel (48, 32): the centre of feature cell (32 / s, 48 / s) at every
        // stride s in 4, 8, 16.
        let (h, w) = (76usize, 100usize);
        let (px, py) = (48.0, 32.0);
        let k = Intrinsics::new(70.0, 70.0, px, py).unwrap();
        let pose = Pose::look_at(Point3::new(1.5, -7.0, 6.0), target, Vector3::z()).unwrap();
        let cam = Camera::new(k, Distortion::None, pose, w as u32, h as u32).unwrap();
        let at = cam.project(&target).unwrap();
        assert!((at.x - px).abs() < 1e-9 && (at.y - py).abs() < 1e-9);
        let plan = LiftingPlan::<TestBackend>::new(std::slice::from_ref(&cam), &grid, [h, w], &d).unwrap();
        let f = 1;
        let sizes = pyramid_sizes([h, w]);
        for sampler in [FeatureSampler::Trilinear, FeatureSampler::GridSample] {
            let lifting = LiftingConfig::new(f).with_sampler(sampler).init::<TestBackend>(&d);
            for (level, s) in STRIDES.iter().enumerate() {
                let (jx, jy) = (px as usize / s, py as usize / s);
                assert_eq!([feature_to_pixel(jx as f64, *s), feature_to_pixel(jy as f64, *s)], [px, py]);
                let pyramid: [Tensor<TestBackend, 4>; LEVELS] = std::array::from_fn(|l| {
                    let [hl, wl] = sizes[l];
                    let mut map = vec![0.0f32; hl * wl];
                    if l == level {
                        map[jy * wl + jx] = 1.0;
                    }
                    Tensor::from_data(TensorData::new(map, [1, f, hl, wl]), &d)
                });
                let fused = values(lifting.forward(&pyramid, &plan).unwrap()); // [1, 2 F L, N]
                let n = grid.len();
                // Channel 2 F level is this level's mean over the (one) view.
                let mean = &fused[2 * f * level * n..(2 * f * level + 1) * n];
                let (best, value) =
                    mean.iter()
                        .enumerate()
                        .fold((0, f32::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
                assert_eq!(best, target_index, "{sampler:?} stride {s}: brightest voxel");
                assert!((value - 1.0).abs() < 1e-4, "{sampler:?} stride {s}: the voxel reads {value}, not 1");
                let others = mean.iter().enumerate().filter(|(i, _)| *i != target_index);
                assert!(others.clone().all(|(_, v)| *v < 0.999), "{sampler:?} stride {s}");
                // Nothing leaks into the other levels' channels.
                for l in (0..LEVELS).filter(|l| *l != level) {
                    assert!(fused[2 * f * l * n..(2 * f * l + 1) * n].iter().all(|v| *v == 0.0));
                }
            }
        }
    }

    #[test]
    fn both_samplers_agree_inside_the_feature_map() {
        use burn::tensor::Distribution;
        let d = Default::default();
        let (v, f, h, w, n) = (2, 3, 5, 7, 40);
        let features = Tensor::<TestBackend, 4>::random([v, f, h, w], Distribution::Normal(0.0, 1.0), &d);
        // Points between the outermost cell centres, where both paddings agree.
        let gx = Tensor::<TestBackend, 3>::random(
            [v, n, 1],
            Distribution::Uniform(-1.0 + 1.0 / w as f64, 1.0 - 1.0 / w as f64),
            &d,
        );
        let gy = Tensor::<TestBackend, 3>::random(
            [v, n, 1],
            Distribution::Uniform(-1.0 + 1.0 / h as f64, 1.0 - 1.0 / h as f64),
            &d,
        );
        let level = LevelPlan {
            sample_points: Tensor::cat(vec![gx.clone(), gy, gx.zeros_like()], 2),
            mask: Tensor::ones([v, n, 1], &d),
            size: [h, w],
        };
        let a = sample_level(features.clone(), &level, FeatureSampler::Trilinear).unwrap();
        let b = sample_level(features, &level, FeatureSampler::GridSample).unwrap();
        assert_eq!(a.dims(), [v, n, f]);
        assert_eq!(b.dims(), [v, n, f]);
        let worst = values(a).iter().zip(values(b)).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "samplers differ by {worst}");
    }

    /// The fused lifting (the test backend, ndarray f32, has the kernel) and the burn reference
    /// give the same volume features and the same gradients for the pyramid and the empty rows,
    /// on a plan where some voxels are seen by no view.
    #[test]
    fn fused_and_reference_methods_agree() {
        use burn::backend::Autodiff;
        use burn::tensor::Distribution;
        type Ad = Autodiff<TestBackend>;
        let d = Default::default();
        let aabb = Aabb::new(Point3::new(-6.0, -6.0, 0.0), Point3::new(6.0, 6.0, 2.0)).unwrap();
        let grid = VoxelGrid::new(aabb, [10, 9, 3]).unwrap();
        let k = Intrinsics::new(60.0, 60.0, 39.5, 29.5).unwrap();
        let cams: Vec<Camera> = [Point3::new(0.0, -9.0, 5.0), Point3::new(8.0, 2.0, 4.0)]
            .into_iter()
            .map(|eye| {
                let pose = Pose::look_at(eye, Point3::new(1.0, 1.0, 0.0), Vector3::z()).unwrap();
                Camera::new(k, Distortion::None, pose, 80, 60).unwrap()
            })
            .collect();
        let plan = LiftingPlan::<Ad>::new(&cams, &grid, [60, 80], &d).unwrap();
        let counts: Vec<f32> = plan.view_counts().unwrap().into_data().to_vec().unwrap();
        assert!(
            counts.contains(&0.0) && counts.contains(&2.0),
            "the plan needs unseen and twice-seen voxels"
        );
        let f = 3;
        let mut fused = LiftingConfig::new(f).init::<Ad>(&d);
        fused.empty = Param::from_tensor(Tensor::random([LEVELS, 2 * f], Distribution::Normal(0.0, 1.0), &d));
        let reference = Lifting { method: LiftMethod::Reference, ..fused.clone() };
        let maps: Vec<Tensor<Ad, 4>> = pyramid_sizes([60, 80])
            .iter()
            .map(|&[h, w]| Tensor::random([2, f, h, w], Distribution::Normal(0.0, 1.0), &d))
            .collect();
        let probe =
            Tensor::<Ad, 3>::random([1, 2 * f * LEVELS, grid.len()], Distribution::Normal(0.0, 1.0), &d);
        let run = |lifting: &Lifting<Ad>| {
            let levels: Vec<Tensor<Ad, 4>> = maps.iter().map(|m| m.clone().require_grad()).collect();
            let pyramid = [levels[0].clone(), levels[1].clone(), levels[2].clone()];
            let out = lifting.forward(&pyramid, &plan).unwrap();
            let grads = (out.clone() * probe.clone()).sum().backward();
            let mut all = values(out.inner());
            for level in &levels {
                all.extend(values(level.grad(&grads).unwrap()));
            }
            all.extend(values(lifting.empty.grad(&grads).unwrap()));
            all
        };
        let (a, b) = (run(&fused), run(&reference));
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let diff = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(diff <= 1e-5 * scale, "fused and reference lifting differ by {diff} (scale {scale})");
    }
}
