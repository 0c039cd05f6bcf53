//! A synthetic scene: its box, static world and camera rig.

use nalgebra::{Point2, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sslcounter_geometry::{Aabb, Camera, Distortion, Intrinsics, Pose};

use super::config::{Preset, RigLayout, SynthConfig};
use super::world::{sub_seed, GroundTexture, Occluder, OccluderShape, World};
use crate::error::DataError;

/// A synthetic scene: place, static content and camera rig.
#[derive(Debug, Clone)]
pub struct SynthScene {
    /// Scene name (`scene00`, ...).
    pub name: String,
    /// Scene box.
    pub scene_box: Aabb,
    /// Static world content (no people).
    pub world: World,
    /// `(camera id, camera)` of every camera of the rig.
    pub cameras: Vec<(String, Camera)>,
    /// Hotspots where groups cluster.
    pub hotspots: Vec<Point2<f64>>,
}

pub(crate) fn range(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

/// Scene `index` of `config`: its world (ground, occluders, sun), crowd hotspots and cameras,
/// all drawn from the scene's own seed (in this order, so a scene does not change when
/// another's draws do).
pub(crate) fn build_scene(config: &SynthConfig, index: usize) -> Result<SynthScene, DataError> {
    let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(config.seed, 1_000 + index as u64));
    let scene_box = config.scene_box()?;
    let (world, hotspots) = random_world(config, &mut rng);
    let base_az = rng.random_range(0.0..std::f64::consts::TAU);
    let mut cameras = Vec::with_capacity(config.rig.cameras);
    for c in 0..config.rig.cameras {
        let camera = random_camera(config, &mut rng, base_az, c)
            .map_err(|e| DataError::config(format!("scene {index} camera {c}"), e.to_string()))?;
        cameras.push((format!("cam{c:02}"), camera));
    }
    Ok(SynthScene { name: format!("scene{index:02}"), scene_box, world, cameras, hotspots })
}

/// A uniform point of the scene's ground, at least `inset` metres inside its edges.
fn ground_point(rng: &mut ChaCha8Rng, config: &SynthConfig, inset: f64) -> Point2<f64> {
    let [ex, ey] = config.scene_extent_m;
    let (hx, hy) = (ex / 2.0, ey / 2.0);
    Point2::new(rng.random_range(-hx + inset..hx - inset), rng.random_range(-hy + inset..hy - inset))
}

/// The scene's world without people (ground texture, occluders, sun), and the crowd's
/// hotspots.
fn random_world(config: &SynthConfig, rng: &mut ChaCha8Rng) -> (World, Vec<Point2<f64>>) {
    let grey = rng.random_range(0.35..0.6f32);
    let warm = rng.random_range(0.0..0.12f32);
    let ground = GroundTexture {
        seed: rng.random(),
        tile_m: rng.random_range(0.6..2.0),
        paving: [grey + warm, grey + warm * 0.6, grey],
        patch: if rng.random_bool(0.5) { [0.22, 0.42, 0.16] } else { [0.52, 0.45, 0.34] },
        patch_fraction: rng.random_range(0.1..0.35),
    };
    let occluders = random_occluders(config, rng);
    let hotspots = (0..rng.random_range(1..=3)).map(|_| ground_point(rng, config, 2.0)).collect();
    let elevation = rng.random_range(35.0f64..70.0).to_radians();
    let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
    let sun = Vector3::new(elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin());
    (World { ground, occluders, people: vec![], sun, ambient: 0.38, shadows: config.shadows }, hotspots)
}

/// The preset's boxes, poles and trees (a trunk and a spherical crown each).
fn random_occluders(config: &SynthConfig, rng: &mut ChaCha8Rng) -> Vec<Occluder> {
    let mut occluders = Vec::new();
    for _ in 0..config.occluders.boxes {
        let c = ground_point(rng, config, 2.0);
        let (sx, sy, sz) =
            (rng.random_range(1.0..4.0), rng.random_range(1.0..3.0), rng.random_range(1.2..3.0));
        let g = rng.random_range(0.25..0.8f32);
        occluders.push(Occluder {
            shape: OccluderShape::Box {
                min: Point3::new(c.x - sx / 2.0, c.y - sy / 2.0, 0.0),
                max: Point3::new(c.x + sx / 2.0, c.y + sy / 2.0, sz),
            },
            albedo: [g * rng.random_range(0.8..1.2), g, g * rng.random_range(0.8..1.2)],
        });
    }
    for _ in 0..config.occluders.poles {
        let c = ground_point(rng, config, 0.5);
        let g = rng.random_range(0.15..0.5f32);
        occluders.push(Occluder {
            shape: OccluderShape::Pole {
                base: c,
                radius: rng.random_range(0.06..0.16),
                height: rng.random_range(3.0..6.0),
            },
            albedo: [g, g, g * 1.05],
        });
    }
    for _ in 0..config.occluders.trees {
        let c = ground_point(rng, config, 1.0);
        let trunk_h = rng.random_range(2.6..4.0);
        let crown = rng.random_range(1.2..2.2);
        occluders.push(Occluder {
            shape: OccluderShape::Pole { base: c, radius: rng.random_range(0.14..0.25), height: trunk_h },
            albedo: [0.32, 0.22, 0.14],
        });
        let green = rng.random_range(0.25..0.45f32);
        occluders.push(Occluder {
            shape: OccluderShape::Sphere {
                centre: Point3::new(c.x, c.y, trunk_h + 0.7 * crown),
                radius: crown,
            },
            albedo: [green * 0.45, green, green * 0.35],
        });
    }
    occluders
}

/// Camera `c` of the rig: aimed at the scene (or, scattered, at a ground point), placed by the
/// rig's layout around `base_az`, with the preset's field of view and lens distortion.
fn random_camera(
    config: &SynthConfig,
    rng: &mut ChaCha8Rng,
    base_az: f64,
    c: usize,
) -> Result<Camera, sslcounter_geometry::GeometryError> {
    let rig = &config.rig;
    let [ex, ey] = config.scene_extent_m;
    let target = match rig.layout {
        RigLayout::Scattered => {
            let p = ground_point(rng, config, 0.1 * ex.min(ey));
            Point3::new(p.x, p.y, 0.0)
        }
        _ => Point3::new(rng.random_range(-0.1..0.1) * ex, rng.random_range(-0.1..0.1) * ey, 0.0),
    };
    let az = match rig.layout {
        RigLayout::Around => {
            base_az + c as f64 * std::f64::consts::TAU / rig.cameras as f64 + rng.random_range(-0.25..0.25)
        }
        RigLayout::OneSide => {
            let f = if rig.cameras > 1 { c as f64 / (rig.cameras - 1) as f64 - 0.5 } else { 0.0 };
            base_az + f * 150f64.to_radians() + rng.random_range(-0.15..0.15)
        }
        RigLayout::Scattered => rng.random_range(0.0..std::f64::consts::TAU),
    };
    let dist = range(rng, rig.distance_m);
    let h = range(rng, rig.height_m);
    let eye = Point3::new(target.x + dist * az.cos(), target.y + dist * az.sin(), h);
    let pose = Pose::look_at(eye, target, Vector3::z())?;
    let hfov = range(rng, rig.hfov_deg).to_radians();
    let f = (config.width as f64 / 2.0) / (hfov / 2.0).tan();
    let intrinsics =
        Intrinsics::new(f, f, (config.width as f64 - 1.0) / 2.0, (config.height as f64 - 1.0) / 2.0)?;
    let distortion = match (config.distortion, config.preset) {
        (false, _) => Distortion::None,
        (true, Preset::Pets) => Distortion::Division { kappa: rng.random_range(0.02..0.06) },
        (true, _) => Distortion::RadialTangential {
            k1: rng.random_range(-0.12..-0.05),
            k2: rng.random_range(0.0..0.015),
            p1: rng.random_range(-2e-4..2e-4),
            p2: rng.random_range(-2e-4..2e-4),
            k3: 0.0,
        },
    };
    Camera::new(intrinsics, distortion, pose, config.width, config.height)
}
