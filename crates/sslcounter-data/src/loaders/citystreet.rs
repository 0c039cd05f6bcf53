//! CityStreet (Zhang and Chan, CVPR 2019) in the layout its peer loaders read.
//!
//! ```text
//! ROOT/
//!   image_frames/camera1/frame_0636.jpg ... (also camera3/, camera4/)
//!   labels/via_region_data_view1.json        per-view head points (view1 = camera1,
//!   labels/via_region_data_view2.json         view2 = camera3, view3 = camera4), VIA format,
//!   labels/via_region_data_view3.json         pixels of the 2704 x 1520 calibration
//!   labels/bev_labels/frame_0636.json        refined 3D heads (CountFormer's release), mm
//! PRIORS/camera1/frame_0636.npy (or .png)    optional depth priors (LoadOptions::prior_dir)
//! ```
//! The refined label files are read as CountFormer released them
//! (`misc/refined_labels/citystreet/bev_labels/` of its repository): `{"0": [[x, y, z], [x2, y2,
//! 1560], a, b, c], "1": ...}`, one entry per person whose first item is the head point; only
//! that item is used (see [`read_bev_labels`]). Two released files are the subject of
//! `tests/released_files.rs` (not shipped: the release has no licence; origin and blob ids in
//! `crates/sslcounter-data/tests/released/README.md`).
//!
//! Cameras are the hard-coded calibration of [`sslcounter_geometry::calib::citystreet`]
//! (2704 x 1520; images stored smaller with the same aspect ratio are accepted). World points
//! of the label files `(x, y, z)` in millimetres (z = height, positive) map to this project's
//! z-up metric frame as `(x, -y, z) / 1000`, the inverse of the 180-degree rotation about x
//! applied to the calibration (the label's z negated first, as CountFormer does).
//!
//! Splits: frames up to 1234 are training frames (636..1234 step 2 in the benchmark), later
//! ones test frames (1236..1634); the last [`LoadOptions::val_count`] training frames become
//! the validation split. The scene count is the number of refined 3D heads inside the scene
//! box; view counts are the VIA points inside each image.

use std::path::Path;

use nalgebra::Point3;
use sslcounter_geometry::calib;

use crate::error::DataError;
use crate::loaders::{
    assemble, check_cameras, create_parent, derive_box, load_image, load_prior, observations, read_json,
    read_via, via_entry, write_text, FrameMeta, LoadOptions, RawView,
};
use crate::sample::{Dataset, Splits};

use super::hold_out_validation;

/// Camera directory names, in view order.
pub const CAMERAS: [&str; 3] = ["camera1", "camera3", "camera4"];
/// Last frame number of the training range.
pub const LAST_TRAIN_FRAME: u32 = 1234;

/// Parses a refined bird's-eye label file into project-frame head points (metres, z up).
///
/// The file is CountFormer's release: an object `{"<person id>": value, ...}` whose value is a
/// list with the head point `[x, y, z]` (millimetres, z = head height, positive) as its first
/// item, followed by items this loader does not use (a second point at z = 1560 and three
/// integers). A value that is a bare `[x, y, z]` is accepted too, and so is a top-level list of
/// values instead of an object. Heads are returned in the file's key order (keys sorted as
/// strings). Errors name the file and the person's key (`12[0]` for item 0 of person `"12"`).
pub fn read_bev_labels(path: &Path) -> Result<Vec<Point3<f64>>, DataError> {
    let value = read_json(path)?;
    parse_bev_labels(&value, path)
}

/// The heads of a parsed refined label file (see [`read_bev_labels`]); `path` names the file in
/// errors.
pub fn parse_bev_labels(value: &serde_json::Value, path: &Path) -> Result<Vec<Point3<f64>>, DataError> {
    let raw: Vec<(String, &serde_json::Value)> = match value {
        serde_json::Value::Object(o) => o.iter().map(|(k, v)| (k.clone(), v)).collect(),
        serde_json::Value::Array(a) => a.iter().enumerate().map(|(i, v)| (format!("[{i}]"), v)).collect(),
        _ => {
            return Err(DataError::invalid(
                path,
                "(top level)",
                "expected an object {id: [[x, y, z], ...]} of head points",
            ))
        }
    };
    let mut heads = Vec::with_capacity(raw.len());
    for (key, v) in raw {
        let items = v
            .as_array()
            .ok_or_else(|| DataError::invalid(path, key.as_str(), "expected a list [[x, y, z], ...]"))?;
        // As released: the head point is the first item; a bare [x, y, z] is the head itself.
        let (field, head) = match items.first() {
            Some(first @ serde_json::Value::Array(_)) => (format!("{key}[0]"), first),
            _ => (key, v),
        };
        heads.push(head_point(path, &field, head)?);
    }
    Ok(heads)
}

/// One head point `[x, y, z]` in millimetres (z = height) as a project-frame point in metres.
fn head_point(path: &Path, field: &str, v: &serde_json::Value) -> Result<Point3<f64>, DataError> {
    let a = v.as_array().filter(|a| a.len() == 3).ok_or_else(|| {
        DataError::invalid(path, field, format!("expected a head point [x, y, z], got {v}"))
    })?;
    let n: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).filter(|x| x.is_finite()).collect();
    if n.len() != 3 {
        return Err(DataError::invalid(path, field, format!("expected three finite numbers, got {v}")));
    }
    Ok(Point3::new(n[0] / 1000.0, -n[1] / 1000.0, n[2] / 1000.0))
}

/// Frame numbers found as `frame_NNNN.jpg` in a directory, sorted.
pub(crate) fn frame_numbers(dir: &Path, prefix: &str, ext: &str) -> Result<Vec<u32>, DataError> {
    if !dir.is_dir() {
        return Err(DataError::MissingFile { path: dir.to_path_buf(), field: "image directory".into() });
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().to_string();
        if let Some(num) = name.strip_prefix(prefix).and_then(|r| r.strip_suffix(ext)) {
            if let Ok(n) = num.parse::<u32>() {
                out.push(n);
            }
        }
    }
    out.sort_unstable();
    Ok(out)
}

/// Loads CityStreet from `root` (see the module docs for the layout).
pub fn load_citystreet(root: &Path, options: &LoadOptions) -> Result<Dataset, DataError> {
    options.validate()?;
    let calib_cams = calib::citystreet().map_err(|e| DataError::geometry(root, "calibration", e))?;
    let cameras: Vec<(String, _)> = CAMERAS.iter().map(|c| c.to_string()).zip(calib_cams).collect();
    let frames = frame_numbers(&root.join("image_frames").join(CAMERAS[0]), "frame_", ".jpg")?;
    if frames.is_empty() {
        return Err(DataError::MissingFile {
            path: root.join("image_frames/camera1/frame_NNNN.jpg"),
            field: "frames".into(),
        });
    }
    let via: Vec<_> = (1..=3)
        .map(|v| read_via(&root.join("labels").join(format!("via_region_data_view{v}.json"))))
        .collect::<Result<_, _>>()?;
    let heads: Vec<Vec<Point3<f64>>> = frames
        .iter()
        .map(|n| read_bev_labels(&root.join("labels/bev_labels").join(format!("frame_{n:04}.json"))))
        .collect::<Result<_, _>>()?;
    let all: Vec<Point3<f64>> = heads.iter().flatten().copied().collect();
    let scene_box = derive_box(&all, options, &root.join("labels/bev_labels"))?;
    check_cameras(&cameras, &scene_box, "citystreet", root)?;
    let mut samples = Vec::with_capacity(frames.len());
    let mut splits = Splits::default();
    for (fi, (&n, heads)) in frames.iter().zip(heads).enumerate() {
        let name = format!("frame_{n:04}.jpg");
        let mut raw = Vec::with_capacity(3);
        for (vi, (cam_id, camera)) in cameras.iter().enumerate() {
            let path = root.join("image_frames").join(cam_id).join(&name);
            let field = format!("frame {n} {cam_id} image");
            if !path.exists() {
                return Err(DataError::MissingFile { path, field });
            }
            let loaded = load_image(&path, &field, camera, options)?;
            let via_path = root.join("labels").join(format!("via_region_data_view{}.json", vi + 1));
            let points = via[vi].get(&name).ok_or_else(|| {
                DataError::invalid(&via_path, name.as_str(), "no annotation entry for this frame")
            })?;
            let hw = [loaded.camera.height as usize, loaded.camera.width as usize];
            let prior = load_prior(
                options,
                &Path::new(cam_id).join(format!("frame_{n:04}")),
                &format!("frame {n} {cam_id} depth prior"),
                hw,
            )?;
            let heads_obs = observations(points, &loaded, |_| None);
            raw.push(RawView { camera_id: cam_id.clone(), loaded, prior, heads: heads_obs });
        }
        let sample = assemble(
            FrameMeta { id: format!("frame_{n:04}"), scene: "citystreet".into(), time_index: n, scene_box },
            raw,
            heads.clone(),
            &heads,
            &options.density,
        )?;
        samples.push(sample);
        if n <= LAST_TRAIN_FRAME {
            splits.train.push(fi)
        } else {
            splits.test.push(fi)
        }
    }
    hold_out_validation(&mut splits, options.val_count);
    Ok(Dataset {
        name: "citystreet".into(),
        source: format!("CityStreet layout at {}", root.display()),
        density: options.density,
        depth_prior: options.prior_kind,
        samples,
        splits,
    })
}

/// Writes a small directory in CityStreet's released layout: grey JPEG images of `width` x
/// `width * 1520 / 2704` pixels for `camera1`, `camera3` and `camera4`, per-view VIA head points
/// and refined bird's-eye labels (millimetres, in the released form) of four heads per frame on
/// the 1.7 m plane, for the frame numbers `frames` (up to [`LAST_TRAIN_FRAME`] training, later
/// ones test).
///
/// A stand-in for the real dataset, to try [`load_citystreet`] and `sslcounter import` end to
/// end without it; it holds no crowd. Returns each frame's heads in the project frame (metres,
/// z up), as the loader should read them back.
pub fn write_example_layout(
    root: &Path,
    frames: &[u32],
    width: u32,
) -> Result<Vec<Vec<Point3<f64>>>, DataError> {
    let cams = calib::citystreet().map_err(|e| DataError::geometry(root, "calibration", e))?;
    let height = ((f64::from(width) * 1520.0 / 2704.0).round() as u32).max(1);
    let image = image::RgbImage::from_pixel(width.max(1), height, image::Rgb([120, 130, 140]));
    let mut truth = Vec::with_capacity(frames.len());
    let mut via: Vec<serde_json::Map<String, serde_json::Value>> = vec![serde_json::Map::new(); 3];
    for (k, &n) in frames.iter().enumerate() {
        // Heads on the 1.7 m plane under a few pixels of camera1 (calibration pixels).
        let pixels =
            [(900.0, 700.0), (1400.0, 900.0), (1800.0, 1100.0), (1200.0 + 100.0 * (k % 5) as f64, 1300.0)];
        let mut heads = Vec::with_capacity(pixels.len());
        for (u, v) in pixels {
            let ray = cams[0].pixel_to_ray(nalgebra::Point2::new(u, v));
            heads.push(ray.at((1.7 - ray.origin.z) / ray.direction.z));
        }
        let bev: serde_json::Map<String, serde_json::Value> = heads
            .iter()
            .enumerate()
            .map(|(i, h)| {
                // As released: the head point first, then a point at z = 1560 and three integers.
                let (x, y) = (h.x * 1000.0, -h.y * 1000.0);
                (i.to_string(), serde_json::json!([[x, y, h.z * 1000.0], [x, y, 1560.0], 0, 3, 3]))
            })
            .collect();
        write_text(
            &root.join(format!("labels/bev_labels/frame_{n:04}.json")),
            serde_json::Value::Object(bev).to_string(),
        )?;
        for (v, cam) in cams.iter().enumerate() {
            let path = root.join(format!("image_frames/{}/frame_{n:04}.jpg", CAMERAS[v]));
            create_parent(&path)?;
            image
                .save(&path)
                .map_err(|e| DataError::invalid(&path, "image", format!("cannot write JPEG: {e}")))?;
            let points: Vec<_> = heads.iter().filter_map(|h| cam.project(h).ok()).collect();
            let (key, entry) = via_entry(&format!("frame_{n:04}.jpg"), 0, &points);
            via[v].insert(key, entry);
        }
        truth.push(heads);
    }
    for (v, files) in via.into_iter().enumerate() {
        write_text(
            &root.join(format!("labels/via_region_data_view{}.json", v + 1)),
            serde_json::Value::Object(files).to_string(),
        )?;
    }
    Ok(truth)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::loaders::tests::write_jpeg;

    /// Builds a two-frame CityStreet fixture with images at a quarter of the calibration size;
    /// returns the true heads of each frame (project frame).
    fn fixture(root: &Path, with_priors: Option<&Path>) -> Vec<Vec<Point3<f64>>> {
        let frames = [636u32, 1236];
        let truth = write_example_layout(root, &frames, 676).unwrap();
        if let Some(pd) = with_priors {
            for n in frames {
                for cam in CAMERAS {
                    let p = pd.join(cam).join(format!("frame_{n:04}.npy"));
                    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
                    crate::npy::write_f32(&p, &[10, 20], &[0.5; 200]).unwrap();
                }
            }
        }
        truth
    }

    #[test]
    fn loads_a_citystreet_fixture() {
        let dir = tempfile::tempdir().unwrap();
        let priors = dir.path().join("priors");
        let truth = fixture(dir.path(), Some(&priors));
        let options = LoadOptions { scale: 0.25, prior_dir: Some(priors), ..LoadOptions::default() };
        let d = load_citystreet(dir.path(), &options).unwrap();
        d.validate().unwrap();
        assert_eq!(d.samples.len(), 2);
        assert_eq!((d.splits.train.clone(), d.splits.test.clone()), (vec![0], vec![1]));
        for (s, heads) in d.samples.iter().zip(&truth) {
            let (f, l) = (s.frame(), s.labels());
            for (a, b) in l.heads_world.iter().zip(heads) {
                assert!((a - b).norm() < 1e-9);
            }
            assert_eq!(l.scene_count, heads.len());
            assert!((l.volume_density.sum() - heads.len() as f64).abs() < 1e-3);
            for (v, vl) in f.views.iter().zip(&l.views) {
                assert_eq!((v.camera.width, v.camera.height), (169, 95));
                // Annotations, rescaled, agree with projecting the true heads with the rescaled camera.
                let projected = heads.iter().filter(|h| v.camera.project(h).is_ok()).count();
                assert_eq!(vl.count, projected);
                assert!(vl.count > 0);
                assert!((vl.density.sum() - vl.count as f64).abs() < 1e-3);
                assert_eq!(v.depth_prior.as_ref().unwrap().shape(), [95, 169]);
            }
        }
    }

    #[test]
    fn width_resizes_whatever_the_stored_resolution() {
        let dir = tempfile::tempdir().unwrap();
        fixture(dir.path(), None);
        let options = LoadOptions { width: Some(160), scale: 0.5, ..LoadOptions::default() };
        let d = load_citystreet(dir.path(), &options).unwrap();
        for s in &d.samples {
            for v in &s.frame().views {
                // 1520 / 2704 of 160 pixels, rounded; `scale` is ignored.
                assert_eq!((v.camera.width, v.camera.height, v.image.width), (160, 90, 160));
            }
        }
        let err = load_citystreet(dir.path(), &LoadOptions { width: Some(0), ..LoadOptions::default() })
            .unwrap_err();
        assert!(err.to_string().contains("width"), "{err}");
    }

    #[test]
    fn missing_labels_and_priors_are_named() {
        let dir = tempfile::tempdir().unwrap();
        fixture(dir.path(), None);
        let options =
            LoadOptions { prior_dir: Some(dir.path().join("nope")), scale: 0.25, ..LoadOptions::default() };
        let err = load_citystreet(dir.path(), &options).unwrap_err();
        assert!(
            matches!(err, DataError::MissingFile { .. }) && err.to_string().contains("depth prior"),
            "{err}"
        );
        std::fs::remove_file(dir.path().join("labels/bev_labels/frame_1236.json")).unwrap();
        let err = load_citystreet(dir.path(), &LoadOptions::default()).unwrap_err();
        assert!(err.to_string().contains("frame_1236.json"), "{err}");
    }

    #[test]
    fn refined_labels_read_the_head_item_and_accept_bare_points() {
        let p = Path::new("frame_0636.json");
        // The released form: the head first, then a point at z = 1560 and three integers.
        let released = serde_json::json!({
            "0": [[-11239.5, 5922.5, 1397.5], [-10781.5, 5016.5, 1560], 77, 3, 3],
            "1": [1000.0, -2000.0, 1700.0],
        });
        let heads = parse_bev_labels(&released, p).unwrap();
        assert_eq!(heads, vec![Point3::new(-11.2395, -5.9225, 1.3975), Point3::new(1.0, 2.0, 1.7)]);
        // A top-level list of values reads too.
        let list = serde_json::json!([[[1.0, 2.0, 3.0], 5], [4.0, 5.0, 6.0]]);
        assert_eq!(parse_bev_labels(&list, p).unwrap().len(), 2);
        // Errors name the file and the person's item.
        for (bad, needle) in [
            (serde_json::json!({"7": [[1.0, 2.0], [1.0, 2.0, 1560], 1, 2, 3]}), "frame_0636.json: 7[0]"),
            (serde_json::json!({"8": [["a", 2.0, 3.0]]}), "8[0]: expected three finite numbers"),
            (serde_json::json!({"9": 5}), "9: expected a list"),
            (serde_json::json!({"3": [1.0, 2.0]}), "3: expected a head point"),
            (serde_json::json!("heads"), "(top level)"),
        ] {
            let err = parse_bev_labels(&bad, p).unwrap_err().to_string();
            assert!(err.contains(needle), "{err} lacks {needle}");
        }
    }

    #[test]
    fn images_of_another_aspect_ratio_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        fixture(dir.path(), None);
        write_jpeg(&dir.path().join("image_frames/camera3/frame_0636.jpg"), 600, 600);
        let err = load_citystreet(dir.path(), &LoadOptions::default()).unwrap_err();
        assert!(matches!(err, DataError::WrongImageSize { .. }), "{err}");
    }
}
