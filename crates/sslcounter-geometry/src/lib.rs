//! Host-side geometry for multi-view crowd counting, in f64, with no tensor library.
//!
//! Everything here is in metres, in a right-handed world frame with z up; every name says its
//! frame (`p_world`, `p_cam`, `world_to_camera`). Everything is f64 on [`nalgebra`]; the model
//! and renderer crates convert what a batch needs into tensors at the batch boundary.
//!
//! - [`Intrinsics`], [`Distortion`] (OpenCV radial-tangential and Tsai's single-kappa model),
//!   [`Pose`] (world-to-camera: `p_cam = R_cw p_world + t_cw`, camera x right, y down, z forward)
//!   and [`Camera`]: projection with a [`Rejection`] that says why a point has no pixel, and
//!   back-projection of a pixel to a world [`Ray`] with iterative undistortion; [`Mirror`]
//!   reflects the world through a vertical plane and [`Camera::mirrored`] each camera with it
//!   (its image flipped left to right).
//! - [`calib`]: cameras from the benchmarks' calibration forms (OpenCV K / rvec / tvec, CVCS json,
//!   CityStreet's K with [R|t], PETS2009's Tsai XML, the MVDet layout's OpenCV FileStorage files),
//!   validated on construction; [`filestorage`] reads OpenCV's XML and YAML FileStorage files.
//! - [`Aabb`] with slab ray intersection; [`VoxelGrid`] over a box with the normalised-coordinate
//!   convention that trilinear lookup uses (see [`voxel`]); [`GroundGrid`] for bird's-eye maps.
//!
//! Pixels follow OpenCV: integer coordinates are pixel centres, an image of width W covers
//! `[-0.5, W - 0.5)`.
//!
//! ```
//! use nalgebra::{Point2, Point3, Vector3};
//! use sslcounter_geometry::{Camera, Distortion, Intrinsics, Pose};
//!
//! let k = Intrinsics::new(500.0, 500.0, 319.5, 239.5)?;
//! let pose = Pose::look_at(Point3::new(0.0, -10.0, 6.0), Point3::origin(), Vector3::z())?;
//! let cam = Camera::new(k, Distortion::RadialTangential { k1: -0.2, k2: 0.04, p1: 0.0, p2: 0.0, k3: 0.0 }, pose, 640, 480)?;
//! let pixel = Point2::new(100.0, 50.0);
//! let ray = cam.pixel_to_ray(pixel);
//! let back = cam.project(&ray.at(7.5)).expect("in view");
//! assert!((back - pixel).norm() < 1e-6);
//! # Ok::<(), sslcounter_geometry::GeometryError>(())
//! ```
#![deny(missing_docs)]

mod aabb;
pub mod calib;
mod camera;
mod distortion;
mod error;
pub mod filestorage;
mod intrinsics;
mod mirror;
mod pose;
pub mod voxel;

pub use aabb::{Aabb, Ray};
pub use camera::{Camera, Rejection, MIN_DEPTH};
pub use distortion::Distortion;
pub use error::GeometryError;
pub use intrinsics::Intrinsics;
pub use mirror::{flip_pixel, Mirror};
pub use pose::{Pose, ROTATION_TOLERANCE};
pub use voxel::{GroundGrid, VoxelGrid};
