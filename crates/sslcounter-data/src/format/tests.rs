//! Round trips and refusals of the on-disk format.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};

use super::*;
use crate::error::DataError;
use crate::npy;
use crate::prior::{DepthPriorKind, PriorSet};
use crate::sample::Dataset;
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
    // The configuration it came from is recorded beside the manifest, exactly.
    let recorded = std::fs::read_to_string(dir.path().join(super::GENERATOR)).unwrap();
    let recorded: serde_json::Value = serde_json::from_str(&recorded).unwrap();
    assert_eq!(recorded, serde_json::to_value(&cfg).unwrap());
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
    let w = PriorSetWriter::create(set_dir, PriorSetManifest::npy(DepthPriorKind::MetricDepth, "t")).unwrap();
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
    edit_manifest(dir.path(), |v| v["frames"][0]["views"][0]["image"] = format!("frames/../{rel}").into());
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
    assert!(msg.contains(&std::fs::canonicalize(&secret).unwrap().to_string_lossy().to_string()), "{msg}");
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
