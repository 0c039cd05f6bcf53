//! Ray batches: the rays of a step, clipped to the scene box, on the device.
//!
//! Rays are built on the host in f64 ([`HostRays`]) and uploaded once per step
//! ([`HostRays::to_batch`]). A ray that misses the box (or only grazes it) stays in the batch,
//! masked: its `valid` entry is `false` and its near and far are both `0`, so every later stage
//! sees finite numbers and the loss can drop it with [`RayBatch::valid_weights`].
//!
//! **Past the floor.** A ray that leaves the box through its floor `z = min.z` is sampled
//! [`FLOOR_MARGIN`] box heights beyond it ([`extend_through_floor`]): the floor is the SDF's
//! initial zero level, and a ray that ended there could never become opaque. Samples below the
//! floor lie outside the box; the trilinear lookup of the volume clamps them to the floor layer
//! ([`crate::trilinear()`]), so every lookup stays defined.

use burn::tensor::{backend::Backend, Bool, Int, Tensor, TensorData};
use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Camera};

use crate::error::{check_shape, RenderError, Result};
use crate::pixels::{PixelSample, ViewSize};

/// One ray on the host, in world coordinates (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HostRay {
    /// The pixel the ray goes through.
    pub pixel: PixelSample,
    /// Ray origin (the camera centre), world frame.
    pub origin: [f64; 3],
    /// Unit direction, world frame.
    pub direction: [f64; 3],
    /// Distance along the ray where it enters the scene box (`>= 0`).
    pub near: f64,
    /// Distance along the ray where sampling ends (`> near` for a valid ray): where the ray
    /// leaves the scene box, or, for a ray that leaves through the floor, where it is
    /// [`FLOOR_MARGIN`] box heights below the floor ([`HostRays::from_cameras`]).
    pub far: f64,
    /// Whether the ray crosses the box over a non-empty interval.
    pub valid: bool,
}

impl HostRay {
    /// Builds a ray from its pixel, origin, (not necessarily unit) direction and the box hit
    /// interval `Some((near, far))` or `None` for a miss. The direction is normalised; `near` is
    /// clamped to `>= 0`; a miss, or a hit whose interval is empty or not finite, yields a masked
    /// ray with `near = far = 0`.
    pub fn new(
        pixel: PixelSample,
        origin: [f64; 3],
        direction: [f64; 3],
        hit: Option<(f64, f64)>,
    ) -> Result<Self> {
        if origin.iter().any(|v| !v.is_finite()) {
            return Err(RenderError::Invalid {
                name: "ray origin",
                detail: format!("{origin:?} is not finite"),
            });
        }
        let norm = direction.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !norm.is_finite() || norm <= f64::EPSILON {
            return Err(RenderError::Invalid {
                name: "ray direction",
                detail: format!("{direction:?} cannot be normalised"),
            });
        }
        let direction = direction.map(|v| v / norm);
        let interval = hit
            .filter(|(n, f)| n.is_finite() && f.is_finite())
            .map(|(n, f)| (n.max(0.0), f))
            .filter(|(n, f)| f > n);
        let (near, far, valid) = match interval {
            Some((n, f)) => (n, f, true),
            None => (0.0, 0.0, false),
        };
        Ok(Self { pixel, origin, direction, near, far, valid })
    }
}

/// How far below the scene box's floor a ray that leaves the box through the floor is sampled,
/// as a fraction of the box height (the default of [`HostRays::from_cameras`]).
///
/// Why 0.25: the fields' SDF starts as the plane of the floor (`ground_z = -1` in normalised box
/// coordinates, where one unit is half the box height), so the last samples of such a ray lie
/// `2 FLOOR_MARGIN = 0.5` normalised units below the initial zero level. A ray that ended at the
/// floor had `s >= 0` at every sample and a NeuS opacity `1 - Phi(s_last) / Phi(s_first)` of at
/// most 0.5; with the margin, `Phi(-0.5) = sigmoid(-0.5 beta)` is `4.5e-5` at NeuS's initial
/// sharpness (`beta = e^3 ~ 20`) and still `7e-3` at `beta = 10`, so the ray can be opaque and
/// its depth is the distance to the surface. It costs a fifth of the samples of a vertical ray.
pub const FLOOR_MARGIN: f64 = 0.25;

/// The far bound of the ray `origin + t direction` that leaves `aabb` at `far`
/// ([`Aabb::intersect`]), moved to where the ray reaches `z = min.z - margin (max.z - min.z)`
/// when it leaves through the floor (it points down and its exit point lies on `z = min.z`);
/// every other ray, and any `margin <= 0`, keeps `far`. Distances are in the units of
/// `direction` (metres for a unit direction).
pub fn extend_through_floor(
    origin: [f64; 3],
    direction: [f64; 3],
    far: f64,
    aabb: &Aabb,
    margin: f64,
) -> f64 {
    let dz = direction[2];
    if !(dz < 0.0 && margin > 0.0 && far.is_finite()) {
        return far;
    }
    let t_floor = (aabb.min.z - origin[2]) / dz;
    if !((far - t_floor).abs() <= 1e-9 * far.abs().max(1.0)) {
        return far;
    }
    let below = aabb.min.z - margin * (aabb.max.z - aabb.min.z);
    let t_below = (below - origin[2]) / dz;
    if t_below.is_finite() && t_below > far {
        t_below
    } else {
        far
    }
}

/// The rays of a step on the host, in the order they will have on the device.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostRays {
    /// The rays.
    pub rays: Vec<HostRay>,
}

impl HostRays {
    /// Rays through the centres of `pixels` (view indices into `cameras`), back-projected with
    /// [`Camera::pixel_to_ray`] and clipped to `aabb` with [`Aabb::intersect`]; rays that leave
    /// through the floor are sampled [`FLOOR_MARGIN`] box heights past it
    /// ([`extend_through_floor`]).
    pub fn from_cameras(cameras: &[Camera], aabb: &Aabb, pixels: &[PixelSample]) -> Result<Self> {
        Self::from_cameras_with_floor_margin(cameras, aabb, pixels, FLOOR_MARGIN)
    }

    /// [`HostRays::from_cameras`] with an explicit floor margin (a fraction of the box height,
    /// finite and `>= 0`; 0 ends the rays at the floor).
    pub fn from_cameras_with_floor_margin(
        cameras: &[Camera],
        aabb: &Aabb,
        pixels: &[PixelSample],
        floor_margin: f64,
    ) -> Result<Self> {
        if !(floor_margin.is_finite() && floor_margin >= 0.0) {
            return Err(RenderError::Invalid {
                name: "floor margin",
                detail: format!("{floor_margin} is not a finite fraction >= 0 of the box height"),
            });
        }
        let rays = pixels
            .iter()
            .map(|p| {
                let camera = cameras.get(p.view).ok_or_else(|| RenderError::Invalid {
                    name: "pixel view",
                    detail: format!("view {} of {} cameras", p.view, cameras.len()),
                })?;
                let ray = camera.pixel_to_ray(Point2::new(f64::from(p.x), f64::from(p.y)));
                let origin = [ray.origin.x, ray.origin.y, ray.origin.z];
                let direction = [ray.direction.x, ray.direction.y, ray.direction.z];
                let hit = aabb.intersect(&ray).map(|(near, far)| {
                    (near, extend_through_floor(origin, direction, far, aabb, floor_margin))
                });
                HostRay::new(*p, origin, direction, hit)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { rays })
    }

    /// Number of rays `K`.
    pub fn len(&self) -> usize {
        self.rays.len()
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.rays.is_empty()
    }

    /// Number of rays that cross the box.
    pub fn num_valid(&self) -> usize {
        self.rays.iter().filter(|r| r.valid).count()
    }

    /// Uploads the rays as a [`RayBatch`] (f64 values converted to the backend's float type).
    pub fn to_batch<B: Backend>(&self, device: &B::Device) -> Result<RayBatch<B>> {
        let k = self.rays.len();
        if k == 0 {
            return Err(RenderError::Invalid { name: "ray batch", detail: "no rays".to_string() });
        }
        let mut origins = Vec::with_capacity(3 * k);
        let mut directions = Vec::with_capacity(3 * k);
        let mut near_far = Vec::with_capacity(2 * k);
        let mut valid = Vec::with_capacity(k);
        let mut pixels = Vec::with_capacity(2 * k);
        let mut views = Vec::with_capacity(k);
        for r in &self.rays {
            origins.extend(r.origin.iter().map(|v| *v as f32));
            directions.extend(r.direction.iter().map(|v| *v as f32));
            near_far.extend([r.near as f32, r.far as f32]);
            valid.push(r.valid);
            pixels.extend([i64::from(r.pixel.x), i64::from(r.pixel.y)]);
            views.push(r.pixel.view as i64);
        }
        RayBatch::new(
            Tensor::from_data(TensorData::new(origins, [k, 3]), device),
            Tensor::from_data(TensorData::new(directions, [k, 3]), device),
            Tensor::from_data(TensorData::new(near_far, [k, 2]), device),
            Tensor::from_data(TensorData::new(valid, [k]), device),
            Tensor::from_data(TensorData::new(pixels, [k, 2]), device),
            Tensor::from_data(TensorData::new(views, [k]), device),
        )
    }
}

/// The image sizes of `cameras`, in order (the views of [`crate::pixels::sample_pixels`]).
pub fn view_sizes(cameras: &[Camera]) -> Vec<ViewSize> {
    cameras.iter().map(|c| ViewSize { width: c.width, height: c.height }).collect()
}

/// `K` rays on the device.
#[derive(Debug, Clone)]
pub struct RayBatch<B: Backend> {
    /// Ray origins `[K, 3]`, world frame, `(x, y, z)`.
    pub origins: Tensor<B, 2>,
    /// Unit ray directions `[K, 3]`, world frame.
    pub directions: Tensor<B, 2>,
    /// Distances `[K, 2]` along each ray: column 0 is near, column 1 is far (both 0 for a masked
    /// ray).
    pub near_far: Tensor<B, 2>,
    /// `[K]`: whether the ray crosses the scene box.
    pub valid: Tensor<B, 1, Bool>,
    /// `[K, 2]`: the pixel each ray came from, `(x, y)` = (column, row).
    pub pixels: Tensor<B, 2, Int>,
    /// `[K]`: the view index each ray came from.
    pub views: Tensor<B, 1, Int>,
}

impl<B: Backend> RayBatch<B> {
    /// Assembles a batch, checking that every tensor has the shape documented on its field.
    pub fn new(
        origins: Tensor<B, 2>,
        directions: Tensor<B, 2>,
        near_far: Tensor<B, 2>,
        valid: Tensor<B, 1, Bool>,
        pixels: Tensor<B, 2, Int>,
        views: Tensor<B, 1, Int>,
    ) -> Result<Self> {
        let k = origins.dims()[0];
        check_shape("origins", &origins.dims(), &[Some(k), Some(3)])?;
        check_shape("directions", &directions.dims(), &[Some(k), Some(3)])?;
        check_shape("near_far", &near_far.dims(), &[Some(k), Some(2)])?;
        check_shape("valid", &valid.dims(), &[Some(k)])?;
        check_shape("pixels", &pixels.dims(), &[Some(k), Some(2)])?;
        check_shape("views", &views.dims(), &[Some(k)])?;
        Ok(Self { origins, directions, near_far, valid, pixels, views })
    }

    /// Number of rays `K`.
    pub fn num_rays(&self) -> usize {
        self.origins.dims()[0]
    }

    /// The device the batch lives on.
    pub fn device(&self) -> B::Device {
        self.origins.device()
    }

    /// Near distances `[K]`.
    pub fn near(&self) -> Tensor<B, 1> {
        self.near_far.clone().slice([0..self.num_rays(), 0..1]).flatten(0, 1)
    }

    /// Far distances `[K]`.
    pub fn far(&self) -> Tensor<B, 1> {
        self.near_far.clone().slice([0..self.num_rays(), 1..2]).flatten(0, 1)
    }

    /// Rays `start..start + len` as a batch of their own (for rendering or training in chunks
    /// of rays).
    pub fn narrow(&self, start: usize, len: usize) -> Result<Self> {
        let k = self.num_rays();
        if len == 0 || start + len > k {
            return Err(RenderError::Invalid {
                name: "ray range",
                detail: format!("{start}..{} of {k} rays", start + len),
            });
        }
        Self::new(
            self.origins.clone().narrow(0, start, len),
            self.directions.clone().narrow(0, start, len),
            self.near_far.clone().narrow(0, start, len),
            self.valid.clone().narrow(0, start, len),
            self.pixels.clone().narrow(0, start, len),
            self.views.clone().narrow(0, start, len),
        )
    }

    /// `[K]`: 1 for rays that cross the box, 0 for masked rays (a per-ray loss weight).
    pub fn valid_weights(&self) -> Tensor<B, 1> {
        self.valid.clone().float()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    type TestBackend = burn::backend::NdArray;

    fn px(x: u32) -> PixelSample {
        PixelSample { view: 1, x, y: 2 }
    }

    #[test]
    fn host_ray_normalises_and_masks_misses() {
        let r = HostRay::new(px(0), [0.0; 3], [0.0, 3.0, 4.0], Some((-1.0, 2.0))).unwrap();
        assert!(r.valid);
        assert_eq!(r.near, 0.0);
        assert!((r.direction[1] - 0.6).abs() < 1e-12 && (r.direction[2] - 0.8).abs() < 1e-12);
        let miss = HostRay::new(px(0), [0.0; 3], [1.0, 0.0, 0.0], None).unwrap();
        assert!(!miss.valid);
        assert_eq!((miss.near, miss.far), (0.0, 0.0));
        let graze = HostRay::new(px(0), [0.0; 3], [1.0, 0.0, 0.0], Some((2.0, 2.0))).unwrap();
        assert!(!graze.valid);
        let nan = HostRay::new(px(0), [0.0; 3], [1.0, 0.0, 0.0], Some((f64::NAN, 2.0))).unwrap();
        assert!(!nan.valid);
        assert!(HostRay::new(px(0), [0.0; 3], [0.0; 3], None).is_err());
        assert!(HostRay::new(px(0), [f64::INFINITY, 0.0, 0.0], [1.0, 0.0, 0.0], None).is_err());
    }

    #[test]
    fn batch_upload_keeps_order_and_shapes() {
        let rays = HostRays {
            rays: vec![
                HostRay::new(px(3), [1.0, 2.0, 3.0], [1.0, 0.0, 0.0], Some((0.5, 1.5))).unwrap(),
                HostRay::new(px(4), [0.0; 3], [0.0, 1.0, 0.0], None).unwrap(),
            ],
        };
        assert_eq!(rays.num_valid(), 1);
        let device = Default::default();
        let batch = rays.to_batch::<TestBackend>(&device).unwrap();
        assert_eq!(batch.num_rays(), 2);
        let near: Vec<f32> = batch.near().into_data().to_vec().unwrap();
        let far: Vec<f32> = batch.far().into_data().to_vec().unwrap();
        assert_eq!(near, vec![0.5, 0.0]);
        assert_eq!(far, vec![1.5, 0.0]);
        let w: Vec<f32> = batch.valid_weights().into_data().to_vec().unwrap();
        assert_eq!(w, vec![1.0, 0.0]);
        let pixels: Vec<i64> = batch.pixels.clone().into_data().to_vec().unwrap();
        assert_eq!(pixels, vec![3, 2, 4, 2]);
        let views: Vec<i64> = batch.views.clone().into_data().to_vec().unwrap();
        assert_eq!(views, vec![1, 1]);
        let second = batch.narrow(1, 1).unwrap();
        assert_eq!(second.num_rays(), 1);
        assert_eq!(second.far().into_data().to_vec::<f32>().unwrap(), vec![0.0]);
        assert_eq!(second.pixels.into_data().to_vec::<i64>().unwrap(), vec![4, 2]);
        assert!(batch.narrow(1, 2).is_err() && batch.narrow(0, 0).is_err());
    }

    #[test]
    fn rays_from_cameras_hit_the_box_they_look_at() {
        use nalgebra::{Point3, Vector3};
        use sslcounter_geometry::{Distortion, Intrinsics, Pose};
        let k = Intrinsics::new(100.0, 100.0, 31.5, 23.5).unwrap();
        let pose = Pose::look_at(Point3::new(0.0, -10.0, 5.0), Point3::origin(), Vector3::z()).unwrap();
        let cam = Camera::new(k, Distortion::None, pose, 64, 48).unwrap();
        let aabb = Aabb::new(Point3::new(-1.0, -1.0, -1.0), Point3::new(1.0, 1.0, 1.0)).unwrap();
        let cams = [cam];
        assert_eq!(view_sizes(&cams), vec![ViewSize { width: 64, height: 48 }]);
        let pixels = [PixelSample { view: 0, x: 31, y: 23 }, PixelSample { view: 0, x: 0, y: 0 }];
        let rays = HostRays::from_cameras(&cams, &aabb, &pixels).unwrap();
        let centre = rays.rays[0];
        assert!(centre.valid && centre.near > 0.0 && centre.far > centre.near);
        let dist = (10.0f64 * 10.0 + 5.0 * 5.0).sqrt();
        assert!(centre.near < dist && centre.far > dist);
        let p = |t: f64| (0..3).map(|i| centre.origin[i] + t * centre.direction[i]).collect::<Vec<_>>();
        assert!(p(centre.near).iter().chain(&p(centre.far)).all(|v| v.abs() <= 1.0 + 1e-9));
        // The corner pixel looks past the box.
        assert!(!rays.rays[1].valid);
        let bad = [PixelSample { view: 1, x: 0, y: 0 }];
        assert!(HostRays::from_cameras(&cams, &aabb, &bad).is_err());
    }

    #[test]
    fn rays_leaving_through_the_floor_are_sampled_past_it() {
        use nalgebra::{Point3, Vector3};
        use sslcounter_geometry::{Distortion, Intrinsics, Pose};
        let aabb = Aabb::new(Point3::new(-4.0, -4.0, 0.0), Point3::new(4.0, 4.0, 2.0)).unwrap();
        // Straight down from 5 m through the box: it enters at z = 2 and would end at z = 0.
        let ray = sslcounter_geometry::Ray { origin: Point3::new(0.5, 0.0, 5.0), direction: -Vector3::z() };
        let (near, far) = aabb.intersect(&ray).unwrap();
        assert!((near - 3.0).abs() < 1e-12 && (far - 5.0).abs() < 1e-12);
        let down = [0.0, 0.0, -1.0];
        let extended = extend_through_floor([0.5, 0.0, 5.0], down, far, &aabb, FLOOR_MARGIN);
        assert!((extended - (5.0 + FLOOR_MARGIN * 2.0)).abs() < 1e-12, "{extended}");
        assert_eq!(extend_through_floor([0.5, 0.0, 5.0], down, far, &aabb, 0.0), far);
        // A ray that leaves through a side wall keeps its exit distance.
        let side = [1.0, 0.0, -0.1];
        let n = (1.0f64 + 0.01).sqrt();
        let side = side.map(|v| v / n);
        let ray = sslcounter_geometry::Ray {
            origin: Point3::new(0.0, 0.0, 1.0),
            direction: Vector3::new(side[0], side[1], side[2]),
        };
        let (_, far) = aabb.intersect(&ray).unwrap();
        assert_eq!(extend_through_floor([0.0, 0.0, 1.0], side, far, &aabb, FLOOR_MARGIN), far);

        // Through a camera: the centre ray meets the floor near the origin and is sampled to
        // z = -0.5.
        let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5).unwrap();
        let pose = Pose::look_at(Point3::new(0.0, -10.0, 6.0), Point3::origin(), Vector3::z()).unwrap();
        let cam = Camera::new(k, Distortion::None, pose, 64, 48).unwrap();
        let pixels = [PixelSample { view: 0, x: 31, y: 23 }];
        let rays = HostRays::from_cameras(std::slice::from_ref(&cam), &aabb, &pixels).unwrap();
        let r = rays.rays[0];
        assert!(r.valid);
        let z_end = r.origin[2] + r.far * r.direction[2];
        assert!((z_end + FLOOR_MARGIN * 2.0).abs() < 1e-9, "the ray ends at z = {z_end}");
        let z_near = r.origin[2] + r.near * r.direction[2];
        assert!((z_near - 2.0).abs() < 1e-9, "it enters through the top, z = {z_near}");
        let at_floor =
            HostRays::from_cameras_with_floor_margin(std::slice::from_ref(&cam), &aabb, &pixels, 0.0)
                .unwrap()
                .rays[0];
        assert!((at_floor.origin[2] + at_floor.far * at_floor.direction[2]).abs() < 1e-9);
        assert!(HostRays::from_cameras_with_floor_margin(&[cam], &aabb, &pixels, f64::NAN).is_err());
    }

    #[test]
    fn empty_batch_and_bad_shapes_are_rejected() {
        let device = Default::default();
        assert!(HostRays::default().to_batch::<TestBackend>(&device).is_err());
        let bad = RayBatch::<TestBackend>::new(
            Tensor::zeros([2, 3], &device),
            Tensor::zeros([2, 2], &device),
            Tensor::zeros([2, 2], &device),
            Tensor::from_data([true, true], &device),
            Tensor::zeros([2, 2], &device),
            Tensor::zeros([2], &device),
        );
        assert!(bad.is_err());
    }
}
