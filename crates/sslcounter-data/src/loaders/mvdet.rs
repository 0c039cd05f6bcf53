//! The MVDet layout, shared by Wildtrack (Chavdarova et al., CVPR 2018) and MultiviewX (Hou et
//! al., ECCV 2020), the most used multi-view people layout and the one users with their own
//! calibrated cameras are told to produce.
//!
//! ```text
//! ROOT/
//!   Image_subsets/C1/0000.png ...               one folder per camera, C1..Cn, frames named
//!   Image_subsets/C2/0000.png ...               by number (MultiviewX 4 digits, Wildtrack 8)
//!   annotations_positions/00000.json ...        one file per frame (the same number)
//!   calibrations/intrinsic/intr_<cam>.xml       camera_matrix, distortion_coefficients
//!   calibrations/intrinsic_zero/intr_<cam>.xml  (Wildtrack: for its undistorted images)
//!   calibrations/extrinsic/extr_<cam>.xml       rvec, tvec (world-to-camera)
//! PRIORS/C1/0000.npy (or .png)                  optional depth priors (LoadOptions::prior_dir)
//! ```
//! Cameras `<cam>` are Wildtrack's `CVLab1..4, IDIAP1..3` and MultiviewX's `Camera1..n` for the
//! folders `C1..Cn` in order. Calibrations are OpenCV FileStorage files, XML or YAML (`.xml`,
//! `.yml` or `.yaml`; [`sslcounter_geometry::filestorage`]); Wildtrack's are in centimetres, and
//! its intrinsics are read from `intrinsic_zero/` when that folder exists, else `intrinsic/`.
//! Calibration pixels are 1920 x 1080; images stored smaller with the same aspect ratio are
//! accepted.
//!
//! Each annotation file is a list of `{"personID", "positionID", "views": [{"viewNum", "xmin",
//! "ymin", "xmax", "ymax"}, ...]}`, `viewNum` from 0, full-body boxes in calibration pixels,
//! `-1` where the person is not visible in that view. `positionID` is a cell of the dataset's
//! ground grid ([`MvdetDataset::grid`]): MultiviewX 1000 x 640 cells of 2.5 cm from the origin
//! (`x = (id % 1000) / 40`, `y = (id / 1000) / 40` metres), Wildtrack 480 x 1440 cells of 2.5 cm
//! from (-3, -9) m. The world is z up with the ground at `z = 0`; each person's head is put at
//! [`LoadOptions::person_height_m`] (1.8 m by default) above their ground position.
//!
//! What is derived:
//! - **Scene count**: every annotated person (all stand on the grid, inside the scene box).
//! - **View counts**: the person's visible boxes. The head point of a visible box is the head's
//!   projection, clamped into the box and the image (a head just outside the image, above a
//!   box that is cut by the image border, still counts where its box is).
//! - **Scene box**: the ground grid, from the ground to 0.3 m above the heads (at least 2.2 m),
//!   unless [`LoadOptions::scene_box`] is given.
//! - **Splits**: as MVDet uses them, by frame range: the first 90 % of the frames (in number
//!   order) train, the last 10 % test; the last [`LoadOptions::val_count`] training frames are
//!   held out for validation.
//! - **A calibration check** ([`CalibrationCheck`]): each visible box's bottom centre is where
//!   the person's feet should project; the median distance in pixels, per camera, is reported,
//!   with a warning above [`LoadOptions::reprojection_warn_px`]. A large error means a wrong
//!   unit, a wrong camera order, a frame other than z up, or distorted images read with
//!   undistorted intrinsics.
//!
//! No released Wildtrack or MultiviewX calibration or annotation file could be had to test
//! against (neither is in a public repository; both datasets are distributed by their
//! authors); the reader follows the layout's description and MVDet's loaders, and
//! [`write_example_layout`] writes a small directory in each form.

use std::path::{Path, PathBuf};

use nalgebra::{Point2, Point3, Vector3};
use sslcounter_geometry::filestorage::FileStorage;
use sslcounter_geometry::{calib, Aabb, Camera, Distortion, Intrinsics, Pose};

use crate::error::DataError;
use crate::loaders::{
    assemble, check_cameras, create_parent, load_image, load_prior, read_json, rescale_pixel, write_text,
    FrameMeta, LoadOptions, RawView,
};
use crate::sample::{Dataset, HeadObservation, Splits};

use super::hold_out_validation;

/// The calibration size of both datasets, `(width, height)`.
pub const MVDET_SIZE: (u32, u32) = (1920, 1080);

/// Which dataset of the MVDet layout a directory holds: it fixes the camera names, the ground
/// grid and the world unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MvdetDataset {
    /// Wildtrack: 7 cameras (`CVLab1..4`, `IDIAP1..3`), a 480 x 1440 grid of 2.5 cm cells from
    /// (-3, -9) m, extrinsics in centimetres.
    Wildtrack,
    /// MultiviewX: `Camera1..n` (6 in the release), a 1000 x 640 grid of 2.5 cm cells from the
    /// origin, metres.
    MultiviewX,
}

/// A ground grid of position ids: `id = ix + iy * nx`, cell `(ix, iy)` at
/// `origin + cell_m * (ix, iy)` metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionGrid {
    /// World `(x, y)` of cell `(0, 0)`, metres.
    pub origin: [f64; 2],
    /// Cell size, metres.
    pub cell_m: f64,
    /// Cells along x (the id's modulus).
    pub nx: u32,
    /// Cells along y.
    pub ny: u32,
}

impl PositionGrid {
    /// The world ground point `(x, y)` of a position id, metres; `None` outside the grid.
    pub fn world(&self, id: i64) -> Option<Point2<f64>> {
        let n = i64::from(self.nx) * i64::from(self.ny);
        if !(0..n).contains(&id) {
            return None;
        }
        let (ix, iy) = (id % i64::from(self.nx), id / i64::from(self.nx));
        Some(Point2::new(self.origin[0] + self.cell_m * ix as f64, self.origin[1] + self.cell_m * iy as f64))
    }

    /// The position id of the cell nearest to `(x, y)` metres; `None` outside the grid.
    pub fn position_id(&self, p: Point2<f64>) -> Option<i64> {
        let ix = ((p.x - self.origin[0]) / self.cell_m).round();
        let iy = ((p.y - self.origin[1]) / self.cell_m).round();
        let inside = (0.0..f64::from(self.nx)).contains(&ix) && (0.0..f64::from(self.ny)).contains(&iy);
        inside.then(|| ix as i64 + iy as i64 * i64::from(self.nx))
    }

    /// The grid's extent on the ground, `(min, max)` corners in metres.
    pub fn extent(&self) -> (Point2<f64>, Point2<f64>) {
        let (x, y) = (self.origin[0], self.origin[1]);
        (
            Point2::new(x, y),
            Point2::new(x + self.cell_m * f64::from(self.nx), y + self.cell_m * f64::from(self.ny)),
        )
    }
}

impl MvdetDataset {
    /// `wildtrack` or `multiviewx`.
    pub fn name(self) -> &'static str {
        match self {
            MvdetDataset::Wildtrack => "wildtrack",
            MvdetDataset::MultiviewX => "multiviewx",
        }
    }

    /// The ground grid of `positionID`.
    pub fn grid(self) -> PositionGrid {
        match self {
            MvdetDataset::Wildtrack => {
                PositionGrid { origin: [-3.0, -9.0], cell_m: 0.025, nx: 480, ny: 1440 }
            }
            MvdetDataset::MultiviewX => PositionGrid { origin: [0.0, 0.0], cell_m: 0.025, nx: 1000, ny: 640 },
        }
    }

    /// Metres per world unit of the extrinsics (`tvec`).
    pub fn world_unit_m(self) -> f64 {
        match self {
            MvdetDataset::Wildtrack => 0.01,
            MvdetDataset::MultiviewX => 1.0,
        }
    }

    /// The calibration name of camera folder `C<k + 1>`.
    pub fn camera_name(self, k: usize) -> String {
        match self {
            MvdetDataset::Wildtrack if k < 4 => format!("CVLab{}", k + 1),
            MvdetDataset::Wildtrack => format!("IDIAP{}", k - 3),
            MvdetDataset::MultiviewX => format!("Camera{}", k + 1),
        }
    }

    /// The most cameras the dataset has (`None`: any number).
    pub fn max_cameras(self) -> Option<usize> {
        match self {
            MvdetDataset::Wildtrack => Some(7),
            MvdetDataset::MultiviewX => None,
        }
    }

    /// Digits of the frame numbers in image names (annotation files: 8 for Wildtrack, 5 for
    /// MultiviewX).
    fn digits(self) -> (usize, usize) {
        match self {
            MvdetDataset::Wildtrack => (8, 8),
            MvdetDataset::MultiviewX => (4, 5),
        }
    }
}

impl std::str::FromStr for MvdetDataset {
    type Err = DataError;

    fn from_str(s: &str) -> Result<Self, DataError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "wildtrack" => Ok(MvdetDataset::Wildtrack),
            "multiviewx" => Ok(MvdetDataset::MultiviewX),
            _ => Err(DataError::config(
                "layout",
                format!("unknown MVDet dataset '{s}' (wildtrack, multiviewx)"),
            )),
        }
    }
}

/// The feet-to-box reprojection check of one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCheck {
    /// The camera folder (`C1` ...).
    pub camera: String,
    /// Visible boxes checked.
    pub boxes: usize,
    /// Median distance between a box's bottom centre and its person's projected feet,
    /// calibration pixels (`NaN` without boxes).
    pub median_px: f64,
    /// Boxes whose feet do not project at all (behind the camera).
    pub unprojectable: usize,
}

/// The calibration check of an import: how far the labelled feet project from the bottoms of
/// their boxes, per camera and overall (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationCheck {
    /// Per camera, in folder order.
    pub cameras: Vec<CameraCheck>,
    /// Median over every box, calibration pixels (`NaN` without boxes).
    pub median_px: f64,
    /// The warning threshold, pixels.
    pub threshold_px: f64,
}

impl CalibrationCheck {
    /// One warning per camera whose median error is above the threshold, or whose boxes'
    /// feet do not project.
    pub fn warnings(&self) -> Vec<String> {
        self.cameras
            .iter()
            .filter_map(|c| {
                if c.median_px > self.threshold_px {
                    Some(format!(
                        "camera {}: labelled feet project {:.1} px (median of {} boxes) from the bottoms of their boxes, \
                         above {:.1} px: check the calibration (unit, camera order, z up, distortion)",
                        c.camera, c.median_px, c.boxes, self.threshold_px
                    ))
                } else if c.unprojectable > 0 {
                    Some(format!(
                        "camera {}: the feet of {} of {} visible boxes are behind the camera: check the calibration",
                        c.camera, c.unprojectable, c.boxes
                    ))
                } else {
                    None
                }
            })
            .collect()
    }

    /// A one-line summary: the overall and per-camera medians.
    pub fn summary(&self) -> String {
        let per: Vec<String> =
            self.cameras.iter().map(|c| format!("{} {:.1} px", c.camera, c.median_px)).collect();
        format!(
            "feet-to-box reprojection: median {:.1} px over all boxes ({}), warning above {:.1} px",
            self.median_px,
            per.join(", "),
            self.threshold_px
        )
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// One person of an annotation file.
struct Person {
    ground: Point2<f64>,
    /// Per camera: the box `[xmin, ymin, xmax, ymax]` when visible.
    boxes: Vec<Option<[f64; 4]>>,
}

fn parse_annotations(
    value: &serde_json::Value,
    path: &Path,
    grid: &PositionGrid,
    cameras: usize,
) -> Result<Vec<Person>, DataError> {
    let list = value
        .as_array()
        .ok_or_else(|| DataError::invalid(path, "(top level)", "expected a list of people"))?;
    let mut out = Vec::with_capacity(list.len());
    for (i, p) in list.iter().enumerate() {
        let field = format!("[{i}]");
        let id = p.get("positionID").and_then(|v| v.as_i64()).ok_or_else(|| {
            DataError::invalid(path, format!("{field}.positionID"), "missing or not an integer")
        })?;
        let ground = grid.world(id).ok_or_else(|| {
            DataError::invalid(
                path,
                format!("{field}.positionID"),
                format!("{id} is outside the {} x {} ground grid", grid.nx, grid.ny),
            )
        })?;
        let views = p
            .get("views")
            .and_then(|v| v.as_array())
            .ok_or_else(|| DataError::invalid(path, format!("{field}.views"), "missing or not a list"))?;
        let mut boxes = vec![None; cameras];
        for (j, v) in views.iter().enumerate() {
            let vf = format!("{field}.views[{j}]");
            let num = v.get("viewNum").and_then(|x| x.as_u64()).ok_or_else(|| {
                DataError::invalid(path, format!("{vf}.viewNum"), "missing or not a whole number")
            })? as usize;
            let mut b = [0.0; 4];
            for (k, key) in ["xmin", "ymin", "xmax", "ymax"].iter().enumerate() {
                b[k] = v.get(*key).and_then(|x| x.as_f64()).filter(|x| x.is_finite()).ok_or_else(|| {
                    DataError::invalid(path, format!("{vf}.{key}"), "missing or not a finite number")
                })?;
            }
            if b[0] == -1.0 {
                continue; // not visible in this view
            }
            if !(b[2] >= b[0] && b[3] >= b[1]) {
                return Err(DataError::invalid(
                    path,
                    vf,
                    format!("box {b:?} has xmax < xmin or ymax < ymin"),
                ));
            }
            // Views beyond the cameras present are ignored (a subset of the cameras was kept).
            if let Some(slot) = boxes.get_mut(num) {
                *slot = Some(b);
            }
        }
        out.push(Person { ground, boxes });
    }
    Ok(out)
}

/// The first of `dir/<stem>.<ext>` that exists, for the given stems and extensions.
fn find_file(dir: &Path, stems: &[String], exts: &[&str]) -> Option<PathBuf> {
    stems.iter().flat_map(|s| exts.iter().map(move |e| dir.join(format!("{s}.{e}")))).find(|p| p.is_file())
}

/// The camera folders `C1..Cn` under `Image_subsets/`, in order.
fn camera_folders(root: &Path, dataset: MvdetDataset) -> Result<Vec<String>, DataError> {
    let dir = root.join("Image_subsets");
    if !dir.is_dir() {
        return Err(DataError::MissingFile { path: dir, field: "MVDet layout: Image_subsets/C1..Cn".into() });
    }
    let mut n = 0;
    while dir.join(format!("C{}", n + 1)).is_dir() {
        n += 1;
    }
    if n == 0 {
        return Err(DataError::MissingFile { path: dir.join("C1"), field: "camera folder".into() });
    }
    if let Some(max) = dataset.max_cameras() {
        n = n.min(max);
    }
    Ok((1..=n).map(|k| format!("C{k}")).collect())
}

/// Reads one camera's calibration (see the module docs).
fn read_camera(root: &Path, dataset: MvdetDataset, k: usize) -> Result<Camera, DataError> {
    let name = dataset.camera_name(k);
    let stems = [format!("intr_{name}")];
    let exts = ["xml", "yml", "yaml"];
    let calib_dir = root.join("calibrations");
    let intr_dirs: &[&str] = match dataset {
        MvdetDataset::Wildtrack => &["intrinsic_zero", "intrinsic"],
        MvdetDataset::MultiviewX => &["intrinsic", "intrinsic_zero"],
    };
    let intrinsic =
        intr_dirs.iter().find_map(|d| find_file(&calib_dir.join(d), &stems, &exts)).ok_or_else(|| {
            DataError::MissingFile {
                path: calib_dir.join(intr_dirs[0]).join(format!("intr_{name}.xml")),
                field: format!("C{} intrinsic calibration", k + 1),
            }
        })?;
    let extrinsic =
        find_file(&calib_dir.join("extrinsic"), &[format!("extr_{name}")], &exts).ok_or_else(|| {
            DataError::MissingFile {
                path: calib_dir.join("extrinsic").join(format!("extr_{name}.xml")),
                field: format!("C{} extrinsic calibration", k + 1),
            }
        })?;
    let geometry = |path: &Path, e| DataError::geometry(path, "calibration", e);
    let intr = FileStorage::read(&intrinsic).map_err(|e| geometry(&intrinsic, e))?;
    let extr = FileStorage::read(&extrinsic).map_err(|e| geometry(&extrinsic, e))?;
    calib::opencv_storage(&intr, &extr, MVDET_SIZE.0, MVDET_SIZE.1, dataset.world_unit_m())
        .map_err(|e| geometry(&intrinsic, e))
}

/// The frame numbers of `annotations_positions/*.json`, sorted, with their files.
fn annotation_files(root: &Path) -> Result<Vec<(u32, PathBuf)>, DataError> {
    let dir = root.join("annotations_positions");
    if !dir.is_dir() {
        return Err(DataError::MissingFile {
            path: dir,
            field: "MVDet layout: annotations_positions/".into(),
        });
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(&dir).map_err(|e| DataError::io(&dir, e))? {
        let path = entry.map_err(|e| DataError::io(&dir, e))?.path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        if let Some(n) = path.file_stem().and_then(|s| s.to_str()).and_then(|s| s.parse::<u32>().ok()) {
            out.push((n, path));
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DataError::MissingFile {
            path: dir.join("00000.json"),
            field: "annotation files".into(),
        });
    }
    Ok(out)
}

/// The head pixel of a visible box: the head's projection clamped into the box and the image
/// (calibration pixels).
fn head_pixel(camera: &Camera, head: &Point3<f64>, b: &[f64; 4]) -> Point2<f64> {
    let top_centre = Point2::new((b[0] + b[2]) / 2.0, b[1]);
    let p = camera.project_unbounded(head).unwrap_or(top_centre);
    let (w, h) = (f64::from(camera.width) - 1.0, f64::from(camera.height) - 1.0);
    let clamp = |v: f64, lo: f64, hi: f64, max: f64| {
        let (lo, hi) = (lo.clamp(0.0, max), hi.clamp(0.0, max));
        v.clamp(lo.min(hi), hi.max(lo))
    };
    Point2::new(clamp(p.x, b[0], b[2], w), clamp(p.y, b[1], b[3], h))
}

/// Loads a directory in the MVDet layout (see the module docs) and checks its calibration
/// against the boxes.
pub fn load_mvdet(
    root: &Path,
    dataset: MvdetDataset,
    options: &LoadOptions,
) -> Result<(Dataset, CalibrationCheck), DataError> {
    options.validate()?;
    let folders = camera_folders(root, dataset)?;
    let cameras: Vec<(String, Camera)> = folders
        .iter()
        .enumerate()
        .map(|(k, f)| read_camera(root, dataset, k).map(|c| (f.clone(), c)))
        .collect::<Result<_, _>>()?;
    let grid = dataset.grid();
    let scene_box = mvdet_scene_box(root, &grid, options)?;
    check_cameras(&cameras, &scene_box, dataset.name(), &root.join("calibrations"))?;
    let files = annotation_files(root)?;
    let (image_digits, _) = dataset.digits();
    let mut residuals = Residuals::new(cameras.len());
    let mut samples = Vec::with_capacity(files.len());
    for (n, path) in &files {
        let people = parse_annotations(&read_json(path)?, path, &grid, cameras.len())?;
        let heads: Vec<Point3<f64>> =
            people.iter().map(|p| Point3::new(p.ground.x, p.ground.y, options.person_height_m)).collect();
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
        let stems = [stem, format!("{n:0image_digits$}"), format!("{n:04}"), format!("{n:08}")];
        let frame = MvdetFrame { n: *n, stems: &stems, image_digits, people: &people, heads: &heads };
        let raw = cameras
            .iter()
            .enumerate()
            .map(|(k, (folder, camera))| {
                load_mvdet_view(root, &frame, k, folder, camera, options, &mut residuals)
            })
            .collect::<Result<Vec<_>, _>>()?;
        samples.push(assemble(
            FrameMeta {
                id: format!("{}-{n:08}", dataset.name()),
                scene: dataset.name().into(),
                time_index: *n,
                scene_box,
            },
            raw,
            heads.clone(),
            &heads,
            &options.density,
        )?);
    }
    let n_train = samples.len() * 9 / 10;
    let mut splits =
        Splits { train: (0..n_train).collect(), val: Vec::new(), test: (n_train..samples.len()).collect() };
    hold_out_validation(&mut splits, options.val_count);
    let check = residuals.check(&folders, options.reprojection_warn_px);
    let dataset_out = Dataset {
        name: dataset.name().into(),
        source: format!("MVDet layout ({}) at {}", dataset.name(), root.display()),
        density: options.density,
        depth_prior: options.prior_kind,
        samples,
        splits,
    };
    Ok((dataset_out, check))
}

/// The scene box: the options' own, or the position grid's extent up to a standing person and a
/// margin.
fn mvdet_scene_box(root: &Path, grid: &PositionGrid, options: &LoadOptions) -> Result<Aabb, DataError> {
    if let Some(b) = options.scene_box {
        return Ok(b);
    }
    let (lo, hi) = grid.extent();
    let top = (options.person_height_m + 0.3).max(2.2);
    Aabb::new(Point3::new(lo.x, lo.y, 0.0), Point3::new(hi.x, hi.y, top))
        .map_err(|e| DataError::geometry(root, "scene_box", e))
}

/// One annotation file's frame: its number, the image file stems to look for, its people and
/// their heads.
struct MvdetFrame<'a> {
    n: u32,
    stems: &'a [String],
    image_digits: usize,
    people: &'a [Person],
    heads: &'a [Point3<f64>],
}

/// Per camera, the pixel distances between the projected feet and the bottom centres of the
/// boxes, and how many feet did not project: the calibration check.
struct Residuals {
    errors: Vec<Vec<f64>>,
    unprojectable: Vec<usize>,
}

impl Residuals {
    fn new(cameras: usize) -> Self {
        Self { errors: vec![Vec::new(); cameras], unprojectable: vec![0; cameras] }
    }

    fn check(&self, folders: &[String], threshold_px: f64) -> CalibrationCheck {
        CalibrationCheck {
            cameras: folders
                .iter()
                .zip(&self.errors)
                .zip(&self.unprojectable)
                .map(|((f, e), &u)| CameraCheck {
                    camera: f.clone(),
                    boxes: e.len() + u,
                    median_px: median(e.clone()),
                    unprojectable: u,
                })
                .collect(),
            median_px: median(self.errors.concat()),
            threshold_px,
        }
    }
}

/// Camera `k`'s view of `frame`: its image, prior and the heads of the people it has a box for,
/// with their feet's reprojection residuals added to `residuals`.
fn load_mvdet_view(
    root: &Path,
    frame: &MvdetFrame<'_>,
    k: usize,
    folder: &str,
    camera: &Camera,
    options: &LoadOptions,
    residuals: &mut Residuals,
) -> Result<RawView, DataError> {
    let (n, digits) = (frame.n, frame.image_digits);
    let dir = root.join("Image_subsets").join(folder);
    let field = format!("frame {n} {folder} image");
    let image = find_file(&dir, frame.stems, &["png", "jpg", "jpeg"]).ok_or_else(|| {
        DataError::MissingFile { path: dir.join(format!("{n:0digits$}.png")), field: field.clone() }
    })?;
    let loaded = load_image(&image, &field, camera, options)?;
    let hw = [loaded.camera.height as usize, loaded.camera.width as usize];
    let prior_stem = image.file_stem().map(PathBuf::from).unwrap_or_default();
    let prior =
        load_prior(options, &Path::new(folder).join(prior_stem), &format!("{field} depth prior"), hw)?;
    let mut observed = Vec::new();
    for (i, (person, head)) in frame.people.iter().zip(frame.heads).enumerate() {
        let Some(b) = person.boxes[k] else { continue };
        let feet = Point3::new(person.ground.x, person.ground.y, 0.0);
        match camera.project_unbounded(&feet) {
            Ok(p) => residuals.errors[k].push((p - Point2::new((b[0] + b[2]) / 2.0, b[3])).norm()),
            Err(_) => residuals.unprojectable[k] += 1,
        }
        let pixel = rescale_pixel(head_pixel(camera, head, &b), loaded.factor);
        let in_image = loaded.camera.contains_pixel(&pixel);
        observed.push(HeadObservation { world_index: Some(i), pixel, in_image, occluded: None });
    }
    Ok(RawView { camera_id: folder.to_string(), loaded, prior, heads: observed })
}

/// The cameras of [`write_example_layout`]: `count` cameras on a circle around the grid's
/// centre, 6 m up, looking at its centre (calibration size, no distortion).
pub fn example_cameras(dataset: MvdetDataset, count: usize) -> Result<Vec<Camera>, DataError> {
    let (lo, hi) = dataset.grid().extent();
    let centre = Point3::new((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0, 0.0);
    let radius = 0.6 * (hi - lo).norm();
    (0..count)
        .map(|c| {
            let a = c as f64 * std::f64::consts::TAU / count.max(1) as f64 + 0.3;
            let eye = centre + Vector3::new(radius * a.cos(), radius * a.sin(), 6.0);
            let pose = Pose::look_at(eye, centre, Vector3::z())
                .map_err(|e| DataError::geometry("example", format!("camera {c}"), e))?;
            let k = Intrinsics::new(1100.0, 1100.0, 959.5, 539.5)
                .map_err(|e| DataError::geometry("example", format!("camera {c}"), e))?;
            Camera::new(k, Distortion::None, pose, MVDET_SIZE.0, MVDET_SIZE.1)
                .map_err(|e| DataError::geometry("example", format!("camera {c}"), e))
        })
        .collect()
}

/// An OpenCV FileStorage XML matrix node.
fn xml_matrix(name: &str, rows: usize, cols: usize, data: &[f64]) -> String {
    let values: Vec<String> = data.iter().map(|v| format!("{v:e}")).collect();
    format!(
        "<{name} type_id=\"opencv-matrix\">\n  <rows>{rows}</rows>\n  <cols>{cols}</cols>\n  <dt>d</dt>\n  <data>\n    {}</data></{name}>\n",
        values.join(" ")
    )
}

/// Writes a small directory in the MVDet layout of `dataset`: `cameras` cameras
/// ([`example_cameras`]; Wildtrack's names for at most 7), grey PNG images `width` pixels wide
/// (16:9), `frames` frames of five people each walking across the grid, their full-body boxes
/// (from the feet and the top of the head at 1.8 m, as wide as a third of their height) and
/// OpenCV FileStorage calibrations: MultiviewX's as `opencv-matrix` nodes in metres, Wildtrack's
/// extrinsics as plain lists in centimetres. A stand-in for the real datasets, to try
/// [`load_mvdet`] and `sslcounter import` end to end; it holds no crowd.
///
/// Returns each frame's heads (metres, z up, at 1.8 m), as the loader should read them back.
pub fn write_example_layout(
    root: &Path,
    dataset: MvdetDataset,
    cameras: usize,
    frames: usize,
    width: u32,
) -> Result<Vec<Vec<Point3<f64>>>, DataError> {
    let cameras = dataset.max_cameras().map_or(cameras, |m| cameras.min(m));
    let cams = example_cameras(dataset, cameras)?;
    for (k, cam) in cams.iter().enumerate() {
        write_example_calibration(root, dataset, k, cam)?;
    }
    let (image_digits, json_digits) = dataset.digits();
    let height = ((f64::from(width) * 9.0 / 16.0).round() as u32).max(1);
    let image = image::RgbImage::from_pixel(width.max(1), height, image::Rgb([110, 120, 130]));
    let mut truth = Vec::with_capacity(frames);
    for f in 0..frames {
        let n = match dataset {
            MvdetDataset::Wildtrack => f * 5,
            MvdetDataset::MultiviewX => f,
        };
        let (people, heads) = example_people(dataset, &cams, f)?;
        write_text(
            &root.join(format!("annotations_positions/{n:0json_digits$}.json")),
            serde_json::Value::Array(people).to_string(),
        )?;
        for k in 0..cams.len() {
            let path = root.join(format!("Image_subsets/C{}/{n:0image_digits$}.png", k + 1));
            create_parent(&path)?;
            image
                .save(&path)
                .map_err(|e| DataError::invalid(&path, "image", format!("cannot write PNG: {e}")))?;
        }
        truth.push(heads);
    }
    Ok(truth)
}

/// Camera `k`'s intrinsic and extrinsic files, as the dataset releases them.
fn write_example_calibration(
    root: &Path,
    dataset: MvdetDataset,
    k: usize,
    cam: &Camera,
) -> Result<(), DataError> {
    let name = dataset.camera_name(k);
    let kd =
        [cam.intrinsics.fx, 0.0, cam.intrinsics.cx, 0.0, cam.intrinsics.fy, cam.intrinsics.cy, 0.0, 0.0, 1.0];
    let intr_dir = match dataset {
        MvdetDataset::Wildtrack => "intrinsic_zero",
        MvdetDataset::MultiviewX => "intrinsic",
    };
    let intrinsic = format!(
        "<?xml version=\"1.0\"?>\n<opencv_storage>\n{}{}</opencv_storage>\n",
        xml_matrix("camera_matrix", 3, 3, &kd),
        xml_matrix("distortion_coefficients", 1, 5, &[0.0; 5])
    );
    write_text(&root.join(format!("calibrations/{intr_dir}/intr_{name}.xml")), intrinsic)?;
    let r = nalgebra::Rotation3::from_matrix_unchecked(*cam.pose.rotation()).scaled_axis();
    let t = cam.pose.translation() / dataset.world_unit_m();
    let extrinsic = match dataset {
        MvdetDataset::Wildtrack => format!(
            "<?xml version=\"1.0\"?>\n<opencv_storage>\n<rvec>{:e} {:e} {:e} </rvec>\n<tvec>{:e} {:e} {:e} </tvec>\n</opencv_storage>\n",
            r.x, r.y, r.z, t.x, t.y, t.z
        ),
        MvdetDataset::MultiviewX => format!(
            "<?xml version=\"1.0\"?>\n<opencv_storage>\n{}{}</opencv_storage>\n",
            xml_matrix("rvec", 3, 1, &[r.x, r.y, r.z]),
            xml_matrix("tvec", 3, 1, &[t.x, t.y, t.z])
        ),
    };
    write_text(&root.join(format!("calibrations/extrinsic/extr_{name}.xml")), extrinsic)
}

/// Frame `f`'s five people: their annotation records (a box per camera that sees them, from
/// the projected feet and a 1.8 m top) and their heads.
fn example_people(
    dataset: MvdetDataset,
    cams: &[Camera],
    f: usize,
) -> Result<(Vec<serde_json::Value>, Vec<Point3<f64>>), DataError> {
    let grid = dataset.grid();
    let (lo, hi) = grid.extent();
    let mut people = Vec::new();
    let mut heads = Vec::new();
    for p in 0..5 {
        let s = (p as f64 + 0.5) / 5.0;
        let t = 0.3 + 0.4 * ((f as f64 * 0.07 + s * 2.0) % 1.0);
        let ground = Point2::new(lo.x + (hi.x - lo.x) * (0.25 + 0.5 * s), lo.y + (hi.y - lo.y) * t);
        let off_grid = || DataError::config("example", "person off the grid");
        let id = grid.position_id(ground).ok_or_else(off_grid)?;
        let g = grid.world(id).ok_or_else(off_grid)?;
        let views: Vec<serde_json::Value> = cams
            .iter()
            .enumerate()
            .map(|(k, cam)| {
                let feet = cam.project(&Point3::new(g.x, g.y, 0.0));
                let top = cam.project(&Point3::new(g.x, g.y, 1.8));
                match (feet, top) {
                    (Ok(a), Ok(b)) => {
                        let half = (a.y - b.y).abs() / 6.0;
                        serde_json::json!({"viewNum": k, "xmin": (a.x - half).round(), "ymin": b.y.round(),
                                           "xmax": (a.x + half).round(), "ymax": a.y.round()})
                    }
                    _ => serde_json::json!({"viewNum": k, "xmin": -1, "ymin": -1, "xmax": -1, "ymax": -1}),
                }
            })
            .collect();
        people.push(serde_json::json!({"personID": p, "positionID": id, "views": views}));
        heads.push(Point3::new(g.x, g.y, 1.8));
    }
    Ok((people, heads))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn position_ids_map_to_each_dataset_grid() {
        let mx = MvdetDataset::MultiviewX.grid();
        assert_eq!(mx.world(0), Some(Point2::new(0.0, 0.0)));
        assert_eq!(mx.world(1000 * 40 + 80), Some(Point2::new(2.0, 1.0)));
        assert_eq!(mx.world(640_000), None);
        assert_eq!(mx.world(-1), None);
        let wt = MvdetDataset::Wildtrack.grid();
        let p = wt.world(480 * 400 + 120).unwrap();
        assert!((p - Point2::new(0.0, 1.0)).norm() < 1e-12, "{p}");
        assert_eq!(wt.position_id(p), Some(480 * 400 + 120));
        let (lo, hi) = wt.extent();
        assert!((lo - Point2::new(-3.0, -9.0)).norm() < 1e-12 && (hi - Point2::new(9.0, 27.0)).norm() < 1e-9);
        assert_eq!(MvdetDataset::Wildtrack.camera_name(4), "IDIAP1");
        assert_eq!(MvdetDataset::MultiviewX.camera_name(5), "Camera6");
    }

    #[test]
    fn both_layouts_load_with_visible_boxes_as_view_counts() {
        for dataset in [MvdetDataset::MultiviewX, MvdetDataset::Wildtrack] {
            let dir = tempfile::tempdir().unwrap();
            let truth = write_example_layout(dir.path(), dataset, 4, 10, 240).unwrap();
            let (d, check) =
                load_mvdet(dir.path(), dataset, &LoadOptions { val_count: 2, ..LoadOptions::default() })
                    .unwrap();
            d.validate().unwrap();
            assert_eq!(d.samples.len(), 10);
            assert_eq!((d.splits.train.len(), d.splits.val.len(), d.splits.test.len()), (7, 2, 1));
            let annotations = annotation_files(dir.path()).unwrap();
            for ((s, heads), (_, path)) in d.samples.iter().zip(&truth).zip(&annotations) {
                let l = s.labels();
                assert_eq!(l.scene_count, 5);
                for (a, b) in l.heads_world.iter().zip(heads) {
                    assert!((a - b).norm() < 1e-9, "{a} vs {b}");
                }
                let people = read_json(path).unwrap();
                for (k, (v, vl)) in s.frame().views.iter().zip(&l.views).enumerate() {
                    assert_eq!((v.camera.width, v.camera.height), (240, 135));
                    let visible = people
                        .as_array()
                        .unwrap()
                        .iter()
                        .filter(|p| p["views"][k]["xmin"].as_f64() != Some(-1.0))
                        .count();
                    assert_eq!(vl.count, visible, "{} view {k}", dataset.name());
                    assert!((vl.density.sum() - vl.count as f64).abs() < 1e-3);
                }
            }
            // The boxes were made from the calibration: feet land within a pixel of their bottoms.
            assert!(check.median_px < 1.0, "{}", check.summary());
            assert!(check.warnings().is_empty(), "{:?}", check.warnings());
            assert_eq!(check.cameras.len(), 4);
        }
    }

    #[test]
    fn yaml_calibrations_read_as_the_xml_ones() {
        let dir = tempfile::tempdir().unwrap();
        write_example_layout(dir.path(), MvdetDataset::MultiviewX, 2, 2, 160).unwrap();
        let (xml, _) = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &LoadOptions::default()).unwrap();
        // Camera 1's calibration as cv::FileStorage writes YAML.
        let intr = dir.path().join("calibrations/intrinsic/intr_Camera1.xml");
        let extr = dir.path().join("calibrations/extrinsic/extr_Camera1.xml");
        let (i, e) = (FileStorage::read(&intr).unwrap(), FileStorage::read(&extr).unwrap());
        let list = |v: Vec<f64>| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(", ");
        let yaml_matrix = |name: &str, rows: usize, cols: usize, v: Vec<f64>| {
            format!(
                "{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: [ {} ]\n",
                list(v)
            )
        };
        std::fs::remove_file(&intr).unwrap();
        std::fs::remove_file(&extr).unwrap();
        std::fs::write(
            intr.with_extension("yml"),
            format!(
                "%YAML:1.0\n---\n{}{}",
                yaml_matrix("camera_matrix", 3, 3, i.numbers("camera_matrix").unwrap()),
                yaml_matrix("distortion_coefficients", 1, 5, i.numbers("distortion_coefficients").unwrap())
            ),
        )
        .unwrap();
        std::fs::write(
            extr.with_extension("yaml"),
            format!(
                "%YAML:1.0\n---\nrvec: [ {} ]\ntvec: [ {} ]\n",
                list(e.numbers("rvec").unwrap()),
                list(e.numbers("tvec").unwrap())
            ),
        )
        .unwrap();
        let (yaml, _) = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &LoadOptions::default()).unwrap();
        let cams =
            |d: &Dataset| d.samples[0].frame().views.iter().map(|v| v.camera.clone()).collect::<Vec<_>>();
        assert_eq!(cams(&xml), cams(&yaml));
    }

    #[test]
    fn a_wrong_unit_is_caught_by_the_reprojection_check() {
        let dir = tempfile::tempdir().unwrap();
        write_example_layout(dir.path(), MvdetDataset::MultiviewX, 3, 2, 160).unwrap();
        // Move camera 2 by 5 % of its distance: a calibration that no longer fits the boxes.
        let p = dir.path().join("calibrations/extrinsic/extr_Camera2.xml");
        let fs = FileStorage::read(&p).unwrap();
        let t: Vec<f64> = fs.numbers("tvec").unwrap().iter().map(|v| v * 1.05).collect();
        let r = fs.numbers("rvec").unwrap();
        std::fs::write(
            &p,
            format!(
                "<?xml version=\"1.0\"?>\n<opencv_storage>\n{}{}</opencv_storage>\n",
                xml_matrix("rvec", 3, 1, &r),
                xml_matrix("tvec", 3, 1, &t)
            ),
        )
        .unwrap();
        let options = LoadOptions { reprojection_warn_px: 5.0, ..LoadOptions::default() };
        let (_, check) = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &options).unwrap();
        let warnings = check.warnings();
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(warnings[0].starts_with("camera C2:"), "{warnings:?}");
    }

    #[test]
    fn bad_files_name_the_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        write_example_layout(dir.path(), MvdetDataset::MultiviewX, 2, 2, 160).unwrap();
        let ann = dir.path().join("annotations_positions/00001.json");
        std::fs::write(&ann, r#"[{"personID": 0, "positionID": 9999999, "views": []}]"#).unwrap();
        let err = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &LoadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("00001.json: [0].positionID: 9999999 is outside"), "{err}");
        std::fs::write(&ann, r#"[{"personID": 0, "positionID": 5, "views": [{"viewNum": 0, "xmin": 5}]}]"#)
            .unwrap();
        let err = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &LoadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("00001.json: [0].views[0].ymin: missing"), "{err}");
        let intr = dir.path().join("calibrations/intrinsic/intr_Camera2.xml");
        let text = std::fs::read_to_string(&intr).unwrap();
        std::fs::write(&intr, text.replace("<rows>3</rows>", "<rows>2</rows>")).unwrap();
        let err = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &LoadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("intr_Camera2.xml") && err.contains("camera_matrix"), "{err}");
        std::fs::remove_file(&intr).unwrap();
        let err = load_mvdet(dir.path(), MvdetDataset::MultiviewX, &LoadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("intr_Camera2.xml") && err.contains("C2 intrinsic calibration"), "{err}");
    }
}
