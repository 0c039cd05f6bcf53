//! The on-disk dataset format (version 2; version 1 still reads): a JSON manifest, PNG images
//! and `.npy` maps, and optional prior sets beside them ([`crate::prior`]).
//!
//! The layout, the manifest's fields and what is validated on read are documented in the crate
//! docs ([`crate`], section "On-disk format").

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Camera, Distortion, Intrinsics, Pose};

use crate::array::{InstanceMask, Map2, RgbImage};
use crate::counts::CountStats;
use crate::density::DensitySpec;
use crate::error::DataError;
use crate::npy;
use crate::prior::{DepthPriorKind, PriorSet};
use crate::sample::{Dataset, Frame, HeadObservation, LabeledFrame, Labels, Split, Splits, View, ViewLabels};

/// The format version this build writes (it also reads version 1, whose manifests have no
/// `depth_prior_kind`: their priors are relative disparity).
pub const FORMAT_VERSION: u64 = 2;
/// The oldest format version this build reads.
pub const OLDEST_FORMAT_VERSION: u64 = 1;
/// The manifest's file name inside a dataset directory.
pub const MANIFEST: &str = "manifest.json";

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

/// Whether any sampled point of the scene box (a 9 x 9 grid on its bottom and top faces, a
/// 9-point vertical line through its centre, and its corners) projects into the camera's image.
pub fn camera_sees_box(camera: &Camera, scene_box: &Aabb) -> bool {
    let n = 9;
    let (lo, hi) = (scene_box.min, scene_box.max);
    let lerp = |a: f64, b: f64, i: usize| a + (b - a) * i as f64 / (n - 1) as f64;
    let mut points: Vec<Point3<f64>> = scene_box.corners().to_vec();
    for i in 0..n {
        for j in 0..n {
            for z in [lo.z, hi.z] {
                points.push(Point3::new(lerp(lo.x, hi.x, i), lerp(lo.y, hi.y, j), z));
            }
        }
        points.push(Point3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, lerp(lo.z, hi.z, i)));
    }
    points.iter().any(|p| camera.project(p).is_ok())
}

/// Makes a string safe as one path component: characters other than ASCII letters, digits,
/// `-`, `_` and `.` become `_`, and so do the whole of `""`, `.` and `..` (which would name
/// the directory itself or its parent).
pub(crate) fn safe_component(s: &str) -> String {
    let out: String = s
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') { c } else { '_' })
        .collect();
    match out.as_str() {
        "" | "." | ".." => "_".repeat(out.len().max(1)),
        _ => out,
    }
}

fn write_png_rgb(path: &Path, img: &RgbImage) -> Result<(), DataError> {
    let buf = image::RgbImage::from_raw(img.width, img.height, img.data.clone())
        .ok_or_else(|| DataError::invalid(path, "image", "buffer size does not match width x height"))?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| DataError::invalid(path, "image", format!("cannot write PNG: {e}")))
}

fn write_png_u16(path: &Path, mask: &InstanceMask) -> Result<(), DataError> {
    let buf: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(mask.width, mask.height, mask.data.clone()).ok_or_else(|| {
            DataError::invalid(path, "instance_mask", "buffer size does not match width x height")
        })?;
    buf.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| DataError::invalid(path, "instance_mask", format!("cannot write PNG: {e}")))
}

fn create_dir(path: &Path) -> Result<(), DataError> {
    std::fs::create_dir_all(path).map_err(|e| DataError::io(path, e))
}

/// Writes a dataset frame by frame (so that large synthetic datasets never sit in memory), then
/// the manifest on [`DatasetWriter::finish`].
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    manifest: Manifest,
    scene_index: BTreeMap<String, usize>,
}

impl DatasetWriter {
    /// Starts a dataset in `dir` (created if needed). A directory that already holds a dataset
    /// (a `manifest.json`) is refused and left as it is.
    pub fn create(dir: &Path, name: &str, source: &str, density: DensitySpec) -> Result<Self, DataError> {
        density.validate()?;
        let existing = dir.join(MANIFEST);
        if existing.exists() {
            return Err(DataError::invalid(
                existing,
                MANIFEST,
                "the directory already holds a dataset; write to a new directory (nothing was changed)",
            ));
        }
        create_dir(&dir.join("frames"))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest: Manifest {
                format_version: FORMAT_VERSION,
                name: name.to_string(),
                source: source.to_string(),
                density,
                scenes: Vec::new(),
                splits: SplitsRecord::default(),
                depth_prior_kind: DepthPriorKind::default(),
                prior_set: None,
                count_stats: None,
                frames: Vec::new(),
            },
            scene_index: BTreeMap::new(),
        })
    }

    /// Declares what the views' depth priors mean (default: relative disparity).
    pub fn set_depth_prior_kind(&mut self, kind: DepthPriorKind) {
        self.manifest.depth_prior_kind = kind;
    }

    /// Registers the frame's scene and cameras, checking consistency with earlier frames.
    fn register_scene(&mut self, frame: &Frame) -> Result<(), DataError> {
        let idx = match self.scene_index.get(&frame.scene) {
            Some(&i) => i,
            None => {
                self.manifest.scenes.push(SceneRecord {
                    name: frame.scene.clone(),
                    scene_box: BoxRecord {
                        min: [frame.scene_box.min.x, frame.scene_box.min.y, frame.scene_box.min.z],
                        max: [frame.scene_box.max.x, frame.scene_box.max.y, frame.scene_box.max.z],
                    },
                    cameras: Vec::new(),
                });
                let i = self.manifest.scenes.len() - 1;
                self.scene_index.insert(frame.scene.clone(), i);
                i
            }
        };
        let scene = &mut self.manifest.scenes[idx];
        let b = &frame.scene_box;
        if scene.scene_box.min != [b.min.x, b.min.y, b.min.z]
            || scene.scene_box.max != [b.max.x, b.max.y, b.max.z]
        {
            return Err(DataError::config(
                format!("frame {}", frame.id),
                format!("scene box differs from earlier frames of scene '{}'", frame.scene),
            ));
        }
        for v in &frame.views {
            let rec = CameraRecord::from_camera(&v.camera_id, &v.camera);
            match scene.cameras.iter().find(|c| c.id == v.camera_id) {
                Some(existing) if *existing != rec => {
                    return Err(DataError::config(
                        format!("frame {} camera {}", frame.id, v.camera_id),
                        format!(
                            "camera differs from an earlier frame's camera of the same id in scene '{}'",
                            frame.scene
                        ),
                    ));
                }
                Some(_) => {}
                None => scene.cameras.push(rec),
            }
        }
        Ok(())
    }

    /// Writes one sample's files and records it in the manifest under `split`.
    pub fn add(&mut self, sample: &LabeledFrame, split: Split) -> Result<(), DataError> {
        let (frame, labels) = (sample.frame(), sample.labels());
        if self.manifest.frames.iter().any(|f| f.id == frame.id) {
            return Err(DataError::config(format!("frame {}", frame.id), "duplicate frame id"));
        }
        self.register_scene(frame)?;
        let frame_rel = PathBuf::from("frames").join(safe_component(&frame.id));
        create_dir(&self.dir.join(&frame_rel))?;
        let rel = |p: &Path| p.to_string_lossy().replace('\\', "/");
        let ground_rel = frame_rel.join("ground_density.npy");
        let g = &labels.ground_density;
        npy::write_f32(&self.dir.join(&ground_rel), &g.shape(), &g.data)?;
        let volume_rel = frame_rel.join("volume_density.npy");
        let v = &labels.volume_density;
        npy::write_f32(&self.dir.join(&volume_rel), &v.shape(), &v.data)?;
        let mut views = Vec::with_capacity(frame.views.len());
        for (i, (view, vl)) in frame.views.iter().zip(&labels.views).enumerate() {
            let view_rel = frame_rel.join(format!("{i:02}-{}", safe_component(&view.camera_id)));
            create_dir(&self.dir.join(&view_rel))?;
            let image_rel = view_rel.join("image.png");
            write_png_rgb(&self.dir.join(&image_rel), &view.image)?;
            let density_rel = view_rel.join("density.npy");
            npy::write_f32(&self.dir.join(&density_rel), &vl.density.shape(), &vl.density.data)?;
            let depth_prior = match &view.depth_prior {
                Some(m) => {
                    let p = view_rel.join("depth_prior.npy");
                    npy::write_f32(&self.dir.join(&p), &m.shape(), &m.data)?;
                    Some(rel(&p))
                }
                None => None,
            };
            let depth = match &vl.depth {
                Some(m) => {
                    let p = view_rel.join("depth.npy");
                    npy::write_f32(&self.dir.join(&p), &m.shape(), &m.data)?;
                    Some(rel(&p))
                }
                None => None,
            };
            let instance_mask = match &vl.instance_mask {
                Some(m) => {
                    let p = view_rel.join("instance.png");
                    write_png_u16(&self.dir.join(&p), m)?;
                    Some(rel(&p))
                }
                None => None,
            };
            views.push(ViewRecord {
                camera: view.camera_id.clone(),
                image: rel(&image_rel),
                density: rel(&density_rel),
                depth_prior,
                depth,
                instance_mask,
                count: vl.count,
                heads: vl
                    .heads
                    .iter()
                    .map(|h| HeadRecord {
                        world_index: h.world_index,
                        pixel: [h.pixel.x, h.pixel.y],
                        in_image: h.in_image,
                        occluded: h.occluded,
                    })
                    .collect(),
            });
        }
        self.manifest.frames.push(FrameRecord {
            id: frame.id.clone(),
            scene: frame.scene.clone(),
            time_index: frame.time_index,
            heads_world: labels.heads_world.iter().map(|p| [p.x, p.y, p.z]).collect(),
            scene_count: labels.scene_count,
            ground_density: rel(&ground_rel),
            volume_density: rel(&volume_rel),
            views,
        });
        let list = match split {
            Split::Train => &mut self.manifest.splits.train,
            Split::Val => &mut self.manifest.splits.val,
            Split::Test => &mut self.manifest.splits.test,
        };
        list.push(frame.id.clone());
        Ok(())
    }

    /// Writes the manifest (with its splits' count statistics) and returns its path.
    pub fn finish(mut self) -> Result<PathBuf, DataError> {
        self.manifest.count_stats = Some(self.manifest.compute_count_stats());
        let path = self.dir.join(MANIFEST);
        let text = serde_json::to_string_pretty(&self.manifest)
            .map_err(|e| DataError::Json { path: path.clone(), source: e })?;
        std::fs::write(&path, text).map_err(|e| DataError::io(&path, e))?;
        Ok(path)
    }
}

/// Writes a whole dataset to `dir` (see the module docs for the layout) and returns the
/// manifest's path. Every sample must be in exactly one split.
pub fn write_dataset(dataset: &Dataset, dir: &Path) -> Result<PathBuf, DataError> {
    dataset.validate()?;
    let mut split_of = vec![None; dataset.samples.len()];
    for split in [Split::Train, Split::Val, Split::Test] {
        for &i in dataset.splits.get(split) {
            split_of[i] = Some(split);
        }
    }
    let mut writer = DatasetWriter::create(dir, &dataset.name, &dataset.source, dataset.density)?;
    writer.set_depth_prior_kind(dataset.depth_prior);
    for (i, sample) in dataset.samples.iter().enumerate() {
        let split = split_of[i].ok_or_else(|| DataError::config(format!("sample {i}"), "is in no split"))?;
        writer.add(sample, split)?;
    }
    writer.finish()
}

/// Generates a synthetic dataset straight to `dir`, rendering `chunk` frames at a time in
/// parallel (memory stays bounded for the `full` sizes).
pub fn write_synthetic(config: &crate::synth::SynthConfig, dir: &Path) -> Result<PathBuf, DataError> {
    use rayon::prelude::*;
    let generator = crate::synth::Generator::new(config)?;
    let mut writer = DatasetWriter::create(dir, &config.dataset_name(), &generator.source(), config.density)?;
    let chunk = rayon::current_num_threads().max(1) * 2;
    let mut start = 0;
    while start < generator.len() {
        let end = (start + chunk).min(generator.len());
        let frames =
            (start..end).into_par_iter().map(|i| generator.frame(i)).collect::<Result<Vec<_>, _>>()?;
        for (offset, f) in frames.iter().enumerate() {
            let split = generator.split_of(start + offset).unwrap_or(Split::Train);
            writer.add(f, split)?;
        }
        start = end;
    }
    writer.finish()
}

/// Reads and validates the manifest of a dataset directory, with its cameras; frames are loaded
/// on demand with [`DatasetReader::load`].
#[derive(Debug, Clone)]
pub struct DatasetReader {
    dir: PathBuf,
    manifest_path: PathBuf,
    manifest: Manifest,
    /// Per scene: box and cameras by id.
    scenes: BTreeMap<String, (Aabb, BTreeMap<String, Camera>)>,
    splits: Splits,
    priors: PriorSource,
}

/// Where a reader takes the views' depth priors from.
#[derive(Debug, Clone)]
enum PriorSource {
    /// The manifest's per-view `depth_prior` files.
    Inline,
    /// A prior set.
    Set(PriorSet),
    /// Nowhere: views load without priors.
    Skip,
}

/// Every file a frame record names, with its manifest field (`frames[i].views[j].image`, ...).
fn frame_paths(f: &FrameRecord, fi: usize) -> Vec<(String, &str)> {
    let field = format!("frames[{fi}]");
    let mut out = vec![
        (format!("{field}.ground_density"), f.ground_density.as_str()),
        (format!("{field}.volume_density"), f.volume_density.as_str()),
    ];
    for (vi, v) in f.views.iter().enumerate() {
        let vf = format!("{field}.views[{vi}]");
        out.push((format!("{vf}.image"), v.image.as_str()));
        out.push((format!("{vf}.density"), v.density.as_str()));
        for (name, p) in
            [("depth_prior", &v.depth_prior), ("depth", &v.depth), ("instance_mask", &v.instance_mask)]
        {
            if let Some(p) = p {
                out.push((format!("{vf}.{name}"), p.as_str()));
            }
        }
    }
    out
}

fn parse_manifest(path: &Path) -> Result<Manifest, DataError> {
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

fn parse_manifest_text(text: &str, path: &Path) -> Result<Manifest, DataError> {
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

impl DatasetReader {
    /// Opens `dir/manifest.json`, validating the format version, density spec, scene boxes,
    /// cameras (each must see part of its scene box), frame references and splits.
    /// Views load with the manifest's active prior set when it names one (an error when that
    /// set does not open), else with their `depth_prior` files.
    pub fn open(dir: &Path) -> Result<Self, DataError> {
        let manifest_path = dir.join(MANIFEST);
        let manifest = parse_manifest(&manifest_path)?;
        Self::validated(dir, manifest_path, manifest)?.with_active_priors()
    }

    /// Opens and validates `dir/manifest.json` as [`DatasetReader::open`] does, but loads views
    /// without any prior and leaves the manifest's prior set alone: for computing new priors,
    /// even when the active set is missing or broken.
    pub fn open_without_priors(dir: &Path) -> Result<Self, DataError> {
        let manifest_path = dir.join(MANIFEST);
        let manifest = parse_manifest(&manifest_path)?;
        Ok(Self::validated(dir, manifest_path, manifest)?.without_priors())
    }

    /// Validates a manifest given as text, as [`DatasetReader::open`] does for
    /// `dir/manifest.json` (without reading it); frames are loaded from `dir`.
    pub fn from_manifest_text(dir: &Path, text: &str) -> Result<Self, DataError> {
        let manifest_path = dir.join(MANIFEST);
        let manifest = parse_manifest_text(text, &manifest_path)?;
        Self::validated(dir, manifest_path, manifest)?.with_active_priors()
    }

    fn validated(dir: &Path, manifest_path: PathBuf, manifest: Manifest) -> Result<Self, DataError> {
        let mp = &manifest_path;
        manifest.density.validate().map_err(|e| DataError::invalid(mp, "density", e.to_string()))?;
        let mut scenes = BTreeMap::new();
        for (si, s) in manifest.scenes.iter().enumerate() {
            let field = format!("scenes[{si}]");
            // The same validation as a rig file's: box, cameras, visibility, unique ids.
            let rig = crate::rig::Rig::from_record(s, mp, &field)?;
            let (b, cams) = (rig.scene_box, rig.cameras.into_iter().collect::<BTreeMap<_, _>>());
            if scenes.insert(s.name.clone(), (b, cams)).is_some() {
                return Err(DataError::invalid(mp, field, format!("duplicate scene name '{}'", s.name)));
            }
        }
        let mut index = BTreeMap::new();
        for (fi, f) in manifest.frames.iter().enumerate() {
            let field = format!("frames[{fi}]");
            let Some((_, cams)) = scenes.get(&f.scene) else {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.scene"),
                    format!("unknown scene '{}'", f.scene),
                ));
            };
            if f.views.is_empty() {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.views"),
                    format!("frame '{}' has no views; a frame needs at least one", f.id),
                ));
            }
            for (vi, v) in f.views.iter().enumerate() {
                if !cams.contains_key(&v.camera) {
                    return Err(DataError::invalid(
                        mp,
                        format!("{field}.views[{vi}].camera"),
                        format!("unknown camera '{}' in scene '{}'", v.camera, f.scene),
                    ));
                }
            }
            for (name, rel) in frame_paths(f, fi) {
                check_relative(rel, dir, mp, &name)?;
            }
            if index.insert(f.id.clone(), fi).is_some() {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.id"),
                    format!("duplicate frame id '{}'", f.id),
                ));
            }
        }
        let mut splits = Splits::default();
        let mut seen = vec![false; manifest.frames.len()];
        for (name, ids, out) in [
            ("train", &manifest.splits.train, &mut splits.train),
            ("val", &manifest.splits.val, &mut splits.val),
            ("test", &manifest.splits.test, &mut splits.test),
        ] {
            for id in ids {
                let Some(&i) = index.get(id) else {
                    return Err(DataError::invalid(
                        mp,
                        format!("splits.{name}"),
                        format!("unknown frame id '{id}'"),
                    ));
                };
                if std::mem::replace(&mut seen[i], true) {
                    return Err(DataError::invalid(
                        mp,
                        format!("splits.{name}"),
                        format!("frame '{id}' is in two splits"),
                    ));
                }
                out.push(i);
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest_path,
            manifest,
            scenes,
            splits,
            priors: PriorSource::Inline,
        })
    }

    /// Takes the views' priors from the manifest's `prior_set` when it names one.
    fn with_active_priors(mut self) -> Result<Self, DataError> {
        if let Some(rel) = &self.manifest.prior_set {
            let set_dir = resolve_inside(rel, &self.dir, &self.manifest_path, "prior_set")?;
            let set = PriorSet::open(&set_dir).map_err(|e| {
                DataError::invalid(
                    &self.manifest_path,
                    "prior_set",
                    format!("cannot open prior set '{rel}': {e}"),
                )
            })?;
            self.priors = PriorSource::Set(set);
        }
        Ok(self)
    }

    /// Takes the views' priors from `set` instead of the manifest's files (or active prior set).
    pub fn with_prior_set(mut self, set: PriorSet) -> Self {
        self.priors = PriorSource::Set(set);
        self
    }

    /// Loads views without any prior (e.g. to compute new ones).
    pub fn without_priors(mut self) -> Self {
        self.priors = PriorSource::Skip;
        self
    }

    /// What the loaded priors mean: the prior set's kind, else the manifest's
    /// `depth_prior_kind`.
    pub fn depth_prior_kind(&self) -> DepthPriorKind {
        match &self.priors {
            PriorSource::Set(s) => s.kind(),
            PriorSource::Inline | PriorSource::Skip => self.manifest.depth_prior_kind,
        }
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file a manifest field names, resolved inside the dataset directory
    /// ([`resolve_inside`]).
    fn resolve(&self, relative: &str, field: &str) -> Result<PathBuf, DataError> {
        resolve_inside(relative, &self.dir, &self.manifest_path, field)
    }

    /// Reads every frame into memory, validating everything (see the crate docs).
    pub fn read_all(&self) -> Result<Dataset, DataError> {
        let samples = (0..self.len()).map(|i| self.load(i)).collect::<Result<Vec<_>, _>>()?;
        let m = &self.manifest;
        Ok(Dataset {
            name: m.name.clone(),
            source: m.source.clone(),
            density: m.density,
            depth_prior: self.depth_prior_kind(),
            samples,
            splits: self.splits.clone(),
        })
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.manifest.frames.len()
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.manifest.frames.is_empty()
    }

    /// Frame indices per split.
    pub fn splits(&self) -> &Splits {
        &self.splits
    }

    /// Loads and validates frame `index` with its labels.
    pub fn load(&self, index: usize) -> Result<LabeledFrame, DataError> {
        let mp = &self.manifest_path;
        let f = self
            .manifest
            .frames
            .get(index)
            .ok_or_else(|| DataError::invalid(mp, "frames", format!("no frame {index}")))?;
        let field = format!("frames[{index}]");
        let (scene_box, cams) = self
            .scenes
            .get(&f.scene)
            .ok_or_else(|| DataError::invalid(mp, format!("{field}.scene"), "unknown scene"))?;
        let spec = &self.manifest.density;
        let mut heads_world = Vec::with_capacity(f.heads_world.len());
        for (hi, h) in f.heads_world.iter().enumerate() {
            if !h.iter().all(|v| v.is_finite()) {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.heads_world[{hi}]"),
                    format!("non-finite {h:?}"),
                ));
            }
            heads_world.push(Point3::from(*h));
        }
        let mut views = Vec::with_capacity(f.views.len());
        let mut view_labels = Vec::with_capacity(f.views.len());
        for (vi, v) in f.views.iter().enumerate() {
            let vf = format!("{field}.views[{vi}]");
            let camera = cams
                .get(&v.camera)
                .ok_or_else(|| DataError::invalid(mp, format!("{vf}.camera"), "unknown camera"))?
                .clone();
            let (w, h) = (camera.width, camera.height);
            let image_field = format!("{vf}.image");
            let image = read_rgb(&self.resolve(&v.image, &image_field)?, &image_field, Some((w, h)))?;
            let density_field = format!("{vf}.density");
            let density = npy::read_map2(
                &self.resolve(&v.density, &density_field)?,
                &density_field,
                Some(spec.image_map_shape(w, h)),
            )?;
            let hw = [h as usize, w as usize];
            let depth_prior = match (&self.priors, &v.depth_prior) {
                (PriorSource::Inline, Some(p)) => {
                    let field = format!("{vf}.depth_prior");
                    Some(read_prior(&self.resolve(p, &field)?, &field, hw)?)
                }
                (PriorSource::Set(set), _) => {
                    Some(set.read(&f.id, vi, &v.camera, (w, h), &format!("{vf} prior (prior set)"))?)
                }
                _ => None,
            };
            let depth = match &v.depth {
                Some(p) => {
                    let field = format!("{vf}.depth");
                    Some(npy::read_map2(&self.resolve(p, &field)?, &field, Some(hw))?)
                }
                None => None,
            };
            let instance_mask = match &v.instance_mask {
                Some(p) => {
                    let field = format!("{vf}.instance_mask");
                    Some(read_mask(&self.resolve(p, &field)?, &field, (w, h))?)
                }
                None => None,
            };
            let mut heads = Vec::with_capacity(v.heads.len());
            for (hi, hr) in v.heads.iter().enumerate() {
                if !(hr.pixel[0].is_finite() && hr.pixel[1].is_finite()) {
                    return Err(DataError::invalid(
                        mp,
                        format!("{vf}.heads[{hi}].pixel"),
                        "non-finite pixel",
                    ));
                }
                if hr.world_index.is_some_and(|k| k >= heads_world.len()) {
                    return Err(DataError::invalid(
                        mp,
                        format!("{vf}.heads[{hi}].world_index"),
                        "out of range of heads_world",
                    ));
                }
                heads.push(HeadObservation {
                    world_index: hr.world_index,
                    pixel: Point2::from(hr.pixel),
                    in_image: hr.in_image,
                    occluded: hr.occluded,
                });
            }
            let in_image = heads.iter().filter(|h| h.in_image).count();
            if !heads.is_empty() && in_image != v.count {
                return Err(DataError::invalid(
                    mp,
                    format!("{vf}.count"),
                    format!("{} but {in_image} heads are in_image", v.count),
                ));
            }
            views.push(View { camera_id: v.camera.clone(), camera, image, depth_prior });
            view_labels.push(ViewLabels { heads, count: v.count, density, depth, instance_mask });
        }
        let ground_field = format!("{field}.ground_density");
        let ground_density = npy::read_map2(
            &self.resolve(&f.ground_density, &ground_field)?,
            &ground_field,
            Some(spec.ground_map_shape(scene_box)),
        )?;
        let volume_field = format!("{field}.volume_density");
        let volume_density = npy::read_volume3(
            &self.resolve(&f.volume_density, &volume_field)?,
            &volume_field,
            spec.volume_shape(),
        )?;
        let frame = Frame {
            id: f.id.clone(),
            scene: f.scene.clone(),
            time_index: f.time_index,
            scene_box: *scene_box,
            views,
        };
        let labels = Labels {
            heads_world,
            scene_count: f.scene_count,
            views: view_labels,
            ground_density,
            volume_density,
        };
        LabeledFrame::new(frame, labels)
    }
}

/// Reads a whole dataset directory into memory, validating everything (see the module docs).
/// Priors come from the manifest's active prior set when it names one.
pub fn read_dataset(dir: &Path) -> Result<Dataset, DataError> {
    DatasetReader::open(dir)?.read_all()
}

/// Makes the prior set at `dir/relative` the dataset's active one (the manifest's `prior_set`,
/// which [`read_dataset`] and `sslcounter train --data` then use), after checking that it opens;
/// the manifest is rewritten at the current format version, through a temporary file.
pub fn activate_prior_set(dir: &Path, relative: &str) -> Result<PathBuf, DataError> {
    let path = dir.join(MANIFEST);
    let mut manifest = parse_manifest(&path)?;
    PriorSet::open(&resolve_inside(relative, dir, &path, "prior_set")?)?;
    manifest.prior_set = Some(relative.replace('\\', "/"));
    manifest.format_version = FORMAT_VERSION;
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| DataError::Json { path: path.clone(), source: e })?;
    let tmp = dir.join(format!(".{MANIFEST}.tmp"));
    std::fs::write(&tmp, text).map_err(|e| DataError::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| DataError::io(&path, e))?;
    Ok(path)
}

/// The [`DataError::PathOutside`] of `relative` (field `field` of `source`) and `reason`.
fn outside(relative: &str, reason: &str, root: &Path, source: &Path, field: &str) -> DataError {
    DataError::PathOutside {
        path: source.to_path_buf(),
        field: field.to_string(),
        detail: format!("`{relative}` {reason}; every path in a dataset must stay inside {}", root.display()),
    }
}

/// Checks, without touching the disk, that `relative` (field `field` of the file `source`) names
/// something inside the directory it is relative to: not empty, not absolute (no root, no drive
/// prefix), and never climbing above that directory with `..`.
pub fn check_relative(relative: &str, root: &Path, source: &Path, field: &str) -> Result<(), DataError> {
    use std::path::Component;
    let refuse = |reason: &str| outside(relative, reason, root, source, field);
    if relative.is_empty() {
        return Err(refuse("is empty"));
    }
    let mut depth = 0usize;
    for component in Path::new(relative).components() {
        match component {
            Component::Prefix(_) | Component::RootDir => {
                return Err(refuse("is absolute; write it relative to the dataset directory"))
            }
            Component::CurDir => {}
            Component::ParentDir => {
                depth = depth.checked_sub(1).ok_or_else(|| refuse("climbs out of the directory with `..`"))?
            }
            Component::Normal(_) => depth += 1,
        }
    }
    Ok(())
}

/// Resolves `relative` (field `field` of the file `source`) inside the directory `root`: the
/// checks of [`check_relative`], then, when the path exists, the real path (symbolic links
/// followed, [`std::fs::canonicalize`]) must lie inside `root`'s real path. Returns
/// `root/relative`; a path that does not exist is returned as it is, for the reader to report
/// as missing.
pub fn resolve_inside(relative: &str, root: &Path, source: &Path, field: &str) -> Result<PathBuf, DataError> {
    check_relative(relative, root, source, field)?;
    let joined = root.join(relative);
    let Ok(real) = std::fs::canonicalize(&joined) else { return Ok(joined) };
    let real_root = std::fs::canonicalize(root).map_err(|e| DataError::io(root, e))?;
    if real.starts_with(&real_root) {
        Ok(joined)
    } else {
        let reason =
            format!("resolves (through a symbolic link) to {}, outside the directory", real.display());
        Err(outside(relative, &reason, root, source, field))
    }
}

/// Decodes an image file (format guessed from its content), mapping decoder failures (corrupt
/// or truncated data) to [`DataError::ImageDecode`].
pub(crate) fn decode_image(path: &Path, field: &str) -> Result<image::DynamicImage, DataError> {
    if !path.exists() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), field: field.to_string() });
    }
    let decode_err = |detail: String| DataError::ImageDecode {
        path: path.to_path_buf(),
        field: field.to_string(),
        detail,
    };
    image::ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?
        .decode()
        .map_err(|e| decode_err(e.to_string()))
}

/// Reads an RGB image, checking its size against `expected` `(width, height)` when given.
pub fn read_rgb(path: &Path, field: &str, expected: Option<(u32, u32)>) -> Result<RgbImage, DataError> {
    let img = decode_image(path, field)?.to_rgb8();
    if let Some((ew, eh)) = expected {
        if img.dimensions() != (ew, eh) {
            return Err(DataError::WrongImageSize {
                path: path.to_path_buf(),
                field: field.to_string(),
                expected_width: ew,
                expected_height: eh,
                found_width: img.width(),
                found_height: img.height(),
            });
        }
    }
    Ok(RgbImage { width: img.width(), height: img.height(), data: img.into_raw() })
}

fn read_mask(path: &Path, field: &str, (w, h): (u32, u32)) -> Result<InstanceMask, DataError> {
    let img = decode_image(path, field)?;
    let data: Vec<u16> = match &img {
        image::DynamicImage::ImageLuma16(b) => b.as_raw().clone(),
        image::DynamicImage::ImageLuma8(b) => b.as_raw().iter().map(|&v| v as u16).collect(),
        other => {
            return Err(DataError::ImageDecode {
                path: path.to_path_buf(),
                field: field.to_string(),
                detail: format!("instance masks must be 8- or 16-bit greyscale, found {:?}", other.color()),
            })
        }
    };
    if (img.width(), img.height()) != (w, h) {
        return Err(DataError::WrongImageSize {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected_width: w,
            expected_height: h,
            found_width: img.width(),
            found_height: img.height(),
        });
    }
    Ok(InstanceMask { width: w, height: h, data })
}

/// Reads a depth prior `[H, W]`: a float `.npy`, or a 16-bit greyscale PNG scaled to `[0, 1]`
/// (`value / 65535`) as Depth Anything exports are commonly saved.
pub fn read_prior(path: &Path, field: &str, hw: [usize; 2]) -> Result<Map2, DataError> {
    let is_png = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !is_png {
        return npy::read_map2(path, field, Some(hw));
    }
    let mut map = crate::prior::read_grey16(path, field, hw, false)?;
    map.data.iter_mut().for_each(|v| *v /= 65535.0);
    Ok(map)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::synth::{generate, Preset, Size, SynthConfig};

    fn tiny() -> Dataset {
        generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 21)).unwrap()
    }

    fn written() -> (tempfile::TempDir, Dataset) {
        let dir = tempfile::tempdir().unwrap();
        let d = tiny();
        write_dataset(&d, dir.path()).unwrap();
        (dir, d)
    }

    fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
        let p = dir.join(MANIFEST);
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        f(&mut v);
        std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    }

    fn first_view_file(dir: &Path, key: &str) -> PathBuf {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(MANIFEST)).unwrap()).unwrap();
        dir.join(m["frames"][0]["views"][0][key].as_str().unwrap())
    }

    #[test]
    fn round_trip_is_lossless() {
        let (dir, d) = written();
        let back = read_dataset(dir.path()).unwrap();
        assert_eq!(back.name, d.name);
        assert_eq!(back.density, d.density);
        assert_eq!(back.splits, d.splits);
        assert_eq!(back.samples.len(), d.samples.len());
        for (a, b) in d.samples.iter().zip(&back.samples) {
            let (fa, fb) = (a.frame(), b.frame());
            assert_eq!(fa.id, fb.id);
            assert_eq!(fa.scene_box, fb.scene_box);
            for (va, vb) in fa.views.iter().zip(&fb.views) {
                assert_eq!(va.camera_id, vb.camera_id);
                // Pose::new re-orthonormalises on load, so rotations agree to rounding only.
                assert_eq!(va.camera.intrinsics, vb.camera.intrinsics);
                assert_eq!(va.camera.distortion, vb.camera.distortion);
                assert_eq!(va.camera.size(), vb.camera.size());
                assert!((va.camera.pose.rotation() - vb.camera.pose.rotation()).abs().max() < 1e-14);
                assert!((va.camera.pose.translation() - vb.camera.pose.translation()).abs().max() < 1e-12);
                assert_eq!(va.image, vb.image);
                assert_eq!(va.depth_prior, vb.depth_prior);
            }
            let (la, lb) = (a.labels(), b.labels());
            assert_eq!(la.heads_world, lb.heads_world);
            assert_eq!(la.scene_count, lb.scene_count);
            assert_eq!(la.ground_density, lb.ground_density);
            assert_eq!(la.volume_density, lb.volume_density);
            for (x, y) in la.views.iter().zip(&lb.views) {
                assert_eq!(x.heads, y.heads);
                assert_eq!(x.count, y.count);
                assert_eq!(x.density, y.density);
                assert_eq!(x.depth, y.depth);
                assert_eq!(x.instance_mask, y.instance_mask);
            }
        }
    }

    #[test]
    fn streaming_synthetic_writer_matches_in_memory_generation() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SynthConfig::preset(Preset::Cvcs, Size::Tiny, 4);
        write_synthetic(&cfg, dir.path()).unwrap();
        let back = read_dataset(dir.path()).unwrap();
        let mem = generate(&cfg).unwrap();
        assert_eq!(back.splits, mem.splits);
        assert_eq!(back.samples[3].frame().views[2].image, mem.samples[3].frame().views[2].image);
        // Scenes hold all candidate cameras that any frame used.
        let reader = DatasetReader::open(dir.path()).unwrap();
        assert!(reader.manifest().scenes.iter().all(|s| s.cameras.len() >= 5));
    }

    #[test]
    fn unknown_format_version_is_named() {
        let (dir, _) = written();
        edit_manifest(dir.path(), |v| v["format_version"] = 7.into());
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::UnknownFormatVersion { found: 7, .. }), "{err}");
        assert!(err.to_string().contains("manifest.json: format_version"), "{err}");
    }

    #[test]
    fn missing_file_names_file_and_field() {
        let (dir, _) = written();
        let p = first_view_file(dir.path(), "density");
        std::fs::remove_file(&p).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::MissingFile { .. }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("density.npy") && msg.contains("frames[0].views[0].density"), "{msg}");
    }

    #[test]
    fn wrong_image_size_is_reported() {
        let (dir, _) = written();
        let p = first_view_file(dir.path(), "image");
        image::RgbImage::new(10, 10).save(&p).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::WrongImageSize { found_width: 10, .. }), "{err}");
        assert!(err.to_string().contains("frames[0].views[0].image"), "{err}");
    }

    #[test]
    fn truncated_image_is_reported() {
        let (dir, _) = written();
        let p = first_view_file(dir.path(), "image");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::ImageDecode { .. }), "{err}");
        assert!(err.to_string().contains("image.png"), "{err}");
    }

    #[test]
    fn nan_in_a_map_is_reported() {
        let (dir, _) = written();
        let p = first_view_file(dir.path(), "depth_prior");
        let (shape, mut data) = npy::read_f32(&p, "x").unwrap();
        data[5] = f32::NAN;
        npy::write_f32(&p, &shape, &data).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::NonFinite { index: 5, .. }), "{err}");
        assert!(err.to_string().contains("frames[0].views[0].depth_prior"), "{err}");
    }

    #[test]
    fn camera_that_sees_none_of_the_box_is_reported() {
        let (dir, _) = written();
        // Turn camera 0 around: flip its x and z axes (still a proper rotation).
        edit_manifest(dir.path(), |v| {
            let cam = &mut v["scenes"][0]["cameras"][0];
            let mut rec: CameraRecord = serde_json::from_value(cam.clone()).unwrap();
            let r = Matrix3::from_fn(|i, j| rec.rotation[i][j]);
            let flip = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0);
            let r2 = flip * r;
            let t2 = flip * Vector3::from(rec.translation);
            rec.rotation = [0, 1, 2].map(|i| [r2[(i, 0)], r2[(i, 1)], r2[(i, 2)]]);
            rec.translation = [t2.x, t2.y, t2.z];
            *cam = serde_json::to_value(rec).unwrap();
        });
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::CameraSeesNoSceneBox { .. }), "{err}");
        assert!(err.to_string().contains("scenes[0].cameras[0]"), "{err}");
    }

    #[test]
    fn map_of_the_wrong_shape_and_bad_json_are_reported() {
        let (dir, _) = written();
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join(MANIFEST)).unwrap()).unwrap();
        let p = dir.path().join(m["frames"][0]["volume_density"].as_str().unwrap());
        npy::write_f32(&p, &[1, 2, 3], &[0.0; 6]).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::WrongShape { .. }), "{err}");
        edit_manifest(dir.path(), |v| {
            v["frames"][0].as_object_mut().unwrap().remove("scene_count");
        });
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(err.to_string().contains("scene_count"), "{err}");
        std::fs::remove_file(dir.path().join(MANIFEST)).unwrap();
        assert!(matches!(read_dataset(dir.path()).unwrap_err(), DataError::MissingFile { .. }));
    }

    #[test]
    fn version_1_manifests_read_as_relative_disparity_and_kinds_round_trip() {
        let (dir, d) = written();
        edit_manifest(dir.path(), |v| {
            v["format_version"] = 1.into();
            v.as_object_mut().unwrap().remove("depth_prior_kind");
        });
        let back = read_dataset(dir.path()).unwrap();
        assert_eq!(back.depth_prior, DepthPriorKind::RelativeDisparity);
        assert_eq!(back.samples[0].frame().views[0].depth_prior, d.samples[0].frame().views[0].depth_prior);
        let metric = crate::prior::with_geometric_priors(&d).unwrap();
        let dir2 = tempfile::tempdir().unwrap();
        write_dataset(&metric, dir2.path()).unwrap();
        let text = std::fs::read_to_string(dir2.path().join(MANIFEST)).unwrap();
        assert!(text.contains("\"format_version\": 2") && text.contains("\"metric_depth\""), "{text}");
        assert_eq!(read_dataset(dir2.path()).unwrap().depth_prior, DepthPriorKind::MetricDepth);
    }

    /// Writes the geometric priors of `d` as a metric-depth prior set in `set_dir`; returns what
    /// [`crate::prior::PriorSetWriter::finish`] returns.
    fn geometric_prior_set(d: &Dataset, set_dir: &Path) -> PriorSet {
        use crate::prior::{PriorSetManifest, PriorSetWriter};
        let w =
            PriorSetWriter::create(set_dir, PriorSetManifest::npy(DepthPriorKind::MetricDepth, "t")).unwrap();
        let geo = crate::prior::with_geometric_priors(d).unwrap();
        for s in &geo.samples {
            for (i, v) in s.frame().views.iter().enumerate() {
                w.write(&s.frame().id, i, &v.camera_id, v.depth_prior.as_ref().unwrap()).unwrap();
            }
        }
        w.finish().unwrap()
    }

    #[test]
    fn an_active_prior_set_replaces_the_inline_priors() {
        let (dir, d) = written();
        let set_dir = dir.path().join("priors/geometric");
        geometric_prior_set(&d, &set_dir);
        let geo = crate::prior::with_geometric_priors(&d).unwrap();
        // A missing set is refused by name.
        let err = activate_prior_set(dir.path(), "priors/nothing").unwrap_err();
        assert!(matches!(err, DataError::MissingFile { .. }), "{err}");
        activate_prior_set(dir.path(), "priors/geometric").unwrap();
        let back = read_dataset(dir.path()).unwrap();
        assert_eq!(back.depth_prior, DepthPriorKind::MetricDepth);
        assert_eq!(back.samples[2].frame().views[1].depth_prior, geo.samples[2].frame().views[1].depth_prior);
        let bare = DatasetReader::open_without_priors(dir.path()).unwrap().read_all().unwrap();
        assert!(bare.samples.iter().all(|s| s.frame().views.iter().all(|v| v.depth_prior.is_none())));
        // A prior file that goes missing afterwards is named with the manifest field.
        let gone = set_dir.join(crate::prior::prior_file(
            &d.samples[0].frame().id,
            0,
            &d.samples[0].frame().views[0].camera_id,
            crate::prior::PriorEncoding::Npy,
        ));
        std::fs::remove_file(&gone).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::MissingFile { .. }), "{err}");
        assert!(err.to_string().contains("frames[0].views[0] prior"), "{err}");
        // A set that is gone altogether is named by the manifest field, and new priors can
        // still be computed from the images.
        std::fs::remove_dir_all(&set_dir).unwrap();
        let err = DatasetReader::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("prior_set") && err.contains("priors/geometric"), "{err}");
        assert_eq!(DatasetReader::open_without_priors(dir.path()).unwrap().len(), d.samples.len());
    }

    #[test]
    fn paths_that_leave_the_dataset_directory_are_refused() {
        let (dir, _) = written();
        let outside = tempfile::tempdir().unwrap();
        let secret = outside.path().join("secret.png");
        let image = first_view_file(dir.path(), "image");
        let rel = image.strip_prefix(dir.path()).unwrap().to_string_lossy().to_string();
        std::fs::copy(&image, &secret).unwrap();
        for (bad, reason) in [
            ("../../../../etc/passwd".to_string(), "climbs out of the directory"),
            (secret.to_string_lossy().to_string(), "is absolute"),
            ("frames/../..".to_string(), "climbs out"),
            (String::new(), "is empty"),
        ] {
            edit_manifest(dir.path(), |v| v["frames"][0]["views"][0]["image"] = bad.clone().into());
            let err = DatasetReader::open(dir.path()).unwrap_err();
            assert!(matches!(err, DataError::PathOutside { .. }), "{err}");
            let msg = err.to_string();
            for needle in ["manifest.json", "frames[0].views[0].image", reason, &bad] {
                assert!(msg.contains(needle), "{msg} lacks {needle}");
            }
        }
        // `..` that stays inside is a relative path like any other.
        edit_manifest(dir.path(), |v| {
            v["frames"][0]["views"][0]["image"] = format!("frames/../{rel}").into()
        });
        read_dataset(dir.path()).unwrap();
        // The prior set is held to the same rule.
        edit_manifest(dir.path(), |v| {
            v["frames"][0]["views"][0]["image"] = rel.clone().into();
            v["prior_set"] = "../priors".into();
        });
        let err = DatasetReader::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("prior_set") && err.contains("climbs out"), "{err}");
        let err = activate_prior_set(dir.path(), "/tmp").unwrap_err().to_string();
        assert!(err.contains("prior_set") && err.contains("is absolute"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn symbolic_links_are_followed_and_must_stay_inside() {
        let (dir, _) = written();
        let outside = tempfile::tempdir().unwrap();
        let image = first_view_file(dir.path(), "image");
        let secret = outside.path().join("secret.png");
        std::fs::copy(&image, &secret).unwrap();
        // A link to another file of the dataset is fine.
        let other = dir.path().join("same.png");
        std::fs::copy(&image, &other).unwrap();
        std::fs::remove_file(&image).unwrap();
        std::os::unix::fs::symlink(&other, &image).unwrap();
        read_dataset(dir.path()).unwrap();
        // A link out of it is refused, naming the field and where it leads.
        std::fs::remove_file(&image).unwrap();
        std::os::unix::fs::symlink(&secret, &image).unwrap();
        let err = read_dataset(dir.path()).unwrap_err();
        assert!(matches!(err, DataError::PathOutside { .. }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("frames[0].views[0].image") && msg.contains("symbolic link"), "{msg}");
        assert!(
            msg.contains(&std::fs::canonicalize(&secret).unwrap().to_string_lossy().to_string()),
            "{msg}"
        );
        // So is a linked directory.
        std::fs::remove_file(&image).unwrap();
        std::fs::copy(&secret, &image).unwrap();
        let frames = dir.path().join("frames");
        let moved = outside.path().join("frames");
        std::fs::rename(&frames, &moved).unwrap();
        std::os::unix::fs::symlink(&moved, &frames).unwrap();
        let err = read_dataset(dir.path()).unwrap_err().to_string();
        assert!(err.contains("frames[0].views[0].image") && err.contains("symbolic link"), "{err}");
    }

    #[cfg(unix)]
    #[test]
    fn prior_set_files_must_stay_inside_their_set() {
        let (dir, d) = written();
        let set_dir = dir.path().join("priors/p");
        let set = geometric_prior_set(&d, &set_dir);
        let f = d.samples[0].frame();
        let file = set.path_of(&f.id, 0, &f.views[0].camera_id);
        let outside = tempfile::tempdir().unwrap();
        let moved = outside.path().join("prior.npy");
        std::fs::rename(&file, &moved).unwrap();
        std::os::unix::fs::symlink(&moved, &file).unwrap();
        activate_prior_set(dir.path(), "priors/p").unwrap();
        let err = read_dataset(dir.path()).unwrap_err().to_string();
        assert!(err.contains("prior.json") && err.contains("frames[0].views[0] prior"), "{err}");
        assert!(err.contains("symbolic link"), "{err}");
    }

    #[test]
    fn ids_that_name_a_directory_become_safe_components() {
        assert_eq!(safe_component(".."), "__");
        assert_eq!(safe_component("."), "_");
        assert_eq!(safe_component(""), "_");
        assert_eq!(safe_component("a/../b"), "a_.._b");
        assert_eq!(safe_component("frame_0001.x"), "frame_0001.x");
    }

    #[test]
    fn png_priors_are_read_as_unit_range() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("prior.png");
        let buf: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
            image::ImageBuffer::from_raw(2, 1, vec![0, 65535]).unwrap();
        buf.save(&p).unwrap();
        let m = read_prior(&p, "prior", [1, 2]).unwrap();
        assert_eq!(m.data, vec![0.0, 1.0]);
        assert!(matches!(read_prior(&p, "prior", [2, 2]).unwrap_err(), DataError::WrongImageSize { .. }));
    }
}
