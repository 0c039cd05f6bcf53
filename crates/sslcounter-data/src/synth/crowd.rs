//! Crowd motion: groups walking between waypoints and lingering at hotspots (forming congested
//! clusters), each member following its group with a smooth velocity, social-force avoidance of
//! other walkers and of obstacles, and a hard non-overlap projection. Consecutive frames are
//! consecutive states of one simulation, so they are correlated as in video.
//!
//! The population is open: groups walk in from the area's edge while the crowd is below its
//! target size ([`Crowd::set_target`]) and head for the nearest edge and leave while it is above
//! (and, at any size, after a random stay of mean [`CrowdParams::mean_stay_s`]), so the number of
//! people in a clip follows a moving target and people enter and leave the scene within it.

use nalgebra::{Point2, Vector2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::synth::world::{Footprint, Person};

/// Parameters of a crowd.
#[derive(Debug, Clone, PartialEq)]
pub struct CrowdParams {
    /// Number of walkers.
    pub count: usize,
    /// Rectangle `(min, max)` walkers stay in (usually the scene box grown by a margin, so that
    /// people enter and leave the box).
    pub area: (Point2<f64>, Point2<f64>),
    /// Points where groups tend to stop and cluster.
    pub hotspots: Vec<Point2<f64>>,
    /// Probability that a group's next waypoint is a hotspot.
    pub hotspot_probability: f64,
    /// Largest group size.
    pub max_group: usize,
    /// Mean time a group stays before it leaves through the nearest edge of the area, seconds
    /// (`f64::INFINITY`: groups leave only while the crowd is above its target).
    pub mean_stay_s: f64,
}

#[derive(Debug, Clone)]
struct Group {
    centre: Point2<f64>,
    goal: Point2<f64>,
    speed: f64,
    linger_s: f64,
    at_hotspot: bool,
    /// Walking to the area's edge, to leave.
    leaving: bool,
}

#[derive(Debug, Clone)]
struct Walker {
    person: Person,
    velocity: Vector2<f64>,
    group: usize,
    offset: Vector2<f64>,
    wander: Vector2<f64>,
}

/// A running crowd simulation.
#[derive(Debug, Clone)]
pub struct Crowd {
    params: CrowdParams,
    obstacles: Vec<Footprint>,
    groups: Vec<Group>,
    walkers: Vec<Walker>,
    rng: ChaCha8Rng,
    /// The number of people the crowd steers towards (arrivals and departures).
    target: usize,
    /// The id the next arriving person gets.
    next_id: u32,
}

/// Clearance kept between two bodies, metres.
const CLEARANCE_M: f64 = 0.03;
/// Simulation sub-step, seconds.
const SUBSTEP_S: f64 = 0.1;
/// Pairs of bodies farther apart than this along x cannot overlap (twice the largest body
/// radius plus the clearance is about 0.64 m), metres.
const OVERLAP_SWEEP_M: f64 = 1.0;

/// The social force on walker `i` (at rank `r` of `by_x`, the walkers sorted by x): repulsion
/// from the neighbours within 1.5 m (a sweep along `by_x`) and from the obstacles.
fn social_force(
    i: usize,
    positions: &[Point2<f64>],
    radii: &[f64],
    by_x: &[usize],
    r: usize,
    obstacles: &[Footprint],
) -> Vector2<f64> {
    let mut force = Vector2::zeros();
    let near = by_x[..r].iter().rev().take_while(|&&j| positions[i].x - positions[j].x < 1.5);
    for &j in near.chain(by_x[r + 1..].iter().take_while(|&&j| positions[j].x - positions[i].x < 1.5)) {
        let d = positions[i] - positions[j];
        let dn = d.norm();
        if dn < 1.5 && dn > 1e-9 {
            let gap = dn - radii[i] - radii[j];
            force += d / dn * 1.2 * (-gap / 0.25).exp();
        }
    }
    for o in obstacles {
        let (gap, dir) = o.distance(positions[i]);
        let gap = gap - radii[i];
        if gap < 1.5 {
            force += dir * 2.0 * (-gap.max(0.0) / 0.3).exp();
        }
    }
    force
}

/// Walker indices sorted by x (ties by index), for neighbour sweeps.
fn sorted_by_x(positions: &[Point2<f64>]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..positions.len()).collect();
    order.sort_by(|&a, &b| positions[a].x.total_cmp(&positions[b].x).then(a.cmp(&b)));
    order
}

/// Arrivals (or departures) per second per missing (or extra) person, while the crowd is below
/// (or above) its target: the crowd closes a gap of `n` people at about `n * 0.15` groups/s.
const STEER_RATE: f64 = 0.15;

/// A clothing or hair colour: a random hue at moderate saturation, or a neutral.
fn random_colour(rng: &mut ChaCha8Rng) -> [f32; 3] {
    if rng.random_bool(0.3) {
        let v = rng.random_range(0.08..0.85f32);
        return [v, v, v * rng.random_range(0.95..1.05)];
    }
    let h = rng.random_range(0.0..6.0f32);
    let s = rng.random_range(0.35..0.9f32);
    let v = rng.random_range(0.3..0.95f32);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

impl Crowd {
    /// Starts a crowd: `params.count` people of random sizes and colours placed without
    /// overlaps (outside the obstacles), grouped, with ids `first_id..first_id + count` (later
    /// arrivals get the next ids). The target size starts at `params.count`.
    pub(crate) fn new(
        params: CrowdParams,
        obstacles: Vec<Footprint>,
        first_id: u32,
        rng: ChaCha8Rng,
    ) -> Self {
        let count = params.count;
        let mut crowd = Self {
            params,
            obstacles,
            groups: Vec::new(),
            walkers: Vec::new(),
            rng,
            target: count,
            next_id: first_id,
        };
        let mut placed = 0usize;
        while placed < count {
            let size = crowd.group_size(count - placed);
            let centre = Self::free_point(&crowd.params, &crowd.obstacles, &mut crowd.rng, 1.0);
            crowd.add_group(centre, size);
            placed += size;
        }
        for _ in 0..20 {
            crowd.resolve_overlaps();
        }
        crowd
    }

    /// A random group size, at most `limit` (and at least 1).
    fn group_size(&mut self, limit: usize) -> usize {
        let rng = &mut self.rng;
        let size = match rng.random_range(0.0..1.0f64) {
            u if u < 0.35 => 1,
            u if u < 0.7 => rng.random_range(2..=3),
            _ => rng.random_range(4..=self.params.max_group.max(4)),
        };
        size.min(limit).max(1)
    }

    /// Adds a group of `size` new people around `centre`, standing still for a random while.
    fn add_group(&mut self, centre: Point2<f64>, size: usize) {
        let rng = &mut self.rng;
        let g = self.groups.len();
        self.groups.push(Group {
            centre,
            goal: centre,
            speed: rng.random_range(0.8..1.5),
            linger_s: rng.random_range(0.0..10.0),
            at_hotspot: false,
            leaving: false,
        });
        let spread = 0.45 * (size as f64).sqrt();
        for _ in 0..size {
            let height = rng.random_range(1.5..1.9);
            let offset = Vector2::new(rng.random_range(-spread..spread), rng.random_range(-spread..spread));
            let person = Person {
                id: self.next_id,
                position: centre + offset,
                height,
                body_radius: rng.random_range(0.17..0.28) * (height / 1.75),
                head_radius: rng.random_range(0.095..0.12),
                shirt: random_colour(rng),
                trousers: random_colour(rng),
                skin: {
                    let t = rng.random_range(0.25..0.95f32);
                    [t, t * 0.78, t * 0.62]
                },
                hair: {
                    let t = rng.random_range(0.03..0.45f32);
                    [t, t * 0.8, t * 0.6]
                },
            };
            self.next_id += 1;
            self.walkers.push(Walker {
                person,
                velocity: Vector2::zeros(),
                group: g,
                offset,
                wander: Vector2::zeros(),
            });
        }
    }

    /// Sets the number of people the crowd steers towards: groups arrive from the area's edge
    /// while it holds fewer (never beyond the target) and leave while it holds more.
    pub fn set_target(&mut self, count: usize) {
        self.target = count;
    }

    /// The number of people now in the area (leaving ones included until they are gone).
    pub fn len(&self) -> usize {
        self.walkers.len()
    }

    /// Whether the area is empty.
    pub fn is_empty(&self) -> bool {
        self.walkers.is_empty()
    }

    /// The point of the area's boundary nearest to `p`, moved along that edge by up to 2 m.
    fn exit_point(&mut self, p: Point2<f64>) -> Point2<f64> {
        let (lo, hi) = self.params.area;
        let j = self.rng.random_range(-2.0..2.0);
        let d = [p.x - lo.x, hi.x - p.x, p.y - lo.y, hi.y - p.y];
        let side = (0..4).min_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap_or(0);
        match side {
            0 => Point2::new(lo.x, (p.y + j).clamp(lo.y, hi.y)),
            1 => Point2::new(hi.x, (p.y + j).clamp(lo.y, hi.y)),
            2 => Point2::new((p.x + j).clamp(lo.x, hi.x), lo.y),
            _ => Point2::new((p.x + j).clamp(lo.x, hi.x), hi.y),
        }
    }

    /// A uniformly random point of the area's boundary.
    fn edge_point(&mut self) -> Point2<f64> {
        let (lo, hi) = self.params.area;
        let (w, h) = (hi.x - lo.x, hi.y - lo.y);
        let u = self.rng.random_range(0.0..2.0 * (w + h));
        if u < w {
            Point2::new(lo.x + u, lo.y)
        } else if u < 2.0 * w {
            Point2::new(lo.x + u - w, hi.y)
        } else if u < 2.0 * w + h {
            Point2::new(lo.x, lo.y + u - 2.0 * w)
        } else {
            Point2::new(hi.x, lo.y + u - 2.0 * w - h)
        }
    }

    /// Sends group `g` to the nearest edge, to leave.
    fn send_off(&mut self, g: usize) {
        let exit = self.exit_point(self.groups[g].centre);
        let group = &mut self.groups[g];
        group.leaving = true;
        group.at_hotspot = false;
        group.linger_s = 0.0;
        group.goal = exit;
    }

    /// Arrivals and departures for one sub-step of `dt` seconds.
    fn steer_population(&mut self, dt: f64) {
        let mut sizes = vec![0usize; self.groups.len()];
        for w in &self.walkers {
            sizes[w.group] += 1;
        }
        let staying: Vec<usize> =
            (0..self.groups.len()).filter(|&g| sizes[g] > 0 && !self.groups[g].leaving).collect();
        // Random departures at any size: a group's stay is exponential with the mean stay.
        if self.params.mean_stay_s.is_finite() && self.params.mean_stay_s > 0.0 {
            let p = (dt / self.params.mean_stay_s).min(1.0);
            for &g in &staying {
                if self.rng.random_bool(p) {
                    self.send_off(g);
                }
            }
        }
        let staying: Vec<usize> = staying.into_iter().filter(|&g| !self.groups[g].leaving).collect();
        let present: usize = staying.iter().map(|&g| sizes[g]).sum();
        if present > self.target {
            let excess = present - self.target;
            if self.rng.random_bool((STEER_RATE * excess as f64 * dt).min(1.0)) {
                // The group that fits the excess best leaves (the smallest when none fits).
                let pick = staying
                    .iter()
                    .copied()
                    .filter(|&g| sizes[g] <= excess)
                    .max_by_key(|&g| sizes[g])
                    .or_else(|| staying.iter().copied().min_by_key(|&g| sizes[g]));
                if let Some(g) = pick {
                    self.send_off(g);
                }
            }
        } else if self.walkers.len() < self.target {
            let deficit = self.target - self.walkers.len();
            if self.rng.random_bool((STEER_RATE * (self.target - present) as f64 * dt).min(1.0)) {
                let size = self.group_size(deficit);
                let centre = self.edge_point();
                self.add_group(centre, size);
                let g = self.groups.len() - 1;
                self.groups[g].linger_s = 0.0;
                self.next_goal(g);
            }
        }
    }

    /// A uniformly random point of the area at least `clearance` metres outside every obstacle
    /// (the last try is returned when none is found).
    fn free_point(
        params: &CrowdParams,
        obstacles: &[Footprint],
        rng: &mut ChaCha8Rng,
        clearance: f64,
    ) -> Point2<f64> {
        let (lo, hi) = params.area;
        let mut p = nalgebra::center(&lo, &hi);
        for _ in 0..64 {
            p = Point2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y));
            if obstacles.iter().all(|o| o.distance(p).0 > clearance) {
                break;
            }
        }
        p
    }

    /// The people at the current instant.
    pub fn people(&self) -> Vec<Person> {
        self.walkers.iter().map(|w| w.person).collect()
    }

    /// Advances the simulation by `dt` seconds (in sub-steps of at most 0.1 s).
    pub fn advance(&mut self, dt: f64) {
        let steps = (dt / SUBSTEP_S).ceil().max(1.0) as usize;
        let h = dt / steps as f64;
        for _ in 0..steps {
            self.step(h);
        }
    }

    fn next_goal(&mut self, g: usize) {
        let use_hotspot =
            !self.params.hotspots.is_empty() && self.rng.random_bool(self.params.hotspot_probability);
        let goal = if use_hotspot {
            let k = self.rng.random_range(0..self.params.hotspots.len());
            let j = Vector2::new(self.rng.random_range(-1.5..1.5), self.rng.random_range(-1.5..1.5));
            self.params.hotspots[k] + j
        } else {
            Self::free_point(&self.params, &self.obstacles, &mut self.rng, 1.0)
        };
        let group = &mut self.groups[g];
        group.goal = goal;
        group.at_hotspot = use_hotspot;
    }

    fn step(&mut self, dt: f64) {
        self.steer_population(dt);
        self.move_groups(dt);
        self.move_walkers(dt);
        self.resolve_overlaps();
    }

    /// Groups linger, or walk their centre towards the goal; a leaving group that reached the
    /// edge is gone, with its people.
    fn move_groups(&mut self, dt: f64) {
        let mut gone = vec![false; self.groups.len()];
        for (g, is_gone) in gone.iter_mut().enumerate() {
            let group = &mut self.groups[g];
            if group.linger_s > 0.0 {
                group.linger_s -= dt;
                continue;
            }
            let to_goal = group.goal - group.centre;
            let d = to_goal.norm();
            if d < 0.5 && group.leaving {
                *is_gone = true;
                continue;
            }
            if d < 0.5 {
                let linger = if group.at_hotspot {
                    self.rng.random_range(5.0..40.0)
                } else {
                    self.rng.random_range(0.0..4.0)
                };
                self.groups[g].linger_s = linger;
                self.next_goal(g);
                continue;
            }
            group.centre += to_goal / d * (group.speed * dt).min(d);
        }
        if gone.iter().any(|&g| g) {
            self.walkers.retain(|w| !gone[w.group]);
        }
    }

    /// Each walker steers to its place in its group, with a smooth wander and the social forces.
    fn move_walkers(&mut self, dt: f64) {
        let wander_noise = Normal::new(0.0, 0.35).ok();
        let n = self.walkers.len();
        let positions: Vec<Point2<f64>> = self.walkers.iter().map(|w| w.person.position).collect();
        let radii: Vec<f64> = self.walkers.iter().map(|w| w.person.body_radius).collect();
        let by_x = sorted_by_x(&positions);
        let mut rank = vec![0; n];
        for (r, &i) in by_x.iter().enumerate() {
            rank[i] = r;
        }
        for i in 0..n {
            let (group, offset) = (self.walkers[i].group, self.walkers[i].offset);
            let target = self.groups[group].centre + offset;
            let to_target = target - positions[i];
            let dist = to_target.norm();
            let speed = self.groups[group].speed * 1.3;
            let mut desired =
                if dist > 1e-9 { to_target / dist * speed.min(dist / 1.0) } else { Vector2::zeros() };
            // Smooth wandering (an Ornstein-Uhlenbeck velocity perturbation).
            if let Some(noise) = &wander_noise {
                let w = &mut self.walkers[i].wander;
                *w = *w * (1.0 - 0.5 * dt)
                    + Vector2::new(noise.sample(&mut self.rng), noise.sample(&mut self.rng))
                        * dt.sqrt()
                        * 0.5;
                desired += *w;
            }
            // Social forces from neighbours and obstacles.
            let force = social_force(i, &positions, &radii, &by_x, rank[i], &self.obstacles);
            let w = &mut self.walkers[i];
            w.velocity += ((desired - w.velocity) / 0.6 + force) * dt;
            let v = w.velocity.norm();
            if v > 2.0 {
                w.velocity *= 2.0 / v;
            }
            w.person.position += w.velocity * dt;
        }
    }

    /// Pushes overlapping bodies apart, walkers out of obstacles and back into the area.
    fn resolve_overlaps(&mut self) {
        for _ in 0..3 {
            // Pairs closer than OVERLAP_SWEEP_M along x, in x order (positions move a little
            // during a pass; a pair it misses is caught by the next).
            let positions: Vec<Point2<f64>> = self.walkers.iter().map(|w| w.person.position).collect();
            let by_x = sorted_by_x(&positions);
            for (a, &i) in by_x.iter().enumerate() {
                for &j in
                    by_x[a + 1..].iter().take_while(|&&j| positions[j].x - positions[i].x < OVERLAP_SWEEP_M)
                {
                    let (pi, pj) = (self.walkers[i].person.position, self.walkers[j].person.position);
                    let min_d =
                        self.walkers[i].person.body_radius + self.walkers[j].person.body_radius + CLEARANCE_M;
                    let d = pi - pj;
                    let dn = d.norm();
                    if dn < min_d {
                        let dir = if dn > 1e-9 { d / dn } else { Vector2::new(1.0, 0.0) };
                        let push = dir * (min_d - dn) * 0.5;
                        self.walkers[i].person.position += push;
                        self.walkers[j].person.position -= push;
                    }
                }
            }
            let (lo, hi) = self.params.area;
            for w in &mut self.walkers {
                let r = w.person.body_radius + CLEARANCE_M;
                for o in &self.obstacles {
                    let (gap, dir) = o.distance(w.person.position);
                    if gap < r {
                        w.person.position += dir * (r - gap);
                    }
                }
                let p = &mut w.person.position;
                p.x = p.x.clamp(lo.x, hi.x);
                p.y = p.y.clamp(lo.y, hi.y);
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn crowd(seed: u64) -> Crowd {
        let params = CrowdParams {
            count: 30,
            area: (Point2::new(-8.0, -6.0), Point2::new(8.0, 6.0)),
            hotspots: vec![Point2::new(2.0, 1.0)],
            hotspot_probability: 0.5,
            max_group: 6,
            mean_stay_s: f64::INFINITY,
        };
        let obstacles = vec![Footprint::Disc { centre: Point2::new(-3.0, 0.0), radius: 1.0 }];
        Crowd::new(params, obstacles, 0, ChaCha8Rng::seed_from_u64(seed))
    }

    #[test]
    fn walkers_move_smoothly_and_do_not_overlap() {
        let mut c = crowd(4);
        c.advance(20.0);
        let before = c.people();
        c.advance(0.5);
        let after = c.people();
        let mut moved = 0.0;
        for (a, b) in before.iter().zip(&after) {
            let step = (b.position - a.position).norm();
            assert!(step < 1.5, "a walker jumped {step} m in 0.5 s");
            moved += step;
        }
        assert!(moved > 0.0, "the crowd must move");
        for (i, a) in after.iter().enumerate() {
            for b in &after[i + 1..] {
                let d = (a.position - b.position).norm();
                assert!(d > 0.8 * (a.body_radius + b.body_radius), "bodies overlap: {d}");
            }
            assert!((a.position - Point2::new(-3.0, 0.0)).norm() > 1.0, "walker inside the obstacle");
        }
    }

    #[test]
    fn same_seed_same_crowd() {
        let mut a = crowd(9);
        let mut b = crowd(9);
        a.advance(3.0);
        b.advance(3.0);
        assert_eq!(a.people(), b.people());
        assert_ne!(crowd(10).people(), crowd(9).people());
    }
}
