//! Mirror images of a calibrated scene: the world reflected through a vertical plane, and each
//! camera reflected with it.
//!
//! Reflecting the world by `S` (a reflection, `det S = -1`) and every camera's frame by
//! `F = diag(-1, 1, 1)` (its x axis) keeps the world-to-camera rotation proper: `R' = F R S`,
//! `det R' = +1`. A point `p` seen at pixel `(u, v)` is then seen, reflected, at
//! `(W - 1 - u, v)`: the mirrored camera's image is the original image flipped left to right,
//! pixel for pixel, with the principal point at `W - 1 - cx` and the odd-in-x terms of the lens
//! model (skew, OpenCV's `p2`) negated. So a flipped image, its mirrored camera and the mirrored
//! labels are a consistent new scene, which is what training-time mirroring needs.

use nalgebra::{Matrix3, Point2, Point3, Vector3};

use crate::camera::Camera;
use crate::distortion::Distortion;
use crate::error::GeometryError;
use crate::intrinsics::Intrinsics;
use crate::pose::Pose;

/// A reflection of the world through a vertical plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mirror {
    /// Through the plane `x = at`: `(x, y, z) -> (2 at - x, y, z)`.
    X {
        /// Where the plane crosses the x axis, metres.
        at: f64,
    },
    /// Through the plane `y = at`: `(x, y, z) -> (x, 2 at - y, z)`.
    Y {
        /// Where the plane crosses the y axis, metres.
        at: f64,
    },
}

impl Mirror {
    /// `(S, b)` with the reflection `p' = S p + b` (`S` is its own inverse and `S b = -b`, so
    /// also `p = S p' + b`).
    fn affine(&self) -> (Matrix3<f64>, Vector3<f64>) {
        match *self {
            Mirror::X { at } => {
                (Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0)), Vector3::new(2.0 * at, 0.0, 0.0))
            }
            Mirror::Y { at } => {
                (Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0)), Vector3::new(0.0, 2.0 * at, 0.0))
            }
        }
    }

    /// The reflected world point.
    pub fn point(&self, p_world: &Point3<f64>) -> Point3<f64> {
        let (s, b) = self.affine();
        Point3::from(s * p_world.coords + b)
    }
}

/// The pixel of an image `width` wide flipped left to right: `(W - 1 - x, y)` (OpenCV pixel
/// centres, so the flip maps pixel centres onto pixel centres).
pub fn flip_pixel(pixel: &Point2<f64>, width: u32) -> Point2<f64> {
    Point2::new(width as f64 - 1.0 - pixel.x, pixel.y)
}

impl Camera {
    /// This camera reflected with the world through `mirror`: it sees `mirror.point(p)` at
    /// [`flip_pixel`] of the pixel at which this camera sees `p`. Validated like
    /// [`Camera::new`].
    pub fn mirrored(&self, mirror: &Mirror) -> Result<Camera, GeometryError> {
        let (s, b) = mirror.affine();
        let flip_x = Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0));
        // p_cam' = F (R (S p' + b) + t) = (F R S) p' + F (R b + t).
        let r = flip_x * self.pose.rotation() * s;
        let t = flip_x * (self.pose.rotation() * b + self.pose.translation());
        let k = &self.intrinsics;
        let intrinsics = Intrinsics::with_skew(k.fx, k.fy, self.width as f64 - 1.0 - k.cx, k.cy, -k.skew)?;
        // x_d must stay odd in x: OpenCV's p2 term `p2 (r^2 + 2 x^2)` in x_d and `2 p2 x y` in
        // y_d are the ones that change sign; the radial and Tsai models are symmetric.
        let distortion = match self.distortion {
            Distortion::RadialTangential { k1, k2, p1, p2, k3 } => {
                Distortion::RadialTangential { k1, k2, p1, p2: -p2, k3 }
            }
            other => other,
        };
        Camera::new(intrinsics, distortion, Pose::new(r, t)?, self.width, self.height)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn camera(distortion: Distortion) -> Camera {
        let k = Intrinsics::with_skew(400.0, 410.0, 150.3, 125.1, 0.7).unwrap();
        let pose =
            Pose::look_at(Point3::new(3.0, -12.0, 8.0), Point3::new(1.0, 0.5, 0.0), Vector3::z()).unwrap();
        Camera::new(k, distortion, pose, 320, 240).unwrap()
    }

    /// The border check of [`Camera::new`] samples a set of pixels that the left-right flip
    /// maps onto itself, so a lens over an image is accepted exactly when its mirror image is
    /// (principal point at `W - 1 - cx`, `p2` negated). Swept over lenses whose tangential terms
    /// fold a small image at different places: the earlier six-pixel set (both left-hand edge
    /// midpoints but neither right-hand one) disagreed with the mirror image on 8 of these 600.
    #[test]
    fn a_lens_is_accepted_exactly_when_its_mirror_image_is() {
        let pose = camera(Distortion::None).pose;
        let (width, height) = (64u32, 48u32);
        let lens = |k1: f64, p1: f64, p2: f64, cx: f64, cy: f64| {
            let k = Intrinsics::new(40.0, 40.0, cx, cy).unwrap();
            Camera::new(k, Distortion::RadialTangential { k1, k2: 0.0, p1, p2, k3: 0.0 }, pose, width, height)
        };
        let (mut accepted, mut refused) = (0, 0);
        for k1 in [-0.2, 0.1] {
            for p1 in [-0.18, -0.12, 0.0, 0.12, 0.18] {
                for p2 in [-0.18, -0.12, 0.12, 0.18] {
                    for cx in [7.0, 17.0, 26.0, 41.0, 51.0] {
                        for cy in [9.0, 24.0, 39.0] {
                            let case = format!("k1 {k1}, p1 {p1}, p2 {p2}, cx {cx}, cy {cy}");
                            let cam = lens(k1, p1, p2, cx, cy);
                            let image = lens(k1, p1, -p2, f64::from(width) - 1.0 - cx, cy);
                            assert_eq!(cam.is_ok(), image.is_ok(), "{case}");
                            let Ok(cam) = cam else {
                                refused += 1;
                                continue;
                            };
                            accepted += 1;
                            for m in [Mirror::X { at: 0.3 }, Mirror::Y { at: -0.2 }] {
                                assert!(cam.mirrored(&m).is_ok(), "{m:?}: {case}");
                            }
                        }
                    }
                }
            }
        }
        assert!(
            accepted > 100 && refused > 100,
            "the sweep must span the fold: {accepted} accepted, {refused} refused"
        );
    }

    fn points() -> Vec<Point3<f64>> {
        let mut out = Vec::new();
        for i in 0..7 {
            for j in 0..7 {
                out.push(Point3::new(
                    -4.0 + 1.3 * i as f64,
                    -3.0 + 1.1 * j as f64,
                    0.3 * ((i + j) % 4) as f64,
                ));
            }
        }
        out
    }

    #[test]
    fn a_mirrored_camera_sees_the_mirrored_world_in_the_flipped_image() {
        let lenses = [
            Distortion::None,
            Distortion::RadialTangential { k1: -0.25, k2: 0.06, p1: 0.003, p2: -0.004, k3: 0.01 },
            Distortion::Division { kappa: -0.04 },
        ];
        for lens in lenses {
            let cam = camera(lens);
            for mirror in [Mirror::X { at: 0.7 }, Mirror::Y { at: -1.2 }] {
                let m = cam.mirrored(&mirror).unwrap();
                assert!(m.pose.rotation().determinant() > 0.999);
                let mut seen = 0;
                for p in points() {
                    let (Ok(px), Ok(mx)) =
                        (cam.project_unbounded(&p), m.project_unbounded(&mirror.point(&p)))
                    else {
                        continue;
                    };
                    seen += 1;
                    let want = flip_pixel(&px, cam.width);
                    assert!((mx - want).norm() < 1e-7, "{lens:?} {mirror:?}: {mx} vs {want}");
                    assert!((m.depth_of(&mirror.point(&p)) - cam.depth_of(&p)).abs() < 1e-9);
                }
                assert!(seen > 30, "{seen}");
                // Rays back: the flipped pixel's ray passes through the mirrored point.
                let p = Point3::new(0.5, 0.2, 1.0);
                let ray = m.pixel_to_ray(flip_pixel(&cam.project(&p).unwrap(), cam.width));
                let q = mirror.point(&p);
                let t = (q - ray.origin).dot(&ray.direction);
                assert!((ray.at(t) - q).norm() < 1e-6, "{lens:?} {mirror:?}");
            }
        }
    }

    #[test]
    fn mirroring_twice_gives_the_camera_back() {
        let cam = camera(Distortion::RadialTangential { k1: -0.2, k2: 0.0, p1: 0.001, p2: 0.002, k3: 0.0 });
        let mirror = Mirror::X { at: 2.5 };
        let back = cam.mirrored(&mirror).unwrap().mirrored(&mirror).unwrap();
        assert!((back.pose.rotation() - cam.pose.rotation()).abs().max() < 1e-12);
        assert!((back.pose.translation() - cam.pose.translation()).abs().max() < 1e-12);
        assert_eq!((back.intrinsics, back.distortion), (cam.intrinsics, cam.distortion));
        assert_eq!(mirror.point(&mirror.point(&Point3::new(1.0, 2.0, 3.0))), Point3::new(1.0, 2.0, 3.0));
    }
}
