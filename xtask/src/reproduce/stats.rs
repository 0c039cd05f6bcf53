//! Statistics over seeds: mean and spread, and paired differences with Student-t intervals.

use std::collections::BTreeMap;

use serde::Serialize;
use sslcounter_train::Evaluation;

/// Mean and sample standard deviation (0 for a single value).
pub(crate) fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 { xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

/// Aggregated errors of one row over seeds.
#[derive(Debug, Clone, Serialize)]
pub(crate) struct Aggregate {
    pub(crate) seeds: usize,
    pub(crate) scene_mae: (f64, f64),
    pub(crate) scene_nae: (f64, f64),
    /// Mean signed error of the scene count (mean, sd over seeds).
    pub(crate) scene_bias: (f64, f64),
    /// Pearson r of predicted and true scene counts (mean, sd over the seeds where defined).
    pub(crate) scene_r: Option<(f64, f64)>,
    /// Per view: (MAE mean, sd), (NAE mean, sd).
    pub(crate) per_view: Vec<((f64, f64), (f64, f64))>,
    /// Scene MAE of each seed, for the paired comparisons of the claims.
    pub(crate) scene_mae_by_seed: BTreeMap<u64, f64>,
}

pub(crate) fn aggregate(evals: &[(u64, &Evaluation)]) -> Aggregate {
    let pick = |f: &dyn Fn(&Evaluation) -> f64| evals.iter().map(|(_, e)| f(e)).collect::<Vec<_>>();
    let views = evals.iter().map(|(_, e)| e.per_view.len()).min().unwrap_or(0);
    let per_view = (0..views)
        .map(|v| {
            let mae: Vec<f64> = evals.iter().map(|(_, e)| e.per_view[v].mae).collect();
            let nae: Vec<f64> = evals.iter().map(|(_, e)| e.per_view[v].nae).collect();
            (mean_sd(&mae), mean_sd(&nae))
        })
        .collect();
    let rs: Vec<f64> = evals.iter().filter_map(|(_, e)| e.scene.r).collect();
    Aggregate {
        seeds: evals.len(),
        scene_mae: mean_sd(&pick(&|e| e.scene.mae)),
        scene_nae: mean_sd(&pick(&|e| e.scene.nae)),
        scene_bias: mean_sd(&pick(&|e| e.scene.bias)),
        scene_r: (!rs.is_empty()).then(|| mean_sd(&rs)),
        per_view,
        scene_mae_by_seed: evals.iter().map(|(s, e)| (*s, e.scene.mae)).collect(),
    }
}

/// A paired comparison of two rows over the seeds both have: per seed, `worse - better` scene
/// MAE (positive: the claim's direction).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Paired {
    /// Seeds in both rows.
    pub(crate) n: usize,
    /// Mean of the paired differences.
    pub(crate) mean: f64,
    /// Its standard error, `sd / sqrt(n)` (NaN below two seeds).
    pub(crate) se: f64,
    /// Student-t 95 % interval of the mean (t with `n - 1` degrees of freedom).
    pub(crate) interval: (f64, f64),
}

impl Paired {
    pub(crate) fn of(better: &Aggregate, worse: &Aggregate) -> Self {
        let diffs: Vec<f64> = better
            .scene_mae_by_seed
            .iter()
            .filter_map(|(seed, b)| worse.scene_mae_by_seed.get(seed).map(|w| w - b))
            .collect();
        let n = diffs.len();
        let (mean, sd) = mean_sd(&diffs);
        if n < 2 {
            return Paired { n, mean, se: f64::NAN, interval: (f64::NAN, f64::NAN) };
        }
        let se = sd / (n as f64).sqrt();
        let half = t_quantile_975(n - 1) * se;
        Paired { n, mean, se, interval: (mean - half, mean + half) }
    }

    /// "supported" when the interval excludes zero in the claim's direction, "contradicted" when
    /// it excludes zero the other way, else "cannot tell".
    pub(crate) fn verdict(&self) -> &'static str {
        if self.n < 2 {
            "cannot tell (fewer than two paired seeds)"
        } else if self.interval.0 > 0.0 {
            "supported"
        } else if self.interval.1 < 0.0 {
            "contradicted"
        } else {
            "cannot tell"
        }
    }

    /// The smallest number of seeds at which the observed mean and spread would give an
    /// interval excluding zero (`t_{n-1} sd / sqrt(n) < |mean|`); `None` when the mean is 0 or
    /// more than 1000 would be needed.
    pub(crate) fn seeds_to_decide(&self) -> Option<usize> {
        if self.n < 2 || self.mean == 0.0 || !self.mean.is_finite() {
            return None;
        }
        let sd = self.se * (self.n as f64).sqrt();
        (2..=1000).find(|&n| t_quantile_975(n - 1) * sd / (n as f64).sqrt() < self.mean.abs())
    }
}

/// The 0.975 quantile of Student's t with `df` degrees of freedom.
pub(crate) fn t_quantile_975(df: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, StudentsT};
    StudentsT::new(0.0, 1.0, df as f64).map_or(f64::NAN, |t| t.inverse_cdf(0.975))
}

pub(crate) fn fmt_pm((m, s): (f64, f64), digits: usize, seeds: usize) -> String {
    if seeds > 1 {
        format!("{m:.digits$} ± {s:.digits$}")
    } else {
        format!("{m:.digits$}")
    }
}
