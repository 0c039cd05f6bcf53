//! Depth priors: what their values mean ([`DepthPriorKind`], declared per dataset) and where they
//! come from.
//!
//! Providers:
//! 1. the synthetic generator's monocular-like relative-disparity prior (inline `depth_prior`
//!    files of the dataset manifest, [`crate::synth`]);
//! 2. a **prior set**: files beside a dataset, one per view per frame, described by a small
//!    manifest `prior.json` ([`PriorSet`], [`PriorSetWriter`]; layout in the crate docs);
//! 3. a **geometric prior** from the calibration alone: the metric depth at which each pixel's
//!    ray meets the ground plane `z = 0`, capped at the ray's exit from the scene box
//!    ([`geometric_prior`], [`with_geometric_priors`]);
//! 4. a monocular depth network run from an ONNX file (the `sslcounter-prior` crate and
//!    `sslcounter depth-prior`), which writes a prior set.
//!
//! The training depth loss is chosen from the kind: plain MSE for metric depth,
//! scale-and-shift-invariant MSE in depth space for relative depth, and in disparity space for
//! relative disparity.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use nalgebra::Point2;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Camera};

use crate::array::Map2;
use crate::error::DataError;
use crate::format::{decode_image, safe_component};
use crate::npy;
use crate::sample::{Dataset, LabeledFrame, View};

/// What the values of a dataset's depth priors mean. Declared, never guessed: the training
/// depth loss is chosen from it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthPriorKind {
    /// Metric depth along each pixel's ray, metres (a geometric prior, a metric depth network,
    /// a depth sensor).
    MetricDepth,
    /// Depth up to an unknown per-image scale and shift (larger is farther).
    RelativeDepth,
    /// Inverse depth up to an unknown per-image scale and shift (larger is nearer): Depth
    /// Anything's output, and the synthetic generator's prior. The default, and what format
    /// version 1 manifests hold.
    #[default]
    RelativeDisparity,
}

impl DepthPriorKind {
    /// All kinds.
    pub const ALL: [DepthPriorKind; 3] =
        [DepthPriorKind::MetricDepth, DepthPriorKind::RelativeDepth, DepthPriorKind::RelativeDisparity];

    /// The name used in manifests: `metric_depth`, `relative_depth` or `relative_disparity`.
    pub fn name(self) -> &'static str {
        match self {
            DepthPriorKind::MetricDepth => "metric_depth",
            DepthPriorKind::RelativeDepth => "relative_depth",
            DepthPriorKind::RelativeDisparity => "relative_disparity",
        }
    }

    /// Whether the values are metric (no unknown scale and shift).
    pub fn is_metric(self) -> bool {
        self == DepthPriorKind::MetricDepth
    }
}

impl std::fmt::Display for DepthPriorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DepthPriorKind {
    type Err = DataError;

    /// Parses a kind's name, with `-` or `_` between words.
    fn from_str(s: &str) -> Result<Self, DataError> {
        let norm = s.trim().replace('-', "_");
        Self::ALL.into_iter().find(|k| k.name() == norm).ok_or_else(|| {
            DataError::config(
                "depth prior kind",
                format!("unknown kind '{s}' (metric_depth, relative_depth, relative_disparity)"),
            )
        })
    }
}

/// How the files of a prior set store values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorEncoding {
    /// `.npy` float32 `[h, w]`: value = stored float x `scale`.
    Npy,
    /// 16-bit greyscale `.png`: value = stored integer (0 ..= 65535) x `scale`.
    Png16,
}

impl PriorEncoding {
    /// The file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            PriorEncoding::Npy => "npy",
            PriorEncoding::Png16 => "png",
        }
    }
}

/// The size of a prior set's files.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorResolution {
    /// Every file has the size of its view's image.
    Image,
    /// Every file is `width x height`; it is resampled bilinearly to the image on read.
    Fixed {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
}

/// The version of `prior.json` this build writes and reads.
pub const PRIOR_FORMAT_VERSION: u64 = 1;
/// The file name of a prior set's manifest.
pub const PRIOR_MANIFEST: &str = "prior.json";

/// A prior set's manifest, `prior.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorSetManifest {
    /// [`PRIOR_FORMAT_VERSION`].
    pub prior_format_version: u64,
    /// What the values mean.
    pub kind: DepthPriorKind,
    /// How the files store values.
    pub encoding: PriorEncoding,
    /// value = stored x `scale` (finite, > 0; metres per unit for metric depth).
    pub scale: f64,
    /// The size of the files.
    pub resolution: PriorResolution,
    /// Free-form provenance (model file, command).
    #[serde(default)]
    pub source: String,
}

impl PriorSetManifest {
    /// A manifest for `.npy` files at image resolution with scale 1.
    pub fn npy(kind: DepthPriorKind, source: impl Into<String>) -> Self {
        Self {
            prior_format_version: PRIOR_FORMAT_VERSION,
            kind,
            encoding: PriorEncoding::Npy,
            scale: 1.0,
            resolution: PriorResolution::Image,
            source: source.into(),
        }
    }

    fn validate(&self, path: &Path) -> Result<(), DataError> {
        if self.prior_format_version != PRIOR_FORMAT_VERSION {
            return Err(DataError::invalid(
                path,
                "prior_format_version",
                format!(
                    "unknown version {} (this build reads version {PRIOR_FORMAT_VERSION})",
                    self.prior_format_version
                ),
            ));
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(DataError::invalid(
                path,
                "scale",
                format!("must be finite and > 0, got {}", self.scale),
            ));
        }
        if let PriorResolution::Fixed { width, height } = self.resolution {
            if width == 0 || height == 0 {
                return Err(DataError::invalid(path, "resolution", "width and height must be at least 1"));
            }
        }
        Ok(())
    }
}

/// The file of one view's prior inside a prior set, relative to the set's directory:
/// `<frame id>/<view index, two digits>-<camera id>.<npy | png>` (ids made path-safe as in the
/// dataset's own layout).
pub fn prior_file(frame_id: &str, view_index: usize, camera_id: &str, encoding: PriorEncoding) -> PathBuf {
    PathBuf::from(safe_component(frame_id)).join(format!(
        "{view_index:02}-{}.{}",
        safe_component(camera_id),
        encoding.extension()
    ))
}

/// A prior set on disk: `prior.json` and one file per view per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorSet {
    dir: PathBuf,
    manifest: PriorSetManifest,
}

impl PriorSet {
    /// Opens and validates `dir/prior.json`.
    pub fn open(dir: &Path) -> Result<Self, DataError> {
        let path = dir.join(PRIOR_MANIFEST);
        if !path.exists() {
            return Err(DataError::MissingFile { path, field: "prior set manifest".into() });
        }
        let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
        let manifest: PriorSetManifest =
            serde_json::from_str(&text).map_err(|e| DataError::Json { path: path.clone(), source: e })?;
        manifest.validate(&path)?;
        Ok(Self { dir: dir.to_path_buf(), manifest })
    }

    /// The set's directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The set's manifest.
    pub fn manifest(&self) -> &PriorSetManifest {
        &self.manifest
    }

    /// What the values mean.
    pub fn kind(&self) -> DepthPriorKind {
        self.manifest.kind
    }

    /// The path of one view's file.
    pub fn path_of(&self, frame_id: &str, view_index: usize, camera_id: &str) -> PathBuf {
        self.dir.join(prior_file(frame_id, view_index, camera_id, self.manifest.encoding))
    }

    /// Reads one view's prior and returns it at the image size `(width, height)`: decoded,
    /// checked against the declared resolution, scaled, checked finite, and resampled when the
    /// set's resolution is fixed. A file that resolves outside the set's directory (a symbolic
    /// link pointing elsewhere) is refused. Errors name the file and `field`.
    pub fn read(
        &self,
        frame_id: &str,
        view_index: usize,
        camera_id: &str,
        (width, height): (u32, u32),
        field: &str,
    ) -> Result<Map2, DataError> {
        // The file must stay inside the set's directory, symbolic links included.
        let relative = prior_file(frame_id, view_index, camera_id, self.manifest.encoding);
        let path = crate::format::resolve_inside(
            &relative.to_string_lossy(),
            &self.dir,
            &self.dir.join(PRIOR_MANIFEST),
            field,
        )?;
        let (fw, fh) = match self.manifest.resolution {
            PriorResolution::Image => (width, height),
            PriorResolution::Fixed { width, height } => (width, height),
        };
        let hw = [fh as usize, fw as usize];
        let scale = self.manifest.scale;
        let mut map = match self.manifest.encoding {
            PriorEncoding::Npy => npy::read_map2(&path, field, Some(hw))?,
            PriorEncoding::Png16 => read_grey16(&path, field, hw, true)?,
        };
        for (index, v) in map.data.iter_mut().enumerate() {
            let scaled = (f64::from(*v) * scale) as f32;
            if !scaled.is_finite() {
                return Err(DataError::NonFinite { path, field: field.into(), index, value: scaled });
            }
            *v = scaled;
        }
        Ok(map.resampled(height as usize, width as usize))
    }
}

/// A greyscale PNG as raw 16-bit integers, checked to be `hw`; with `require_16_bit`, 8-bit
/// files are refused (their integers would silently mean 257 times less).
pub(crate) fn read_grey16(
    path: &Path,
    field: &str,
    hw: [usize; 2],
    require_16_bit: bool,
) -> Result<Map2, DataError> {
    let img = decode_image(path, field)?;
    let (w, h) = (img.width(), img.height());
    if require_16_bit && !matches!(img, image::DynamicImage::ImageLuma16(_)) {
        return Err(DataError::ImageDecode {
            path: path.to_path_buf(),
            field: field.to_string(),
            detail: format!("prior PNGs must be 16-bit greyscale, found {:?}", img.color()),
        });
    }
    if [h as usize, w as usize] != hw {
        return Err(DataError::WrongImageSize {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected_width: hw[1] as u32,
            expected_height: hw[0] as u32,
            found_width: w,
            found_height: h,
        });
    }
    let data = img.to_luma16().into_raw().into_iter().map(f32::from).collect();
    Ok(Map2 { height: hw[0], width: hw[1], data })
}

/// Writes a prior set: files with [`PriorSetWriter::write`], then `prior.json` on
/// [`PriorSetWriter::finish`] (so a set without its manifest is visibly incomplete).
#[derive(Debug)]
pub struct PriorSetWriter {
    dir: PathBuf,
    manifest: PriorSetManifest,
}

impl PriorSetWriter {
    /// Starts a prior set in `dir` (created if needed).
    pub fn create(dir: &Path, manifest: PriorSetManifest) -> Result<Self, DataError> {
        manifest.validate(&dir.join(PRIOR_MANIFEST))?;
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        Ok(Self { dir: dir.to_path_buf(), manifest })
    }

    /// Writes one view's prior (values as they are meant, before `scale`) and returns its path.
    /// Refuses non-finite values, a map whose size differs from a fixed resolution, and, for
    /// PNGs, values that `scale` cannot represent in 0 ..= 65535.
    pub fn write(
        &self,
        frame_id: &str,
        view_index: usize,
        camera_id: &str,
        map: &Map2,
    ) -> Result<PathBuf, DataError> {
        let path = self.dir.join(prior_file(frame_id, view_index, camera_id, self.manifest.encoding));
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        }
        if let PriorResolution::Fixed { width, height } = self.manifest.resolution {
            if map.shape() != [height as usize, width as usize] {
                return Err(DataError::WrongShape {
                    path,
                    field: "prior".into(),
                    expected: vec![height as usize, width as usize],
                    found: map.shape().to_vec(),
                });
            }
        }
        if let Some((index, &value)) = map.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(DataError::NonFinite { path, field: "prior".into(), index, value });
        }
        let scale = self.manifest.scale;
        match self.manifest.encoding {
            PriorEncoding::Npy => {
                let stored: Vec<f32> = map.data.iter().map(|&v| (f64::from(v) / scale) as f32).collect();
                npy::write_f32(&path, &map.shape(), &stored)?;
            }
            PriorEncoding::Png16 => {
                let mut stored = Vec::with_capacity(map.data.len());
                for &v in &map.data {
                    let s = (f64::from(v) / scale).round();
                    if !(0.0..=65535.0).contains(&s) {
                        return Err(DataError::invalid(
                            &path,
                            "prior",
                            format!("value {v} / scale {scale} does not fit a 16-bit PNG (0 ..= 65535)"),
                        ));
                    }
                    stored.push(s as u16);
                }
                let buf: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
                    image::ImageBuffer::from_raw(map.width as u32, map.height as u32, stored)
                        .ok_or_else(|| DataError::invalid(&path, "prior", "buffer size does not match"))?;
                buf.save_with_format(&path, image::ImageFormat::Png)
                    .map_err(|e| DataError::invalid(&path, "prior", format!("cannot write PNG: {e}")))?;
            }
        }
        Ok(path)
    }

    /// Writes `prior.json` and returns the finished set.
    pub fn finish(self) -> Result<PriorSet, DataError> {
        let path = self.dir.join(PRIOR_MANIFEST);
        let text = serde_json::to_string_pretty(&self.manifest)
            .map_err(|e| DataError::Json { path: path.clone(), source: e })?;
        std::fs::write(&path, text).map_err(|e| DataError::io(&path, e))?;
        Ok(PriorSet { dir: self.dir, manifest: self.manifest })
    }
}

/// The geometric prior of a camera: per pixel, the metric distance along its ray (the renderer's
/// depth) to where the ray meets the ground plane `z = 0`, capped at the ray's exit from
/// `scene_box`; 0 (no prior) where the ray misses the box. Needs nothing but the calibration.
pub fn geometric_prior(camera: &Camera, scene_box: &Aabb) -> Map2 {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut map = Map2::zeros(h, w);
    for y in 0..h {
        for x in 0..w {
            let ray = camera.pixel_to_ray(Point2::new(x as f64, y as f64));
            let Some((near, far)) = scene_box.intersect(&ray) else { continue };
            let dz = ray.direction.z;
            let ground = if dz < -1e-12 { -ray.origin.z / dz } else { f64::INFINITY };
            if ground < near {
                // The ray meets the ground before it reaches the box: it never sees the box.
                continue;
            }
            let t = ground.min(far);
            if t.is_finite() && t > 0.0 {
                *map.get_mut(y, x) = t as f32;
            }
        }
    }
    map
}

/// Replaces every view's prior with `prior(frame, view index, view)` and declares `kind`.
pub fn replace_priors(
    dataset: &Dataset,
    kind: DepthPriorKind,
    mut prior: impl FnMut(&crate::sample::Frame, usize, &View) -> Result<Option<Map2>, DataError>,
) -> Result<Dataset, DataError> {
    let mut samples = Vec::with_capacity(dataset.samples.len());
    for s in &dataset.samples {
        let mut frame = s.frame().clone();
        let mut priors = Vec::with_capacity(frame.views.len());
        for (i, v) in frame.views.iter().enumerate() {
            priors.push(prior(&frame, i, v)?);
        }
        for (v, p) in frame.views.iter_mut().zip(priors) {
            v.depth_prior = p;
        }
        samples.push(LabeledFrame::new(frame, s.labels().clone())?);
    }
    Ok(Dataset { samples, depth_prior: kind, ..dataset.clone() })
}

/// The dataset with every view's prior replaced by its [`geometric_prior`] (kind metric depth).
pub fn with_geometric_priors(dataset: &Dataset) -> Result<Dataset, DataError> {
    replace_priors(dataset, DepthPriorKind::MetricDepth, |frame, _, view| {
        Ok(Some(geometric_prior(&view.camera, &frame.scene_box)))
    })
}

impl PriorSet {
    /// The dataset with every view's prior read from this set (and its kind declared).
    pub fn apply(&self, dataset: &Dataset) -> Result<Dataset, DataError> {
        replace_priors(dataset, self.kind(), |frame, i, view| {
            let field = format!("frame {} view {i} prior", frame.id);
            self.read(&frame.id, i, &view.camera_id, (view.camera.width, view.camera.height), &field)
                .map(Some)
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::synth::{generate, Preset, Size, SynthConfig};

    fn tiny() -> Dataset {
        generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 5)).unwrap()
    }

    #[test]
    fn kinds_parse_and_print() {
        for k in DepthPriorKind::ALL {
            assert_eq!(k.name().parse::<DepthPriorKind>().unwrap(), k);
            assert_eq!(k.name().replace('_', "-").parse::<DepthPriorKind>().unwrap(), k);
            assert_eq!(serde_json::to_value(k).unwrap(), serde_json::json!(k.name()));
        }
        assert!("metric".parse::<DepthPriorKind>().unwrap_err().to_string().contains("unknown kind"));
        assert_eq!(DepthPriorKind::default(), DepthPriorKind::RelativeDisparity);
    }

    #[test]
    fn geometric_prior_meets_the_ground_inside_the_box() {
        let d = tiny();
        let f = d.samples[0].frame();
        let v = &f.views[0];
        let map = geometric_prior(&v.camera, &f.scene_box);
        assert_eq!(map.shape(), [v.camera.height as usize, v.camera.width as usize]);
        let mut on_ground = 0;
        for y in 0..map.height {
            for x in 0..map.width {
                let t = f64::from(map.get(y, x));
                let ray = v.camera.pixel_to_ray(Point2::new(x as f64, y as f64));
                match f.scene_box.intersect(&ray) {
                    None => assert_eq!(t, 0.0),
                    Some((near, far)) => {
                        assert!(t >= near - 1e-4 && t <= far + 1e-4, "{t} outside [{near}, {far}]");
                        let p = ray.at(t);
                        if p.z.abs() < 1e-3 {
                            on_ground += 1;
                        }
                    }
                }
            }
        }
        assert!(on_ground > map.data.len() / 4, "most rays of a downward camera meet the ground");
        let g = with_geometric_priors(&d).unwrap();
        assert_eq!(g.depth_prior, DepthPriorKind::MetricDepth);
        assert_eq!(g.samples[0].frame().views[0].depth_prior.as_ref(), Some(&map));
        assert_eq!(g.samples[0].labels().scene_count, d.samples[0].labels().scene_count);
    }

    #[test]
    fn prior_sets_round_trip_as_npy_and_png() {
        let d = tiny();
        let dir = tempfile::tempdir().unwrap();
        for (encoding, scale, tol) in [(PriorEncoding::Npy, 2.0, 1e-6), (PriorEncoding::Png16, 1e-4, 1e-4)] {
            let set_dir = dir.path().join(encoding.extension());
            let manifest = PriorSetManifest {
                encoding,
                scale,
                ..PriorSetManifest::npy(DepthPriorKind::RelativeDisparity, "test")
            };
            let w = PriorSetWriter::create(&set_dir, manifest).unwrap();
            for s in &d.samples {
                for (i, v) in s.frame().views.iter().enumerate() {
                    w.write(&s.frame().id, i, &v.camera_id, v.depth_prior.as_ref().unwrap()).unwrap();
                }
            }
            let set = w.finish().unwrap();
            let back = PriorSet::open(&set_dir).unwrap().apply(&d).unwrap();
            assert_eq!(set.kind(), back.depth_prior);
            for (a, b) in d.samples.iter().zip(&back.samples) {
                for (va, vb) in a.frame().views.iter().zip(&b.frame().views) {
                    let (pa, pb) = (va.depth_prior.as_ref().unwrap(), vb.depth_prior.as_ref().unwrap());
                    let err = pa.data.iter().zip(&pb.data).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
                    assert!(err <= tol as f32, "{encoding:?}: max error {err}");
                }
            }
        }
    }

    #[test]
    fn fixed_resolution_files_are_resampled_to_the_image() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = PriorSetManifest {
            resolution: PriorResolution::Fixed { width: 4, height: 2 },
            ..PriorSetManifest::npy(DepthPriorKind::RelativeDepth, "")
        };
        let w = PriorSetWriter::create(dir.path(), manifest).unwrap();
        w.write("f", 0, "c", &Map2::from_vec(2, 4, vec![1.0; 8]).unwrap()).unwrap();
        let err = w.write("f", 1, "c", &Map2::zeros(3, 3)).unwrap_err();
        assert!(matches!(err, DataError::WrongShape { .. }), "{err}");
        let set = w.finish().unwrap();
        let m = set.read("f", 0, "c", (8, 6), "p").unwrap();
        assert_eq!(m.shape(), [6, 8]);
        assert!(m.data.iter().all(|&v| (v - 1.0).abs() < 1e-6));
    }

    #[test]
    fn bad_prior_files_name_the_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let w = PriorSetWriter::create(dir.path(), PriorSetManifest::npy(DepthPriorKind::MetricDepth, ""))
            .unwrap();
        let err = w.write("f", 0, "c", &Map2::from_vec(1, 2, vec![1.0, f32::NAN]).unwrap()).unwrap_err();
        assert!(matches!(err, DataError::NonFinite { index: 1, .. }), "{err}");
        w.write("f", 0, "c", &Map2::zeros(2, 3)).unwrap();
        let set = w.finish().unwrap();
        // Missing file.
        let err = set.read("f", 1, "c", (3, 2), "frames[0].views[1].prior").unwrap_err();
        assert!(matches!(err, DataError::MissingFile { .. }), "{err}");
        let msg = err.to_string();
        assert!(msg.contains("01-c.npy") && msg.contains("frames[0].views[1].prior"), "{msg}");
        // Mis-sized file.
        let err = set.read("f", 0, "c", (4, 2), "frames[0].views[0].prior").unwrap_err();
        assert!(matches!(err, DataError::WrongShape { .. }), "{err}");
        assert!(err.to_string().contains("00-c.npy"), "{err}");
        // Non-finite values written by someone else.
        npy::write_f32(&set.path_of("f", 0, "c"), &[2, 3], &[0.0, 1.0, f32::INFINITY, 0.0, 0.0, 0.0])
            .unwrap();
        let err = set.read("f", 0, "c", (3, 2), "frames[0].views[0].prior").unwrap_err();
        assert!(matches!(err, DataError::NonFinite { index: 2, .. }), "{err}");
        assert!(err.to_string().contains("00-c.npy"), "{err}");
        // A bad manifest.
        std::fs::write(dir.path().join(PRIOR_MANIFEST), r#"{"prior_format_version": 1, "kind": "metric"}"#)
            .unwrap();
        let err = PriorSet::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("prior.json") && err.contains("unknown variant `metric`"), "{err}");
        let bad_scale =
            PriorSetManifest { scale: 0.0, ..PriorSetManifest::npy(DepthPriorKind::MetricDepth, "") };
        std::fs::write(dir.path().join(PRIOR_MANIFEST), serde_json::to_string(&bad_scale).unwrap()).unwrap();
        let err = PriorSet::open(dir.path()).unwrap_err().to_string();
        assert!(err.contains("prior.json: scale"), "{err}");
    }

    #[test]
    fn png_values_out_of_range_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let manifest = PriorSetManifest {
            encoding: PriorEncoding::Png16,
            scale: 1e-3,
            ..PriorSetManifest::npy(DepthPriorKind::MetricDepth, "")
        };
        let w = PriorSetWriter::create(dir.path(), manifest).unwrap();
        let err = w.write("f", 0, "c", &Map2::from_vec(1, 1, vec![100.0]).unwrap()).unwrap_err();
        assert!(err.to_string().contains("does not fit a 16-bit PNG"), "{err}");
        // An 8-bit PNG where a 16-bit one is declared.
        let w = w.finish().unwrap();
        image::GrayImage::new(1, 1).save(w.path_of("f", 0, "c")).unwrap();
        let err = w.read("f", 0, "c", (1, 1), "p").unwrap_err().to_string();
        assert!(err.contains("16-bit greyscale"), "{err}");
    }
}
