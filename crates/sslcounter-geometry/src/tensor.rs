//! Batched geometry on tensors, generic over the burn backend.
//!
//! The host types ([`Camera`], [`Aabb`]) stay in f64; these helpers pack what a batch needs into
//! tensors at the batch boundary. Projection runs as tensor operations (so voxel centres already
//! on a device never visit the host); rays are built on the host in f64 and uploaded.

use burn::tensor::backend::Backend;
use burn::tensor::{Bool, Tensor, TensorData};
use nalgebra::Point2;

use crate::aabb::Aabb;
use crate::camera::{Camera, MIN_DEPTH};
use crate::error::GeometryError;

/// Newton iterations used to apply a [`crate::Distortion::Division`] model on tensors. The
/// iteration converges quadratically from `r_d = r_u`; eight steps reach f32 precision for any
/// lens that passes [`Camera::new`].
const DIVISION_NEWTON_STEPS: usize = 8;

/// V cameras packed as tensors (all `f32`-or-whatever the backend's float is).
#[derive(Debug, Clone)]
pub struct CameraTensors<B: Backend> {
    /// World-to-camera rotations, transposed for row-vector products: `[V, 3, 3]` holding `R^T`.
    pub rotation_t: Tensor<B, 3>,
    /// World-to-camera translations `[V, 1, 3]`.
    pub translation: Tensor<B, 3>,
    /// `fx, fy, cx, cy, skew` as `[V, 1, 5]`.
    pub intrinsics: Tensor<B, 3>,
    /// `k1, k2, p1, p2, k3, kappa` as `[V, 1, 6]` (see [`crate::Distortion::packed`]).
    pub distortion: Tensor<B, 3>,
    /// Square of the largest undistorted radius where the lens model is one-to-one, `[V, 1, 1]`.
    pub max_radius_sq: Tensor<B, 3>,
    /// Image `width, height` as `[V, 1, 2]`.
    pub size: Tensor<B, 3>,
}

impl<B: Backend> CameraTensors<B> {
    /// Packs cameras for batched projection. Fails on an empty camera list.
    pub fn new(cameras: &[Camera], device: &B::Device) -> Result<Self, GeometryError> {
        if cameras.is_empty() {
            return Err(GeometryError::Invalid {
                field: "cameras".into(),
                detail: "the view list is empty".into(),
            });
        }
        let v = cameras.len();
        let mut rot = Vec::with_capacity(v * 9);
        let mut trans = Vec::with_capacity(v * 3);
        let mut intr = Vec::with_capacity(v * 5);
        let mut dist = Vec::with_capacity(v * 6);
        let mut rmax = Vec::with_capacity(v);
        let mut size = Vec::with_capacity(v * 2);
        for cam in cameras {
            let r = cam.pose.rotation();
            // Row i of R^T is column i of R.
            for i in 0..3 {
                for j in 0..3 {
                    rot.push(r[(j, i)]);
                }
            }
            trans.extend(cam.pose.translation().iter().copied());
            let k = &cam.intrinsics;
            intr.extend([k.fx, k.fy, k.cx, k.cy, k.skew]);
            dist.extend(cam.distortion.packed());
            let m = cam.distortion.max_radius();
            rmax.push((m * m).min(1e12));
            size.extend([cam.width as f64, cam.height as f64]);
        }
        let t = |data: Vec<f64>, shape: [usize; 3]| {
            Tensor::<B, 3>::from_data(TensorData::new(data, shape), device)
        };
        Ok(Self {
            rotation_t: t(rot, [v, 3, 3]),
            translation: t(trans, [v, 1, 3]),
            intrinsics: t(intr, [v, 1, 5]),
            distortion: t(dist, [v, 1, 6]),
            max_radius_sq: t(rmax, [v, 1, 1]),
            size: t(size, [v, 1, 2]),
        })
    }

    /// Number of cameras V.
    pub fn len(&self) -> usize {
        self.rotation_t.dims()[0]
    }

    /// Always false: construction rejects an empty camera list.
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// Pixels of N world points in V views.
#[derive(Debug, Clone)]
pub struct ProjectedPoints<B: Backend> {
    /// Pixel coordinates `[V, N, 2]` as `(u, v)` (OpenCV convention). Defined (finite) for every
    /// entry, also where `valid` is false.
    pub pixels: Tensor<B, 3>,
    /// `[V, N]`: in front of the camera, inside the lens model's range and inside the image.
    pub valid: Tensor<B, 2, Bool>,
    /// Camera-frame depth `z_cam` `[V, N]`.
    pub depth: Tensor<B, 2>,
}

/// Projects N world points `[N, 3]` into every camera.
///
/// Mirrors [`Camera::project`] exactly (same rejections), in tensor operations.
pub fn project_points<B: Backend>(
    cameras: &CameraTensors<B>,
    points_world: Tensor<B, 2>,
) -> ProjectedPoints<B> {
    let v = cameras.len();
    let [n, _] = points_world.dims();
    let p = points_world.unsqueeze_dim::<3>(0).expand([v, n, 3]); // [V, N, 3]
    let p_cam = p.matmul(cameras.rotation_t.clone()) + cameras.translation.clone(); // [V, N, 3]
    let x = p_cam.clone().narrow(2, 0, 1);
    let y = p_cam.clone().narrow(2, 1, 1);
    let z = p_cam.narrow(2, 2, 1); // [V, N, 1]
    let in_front = z.clone().greater_elem(MIN_DEPTH);
    let zs = z.clone().clamp_min(MIN_DEPTH);
    let xn = x / zs.clone();
    let yn = y / zs;
    let r2 = xn.clone().powi_scalar(2) + yn.clone().powi_scalar(2);
    let in_range = r2.clone().lower_equal(cameras.max_radius_sq.clone());

    let d = |i: usize| cameras.distortion.clone().narrow(2, i, 1); // [V, 1, 1]
                                                                   // Division model (Tsai): solve r_d + kappa r_d^3 = r_u, then scale by r_d / r_u.
    let kappa = d(5);
    let ru = r2.clone().sqrt();
    let mut rd = ru.clone();
    for _ in 0..DIVISION_NEWTON_STEPS {
        let rd2 = rd.clone().powi_scalar(2);
        let f = rd.clone() + kappa.clone() * rd2.clone() * rd.clone() - ru.clone();
        let df = kappa.clone() * rd2 * 3.0 + 1.0;
        rd = rd - f / df;
    }
    let scale = (rd / ru.clone().clamp_min(1e-12)).mask_fill(ru.lower_equal_elem(1e-12), 1.0);
    let xn = xn * scale.clone();
    let yn = yn * scale;
    // Radial-tangential model (OpenCV); identity when its coefficients are zero.
    let r2 = xn.clone().powi_scalar(2) + yn.clone().powi_scalar(2);
    let (k1, k2, p1, p2, k3) = (d(0), d(1), d(2), d(3), d(4));
    let radial = k1 * r2.clone() + k2 * r2.clone().powi_scalar(2) + k3 * r2.clone().powi_scalar(3) + 1.0;
    let xy = xn.clone() * yn.clone();
    let xd = xn.clone() * radial.clone()
        + p1.clone() * xy.clone() * 2.0
        + p2.clone() * (r2.clone() + xn.powi_scalar(2) * 2.0);
    let yd = yn.clone() * radial + p1 * (r2 + yn.powi_scalar(2) * 2.0) + p2 * xy * 2.0;

    let k = |i: usize| cameras.intrinsics.clone().narrow(2, i, 1);
    let u = k(0) * xd + k(4) * yd.clone() + k(2);
    let vv = k(1) * yd + k(3);
    let w = cameras.size.clone().narrow(2, 0, 1);
    let h = cameras.size.clone().narrow(2, 1, 1);
    let inside = u
        .clone()
        .greater_equal_elem(-0.5)
        .bool_and(vv.clone().greater_equal_elem(-0.5))
        .bool_and(u.clone().lower(w - 0.5))
        .bool_and(vv.clone().lower(h - 0.5));
    let valid = in_front.bool_and(in_range).bool_and(inside);
    ProjectedPoints {
        pixels: Tensor::cat(vec![u, vv], 2),
        valid: valid.squeeze_dim::<2>(2),
        depth: z.squeeze_dim::<2>(2),
    }
}

/// Rays through K pixels of one camera, clipped to the scene box.
#[derive(Debug, Clone)]
pub struct RayTensors<B: Backend> {
    /// Ray origins `[K, 3]`, world coordinates.
    pub origins: Tensor<B, 2>,
    /// Unit directions `[K, 3]`, world coordinates.
    pub directions: Tensor<B, 2>,
    /// `(near, far)` distances along each ray `[K, 2]`; `(0, 0)` for rays that miss the box.
    pub near_far: Tensor<B, 2>,
    /// `[K]`: whether the ray crosses the box with a chord of positive length.
    pub hit: Tensor<B, 1, Bool>,
}

/// Builds rays through `pixels` of `camera` (f64 on the host, then uploaded) and clips them to
/// `aabb` with [`Aabb::intersect`]. Rays that miss get `near = far = 0` and `hit = false`: finite
/// values, never NaN.
pub fn rays_for_pixels<B: Backend>(
    camera: &Camera,
    pixels: &[Point2<f64>],
    aabb: &Aabb,
    device: &B::Device,
) -> RayTensors<B> {
    let k = pixels.len();
    let mut origins = Vec::with_capacity(3 * k);
    let mut directions = Vec::with_capacity(3 * k);
    let mut near_far = Vec::with_capacity(2 * k);
    let mut hit = Vec::with_capacity(k);
    for px in pixels {
        let ray = camera.pixel_to_ray(*px);
        origins.extend(ray.origin.iter().copied());
        directions.extend(ray.direction.iter().copied());
        match aabb.intersect(&ray) {
            Some((near, far)) => {
                near_far.extend([near, far]);
                hit.push(true);
            }
            None => {
                near_far.extend([0.0, 0.0]);
                hit.push(false);
            }
        }
    }
    let t = |data: Vec<f64>, cols: usize| Tensor::<B, 2>::from_data(TensorData::new(data, [k, cols]), device);
    RayTensors {
        origins: t(origins, 3),
        directions: t(directions, 3),
        near_far: t(near_far, 2),
        hit: Tensor::from_data(TensorData::new(hit, [k]), device),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::{Distortion, Intrinsics, Pose, Rejection};
    use burn::backend::NdArray;
    use nalgebra::{Point3, Vector3};
    use proptest::prelude::*;

    // One f32 backend for every test: burn 0.21 keys its per-device default dtype on the device
    // type, which NdArray<f32> and NdArray<f64> share, so mixing them in one process silently
    // yields f32 tensors for both.
    type B32 = NdArray<f32>;

    /// Pixels this close to the image border may flip validity under f32 rounding.
    const BORDER_MARGIN: f64 = 0.01;

    fn near_border(cam: &Camera, px: &Point2<f64>) -> bool {
        let (w, h) = (cam.width as f64 - 0.5, cam.height as f64 - 0.5);
        [px.x + 0.5, px.y + 0.5, w - px.x, h - px.y].iter().any(|d| d.abs() < BORDER_MARGIN)
    }

    fn cameras() -> Vec<Camera> {
        let k = Intrinsics::new(300.0, 310.0, 159.5, 119.5).unwrap();
        let mk = |eye: Point3<f64>, d: Distortion| {
            Camera::new(k, d, Pose::look_at(eye, Point3::origin(), Vector3::z()).unwrap(), 320, 240).unwrap()
        };
        vec![
            mk(Point3::new(0.0, -15.0, 8.0), Distortion::None),
            mk(
                Point3::new(14.0, 3.0, 6.0),
                Distortion::RadialTangential { k1: -0.25, k2: 0.07, p1: 1e-3, p2: -1e-3, k3: 0.01 },
            ),
            mk(Point3::new(-9.0, 9.0, 12.0), Distortion::Division { kappa: -0.1 }),
        ]
    }

    fn check_agreement<B: Backend>(points: &[Point3<f64>], tol: f64) {
        let device = Default::default();
        let cams = cameras();
        let packed = CameraTensors::<B>::new(&cams, &device).unwrap();
        let flat: Vec<f64> = points.iter().flat_map(|p| [p.x, p.y, p.z]).collect();
        let pts = Tensor::<B, 2>::from_data(TensorData::new(flat, [points.len(), 3]), &device);
        let out = project_points(&packed, pts);
        assert_eq!(out.pixels.dims(), [3, points.len(), 2]);
        let px: Vec<f64> = out.pixels.into_data().convert::<f64>().to_vec().unwrap();
        let valid: Vec<bool> = out.valid.into_data().to_vec().unwrap();
        for (v, cam) in cams.iter().enumerate() {
            for (i, p) in points.iter().enumerate() {
                let j = v * points.len() + i;
                match cam.project(p) {
                    Ok(host) | Err(Rejection::OutsideImage { pixel: host }) if near_border(cam, &host) => {}
                    Ok(host) => {
                        assert!(valid[j], "view {v} point {i} should be valid");
                        let d = ((px[2 * j] - host.x).powi(2) + (px[2 * j + 1] - host.y).powi(2)).sqrt();
                        assert!(d < tol, "view {v} point {i}: tensor and host differ by {d} px");
                    }
                    Err(
                        Rejection::OutsideImage { .. }
                        | Rejection::BehindCamera
                        | Rejection::BeyondDistortionRange,
                    ) => {
                        assert!(!valid[j], "view {v} point {i} should be rejected");
                    }
                }
            }
        }
    }

    #[test]
    fn tensor_projection_matches_host() {
        let mut points = vec![Point3::origin(), Point3::new(0.0, -20.0, 8.0)];
        for i in 0..50 {
            let a = i as f64 * 0.7;
            points.push(Point3::new(6.0 * a.cos(), 5.0 * a.sin(), 0.04 * i as f64));
        }
        check_agreement::<B32>(&points, 1e-4);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn tensor_projection_matches_host_on_random_points(
            xs in proptest::collection::vec((-8.0f64..8.0, -8.0f64..8.0, -1.0f64..3.0), 1..20)
        ) {
            let points: Vec<_> = xs.into_iter().map(|(x, y, z)| Point3::new(x, y, z)).collect();
            // f32 pixels on a 320-pixel image carry about 3e-5 px of rounding.
            check_agreement::<B32>(&points, 1e-4);
        }
    }

    #[test]
    fn empty_view_list_is_an_error() {
        let err = CameraTensors::<B32>::new(&[], &Default::default()).unwrap_err();
        assert!(err.to_string().contains("view list is empty"), "{err}");
    }

    #[test]
    fn rays_through_centre_hit_the_box_and_misses_are_finite() {
        let cam = &cameras()[0];
        let aabb = Aabb::new(Point3::new(-5.0, -5.0, 0.0), Point3::new(5.0, 5.0, 2.0)).unwrap();
        let centre = cam.project(&aabb.centre()).unwrap();
        let pixels = [centre, Point2::new(159.5, -0.4)];
        let rays = rays_for_pixels::<B32>(cam, &pixels, &aabb, &Default::default());
        let hit: Vec<bool> = rays.hit.into_data().to_vec().unwrap();
        let nf: Vec<f64> = rays.near_far.into_data().convert::<f64>().to_vec().unwrap();
        assert_eq!(hit, vec![true, false], "top-row pixel looks over the box");
        let o: Vec<f64> = rays.origins.into_data().convert::<f64>().to_vec().unwrap();
        let d: Vec<f64> = rays.directions.into_data().convert::<f64>().to_vec().unwrap();
        let mid = 0.5 * (nf[0] + nf[1]);
        let p = Point3::new(o[0] + mid * d[0], o[1] + mid * d[1], o[2] + mid * d[2]);
        assert!(aabb.contains(&p));
        let to_centre = (aabb.centre() - Point3::new(o[0], o[1], o[2])).norm();
        assert!(nf[0] < to_centre && to_centre < nf[1]);
        assert_eq!(&nf[2..], &[0.0, 0.0]);
    }
}
