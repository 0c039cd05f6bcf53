//! Counting metrics, with the field's conventions (REFERENCE.md section 5).
//!
//! - **MAE** = mean over frames of `|p - g|`.
//! - **NAE** follows CountFormer: mean over frames of `min(|p - g| / (g + 1e-3), 1)`. The cap
//!   keeps empty frames (`g = 0`) from dominating; this is the convention every NAE in this
//!   project's tables uses.
//! - Scene count = sum of the predicted scene density volume (clamped at 0); ground truth = the
//!   number of annotated people inside the scene box.
//! - Camera-view count = sum of a view's predicted image density map; ground truth = the number of
//!   heads whose pixel lies inside that view. Reported per view and averaged over views.
//! - **Bias** = mean over frames of `p - g` (signed): an MAE equal to `|bias|` is a calibration
//!   offset, not counting skill.
//! - **r** = Pearson's correlation between `p` and `g` over the frames: whether the predictions
//!   follow the true counts at all (`None` with fewer than two frames or a constant side).

use serde::{Deserialize, Serialize};

/// The NAE denominator offset of CountFormer's convention.
pub const NAE_EPSILON: f64 = 1e-3;

/// MAE and NAE over a set of frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct CountErrors {
    /// Mean absolute error, people.
    pub mae: f64,
    /// Normalised absolute error (CountFormer convention, capped at 1 per frame).
    pub nae: f64,
    /// Number of frames the means are over.
    pub frames: usize,
    /// Mean signed error `p - g`, people (absent in evaluations written before it: 0).
    #[serde(default)]
    pub bias: f64,
    /// Pearson correlation of predicted and true counts; `None` when undefined (fewer than two
    /// frames, or either side constant) and in evaluations written before it.
    #[serde(default)]
    pub r: Option<f64>,
}

impl CountErrors {
    /// Computes MAE and NAE from `(predicted, ground_truth)` pairs; zero frames give zeros.
    pub fn from_pairs(pairs: &[(f64, f64)]) -> Self {
        if pairs.is_empty() {
            return Self::default();
        }
        let n = pairs.len() as f64;
        let mae = pairs.iter().map(|(p, g)| (p - g).abs()).sum::<f64>() / n;
        let nae = pairs.iter().map(|(p, g)| ((p - g).abs() / (g + NAE_EPSILON)).min(1.0)).sum::<f64>() / n;
        let bias = pairs.iter().map(|(p, g)| p - g).sum::<f64>() / n;
        Self { mae, nae, frames: pairs.len(), bias, r: pearson(pairs) }
    }
}

/// Pearson's correlation of the pairs' two sides; `None` for fewer than two pairs or a side
/// without variance.
pub fn pearson(pairs: &[(f64, f64)]) -> Option<f64> {
    if pairs.len() < 2 {
        return None;
    }
    let n = pairs.len() as f64;
    let (mp, mg) = (pairs.iter().map(|p| p.0).sum::<f64>() / n, pairs.iter().map(|p| p.1).sum::<f64>() / n);
    let (mut spp, mut sgg, mut spg) = (0.0, 0.0, 0.0);
    for (p, g) in pairs {
        spp += (p - mp).powi(2);
        sgg += (g - mg).powi(2);
        spg += (p - mp) * (g - mg);
    }
    let denom = (spp * sgg).sqrt();
    (denom > 0.0 && denom.is_finite()).then(|| (spg / denom).clamp(-1.0, 1.0))
}

/// Scene-level and per-view errors of one evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Evaluation {
    /// Scene-level counting errors.
    pub scene: CountErrors,
    /// Per-view counting errors, in the dataset's view order.
    pub per_view: Vec<CountErrors>,
    /// Mean of the per-view MAEs and NAEs.
    pub view_mean: CountErrors,
    /// `(predicted, ground truth)` scene counts per evaluated frame.
    pub scene_counts: Vec<(f64, f64)>,
    /// Where the scene count sits in height: the mean over frames of each z layer's sum of the
    /// predicted and of the true density volume (absent for baselines without a volume, and in
    /// evaluations written before it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer_mass: Option<LayerMass>,
}

/// Mean people per z layer of the scene volume, floor first (`[Z]` each), predicted and true.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct LayerMass {
    /// Predicted people per layer, mean over the evaluated frames.
    pub predicted: Vec<f64>,
    /// True people per layer, mean over the evaluated frames.
    pub truth: Vec<f64>,
}

impl LayerMass {
    /// The mean of per-frame `(predicted, truth)` layer sums (`[Z]` each, every frame the same
    /// `Z`); `None` without frames or when the lengths differ.
    pub fn mean(frames: &[(Vec<f64>, Vec<f64>)]) -> Option<Self> {
        let z = frames.first()?.0.len();
        if frames.iter().any(|(p, t)| p.len() != z || t.len() != z) {
            return None;
        }
        let n = frames.len() as f64;
        let (mut predicted, mut truth) = (vec![0.0; z], vec![0.0; z]);
        for (p, t) in frames {
            for i in 0..z {
                predicted[i] += p[i] / n;
                truth[i] += t[i] / n;
            }
        }
        Some(Self { predicted, truth })
    }
}

impl Evaluation {
    /// Builds the evaluation from scene pairs and per-view pairs (`view_pairs[v]` holds one pair
    /// per frame for view `v`).
    pub fn new(scene_counts: Vec<(f64, f64)>, view_pairs: &[Vec<(f64, f64)>]) -> Self {
        let per_view: Vec<CountErrors> = view_pairs.iter().map(|p| CountErrors::from_pairs(p)).collect();
        let view_mean = if per_view.is_empty() {
            CountErrors::default()
        } else {
            let n = per_view.len() as f64;
            let rs: Vec<f64> = per_view.iter().filter_map(|e| e.r).collect();
            CountErrors {
                mae: per_view.iter().map(|e| e.mae).sum::<f64>() / n,
                nae: per_view.iter().map(|e| e.nae).sum::<f64>() / n,
                frames: per_view.first().map_or(0, |e| e.frames),
                bias: per_view.iter().map(|e| e.bias).sum::<f64>() / n,
                r: (!rs.is_empty()).then(|| rs.iter().sum::<f64>() / rs.len() as f64),
            }
        };
        Self {
            scene: CountErrors::from_pairs(&scene_counts),
            per_view,
            view_mean,
            scene_counts,
            layer_mass: None,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn mae_and_capped_nae() {
        let e = CountErrors::from_pairs(&[(10.0, 12.0), (5.0, 0.0), (20.0, 20.0)]);
        assert!((e.mae - 7.0 / 3.0).abs() < 1e-12);
        // 2/12.001 + min(5/0.001, 1) + 0
        assert!((e.nae - (2.0 / 12.001 + 1.0) / 3.0).abs() < 1e-12);
        assert_eq!(e.frames, 3);
        // (-2 + 5 + 0) / 3
        assert!((e.bias - 1.0).abs() < 1e-12);
    }

    #[test]
    fn layer_mass_is_the_mean_over_frames_per_layer() {
        let frames = vec![(vec![1.0, 3.0], vec![0.0, 4.0]), (vec![3.0, 1.0], vec![0.0, 2.0])];
        let m = LayerMass::mean(&frames).unwrap();
        assert_eq!(m.predicted, vec![2.0, 2.0]);
        assert_eq!(m.truth, vec![0.0, 3.0]);
        assert_eq!(LayerMass::mean(&[]), None);
        assert_eq!(LayerMass::mean(&[(vec![1.0], vec![1.0, 2.0])]), None);
    }

    #[test]
    fn pearson_on_known_pairs() {
        let line: Vec<(f64, f64)> = (0..5).map(|i| (2.0 * i as f64 + 1.0, i as f64)).collect();
        assert!((pearson(&line).unwrap() - 1.0).abs() < 1e-12);
        let anti: Vec<(f64, f64)> = (0..5).map(|i| (-(i as f64), i as f64)).collect();
        assert!((pearson(&anti).unwrap() + 1.0).abs() < 1e-12);
        // A constant prediction (the constant baseline) has no correlation.
        assert_eq!(pearson(&[(3.0, 1.0), (3.0, 2.0)]), None);
        assert_eq!(pearson(&[(1.0, 1.0)]), None);
        // x = (1, 2, 3), y = (1, 3, 2): r = 0.5.
        assert!((pearson(&[(1.0, 1.0), (2.0, 3.0), (3.0, 2.0)]).unwrap() - 0.5).abs() < 1e-12);
        // Old evaluations without the new fields still read.
        let old: CountErrors = serde_json::from_str(r#"{"mae": 1.0, "nae": 0.1, "frames": 2}"#).unwrap();
        assert_eq!((old.bias, old.r), (0.0, None));
    }

    #[test]
    fn view_means_average_views() {
        let ev = Evaluation::new(vec![(1.0, 2.0)], &[vec![(1.0, 1.0)], vec![(3.0, 1.0)]]);
        assert!((ev.view_mean.mae - 1.0).abs() < 1e-12);
        assert_eq!(ev.per_view.len(), 2);
        assert!((ev.scene.mae - 1.0).abs() < 1e-12);
    }
}
