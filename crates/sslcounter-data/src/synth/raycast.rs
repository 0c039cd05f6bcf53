//! An analytic ray caster for [`World`]s: ray-primitive intersection, Lambertian shading with
//! ambient light and cast shadows, mild sensor noise; parallel over image rows (rayon).

use nalgebra::{Point2, Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use sslcounter_geometry::{Camera, Ray};

use crate::array::{
    InstanceMask, Map2, RgbImage, MASK_GROUND, MASK_OCCLUDER_BASE, MASK_PERSON_BASE, MASK_SKY,
};
use crate::synth::world::{OccluderShape, Person, World};

/// Smallest accepted hit distance, metres (avoids self-intersection of shadow rays).
const T_MIN: f64 = 1e-6;

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// The ground plane `z = 0`.
    Ground,
    /// Static occluder `k` of [`World::occluders`].
    Occluder(usize),
    /// The body of person `k` of [`World::people`].
    Body(usize),
    /// The head of person `k` of [`World::people`].
    Head(usize),
}

/// The nearest intersection of a ray with the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray direction, metres.
    pub t: f64,
    /// Unit surface normal facing the ray origin's side.
    pub normal: Vector3<f64>,
    /// The surface hit.
    pub surface: Surface,
}

/// Nearest `t > T_MIN` where a ray meets the sphere `|p - c| = r`.
pub fn intersect_sphere(ray: &Ray, c: &Point3<f64>, r: f64) -> Option<f64> {
    let oc = ray.origin - c;
    let b = oc.dot(&ray.direction);
    let cc = oc.norm_squared() - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t0 = -b - s;
    if t0 > T_MIN {
        return Some(t0);
    }
    let t1 = -b + s;
    (t1 > T_MIN).then_some(t1)
}

/// Nearest hit of a ray with a vertical cylinder side `|(p - axis).xy| = r`, `z in [z0, z1]`.
fn intersect_vertical_cylinder(
    ray: &Ray,
    axis: Point2<f64>,
    r: f64,
    z0: f64,
    z1: f64,
) -> Option<(f64, Vector3<f64>)> {
    let (dx, dy) = (ray.direction.x, ray.direction.y);
    let (ox, oy) = (ray.origin.x - axis.x, ray.origin.y - axis.y);
    let a = dx * dx + dy * dy;
    if a < 1e-18 {
        return None;
    }
    let b = ox * dx + oy * dy;
    let c = ox * ox + oy * oy - r * r;
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    for t in [(-b - s) / a, (-b + s) / a] {
        if t > T_MIN {
            let z = ray.origin.z + t * ray.direction.z;
            if z >= z0 && z <= z1 {
                let n = Vector3::new(ox + t * dx, oy + t * dy, 0.0) / r;
                return Some((t, n));
            }
        }
    }
    None
}

/// Nearest hit of a ray with a vertical capsule (segment `a`-`b` along z, radius `r`).
fn intersect_capsule(ray: &Ray, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> Option<(f64, Vector3<f64>)> {
    let mut best = intersect_vertical_cylinder(ray, Point2::new(a.x, a.y), r, a.z, b.z);
    for c in [a, b] {
        if let Some(t) = intersect_sphere(ray, c, r) {
            if best.is_none_or(|(bt, _)| t < bt) {
                let n = (ray.at(t) - c) / r;
                best = Some((t, n));
            }
        }
    }
    best
}

/// Nearest hit of a ray with an axis-aligned box, with the normal of the face entered.
fn intersect_box(ray: &Ray, min: &Point3<f64>, max: &Point3<f64>) -> Option<(f64, Vector3<f64>)> {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    let mut axis = 0usize;
    for i in 0..3 {
        let d = ray.direction[i];
        let o = ray.origin[i];
        if d.abs() < 1e-15 {
            if o < min[i] || o > max[i] {
                return None;
            }
            continue;
        }
        let (mut t0, mut t1) = ((min[i] - o) / d, (max[i] - o) / d);
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        if t0 > t_near {
            t_near = t0;
            axis = i;
        }
        t_far = t_far.min(t1);
        if t_near > t_far {
            return None;
        }
    }
    if t_near <= T_MIN || !t_near.is_finite() {
        return None;
    }
    let mut n = Vector3::zeros();
    n[axis] = -ray.direction[axis].signum();
    Some((t_near, n))
}

/// Whether a ray can hit a person at all (a cheap bounding-box rejection).
fn may_hit_person(ray: &Ray, p: &Person, t_max: f64) -> bool {
    let r = p.body_radius.max(p.head_radius);
    let min = Point3::new(p.position.x - r, p.position.y - r, 0.0);
    let max = Point3::new(p.position.x + r, p.position.y + r, p.height);
    let mut t0 = 0.0f64;
    let mut t1 = t_max;
    for i in 0..3 {
        let d = ray.direction[i];
        let o = ray.origin[i];
        if d.abs() < 1e-15 {
            if o < min[i] || o > max[i] {
                return false;
            }
            continue;
        }
        let (mut a, mut b) = ((min[i] - o) / d, (max[i] - o) / d);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        t0 = t0.max(a);
        t1 = t1.min(b);
        if t0 > t1 {
            return false;
        }
    }
    true
}

/// Intersects a ray with one occluder.
fn intersect_occluder(ray: &Ray, shape: &OccluderShape) -> Option<(f64, Vector3<f64>)> {
    match *shape {
        OccluderShape::Box { min, max } => intersect_box(ray, &min, &max),
        OccluderShape::Pole { base, radius, height } => {
            let mut best = intersect_vertical_cylinder(ray, base, radius, 0.0, height);
            // Top cap.
            if ray.direction.z.abs() > 1e-15 {
                let t = (height - ray.origin.z) / ray.direction.z;
                if t > T_MIN && best.is_none_or(|(bt, _)| t < bt) {
                    let p = ray.at(t);
                    if (p.x - base.x).powi(2) + (p.y - base.y).powi(2) <= radius * radius {
                        best = Some((t, Vector3::new(0.0, 0.0, 1.0)));
                    }
                }
            }
            best
        }
        OccluderShape::Sphere { centre, radius } => {
            intersect_sphere(ray, &centre, radius).map(|t| (t, (ray.at(t) - centre) / radius))
        }
    }
}

/// The nearest hit of `ray` (unit direction) with the world closer than `t_max`, skipping the
/// body and head of person `skip` when given.
pub fn trace(world: &World, ray: &Ray, t_max: f64, skip: Option<usize>) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    let mut limit = t_max;
    if ray.direction.z < -1e-15 && ray.origin.z > 0.0 {
        let t = -ray.origin.z / ray.direction.z;
        if t > T_MIN && t < limit {
            limit = t;
            best = Some(Hit { t, normal: Vector3::z(), surface: Surface::Ground });
        }
    }
    for (k, o) in world.occluders.iter().enumerate() {
        if let Some((t, n)) = intersect_occluder(ray, &o.shape) {
            if t < limit {
                limit = t;
                best = Some(Hit { t, normal: n, surface: Surface::Occluder(k) });
            }
        }
    }
    for (k, p) in world.people.iter().enumerate() {
        if Some(k) == skip || !may_hit_person(ray, p, limit) {
            continue;
        }
        if let Some(t) = intersect_sphere(ray, &p.head_centre(), p.head_radius) {
            if t < limit {
                limit = t;
                let n = (ray.at(t) - p.head_centre()) / p.head_radius;
                best = Some(Hit { t, normal: n, surface: Surface::Head(k) });
            }
        }
        let (a, b) = p.body_axis();
        if let Some((t, n)) = intersect_capsule(ray, &a, &b, p.body_radius) {
            if t < limit {
                limit = t;
                best = Some(Hit { t, normal: n, surface: Surface::Body(k) });
            }
        }
    }
    best.map(|mut h| {
        if h.normal.dot(&ray.direction) > 0.0 {
            h.normal = -h.normal;
        }
        h
    })
}

/// Whether a head centre is hidden from `eye` by anything other than its own person.
pub fn head_occluded(world: &World, eye: &Point3<f64>, person: usize) -> bool {
    let Some(p) = world.people.get(person) else { return false };
    let to_head = p.head_centre() - eye;
    let dist = to_head.norm();
    if dist <= p.head_radius {
        return false;
    }
    let ray = Ray { origin: *eye, direction: to_head / dist };
    trace(world, &ray, dist - p.head_radius, Some(person)).is_some()
}

/// Albedo of a surface point.
fn albedo(world: &World, hit: &Hit, p: &Point3<f64>) -> [f32; 3] {
    match hit.surface {
        Surface::Ground => world.ground.albedo(p.x, p.y),
        Surface::Occluder(k) => {
            let base = world.occluders[k].albedo;
            // Faint stripes so that large faces carry some texture.
            let s = 0.88 + 0.12 * ((p.x + p.y) * 3.0 + p.z * 5.0).sin().abs() as f32;
            base.map(|c| c * s)
        }
        Surface::Body(k) => {
            let person = &world.people[k];
            if p.z < person.hip_height() {
                person.trousers
            } else {
                person.shirt
            }
        }
        Surface::Head(k) => {
            let person = &world.people[k];
            if p.z > person.head_centre().z + 0.25 * person.head_radius {
                person.hair
            } else {
                person.skin
            }
        }
    }
}

/// Sky colour for a ray that hits nothing.
fn sky(direction: &Vector3<f64>) -> [f32; 3] {
    let h = direction.z.clamp(0.0, 1.0) as f32;
    let horizon = [0.78, 0.82, 0.88];
    let zenith = [0.36, 0.52, 0.80];
    [0, 1, 2].map(|i| horizon[i] + (zenith[i] - horizon[i]) * h)
}

/// Shades the nearest hit of a ray: `albedo * (ambient + (1 - ambient) * max(0, n . sun) * lit)`.
pub fn shade(world: &World, ray: &Ray, hit: &Hit) -> [f32; 3] {
    let p = ray.at(hit.t);
    let a = albedo(world, hit, &p);
    let mut diffuse = hit.normal.dot(&world.sun).max(0.0) as f32;
    if diffuse > 0.0 && world.shadows {
        let origin = p + hit.normal * 1e-4;
        let shadow_ray = Ray { origin, direction: world.sun };
        if trace_blockers(world, &shadow_ray) {
            diffuse = 0.0;
        }
    }
    let light = world.ambient + (1.0 - world.ambient) * diffuse;
    a.map(|c| (c * light).clamp(0.0, 1.0))
}

/// Whether anything but the ground blocks a ray (shadow test).
fn trace_blockers(world: &World, ray: &Ray) -> bool {
    matches!(trace(world, ray, f64::INFINITY, None), Some(h) if h.surface != Surface::Ground)
}

/// What the renderer produces for one view.
#[derive(Debug, Clone)]
pub struct RenderedView {
    /// RGB image `[H, W, 3]`.
    pub image: RgbImage,
    /// Metric depth along each pixel's ray (distance from the optical centre, metres) `[H, W]`;
    /// 0 where the ray hits nothing.
    pub depth: Map2,
    /// Instance ids `[H, W]` (see [`crate::array::InstanceMask`]).
    pub mask: InstanceMask,
}

/// Mask id of a surface.
fn mask_id(world: &World, s: Surface) -> u16 {
    match s {
        Surface::Ground => MASK_GROUND,
        Surface::Occluder(k) => MASK_OCCLUDER_BASE.saturating_add(k as u16),
        Surface::Body(k) | Surface::Head(k) => {
            let id = world.people[k].id;
            MASK_PERSON_BASE.saturating_add(id.min((u16::MAX - MASK_PERSON_BASE) as u32) as u16)
        }
    }
}

/// One rendered image row: colours, depths and mask ids.
type Row = (Vec<[f32; 3]>, Vec<f32>, Vec<u16>);

/// Renders one view: one ray per pixel centre, rows in parallel. `noise_sigma` is the standard
/// deviation of additive Gaussian sensor noise on `[0, 1]` intensities, drawn from a stream
/// seeded by `noise_seed` (deterministic regardless of the thread count).
pub fn render_view(world: &World, camera: &Camera, noise_sigma: f64, noise_seed: u64) -> RenderedView {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let rows: Vec<Row> = (0..h)
        .into_par_iter()
        .map(|y| {
            let mut rgb = Vec::with_capacity(w);
            let mut depth = Vec::with_capacity(w);
            let mut mask = Vec::with_capacity(w);
            for x in 0..w {
                let ray = camera.pixel_to_ray(Point2::new(x as f64, y as f64));
                match trace(world, &ray, f64::INFINITY, None) {
                    Some(hit) => {
                        rgb.push(shade(world, &ray, &hit));
                        depth.push(hit.t as f32);
                        mask.push(mask_id(world, hit.surface));
                    }
                    None => {
                        rgb.push(sky(&ray.direction));
                        depth.push(0.0);
                        mask.push(MASK_SKY);
                    }
                }
            }
            (rgb, depth, mask)
        })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
    let normal = Normal::new(0.0, noise_sigma.max(0.0)).ok();
    let mut image = RgbImage::black(camera.width, camera.height);
    let mut depth = Vec::with_capacity(w * h);
    let mut mask = Vec::with_capacity(w * h);
    for (y, (rgb_row, depth_row, mask_row)) in rows.into_iter().enumerate() {
        for (x, c) in rgb_row.into_iter().enumerate() {
            let i = (y * w + x) * 3;
            for (ch, &value) in c.iter().enumerate() {
                let n = match (&normal, noise_sigma > 0.0) {
                    (Some(d), true) => d.sample(&mut rng) as f32,
                    _ => 0.0,
                };
                image.data[i + ch] = ((value + n).clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        depth.extend(depth_row);
        mask.extend(mask_row);
    }
    RenderedView {
        image,
        depth: Map2 { height: h, width: w, data: depth },
        mask: InstanceMask { width: camera.width, height: camera.height, data: mask },
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::synth::world::{GroundTexture, Occluder};
    use nalgebra::Matrix3;
    use sslcounter_geometry::{Distortion, Intrinsics, Pose};

    fn empty_world() -> World {
        World {
            ground: GroundTexture {
                seed: 1,
                tile_m: 1.0,
                paving: [0.5; 3],
                patch: [0.3, 0.5, 0.2],
                patch_fraction: 0.2,
            },
            occluders: vec![],
            people: vec![],
            sun: Vector3::new(0.3, 0.2, 1.0).normalize(),
            ambient: 0.4,
            shadows: true,
        }
    }

    fn person(id: u32, x: f64, y: f64) -> Person {
        Person {
            id,
            position: Point2::new(x, y),
            height: 1.8,
            body_radius: 0.22,
            head_radius: 0.11,
            shirt: [0.8, 0.1, 0.1],
            trousers: [0.1, 0.1, 0.5],
            skin: [0.8, 0.6, 0.5],
            hair: [0.1, 0.05, 0.0],
        }
    }

    /// A camera at height `z` looking straight down (camera z = world -z).
    fn nadir_camera(z: f64, w: u32, h: u32) -> Camera {
        // Rows: x_cam = world x, y_cam = world -y, z_cam = world -z.
        let r = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
        let t = -(r * Vector3::new(0.0, 0.0, z));
        let pose = Pose::new(r, t).unwrap();
        let k = Intrinsics::new(50.0, 50.0, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0).unwrap();
        Camera::new(k, Distortion::None, pose, w, h).unwrap()
    }

    #[test]
    fn ray_straight_down_hits_the_ground_at_camera_height() {
        let cam = nadir_camera(7.5, 9, 9);
        let r = render_view(&empty_world(), &cam, 0.0, 0);
        // The centre pixel's ray points straight down.
        assert!((r.depth.get(4, 4) - 7.5).abs() < 1e-5, "{}", r.depth.get(4, 4));
        // Off-centre pixels: depth = height / cos(angle).
        let ray = cam.pixel_to_ray(Point2::new(0.0, 0.0));
        let expected = 7.5 / (-ray.direction.z);
        assert!((r.depth.get(0, 0) as f64 - expected).abs() < 1e-4);
        assert!(r.mask.data.iter().all(|&m| m == MASK_GROUND));
    }

    #[test]
    fn ray_through_a_head_has_the_analytic_sphere_depth() {
        let mut world = empty_world();
        world.people.push(person(7, 0.0, 0.0));
        let cam = nadir_camera(10.0, 9, 9);
        let r = render_view(&world, &cam, 0.0, 0);
        // Straight down onto the head top: distance = 10 - head top height (1.8).
        assert!((r.depth.get(4, 4) - 8.2).abs() < 1e-5, "{}", r.depth.get(4, 4));
        assert_eq!(r.mask.person_at(4, 4), Some(7));
        // An oblique ray against the analytic sphere intersection.
        let ray = Ray {
            origin: Point3::new(-3.0, 0.05, 5.0),
            direction: (Point3::new(0.0, 0.05, 1.69) - Point3::new(-3.0, 0.05, 5.0)).normalize(),
        };
        let hit = trace(&world, &ray, f64::INFINITY, None).unwrap();
        let c = world.people[0].head_centre();
        let t = intersect_sphere(&ray, &c, 0.11).unwrap();
        assert_eq!(hit.surface, Surface::Head(0));
        assert!((hit.t - t).abs() < 1e-12);
        assert!(((ray.at(hit.t) - c).norm() - 0.11).abs() < 1e-9);
    }

    #[test]
    fn box_and_pole_hits_are_on_their_surfaces() {
        let mut world = empty_world();
        world.occluders.push(Occluder {
            shape: OccluderShape::Box { min: Point3::new(-1.0, -1.0, 0.0), max: Point3::new(1.0, 1.0, 2.5) },
            albedo: [0.5; 3],
        });
        world.occluders.push(Occluder {
            shape: OccluderShape::Pole { base: Point2::new(5.0, 0.0), radius: 0.2, height: 4.0 },
            albedo: [0.3; 3],
        });
        let down = Ray { origin: Point3::new(0.3, 0.2, 9.0), direction: -Vector3::z() };
        let hit = trace(&world, &down, f64::INFINITY, None).unwrap();
        assert_eq!(hit.surface, Surface::Occluder(0));
        assert!((hit.t - 6.5).abs() < 1e-12);
        assert_eq!(hit.normal, Vector3::z());
        let side = Ray { origin: Point3::new(0.0, 0.0, 3.0), direction: Vector3::x() };
        let hit = trace(&world, &side, f64::INFINITY, None).unwrap();
        assert_eq!(hit.surface, Surface::Occluder(1));
        assert!((hit.t - 4.8).abs() < 1e-12);
    }

    #[test]
    fn occlusion_test_sees_a_pole_in_front_of_a_head() {
        let mut world = empty_world();
        world.people.push(person(0, 0.0, 0.0));
        world.occluders.push(Occluder {
            shape: OccluderShape::Pole { base: Point2::new(-2.0, 0.0), radius: 0.3, height: 5.0 },
            albedo: [0.3; 3],
        });
        assert!(head_occluded(&world, &Point3::new(-6.0, 0.0, 1.69), 0));
        assert!(!head_occluded(&world, &Point3::new(6.0, 0.0, 1.69), 0));
    }

    #[test]
    fn rendering_is_deterministic_and_noisy_when_asked() {
        let mut world = empty_world();
        world.people.push(person(0, 0.5, 0.0));
        let cam = nadir_camera(6.0, 16, 12);
        let a = render_view(&world, &cam, 0.02, 5);
        let b = render_view(&world, &cam, 0.02, 5);
        let c = render_view(&world, &cam, 0.0, 5);
        assert_eq!(a.image, b.image);
        assert_ne!(a.image, c.image);
    }
}
