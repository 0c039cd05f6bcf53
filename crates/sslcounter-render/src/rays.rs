//! Ray batches: the rays of a step, clipped to the scene box, on the device.
//!
//! Rays are built on the host in f64 ([`HostRays`]) and uploaded once per step
//! ([`HostRays::to_batch`]). A ray that misses the box (or only grazes it) stays in the batch,
//! masked: its `valid` entry is `false` and its near and far are both `0`, so every later stage
//! sees finite numbers and the loss can drop it with [`RayBatch::valid_weights`].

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
    /// Distance along the ray where it leaves the scene box (`> near` for a valid ray).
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

/// The rays of a step on the host, in the order they will have on the device.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostRays {
    /// The rays.
    pub rays: Vec<HostRay>,
}

impl HostRays {
    /// Rays through the centres of `pixels` (view indices into `cameras`), back-projected with
    /// [`Camera::pixel_to_ray`] and clipped to `aabb` with [`Aabb::intersect`].
    pub fn from_cameras(cameras: &[Camera], aabb: &Aabb, pixels: &[PixelSample]) -> Result<Self> {
        let rays = pixels
            .iter()
            .map(|p| {
                let camera = cameras.get(p.view).ok_or_else(|| RenderError::Invalid {
                    name: "pixel view",
                    detail: format!("view {} of {} cameras", p.view, cameras.len()),
                })?;
                let ray = camera.pixel_to_ray(Point2::new(f64::from(p.x), f64::from(p.y)));
                HostRay::new(
                    *p,
                    [ray.origin.x, ray.origin.y, ray.origin.z],
                    [ray.direction.x, ray.direction.y, ray.direction.z],
                    aabb.intersect(&ray),
                )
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
