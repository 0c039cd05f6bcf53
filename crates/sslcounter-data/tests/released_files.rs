//! The loaders on real released files: the readers must take the files as their authors
//! published them, not only files written from a description of the format.
//!
//! The files are not shipped with the project (their repositories carry no licence, or a
//! non-commercial one): `tests/released/README.md` names each file's origin and git blob id.
//! Put them in a directory with that layout and run
//! `SSLCOUNTER_RELEASED_FILES=DIR cargo test -p sslcounter-data --test released_files -- --ignored`;
//! without the variable the tests stop with an error saying so (they never pass silently).
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use sslcounter_data::loaders::citystreet::{read_bev_labels, write_example_layout, CAMERAS};
use sslcounter_data::{load_citystreet, LoadOptions};
use sslcounter_geometry::calib;

/// The directory holding the released files (`SSLCOUNTER_RELEASED_FILES`, laid out as
/// `tests/released/README.md` says).
fn fixtures() -> PathBuf {
    let dir = std::env::var_os("SSLCOUNTER_RELEASED_FILES").map(PathBuf::from).expect(
        "SSLCOUNTER_RELEASED_FILES is not set: these tests read released files that the project does not \
         ship (see crates/sslcounter-data/tests/released/README.md)",
    );
    assert!(dir.is_dir(), "SSLCOUNTER_RELEASED_FILES={}: not a directory", dir.display());
    dir
}

/// The two released CityStreet label files: (frame number, path, people in the file).
fn citystreet_labels() -> [(u32, PathBuf, usize); 2] {
    let dir = fixtures().join("citystreet/bev_labels");
    [(700, dir.join("frame_0700.json"), 46), (1394, dir.join("frame_1394.json"), 40)]
}

/// CountFormer's refined CityStreet labels as released: one head per person (item [0] of each
/// value), millimetres to metres with y negated (the 180-degree turn about x, label z kept as the
/// height), and, with the hard-coded calibration, nearly every head inside all three views.
#[test]
#[ignore = "needs the released files (SSLCOUNTER_RELEASED_FILES, see tests/released/README.md)"]
fn citystreet_released_refined_labels_read_one_head_per_person() {
    let cameras = calib::citystreet().unwrap();
    for (n, path, people) in citystreet_labels() {
        let heads = read_bev_labels(&path).unwrap();
        assert_eq!(heads.len(), people, "frame {n}");
        // Head heights as released: 1.09 m to 1.90 m above the ground.
        assert!(heads.iter().all(|h| (1.0..2.1).contains(&h.z)), "frame {n}: {heads:?}");
        for (cam, name) in cameras.iter().zip(CAMERAS) {
            let inside = heads.iter().filter(|h| cam.project(h).is_ok()).count();
            assert!(inside * 10 >= people * 9, "frame {n}: {inside} of {people} heads inside {name}");
        }
    }
    // Person "0" of frame 700, item [0]: [-16265.397733931293, -7996.506913968509, 1560.0001156846438].
    let heads = read_bev_labels(&citystreet_labels()[0].1).unwrap();
    let expected =
        Point3::new(-16265.397733931293 / 1000.0, 7996.506913968509 / 1000.0, 1560.0001156846438 / 1000.0);
    assert_eq!(heads[0], expected);
}

/// Writes VIA 2 head points per image file name.
fn write_via(path: &Path, files: &[(String, Vec<nalgebra::Point2<f64>>)]) {
    let mut obj = serde_json::Map::new();
    for (name, points) in files {
        let regions: Vec<serde_json::Value> = points
            .iter()
            .map(|p| serde_json::json!({"shape_attributes": {"name": "point", "cx": p.x, "cy": p.y}}))
            .collect();
        obj.insert(format!("{name}0"), serde_json::json!({"filename": name, "size": 0, "regions": regions}));
    }
    std::fs::write(path, serde_json::Value::Object(obj).to_string()).unwrap();
}

/// A CityStreet directory whose `labels/bev_labels/` holds the released files unchanged (images
/// and per-view points written here, as the dataset itself cannot be had) loads: the scene count
/// is the released file's people, the heads are the file's, the view counts the points inside
/// each view, and frame 700 trains while frame 1394 tests.
#[test]
#[ignore = "needs the released files (SSLCOUNTER_RELEASED_FILES, see tests/released/README.md)"]
fn citystreet_layout_with_released_labels_loads() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    write_example_layout(root, &[700, 1394], 338).unwrap();
    let cameras = calib::citystreet().unwrap();
    let mut via: Vec<Vec<(String, Vec<nalgebra::Point2<f64>>)>> = vec![Vec::new(); 3];
    let mut truth = Vec::new();
    for (n, path, _) in citystreet_labels() {
        std::fs::copy(&path, root.join(format!("labels/bev_labels/frame_{n:04}.json"))).unwrap();
        let heads = read_bev_labels(&path).unwrap();
        for (v, cam) in cameras.iter().enumerate() {
            let points = heads.iter().filter_map(|h| cam.project(h).ok()).collect();
            via[v].push((format!("frame_{n:04}.jpg"), points));
        }
        truth.push(heads);
    }
    for (v, files) in via.iter().enumerate() {
        write_via(&root.join(format!("labels/via_region_data_view{}.json", v + 1)), files);
    }
    let d = load_citystreet(root, &LoadOptions::default()).unwrap();
    d.validate().unwrap();
    assert_eq!((d.splits.train.clone(), d.splits.test.clone()), (vec![0], vec![1]));
    for (k, (s, heads)) in d.samples.iter().zip(&truth).enumerate() {
        let l = s.labels();
        assert_eq!(&l.heads_world, heads);
        assert_eq!(l.scene_count, heads.len());
        for (vl, points) in l.views.iter().zip(via.iter().map(|files| &files[k].1)) {
            assert_eq!(vl.count, points.len());
        }
    }
}

/// PETS2009's released Tsai calibration of View_001 (as MOTChallenge redistributes it).
fn pets_view_001() -> PathBuf {
    fixtures().join("pets2009/View_001.xml")
}

/// Rows `(left, top, width, height, x, y)` of the released ground truth of PETS09-S2L1
/// (frames 1 and 2): a box in View_001 pixels and the person's ground position in metres.
fn pets_ground_truth() -> Vec<[f64; 6]> {
    let text = std::fs::read_to_string(fixtures().join("pets2009/gt_frames_1_2.txt")).unwrap();
    text.lines()
        .map(|line| {
            let v: Vec<f64> = line.split(',').map(|x| x.trim().parse().unwrap()).collect();
            [v[2], v[3], v[4], v[5], v[7], v[8]]
        })
        .collect()
}

/// The released Tsai XML reads into a camera whose world is z up in metres (the camera stands
/// about 7 m above the ground) and which projects each person's released ground position to the
/// bottom centre of their released box: within 1 pixel of the point MOTChallenge's positions
/// were made from (the bottom centre less 1.5 pixels).
#[test]
#[ignore = "needs the released files (SSLCOUNTER_RELEASED_FILES, see tests/released/README.md)"]
fn pets2009_released_calibration_projects_ground_truth_feet_into_their_boxes() {
    let cam = calib::tsai_file(&pets_view_001(), 1e-3).unwrap();
    assert_eq!(cam.size(), (768, 576));
    let centre = cam.pose.centre();
    assert!((6.5..7.5).contains(&centre.z), "camera centre {centre}");
    let rows = pets_ground_truth();
    assert_eq!(rows.len(), 6);
    for [left, top, w, h, x, y] in rows {
        let p = cam.project(&Point3::new(x, y, 0.0)).unwrap();
        let expected = nalgebra::Point2::new(left + w / 2.0 - 1.5, top + h - 1.5);
        assert!((p - expected).norm() < 1.0, "feet at ({x}, {y}) project to {p}, box bottom {expected}");
        // z is up: a head 1.75 m above the feet lands near the top of the full-body box (people
        // differ in height, and the boxes are drawn by hand: within a quarter of the box).
        let head = cam.project(&Point3::new(x, y, 1.75)).unwrap();
        assert!((head.y - top).abs() < 0.25 * h, "head at {head}, box top {top}, height {h}");
    }
}

/// The PETS2009 loader with the released View_001 calibration: head points annotated where the
/// released ground positions' heads (at the loader's 1.75 m) fall in the image are lifted back
/// to those positions.
#[test]
#[ignore = "needs the released files (SSLCOUNTER_RELEASED_FILES, see tests/released/README.md)"]
fn pets2009_loader_reads_the_released_calibration() {
    use sslcounter_data::loaders::pets::{load_pets_views, TRAIN_SEQUENCES};
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let calibration = root.join("calibration/View_001.xml");
    std::fs::create_dir_all(calibration.parent().unwrap()).unwrap();
    std::fs::copy(pets_view_001(), &calibration).unwrap();
    let cam = calib::tsai_file(&calibration, 1e-3).unwrap();
    let seq = TRAIN_SEQUENCES[0];
    let frames: Vec<Vec<Point3<f64>>> = [&pets_ground_truth()[..3], &pets_ground_truth()[3..]]
        .iter()
        .map(|rows| rows.iter().map(|r| Point3::new(r[4], r[5], 1.75)).collect())
        .collect();
    let mut via = Vec::new();
    for (n, heads) in frames.iter().enumerate() {
        let image = root.join(seq).join("View_001").join(format!("frame_{n:04}.jpg"));
        std::fs::create_dir_all(image.parent().unwrap()).unwrap();
        image::RgbImage::from_pixel(192, 144, image::Rgb([90, 90, 90])).save(&image).unwrap();
        via.push((format!("frame_{n:04}.jpg"), heads.iter().map(|h| cam.project(h).unwrap()).collect()));
    }
    let labels = root.join("labels").join(seq).join("via_region_data_View_001.json");
    std::fs::create_dir_all(labels.parent().unwrap()).unwrap();
    write_via(&labels, &via);
    let d = load_pets_views(root, &["View_001"], &LoadOptions::default()).unwrap();
    d.validate().unwrap();
    assert_eq!(d.samples.len(), 2);
    for (s, heads) in d.samples.iter().zip(&frames) {
        let l = s.labels();
        assert_eq!((l.scene_count, l.views[0].count), (3, 3));
        for h in heads {
            assert!(l.heads_world.iter().any(|g| (g - h).norm() < 1e-6), "head {h} not recovered");
        }
    }
}
