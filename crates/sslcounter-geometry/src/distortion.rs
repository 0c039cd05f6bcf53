//! Lens distortion models in normalised image coordinates.
//!
//! Both models map an *undistorted* normalised point `x_u` (the `z = 1` plane of the camera frame)
//! to a *distorted* one `x_d`; pixels are then `K x_d`. Inversion is iterative (Newton's method
//! with the analytic Jacobian), converging to machine precision inside the region where the model
//! is one-to-one. That region is bounded by [`Distortion::max_radius`]: beyond it a strongly
//! barrel-distorted lens folds back on itself, and projection rejects such points rather than
//! returning a wrong pixel.

use nalgebra::{Matrix2, Point2, Vector2};
use serde::{Deserialize, Serialize};

use crate::error::{finite, GeometryError};

/// A lens distortion model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Distortion {
    /// An ideal pinhole.
    #[default]
    None,
    /// OpenCV's radial-tangential ("plumb bob") model:
    /// `x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)`,
    /// `y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y`.
    RadialTangential {
        /// Radial coefficient of r^2.
        k1: f64,
        /// Radial coefficient of r^4.
        k2: f64,
        /// Tangential coefficient.
        p1: f64,
        /// Tangential coefficient.
        p2: f64,
        /// Radial coefficient of r^6.
        k3: f64,
    },
    /// Tsai's single-coefficient radial model (PETS2009 calibrations), written in normalised
    /// coordinates: `x_u = x_d (1 + kappa |x_d|^2)`. Tsai's `kappa1` is given for sensor
    /// millimetres; in normalised coordinates `kappa = kappa1 * f^2` (see
    /// [`crate::calib::tsai`]).
    Division {
        /// Coefficient of `|x_d|^2`, normalised coordinates.
        kappa: f64,
    },
}

/// Radius beyond which a model is treated as not invertible (no fold found within it).
const UNBOUNDED_RADIUS: f64 = 1e6;

impl Distortion {
    /// OpenCV distortion from a coefficient list `[k1, k2, p1, p2, k3]` (4 or 5 values accepted;
    /// a missing `k3` is 0; an empty list is no distortion).
    pub fn from_opencv(coeffs: &[f64]) -> Result<Self, GeometryError> {
        if coeffs.is_empty() {
            return Ok(Distortion::None);
        }
        if !(4..=5).contains(&coeffs.len()) && coeffs.len() != 2 {
            return Err(GeometryError::WrongLength {
                field: "distortion".into(),
                expected: 5,
                found: coeffs.len(),
            });
        }
        let get = |i: usize| coeffs.get(i).copied().unwrap_or(0.0);
        let d = Distortion::RadialTangential { k1: get(0), k2: get(1), p1: get(2), p2: get(3), k3: get(4) };
        d.validate()?;
        Ok(d)
    }

    /// Checks that every coefficient is finite.
    pub fn validate(&self) -> Result<(), GeometryError> {
        match *self {
            Distortion::None => Ok(()),
            Distortion::RadialTangential { k1, k2, p1, p2, k3 } => {
                for (name, v) in [("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2), ("k3", k3)] {
                    finite(&format!("distortion.{name}"), v)?;
                }
                Ok(())
            }
            Distortion::Division { kappa } => finite("distortion.kappa", kappa).map(|_| ()),
        }
    }

    /// Undistorted normalised point -> distorted normalised point.
    ///
    /// For [`Distortion::Division`] this solves the cubic `r_d + kappa r_d^3 = r_u` by Newton's
    /// method.
    pub fn distort(&self, xu: Point2<f64>) -> Point2<f64> {
        match *self {
            Distortion::None => xu,
            Distortion::RadialTangential { .. } => Point2::from(self.rt_forward(xu.coords)),
            Distortion::Division { kappa } => {
                let ru = xu.coords.norm();
                if ru == 0.0 || kappa == 0.0 {
                    return xu;
                }
                let mut rd = ru;
                for _ in 0..50 {
                    let f = rd + kappa * rd * rd * rd - ru;
                    let df = 1.0 + 3.0 * kappa * rd * rd;
                    let step = f / df;
                    rd -= step;
                    if step.abs() < 1e-15 * ru.max(1.0) {
                        break;
                    }
                }
                Point2::from(xu.coords * (rd / ru))
            }
        }
    }

    /// Distorted normalised point -> undistorted normalised point.
    ///
    /// Closed form for [`Distortion::Division`]; Newton's method with the analytic Jacobian for
    /// [`Distortion::RadialTangential`] (converges to about 1e-15 inside the invertible region).
    pub fn undistort(&self, xd: Point2<f64>) -> Point2<f64> {
        match *self {
            Distortion::None => xd,
            Distortion::Division { kappa } => {
                Point2::from(xd.coords * (1.0 + kappa * xd.coords.norm_squared()))
            }
            Distortion::RadialTangential { .. } => {
                let target = xd.coords;
                let mut x = target;
                for _ in 0..100 {
                    let residual = self.rt_forward(x) - target;
                    if residual.norm() < 1e-15 {
                        break;
                    }
                    let Some(inv) = self.rt_jacobian(x).try_inverse() else {
                        break;
                    };
                    let step = inv * residual;
                    x -= step;
                    if step.norm() < 1e-16 {
                        break;
                    }
                }
                Point2::from(x)
            }
        }
    }

    /// The largest undistorted radius `r_u` up to which the model is one-to-one (the first zero of
    /// `d r_d / d r_u` of the radial part), or a huge value when it never folds.
    ///
    /// Projection rejects points beyond it. Tangential terms are small and ignored here.
    pub fn max_radius(&self) -> f64 {
        // Maps without a radial term never fold; the scan below would walk all of its steps to
        // say so, and projection asks for every point.
        let never_folds = match *self {
            Distortion::None => true,
            Distortion::RadialTangential { k1, k2, k3, .. } => k1 == 0.0 && k2 == 0.0 && k3 == 0.0,
            Distortion::Division { kappa } => kappa == 0.0,
        };
        if never_folds {
            return UNBOUNDED_RADIUS;
        }
        let radial = |r: f64| -> f64 {
            match *self {
                Distortion::None => r,
                Distortion::RadialTangential { k1, k2, k3, .. } => {
                    let r2 = r * r;
                    r * (1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2)
                }
                // Undistorted radius as a function of distorted radius; the forward map is its
                // inverse, which folds where this one stops increasing.
                Distortion::Division { kappa } => r * (1.0 + kappa * r * r),
            }
        };
        // Scan for the first radius where the map stops increasing. 1e-3 steps up to r = 10
        // (about 84 degrees off axis) is far finer than any lens needs.
        let step = 1e-3;
        let mut previous = radial(0.0);
        let mut r = step;
        while r <= 10.0 {
            let value = radial(r);
            if value <= previous {
                let fold = r - step;
                return match self {
                    // The fold is at distorted radius `fold`; convert to undistorted radius.
                    Distortion::Division { .. } => radial(fold),
                    _ => fold,
                };
            }
            previous = value;
            r += step;
        }
        UNBOUNDED_RADIUS
    }

    fn rt_forward(&self, x: Vector2<f64>) -> Vector2<f64> {
        let Distortion::RadialTangential { k1, k2, p1, p2, k3 } = *self else {
            return x;
        };
        let r2 = x.norm_squared();
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        Vector2::new(
            x.x * radial + 2.0 * p1 * x.x * x.y + p2 * (r2 + 2.0 * x.x * x.x),
            x.y * radial + p1 * (r2 + 2.0 * x.y * x.y) + 2.0 * p2 * x.x * x.y,
        )
    }

    fn rt_jacobian(&self, x: Vector2<f64>) -> Matrix2<f64> {
        let Distortion::RadialTangential { k1, k2, p1, p2, k3 } = *self else {
            return Matrix2::identity();
        };
        let (u, v) = (x.x, x.y);
        let r2 = u * u + v * v;
        let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
        let dradial_dr2 = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r2 * r2;
        let (dr_du, dr_dv) = (2.0 * u * dradial_dr2, 2.0 * v * dradial_dr2);
        Matrix2::new(
            radial + u * dr_du + 2.0 * p1 * v + 6.0 * p2 * u,
            u * dr_dv + 2.0 * p1 * u + 2.0 * p2 * v,
            v * dr_du + 2.0 * p1 * u + 2.0 * p2 * v,
            radial + v * dr_dv + 6.0 * p1 * v + 2.0 * p2 * u,
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const STRONG: Distortion =
        Distortion::RadialTangential { k1: -0.2489, k2: 0.07148, p1: 1e-3, p2: -5e-4, k3: 0.0 };

    #[test]
    fn jacobian_matches_finite_differences() {
        let x = Vector2::new(0.31, -0.22);
        let j = STRONG.rt_jacobian(x);
        let h = 1e-6;
        for c in 0..2 {
            let mut dx = Vector2::zeros();
            dx[c] = h;
            let fd = (STRONG.rt_forward(x + dx) - STRONG.rt_forward(x - dx)) / (2.0 * h);
            for r in 0..2 {
                assert!((fd[r] - j[(r, c)]).abs() < 1e-7, "J[{r}][{c}]");
            }
        }
    }

    #[test]
    fn division_fold_radius() {
        // r_u = r_d (1 + kappa r_d^2) with kappa < 0 peaks at r_d = sqrt(-1 / (3 kappa)).
        let d = Distortion::Division { kappa: -0.3 };
        let rd = (1.0f64 / 0.9).sqrt();
        let expected = rd * (1.0 - 0.3 * rd * rd);
        assert!((d.max_radius() - expected).abs() < 1e-3);
        assert_eq!(Distortion::None.max_radius(), UNBOUNDED_RADIUS);
        let flat = Distortion::RadialTangential { k1: 0.0, k2: 0.0, p1: 0.01, p2: 0.0, k3: 0.0 };
        assert_eq!(flat.max_radius(), UNBOUNDED_RADIUS);
        assert_eq!(Distortion::Division { kappa: 0.0 }.max_radius(), UNBOUNDED_RADIUS);
    }

    #[test]
    fn rejects_wrong_coefficient_count() {
        assert!(Distortion::from_opencv(&[0.1, 0.2, 0.3]).is_err());
        assert!(Distortion::from_opencv(&[0.1, f64::NAN, 0.0, 0.0]).is_err());
        assert_eq!(Distortion::from_opencv(&[]).unwrap(), Distortion::None);
    }

    proptest! {
        #[test]
        fn radial_tangential_round_trip(x in -0.8f64..0.8, y in -0.5f64..0.5) {
            let xu = Point2::new(x, y);
            let back = STRONG.undistort(STRONG.distort(xu));
            prop_assert!((back - xu).norm() < 1e-12);
        }

        #[test]
        fn division_round_trip(x in -0.8f64..0.8, y in -0.5f64..0.5, kappa in -0.2f64..0.2) {
            let d = Distortion::Division { kappa };
            let xu = Point2::new(x, y);
            prop_assume!(xu.coords.norm() < d.max_radius() * 0.95);
            let back = d.undistort(d.distort(xu));
            prop_assert!((back - xu).norm() < 1e-12);
        }
    }
}
