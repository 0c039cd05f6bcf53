//! How counts are distributed over a dataset's splits: minimum, mean, maximum and coefficient
//! of variation of the scene counts and of the per-view counts, per split.
//!
//! A counting benchmark is only informative when its counts vary: a split whose frames all hold
//! about the same number of people is solved by predicting its mean (the constant baseline). The
//! synthetic generator reports these before rendering ([`crate::Generator::count_stats`]), and
//! every written manifest records them (`count_stats`, informational: recomputed on write, never
//! trusted on read).

use serde::{Deserialize, Serialize};

use crate::sample::Split;

/// The distribution of a set of counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CountSummary {
    /// Number of counts summarised.
    pub n: usize,
    /// Smallest count (0 when `n = 0`).
    pub min: usize,
    /// Mean count.
    pub mean: f64,
    /// Largest count.
    pub max: usize,
    /// Population standard deviation over mean (0 when the mean is 0).
    pub cv: f64,
}

impl CountSummary {
    /// Summarises `counts`.
    pub fn of(counts: &[usize]) -> Self {
        if counts.is_empty() {
            return Self::default();
        }
        let n = counts.len() as f64;
        let mean = counts.iter().sum::<usize>() as f64 / n;
        let var = counts.iter().map(|&c| (c as f64 - mean).powi(2)).sum::<f64>() / n;
        Self {
            n: counts.len(),
            min: counts.iter().copied().min().unwrap_or(0),
            mean,
            max: counts.iter().copied().max().unwrap_or(0),
            cv: if mean > 0.0 { var.sqrt() / mean } else { 0.0 },
        }
    }
}

impl std::fmt::Display for CountSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} / {:.1} / {} (cv {:.2}, n {})", self.min, self.mean, self.max, self.cv, self.n)
    }
}

/// Scene and per-view counts of one split.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct SplitCounts {
    /// Scene counts, one per frame.
    pub scene: CountSummary,
    /// View counts, one per view of every frame.
    pub view: CountSummary,
}

/// Count distributions of the train, validation and test splits.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CountStats {
    /// Training split.
    pub train: SplitCounts,
    /// Validation split.
    pub val: SplitCounts,
    /// Test split.
    pub test: SplitCounts,
}

impl CountStats {
    /// Builds the statistics from `(split, scene count, view counts)` per frame.
    pub fn from_frames<'a>(frames: impl IntoIterator<Item = (Split, usize, &'a [usize])>) -> Self {
        let mut scene: [Vec<usize>; 3] = Default::default();
        let mut view: [Vec<usize>; 3] = Default::default();
        for (split, s, views) in frames {
            let i = split_index(split);
            scene[i].push(s);
            view[i].extend_from_slice(views);
        }
        let of =
            |i: usize| SplitCounts { scene: CountSummary::of(&scene[i]), view: CountSummary::of(&view[i]) };
        Self { train: of(0), val: of(1), test: of(2) }
    }

    /// One split's counts.
    pub fn get(&self, split: Split) -> &SplitCounts {
        match split {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }

    /// A few lines for a terminal: per split, scene and view counts as min / mean / max (cv).
    pub fn table(&self) -> String {
        let mut out =
            String::from("split  scene count min / mean / max (cv)      view count min / mean / max (cv)\n");
        for (name, split) in [("train", Split::Train), ("val", Split::Val), ("test", Split::Test)] {
            let c = self.get(split);
            out.push_str(&format!("{name:<6} {:<36} {}\n", c.scene.to_string(), c.view));
        }
        out
    }
}

fn split_index(split: Split) -> usize {
    match split {
        Split::Train => 0,
        Split::Val => 1,
        Split::Test => 2,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_of_known_counts() {
        let s = CountSummary::of(&[10, 20, 30]);
        assert_eq!((s.n, s.min, s.max), (3, 10, 30));
        assert!((s.mean - 20.0).abs() < 1e-12);
        // Population sd of 10, 20, 30 is sqrt(200 / 3).
        assert!((s.cv - (200.0f64 / 3.0).sqrt() / 20.0).abs() < 1e-12);
        assert_eq!(CountSummary::of(&[]), CountSummary::default());
        assert_eq!(CountSummary::of(&[0, 0]).cv, 0.0);
    }

    #[test]
    fn frames_go_to_their_split() {
        let frames =
            [(Split::Train, 5, vec![1, 2]), (Split::Test, 7, vec![3]), (Split::Train, 9, vec![4, 5])];
        let stats = CountStats::from_frames(frames.iter().map(|(s, c, v)| (*s, *c, v.as_slice())));
        assert_eq!(stats.train.scene.n, 2);
        assert_eq!(stats.train.view.n, 4);
        assert_eq!((stats.test.scene.min, stats.test.view.max), (7, 3));
        assert_eq!(stats.val.scene.n, 0);
        assert!(stats.table().contains("train"));
    }
}
