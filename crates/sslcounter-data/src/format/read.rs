//! Reading a dataset directory: the manifest validated up front, frames loaded on demand.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Point2, Point3};
use sslcounter_geometry::{Aabb, Camera};

use super::images::{read_mask, read_prior, read_rgb};
use super::manifest::*;
use super::paths::{check_relative, resolve_inside};
use super::{FORMAT_VERSION, MANIFEST};
use crate::error::DataError;
use crate::npy;
use crate::prior::DepthPriorKind;
use crate::prior::PriorSet;
use crate::sample::{Dataset, Frame, HeadObservation, LabeledFrame, Labels, Splits, View, ViewLabels};

/// Reads and validates the manifest of a dataset directory, with its cameras; frames are loaded
/// on demand with [`DatasetReader::load`].
#[derive(Debug, Clone)]
pub struct DatasetReader {
    dir: PathBuf,
    manifest_path: PathBuf,
    manifest: Manifest,
    /// Per scene: box and cameras by id.
    scenes: BTreeMap<String, (Aabb, BTreeMap<String, Camera>)>,
    splits: Splits,
    priors: PriorSource,
}

/// Where a reader takes the views' depth priors from.
#[derive(Debug, Clone)]
enum PriorSource {
    /// The manifest's per-view `depth_prior` files.
    Inline,
    /// A prior set.
    Set(PriorSet),
    /// Nowhere: views load without priors.
    Skip,
}

/// Every file a frame record names, with its manifest field (`frames[i].views[j].image`, ...).
fn frame_paths(f: &FrameRecord, fi: usize) -> Vec<(String, &str)> {
    let field = format!("frames[{fi}]");
    let mut out = vec![
        (format!("{field}.ground_density"), f.ground_density.as_str()),
        (format!("{field}.volume_density"), f.volume_density.as_str()),
    ];
    for (vi, v) in f.views.iter().enumerate() {
        let vf = format!("{field}.views[{vi}]");
        out.push((format!("{vf}.image"), v.image.as_str()));
        out.push((format!("{vf}.density"), v.density.as_str()));
        for (name, p) in
            [("depth_prior", &v.depth_prior), ("depth", &v.depth), ("instance_mask", &v.instance_mask)]
        {
            if let Some(p) = p {
                out.push((format!("{vf}.{name}"), p.as_str()));
            }
        }
    }
    out
}

impl DatasetReader {
    /// Opens `dir/manifest.json`, validating the format version, density spec, scene boxes,
    /// cameras (each must see part of its scene box), frame references and splits.
    /// Views load with the manifest's active prior set when it names one (an error when that
    /// set does not open), else with their `depth_prior` files.
    pub fn open(dir: &Path) -> Result<Self, DataError> {
        let manifest_path = dir.join(MANIFEST);
        let manifest = parse_manifest(&manifest_path)?;
        Self::validated(dir, manifest_path, manifest)?.with_active_priors()
    }

    /// Opens and validates `dir/manifest.json` as [`DatasetReader::open`] does, but loads views
    /// without any prior and leaves the manifest's prior set alone: for computing new priors,
    /// even when the active set is missing or broken.
    pub fn open_without_priors(dir: &Path) -> Result<Self, DataError> {
        let manifest_path = dir.join(MANIFEST);
        let manifest = parse_manifest(&manifest_path)?;
        Ok(Self::validated(dir, manifest_path, manifest)?.without_priors())
    }

    /// Validates a manifest given as text, as [`DatasetReader::open`] does for
    /// `dir/manifest.json` (without reading it); frames are loaded from `dir`.
    pub fn from_manifest_text(dir: &Path, text: &str) -> Result<Self, DataError> {
        let manifest_path = dir.join(MANIFEST);
        let manifest = parse_manifest_text(text, &manifest_path)?;
        Self::validated(dir, manifest_path, manifest)?.with_active_priors()
    }

    fn validated(dir: &Path, manifest_path: PathBuf, manifest: Manifest) -> Result<Self, DataError> {
        let mp = &manifest_path;
        manifest.density.validate().map_err(|e| DataError::invalid(mp, "density", e.to_string()))?;
        let mut scenes = BTreeMap::new();
        for (si, s) in manifest.scenes.iter().enumerate() {
            let field = format!("scenes[{si}]");
            // The same validation as a rig file's: box, cameras, visibility, unique ids.
            let rig = crate::rig::Rig::from_record(s, mp, &field)?;
            let (b, cams) = (rig.scene_box, rig.cameras.into_iter().collect::<BTreeMap<_, _>>());
            if scenes.insert(s.name.clone(), (b, cams)).is_some() {
                return Err(DataError::invalid(mp, field, format!("duplicate scene name '{}'", s.name)));
            }
        }
        let mut index = BTreeMap::new();
        for (fi, f) in manifest.frames.iter().enumerate() {
            let field = format!("frames[{fi}]");
            let Some((_, cams)) = scenes.get(&f.scene) else {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.scene"),
                    format!("unknown scene '{}'", f.scene),
                ));
            };
            if f.views.is_empty() {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.views"),
                    format!("frame '{}' has no views; a frame needs at least one", f.id),
                ));
            }
            for (vi, v) in f.views.iter().enumerate() {
                if !cams.contains_key(&v.camera) {
                    return Err(DataError::invalid(
                        mp,
                        format!("{field}.views[{vi}].camera"),
                        format!("unknown camera '{}' in scene '{}'", v.camera, f.scene),
                    ));
                }
            }
            for (name, rel) in frame_paths(f, fi) {
                check_relative(rel, dir, mp, &name)?;
            }
            if index.insert(f.id.clone(), fi).is_some() {
                return Err(DataError::invalid(
                    mp,
                    format!("{field}.id"),
                    format!("duplicate frame id '{}'", f.id),
                ));
            }
        }
        let mut splits = Splits::default();
        let mut seen = vec![false; manifest.frames.len()];
        for (name, ids, out) in [
            ("train", &manifest.splits.train, &mut splits.train),
            ("val", &manifest.splits.val, &mut splits.val),
            ("test", &manifest.splits.test, &mut splits.test),
        ] {
            for id in ids {
                let Some(&i) = index.get(id) else {
                    return Err(DataError::invalid(
                        mp,
                        format!("splits.{name}"),
                        format!("unknown frame id '{id}'"),
                    ));
                };
                if std::mem::replace(&mut seen[i], true) {
                    return Err(DataError::invalid(
                        mp,
                        format!("splits.{name}"),
                        format!("frame '{id}' is in two splits"),
                    ));
                }
                out.push(i);
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest_path,
            manifest,
            scenes,
            splits,
            priors: PriorSource::Inline,
        })
    }

    /// Takes the views' priors from the manifest's `prior_set` when it names one.
    fn with_active_priors(mut self) -> Result<Self, DataError> {
        if let Some(rel) = &self.manifest.prior_set {
            let set_dir = resolve_inside(rel, &self.dir, &self.manifest_path, "prior_set")?;
            let set = PriorSet::open(&set_dir).map_err(|e| {
                DataError::invalid(
                    &self.manifest_path,
                    "prior_set",
                    format!("cannot open prior set '{rel}': {e}"),
                )
            })?;
            self.priors = PriorSource::Set(set);
        }
        Ok(self)
    }

    /// Takes the views' priors from `set` instead of the manifest's files (or active prior set).
    pub fn with_prior_set(mut self, set: PriorSet) -> Self {
        self.priors = PriorSource::Set(set);
        self
    }

    /// Loads views without any prior (e.g. to compute new ones).
    pub fn without_priors(mut self) -> Self {
        self.priors = PriorSource::Skip;
        self
    }

    /// What the loaded priors mean: the prior set's kind, else the manifest's
    /// `depth_prior_kind`.
    pub fn depth_prior_kind(&self) -> DepthPriorKind {
        match &self.priors {
            PriorSource::Set(s) => s.kind(),
            PriorSource::Inline | PriorSource::Skip => self.manifest.depth_prior_kind,
        }
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The file a manifest field names, resolved inside the dataset directory
    /// ([`resolve_inside`]).
    fn resolve(&self, relative: &str, field: &str) -> Result<PathBuf, DataError> {
        resolve_inside(relative, &self.dir, &self.manifest_path, field)
    }

    /// Reads every frame into memory, validating everything (see the crate docs).
    pub fn read_all(&self) -> Result<Dataset, DataError> {
        let samples = (0..self.len()).map(|i| self.load(i)).collect::<Result<Vec<_>, _>>()?;
        let m = &self.manifest;
        Ok(Dataset {
            name: m.name.clone(),
            source: m.source.clone(),
            density: m.density,
            depth_prior: self.depth_prior_kind(),
            samples,
            splits: self.splits.clone(),
        })
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.manifest.frames.len()
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.manifest.frames.is_empty()
    }

    /// Frame indices per split.
    pub fn splits(&self) -> &Splits {
        &self.splits
    }

    /// Loads and validates frame `index` with its labels.
    pub fn load(&self, index: usize) -> Result<LabeledFrame, DataError> {
        let mp = &self.manifest_path;
        let f = self
            .manifest
            .frames
            .get(index)
            .ok_or_else(|| DataError::invalid(mp, "frames", format!("no frame {index}")))?;
        let field = format!("frames[{index}]");
        let (scene_box, cams) = self
            .scenes
            .get(&f.scene)
            .ok_or_else(|| DataError::invalid(mp, format!("{field}.scene"), "unknown scene"))?;
        let heads_world = self.heads_world(f, &field)?;
        let (mut views, mut view_labels) =
            (Vec::with_capacity(f.views.len()), Vec::with_capacity(f.views.len()));
        for (vi, v) in f.views.iter().enumerate() {
            let (view, labels) =
                self.load_view(f, vi, v, cams, heads_world.len(), &format!("{field}.views[{vi}]"))?;
            views.push(view);
            view_labels.push(labels);
        }
        let spec = &self.manifest.density;
        let ground_field = format!("{field}.ground_density");
        let ground_density = npy::read_map2(
            &self.resolve(&f.ground_density, &ground_field)?,
            &ground_field,
            Some(spec.ground_map_shape(scene_box)),
        )?;
        let volume_field = format!("{field}.volume_density");
        let volume_density = npy::read_volume3(
            &self.resolve(&f.volume_density, &volume_field)?,
            &volume_field,
            spec.volume_shape(),
        )?;
        let frame = Frame {
            id: f.id.clone(),
            scene: f.scene.clone(),
            time_index: f.time_index,
            scene_box: *scene_box,
            views,
        };
        let labels = Labels {
            heads_world,
            scene_count: f.scene_count,
            views: view_labels,
            ground_density,
            volume_density,
        };
        LabeledFrame::new(frame, labels)
    }

    /// The frame's heads in world coordinates, each finite (`field`: the frame's, for errors).
    fn heads_world(&self, f: &FrameRecord, field: &str) -> Result<Vec<Point3<f64>>, DataError> {
        f.heads_world
            .iter()
            .enumerate()
            .map(|(hi, h)| match h.iter().all(|v| v.is_finite()) {
                true => Ok(Point3::from(*h)),
                false => Err(DataError::invalid(
                    &self.manifest_path,
                    format!("{field}.heads_world[{hi}]"),
                    format!("non-finite {h:?}"),
                )),
            })
            .collect()
    }

    /// View `vi` of frame `f`: its image and prior, and its labels (density map, optional depth
    /// and instance mask, heads). `world_heads`: how many heads the frame has in world
    /// coordinates; `vf`: the view's field, for errors.
    fn load_view(
        &self,
        f: &FrameRecord,
        vi: usize,
        v: &ViewRecord,
        cams: &BTreeMap<String, Camera>,
        world_heads: usize,
        vf: &str,
    ) -> Result<(View, ViewLabels), DataError> {
        let camera = cams
            .get(&v.camera)
            .ok_or_else(|| DataError::invalid(&self.manifest_path, format!("{vf}.camera"), "unknown camera"))?
            .clone();
        let (w, h) = (camera.width, camera.height);
        let hw = [h as usize, w as usize];
        let image_field = format!("{vf}.image");
        let image = read_rgb(&self.resolve(&v.image, &image_field)?, &image_field, Some((w, h)))?;
        let density_field = format!("{vf}.density");
        let density = npy::read_map2(
            &self.resolve(&v.density, &density_field)?,
            &density_field,
            Some(self.manifest.density.image_map_shape(w, h)),
        )?;
        let depth_prior = match (&self.priors, &v.depth_prior) {
            (PriorSource::Inline, Some(p)) => {
                let field = format!("{vf}.depth_prior");
                Some(read_prior(&self.resolve(p, &field)?, &field, hw)?)
            }
            (PriorSource::Set(set), _) => {
                Some(set.read(&f.id, vi, &v.camera, (w, h), &format!("{vf} prior (prior set)"))?)
            }
            _ => None,
        };
        let depth = match &v.depth {
            Some(p) => {
                let field = format!("{vf}.depth");
                Some(npy::read_map2(&self.resolve(p, &field)?, &field, Some(hw))?)
            }
            None => None,
        };
        let instance_mask = match &v.instance_mask {
            Some(p) => {
                let field = format!("{vf}.instance_mask");
                Some(read_mask(&self.resolve(p, &field)?, &field, (w, h))?)
            }
            None => None,
        };
        let heads = self.view_heads(v, world_heads, vf)?;
        let view = View { camera_id: v.camera.clone(), camera, image, depth_prior };
        Ok((view, ViewLabels { heads, count: v.count, density, depth, instance_mask }))
    }

    /// A view's head observations, checked: finite pixels, world indices in range, and as many
    /// heads in the image as the view's `count` says (when it lists heads at all).
    fn view_heads(
        &self,
        v: &ViewRecord,
        world_heads: usize,
        vf: &str,
    ) -> Result<Vec<HeadObservation>, DataError> {
        let mp = &self.manifest_path;
        let mut heads = Vec::with_capacity(v.heads.len());
        for (hi, hr) in v.heads.iter().enumerate() {
            if !(hr.pixel[0].is_finite() && hr.pixel[1].is_finite()) {
                return Err(DataError::invalid(mp, format!("{vf}.heads[{hi}].pixel"), "non-finite pixel"));
            }
            if hr.world_index.is_some_and(|k| k >= world_heads) {
                return Err(DataError::invalid(
                    mp,
                    format!("{vf}.heads[{hi}].world_index"),
                    "out of range of heads_world",
                ));
            }
            heads.push(HeadObservation {
                world_index: hr.world_index,
                pixel: Point2::from(hr.pixel),
                in_image: hr.in_image,
                occluded: hr.occluded,
            });
        }
        let in_image = heads.iter().filter(|h| h.in_image).count();
        if !heads.is_empty() && in_image != v.count {
            return Err(DataError::invalid(
                mp,
                format!("{vf}.count"),
                format!("{} but {in_image} heads are in_image", v.count),
            ));
        }
        Ok(heads)
    }
}

/// Reads a whole dataset directory into memory, validating everything (see the module docs).
/// Priors come from the manifest's active prior set when it names one.
pub fn read_dataset(dir: &Path) -> Result<Dataset, DataError> {
    DatasetReader::open(dir)?.read_all()
}

/// Makes the prior set at `dir/relative` the dataset's active one (the manifest's `prior_set`,
/// which [`read_dataset`] and `sslcounter train --data` then use), after checking that it opens;
/// the manifest is rewritten at the current format version, through a temporary file.
pub fn activate_prior_set(dir: &Path, relative: &str) -> Result<PathBuf, DataError> {
    let path = dir.join(MANIFEST);
    let mut manifest = parse_manifest(&path)?;
    PriorSet::open(&resolve_inside(relative, dir, &path, "prior_set")?)?;
    manifest.prior_set = Some(relative.replace('\\', "/"));
    manifest.format_version = FORMAT_VERSION;
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| DataError::Json { path: path.clone(), source: e })?;
    let tmp = dir.join(format!(".{MANIFEST}.tmp"));
    std::fs::write(&tmp, text).map_err(|e| DataError::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| DataError::io(&path, e))?;
    Ok(path)
}
