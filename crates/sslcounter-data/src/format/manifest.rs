//! The manifest's records (what `manifest.json` holds) and its parsing, with errors that name
//! the file, line and field.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Camera, Distortion, Intrinsics, Pose};

use super::{FORMAT_VERSION, OLDEST_FORMAT_VERSION};
use crate::counts::CountStats;
use crate::density::DensitySpec;
use crate::error::DataError;
use crate::prior::DepthPriorKind;
use crate::sample::Split;

/// A scene box as stored in the manifest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxRecord {
    /// Minimum corner `[x, y, z]`, metres.
    pub min: [f64; 3],
    /// Maximum corner `[x, y, z]`, metres.
    pub max: [f64; 3],
}

/// A camera as stored in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraRecord {
    /// Camera id, unique within its scene.
    pub id: String,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Lens distortion.
    #[serde(default)]
    pub distortion: Distortion,
    /// World-to-camera rotation `R_cw`, rows.
    pub rotation: [[f64; 3]; 3],
    /// World-to-camera translation `t_cw`, metres.
    pub translation: [f64; 3],
}

impl CameraRecord {
    /// The record of a camera.
    pub fn from_camera(id: &str, camera: &Camera) -> Self {
        let r = camera.pose.rotation();
        let t = camera.pose.translation();
        Self {
            id: id.to_string(),
            width: camera.width,
            height: camera.height,
            intrinsics: camera.intrinsics,
            distortion: camera.distortion,
            rotation: [
                [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
                [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
                [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
            ],
            translation: [t.x, t.y, t.z],
        }
    }

    /// Builds and validates the camera.
    pub fn to_camera(&self) -> Result<Camera, sslcounter_geometry::GeometryError> {
        let r = Matrix3::from_fn(|i, j| self.rotation[i][j]);
        let pose = Pose::new(r, Vector3::from(self.translation))?;
        Camera::new(self.intrinsics, self.distortion, pose, self.width, self.height)
    }
}

/// A scene as stored in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneRecord {
    /// Scene name.
    pub name: String,
    /// Scene box.
    pub scene_box: BoxRecord,
    /// Cameras of the scene.
    pub cameras: Vec<CameraRecord>,
}

/// A head observation as stored in the manifest.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadRecord {
    /// Index into the frame's `heads_world`, if tied to a 3D head.
    #[serde(default)]
    pub world_index: Option<usize>,
    /// Pixel `[u, v]`.
    pub pixel: [f64; 2],
    /// Whether the head is inside the image.
    pub in_image: bool,
    /// Whether it is occluded; `null` when unknown.
    #[serde(default)]
    pub occluded: Option<bool>,
}

/// A view as stored in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewRecord {
    /// Camera id within the frame's scene.
    pub camera: String,
    /// RGB image (PNG or JPEG), relative path.
    pub image: String,
    /// Image density map `.npy`.
    pub density: String,
    /// Depth prior `.npy` (or 16-bit PNG).
    #[serde(default)]
    pub depth_prior: Option<String>,
    /// True depth `.npy`.
    #[serde(default)]
    pub depth: Option<String>,
    /// Instance mask, 16-bit PNG.
    #[serde(default)]
    pub instance_mask: Option<String>,
    /// The view count.
    pub count: usize,
    /// Head observations.
    #[serde(default)]
    pub heads: Vec<HeadRecord>,
}

/// A frame as stored in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Frame id, unique.
    pub id: String,
    /// Scene name.
    pub scene: String,
    /// Time index within the sequence.
    #[serde(default)]
    pub time_index: u32,
    /// 3D head centres, metres.
    pub heads_world: Vec<[f64; 3]>,
    /// Scene count.
    pub scene_count: usize,
    /// Ground density `.npy`.
    pub ground_density: String,
    /// Volume density `.npy`.
    pub volume_density: String,
    /// Views.
    pub views: Vec<ViewRecord>,
}

/// Frame ids per split.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SplitsRecord {
    /// Training frame ids.
    #[serde(default)]
    pub train: Vec<String>,
    /// Validation frame ids.
    #[serde(default)]
    pub val: Vec<String>,
    /// Test frame ids.
    #[serde(default)]
    pub test: Vec<String>,
}

/// The manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Format version ([`FORMAT_VERSION`]).
    pub format_version: u64,
    /// Dataset name.
    pub name: String,
    /// Provenance.
    #[serde(default)]
    pub source: String,
    /// Density spec.
    pub density: DensitySpec,
    /// Scenes.
    pub scenes: Vec<SceneRecord>,
    /// Splits.
    pub splits: SplitsRecord,
    /// What the views' `depth_prior` files mean (absent in version 1: relative disparity).
    #[serde(default)]
    pub depth_prior_kind: DepthPriorKind,
    /// A prior set (a directory relative to the dataset holding `prior.json`, see
    /// [`crate::prior`]) whose files replace the views' `depth_prior`; its own kind applies.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_set: Option<String>,
    /// How scene and view counts are distributed per split: recomputed from the frames when a
    /// manifest is written ([`DatasetWriter::finish`]), informational on read.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count_stats: Option<CountStats>,
    /// Frames.
    pub frames: Vec<FrameRecord>,
}

impl Manifest {
    /// The count distributions of the manifest's splits, from its frame records.
    pub fn compute_count_stats(&self) -> CountStats {
        let split_of: BTreeMap<&str, Split> = [
            (&self.splits.train, Split::Train),
            (&self.splits.val, Split::Val),
            (&self.splits.test, Split::Test),
        ]
        .into_iter()
        .flat_map(|(ids, split)| ids.iter().map(move |id| (id.as_str(), split)))
        .collect();
        let frames: Vec<(Split, usize, Vec<usize>)> = self
            .frames
            .iter()
            .filter_map(|f| {
                let split = *split_of.get(f.id.as_str())?;
                Some((split, f.scene_count, f.views.iter().map(|v| v.count).collect()))
            })
            .collect();
        CountStats::from_frames(frames.iter().map(|(s, c, v)| (*s, *c, v.as_slice())))
    }
}

pub(super) fn parse_manifest(path: &Path) -> Result<Manifest, DataError> {
    if !path.exists() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), field: "manifest".into() });
    }
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_manifest_text(&text, path)
}

/// A JSON error at a line and column of `text`, quoting that line: the quoted line shows the
/// field even when the error is a syntax one (such as the `NaN` that Python's `json` writes).
pub(crate) fn json_error(path: &Path, text: &str, source: serde_json::Error) -> DataError {
    let line = text.lines().nth(source.line().saturating_sub(1)).unwrap_or("").trim();
    let mut near: String = line.chars().take(120).collect();
    if near.len() < line.len() {
        near.push_str("...");
    }
    let hint = if ["NaN", "Infinity"].iter().any(|w| line.contains(w)) {
        "; JSON has no NaN or infinity: every number must be finite"
    } else {
        ""
    };
    DataError::JsonAt { path: path.to_path_buf(), near, hint: hint.to_string(), source }
}

pub(super) fn parse_manifest_text(text: &str, path: &Path) -> Result<Manifest, DataError> {
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| json_error(path, text, e))?;
    match value.get("format_version") {
        None => return Err(DataError::invalid(path, "format_version", "missing")),
        Some(v) => match v.as_u64() {
            Some(OLDEST_FORMAT_VERSION..=FORMAT_VERSION) => {}
            Some(found) => {
                return Err(DataError::UnknownFormatVersion {
                    path: path.to_path_buf(),
                    found,
                    supported: FORMAT_VERSION,
                })
            }
            None => {
                return Err(DataError::invalid(
                    path,
                    "format_version",
                    format!("must be an integer, got {v}"),
                ))
            }
        },
    }
    serde_json::from_str(text).map_err(|e| json_error(path, text, e))
}
