//! Calibrated cameras: projection and back-projection.

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::aabb::Ray;
use crate::distortion::Distortion;
use crate::error::GeometryError;
use crate::intrinsics::Intrinsics;
use crate::pose::Pose;

/// Smallest camera-frame depth (world units) at which a point counts as in front of the camera.
pub const MIN_DEPTH: f64 = 1e-6;

/// Why a world point has no pixel in a camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejection {
    /// The point is at or behind the camera's image plane (`z_cam <= MIN_DEPTH`).
    BehindCamera,
    /// The point lies outside the region where the lens model is one-to-one (a strongly
    /// distorted lens would fold it back into the image at a wrong pixel).
    BeyondDistortionRange,
    /// The point projects outside the image; the pixel it would have is attached.
    OutsideImage {
        /// The pixel, outside `[-0.5, W - 0.5) x [-0.5, H - 0.5)`.
        pixel: Point2<f64>,
    },
}

/// A calibrated camera: intrinsics, lens distortion, world-to-camera pose and image size.
///
/// Pixels follow OpenCV: integer coordinates are pixel centres, so the image covers
/// `[-0.5, W - 0.5) x [-0.5, H - 0.5)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CameraRecord")]
pub struct Camera {
    /// Pinhole intrinsics, pixels.
    pub intrinsics: Intrinsics,
    /// Lens distortion in normalised coordinates.
    pub distortion: Distortion,
    /// World-to-camera pose.
    pub pose: Pose,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl Camera {
    /// Builds a camera, validating every part and checking that the lens model can be inverted
    /// over the whole image (so that [`Camera::pixel_to_ray`] is exact for every pixel).
    pub fn new(
        intrinsics: Intrinsics,
        distortion: Distortion,
        pose: Pose,
        width: u32,
        height: u32,
    ) -> Result<Self, GeometryError> {
        intrinsics.validate()?;
        distortion.validate()?;
        if width == 0 || height == 0 {
            return Err(GeometryError::Invalid {
                field: "camera.size".into(),
                detail: format!("image size must be positive, got {width}x{height}"),
            });
        }
        let camera = Self { intrinsics, distortion, pose, width, height };
        camera.check_invertible()?;
        Ok(camera)
    }

    /// Image size as `(width, height)`.
    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Whether a pixel lies inside the image.
    pub fn contains_pixel(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x < self.width as f64 - 0.5
            && pixel.y < self.height as f64 - 0.5
    }

    /// Projects a world point to a pixel, or says why it has none.
    pub fn project(&self, p_world: &Point3<f64>) -> Result<Point2<f64>, Rejection> {
        let pixel = self.project_unbounded(p_world)?;
        if self.contains_pixel(&pixel) {
            Ok(pixel)
        } else {
            Err(Rejection::OutsideImage { pixel })
        }
    }

    /// Projects a world point to a pixel without checking the image bounds (the pixel may lie
    /// outside the image). Still rejects points behind the camera or beyond the lens model's
    /// invertible range.
    pub fn project_unbounded(&self, p_world: &Point3<f64>) -> Result<Point2<f64>, Rejection> {
        self.project_unbounded_within(p_world, self.distortion.max_radius())
    }

    /// [`Camera::project`] of many points: one result per point, in order. The lens model's
    /// invertible radius ([`Distortion::max_radius`], a numerical scan for distorted lenses) is
    /// found once for all of them.
    pub fn project_all(&self, points_world: &[Point3<f64>]) -> Vec<Result<Point2<f64>, Rejection>> {
        let max_radius = self.distortion.max_radius();
        points_world
            .iter()
            .map(|p| {
                let pixel = self.project_unbounded_within(p, max_radius)?;
                if self.contains_pixel(&pixel) {
                    Ok(pixel)
                } else {
                    Err(Rejection::OutsideImage { pixel })
                }
            })
            .collect()
    }

    fn project_unbounded_within(
        &self,
        p_world: &Point3<f64>,
        max_radius: f64,
    ) -> Result<Point2<f64>, Rejection> {
        let p_cam = self.pose.world_to_camera(p_world);
        if p_cam.z <= MIN_DEPTH {
            return Err(Rejection::BehindCamera);
        }
        let xu = Point2::new(p_cam.x / p_cam.z, p_cam.y / p_cam.z);
        if xu.coords.norm() > max_radius {
            return Err(Rejection::BeyondDistortionRange);
        }
        Ok(self.intrinsics.to_pixel(self.distortion.distort(xu)))
    }

    /// Camera-frame depth (`z_cam`) of a world point.
    pub fn depth_of(&self, p_world: &Point3<f64>) -> f64 {
        self.pose.world_to_camera(p_world).z
    }

    /// Back-projects a pixel to a ray in world coordinates: origin at the optical centre, unit
    /// direction through the (undistorted) pixel.
    pub fn pixel_to_ray(&self, pixel: Point2<f64>) -> Ray {
        let xu = self.distortion.undistort(self.intrinsics.to_normalised(pixel));
        let d_cam = Vector3::new(xu.x, xu.y, 1.0);
        let direction = self.pose.camera_to_world_direction(&d_cam).normalize();
        Ray { origin: self.pose.centre(), direction }
    }

    /// The same camera for an image resized to `width x height` (e.g. a feature map at stride 4).
    pub fn resized(&self, width: u32, height: u32) -> Result<Self, GeometryError> {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Camera::new(self.intrinsics.scaled(sx, sy), self.distortion, self.pose, width, height)
    }

    /// Checks that undistortion converges at the image border, where distortion is strongest:
    /// at the four corners and the four edge midpoints of the image's outer pixel edges, a set
    /// that mirroring the image left-right or top-bottom maps onto itself.
    fn check_invertible(&self) -> Result<(), GeometryError> {
        let (w, h) = (self.width as f64 - 0.5, self.height as f64 - 0.5);
        let (mid_x, mid_y) = ((w - 0.5) / 2.0, (h - 0.5) / 2.0);
        let max_r = self.distortion.max_radius();
        let border = [
            (-0.5, -0.5),
            (w, -0.5),
            (-0.5, h),
            (w, h),
            (mid_x, -0.5),
            (mid_x, h),
            (-0.5, mid_y),
            (w, mid_y),
        ];
        for pixel in border {
            let pixel = Point2::new(pixel.0, pixel.1);
            let xd = self.intrinsics.to_normalised(pixel);
            let xu = self.distortion.undistort(xd);
            let residual = (self.distortion.distort(xu) - xd).norm();
            if !(residual < 1e-9) || xu.coords.norm() > max_r {
                return Err(GeometryError::Invalid {
                    field: "camera.distortion".into(),
                    detail: format!(
                        "the lens model cannot be inverted at pixel ({:.1}, {:.1}); \
                         the coefficients fold the image",
                        pixel.x, pixel.y
                    ),
                });
            }
        }
        Ok(())
    }
}

/// The serialised form of a [`Camera`], validated by [`Camera::new`] when read back.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraRecord {
    intrinsics: Intrinsics,
    #[serde(default)]
    distortion: Distortion,
    pose: Pose,
    width: u32,
    height: u32,
}

impl TryFrom<CameraRecord> for Camera {
    type Error = GeometryError;
    fn try_from(r: CameraRecord) -> Result<Self, GeometryError> {
        Camera::new(r.intrinsics, r.distortion, r.pose, r.width, r.height)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn camera(distortion: Distortion) -> Camera {
        let k = Intrinsics::new(400.0, 410.0, 159.5, 119.5).unwrap();
        let pose = Pose::look_at(Point3::new(0.0, -12.0, 8.0), Point3::origin(), Vector3::z()).unwrap();
        Camera::new(k, distortion, pose, 320, 240).unwrap()
    }

    #[test]
    fn serde_round_trip_validates() {
        let cam = camera(Distortion::Division { kappa: -0.05 });
        let json = serde_json::to_string(&cam).unwrap();
        let back: Camera = serde_json::from_str(&json).unwrap();
        assert_eq!(back.size(), cam.size());
        assert!((back.pose.rotation() - cam.pose.rotation()).abs().max() < 1e-15);
        let bad = json.replacen("\"fx\":400.0", "\"fx\":-400.0", 1);
        let err = serde_json::from_str::<Camera>(&bad).unwrap_err().to_string();
        assert!(err.contains("intrinsics.fx must be positive"), "{err}");
    }

    #[test]
    fn optical_axis_lands_on_principal_point() {
        let cam = camera(Distortion::RadialTangential { k1: -0.3, k2: 0.1, p1: 0.001, p2: 0.002, k3: 0.0 });
        let px = cam.project(&Point3::origin()).unwrap();
        assert!((px - Point2::new(159.5, 119.5)).norm() < 1e-9, "{px}");
    }

    #[test]
    fn project_all_is_project_per_point() {
        let mut points = vec![Point3::new(0.0, -20.0, 8.0), Point3::new(40.0, 0.0, 0.0)];
        for i in 0..200 {
            let a = f64::from(i) * 0.37;
            points.push(Point3::new(9.0 * a.cos(), 9.0 * a.sin(), 0.02 * f64::from(i)));
        }
        for d in [
            Distortion::None,
            Distortion::RadialTangential { k1: -0.5, k2: 0.0, p1: 0.001, p2: 0.0, k3: 0.0 },
            Distortion::Division { kappa: -0.1 },
        ] {
            let cam = camera(d);
            let each: Vec<_> = points.iter().map(|p| cam.project(p)).collect();
            assert_eq!(cam.project_all(&points), each, "{d:?}");
        }
    }

    #[test]
    fn rejections_say_why() {
        let cam = camera(Distortion::None);
        assert_eq!(cam.project(&Point3::new(0.0, -20.0, 8.0)), Err(Rejection::BehindCamera));
        assert!(matches!(cam.project(&Point3::new(40.0, 0.0, 0.0)), Err(Rejection::OutsideImage { .. })));
        let folding = Distortion::RadialTangential { k1: -0.5, k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0 };
        let k = Intrinsics::new(100.0, 100.0, 9.5, 9.5).unwrap();
        let cam = Camera::new(k, folding, cam.pose, 20, 20).unwrap();
        // Far off axis (normalised radius 2 > fold radius ~0.82) is rejected, not folded back.
        let p = cam.pose.camera_to_world(&Point3::new(2.0, 0.0, 1.0));
        assert_eq!(cam.project(&p), Err(Rejection::BeyondDistortionRange));
    }

    #[test]
    fn folding_lens_over_the_image_is_an_error() {
        let folding = Distortion::RadialTangential { k1: -0.5, k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0 };
        let k = Intrinsics::new(100.0, 100.0, 159.5, 119.5).unwrap();
        let err = Camera::new(k, folding, camera(Distortion::None).pose, 320, 240).unwrap_err();
        assert!(err.to_string().contains("camera.distortion"), "{err}");
    }

    #[test]
    fn ray_through_pixel_hits_the_point() {
        let cam = camera(Distortion::Division { kappa: -0.05 });
        let p = Point3::new(1.5, 2.0, 0.3);
        let px = cam.project(&p).unwrap();
        let ray = cam.pixel_to_ray(px);
        let t = (p - ray.origin).norm();
        assert!((ray.at(t) - p).norm() < 1e-9);
    }

    proptest! {
        #[test]
        fn pixel_ray_pixel_round_trip(u in 0.0f64..319.0, v in 0.0f64..239.0, depth in 1.0f64..40.0) {
            for d in [
                Distortion::None,
                Distortion::RadialTangential { k1: -0.25, k2: 0.07, p1: 1e-3, p2: -1e-3, k3: 0.0 },
                Distortion::Division { kappa: -0.08 },
            ] {
                let cam = camera(d);
                let ray = cam.pixel_to_ray(Point2::new(u, v));
                let back = cam.project(&ray.at(depth)).unwrap();
                prop_assert!((back - Point2::new(u, v)).norm() < 1e-6);
            }
        }
    }
}
