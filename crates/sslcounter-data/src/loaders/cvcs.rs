//! CVCS (Zhang et al., CVPR 2021, synthetic cross-view cross-scene) in its released layout.
//!
//! ```text
//! ROOT/
//!   images/{train,val}/scene_XX/<frame>/jpgs/<cam>.jpg
//!   labels/<set>/{train,val}/scene_XX/<frame>/json_paras/<cam>.json
//! PRIORS/{train,val}/scene_XX/<frame>/<cam>.npy (or .png)      optional depth priors
//! ```
//! `<set>` is the single directory under `labels/` (or none, when `labels/train` exists). Each
//! `json_paras` file holds the camera (`cameraMatrix` normalised by 1920 x 1080, `distCoeffs`,
//! `rvec`, `tvec`, read by [`sslcounter_geometry::calib::cvcs_json`]) and `image_info`: a list of
//! `{idx, pixel: [y, x] | null, world: [x, y, z] | null}` in 1920 x 1080 pixels and world units
//! ([`LoadOptions::cvcs_world_unit_m`] converts them to metres; the world is taken to be z up
//! with the ground at z = 0). A person whose `world` is null counts in the views where its pixel
//! falls, and not in the scene (as the peers' loaders read it).
//!
//! No released CVCS file could be had to test against: the dataset is distributed by its
//! authors only, and no public repository holds one of its `json_paras` files. This layout and
//! the field meanings follow the dataset's description and the peers' loaders (CountFormer's
//! `CrossViewCrossScene.py` reads `cameraMatrix`, `distCoeffs`, `rvec`, `tvec` and
//! `image_info` the same way); the tests use files written from that description.
//!
//! Each item is one frame seen by [`LoadOptions::views_per_item`] cameras sampled (seeded by
//! [`LoadOptions::seed`]) from those present for that frame. Following CVCS, the scene count is
//! the number of people visible (pixel inside the image) in at least one sampled view and
//! inside the scene box. `images/train` scenes form the training split (the last
//! [`LoadOptions::val_count`] of them, in name order, the validation split) and `images/val`
//! scenes the test split, so the split is cross-scene.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point2, Point3};
use rand::seq::IndexedRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sslcounter_geometry::{calib, Aabb, Camera};

use crate::error::DataError;
use crate::loaders::{
    assemble, check_cameras, derive_box, load_image, load_prior, read_json, FrameMeta, LoadOptions, RawView,
};
use crate::sample::{Dataset, HeadObservation, LabeledFrame, Splits};
use crate::synth::world::sub_seed;

/// Size the CVCS calibration and annotations refer to, `(width, height)`.
pub const CVCS_SIZE: (u32, u32) = (1920, 1080);

/// Sorted names of the sub-directories of `dir`.
fn subdirs(dir: &Path) -> Result<Vec<String>, DataError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let e = e.map_err(|e| DataError::io(dir, e))?;
        if e.path().is_dir() {
            out.push(e.file_name().to_string_lossy().to_string());
        }
    }
    out.sort();
    Ok(out)
}

/// Sorted stems of the files with extension `ext` in `dir`.
fn file_stems(dir: &Path, ext: &str) -> Result<Vec<String>, DataError> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let p = e.map_err(|e| DataError::io(dir, e))?.path();
        if p.extension().and_then(|x| x.to_str()).is_some_and(|x| x.eq_ignore_ascii_case(ext)) {
            if let Some(s) = p.file_stem() {
                out.push(s.to_string_lossy().to_string());
            }
        }
    }
    out.sort();
    Ok(out)
}

/// One `image_info` entry.
struct InfoEntry {
    idx: i64,
    pixel: Option<Point2<f64>>,
    /// `None` where the file has `"world": null` (the peers' loaders skip such points in 3D).
    world: Option<Point3<f64>>,
}

fn parse_info(value: &serde_json::Value, path: &Path, unit: f64) -> Result<Vec<InfoEntry>, DataError> {
    let list = value
        .get("image_info")
        .and_then(|v| v.as_array())
        .ok_or_else(|| DataError::invalid(path, "image_info", "missing or not a list"))?;
    let mut out = Vec::with_capacity(list.len());
    for (i, e) in list.iter().enumerate() {
        let field = format!("image_info[{i}]");
        let idx = e
            .get("idx")
            .and_then(|v| v.as_i64())
            .ok_or_else(|| DataError::invalid(path, format!("{field}.idx"), "missing or not an integer"))?;
        let nums = |key: &str| -> Option<Vec<f64>> {
            e.get(key)?.as_array()?.iter().map(|x| x.as_f64().filter(|v| v.is_finite())).collect()
        };
        let world = match e.get("world") {
            Some(serde_json::Value::Null) => None,
            _ => Some(nums("world").filter(|w| w.len() == 3).ok_or_else(|| {
                DataError::invalid(path, format!("{field}.world"), "expected three finite numbers or null")
            })?),
        };
        let pixel = match e.get("pixel") {
            None | Some(serde_json::Value::Null) => None,
            Some(_) => {
                let p = nums("pixel").filter(|p| p.len() == 2).ok_or_else(|| {
                    DataError::invalid(path, format!("{field}.pixel"), "expected [y, x] or null")
                })?;
                Some(Point2::new(p[1], p[0]))
            }
        };
        out.push(InfoEntry {
            idx,
            pixel,
            world: world.map(|w| Point3::new(w[0] * unit, w[1] * unit, w[2] * unit)),
        });
    }
    Ok(out)
}

/// The directory holding `train/` and `val/` label trees.
fn label_root(root: &Path) -> Result<PathBuf, DataError> {
    let labels = root.join("labels");
    if !labels.is_dir() {
        return Err(DataError::MissingFile { path: labels, field: "CVCS labels".into() });
    }
    if labels.join("train").is_dir() || labels.join("val").is_dir() {
        return Ok(labels);
    }
    let sets = subdirs(&labels)?;
    match sets.as_slice() {
        [one] => Ok(labels.join(one)),
        _ => Err(DataError::invalid(
            &labels,
            "<set>",
            format!("expected exactly one label set directory, found {sets:?}"),
        )),
    }
}

/// Loads CVCS from `root` (see the module docs).
pub fn load_cvcs(root: &Path, options: &LoadOptions) -> Result<Dataset, DataError> {
    options.validate()?;
    if options.views_per_item == 0 {
        return Err(DataError::config("views_per_item", "must be at least 1"));
    }
    let labels = label_root(root)?;
    let mut samples = Vec::new();
    let mut splits = Splits::default();
    let mut train_scene_of: Vec<(String, usize)> = Vec::new();
    let mut item = 0u64;
    for set in ["train", "val"] {
        let img_set = root.join("images").join(set);
        if !img_set.is_dir() {
            continue;
        }
        for scene in subdirs(&img_set)? {
            let at = SceneDir {
                images: img_set.join(&scene),
                labels: labels.join(set).join(&scene),
                name: format!("{set}/{scene}"),
                prior_rel: Path::new(set).join(&scene),
                id_prefix: format!("{set}-{scene}"),
            };
            let (frames, scene_box) = scan_scene(&at, options)?;
            for frame in frames {
                // Each item draws its views with its own seed, in load order.
                let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(options.seed, item));
                item += 1;
                let sample = load_frame(&at, &frame, &scene_box, &mut rng, options)?;
                let i = samples.len();
                samples.push(sample);
                if set == "train" {
                    train_scene_of.push((scene.clone(), i));
                } else {
                    splits.test.push(i);
                }
            }
        }
    }
    if samples.is_empty() {
        return Err(DataError::MissingFile {
            path: root.join("images/train"),
            field: "CVCS images (no frame found)".into(),
        });
    }
    // The last `val_count` training scenes (in name order) are the validation split.
    let mut train_scenes: Vec<String> = train_scene_of.iter().map(|(s, _)| s.clone()).collect();
    train_scenes.dedup();
    let k = options.val_count.min(train_scenes.len());
    let val_scenes = &train_scenes[train_scenes.len() - k..];
    for (s, i) in train_scene_of {
        if val_scenes.contains(&s) {
            splits.val.push(i)
        } else {
            splits.train.push(i)
        }
    }
    Ok(Dataset {
        name: "cvcs".into(),
        source: format!("CVCS layout at {}", root.display()),
        density: options.density,
        depth_prior: options.prior_kind,
        samples,
        splits,
    })
}

/// Where one scene of a CVCS set lives.
struct SceneDir {
    /// `images/<set>/<scene>`: a directory per frame, each with `jpgs/<camera>.jpg`.
    images: PathBuf,
    /// `labels/<set>/<scene>` of the label root: per frame, `json_paras/<camera>.json`.
    labels: PathBuf,
    /// The scene's name in the dataset, `<set>/<scene>`.
    name: String,
    /// `<set>/<scene>`, where the scene's depth priors are under the prior directory.
    prior_rel: PathBuf,
    /// The frames' ids start with it: `<set>-<scene>`.
    id_prefix: String,
}

/// One frame directory of a scene: its name and its cameras (the stems of its images).
struct FrameDir {
    name: String,
    cams: Vec<String>,
}

/// The scene's frames with their cameras, and the scene box around every labelled head of the
/// scene (read from each frame's first camera).
fn scan_scene(at: &SceneDir, options: &LoadOptions) -> Result<(Vec<FrameDir>, Aabb), DataError> {
    let mut frames = Vec::new();
    let mut all_heads = Vec::new();
    for name in subdirs(&at.images)? {
        let jpgs = at.images.join(&name).join("jpgs");
        let cams = file_stems(&jpgs, "jpg")?;
        let first = cams
            .first()
            .ok_or_else(|| DataError::MissingFile { path: jpgs, field: "camera images".into() })?;
        let path = at.labels.join(&name).join("json_paras").join(format!("{first}.json"));
        let info = parse_info(&read_json(&path)?, &path, options.cvcs_world_unit_m)?;
        all_heads.extend(info.iter().filter_map(|e| e.world));
        frames.push(FrameDir { name, cams });
    }
    let scene_box = derive_box(&all_heads, options, &at.labels)?;
    Ok((frames, scene_box))
}

/// The heads of one frame over its views: each labelled person once in world coordinates (by
/// the file's `idx`), and which of them some view sees in its image (they make the count).
#[derive(Default)]
struct FrameHeads {
    world: Vec<Point3<f64>>,
    index_of: BTreeMap<i64, usize>,
    seen: Vec<usize>,
}

impl FrameHeads {
    /// A view's observation of entry `e` (`None` without a pixel), with its pixel rescaled by
    /// `factor` to the loaded image of `camera`.
    fn observe(&mut self, e: &InfoEntry, factor: (f64, f64), camera: &Camera) -> Option<HeadObservation> {
        let k = e.world.map(|w| {
            *self.index_of.entry(e.idx).or_insert_with(|| {
                self.world.push(w);
                self.world.len() - 1
            })
        });
        let pixel = crate::loaders::rescale_pixel(e.pixel?, factor);
        let in_image = camera.contains_pixel(&pixel);
        if let (true, Some(k)) = (in_image, k) {
            self.seen.push(k);
        }
        Some(HeadObservation { world_index: k, pixel, in_image, occluded: None })
    }

    /// The world heads seen by some view, in index order.
    fn counted(&self) -> Vec<Point3<f64>> {
        let mut seen = self.seen.clone();
        seen.sort_unstable();
        seen.dedup();
        seen.iter().map(|&k| self.world[k]).collect()
    }
}

/// One frame: `views_per_item` of its cameras drawn with `rng` (all when it has fewer), each
/// with its image, prior and heads, assembled into a sample.
fn load_frame(
    at: &SceneDir,
    frame: &FrameDir,
    scene_box: &Aabb,
    rng: &mut ChaCha8Rng,
    options: &LoadOptions,
) -> Result<LabeledFrame, DataError> {
    let mut chosen: Vec<String> = if frame.cams.len() > options.views_per_item {
        frame.cams.choose_multiple(rng, options.views_per_item).cloned().collect()
    } else {
        frame.cams.clone()
    };
    chosen.sort();
    let mut heads = FrameHeads::default();
    let mut raw = Vec::with_capacity(chosen.len());
    for cam in &chosen {
        raw.push(load_view(at, &frame.name, cam, scene_box, &mut heads, options)?);
    }
    let counted = heads.counted();
    let time = frame.name.chars().filter(char::is_ascii_digit).collect::<String>().parse().unwrap_or(0);
    let meta = FrameMeta {
        id: format!("{}-{}", at.id_prefix, frame.name),
        scene: at.name.clone(),
        time_index: time,
        scene_box: *scene_box,
    };
    assemble(meta, raw, heads.world, &counted, &options.density)
}

/// Camera `cam` of frame `frame`: its calibration (checked against the scene box), image, prior
/// and head observations (added to the frame's `heads`).
fn load_view(
    at: &SceneDir,
    frame: &str,
    cam: &str,
    scene_box: &Aabb,
    heads: &mut FrameHeads,
    options: &LoadOptions,
) -> Result<RawView, DataError> {
    let json_path = at.labels.join(frame).join("json_paras").join(format!("{cam}.json"));
    let value = read_json(&json_path)?;
    let camera = calib::cvcs_json(&value, CVCS_SIZE.0, CVCS_SIZE.1, options.cvcs_world_unit_m, &json_path)
        .map_err(|e| DataError::geometry(&json_path, "camera", e))?;
    check_cameras(&[(cam.to_string(), camera.clone())], scene_box, &at.name, &json_path)?;
    let info = parse_info(&value, &json_path, options.cvcs_world_unit_m)?;
    let image_path = at.images.join(frame).join("jpgs").join(format!("{cam}.jpg"));
    let field = format!("{} frame {frame} camera {cam} image", at.name);
    let loaded = load_image(&image_path, &field, &camera, options)?;
    let hw = [loaded.camera.height as usize, loaded.camera.width as usize];
    let prior_rel = at.prior_rel.join(frame).join(cam);
    let prior = load_prior(options, &prior_rel, &format!("{field} depth prior"), hw)?;
    let observed = info.iter().filter_map(|e| heads.observe(e, loaded.factor, &loaded.camera)).collect();
    Ok(RawView { camera_id: cam.to_string(), loaded, prior, heads: observed })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::loaders::tests::write_jpeg;
    use nalgebra::{Rotation3, Vector3};
    use sslcounter_geometry::{Camera, Distortion, Intrinsics, Pose};

    /// Writes one frame of a scene: `cams` cameras around the heads, their json_paras and images.
    fn write_frame(root: &Path, set: &str, scene: &str, frame: &str, heads: &[Point3<f64>], cams: usize) {
        for c in 0..cams {
            let a = c as f64 * std::f64::consts::TAU / cams as f64;
            let eye = Point3::new(15.0 * a.cos(), 15.0 * a.sin(), 9.0);
            let pose = Pose::look_at(eye, Point3::new(0.0, 0.0, 0.0), Vector3::z()).unwrap();
            let k = Intrinsics::new(1100.0, 1100.0, 959.5, 539.5).unwrap();
            let cam = Camera::new(k, Distortion::None, pose, 1920, 1080).unwrap();
            let r = Rotation3::from_matrix_unchecked(*pose.rotation());
            let rvec = r.scaled_axis();
            let t = pose.translation();
            let info: Vec<serde_json::Value> = heads
                .iter()
                .enumerate()
                .map(|(i, h)| {
                    let pixel = cam
                        .project(h)
                        .ok()
                        .map(|p| serde_json::json!([p.y, p.x]))
                        .unwrap_or(serde_json::Value::Null);
                    serde_json::json!({"idx": 100 + i, "pixel": pixel, "world": [h.x, h.y, h.z]})
                })
                .collect();
            let json = serde_json::json!({
                "cameraMatrix": [[1100.0 / 1920.0, 0.0, 959.5 / 1920.0], [0.0, 1100.0 / 1080.0, 539.5 / 1080.0], [0.0, 0.0, 1.0]],
                "distCoeffs": [0.0, 0.0, 0.0, 0.0, 0.0],
                "rvec": [rvec.x, rvec.y, rvec.z],
                "tvec": [t.x, t.y, t.z],
                "image_info": info,
            });
            let jp = root
                .join("labels/set1")
                .join(set)
                .join(scene)
                .join(frame)
                .join("json_paras")
                .join(format!("cam{c}.json"));
            std::fs::create_dir_all(jp.parent().unwrap()).unwrap();
            std::fs::write(&jp, serde_json::to_string(&json).unwrap()).unwrap();
            write_jpeg(
                &root
                    .join("images")
                    .join(set)
                    .join(scene)
                    .join(frame)
                    .join("jpgs")
                    .join(format!("cam{c}.jpg")),
                192,
                108,
            );
        }
    }

    fn heads(n: usize, shift: f64) -> Vec<Point3<f64>> {
        (0..n)
            .map(|i| Point3::new(-4.0 + i as f64 * 1.3 + shift, (i as f64 * 0.7).sin() * 3.0, 1.7))
            .collect()
    }

    #[test]
    fn loads_a_cvcs_fixture_with_sampled_views() {
        let dir = tempfile::tempdir().unwrap();
        write_frame(dir.path(), "train", "scene_01", "0", &heads(6, 0.0), 7);
        write_frame(dir.path(), "train", "scene_01", "1", &heads(6, 0.3), 7);
        write_frame(dir.path(), "train", "scene_02", "0", &heads(5, 0.0), 6);
        write_frame(dir.path(), "val", "scene_05", "0", &heads(7, 0.0), 6);
        let options = LoadOptions { val_count: 1, seed: 3, ..LoadOptions::default() };
        let d = load_cvcs(dir.path(), &options).unwrap();
        d.validate().unwrap();
        assert_eq!(d.samples.len(), 4);
        assert_eq!((d.splits.train.len(), d.splits.val.len(), d.splits.test.len()), (2, 1, 1));
        for s in &d.samples {
            let (f, l) = (s.frame(), s.labels());
            assert_eq!(f.views.len(), 5);
            for (v, vl) in f.views.iter().zip(&l.views) {
                assert_eq!((v.camera.width, v.camera.height), (192, 108));
                let projected = l.heads_world.iter().filter(|h| v.camera.project(h).is_ok()).count();
                assert_eq!(vl.count, projected);
                assert!((vl.density.sum() - vl.count as f64).abs() < 1e-3);
            }
            let visible =
                l.heads_world.iter().filter(|h| f.views.iter().any(|v| v.camera.project(h).is_ok())).count();
            assert_eq!(l.scene_count, visible);
            assert!((l.volume_density.sum() - visible as f64).abs() < 1e-3);
        }
        // Same seed, same views.
        let again = load_cvcs(dir.path(), &options).unwrap();
        let ids = |d: &Dataset| {
            d.samples
                .iter()
                .map(|s| s.frame().views.iter().map(|v| v.camera_id.clone()).collect::<Vec<_>>())
                .collect::<Vec<_>>()
        };
        assert_eq!(ids(&d), ids(&again));
    }

    #[test]
    fn a_person_without_a_world_point_counts_in_views_only() {
        let dir = tempfile::tempdir().unwrap();
        write_frame(dir.path(), "train", "scene_01", "0", &heads(4, 0.0), 3);
        let frame = dir.path().join("labels/set1/train/scene_01/0/json_paras");
        for c in 0..3 {
            let jp = frame.join(format!("cam{c}.json"));
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&jp).unwrap()).unwrap();
            v["image_info"][0]["world"] = serde_json::Value::Null;
            std::fs::write(&jp, v.to_string()).unwrap();
        }
        let d = load_cvcs(dir.path(), &LoadOptions::default()).unwrap();
        let (f, l) = (d.samples[0].frame(), d.samples[0].labels());
        assert_eq!(l.heads_world, heads(4, 0.0)[1..].to_vec());
        let visible =
            l.heads_world.iter().filter(|h| f.views.iter().any(|v| v.camera.project(h).is_ok())).count();
        assert_eq!(l.scene_count, visible);
        let seen = f.views[0].camera.project(&heads(4, 0.0)[0]).is_ok();
        let first = &l.views[0].heads[0];
        assert_eq!((first.world_index, first.in_image), (None, seen));
        assert_eq!(l.views[0].count, l.views[0].heads.iter().filter(|h| h.in_image).count());
    }

    #[test]
    fn a_broken_camera_json_names_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        write_frame(dir.path(), "train", "scene_01", "0", &heads(4, 0.0), 3);
        let jp = dir.path().join("labels/set1/train/scene_01/0/json_paras/cam1.json");
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&jp).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("rvec");
        std::fs::write(&jp, v.to_string()).unwrap();
        let err = load_cvcs(dir.path(), &LoadOptions::default()).unwrap_err().to_string();
        assert!(err.contains("cam1.json") && err.contains("rvec"), "{err}");
    }
}
