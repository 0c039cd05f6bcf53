//! Writing a prior set for a whole dataset directory.

use std::path::{Path, PathBuf};

use sslcounter_data::format::activate_prior_set;
use sslcounter_data::prior::{geometric_prior, PriorSet, PriorSetManifest, PriorSetWriter};
use sslcounter_data::{DatasetReader, DepthPriorKind, Frame, Map2, PriorEncoding, View};

use crate::error::PriorError;
use crate::net::DepthNet;

/// Where the prior sets of a dataset live, relative to its directory.
pub const PRIORS_DIR: &str = "priors";

/// What [`write_prior_set`] writes.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorSetSpec {
    /// The set's name: it is written to `DATASET/priors/<name>/`.
    pub name: String,
    /// The set's manifest (kind, encoding, scale, resolution, source).
    pub manifest: PriorSetManifest,
    /// Make it the dataset's active prior set (the manifest's `prior_set`) once complete.
    pub activate: bool,
}

impl PriorSetSpec {
    /// The set's directory relative to the dataset, `priors/<name>`.
    pub fn relative_dir(&self) -> String {
        format!("{PRIORS_DIR}/{}", self.name)
    }

    fn validate(&self) -> Result<(), PriorError> {
        let ok = !self.name.is_empty()
            && self.name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
            && !self.name.starts_with('.');
        if !ok {
            return Err(PriorError::config(
                "name",
                format!("'{}': use letters, digits, '-', '_' or '.' (not first)", self.name),
            ));
        }
        Ok(())
    }
}

/// Writes a prior set for every view of every frame of the dataset in `dataset_dir`, with
/// `prior(frame, view index, view)` giving each view's map at its image size; `on_view` is
/// called after each view (progress). Relative priors stored as 16-bit PNGs are first scaled
/// so that their largest value is the largest the PNG holds (harmless: their scale is unknown
/// anyway). Returns the finished set.
pub fn write_prior_set(
    dataset_dir: &Path,
    spec: &PriorSetSpec,
    mut prior: impl FnMut(&Frame, usize, &View) -> Result<Map2, PriorError>,
    on_view: &mut dyn FnMut(),
) -> Result<PriorSet, PriorError> {
    spec.validate()?;
    let reader = DatasetReader::open_without_priors(dataset_dir)?;
    let set_dir: PathBuf = dataset_dir.join(spec.relative_dir());
    let writer = PriorSetWriter::create(&set_dir, spec.manifest.clone())?;
    let m = &spec.manifest;
    let normalise = m.encoding == PriorEncoding::Png16 && !m.kind.is_metric();
    for i in 0..reader.len() {
        let sample = reader.load(i)?;
        let frame = sample.frame();
        for (vi, view) in frame.views.iter().enumerate() {
            let mut map = prior(frame, vi, view)?;
            if normalise {
                let max = map.data.iter().copied().fold(0.0f32, f32::max);
                if max > 0.0 {
                    let k = (65535.0 * m.scale) as f32 / max;
                    map.data.iter_mut().for_each(|v| *v = (*v * k).max(0.0));
                }
            }
            writer.write(&frame.id, vi, &view.camera_id, &map)?;
            on_view();
        }
    }
    let set = writer.finish()?;
    if spec.activate {
        activate_prior_set(dataset_dir, &spec.relative_dir())?;
    }
    Ok(set)
}

/// Writes the geometric prior ([`geometric_prior`]: metric depth to the ground plane, capped at
/// the scene box) of every view as the prior set `spec` names; the kind is metric depth.
pub fn write_geometric_priors(
    dataset_dir: &Path,
    spec: &PriorSetSpec,
    on_view: &mut dyn FnMut(),
) -> Result<PriorSet, PriorError> {
    if spec.manifest.kind != DepthPriorKind::MetricDepth {
        return Err(PriorError::config("kind", "the geometric prior is metric depth"));
    }
    write_prior_set(
        dataset_dir,
        spec,
        |frame, _, view| Ok(geometric_prior(&view.camera, &frame.scene_box)),
        on_view,
    )
}

/// Runs `net` on every view's image and writes its outputs as the prior set `spec` names.
pub fn write_network_priors(
    dataset_dir: &Path,
    net: &mut DepthNet,
    spec: &PriorSetSpec,
    on_view: &mut dyn FnMut(),
) -> Result<PriorSet, PriorError> {
    write_prior_set(
        dataset_dir,
        spec,
        |frame, vi, view| {
            net.predict(&view.image, &format!("frame {} view {vi} ({})", frame.id, view.camera_id))
        },
        on_view,
    )
}

/// The number of views in the dataset at `dataset_dir` (the length of a progress bar).
pub fn count_views(dataset_dir: &Path) -> Result<usize, PriorError> {
    let reader = DatasetReader::open_without_priors(dataset_dir)?;
    Ok(reader.manifest().frames.iter().map(|f| f.views.len()).sum())
}
