//! The synthetic multi-view crowd generator.
//!
//! A scene is a textured ground plane with static occluders (boxes, poles, trees) and people
//! (a capsule body 1.5-1.9 m tall with varied widths and clothing colours, and a head sphere;
//! the annotation is the head centre). People walk in groups between waypoints and linger at
//! hotspots, forming congested clusters ([`crowd`]); consecutive frames are consecutive
//! simulation states.
//!
//! Every split is made of several clips (separately simulated sequences). Each clip's crowd size
//! is drawn over the preset's range ([`SynthConfig::people`], stratified over a split's clips so
//! that even a split of a few clips spans it), drifts within the clip, and is reached by groups
//! arriving from and leaving through the edge of the walking area, so scene counts vary over a
//! split as they do over the real benchmarks ([`Generator::count_stats`] measures them without
//! rendering; the written manifest records them). Calibrated cameras stand around and above the area looking down, with
//! optional lens distortion. The ray caster ([`raycast`]) renders RGB, metric depth along the
//! ray and an instance mask per view; the labels are exact ([`crate::sample::Labels`]), and a
//! Depth Anything-like prior ([`prior`]) is derived from the true depth.
//!
//! Three presets mirror the statistics of the real benchmarks at reduced resolution (see
//! [`Preset`]), each at three [`Size`]s. Everything is deterministic in the seed: frames are
//! rendered in parallel, but every random stream is derived from `(seed, purpose, index)`.
//!
//! ## Which count each metric uses
//! - **View count** (camera-view metrics, C1/C2/C3 columns): the number of heads whose centre
//!   projects inside that view's image (occluded or not, inside the scene box or not); the image
//!   density map sums to it.
//! - **Scene count** (scene-level MAE/NAE): the number of heads inside the scene box; for the
//!   `cvcs` preset, only those that are also inside at least one of the frame's sampled views
//!   (the CVCS convention). The ground-plane map and the 3D volume sum to it.

pub mod crowd;
pub mod prior;
pub mod raycast;
pub mod world;

use nalgebra::{Point2, Point3, Vector3};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Camera, Distortion, Intrinsics, Pose, Rejection};

use crate::counts::CountStats;
use crate::density::{ground_density, image_density, volume_density, DensitySpec};
use crate::error::DataError;
use crate::sample::{Dataset, Frame, HeadObservation, LabeledFrame, Labels, Split, Splits, View, ViewLabels};
use crowd::{Crowd, CrowdParams};
use prior::{depth_prior, PriorParams};
use raycast::{head_occluded, render_view};
use world::{sub_seed, GroundTexture, Occluder, OccluderShape, World};

/// Which real benchmark a synthetic dataset imitates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// PETS2009-like: one 20 x 16 m scene, 3 cameras around it at 5.5-9 m, 20-40 people,
    /// a temporal split into separate clips (train / val / test).
    Pets,
    /// CityStreet-like: one 40 x 30 m street scene with many poles and trees (heavy occlusion),
    /// 3 high cameras (14-22 m) on one side with radial distortion, 70-150 people, a temporal
    /// split of one long sequence.
    CityStreet,
    /// CVCS-like: many 90 x 80 m scenes, many candidate cameras per scene, 5 views sampled per
    /// item, 90-180 people, train / val / test scenes disjoint (cross-scene).
    Cvcs,
}

impl Preset {
    /// All presets.
    pub const ALL: [Preset; 3] = [Preset::Pets, Preset::CityStreet, Preset::Cvcs];

    /// The preset's name as the CLI spells it.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Pets => "pets",
            Preset::CityStreet => "citystreet",
            Preset::Cvcs => "cvcs",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "pets" | "pets2009" => Ok(Preset::Pets),
            "citystreet" | "city_street" | "city-street" => Ok(Preset::CityStreet),
            "cvcs" => Ok(Preset::Cvcs),
            other => {
                Err(DataError::config("preset", format!("unknown preset '{other}' (pets, citystreet, cvcs)")))
            }
        }
    }
}

/// How large a synthetic dataset is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Size {
    /// A few frames of 64 x 48 pixels: for tests, generated in about a second.
    Tiny,
    /// Tens to hundreds of frames of about 128 x 96 pixels: CPU reproduction runs.
    Small,
    /// Frame counts like the real benchmarks at about a quarter of their resolution.
    Full,
}

impl Size {
    /// All sizes.
    pub const ALL: [Size; 3] = [Size::Tiny, Size::Small, Size::Full];

    /// The size's name as the CLI spells it.
    pub fn name(self) -> &'static str {
        match self {
            Size::Tiny => "tiny",
            Size::Small => "small",
            Size::Full => "full",
        }
    }
}

impl std::str::FromStr for Size {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "tiny" => Ok(Size::Tiny),
            "small" => Ok(Size::Small),
            "full" => Ok(Size::Full),
            other => Err(DataError::config("size", format!("unknown size '{other}' (tiny, small, full)"))),
        }
    }
}

/// Where cameras stand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RigLayout {
    /// Evenly spread around the scene, looking at its middle.
    Around,
    /// Within a 150 degree arc on one side, looking at the middle (heavily overlapping views).
    OneSide,
    /// Each camera looks at its own random point of the scene from a random direction.
    Scattered,
}

/// The camera rig of a scene.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RigSpec {
    /// Layout.
    pub layout: RigLayout,
    /// Cameras per scene (candidates, when `views_per_frame` is smaller).
    pub cameras: usize,
    /// Views per frame: all cameras, or a per-frame random subset of this size.
    pub views_per_frame: usize,
    /// Camera height range, metres.
    pub height_m: [f64; 2],
    /// Horizontal distance range from the look-at point, metres.
    pub distance_m: [f64; 2],
    /// Horizontal field of view range, degrees.
    pub hfov_deg: [f64; 2],
}

/// Static occluders per scene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct OccluderCounts {
    /// Boxes (kiosks, shelters, vehicles).
    pub boxes: usize,
    /// Poles (lamp posts, bollards).
    pub poles: usize,
    /// Trees (a trunk and a crown).
    pub trees: usize,
}

/// How frames are split into train / val / test.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SplitMode {
    /// One scene; each split gets its own clips (separately simulated crowds), `clips[i]` clips
    /// for split `i` (train, val, test), sharing that split's frame count.
    Clips {
        /// Clips per split.
        clips: [usize; 3],
    },
    /// One scene and one continuous sequence cut into consecutive train, val and test chunks.
    Temporal,
    /// Disjoint scenes per split: `scenes[i]` scenes for split `i`; the frame counts are per
    /// scene, cut into `clips_per_scene` clips (separately simulated crowds) per scene.
    CrossScene {
        /// Scenes per split.
        scenes: [usize; 3],
        /// Clips per scene.
        clips_per_scene: usize,
    },
}

/// Everything that defines a synthetic dataset. Start from [`SynthConfig::preset`] and adjust.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthConfig {
    /// The preset this configuration came from.
    pub preset: Preset,
    /// The size it came from.
    pub size: Size,
    /// The master seed.
    pub seed: u64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Scene box extent along x and y, metres (the box is centred on the origin, z from 0).
    pub scene_extent_m: [f64; 2],
    /// Scene box height, metres.
    pub scene_height_m: f64,
    /// People may walk this far outside the scene box (so they enter and leave it), metres.
    pub walk_margin_m: f64,
    /// The range each clip's crowd size is drawn over: people in the walking area (the scene box
    /// grown by `walk_margin_m`; about 0.8 of them are inside the box, where the hotspots are).
    /// The size is drawn at the clip's start and end (the end within `clip_drift` of the range
    /// from the start) and moves linearly in between.
    pub people: [usize; 2],
    /// How far a clip's crowd size may drift from its start to its end, as a fraction of the
    /// `people` range.
    pub clip_drift: f64,
    /// Mean time a group stays in the walking area before it leaves (others arrive to keep the
    /// crowd at its size), seconds.
    pub mean_stay_s: f64,
    /// Camera rig.
    pub rig: RigSpec,
    /// Whether cameras get lens distortion (division model for `pets`, radial-tangential
    /// otherwise).
    pub distortion: bool,
    /// Static occluders per scene.
    pub occluders: OccluderCounts,
    /// The split layout.
    pub split_mode: SplitMode,
    /// Frames per split (train, val, test); per scene for [`SplitMode::CrossScene`].
    pub frames: [usize; 3],
    /// Time between consecutive frames, seconds.
    pub frame_interval_s: f64,
    /// Standard deviation of sensor noise on `[0, 1]` intensities.
    pub noise_sigma: f64,
    /// Whether cast shadows are rendered.
    pub shadows: bool,
    /// Depth prior parameters; `None` writes no prior.
    pub prior: Option<PriorParams>,
    /// Ground-truth density maps.
    pub density: DensitySpec,
}

impl SynthConfig {
    /// The configuration of a preset at a size.
    pub fn preset(preset: Preset, size: Size, seed: u64) -> Self {
        let si = match size {
            Size::Tiny => 0,
            Size::Small => 1,
            Size::Full => 2,
        };
        let (width, height) = match (preset, size) {
            (_, Size::Tiny) => (64, 48),
            (Preset::Pets, Size::Small) => (128, 96),
            (_, Size::Small) => (160, 96),
            (Preset::Pets, Size::Full) => (384, 288),
            (Preset::CityStreet, Size::Full) => (672, 384),
            (Preset::Cvcs, Size::Full) => (480, 272),
        };
        let z_cells = [4, 8, 16][si];
        let image_sigma = [1.0, 1.5, 2.0][si];
        let ground_sigma = [1.0, 2.0, 3.0][si];
        let volume_sigma = [1.0, 1.0, 2.0][si];
        let (extent, scene_h, voxel, ground_cell) = match preset {
            Preset::Pets => ([20.0, 16.0], 2.2, [1.0, 0.5, 0.25][si], [1.0, 0.5, 0.25][si]),
            Preset::CityStreet => ([40.0, 30.0], 2.4, [2.0, 0.8, 0.4][si], [2.0, 0.8, 0.4][si]),
            Preset::Cvcs => ([90.0, 80.0], 2.4, [3.0, 1.2, 0.8][si], [3.0, 1.2, 0.8][si]),
        };
        let cells = |len: f64| ((len / voxel) - 1e-9).ceil().max(1.0) as usize;
        let density = DensitySpec {
            image_stride: 4,
            image_sigma_cells: image_sigma,
            ground_cell_m: ground_cell,
            ground_sigma_cells: ground_sigma,
            volume_cells: [cells(extent[0]), cells(extent[1]), z_cells],
            volume_sigma_cells: volume_sigma,
        };
        let base = SynthConfig {
            preset,
            size,
            seed,
            width,
            height,
            scene_extent_m: extent,
            scene_height_m: scene_h,
            walk_margin_m: 2.0,
            // PETS2009: about 20-40 people per frame; the walking area's range is set so that the
            // box holds about 16-44 (a little wider than the real range, so that a split's counts
            // spread with a coefficient of variation of about 0.3, measured by the tests).
            people: [20, 54],
            clip_drift: 0.25,
            mean_stay_s: 60.0,
            rig: RigSpec {
                layout: RigLayout::Around,
                cameras: 3,
                views_per_frame: 3,
                height_m: [5.5, 9.0],
                distance_m: [11.0, 16.0],
                hfov_deg: [55.0, 70.0],
            },
            distortion: true,
            occluders: OccluderCounts { boxes: 2, poles: 3, trees: 1 },
            // `small` trains on 100 clips of 4 frames: with 8 clips of 10 a supervised model
            // learns its crowds rather than a count, and at the same 400 frames 100 clips count
            // better than 40 (docs/experiments.md sections 3, 6 and 16).
            split_mode: SplitMode::Clips { clips: [[2, 1, 1], [100, 20, 6], [20, 4, 16]][si] },
            frames: [[2, 1, 1], [400, 200, 60], [1000, 105, 794]][si],
            frame_interval_s: 0.5,
            noise_sigma: 0.01,
            shadows: true,
            prior: Some(PriorParams::default()),
            density,
        };
        match preset {
            Preset::Pets => base,
            Preset::CityStreet => SynthConfig {
                walk_margin_m: 3.0,
                // CityStreet's refined labels: 40-136 people per frame, mean about 86; the box
                // holds about 0.9 of the walking area's people.
                people: [45, 152],
                rig: RigSpec {
                    layout: RigLayout::OneSide,
                    cameras: 3,
                    views_per_frame: 3,
                    height_m: [14.0, 22.0],
                    distance_m: [20.0, 28.0],
                    hfov_deg: [60.0, 75.0],
                },
                occluders: OccluderCounts { boxes: 4, poles: 10, trees: 6 },
                // `small`: 75 training clips of 4 frames, for the reason given for `pets`.
                split_mode: SplitMode::Clips { clips: [[2, 1, 1], [75, 6, 6], [9, 3, 8]][si] },
                frames: [[2, 1, 1], [300, 60, 60], [270, 30, 200]][si],
                frame_interval_s: 1.0,
                ..base
            },
            Preset::Cvcs => SynthConfig {
                // CVCS: 90-180 people per scene; the scene count is of those that the frame's
                // sampled views see, a part of the people in the box.
                people: [CVCS_PEOPLE[0], CVCS_PEOPLE[1]],
                rig: RigSpec {
                    layout: RigLayout::Scattered,
                    cameras: [8, 16, 60][si],
                    views_per_frame: 5,
                    height_m: [6.0, 16.0],
                    distance_m: [8.0, 30.0],
                    hfov_deg: [55.0, 85.0],
                },
                distortion: false,
                occluders: OccluderCounts { boxes: 8, poles: 12, trees: 8 },
                // `small`: 8 training scenes of 4 clips (32 crowds), for the reason given for `pets`.
                split_mode: SplitMode::CrossScene {
                    scenes: [[1, 1, 1], [8, 2, 2], [20, 3, 8]][si],
                    clips_per_scene: [1, 4, 10][si],
                },
                frames: [[2, 2, 2], [20, 20, 20], [100, 100, 100]][si],
                frame_interval_s: 1.0,
                ..base
            },
        }
    }

    /// Checks that the configuration can be generated.
    pub fn validate(&self) -> Result<(), DataError> {
        self.density.validate()?;
        if self.width == 0 || self.height == 0 {
            return Err(DataError::config("width/height", "image size must be positive"));
        }
        if self.people[0] > self.people[1] {
            return Err(DataError::config("people", format!("range {:?} is empty", self.people)));
        }
        if self.rig.cameras == 0
            || self.rig.views_per_frame == 0
            || self.rig.views_per_frame > self.rig.cameras
        {
            return Err(DataError::config(
                "rig",
                format!(
                    "need 1 <= views_per_frame ({}) <= cameras ({})",
                    self.rig.views_per_frame, self.rig.cameras
                ),
            ));
        }
        for (name, r) in [
            ("rig.height_m", self.rig.height_m),
            ("rig.distance_m", self.rig.distance_m),
            ("rig.hfov_deg", self.rig.hfov_deg),
        ] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] > 0.0 && r[0] <= r[1]) {
                return Err(DataError::config(name, format!("bad range {r:?}")));
            }
        }
        if self.rig.hfov_deg[1] >= 170.0 {
            return Err(DataError::config("rig.hfov_deg", "field of view must stay below 170 degrees"));
        }
        let e = self.scene_extent_m;
        if !(e[0] > 0.0 && e[1] > 0.0 && self.scene_height_m > 1.9) {
            return Err(DataError::config(
                "scene_extent_m/scene_height_m",
                "box must be positive and taller than 1.9 m",
            ));
        }
        if !(self.frame_interval_s.is_finite() && self.frame_interval_s > 0.0) {
            return Err(DataError::config("frame_interval_s", "must be positive"));
        }
        if !(self.clip_drift.is_finite() && (0.0..=1.0).contains(&self.clip_drift)) {
            return Err(DataError::config(
                "clip_drift",
                format!("must be in [0, 1], got {}", self.clip_drift),
            ));
        }
        if !(self.mean_stay_s > 0.0) {
            return Err(DataError::config(
                "mean_stay_s",
                format!("must be positive, got {}", self.mean_stay_s),
            ));
        }
        if let SplitMode::CrossScene { clips_per_scene: 0, .. } = self.split_mode {
            return Err(DataError::config("split_mode.clips_per_scene", "must be at least 1"));
        }
        Ok(())
    }

    /// The scene box (centred on the origin in x and y, from the ground up).
    pub fn scene_box(&self) -> Result<Aabb, DataError> {
        let [ex, ey] = self.scene_extent_m;
        Aabb::new(
            Point3::new(-ex / 2.0, -ey / 2.0, 0.0),
            Point3::new(ex / 2.0, ey / 2.0, self.scene_height_m),
        )
        .map_err(|e| DataError::config("scene_extent_m", e.to_string()))
    }

    /// A name for datasets generated from this configuration.
    pub fn dataset_name(&self) -> String {
        format!("synthetic-{}-{}", self.preset.name(), self.size.name())
    }
}

/// The `cvcs` preset's crowd range (people in the walking area per clip). CVCS holds 90-180
/// people per scene; its scene count is of those the frame's sampled views see, about 0.8 of the
/// people in the box here, hence the larger range.
const CVCS_PEOPLE: [usize; 2] = [110, 220];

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

fn range(rng: &mut ChaCha8Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

fn build_scene(config: &SynthConfig, index: usize) -> Result<SynthScene, DataError> {
    let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(config.seed, 1_000 + index as u64));
    let scene_box = config.scene_box()?;
    let [ex, ey] = config.scene_extent_m;
    let (hx, hy) = (ex / 2.0, ey / 2.0);
    let grey = rng.random_range(0.35..0.6f32);
    let warm = rng.random_range(0.0..0.12f32);
    let ground = GroundTexture {
        seed: rng.random(),
        tile_m: rng.random_range(0.6..2.0),
        paving: [grey + warm, grey + warm * 0.6, grey],
        patch: if rng.random_bool(0.5) { [0.22, 0.42, 0.16] } else { [0.52, 0.45, 0.34] },
        patch_fraction: rng.random_range(0.1..0.35),
    };
    let mut occluders = Vec::new();
    let pos = |rng: &mut ChaCha8Rng, inset: f64| {
        Point2::new(rng.random_range(-hx + inset..hx - inset), rng.random_range(-hy + inset..hy - inset))
    };
    for _ in 0..config.occluders.boxes {
        let c = pos(&mut rng, 2.0);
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
        let c = pos(&mut rng, 0.5);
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
        let c = pos(&mut rng, 1.0);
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
    let hotspots = (0..rng.random_range(1..=3)).map(|_| pos(&mut rng, 2.0)).collect();
    let elevation = rng.random_range(35.0f64..70.0).to_radians();
    let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
    let sun = Vector3::new(elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin());
    let world = World { ground, occluders, people: vec![], sun, ambient: 0.38, shadows: config.shadows };

    let rig = &config.rig;
    let base_az = rng.random_range(0.0..std::f64::consts::TAU);
    let mut cameras = Vec::with_capacity(rig.cameras);
    for c in 0..rig.cameras {
        let target = match rig.layout {
            RigLayout::Scattered => {
                let p = pos(&mut rng, 0.1 * ex.min(ey));
                Point3::new(p.x, p.y, 0.0)
            }
            _ => Point3::new(rng.random_range(-0.1..0.1) * ex, rng.random_range(-0.1..0.1) * ey, 0.0),
        };
        let az = match rig.layout {
            RigLayout::Around => {
                base_az
                    + c as f64 * std::f64::consts::TAU / rig.cameras as f64
                    + rng.random_range(-0.25..0.25)
            }
            RigLayout::OneSide => {
                let f = if rig.cameras > 1 { c as f64 / (rig.cameras - 1) as f64 - 0.5 } else { 0.0 };
                base_az + f * 150f64.to_radians() + rng.random_range(-0.15..0.15)
            }
            RigLayout::Scattered => rng.random_range(0.0..std::f64::consts::TAU),
        };
        let dist = range(&mut rng, rig.distance_m);
        let h = range(&mut rng, rig.height_m);
        let eye = Point3::new(target.x + dist * az.cos(), target.y + dist * az.sin(), h);
        let pose = Pose::look_at(eye, target, Vector3::z())
            .map_err(|e| DataError::config(format!("scene {index} camera {c}"), e.to_string()))?;
        let hfov = range(&mut rng, rig.hfov_deg).to_radians();
        let f = (config.width as f64 / 2.0) / (hfov / 2.0).tan();
        let intrinsics =
            Intrinsics::new(f, f, (config.width as f64 - 1.0) / 2.0, (config.height as f64 - 1.0) / 2.0)
                .map_err(|e| DataError::config(format!("scene {index} camera {c}"), e.to_string()))?;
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
        let camera = Camera::new(intrinsics, distortion, pose, config.width, config.height)
            .map_err(|e| DataError::config(format!("scene {index} camera {c}"), e.to_string()))?;
        cameras.push((format!("cam{c:02}"), camera));
    }
    Ok(SynthScene { name: format!("scene{index:02}"), scene_box, world, cameras, hotspots })
}

/// One planned frame: where and when, and who is where.
#[derive(Debug, Clone)]
struct PlannedFrame {
    id: String,
    scene: usize,
    time_index: u32,
    split: Split,
    people: Vec<world::Person>,
}

/// A prepared generator: scenes built and crowds simulated; frames are rendered on demand.
#[derive(Debug, Clone)]
pub struct Generator {
    config: SynthConfig,
    scenes: Vec<SynthScene>,
    plan: Vec<PlannedFrame>,
}

/// Seconds of simulation before a clip's first frame, so that groups are under way.
const WARMUP_S: f64 = 20.0;

/// A clip: its scene index, split and number of frames.
type Clip = (usize, Split, usize);

/// The scenes' splits and the clips of a configuration, in generation order.
fn clip_layout(config: &SynthConfig) -> (Vec<Split>, Vec<Clip>) {
    const SPLITS: [Split; 3] = [Split::Train, Split::Val, Split::Test];
    // `frames` frames cut into `n` clips, the first ones a frame longer; empty clips dropped.
    let cut = |frames: usize, n: usize| {
        let n = n.max(1);
        (0..n).map(move |c| frames / n + usize::from(c < frames % n)).filter(|&f| f > 0)
    };
    match config.split_mode {
        SplitMode::Clips { clips } => {
            let out = SPLITS
                .into_iter()
                .enumerate()
                .flat_map(|(si, split)| cut(config.frames[si], clips[si]).map(move |f| (0, split, f)))
                .collect();
            (vec![Split::Train], out)
        }
        SplitMode::Temporal => (
            vec![Split::Train],
            SPLITS.into_iter().zip(config.frames).filter(|(_, n)| *n > 0).map(|(s, n)| (0, s, n)).collect(),
        ),
        SplitMode::CrossScene { scenes, clips_per_scene } => {
            let mut splits = Vec::new();
            let mut out = Vec::new();
            for (si, split) in SPLITS.into_iter().enumerate() {
                for _ in 0..scenes[si] {
                    out.extend(cut(config.frames[si], clips_per_scene).map(|f| (splits.len(), split, f)));
                    splits.push(split);
                }
            }
            (splits, out)
        }
    }
}

/// Each clip's crowd size at its start and end (people in the box). Within a split the start
/// sizes are stratified over the `people` range (clip `i` of `n`, in a seeded order, draws from
/// the `i`-th of `n` equal parts), so a split's clips span the range; the end lies within
/// `clip_drift` of the range from the start.
fn clip_targets(config: &SynthConfig, clips: &[Clip]) -> Vec<(f64, f64)> {
    let (lo, hi) = (config.people[0] as f64, config.people[1] as f64);
    let span = hi - lo;
    let mut targets = vec![(lo, lo); clips.len()];
    for (si, split) in [Split::Train, Split::Val, Split::Test].into_iter().enumerate() {
        let members: Vec<usize> = (0..clips.len()).filter(|&c| clips[c].1 == split).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(config.seed, 3_000 + si as u64));
        let mut strata: Vec<usize> = (0..members.len()).collect();
        strata.shuffle(&mut rng);
        for (&c, &stratum) in members.iter().zip(&strata) {
            let u = (stratum as f64 + rng.random_range(0.0..1.0)) / members.len() as f64;
            let start = lo + u * span;
            let drift = config.clip_drift * span * rng.random_range(-1.0..1.0);
            targets[c] = (start, (start + drift).clamp(lo, hi));
        }
    }
    targets
}

impl Generator {
    /// Builds the scenes and simulates every clip (cheap next to rendering).
    pub fn new(config: &SynthConfig) -> Result<Self, DataError> {
        config.validate()?;
        let (scene_splits, clips) = clip_layout(config);
        let scenes =
            (0..scene_splits.len()).map(|i| build_scene(config, i)).collect::<Result<Vec<_>, _>>()?;
        let targets = clip_targets(config, &clips);
        let continuous = matches!(config.split_mode, SplitMode::Temporal);
        let mut plan = Vec::new();
        let mut running: Option<(Crowd, u32)> = None;
        for (clip_index, (&(scene, split, frames), &(start, end))) in clips.iter().zip(&targets).enumerate() {
            let s = &scenes[scene];
            let b = &s.scene_box;
            let m = config.walk_margin_m;
            let walkers = |size: f64| size.round().max(1.0) as usize;
            let (mut crowd, mut time) = match running.take().filter(|_| continuous) {
                Some(state) => state,
                None => {
                    let rng = ChaCha8Rng::seed_from_u64(sub_seed(config.seed, 2_000 + clip_index as u64));
                    let params = CrowdParams {
                        count: walkers(start),
                        area: (Point2::new(b.min.x - m, b.min.y - m), Point2::new(b.max.x + m, b.max.y + m)),
                        hotspots: s.hotspots.clone(),
                        hotspot_probability: 0.45,
                        max_group: 8,
                        mean_stay_s: config.mean_stay_s,
                    };
                    let obstacles = s.world.occluders.iter().filter_map(Occluder::footprint).collect();
                    let mut crowd = Crowd::new(params, obstacles, 0, rng);
                    crowd.advance(WARMUP_S);
                    (crowd, 0)
                }
            };
            for f in 0..frames {
                let id = if continuous {
                    format!("{}-t{time:05}", s.name)
                } else {
                    format!("{}-c{clip_index:02}-t{time:05}", s.name)
                };
                plan.push(PlannedFrame { id, scene, time_index: time, split, people: crowd.people() });
                let progress = (f + 1) as f64 / frames.max(2).saturating_sub(1) as f64;
                crowd.set_target(walkers(start + (end - start) * progress.min(1.0)));
                crowd.advance(config.frame_interval_s);
                time += 1;
            }
            running = Some((crowd, time));
        }
        Ok(Self { config: config.clone(), scenes, plan })
    }

    /// The scene and camera indices of frame `index`'s views: all cameras, or the frame's seeded
    /// sample of `views_per_frame` of them.
    fn chosen_views(&self, index: usize, scene: &SynthScene) -> Vec<usize> {
        let cfg = &self.config;
        if cfg.rig.views_per_frame < scene.cameras.len() {
            let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(cfg.seed, 1_000_000 + index as u64));
            let all: Vec<usize> = (0..scene.cameras.len()).collect();
            let mut pick: Vec<usize> =
                all.choose_multiple(&mut rng, cfg.rig.views_per_frame).copied().collect();
            pick.sort_unstable();
            pick
        } else {
            (0..scene.cameras.len()).collect()
        }
    }

    /// Frame `index`'s scene count and per-view counts (by the rules of the module docs),
    /// computed from the simulation and the cameras, without rendering.
    pub fn counts(&self, index: usize) -> Option<(usize, Vec<usize>)> {
        let p = self.plan.get(index)?;
        let scene = &self.scenes[p.scene];
        let heads: Vec<Point3<f64>> = p.people.iter().map(|q| q.head_centre()).collect();
        let chosen = self.chosen_views(index, scene);
        let inside: Vec<Vec<bool>> = chosen
            .iter()
            .map(|&ci| heads.iter().map(|h| scene.cameras[ci].1.project(h).is_ok()).collect())
            .collect();
        let views = inside.iter().map(|v| v.iter().filter(|&&x| x).count()).collect();
        let scene_count = (0..heads.len())
            .filter(|&k| {
                scene.scene_box.contains(&heads[k])
                    && (self.config.preset != Preset::Cvcs || inside.iter().any(|v| v[k]))
            })
            .count();
        Some((scene_count, views))
    }

    /// The distribution of scene and per-view counts over each split, without rendering.
    pub fn count_stats(&self) -> CountStats {
        let pairs: Vec<(Split, (usize, Vec<usize>))> = (0..self.plan.len())
            .into_par_iter()
            .filter_map(|i| Some((self.plan[i].split, self.counts(i)?)))
            .collect();
        CountStats::from_frames(
            pairs.iter().map(|(split, (scene, views))| (*split, *scene, views.as_slice())),
        )
    }

    /// The configuration.
    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The scenes.
    pub fn scenes(&self) -> &[SynthScene] {
        &self.scenes
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.plan.len()
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.plan.is_empty()
    }

    /// The split of frame `index`.
    pub fn split_of(&self, index: usize) -> Option<Split> {
        self.plan.get(index).map(|p| p.split)
    }

    /// The splits of all frames, as dataset indices.
    pub fn splits(&self) -> Splits {
        let mut s = Splits::default();
        for (i, p) in self.plan.iter().enumerate() {
            match p.split {
                Split::Train => s.train.push(i),
                Split::Val => s.val.push(i),
                Split::Test => s.test.push(i),
            }
        }
        s
    }

    /// The world of frame `index` (static content plus that instant's people).
    pub fn world(&self, index: usize) -> Option<World> {
        let p = self.plan.get(index)?;
        let mut w = self.scenes[p.scene].world.clone();
        w.people = p.people.clone();
        Some(w)
    }

    /// Renders frame `index` with its labels.
    pub fn frame(&self, index: usize) -> Result<LabeledFrame, DataError> {
        let p = self
            .plan
            .get(index)
            .ok_or_else(|| DataError::config("frame index", format!("{index} >= {}", self.plan.len())))?;
        let scene = &self.scenes[p.scene];
        let mut world = scene.world.clone();
        world.people = p.people.clone();
        let cfg = &self.config;
        let frame_seed = sub_seed(cfg.seed, 1_000_000 + index as u64);
        let chosen = self.chosen_views(index, scene);
        let heads: Vec<Point3<f64>> = world.people.iter().map(|q| q.head_centre()).collect();
        let rendered: Vec<(View, ViewLabels)> = chosen
            .par_iter()
            .enumerate()
            .map(|(vi, &ci)| {
                let (camera_id, camera) = &scene.cameras[ci];
                let view_seed = sub_seed(frame_seed, 1 + vi as u64);
                let r = render_view(&world, camera, cfg.noise_sigma, view_seed);
                let eye = camera.pose.centre();
                let mut observations = Vec::new();
                for (k, head) in heads.iter().enumerate() {
                    match camera.project(head) {
                        Ok(pixel) => observations.push(HeadObservation {
                            world_index: Some(k),
                            pixel,
                            in_image: true,
                            occluded: Some(head_occluded(&world, &eye, k)),
                        }),
                        Err(Rejection::OutsideImage { pixel }) => observations.push(HeadObservation {
                            world_index: Some(k),
                            pixel,
                            in_image: false,
                            occluded: None,
                        }),
                        Err(_) => {}
                    }
                }
                let inside: Vec<Point2<f64>> =
                    observations.iter().filter(|o| o.in_image).map(|o| o.pixel).collect();
                let density = image_density(&inside, camera.width, camera.height, &cfg.density);
                let depth_prior =
                    cfg.prior.as_ref().map(|pp| depth_prior(&r.depth, &r.mask, pp, sub_seed(view_seed, 77)));
                (
                    View {
                        camera_id: camera_id.clone(),
                        camera: camera.clone(),
                        image: r.image,
                        depth_prior,
                    },
                    ViewLabels {
                        count: inside.len(),
                        heads: observations,
                        density,
                        depth: Some(r.depth),
                        instance_mask: Some(r.mask),
                    },
                )
            })
            .collect();
        let (views, view_labels): (Vec<View>, Vec<ViewLabels>) = rendered.into_iter().unzip();
        let seen_by_views = |k: usize| {
            view_labels.iter().any(|vl| vl.heads.iter().any(|o| o.world_index == Some(k) && o.in_image))
        };
        let counted: Vec<Point3<f64>> = heads
            .iter()
            .enumerate()
            .filter(|(k, h)| scene.scene_box.contains(h) && (cfg.preset != Preset::Cvcs || seen_by_views(*k)))
            .map(|(_, h)| *h)
            .collect();
        let labels = Labels {
            heads_world: heads,
            scene_count: counted.len(),
            views: view_labels,
            ground_density: ground_density(&counted, &scene.scene_box, &cfg.density),
            volume_density: volume_density(&counted, &scene.scene_box, &cfg.density),
        };
        let frame = Frame {
            id: p.id.clone(),
            scene: scene.name.clone(),
            time_index: p.time_index,
            scene_box: scene.scene_box,
            views,
        };
        LabeledFrame::new(frame, labels)
    }

    /// A human-readable provenance string. A configuration adjusted from its preset says so,
    /// with the frames and split mode it uses (the knobs `sslcounter synth` exposes) and whether
    /// any other field differs.
    pub fn source(&self) -> String {
        let c = &self.config;
        let mut text = format!(
            "sslcounter synthetic generator: preset {} size {} seed {}",
            c.preset.name(),
            c.size.name(),
            c.seed
        );
        let preset = SynthConfig::preset(c.preset, c.size, c.seed);
        if *c != preset {
            text.push_str(&format!(
                "; adjusted: frames (train, val, test) {:?}, split {:?}",
                c.frames, c.split_mode
            ));
            let rest = SynthConfig { frames: preset.frames, split_mode: preset.split_mode, ..c.clone() };
            if rest != preset {
                text.push_str(", and other fields");
            }
        }
        text
    }
}

/// Generates a whole synthetic dataset in memory (frames rendered in parallel).
pub fn generate(config: &SynthConfig) -> Result<Dataset, DataError> {
    let g = Generator::new(config)?;
    let samples = (0..g.len()).into_par_iter().map(|i| g.frame(i)).collect::<Result<Vec<_>, _>>()?;
    Ok(Dataset {
        name: config.dataset_name(),
        source: g.source(),
        density: config.density,
        depth_prior: crate::prior::DepthPriorKind::RelativeDisparity,
        samples,
        splits: g.splits(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn check_dataset(d: &Dataset, cfg: &SynthConfig) {
        d.validate().unwrap();
        let box_ = cfg.scene_box().unwrap();
        for s in &d.samples {
            let (f, l) = (s.frame(), s.labels());
            assert_eq!(f.views.len(), cfg.rig.views_per_frame);
            for (v, vl) in f.views.iter().zip(&l.views) {
                // The view count is exactly the number of heads projecting inside the image.
                let projected = l.heads_world.iter().filter(|h| v.camera.project(h).is_ok()).count();
                assert_eq!(vl.count, projected, "frame {} view {}", f.id, v.camera_id);
                assert!(
                    (vl.density.sum() - vl.count as f64).abs() < 1e-3,
                    "density sum {} vs {}",
                    vl.density.sum(),
                    vl.count
                );
                assert_eq!((v.image.width, v.image.height), (cfg.width, cfg.height));
                let prior = v.depth_prior.as_ref().unwrap();
                assert!(prior.data.iter().all(|x| x.is_finite()));
                let depth = vl.depth.as_ref().unwrap();
                assert!(depth.data.iter().all(|x| x.is_finite() && *x >= 0.0));
            }
            let in_box = l.heads_world.iter().filter(|h| box_.contains(h)).count();
            if cfg.preset == Preset::Cvcs {
                assert!(l.scene_count <= in_box);
            } else {
                assert_eq!(l.scene_count, in_box);
            }
            assert!((l.volume_density.sum() - l.scene_count as f64).abs() < 1e-3);
            assert!((l.ground_density.sum() - l.scene_count as f64).abs() < 1e-3);
        }
    }

    /// The count distributions of a preset at a size, by simulation only (no rendering).
    fn stats(preset: Preset, size: Size) -> CountStats {
        Generator::new(&SynthConfig::preset(preset, size, 0)).unwrap().count_stats()
    }

    #[test]
    fn counts_vary_over_every_split_and_span_the_real_ranges() {
        // (preset, the real benchmark's range of people per frame).
        for (preset, [lo, hi]) in
            [(Preset::Pets, [20, 40]), (Preset::CityStreet, [40, 136]), (Preset::Cvcs, [90, 180])]
        {
            for size in [Size::Small, Size::Full] {
                let st = stats(preset, size);
                println!("{preset:?} {size:?}\n{}", st.table());
                for split in [Split::Train, Split::Val, Split::Test] {
                    let c = st.get(split);
                    assert!(c.scene.cv >= 0.2, "{preset:?} {size:?} {split:?}: scene counts {}", c.scene);
                    assert!(c.view.cv >= 0.2, "{preset:?} {size:?} {split:?}: view counts {}", c.view);
                }
                // At full size the test split's mean lies inside the real range and its extremes
                // reach towards both ends.
                if size == Size::Full {
                    let c = st.test.scene;
                    let span = (hi - lo) as f64;
                    assert!(c.mean > lo as f64 && c.mean < hi as f64, "{preset:?}: {c}");
                    assert!((c.min as f64) < lo as f64 + 0.3 * span, "{preset:?}: {c}");
                    assert!((c.max as f64) > hi as f64 - 0.3 * span, "{preset:?}: {c}");
                }
            }
        }
    }

    #[test]
    fn people_arrive_and_leave_within_a_clip() {
        let g = Generator::new(&SynthConfig::preset(Preset::CityStreet, Size::Small, 0)).unwrap();
        // The first validation clip (10 frames; training clips have 4): the frames whose id
        // shares the clip prefix of the first validation frame.
        let first = (0..g.len()).find(|&i| g.plan[i].split == Split::Val).unwrap();
        let prefix = g.plan[first].id.rsplit_once("-t").unwrap().0.to_string() + "-t";
        let clip: Vec<usize> = (0..g.len()).filter(|&i| g.plan[i].id.starts_with(&prefix)).collect();
        assert!(clip.len() >= 5);
        let ids = |i: usize| g.plan[i].people.iter().map(|p| p.id).collect::<std::collections::BTreeSet<_>>();
        let (first, last) = (ids(clip[0]), ids(clip[clip.len() - 1]));
        assert!(last.difference(&first).count() > 0, "nobody arrived");
        assert!(first.difference(&last).count() > 0, "nobody left");
    }

    #[test]
    fn counts_without_rendering_match_the_rendered_labels() {
        for preset in Preset::ALL {
            let cfg = SynthConfig::preset(preset, Size::Tiny, 2);
            let g = Generator::new(&cfg).unwrap();
            for i in 0..g.len() {
                let l = g.frame(i).unwrap();
                let (scene, views) = g.counts(i).unwrap();
                assert_eq!(scene, l.labels().scene_count, "{preset:?} frame {i}");
                let rendered: Vec<usize> = l.labels().views.iter().map(|v| v.count).collect();
                assert_eq!(views, rendered, "{preset:?} frame {i}");
            }
        }
    }

    #[test]
    fn source_says_when_the_configuration_is_adjusted() {
        let preset = SynthConfig::preset(Preset::Pets, Size::Tiny, 4);
        let plain = Generator::new(&preset).unwrap().source();
        assert_eq!(plain, "sslcounter synthetic generator: preset pets size tiny seed 4");
        let wide = SynthConfig {
            frames: [6, 2, 1],
            split_mode: SplitMode::Clips { clips: [3, 1, 1] },
            ..preset.clone()
        };
        let text = Generator::new(&wide).unwrap().source();
        assert!(text.starts_with(&plain), "{text}");
        assert!(
            text.contains("frames (train, val, test) [6, 2, 1]") && text.contains("clips: [3, 1, 1]"),
            "{text}"
        );
        assert!(!text.contains("other fields"), "{text}");
        let noisy = SynthConfig { noise_sigma: 0.05, ..wide };
        assert!(Generator::new(&noisy).unwrap().source().ends_with(", and other fields"));
    }

    #[test]
    fn clips_of_different_splits_are_disjoint() {
        for preset in Preset::ALL {
            let g = Generator::new(&SynthConfig::preset(preset, Size::Small, 0)).unwrap();
            let clip_of = |i: usize| g.plan[i].id.rsplit_once("-t").map(|(c, _)| c.to_string()).unwrap();
            let mut split_of_clip = std::collections::BTreeMap::new();
            for i in 0..g.len() {
                let split = g.plan[i].split;
                assert_eq!(
                    *split_of_clip.entry(clip_of(i)).or_insert(split),
                    split,
                    "{preset:?}: clip in two splits"
                );
            }
            assert!(split_of_clip.len() >= 6, "{preset:?}: {} clips", split_of_clip.len());
        }
    }

    #[test]
    fn every_tiny_preset_has_consistent_ground_truth() {
        for preset in Preset::ALL {
            let cfg = SynthConfig::preset(preset, Size::Tiny, 11);
            let d = generate(&cfg).unwrap();
            assert!(!d.samples.is_empty());
            check_dataset(&d, &cfg);
            // Cameras see people.
            let total: usize = d.samples.iter().flat_map(|s| s.labels().views.iter().map(|v| v.count)).sum();
            assert!(total > 0, "{preset:?}: no head in any view");
        }
    }

    #[test]
    fn generation_is_deterministic() {
        let cfg = SynthConfig::preset(Preset::Pets, Size::Tiny, 5);
        let a = generate(&cfg).unwrap();
        let b = generate(&cfg).unwrap();
        for (x, y) in a.samples.iter().zip(&b.samples) {
            assert_eq!(x.frame().views[0].image, y.frame().views[0].image);
            assert_eq!(x.labels().heads_world, y.labels().heads_world);
            assert_eq!(x.frame().views[1].depth_prior, y.frame().views[1].depth_prior);
        }
        let c = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 6)).unwrap();
        assert_ne!(a.samples[0].labels().heads_world, c.samples[0].labels().heads_world);
    }

    #[test]
    fn consecutive_frames_are_correlated() {
        let cfg = SynthConfig::preset(Preset::CityStreet, Size::Small, 3);
        let g = Generator::new(&cfg).unwrap();
        // Consecutive frames of a training clip (4 frames, whose crowd drifts over 3 intervals)
        // and of a validation clip (10 frames, over 9): the same people, a step apart.
        let first_val = (0..g.len()).find(|&i| g.plan[i].split == Split::Val).unwrap();
        for (i, most) in [(0, 0.8), (first_val, 0.9)] {
            let (a, b) = (g.world(i).unwrap(), g.world(i + 1).unwrap());
            let steps: Vec<f64> = a
                .people
                .iter()
                .filter_map(|p| {
                    b.people.iter().find(|q| q.id == p.id).map(|q| (p.position - q.position).norm())
                })
                .collect();
            let stay = steps.len() as f64 / a.people.len() as f64;
            println!("frames {i}, {}: {} of {} people stay", i + 1, steps.len(), a.people.len());
            assert!(stay >= most, "frame {i}: only {stay:.2} of the people stay to the next frame");
            let mean_step = steps.iter().sum::<f64>() / steps.len() as f64;
            assert!(mean_step > 0.0 && mean_step < 1.5, "mean step {mean_step} m");
        }
    }

    #[test]
    fn splits_follow_the_preset_layout() {
        let pets = Generator::new(&SynthConfig::preset(Preset::Pets, Size::Tiny, 1)).unwrap();
        let s = pets.splits();
        assert_eq!((s.train.len(), s.val.len(), s.test.len()), (2, 1, 1));
        let cvcs_cfg = SynthConfig::preset(Preset::Cvcs, Size::Tiny, 1);
        let cvcs = Generator::new(&cvcs_cfg).unwrap();
        assert_eq!(cvcs.scenes().len(), 3);
        let d = generate(&cvcs_cfg).unwrap();
        let scenes_of = |split: Split| {
            d.split(split).map(|f| f.frame().scene.clone()).collect::<std::collections::BTreeSet<_>>()
        };
        assert!(scenes_of(Split::Train).is_disjoint(&scenes_of(Split::Test)));
        assert!(scenes_of(Split::Train).is_disjoint(&scenes_of(Split::Val)));
        // Views are a per-item sample of the candidates.
        assert_eq!(d.samples[0].frame().views.len(), 5);
    }

    #[test]
    fn parses_preset_and_size_names() {
        assert_eq!("citystreet".parse::<Preset>().unwrap(), Preset::CityStreet);
        assert_eq!("tiny".parse::<Size>().unwrap(), Size::Tiny);
        assert!("huge".parse::<Size>().is_err());
    }
}
