//! The synthetic world: a textured ground plane, static occluders and people.

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// A 64-bit mixer (SplitMix64's finaliser); the basis of every seeded hash here.
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Derives an independent seed for sub-stream `stream` of `seed`.
pub(crate) fn sub_seed(seed: u64, stream: u64) -> u64 {
    mix64(seed ^ mix64(stream.wrapping_add(0x5851_F42D_4C95_7F2D)))
}

/// A hash of a lattice point to `[0, 1)`.
fn lattice(seed: u64, ix: i64, iy: i64) -> f64 {
    let h = mix64(
        seed ^ mix64((ix as u64).wrapping_mul(0x9E37_79B9) ^ (iy as u64).wrapping_mul(0x85EB_CA6B) << 1),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise in `[0, 1)` on a unit lattice.
pub(crate) fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = lattice(seed, ix, iy);
    let b = lattice(seed, ix + 1, iy);
    let c = lattice(seed, ix, iy + 1);
    let d = lattice(seed, ix + 1, iy + 1);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Fractal value noise in `[0, 1)`: `octaves` octaves, each at twice the frequency and half the
/// amplitude of the previous one.
pub(crate) fn fbm(seed: u64, x: f64, y: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut freq, mut norm) = (0.0, 1.0, 1.0, 0.0);
    for o in 0..octaves {
        sum += amp * value_noise(seed.wrapping_add(o as u64 * 7919), x * freq, y * freq);
        norm += amp;
        amp *= 0.5;
        freq *= 2.0;
    }
    sum / norm
}

/// The procedural texture of the ground plane `z = 0`: paving tiles with joints, colour
/// variation at several scales and patches of a second material (grass or gravel).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GroundTexture {
    /// Texture seed.
    pub seed: u64,
    /// Paving tile side, metres.
    pub tile_m: f64,
    /// Paving colour, linear RGB in `[0, 1]`.
    pub paving: [f32; 3],
    /// Colour of the patches of the second material.
    pub patch: [f32; 3],
    /// Fraction of the ground covered by patches, `[0, 1]`.
    pub patch_fraction: f64,
}

impl GroundTexture {
    /// The albedo at ground point `(x, y)`, metres.
    pub fn albedo(&self, x: f64, y: f64) -> [f32; 3] {
        let large = fbm(self.seed, x / 9.0, y / 9.0, 3);
        let fine = fbm(self.seed ^ 0xABCD, x * 1.7, y * 1.7, 3);
        let in_patch = large > 1.0 - self.patch_fraction;
        let base = if in_patch { self.patch } else { self.paving };
        let mut shade = 0.75 + 0.45 * fine;
        if !in_patch {
            let (u, v) = ((x / self.tile_m).rem_euclid(1.0), (y / self.tile_m).rem_euclid(1.0));
            let joint = 0.04;
            if u < joint || v < joint {
                shade *= 0.55;
            }
            // Tile-to-tile brightness variation.
            let tx = (x / self.tile_m).floor() as i64;
            let ty = (y / self.tile_m).floor() as i64;
            shade *= 0.88 + 0.24 * lattice(self.seed ^ 0x1234, tx, ty);
        }
        base.map(|c| (c * shade as f32).clamp(0.0, 1.0))
    }
}

/// The shape of a static occluder.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum OccluderShape {
    /// An axis-aligned box (kiosk, bus shelter, parked vehicle, building corner).
    Box {
        /// Minimum corner, metres.
        min: Point3<f64>,
        /// Maximum corner, metres.
        max: Point3<f64>,
    },
    /// A vertical capped cylinder standing on the ground (lamp post, tree trunk, bollard).
    Pole {
        /// Ground position of the axis, metres.
        base: Point2<f64>,
        /// Radius, metres.
        radius: f64,
        /// Height, metres.
        height: f64,
    },
    /// A floating sphere (a tree crown above a trunk).
    Sphere {
        /// Centre, metres.
        centre: Point3<f64>,
        /// Radius, metres.
        radius: f64,
    },
}

/// A static occluder with its colour.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Occluder {
    /// Geometry.
    pub shape: OccluderShape,
    /// Albedo, `[0, 1]`.
    pub albedo: [f32; 3],
}

impl Occluder {
    /// The footprint that walkers must keep out of, as `(centre, half extents)` of a box or
    /// `(centre, radius)` of a disc; `None` for shapes that leave the ground free.
    pub(crate) fn footprint(&self) -> Option<Footprint> {
        match self.shape {
            OccluderShape::Box { min, max } => {
                Some(Footprint::Rect { min: Point2::new(min.x, min.y), max: Point2::new(max.x, max.y) })
            }
            OccluderShape::Pole { base, radius, .. } => Some(Footprint::Disc { centre: base, radius }),
            OccluderShape::Sphere { centre, radius } => (centre.z - radius < 2.2)
                .then_some(Footprint::Disc { centre: Point2::new(centre.x, centre.y), radius }),
        }
    }
}

/// An obstacle on the ground plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Footprint {
    /// An axis-aligned rectangle.
    Rect { min: Point2<f64>, max: Point2<f64> },
    /// A disc.
    Disc { centre: Point2<f64>, radius: f64 },
}

impl Footprint {
    /// Signed distance from `p` to the footprint's boundary (negative inside) and the outward
    /// unit direction at the nearest boundary point.
    pub(crate) fn distance(&self, p: Point2<f64>) -> (f64, nalgebra::Vector2<f64>) {
        match *self {
            Footprint::Disc { centre, radius } => {
                let d = p - centre;
                let n = d.norm();
                let dir = if n > 1e-12 { d / n } else { nalgebra::Vector2::new(1.0, 0.0) };
                (n - radius, dir)
            }
            Footprint::Rect { min, max } => {
                let c = nalgebra::center(&min, &max);
                let half = (max - min) / 2.0;
                let q = p - c;
                let dx = q.x.abs() - half.x;
                let dy = q.y.abs() - half.y;
                if dx > 0.0 || dy > 0.0 {
                    let ox = dx.max(0.0) * q.x.signum();
                    let oy = dy.max(0.0) * q.y.signum();
                    let v = nalgebra::Vector2::new(ox, oy);
                    let n = v.norm();
                    (n, if n > 1e-12 { v / n } else { nalgebra::Vector2::new(1.0, 0.0) })
                } else if dx > dy {
                    (dx, nalgebra::Vector2::new(q.x.signum(), 0.0))
                } else {
                    (dy, nalgebra::Vector2::new(0.0, q.y.signum()))
                }
            }
        }
    }
}

/// A person at one instant: a vertical capsule body and a head sphere. The annotation of a
/// person is the centre of the head.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Person {
    /// Track id, stable over a sequence.
    pub id: u32,
    /// Ground position `(x, y)` of the body axis, metres.
    pub position: Point2<f64>,
    /// Standing height (ground to top of the head), metres.
    pub height: f64,
    /// Body (capsule) radius, metres.
    pub body_radius: f64,
    /// Head sphere radius, metres.
    pub head_radius: f64,
    /// Upper-body clothing colour.
    pub shirt: [f32; 3],
    /// Lower-body clothing colour.
    pub trousers: [f32; 3],
    /// Skin colour (face).
    pub skin: [f32; 3],
    /// Hair colour (top of the head).
    pub hair: [f32; 3],
}

/// Gap between the top of the body capsule and the bottom of the head, metres.
const NECK_M: f64 = 0.04;

impl Person {
    /// The head centre (the annotation), metres.
    pub fn head_centre(&self) -> Point3<f64> {
        Point3::new(self.position.x, self.position.y, self.height - self.head_radius)
    }

    /// Height of the top of the body capsule, metres.
    pub fn body_top(&self) -> f64 {
        self.height - 2.0 * self.head_radius - NECK_M
    }

    /// End points of the body capsule's axis (the capsule is the set of points within
    /// `body_radius` of this segment), metres.
    pub fn body_axis(&self) -> (Point3<f64>, Point3<f64>) {
        let r = self.body_radius;
        let top = (self.body_top() - r).max(r);
        (Point3::new(self.position.x, self.position.y, r), Point3::new(self.position.x, self.position.y, top))
    }

    /// Height below which the body shows trousers, metres.
    pub fn hip_height(&self) -> f64 {
        0.5 * self.height
    }
}

/// The whole scene at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    /// The ground texture.
    pub ground: GroundTexture,
    /// Static occluders.
    pub occluders: Vec<Occluder>,
    /// People.
    pub people: Vec<Person>,
    /// Unit vector towards the sun (world frame, `z > 0`).
    pub sun: Vector3<f64>,
    /// Ambient light fraction in `[0, 1]`; the rest is direct (Lambertian) sunlight.
    pub ambient: f32,
    /// Whether surfaces facing the sun test for cast shadows.
    pub shadows: bool,
}
