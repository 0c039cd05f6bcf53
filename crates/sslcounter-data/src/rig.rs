//! Camera rigs: the calibrated cameras and scene box of one place, read from a JSON file, and
//! turned into a [`Frame`] from a set of images (what `sslcounter predict` runs on).
//!
//! A rig file is either a scene record as the manifest stores it
//! (`{ "name": "...", "scene_box": {...}, "cameras": [...] }`, `name` optional), or a whole
//! dataset manifest, from which one scene is taken (by name, or the only one). The calibration
//! parsers of `sslcounter-geometry` (OpenCV, CityStreet, CVCS, Tsai XML) build the cameras of
//! such a file from a benchmark's own calibration.

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::Deserialize;
use sslcounter_geometry::{Aabb, Camera};

use crate::error::DataError;
use crate::format::{camera_sees_box, read_rgb, SceneRecord};
use crate::sample::{Frame, View};

/// The cameras and scene box of one place.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    /// Scene name.
    pub name: String,
    /// The scene box, metres, z up.
    pub scene_box: Aabb,
    /// `(camera id, camera)` in view order.
    pub cameras: Vec<(String, Camera)>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RigRecord {
    #[serde(default)]
    name: Option<String>,
    scene_box: crate::format::BoxRecord,
    cameras: Vec<crate::format::CameraRecord>,
}

impl Rig {
    /// Validates a scene record read from `path` (`field` names it there): a proper box and
    /// valid cameras with unique ids, each seeing part of the box. Dataset manifests validate
    /// their scenes through this too.
    pub fn from_record(record: &SceneRecord, path: &Path, field: &str) -> Result<Self, DataError> {
        let scene_box = Aabb::new(Point3::from(record.scene_box.min), Point3::from(record.scene_box.max))
            .map_err(|e| DataError::geometry(path, format!("{field}.scene_box"), e))?;
        let mut cameras: Vec<(String, Camera)> = Vec::with_capacity(record.cameras.len());
        for (ci, c) in record.cameras.iter().enumerate() {
            let cfield = format!("{field}.cameras[{ci}] ('{}')", c.id);
            let cam = c.to_camera().map_err(|e| DataError::geometry(path, cfield.clone(), e))?;
            if !camera_sees_box(&cam, &scene_box) {
                return Err(DataError::CameraSeesNoSceneBox {
                    path: path.to_path_buf(),
                    field: cfield,
                    camera: c.id.clone(),
                    scene: record.name.clone(),
                });
            }
            if cameras.iter().any(|(id, _)| id == &c.id) {
                return Err(DataError::invalid(path, cfield, "duplicate camera id"));
            }
            cameras.push((c.id.clone(), cam));
        }
        Ok(Self { name: record.name.clone(), scene_box, cameras })
    }

    /// Reads a rig file (a scene record or a dataset manifest, see the module docs). `scene`
    /// picks a scene of a manifest; without it the manifest must hold exactly one.
    pub fn read(path: &Path, scene: Option<&str>) -> Result<Self, DataError> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|source| DataError::Json { path: path.to_path_buf(), source })?;
        let json = |source| DataError::Json { path: path.to_path_buf(), source };
        if value.get("scenes").is_some() {
            let scenes: Vec<SceneRecord> =
                serde_json::from_value(value.get("scenes").cloned().unwrap_or_default()).map_err(json)?;
            let pick = match scene {
                Some(name) => scenes.iter().position(|s| s.name == name).ok_or_else(|| {
                    let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
                    DataError::invalid(path, "scenes", format!("no scene '{name}' (scenes: {names:?})"))
                })?,
                None if scenes.len() == 1 => 0,
                None => {
                    let names: Vec<&str> = scenes.iter().map(|s| s.name.as_str()).collect();
                    return Err(DataError::invalid(
                        path,
                        "scenes",
                        format!("{} scenes; choose one of {names:?}", scenes.len()),
                    ));
                }
            };
            return Self::from_record(&scenes[pick], path, &format!("scenes[{pick}]"))?
                .with_cameras(path, &format!("scenes[{pick}]"));
        }
        let r: RigRecord = serde_json::from_value(value).map_err(json)?;
        let name = r.name.unwrap_or_else(|| "rig".to_string());
        Self::from_record(&SceneRecord { name, scene_box: r.scene_box, cameras: r.cameras }, path, "rig")?
            .with_cameras(path, "rig")
    }

    /// A rig to predict with needs at least one camera.
    fn with_cameras(self, path: &Path, field: &str) -> Result<Self, DataError> {
        if self.cameras.is_empty() {
            return Err(DataError::invalid(path, format!("{field}.cameras"), "the rig has no camera"));
        }
        Ok(self)
    }

    /// A frame of this rig from one image per camera, in camera order. Each image must have its
    /// camera's size.
    pub fn frame(&self, id: &str, images: &[PathBuf]) -> Result<Frame, DataError> {
        if images.len() != self.cameras.len() {
            return Err(DataError::config(
                "images",
                format!(
                    "{} images for a rig of {} cameras (one per camera, in rig order)",
                    images.len(),
                    self.cameras.len()
                ),
            ));
        }
        let mut views = Vec::with_capacity(images.len());
        for (i, ((cam_id, camera), path)) in self.cameras.iter().zip(images).enumerate() {
            let field = format!("images[{i}] (camera '{cam_id}')");
            let image = read_rgb(path, &field, Some((camera.width, camera.height)))?;
            views.push(View { camera_id: cam_id.clone(), camera: camera.clone(), image, depth_prior: None });
        }
        Ok(Frame {
            id: id.to_string(),
            scene: self.name.clone(),
            time_index: 0,
            scene_box: self.scene_box,
            views,
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::format::{write_dataset, MANIFEST};
    use crate::synth::{generate, Preset, Size, SynthConfig};

    #[test]
    fn a_manifest_and_a_scene_record_give_the_same_rig() {
        let dataset = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 1)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        write_dataset(&dataset, dir.path()).unwrap();
        let manifest = dir.path().join(MANIFEST);
        let from_manifest = Rig::read(&manifest, None).unwrap();
        let frame = dataset.samples[0].frame();
        assert_eq!(from_manifest.scene_box, frame.scene_box);
        assert_eq!(from_manifest.cameras.len(), frame.views.len());

        let value: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
        let record = value["scenes"][0].clone();
        let rig_path = dir.path().join("rig.json");
        std::fs::write(&rig_path, record.to_string()).unwrap();
        let from_record = Rig::read(&rig_path, None).unwrap();
        assert_eq!(from_record, from_manifest);
        assert!(Rig::read(&manifest, Some("nowhere"))
            .unwrap_err()
            .to_string()
            .contains("no scene 'nowhere'"));

        // Images are checked against their cameras.
        let view_dirs: Vec<PathBuf> = frame
            .views
            .iter()
            .enumerate()
            .map(|(i, v)| {
                dir.path()
                    .join("frames")
                    .join(&frame.id)
                    .join(format!("{i:02}-{}", v.camera_id))
                    .join("image.png")
            })
            .collect();
        let rebuilt = from_record.frame("x", &view_dirs).unwrap();
        assert_eq!(rebuilt.views[0].image, frame.views[0].image);
        let err = from_record.frame("x", &view_dirs[..1]).unwrap_err().to_string();
        assert!(err.contains("images"), "{err}");
        let mut swapped = view_dirs.clone();
        let small = dir.path().join("small.png");
        image::RgbImage::new(3, 2).save(&small).unwrap();
        swapped[0] = small;
        let err = from_record.frame("x", &swapped).unwrap_err().to_string();
        assert!(err.contains("images[0]") && err.contains("small.png"), "{err}");
    }

    #[test]
    fn a_rig_without_cameras_or_with_unknown_keys_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rig.json");
        std::fs::write(&p, r#"{"scene_box": {"min": [0,0,0], "max": [1,1,1]}, "cameras": []}"#).unwrap();
        assert!(Rig::read(&p, None).unwrap_err().to_string().contains("rig.cameras"));
        std::fs::write(&p, r#"{"scene_box": {"min": [0,0,0], "max": [1,1,1]}, "cameras": [], "extra": 1}"#)
            .unwrap();
        assert!(Rig::read(&p, None).unwrap_err().to_string().contains("extra"));
    }
}
