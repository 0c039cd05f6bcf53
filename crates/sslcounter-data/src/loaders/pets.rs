//! PETS2009 (S1/S2 crowd sequences) in the layout used by the multi-view counting peers.
//!
//! ```text
//! ROOT/
//!   calibration/View_001.xml ...                      Tsai XML per view (world in mm)
//!   S1/L1/Time_13-57/View_001/frame_0000.jpg ...      images per sequence and view
//!   labels/S1/L1/Time_13-57/via_region_data_View_001.json   per-view VIA head points
//! PRIORS/S1/L1/Time_13-57/View_001/frame_0000.npy (or .png)   optional depth priors
//! ```
//! The benchmark's training sequences are [`TRAIN_SEQUENCES`] and its test sequences
//! [`TEST_SEQUENCES`]; the sequences present under `ROOT` are loaded (at least one must be).
//! The last [`LoadOptions::val_count`] training frames (in sequence and time order) become the
//! validation split.
//!
//! The calibration files are PETS 2009's own Tsai XML (`<Geometry>`, `<Intrinsic>`,
//! `<Extrinsic>`, millimetres, world z up), read by [`sslcounter_geometry::calib::tsai_file`].
//! A released one (View_001, as MOTChallenge redistributes it with PETS09-S2L1) is the subject
//! of `tests/released_files.rs` (not shipped: CC BY-NC-SA; origin in
//! `crates/sslcounter-data/tests/released/README.md`): with it, the released ground
//! positions project to the bottom centres of their released boxes within a pixel. No released
//! per-view VIA head annotation of PETS2009 could be had (no public repository holds one), so
//! the label side is tested on files written from the format's description.
//!
//! PETS2009's annotations are image points only, so 3D heads are **derived**: each annotated
//! head pixel is back-projected to the plane `z = head_height_m` (1.75 m by default) and the
//! points of different views within `merge_radius_m` of each other are merged (greedily, at most
//! one point per view per head) into one head at their mean. The scene count is the number of
//! merged heads inside the scene box; view counts are each view's annotated points inside its
//! image.

use std::path::Path;

use nalgebra::{Point2, Point3};
use sslcounter_geometry::{calib, Aabb, Camera};

use crate::error::DataError;
use crate::loaders::citystreet::frame_numbers;
use crate::loaders::{
    assemble, check_cameras, derive_box, load_image, load_prior, observations, read_via, FrameMeta,
    LoadOptions, RawView,
};
use crate::sample::{Dataset, LabeledFrame, Splits};

use super::hold_out_validation;

/// The benchmark's training sequences.
pub const TRAIN_SEQUENCES: [&str; 4] =
    ["S1/L3/Time_14-17", "S1/L3/Time_14-33", "S2/L2/Time_14-55", "S2/L3/Time_14-41"];
/// The benchmark's test sequences.
pub const TEST_SEQUENCES: [&str; 4] =
    ["S1/L1/Time_13-57", "S1/L1/Time_13-59", "S1/L2/Time_14-06", "S1/L2/Time_14-31"];
/// The views the peers use.
pub const VIEWS: [&str; 3] = ["View_001", "View_002", "View_003"];

/// Back-projects annotated pixels (calibration pixels, one list per view) to the plane
/// `z = height` and merges them into heads. Returns the heads and, per view, the head index of
/// each annotated point (`None` when its ray does not reach the plane).
pub fn fuse_heads(
    cameras: &[Camera],
    points: &[Vec<Point2<f64>>],
    height: f64,
    radius: f64,
) -> (Vec<Point3<f64>>, Vec<Vec<Option<usize>>>) {
    let mut clusters: Vec<(Point3<f64>, Vec<usize>, usize)> = Vec::new(); // (sum, views, n)
    let mut assignment: Vec<Vec<Option<usize>>> = points.iter().map(|p| vec![None; p.len()]).collect();
    for (v, (cam, pts)) in cameras.iter().zip(points).enumerate() {
        for (i, px) in pts.iter().enumerate() {
            let ray = cam.pixel_to_ray(*px);
            if ray.direction.z.abs() < 1e-12 {
                continue;
            }
            let t = (height - ray.origin.z) / ray.direction.z;
            if t <= 0.0 {
                continue;
            }
            let p = ray.at(t);
            let best = clusters
                .iter()
                .enumerate()
                .filter(|(_, (_, views, _))| !views.contains(&v))
                .map(|(k, (sum, _, n))| (k, (p - sum / *n as f64).norm()))
                .filter(|(_, d)| *d <= radius)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let k = match best {
                Some((k, _)) => {
                    let c = &mut clusters[k];
                    c.0 += p.coords;
                    c.1.push(v);
                    c.2 += 1;
                    k
                }
                None => {
                    clusters.push((p, vec![v], 1));
                    clusters.len() - 1
                }
            };
            assignment[v][i] = Some(k);
        }
    }
    let heads = clusters.iter().map(|(sum, _, n)| Point3::from(sum.coords / *n as f64)).collect();
    (heads, assignment)
}

/// Loads PETS2009 from `root` with the peers' three views (see the module docs).
pub fn load_pets(root: &Path, options: &LoadOptions) -> Result<Dataset, DataError> {
    load_pets_views(root, &VIEWS, options)
}

/// Loads PETS2009 from `root` with the given views (e.g. `["View_001", "View_005"]`).
pub fn load_pets_views(root: &Path, views: &[&str], options: &LoadOptions) -> Result<Dataset, DataError> {
    options.validate()?;
    let cameras = pets_cameras(root, views)?;
    let plain: Vec<Camera> = cameras.iter().map(|(_, c)| c.clone()).collect();
    // First pass: annotations and fused heads of every frame, for the scene box.
    let mut planned = Vec::new();
    for (seq, train) in pets_sequences(root)? {
        planned.extend(plan_sequence(root, seq, train, views, &plain, options)?);
    }
    let all: Vec<Point3<f64>> = planned.iter().flat_map(|p| p.heads.iter().copied()).collect();
    let scene_box = derive_box(&all, options, &root.join("labels"))?;
    check_cameras(&cameras, &scene_box, "pets2009", &root.join("calibration"))?;
    // Second pass: images, priors and labels.
    let mut samples = Vec::with_capacity(planned.len());
    let mut splits = Splits::default();
    for (fi, p) in planned.into_iter().enumerate() {
        samples.push(load_planned(root, &p, &cameras, scene_box, options)?);
        if p.train {
            splits.train.push(fi)
        } else {
            splits.test.push(fi)
        }
    }
    hold_out_validation(&mut splits, options.val_count);
    Ok(Dataset {
        name: "pets2009".into(),
        source: format!("PETS2009 layout at {}", root.display()),
        density: options.density,
        depth_prior: options.prior_kind,
        samples,
        splits,
    })
}

/// The views' calibrated cameras, `(view name, camera)`, from `calibration/<view>.xml`.
fn pets_cameras(root: &Path, views: &[&str]) -> Result<Vec<(String, Camera)>, DataError> {
    views
        .iter()
        .map(|v| {
            let path = root.join("calibration").join(format!("{v}.xml"));
            if !path.exists() {
                return Err(DataError::MissingFile { path, field: format!("{v} calibration") });
            }
            let cam =
                calib::tsai_file(&path, 1e-3).map_err(|e| DataError::geometry(&path, "calibration", e))?;
            Ok((v.to_string(), cam))
        })
        .collect()
}

/// The training and test sequences present under `root`, `(sequence, is training)`.
fn pets_sequences(root: &Path) -> Result<Vec<(&'static str, bool)>, DataError> {
    let sequences: Vec<(&str, bool)> = TRAIN_SEQUENCES
        .iter()
        .map(|s| (*s, true))
        .chain(TEST_SEQUENCES.iter().map(|s| (*s, false)))
        .filter(|(s, _)| root.join(s).is_dir())
        .collect();
    if sequences.is_empty() {
        return Err(DataError::MissingFile {
            path: root.join(TRAIN_SEQUENCES[0]),
            field: "PETS2009 sequences (none found)".into(),
        });
    }
    Ok(sequences)
}

/// A frame's annotations and fused heads, before its images are read.
struct Planned {
    seq: String,
    train: bool,
    n: u32,
    /// Annotated head pixels per view.
    points: Vec<Vec<Point2<f64>>>,
    /// Fused 3D heads.
    heads: Vec<Point3<f64>>,
    /// Per view and annotation, the fused head it belongs to.
    assign: Vec<Vec<Option<usize>>>,
}

/// Every frame of sequence `seq`: its per-view annotations and their fused heads.
fn plan_sequence(
    root: &Path,
    seq: &str,
    train: bool,
    views: &[&str],
    cameras: &[Camera],
    options: &LoadOptions,
) -> Result<Vec<Planned>, DataError> {
    let frames = frame_numbers(&root.join(seq).join(views[0]), "frame_", ".jpg")?;
    let via_path = |v: &str| root.join("labels").join(seq).join(format!("via_region_data_{v}.json"));
    let via: Vec<_> = views.iter().map(|v| read_via(&via_path(v))).collect::<Result<_, _>>()?;
    frames
        .into_iter()
        .map(|n| {
            let name = format!("frame_{n:04}.jpg");
            let points = views
                .iter()
                .zip(&via)
                .map(|(v, annotations)| {
                    annotations.get(&name).cloned().ok_or_else(|| {
                        DataError::invalid(via_path(v), name.as_str(), "no annotation entry for this frame")
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let (heads, assign) = fuse_heads(cameras, &points, options.head_height_m, options.merge_radius_m);
            Ok(Planned { seq: seq.to_string(), train, n, points, heads, assign })
        })
        .collect()
}

/// Reads a planned frame's images and priors and assembles the sample.
fn load_planned(
    root: &Path,
    p: &Planned,
    cameras: &[(String, Camera)],
    scene_box: Aabb,
    options: &LoadOptions,
) -> Result<LabeledFrame, DataError> {
    let mut raw = Vec::with_capacity(cameras.len());
    for (vi, (cam_id, camera)) in cameras.iter().enumerate() {
        let rel = Path::new(&p.seq).join(cam_id).join(format!("frame_{:04}", p.n));
        let path = root.join(&rel).with_extension("jpg");
        let field = format!("{} frame {} {cam_id} image", p.seq, p.n);
        if !path.exists() {
            return Err(DataError::MissingFile { path, field });
        }
        let loaded = load_image(&path, &field, camera, options)?;
        let hw = [loaded.camera.height as usize, loaded.camera.width as usize];
        let prior = load_prior(options, &rel, &format!("{} frame {} {cam_id} depth prior", p.seq, p.n), hw)?;
        let assign = &p.assign[vi];
        let heads = observations(&p.points[vi], &loaded, |i| assign[i]);
        raw.push(RawView { camera_id: cam_id.clone(), loaded, prior, heads });
    }
    let id = format!("{}-{:04}", p.seq.replace('/', "_"), p.n);
    assemble(
        FrameMeta { id, scene: "pets2009".into(), time_index: p.n, scene_box },
        raw,
        p.heads.clone(),
        &p.heads,
        &options.density,
    )
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::loaders::tests::{write_jpeg, write_via};

    /// Tsai XML close to PETS2009's View_001, with a rotation tweak per view.
    fn xml(rz: f64, tx: f64) -> String {
        format!(
            r#"<?xml version="1.0" encoding="UTF-8" standalone="no" ?>
<Camera name="v">
  <Geometry width="768" height="576" ncx="576" nfx="576" dx="0.00807" dy="0.00806" dpx="0.00807" dpy="0.00806"/>
  <Intrinsic focal="5.56" kappa1="0.005" cx="324.36" cy="282.73" sx="1.0"/>
  <Extrinsic tx="{tx}" ty="26.51" tz="17636.97" rx="1.90" ry="-0.52" rz="{rz}"/>
</Camera>"#
        )
    }

    fn fixture(root: &Path) -> Vec<Vec<Point3<f64>>> {
        let mut cams = Vec::new();
        for (v, (rz, tx)) in VIEWS.iter().zip([(-2.15, -4.54), (-2.12, -4.54), (-2.15, 495.0)]) {
            let p = root.join("calibration").join(format!("{v}.xml"));
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, xml(rz, tx)).unwrap();
            cams.push(calib::tsai_file(&p, 1e-3).unwrap());
        }
        let mut truth = Vec::new();
        for (seq, frames) in [(TRAIN_SEQUENCES[0], vec![0u32, 1]), (TEST_SEQUENCES[1], vec![5])] {
            let mut via: Vec<Vec<(String, Vec<Point2<f64>>)>> = vec![vec![], vec![], vec![]];
            for n in frames {
                let heads: Vec<Point3<f64>> =
                    [(200.0, 300.0), (400.0, 320.0), (550.0, 380.0 + 10.0 * n as f64)]
                        .iter()
                        .map(|&(u, v)| {
                            let ray = cams[0].pixel_to_ray(Point2::new(u, v));
                            ray.at((1.75 - ray.origin.z) / ray.direction.z)
                        })
                        .collect();
                for (vi, cam) in cams.iter().enumerate() {
                    write_jpeg(&root.join(seq).join(VIEWS[vi]).join(format!("frame_{n:04}.jpg")), 192, 144);
                    let pts = heads.iter().filter_map(|h| cam.project(h).ok()).collect();
                    via[vi].push((format!("frame_{n:04}.jpg"), pts));
                }
                truth.push(heads);
            }
            for (vi, files) in via.iter().enumerate() {
                write_via(
                    &root.join("labels").join(seq).join(format!("via_region_data_{}.json", VIEWS[vi])),
                    files,
                );
            }
        }
        truth
    }

    #[test]
    fn loads_a_pets_fixture_with_fixed_head_height() {
        let dir = tempfile::tempdir().unwrap();
        let truth = fixture(dir.path());
        let options = LoadOptions { val_count: 1, ..LoadOptions::default() };
        let d = load_pets(dir.path(), &options).unwrap();
        d.validate().unwrap();
        assert_eq!(d.samples.len(), 3);
        assert_eq!((d.splits.train.len(), d.splits.val.len(), d.splits.test.len()), (1, 1, 1));
        for (s, heads) in d.samples.iter().zip(&truth) {
            let l = s.labels();
            assert_eq!(l.heads_world.len(), heads.len(), "every head seen by several views merges into one");
            for h in heads {
                assert!(l.heads_world.iter().any(|g| (g - h).norm() < 1e-6), "head {h} not recovered");
            }
            assert_eq!(l.scene_count, heads.len());
            for (v, vl) in s.frame().views.iter().zip(&l.views) {
                assert_eq!((v.camera.width, v.camera.height), (192, 144));
                assert!(vl.count > 0);
                assert!((vl.density.sum() - vl.count as f64).abs() < 1e-3);
                assert!(vl.heads.iter().all(|h| h.world_index.is_some()));
            }
        }
    }

    #[test]
    fn missing_calibration_is_named() {
        let dir = tempfile::tempdir().unwrap();
        fixture(dir.path());
        std::fs::remove_file(dir.path().join("calibration/View_002.xml")).unwrap();
        let err = load_pets(dir.path(), &LoadOptions::default()).unwrap_err();
        assert!(err.to_string().contains("View_002.xml"), "{err}");
    }
}
