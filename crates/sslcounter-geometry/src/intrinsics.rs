//! Pinhole intrinsics.

use nalgebra::{Matrix3, Point2};
use serde::{Deserialize, Serialize};

use crate::error::{finite, positive, GeometryError};

/// Pinhole intrinsics in pixels (OpenCV convention: integer pixel coordinates are pixel centres).
///
/// Maps a normalised image point `(x, y)` (undistorted, `z = 1` plane of the camera frame) to the
/// pixel `(fx x + skew y + cx, fy y + cy)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Skew (usually 0), pixels.
    #[serde(default)]
    pub skew: f64,
}

impl Intrinsics {
    /// Builds intrinsics without skew, validating that focal lengths are positive and every value
    /// is finite.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, GeometryError> {
        Self::with_skew(fx, fy, cx, cy, 0.0)
    }

    /// Builds intrinsics with an explicit skew term.
    pub fn with_skew(fx: f64, fy: f64, cx: f64, cy: f64, skew: f64) -> Result<Self, GeometryError> {
        let k = Self { fx, fy, cx, cy, skew };
        k.validate()?;
        Ok(k)
    }

    /// Builds intrinsics from a 3x3 camera matrix `K` (row-major `[[fx, s, cx], [0, fy, cy],
    /// [0, 0, 1]]`).
    pub fn from_matrix(k: &Matrix3<f64>) -> Result<Self, GeometryError> {
        for (r, c, want) in [(1, 0, 0.0), (2, 0, 0.0), (2, 1, 0.0), (2, 2, 1.0)] {
            let v = finite(&format!("K[{r}][{c}]"), k[(r, c)])?;
            if (v - want).abs() > 1e-9 {
                return Err(GeometryError::Invalid {
                    field: format!("K[{r}][{c}]"),
                    detail: format!("expected {want}, got {v}"),
                });
            }
        }
        Self::with_skew(k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)], k[(0, 1)])
    }

    /// Checks every invariant; constructors call this, deserialised values should too.
    pub fn validate(&self) -> Result<(), GeometryError> {
        positive("intrinsics.fx", self.fx)?;
        positive("intrinsics.fy", self.fy)?;
        finite("intrinsics.cx", self.cx)?;
        finite("intrinsics.cy", self.cy)?;
        finite("intrinsics.skew", self.skew)?;
        Ok(())
    }

    /// The camera matrix `K`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, self.skew, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Normalised image point (undistorted `z = 1` plane) to pixel.
    pub fn to_pixel(&self, xn: Point2<f64>) -> Point2<f64> {
        Point2::new(self.fx * xn.x + self.skew * xn.y + self.cx, self.fy * xn.y + self.cy)
    }

    /// Pixel to normalised image point (inverse of [`Intrinsics::to_pixel`]).
    pub fn to_normalised(&self, pixel: Point2<f64>) -> Point2<f64> {
        let y = (pixel.y - self.cy) / self.fy;
        let x = (pixel.x - self.cx - self.skew * y) / self.fx;
        Point2::new(x, y)
    }

    /// The same intrinsics for an image resized by `scale` (e.g. 0.25 for a quarter-resolution
    /// feature map), keeping the OpenCV pixel-centre convention.
    pub fn scaled(&self, scale_x: f64, scale_y: f64) -> Self {
        Self {
            fx: self.fx * scale_x,
            fy: self.fy * scale_y,
            cx: (self.cx + 0.5) * scale_x - 0.5,
            cy: (self.cy + 0.5) * scale_y - 0.5,
            skew: self.skew * scale_x,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_nan_focal_length() {
        let err = Intrinsics::new(f64::NAN, 100.0, 10.0, 10.0).unwrap_err();
        assert!(err.to_string().contains("intrinsics.fx"), "{err}");
    }

    #[test]
    fn rejects_negative_focal_length() {
        let err = Intrinsics::new(100.0, -1.0, 10.0, 10.0).unwrap_err();
        assert!(err.to_string().contains("intrinsics.fy must be positive"), "{err}");
    }

    #[test]
    fn pixel_round_trip_with_skew() {
        let k = Intrinsics::with_skew(500.0, 480.0, 320.0, 240.0, 2.0).unwrap();
        let px = Point2::new(17.25, 401.5);
        let back = k.to_pixel(k.to_normalised(px));
        assert!((back - px).norm() < 1e-12);
    }

    #[test]
    fn scaling_keeps_pixel_centres() {
        // The centre of the image stays the centre after downscaling.
        let k = Intrinsics::new(100.0, 100.0, 63.5, 47.5).unwrap();
        let s = k.scaled(0.25, 0.25);
        assert!((s.cx - 15.5).abs() < 1e-12 && (s.cy - 11.5).abs() < 1e-12);
    }

    #[test]
    fn from_matrix_checks_last_row() {
        let mut m = Matrix3::new(100.0, 0.0, 5.0, 0.0, 100.0, 5.0, 0.0, 0.0, 1.0);
        assert!(Intrinsics::from_matrix(&m).is_ok());
        m[(2, 2)] = 2.0;
        assert!(Intrinsics::from_matrix(&m).is_err());
    }
}
