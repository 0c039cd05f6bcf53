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
use sslcounter_geometry::calib;

use crate::error::DataError;
use crate::loaders::{
    assemble, check_cameras, derive_box, load_image, load_prior, read_json, FrameMeta, LoadOptions, RawView,
};
use crate::sample::{Dataset, HeadObservation, Splits};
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
            let scene_dir = img_set.join(&scene);
            let frames = subdirs(&scene_dir)?;
            // First pass: cameras of each frame and the scene's heads, for the scene box.
            let mut per_frame = Vec::with_capacity(frames.len());
            let mut all_heads = Vec::new();
            for frame in &frames {
                let cams = file_stems(&scene_dir.join(frame).join("jpgs"), "jpg")?;
                let json_dir = labels.join(set).join(&scene).join(frame).join("json_paras");
                let first = cams.first().ok_or_else(|| DataError::MissingFile {
                    path: scene_dir.join(frame).join("jpgs"),
                    field: "camera images".into(),
                })?;
                let path = json_dir.join(format!("{first}.json"));
                let info = parse_info(&read_json(&path)?, &path, options.cvcs_world_unit_m)?;
                all_heads.extend(info.iter().filter_map(|e| e.world));
                per_frame.push((frame.clone(), cams, json_dir));
            }
            let scene_name = format!("{set}/{scene}");
            let scene_box = derive_box(&all_heads, options, &labels.join(set).join(&scene))?;
            for (frame, cams, json_dir) in per_frame {
                let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(options.seed, item));
                item += 1;
                let mut chosen: Vec<String> = if cams.len() > options.views_per_item {
                    cams.choose_multiple(&mut rng, options.views_per_item).cloned().collect()
                } else {
                    cams.clone()
                };
                chosen.sort();
                let mut heads_world: Vec<Point3<f64>> = Vec::new();
                let mut index_of: BTreeMap<i64, usize> = BTreeMap::new();
                let mut raw = Vec::with_capacity(chosen.len());
                let mut seen = Vec::new();
                for cam in &chosen {
                    let json_path = json_dir.join(format!("{cam}.json"));
                    let value = read_json(&json_path)?;
                    let camera = calib::cvcs_json(
                        &value,
                        CVCS_SIZE.0,
                        CVCS_SIZE.1,
                        options.cvcs_world_unit_m,
                        &json_path,
                    )
                    .map_err(|e| DataError::geometry(&json_path, "camera", e))?;
                    check_cameras(&[(cam.clone(), camera.clone())], &scene_box, &scene_name, &json_path)?;
                    let info = parse_info(&value, &json_path, options.cvcs_world_unit_m)?;
                    let image_path = root
                        .join("images")
                        .join(set)
                        .join(&scene)
                        .join(&frame)
                        .join("jpgs")
                        .join(format!("{cam}.jpg"));
                    let field = format!("{scene_name} frame {frame} camera {cam} image");
                    let loaded = load_image(&image_path, &field, &camera, options)?;
                    let hw = [loaded.camera.height as usize, loaded.camera.width as usize];
                    let prior_rel = Path::new(set).join(&scene).join(&frame).join(cam);
                    let prior = load_prior(options, &prior_rel, &format!("{field} depth prior"), hw)?;
                    let mut heads = Vec::new();
                    for e in &info {
                        let k = e.world.map(|w| {
                            *index_of.entry(e.idx).or_insert_with(|| {
                                heads_world.push(w);
                                heads_world.len() - 1
                            })
                        });
                        if let Some(p) = e.pixel {
                            let pixel = crate::loaders::rescale_pixel(p, loaded.factor);
                            let in_image = loaded.camera.contains_pixel(&pixel);
                            if let (true, Some(k)) = (in_image, k) {
                                seen.push(k);
                            }
                            heads.push(HeadObservation { world_index: k, pixel, in_image, occluded: None });
                        }
                    }
                    raw.push(RawView { camera_id: cam.clone(), loaded, prior, heads });
                }
                seen.sort_unstable();
                seen.dedup();
                let counted: Vec<Point3<f64>> = seen.iter().map(|&k| heads_world[k]).collect();
                let id = format!("{set}-{scene}-{frame}");
                let time =
                    frame.chars().filter(char::is_ascii_digit).collect::<String>().parse().unwrap_or(0);
                let sample = assemble(
                    FrameMeta { id, scene: scene_name.clone(), time_index: time, scene_box },
                    raw,
                    heads_world,
                    &counted,
                    &options.density,
                )?;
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
