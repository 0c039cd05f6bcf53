//! Rays and axis-aligned scene boxes.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{finite, GeometryError};

/// A ray in world coordinates: `p(t) = origin + t * direction`, `direction` of unit length, so
/// `t` is metric distance along the ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Ray origin, world coordinates.
    pub origin: Point3<f64>,
    /// Unit direction, world coordinates.
    pub direction: Vector3<f64>,
}

impl Ray {
    /// The point at distance `t` along the ray.
    pub fn at(&self, t: f64) -> Point3<f64> {
        self.origin + self.direction * t
    }
}

/// An axis-aligned box in world coordinates (the scene box of a dataset).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "AabbRecord")]
pub struct Aabb {
    /// Minimum corner, world coordinates.
    pub min: Point3<f64>,
    /// Maximum corner, world coordinates.
    pub max: Point3<f64>,
}

impl Aabb {
    /// Builds a box, validating that corners are finite and `min < max` on every axis.
    pub fn new(min: Point3<f64>, max: Point3<f64>) -> Result<Self, GeometryError> {
        let b = Self { min, max };
        b.validate()?;
        Ok(b)
    }

    /// Checks the invariants of [`Aabb::new`] (for deserialised boxes).
    pub fn validate(&self) -> Result<(), GeometryError> {
        for (axis, name) in ["x", "y", "z"].iter().enumerate() {
            finite(&format!("aabb.min.{name}"), self.min[axis])?;
            finite(&format!("aabb.max.{name}"), self.max[axis])?;
            if !(self.max[axis] > self.min[axis]) {
                return Err(GeometryError::Invalid {
                    field: format!("aabb.{name}"),
                    detail: format!("min {} must be below max {}", self.min[axis], self.max[axis]),
                });
            }
        }
        Ok(())
    }

    /// Edge lengths.
    pub fn extent(&self) -> Vector3<f64> {
        self.max - self.min
    }

    /// Centre point.
    pub fn centre(&self) -> Point3<f64> {
        nalgebra::center(&self.min, &self.max)
    }

    /// Whether a point lies inside or on the box.
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The eight corners.
    pub fn corners(&self) -> [Point3<f64>; 8] {
        let (a, b) = (self.min, self.max);
        [
            Point3::new(a.x, a.y, a.z),
            Point3::new(b.x, a.y, a.z),
            Point3::new(a.x, b.y, a.z),
            Point3::new(b.x, b.y, a.z),
            Point3::new(a.x, a.y, b.z),
            Point3::new(b.x, a.y, b.z),
            Point3::new(a.x, b.y, b.z),
            Point3::new(b.x, b.y, b.z),
        ]
    }

    /// Slab intersection of a ray with the box.
    ///
    /// Returns `(near, far)` distances along the ray with `0 <= near < far` (a ray starting
    /// inside the box has `near = 0`), or `None` when the ray misses the box, only grazes it
    /// (zero-length chord) or the box lies behind the origin. Axis-parallel rays are handled
    /// without dividing by zero.
    pub fn intersect(&self, ray: &Ray) -> Option<(f64, f64)> {
        let mut near = 0.0f64;
        let mut far = f64::INFINITY;
        for i in 0..3 {
            let o = ray.origin[i];
            let d = ray.direction[i];
            if d.abs() < 1e-300 {
                if o < self.min[i] || o > self.max[i] {
                    return None;
                }
                continue;
            }
            let t0 = (self.min[i] - o) / d;
            let t1 = (self.max[i] - o) / d;
            let (lo, hi) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
            near = near.max(lo);
            far = far.min(hi);
        }
        (near.is_finite() && far.is_finite() && far > near).then_some((near, far))
    }
}

/// The serialised form of an [`Aabb`], validated when read back.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AabbRecord {
    min: Point3<f64>,
    max: Point3<f64>,
}

impl TryFrom<AabbRecord> for Aabb {
    type Error = GeometryError;
    fn try_from(r: AabbRecord) -> Result<Self, GeometryError> {
        Aabb::new(r.min, r.max)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn unit_box() -> Aabb {
        Aabb::new(Point3::new(-1.0, -2.0, 0.0), Point3::new(1.0, 2.0, 2.0)).unwrap()
    }

    #[test]
    fn ray_through_centre_hits() {
        let b = unit_box();
        let origin = Point3::new(-5.0, 0.0, 1.0);
        let ray = Ray { origin, direction: (b.centre() - origin).normalize() };
        let (near, far) = b.intersect(&ray).unwrap();
        assert!((near - 4.0).abs() < 1e-12 && (far - 6.0).abs() < 1e-12);
    }

    #[test]
    fn misses_and_behind() {
        let b = unit_box();
        let ray = Ray { origin: Point3::new(-5.0, 0.0, 3.0), direction: Vector3::x() };
        assert_eq!(b.intersect(&ray), None, "axis-parallel miss above the box");
        let ray = Ray { origin: Point3::new(5.0, 0.0, 1.0), direction: Vector3::x() };
        assert_eq!(b.intersect(&ray), None, "box behind the origin");
        let ray = Ray { origin: Point3::new(-5.0, 2.0, 2.0), direction: Vector3::x() };
        assert!(b.intersect(&ray).is_some_and(|(n, f)| f > n), "edge-on ray along a face is inside");
    }

    #[test]
    fn inside_starts_at_zero() {
        let ray = Ray { origin: Point3::new(0.0, 0.0, 1.0), direction: Vector3::z() };
        assert_eq!(unit_box().intersect(&ray), Some((0.0, 1.0)));
    }

    #[test]
    fn rejects_inverted_box() {
        let err = Aabb::new(Point3::new(0.0, 0.0, 1.0), Point3::new(1.0, 1.0, 0.0)).unwrap_err();
        assert!(err.to_string().contains("aabb.z"), "{err}");
    }

    proptest! {
        #[test]
        fn chord_endpoints_lie_on_the_box(
            ox in -10.0f64..10.0, oy in -10.0f64..10.0, oz in -10.0f64..10.0,
            dx in -1.0f64..1.0, dy in -1.0f64..1.0, dz in -1.0f64..1.0,
        ) {
            let d = Vector3::new(dx, dy, dz);
            prop_assume!(d.norm() > 1e-3);
            let b = unit_box();
            let ray = Ray { origin: Point3::new(ox, oy, oz), direction: d.normalize() };
            if let Some((near, far)) = b.intersect(&ray) {
                let grown = Aabb::new(b.min - Vector3::repeat(1e-9), b.max + Vector3::repeat(1e-9)).unwrap();
                prop_assert!(grown.contains(&ray.at(near)) && grown.contains(&ray.at(far)));
                prop_assert!(grown.contains(&ray.at(0.5 * (near + far))));
            } else {
                // A miss: no sampled point along the ray lies strictly inside.
                for k in 0..200 {
                    let p = ray.at(k as f64 * 0.15);
                    let shrunk = Aabb::new(b.min + Vector3::repeat(1e-6), b.max - Vector3::repeat(1e-6)).unwrap();
                    prop_assert!(!shrunk.contains(&p));
                }
            }
        }
    }
}
