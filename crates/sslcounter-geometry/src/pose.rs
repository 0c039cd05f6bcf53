//! Rigid world-to-camera poses.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3, SVD};
use serde::{Deserialize, Serialize};

use crate::error::{finite, GeometryError};

/// Largest tolerated deviation of `R^T R` from the identity, element-wise. Published calibrations
/// print rotations with about 7 significant digits; this accepts those and rejects anything that
/// is not meant to be a rotation.
pub const ROTATION_TOLERANCE: f64 = 1e-4;

/// A world-to-camera rigid transform: `p_cam = R_cw * p_world + t_cw`.
///
/// The camera frame follows OpenCV: x right, y down, z forward (the viewing direction).
/// Construction validates the rotation and re-orthonormalises it (nearest rotation), so that
/// projection and back-projection are exact inverses even when the input was rounded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PoseRecord", into = "PoseRecord")]
pub struct Pose {
    /// `R_cw`: rotates world vectors into the camera frame.
    world_to_camera_rotation: Rotation3<f64>,
    /// `t_cw`, world units (metres).
    world_to_camera_translation: Vector3<f64>,
}

impl Pose {
    /// Builds a pose from `R_cw` and `t_cw`, validating that every value is finite and that the
    /// rotation is orthonormal with determinant +1 (within [`ROTATION_TOLERANCE`]).
    pub fn new(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Result<Self, GeometryError> {
        for r in 0..3 {
            for c in 0..3 {
                finite(&format!("pose.rotation[{r}][{c}]"), rotation[(r, c)])?;
            }
            finite(&format!("pose.translation[{r}]"), translation[r])?;
        }
        let gram_error = (rotation.transpose() * rotation - Matrix3::identity()).abs().max();
        if gram_error > ROTATION_TOLERANCE {
            return Err(GeometryError::NotARotation {
                field: "pose.rotation".into(),
                detail: format!("R^T R differs from the identity by {gram_error:.3e}"),
            });
        }
        let det = rotation.determinant();
        if det <= 0.0 {
            return Err(GeometryError::NotARotation {
                field: "pose.rotation".into(),
                detail: format!("determinant is {det:.6}, expected +1 (a reflection?)"),
            });
        }
        Ok(Self {
            world_to_camera_rotation: nearest_rotation(&rotation),
            world_to_camera_translation: translation,
        })
    }

    /// Builds a pose from an OpenCV Rodrigues vector `rvec` (axis times angle, radians) and a
    /// translation `tvec`, both world-to-camera.
    pub fn from_rodrigues(rvec: [f64; 3], tvec: [f64; 3]) -> Result<Self, GeometryError> {
        for (i, v) in rvec.iter().enumerate() {
            finite(&format!("pose.rvec[{i}]"), *v)?;
        }
        let rotation = Rotation3::from_scaled_axis(Vector3::from(rvec));
        Self::new(*rotation.matrix(), Vector3::from(tvec))
    }

    /// A camera at `eye` looking at `target`, with `up` (world) pointing up in the image.
    pub fn look_at(eye: Point3<f64>, target: Point3<f64>, up: Vector3<f64>) -> Result<Self, GeometryError> {
        let forward = target - eye;
        if !(forward.norm() > 1e-12) {
            return Err(GeometryError::Invalid {
                field: "pose.target".into(),
                detail: "target coincides with the eye".into(),
            });
        }
        let z = forward.normalize();
        let x = z.cross(&up);
        if !(x.norm() > 1e-9) {
            return Err(GeometryError::Invalid {
                field: "pose.up".into(),
                detail: "up is parallel to the viewing direction".into(),
            });
        }
        let x = x.normalize();
        let y = z.cross(&x);
        let rotation = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let translation = -(rotation * eye.coords);
        Self::new(rotation, translation)
    }

    /// `R_cw`.
    pub fn rotation(&self) -> &Matrix3<f64> {
        self.world_to_camera_rotation.matrix()
    }

    /// `t_cw`.
    pub fn translation(&self) -> &Vector3<f64> {
        &self.world_to_camera_translation
    }

    /// World point to camera frame.
    pub fn world_to_camera(&self, p_world: &Point3<f64>) -> Point3<f64> {
        self.world_to_camera_rotation * p_world + self.world_to_camera_translation
    }

    /// Camera-frame point to world frame.
    pub fn camera_to_world(&self, p_cam: &Point3<f64>) -> Point3<f64> {
        self.world_to_camera_rotation.inverse() * (p_cam - self.world_to_camera_translation)
    }

    /// Camera-frame direction to world frame.
    pub fn camera_to_world_direction(&self, d_cam: &Vector3<f64>) -> Vector3<f64> {
        self.world_to_camera_rotation.inverse() * d_cam
    }

    /// The optical centre in world coordinates, `-R_cw^T t_cw`.
    pub fn centre(&self) -> Point3<f64> {
        self.camera_to_world(&Point3::origin())
    }

    /// The pose after changing world coordinates by `p_world = A p_new + b` and scaling world
    /// units by `unit` (e.g. 0.001 for millimetres to metres): the returned pose maps `p_new`
    /// (in the new units) to the camera frame in the new units.
    pub fn reframed(&self, a: &Matrix3<f64>, b: &Vector3<f64>, unit: f64) -> Result<Self, GeometryError> {
        let r = self.rotation() * a;
        let t = (self.rotation() * b + self.world_to_camera_translation) * unit;
        Self::new(r, t)
    }
}

/// The serialised form of a [`Pose`]: plain arrays, validated when read back.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PoseRecord {
    /// `R_cw`, row-major.
    rotation: [[f64; 3]; 3],
    /// `t_cw`.
    translation: [f64; 3],
}

impl TryFrom<PoseRecord> for Pose {
    type Error = GeometryError;
    fn try_from(r: PoseRecord) -> Result<Self, GeometryError> {
        Pose::new(Matrix3::from_fn(|i, j| r.rotation[i][j]), Vector3::from(r.translation))
    }
}

impl From<Pose> for PoseRecord {
    fn from(p: Pose) -> Self {
        let m = p.rotation();
        let t = p.translation();
        PoseRecord {
            rotation: [
                [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
                [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
                [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
            ],
            translation: [t.x, t.y, t.z],
        }
    }
}

/// The rotation nearest to `m` in the Frobenius norm (polar decomposition by SVD).
fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = SVD::new(*m, true, true);
    match (svd.u, svd.v_t) {
        (Some(u), Some(v_t)) => {
            let mut r = u * v_t;
            if r.determinant() < 0.0 {
                let mut u = u;
                u.column_mut(2).neg_mut();
                r = u * v_t;
            }
            Rotation3::from_matrix_unchecked(r)
        }
        _ => Rotation3::from_matrix_unchecked(*m),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn rejects_non_orthonormal_rotation() {
        let r = Matrix3::new(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let err = Pose::new(r, Vector3::zeros()).unwrap_err();
        assert!(err.to_string().contains("pose.rotation is not a proper rotation"), "{err}");
    }

    #[test]
    fn rejects_reflection() {
        let r = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0);
        let err = Pose::new(r, Vector3::zeros()).unwrap_err();
        assert!(err.to_string().contains("determinant"), "{err}");
    }

    #[test]
    fn rejects_nan_translation() {
        let err = Pose::new(Matrix3::identity(), Vector3::new(0.0, f64::NAN, 0.0)).unwrap_err();
        assert!(err.to_string().contains("pose.translation[1]"), "{err}");
    }

    #[test]
    fn look_at_points_the_optical_axis_at_the_target() {
        let eye = Point3::new(10.0, -4.0, 8.0);
        let target = Point3::new(1.0, 2.0, 0.0);
        let pose = Pose::look_at(eye, target, Vector3::z()).unwrap();
        assert!((pose.centre() - eye).norm() < 1e-12);
        let p = pose.world_to_camera(&target);
        assert!(p.x.abs() < 1e-12 && p.y.abs() < 1e-12 && p.z > 0.0);
        // World up points to image up (negative camera y).
        let above = pose.world_to_camera(&(target + Vector3::z()));
        assert!(above.y < 0.0);
    }

    #[test]
    fn rodrigues_matches_axis_angle() {
        let pose = Pose::from_rodrigues([0.0, 0.0, std::f64::consts::FRAC_PI_2], [0.0; 3]).unwrap();
        let p = pose.world_to_camera(&Point3::new(1.0, 0.0, 0.0));
        assert!((p - Point3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn rounded_rotation_is_re_orthonormalised() {
        let exact = Rotation3::from_euler_angles(0.3, -0.2, 1.1);
        let rounded = exact.matrix().map(|v: f64| (v * 1e6).round() / 1e6);
        let pose = Pose::new(rounded, Vector3::zeros()).unwrap();
        let gram = pose.rotation().transpose() * pose.rotation() - Matrix3::identity();
        assert!(gram.abs().max() < 1e-14);
    }
}
