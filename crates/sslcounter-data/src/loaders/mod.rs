//! Loaders for the real benchmarks' layouts (CityStreet, PETS2009, CVCS, and the MVDet layout of
//! Wildtrack and MultiviewX), producing the same [`Dataset`](crate::sample::Dataset) as the
//! synthetic generator.
//!
//! What the real datasets lack, and how it is filled in:
//! - **Depth priors**: none ship with the datasets. Compute them offline (Depth Anything or any
//!   relative-disparity model) and point [`LoadOptions::prior_dir`] at them; each loader's docs
//!   give the file name it expects (`.npy` float32 `[H, W]`, or a 16-bit PNG read as
//!   `value / 65535`). Priors of any resolution are resampled bilinearly to the loaded image
//!   size. Without a prior directory, views carry no prior and the depth term has nothing to
//!   use.
//! - **3D head heights** (PETS2009, whose annotations are per-view image points): heads are put
//!   at a fixed height ([`LoadOptions::head_height_m`], 1.75 m as in MVMS), by back-projecting
//!   each annotated pixel to that plane and merging the views' points that lie within
//!   [`LoadOptions::merge_radius_m`] of each other.
//! - **Scene boxes**: unless [`LoadOptions::scene_box`] is given, a scene's box is the bounding
//!   box of all its annotated heads grown by [`LoadOptions::box_margin_m`] in x and y, from the
//!   ground (`z = 0`) to 0.3 m above the highest head (at least 2.2 m).
//! - **True depth and instance masks** do not exist for real data (`None`).
//!
//! Images may be stored at a lower resolution than the calibration's, with the same aspect
//! ratio; the camera is then rescaled (annotations are taken to be in calibration pixels and
//! rescaled with it). [`LoadOptions::scale`] resizes further, for CPU training.

pub mod citystreet;
pub mod cvcs;
pub mod mvdet;
pub mod pets;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point2, Point3};
use sslcounter_geometry::{Aabb, Camera};

use crate::array::{Map2, RgbImage};
use crate::density::{ground_density, image_density, volume_density, DensitySpec};
use crate::error::DataError;
use crate::format::{camera_sees_box, decode_image};
use crate::sample::{Frame, HeadObservation, LabeledFrame, Labels, View, ViewLabels};

pub use citystreet::load_citystreet;
pub use cvcs::load_cvcs;
pub use mvdet::{load_mvdet, CalibrationCheck, MvdetDataset};
pub use pets::load_pets;

/// Loads a real benchmark from its released layout at `root`: [`load_pets`],
/// [`load_citystreet`] or [`load_cvcs`], chosen by the synthetic preset that imitates it.
pub fn load_benchmark(
    benchmark: crate::synth::Preset,
    root: &Path,
    options: &LoadOptions,
) -> Result<crate::sample::Dataset, DataError> {
    use crate::synth::Preset;
    match benchmark {
        Preset::Pets => load_pets(root, options),
        Preset::CityStreet => load_citystreet(root, options),
        Preset::Cvcs => load_cvcs(root, options),
    }
}

/// Options shared by the real-layout loaders.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// Resize factor applied to every image (and its camera and annotations) after loading;
    /// 1.0 keeps the stored resolution. Ignored when [`LoadOptions::width`] is set.
    pub scale: f64,
    /// Resize every image to this width in pixels (the height follows the aspect ratio),
    /// whatever the stored resolution; `None` uses [`LoadOptions::scale`].
    pub width: Option<u32>,
    /// How ground-truth density maps are built.
    pub density: DensitySpec,
    /// Head height used where the annotations have none (PETS2009), metres.
    pub head_height_m: f64,
    /// Distance within which back-projected head points of different views are merged into one
    /// 3D head (PETS2009), metres.
    pub merge_radius_m: f64,
    /// Directory of precomputed depth priors (layout per loader); `None` loads no priors.
    pub prior_dir: Option<PathBuf>,
    /// What the priors in `prior_dir` mean (default: relative disparity, Depth Anything's output).
    pub prior_kind: crate::prior::DepthPriorKind,
    /// The scene box; `None` derives it from the annotations.
    pub scene_box: Option<Aabb>,
    /// Margin added around the annotated heads when deriving the scene box, metres.
    pub box_margin_m: f64,
    /// How many of the last training frames (CityStreet, PETS2009: in time order) or training
    /// scenes (CVCS) are held out as the validation split.
    pub val_count: usize,
    /// Views sampled per item (CVCS).
    pub views_per_item: usize,
    /// Seed of the per-item view sampling (CVCS).
    pub seed: u64,
    /// World units to metres for CVCS's `world` coordinates and `tvec` (1.0: metres).
    pub cvcs_world_unit_m: f64,
    /// Height of a person's head above their ground position in the MVDet layouts (Wildtrack,
    /// MultiviewX), metres.
    pub person_height_m: f64,
    /// The MVDet layouts' calibration check warns when labelled feet project further than this
    /// from the bottoms of their boxes (median per camera), calibration pixels.
    pub reprojection_warn_px: f64,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            scale: 1.0,
            width: None,
            density: DensitySpec {
                image_stride: 4,
                image_sigma_cells: 3.0,
                ground_cell_m: 0.4,
                ground_sigma_cells: 3.0,
                volume_cells: [128, 128, 8],
                volume_sigma_cells: 2.0,
            },
            head_height_m: 1.75,
            merge_radius_m: 0.8,
            prior_dir: None,
            prior_kind: crate::prior::DepthPriorKind::RelativeDisparity,
            scene_box: None,
            box_margin_m: 1.0,
            val_count: 0,
            views_per_item: 5,
            seed: 0,
            cvcs_world_unit_m: 1.0,
            person_height_m: 1.8,
            reprojection_warn_px: 20.0,
        }
    }
}

impl LoadOptions {
    pub(crate) fn validate(&self) -> Result<(), DataError> {
        self.density.validate()?;
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(DataError::config("scale", format!("must be positive, got {}", self.scale)));
        }
        if self.width == Some(0) {
            return Err(DataError::config("width", "must be at least 1 pixel"));
        }
        if !(self.head_height_m.is_finite() && self.head_height_m > 0.0) {
            return Err(DataError::config("head_height_m", "must be positive"));
        }
        if !(self.person_height_m.is_finite() && self.person_height_m > 0.0) {
            return Err(DataError::config(
                "person_height_m",
                format!("must be positive, got {}", self.person_height_m),
            ));
        }
        if !(self.reprojection_warn_px.is_finite() && self.reprojection_warn_px > 0.0) {
            return Err(DataError::config(
                "reprojection_warn_px",
                format!("must be positive, got {}", self.reprojection_warn_px),
            ));
        }
        Ok(())
    }
}

/// Moves the last `count` training frames (in time order) to the validation split: the temporal
/// hold-out the single-sequence benchmarks (CityStreet, PETS2009) use.
pub(crate) fn hold_out_validation(splits: &mut crate::sample::Splits, count: usize) {
    let k = count.min(splits.train.len());
    splits.val = splits.train.split_off(splits.train.len() - k);
}

/// Head points per image file name of a VIA (VGG Image Annotator) project file.
///
/// Accepts VIA 1 (`regions` as an object) and VIA 2 (`regions` as a list) exports; points are
/// regions whose `shape_attributes` have `cx` and `cy` (point, circle or ellipse shapes).
/// Entries are keyed as VIA writes them (file name and size) or by file name alone; the entry's
/// `filename`, when present, names the image. No released VIA file of CityStreet or PETS2009
/// could be had to test against (none is in a public repository); the shapes read are those
/// of VIA's own exports and of the peers' loaders.
pub fn read_via(path: &Path) -> Result<BTreeMap<String, Vec<Point2<f64>>>, DataError> {
    parse_via(&read_json(path)?, path)
}

/// The head points of a parsed VIA project (see [`read_via`]); `path` names the file in errors.
pub fn parse_via(
    value: &serde_json::Value,
    path: &Path,
) -> Result<BTreeMap<String, Vec<Point2<f64>>>, DataError> {
    let entries = match value.get("_via_img_metadata") {
        Some(v) => v,
        None => value,
    };
    let obj = entries
        .as_object()
        .ok_or_else(|| DataError::invalid(path, "(top level)", "expected an object of images"))?;
    let mut out = BTreeMap::new();
    for (key, entry) in obj {
        let filename = entry.get("filename").and_then(|f| f.as_str()).unwrap_or(key).to_string();
        let regions: Vec<&serde_json::Value> = match entry.get("regions") {
            Some(serde_json::Value::Array(a)) => a.iter().collect(),
            Some(serde_json::Value::Object(o)) => o.values().collect(),
            None | Some(serde_json::Value::Null) => Vec::new(),
            Some(_) => {
                return Err(DataError::invalid(
                    path,
                    format!("{key}.regions"),
                    "expected a list or an object",
                ))
            }
        };
        let mut points = Vec::with_capacity(regions.len());
        for (ri, r) in regions.iter().enumerate() {
            let field = format!("{key}.regions[{ri}].shape_attributes");
            let sa = r
                .get("shape_attributes")
                .ok_or_else(|| DataError::invalid(path, field.clone(), "missing"))?;
            let (Some(cx), Some(cy)) =
                (sa.get("cx").and_then(|v| v.as_f64()), sa.get("cy").and_then(|v| v.as_f64()))
            else {
                continue;
            };
            if !(cx.is_finite() && cy.is_finite()) {
                return Err(DataError::invalid(path, field, "non-finite cx/cy"));
            }
            points.push(Point2::new(cx, cy));
        }
        out.entry(filename).or_insert_with(Vec::new).extend(points);
    }
    Ok(out)
}

/// Reads a JSON file.
pub(crate) fn read_json(path: &Path) -> Result<serde_json::Value, DataError> {
    if !path.exists() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), field: "layout".into() });
    }
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| crate::format::json_error(path, &text, e))
}

/// A loaded view image with its final camera and the factors from calibration pixels to the
/// final pixels.
pub(crate) struct LoadedImage {
    pub image: RgbImage,
    pub camera: Camera,
    pub factor: (f64, f64),
}

/// Loads an image for `camera` (calibrated at its own size), rescaling the camera when the file
/// has a smaller or larger size of the same aspect ratio, then resizing it as `options` say
/// ([`LoadOptions::width`], else [`LoadOptions::scale`]).
pub(crate) fn load_image(
    path: &Path,
    field: &str,
    camera: &Camera,
    options: &LoadOptions,
) -> Result<LoadedImage, DataError> {
    let img = decode_image(path, field)?.to_rgb8();
    let (w, h) = img.dimensions();
    let (cw, ch) = camera.size();
    let wrong = || DataError::WrongImageSize {
        path: path.to_path_buf(),
        field: field.to_string(),
        expected_width: cw,
        expected_height: ch,
        found_width: w,
        found_height: h,
    };
    if (w, h) != (cw, ch) {
        let (ra, rb) = (w as f64 / cw as f64, h as f64 / ch as f64);
        if (ra / rb - 1.0).abs() > 0.01 {
            return Err(wrong());
        }
    }
    let scale = match options.width {
        Some(width) => f64::from(width) / f64::from(w),
        None => options.scale,
    };
    let (tw, th) = match options.width {
        Some(width) => (width, ((f64::from(h) * scale).round() as u32).max(1)),
        None if scale == 1.0 => (w, h),
        None => (((w as f64 * scale).round() as u32).max(1), ((h as f64 * scale).round() as u32).max(1)),
    };
    let img = if (tw, th) != (w, h) {
        image::imageops::resize(&img, tw, th, image::imageops::FilterType::Triangle)
    } else {
        img
    };
    let camera = if (tw, th) != (cw, ch) {
        camera.resized(tw, th).map_err(|e| DataError::geometry(path, field, e))?
    } else {
        camera.clone()
    };
    Ok(LoadedImage {
        image: RgbImage { width: tw, height: th, data: img.into_raw() },
        camera,
        factor: (tw as f64 / cw as f64, th as f64 / ch as f64),
    })
}

/// A calibration pixel mapped to the loaded image (pixel-centre convention).
pub(crate) fn rescale_pixel(p: Point2<f64>, (sx, sy): (f64, f64)) -> Point2<f64> {
    Point2::new((p.x + 0.5) * sx - 0.5, (p.y + 0.5) * sy - 0.5)
}

/// Bilinear resampling of a map to `[h, w]` (pixel-centre convention, edges clamped).
pub(crate) fn resample(map: &Map2, h: usize, w: usize) -> Map2 {
    if map.shape() == [h, w] {
        return map.clone();
    }
    let (sx, sy) = (map.width as f64 / w as f64, map.height as f64 / h as f64);
    let mut data = Vec::with_capacity(h * w);
    for y in 0..h {
        let fy = ((y as f64 + 0.5) * sy - 0.5).clamp(0.0, (map.height - 1) as f64);
        let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
        let y1 = (y0 + 1).min(map.height - 1);
        for x in 0..w {
            let fx = ((x as f64 + 0.5) * sx - 0.5).clamp(0.0, (map.width - 1) as f64);
            let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
            let x1 = (x0 + 1).min(map.width - 1);
            let v = |yy: usize, xx: usize| map.get(yy, xx) as f64;
            let top = v(y0, x0) * (1.0 - tx) + v(y0, x1) * tx;
            let bottom = v(y1, x0) * (1.0 - tx) + v(y1, x1) * tx;
            data.push((top * (1.0 - ty) + bottom * ty) as f32);
        }
    }
    Map2 { height: h, width: w, data }
}

/// Loads the prior for a view from `<prior_dir>/<relative stem>.npy` or `.png`, resampled to
/// the image size; `Ok(None)` when no prior directory is configured.
pub(crate) fn load_prior(
    options: &LoadOptions,
    relative_stem: &Path,
    field: &str,
    hw: [usize; 2],
) -> Result<Option<Map2>, DataError> {
    let Some(dir) = &options.prior_dir else { return Ok(None) };
    let npy_path = dir.join(relative_stem).with_extension("npy");
    let png_path = dir.join(relative_stem).with_extension("png");
    let map = if npy_path.exists() {
        crate::npy::read_map2(&npy_path, field, None)?
    } else if png_path.exists() {
        let img = decode_image(&png_path, field)?;
        let (w, h) = (img.width() as usize, img.height() as usize);
        let data = img.to_luma16().into_raw().into_iter().map(|v| v as f32 / 65535.0).collect();
        Map2 { height: h, width: w, data }
    } else {
        return Err(DataError::MissingFile { path: npy_path, field: format!("{field} (or .png)") });
    };
    if map.height == 0 || map.width == 0 {
        return Err(DataError::invalid(dir.join(relative_stem), field, "empty prior"));
    }
    Ok(Some(resample(&map, hw[0], hw[1])))
}

/// The default scene box around annotated heads (see the module docs).
pub(crate) fn derive_box(
    heads: &[Point3<f64>],
    options: &LoadOptions,
    source: &Path,
) -> Result<Aabb, DataError> {
    if let Some(b) = options.scene_box {
        return Ok(b);
    }
    if heads.is_empty() {
        return Err(DataError::invalid(
            source,
            "heads",
            "no annotated head to derive a scene box from; pass LoadOptions::scene_box",
        ));
    }
    let m = options.box_margin_m;
    let (mut lo, mut hi) = (heads[0], heads[0]);
    for h in heads {
        lo = lo.inf(h);
        hi = hi.sup(h);
    }
    Aabb::new(
        Point3::new(lo.x - m, lo.y - m, 0.0f64.min(lo.z - 0.3)),
        Point3::new(hi.x + m, hi.y + m, (hi.z + 0.3).max(2.2)),
    )
    .map_err(|e| DataError::geometry(source, "scene_box", e))
}

/// Checks that every camera sees its scene box.
pub(crate) fn check_cameras(
    cameras: &[(String, Camera)],
    scene_box: &Aabb,
    scene: &str,
    source: &Path,
) -> Result<(), DataError> {
    for (id, cam) in cameras {
        if !camera_sees_box(cam, scene_box) {
            return Err(DataError::CameraSeesNoSceneBox {
                path: source.to_path_buf(),
                field: format!("camera {id}"),
                camera: id.clone(),
                scene: scene.to_string(),
            });
        }
    }
    Ok(())
}

/// One view of a real frame before its density maps are built.
pub(crate) struct RawView {
    pub camera_id: String,
    pub loaded: LoadedImage,
    pub prior: Option<Map2>,
    pub heads: Vec<HeadObservation>,
}

/// Identity of a real frame.
pub(crate) struct FrameMeta {
    pub id: String,
    pub scene: String,
    pub time_index: u32,
    pub scene_box: Aabb,
}

/// Builds the sample from loaded views, heads and the heads that count for the scene.
pub(crate) fn assemble(
    meta: FrameMeta,
    raw: Vec<RawView>,
    heads_world: Vec<Point3<f64>>,
    counted: &[Point3<f64>],
    spec: &DensitySpec,
) -> Result<LabeledFrame, DataError> {
    let mut views = Vec::with_capacity(raw.len());
    let mut labels = Vec::with_capacity(raw.len());
    for r in raw {
        let cam = &r.loaded.camera;
        let inside: Vec<Point2<f64>> = r.heads.iter().filter(|h| h.in_image).map(|h| h.pixel).collect();
        labels.push(ViewLabels {
            count: inside.len(),
            density: image_density(&inside, cam.width, cam.height, spec),
            heads: r.heads,
            depth: None,
            instance_mask: None,
        });
        views.push(View {
            camera_id: r.camera_id,
            camera: r.loaded.camera,
            image: r.loaded.image,
            depth_prior: r.prior,
        });
    }
    let FrameMeta { id, scene, time_index, scene_box } = meta;
    let counted_in_box: Vec<Point3<f64>> =
        counted.iter().filter(|p| scene_box.contains(p)).copied().collect();
    let labels = Labels {
        scene_count: counted_in_box.len(),
        ground_density: ground_density(&counted_in_box, &scene_box, spec),
        volume_density: volume_density(&counted_in_box, &scene_box, spec),
        heads_world,
        views: labels,
    };
    LabeledFrame::new(Frame { id, scene, time_index, scene_box, views }, labels)
}

/// Observations of annotated pixels (in calibration pixels) in a loaded view.
pub(crate) fn observations(
    points: &[Point2<f64>],
    loaded: &LoadedImage,
    world_index: impl Fn(usize) -> Option<usize>,
) -> Vec<HeadObservation> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let pixel = rescale_pixel(*p, loaded.factor);
            HeadObservation {
                world_index: world_index(i),
                pixel,
                in_image: loaded.camera.contains_pixel(&pixel),
                occluded: None,
            }
        })
        .collect()
}

/// One file's entry of a VIA 2 project holding head points: its key (file name and size, as
/// VIA writes it) and its value. Used to write example layouts and test fixtures.
pub(crate) fn via_entry(name: &str, size: u64, points: &[Point2<f64>]) -> (String, serde_json::Value) {
    let regions: Vec<serde_json::Value> = points
        .iter()
        .map(|p| {
            serde_json::json!({"shape_attributes": {"name": "point", "cx": p.x, "cy": p.y}, "region_attributes": {}})
        })
        .collect();
    let entry =
        serde_json::json!({"filename": name, "size": size, "regions": regions, "file_attributes": {}});
    (format!("{name}{size}"), entry)
}

/// Writes `text` to `path`, creating its directory first.
pub(crate) fn write_text(path: &Path, text: String) -> Result<(), DataError> {
    create_parent(path)?;
    std::fs::write(path, text).map_err(|e| DataError::io(path, e))
}

/// Creates the directory `path` will be written into.
pub(crate) fn create_parent(path: &Path) -> Result<(), DataError> {
    match path.parent() {
        Some(dir) => std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e)),
        None => Ok(()),
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;

    /// Writes a VIA 2 project with the given points per file name.
    pub(crate) fn write_via(path: &Path, files: &[(String, Vec<Point2<f64>>)]) {
        let mut obj = serde_json::Map::new();
        for (name, pts) in files {
            let (key, entry) = via_entry(name, 12345, pts);
            obj.insert(key, entry);
        }
        write_text(path, serde_json::Value::Object(obj).to_string()).unwrap();
    }

    /// Writes a grey JPEG.
    pub(crate) fn write_jpeg(path: &Path, w: u32, h: u32) {
        create_parent(path).unwrap();
        image::RgbImage::from_pixel(w, h, image::Rgb([120, 130, 140])).save(path).unwrap();
    }

    #[test]
    fn via_1_and_2_exports_parse() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("via.json");
        std::fs::write(
            &p,
            r#"{"a.jpg1": {"filename": "a.jpg", "regions": {"0": {"shape_attributes": {"name": "point", "cx": 3, "cy": 4}}}},
               "b.jpg2": {"filename": "b.jpg", "regions": [{"shape_attributes": {"name": "circle", "cx": 1.5, "cy": 2, "r": 3}},
                                                      {"shape_attributes": {"name": "rect", "x": 1, "y": 2}}]}}"#,
        )
        .unwrap();
        let v = read_via(&p).unwrap();
        assert_eq!(v["a.jpg"], vec![Point2::new(3.0, 4.0)]);
        assert_eq!(v["b.jpg"], vec![Point2::new(1.5, 2.0)]);
    }

    #[test]
    fn resampling_keeps_constants_and_means() {
        let m = Map2 { height: 2, width: 2, data: vec![1.0, 1.0, 1.0, 1.0] };
        let r = resample(&m, 5, 7);
        assert!(r.data.iter().all(|v| (v - 1.0).abs() < 1e-6));
        let ramp = Map2 { height: 1, width: 4, data: vec![0.0, 1.0, 2.0, 3.0] };
        let r = resample(&ramp, 1, 8);
        assert!((r.data.iter().sum::<f32>() / 8.0 - 1.5).abs() < 1e-6);
    }
}
