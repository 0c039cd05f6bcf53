//! What to generate: presets, sizes, rigs, occluders, split modes and the whole
//! [`SynthConfig`].

use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::Aabb;

use super::prior::PriorParams;
use crate::density::DensitySpec;
use crate::error::DataError;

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
                // `small`: 32 training scenes of one clip of 5 frames (32 crowds, 160 frames):
                // at the same frames and crowds, 32 scenes tested better on unseen scenes than 8
                // scenes of 4 clips (docs/experiments.md, section 26). Validation and test: 8
                // scenes each, as many as the real CVCS's test scenes, so that the cross-scene
                // error is an average over 8 scenes, not 2.
                split_mode: SplitMode::CrossScene {
                    scenes: [[1, 1, 1], [32, 8, 8], [20, 3, 8]][si],
                    clips_per_scene: [1, 1, 10][si],
                },
                frames: [[2, 2, 2], [5, 5, 5], [100, 100, 100]][si],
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
        if let SplitMode::CrossScene { scenes: [0, ..], .. } = self.split_mode {
            return Err(DataError::config(
                "split_mode.scenes",
                "the training split needs at least one scene",
            ));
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
pub(crate) const CVCS_PEOPLE: [usize; 2] = [110, 220];
