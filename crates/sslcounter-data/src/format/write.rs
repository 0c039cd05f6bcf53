//! Writing a dataset directory: frame by frame, then the manifest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::images::{write_png_rgb, write_png_u16};
use super::manifest::*;
use super::paths::safe_component;
use super::{FORMAT_VERSION, GENERATOR, MANIFEST};
use crate::density::DensitySpec;
use crate::error::DataError;
use crate::npy;
use crate::prior::DepthPriorKind;
use crate::sample::{Dataset, Frame, LabeledFrame, Split};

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
/// parallel (memory stays bounded for the `full` sizes), and records the configuration it was
/// made from in [`GENERATOR`] beside the manifest (so a tool can tell which generator made a
/// directory without trusting its own copy of the presets). Returns the manifest's path.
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
    let manifest = writer.finish()?;
    let path = dir.join(GENERATOR);
    let text = serde_json::to_string_pretty(config)
        .map_err(|e| DataError::Json { path: path.clone(), source: e })?;
    std::fs::write(&path, text).map_err(|e| DataError::io(&path, e))?;
    Ok(manifest)
}
