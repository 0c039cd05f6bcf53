//! The in-memory sample type shared by synthetic and real data, and the labeled / unlabeled
//! split that the type system enforces.
//!
//! A [`Frame`] is what a model may see at any time: the multi-view images, their cameras, the
//! scene box and the monocular depth priors. [`Labels`] hold everything that is ground truth
//! (head points, density maps, true depth). The two are kept in separate `Arc`s:
//!
//! - [`LabeledFrame`] pairs a frame with its labels (supervised training, evaluation);
//! - [`UnlabeledFrame`] holds only a frame. It is built from a labeled one by dropping the
//!   labels, and nothing on it leads back to them, so code that is handed unlabeled frames
//!   (the self-supervised terms on unlabeled training frames and, transductively, on validation
//!   frames) cannot read ground truth even by mistake.

use std::sync::Arc;

use nalgebra::{Point2, Point3};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sslcounter_geometry::{Aabb, Camera};

use crate::array::{InstanceMask, Map2, RgbImage, Volume3};
use crate::density::DensitySpec;
use crate::error::DataError;
use crate::prior::DepthPriorKind;

/// One camera's input at one time instant.
#[derive(Debug, Clone)]
pub struct View {
    /// The camera id (unique within the scene), e.g. `cam0` or `camera3`.
    pub camera_id: String,
    /// The calibrated camera; its `width x height` is the image size.
    pub camera: Camera,
    /// The RGB image, `[H, W, 3]`.
    pub image: RgbImage,
    /// A depth prior `[H, W]`, when available; what its values mean is the dataset's
    /// [`Dataset::depth_prior`] (relative disparity, Depth Anything-like, unless declared
    /// otherwise). Values that are not finite and positive mean "no prior here".
    pub depth_prior: Option<Map2>,
}

/// The unlabeled part of a sample: multi-view images, cameras and priors of one time instant.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Frame id, unique within the dataset (also its directory name on disk).
    pub id: String,
    /// The scene (camera rig and place) the frame belongs to.
    pub scene: String,
    /// Time index within its sequence (frame number for video data).
    pub time_index: u32,
    /// The axis-aligned scene box over which scene-level densities are defined, metres.
    pub scene_box: Aabb,
    /// The views, in a fixed order (the same order as [`Labels::views`]).
    pub views: Vec<View>,
}

/// A head as seen in one view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HeadObservation {
    /// Index into [`Labels::heads_world`], when the observation is tied to a 3D head (always for
    /// synthetic data; not for real per-view annotations).
    pub world_index: Option<usize>,
    /// Pixel of the head centre (OpenCV convention). Outside the image when `in_image` is false.
    pub pixel: Point2<f64>,
    /// Whether the head centre projects inside the image (and in front of the camera).
    pub in_image: bool,
    /// Whether the head centre is hidden by another object; `None` when unknown (real data).
    pub occluded: Option<bool>,
}

/// Ground truth of one view.
#[derive(Debug, Clone)]
pub struct ViewLabels {
    /// Heads observed in (or projected towards) this view.
    pub heads: Vec<HeadObservation>,
    /// The view count: the number of heads with `in_image`.
    pub count: usize,
    /// Image density map `[ceil(H / stride), ceil(W / stride)]`, summing to `count`.
    pub density: Map2,
    /// True metric depth along each pixel's ray `[H, W]` (0 where the ray hits nothing), when
    /// known; for evaluation only.
    pub depth: Option<Map2>,
    /// Instance ids `[H, W]`, when known (synthetic data).
    pub instance_mask: Option<InstanceMask>,
}

/// Ground truth of a frame.
#[derive(Debug, Clone)]
pub struct Labels {
    /// Annotated 3D head centres, metres (all of them, inside the scene box or not).
    pub heads_world: Vec<Point3<f64>>,
    /// The scene count: the number of heads the scene-level metrics count (heads inside the
    /// scene box; for CVCS-style data, those also seen by at least one of the frame's views).
    pub scene_count: usize,
    /// Per-view ground truth, in the order of [`Frame::views`].
    pub views: Vec<ViewLabels>,
    /// Ground-plane density `[ny, nx]` over the scene box, summing to `scene_count`.
    pub ground_density: Map2,
    /// Scene-level 3D density `[Z, Y, X]` over the scene box, summing to `scene_count`.
    pub volume_density: Volume3,
}

/// A frame with its labels.
#[derive(Debug, Clone)]
pub struct LabeledFrame {
    frame: Arc<Frame>,
    labels: Arc<Labels>,
}

impl LabeledFrame {
    /// Pairs a frame with its labels, checking that they describe the same views.
    pub fn new(frame: Frame, labels: Labels) -> Result<Self, DataError> {
        if frame.views.len() != labels.views.len() {
            return Err(DataError::config(
                format!("frame {}", frame.id),
                format!("{} views but {} view labels", frame.views.len(), labels.views.len()),
            ));
        }
        Ok(Self { frame: Arc::new(frame), labels: Arc::new(labels) })
    }

    /// The unlabeled part.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }

    /// The ground truth.
    pub fn labels(&self) -> &Labels {
        &self.labels
    }

    /// The same frame without its labels (cheap: shares the images).
    pub fn to_unlabeled(&self) -> UnlabeledFrame {
        UnlabeledFrame { frame: Arc::clone(&self.frame) }
    }
}

/// A frame whose labels are out of reach: the only thing it holds is the [`Frame`].
#[derive(Debug, Clone)]
pub struct UnlabeledFrame {
    frame: Arc<Frame>,
}

impl UnlabeledFrame {
    /// Wraps a frame that has no labels at all.
    pub fn new(frame: Frame) -> Self {
        Self { frame: Arc::new(frame) }
    }

    /// The frame.
    pub fn frame(&self) -> &Frame {
        &self.frame
    }
}

/// One of a dataset's splits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training frames.
    Train,
    /// Validation frames.
    Val,
    /// Test frames.
    Test,
}

/// Indices of [`Dataset::samples`] in each split (disjoint).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Splits {
    /// Training frames.
    pub train: Vec<usize>,
    /// Validation frames.
    pub val: Vec<usize>,
    /// Test frames.
    pub test: Vec<usize>,
}

impl Splits {
    /// The indices of one split.
    pub fn get(&self, split: Split) -> &[usize] {
        match split {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }
}

/// A multi-view crowd dataset held in memory.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// A short name, e.g. `synthetic-pets-small` or `citystreet`.
    pub name: String,
    /// Free-form provenance (generator preset and seed, or the source directory).
    pub source: String,
    /// How the density maps of the labels were built.
    pub density: DensitySpec,
    /// What the views' depth priors mean; the training depth loss is chosen from it.
    pub depth_prior: DepthPriorKind,
    /// All frames with their labels.
    pub samples: Vec<LabeledFrame>,
    /// Which samples belong to which split.
    pub splits: Splits,
}

/// What the trainer gets for one run: labeled training frames, unlabeled training frames and
/// the validation frames without labels (for the transductive self-supervised terms).
#[derive(Debug, Clone)]
pub struct TrainingSet {
    /// Training frames whose labels may be used.
    pub labeled: Vec<LabeledFrame>,
    /// The other training frames, labels dropped.
    pub unlabeled: Vec<UnlabeledFrame>,
    /// Validation frames, labels dropped (self-supervised terms only).
    pub val_unlabeled: Vec<UnlabeledFrame>,
}

impl Dataset {
    /// Checks that split indices are in range and disjoint, and that the labels are consistent
    /// with the frames (view counts, map shapes).
    pub fn validate(&self) -> Result<(), DataError> {
        self.density.validate()?;
        let mut seen = vec![false; self.samples.len()];
        for (name, ids) in
            [("train", &self.splits.train), ("val", &self.splits.val), ("test", &self.splits.test)]
        {
            for &i in ids {
                let Some(slot) = seen.get_mut(i) else {
                    return Err(DataError::config(
                        format!("splits.{name}"),
                        format!("index {i} out of range"),
                    ));
                };
                if *slot {
                    return Err(DataError::config(
                        format!("splits.{name}"),
                        format!("frame {i} is in two splits"),
                    ));
                }
                *slot = true;
            }
        }
        for s in &self.samples {
            let (f, l) = (s.frame(), s.labels());
            for (v, vl) in f.views.iter().zip(&l.views) {
                let want = self.density.image_map_shape(v.camera.width, v.camera.height);
                if vl.density.shape() != want {
                    return Err(DataError::config(
                        format!("frame {} view {} density", f.id, v.camera_id),
                        format!("shape {:?}, expected {want:?}", vl.density.shape()),
                    ));
                }
                if (v.image.width, v.image.height) != (v.camera.width, v.camera.height) {
                    return Err(DataError::config(
                        format!("frame {} view {} image", f.id, v.camera_id),
                        "image size differs from the camera's",
                    ));
                }
            }
        }
        Ok(())
    }

    /// The samples of one split, in order.
    pub fn split(&self, split: Split) -> impl Iterator<Item = &LabeledFrame> + '_ {
        self.splits.get(split).iter().filter_map(|&i| self.samples.get(i))
    }

    /// Sample indices of the training frames whose labels may be used when only
    /// `labeled_fraction` of the training set is labeled.
    ///
    /// The training indices are shuffled once with `seed` and a prefix of
    /// `round(fraction * n)` (at least one when the fraction is positive) is taken, so for one
    /// seed a smaller fraction always selects a subset of a larger one. The result is sorted.
    pub fn labeled_indices(&self, labeled_fraction: f64, seed: u64) -> Result<Vec<usize>, DataError> {
        if !(0.0..=1.0).contains(&labeled_fraction) {
            return Err(DataError::config(
                "labeled_fraction",
                format!("must lie in [0, 1], got {labeled_fraction}"),
            ));
        }
        let mut order = self.splits.train.clone();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let n = order.len();
        let mut k = (labeled_fraction * n as f64).round() as usize;
        if labeled_fraction > 0.0 && n > 0 {
            k = k.max(1);
        }
        let mut chosen: Vec<usize> = order.into_iter().take(k.min(n)).collect();
        chosen.sort_unstable();
        Ok(chosen)
    }

    /// Splits the training frames into labeled and unlabeled ones (see
    /// [`Dataset::labeled_indices`]) and adds the validation frames without labels.
    pub fn training_set(&self, labeled_fraction: f64, seed: u64) -> Result<TrainingSet, DataError> {
        let labeled_ids = self.labeled_indices(labeled_fraction, seed)?;
        let mut labeled = Vec::new();
        let mut unlabeled = Vec::new();
        for &i in &self.splits.train {
            let Some(s) = self.samples.get(i) else { continue };
            if labeled_ids.binary_search(&i).is_ok() {
                labeled.push(s.clone());
            } else {
                unlabeled.push(s.to_unlabeled());
            }
        }
        let val_unlabeled = self.split(Split::Val).map(LabeledFrame::to_unlabeled).collect();
        Ok(TrainingSet { labeled, unlabeled, val_unlabeled })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::Vector3;
    use sslcounter_geometry::{Distortion, Intrinsics, Pose};

    /// A one-view frame with an all-grey image and empty labels.
    pub(crate) fn dummy_sample(id: &str) -> LabeledFrame {
        let k = Intrinsics::new(40.0, 40.0, 15.5, 11.5).unwrap();
        let pose =
            Pose::look_at(Point3::new(0.0, -8.0, 6.0), Point3::new(0.0, 0.0, 0.0), Vector3::z()).unwrap();
        let camera = Camera::new(k, Distortion::None, pose, 32, 24).unwrap();
        let scene_box = Aabb::new(Point3::new(-2.0, -2.0, 0.0), Point3::new(2.0, 2.0, 2.0)).unwrap();
        let frame = Frame {
            id: id.into(),
            scene: "s".into(),
            time_index: 0,
            scene_box,
            views: vec![View {
                camera_id: "c".into(),
                camera,
                image: RgbImage::black(32, 24),
                depth_prior: None,
            }],
        };
        let labels = Labels {
            heads_world: vec![],
            scene_count: 0,
            views: vec![ViewLabels {
                heads: vec![],
                count: 0,
                density: Map2::zeros(6, 8),
                depth: None,
                instance_mask: None,
            }],
            ground_density: Map2::zeros(4, 4),
            volume_density: Volume3::zeros(2, 4, 4),
        };
        LabeledFrame::new(frame, labels).unwrap()
    }

    fn dataset(n: usize) -> Dataset {
        Dataset {
            name: "d".into(),
            source: "test".into(),
            density: DensitySpec {
                image_stride: 4,
                image_sigma_cells: 1.0,
                ground_cell_m: 1.0,
                ground_sigma_cells: 1.0,
                volume_cells: [4, 4, 2],
                volume_sigma_cells: 1.0,
            },
            depth_prior: DepthPriorKind::RelativeDisparity,
            samples: (0..n).map(|i| dummy_sample(&format!("f{i}"))).collect(),
            splits: Splits { train: (0..n - 2).collect(), val: vec![n - 2], test: vec![n - 1] },
        }
    }

    #[test]
    fn labeled_fractions_are_nested_and_seeded() {
        let d = dataset(22);
        let a = d.labeled_indices(0.1, 3).unwrap();
        let b = d.labeled_indices(0.5, 3).unwrap();
        assert_eq!(a.len(), 2);
        assert_eq!(b.len(), 10);
        assert!(a.iter().all(|i| b.contains(i)));
        assert_eq!(a, d.labeled_indices(0.1, 3).unwrap());
        assert_eq!(d.labeled_indices(0.0, 3).unwrap().len(), 0);
        assert_eq!(d.labeled_indices(1.0, 3).unwrap().len(), 20);
        assert!(d.labeled_indices(1.5, 3).is_err());
    }

    #[test]
    fn training_set_drops_labels_of_unlabeled_and_val_frames() {
        let d = dataset(12);
        d.validate().unwrap();
        let t = d.training_set(0.3, 9).unwrap();
        assert_eq!(t.labeled.len(), 3);
        assert_eq!(t.unlabeled.len(), 7);
        assert_eq!(t.val_unlabeled.len(), 1);
        assert_eq!(t.val_unlabeled[0].frame().id, "f10");
        let labeled_ids: Vec<_> = t.labeled.iter().map(|s| s.frame().id.clone()).collect();
        assert!(t.unlabeled.iter().all(|u| !labeled_ids.contains(&u.frame().id)));
    }

    #[test]
    fn overlapping_splits_are_rejected() {
        let mut d = dataset(5);
        d.splits.test.push(0);
        assert!(d.validate().unwrap_err().to_string().contains("two splits"));
    }
}
