//! The loss terms of the objective, typed: [`LossTerm`] names each one (its name in configs and
//! in the metrics log), [`PerTerm`] holds one value per term (weights, per-step sums, counts).

use std::ops::{Index, IndexMut};

/// One term of the training objective (paper section 2.3), in the order
/// [`frame_losses`](crate::step::frame_losses) computes them and the metrics log lists them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum LossTerm {
    /// Supervised image density: `MSE(D_bar, D_hat)` over the views' density maps.
    ImageDensity,
    /// Supervised density volume: MSE at every voxel centre (what the scene count is read from).
    VolumeDensity,
    /// Supervised density at the ray samples, `MSE(d_i, d_bar_i)`.
    PointDensity,
    /// Supervised scene count: the squared error of the volume's count, in people. Not one of
    /// the paper's terms; off (weight 0) unless a config asks for it.
    SceneCount,
    /// Self-supervised colour `C_r` against the input pixel.
    SslColour,
    /// Self-supervised depth `Z_r` against the depth prior.
    SslDepth,
    /// Self-supervised density consistency `D_r` against the encoder's image density.
    SslDensity,
}

impl LossTerm {
    /// The number of terms.
    pub const COUNT: usize = 7;

    /// Every term, in computing (and logging) order.
    pub const ALL: [LossTerm; Self::COUNT] = [
        Self::ImageDensity,
        Self::VolumeDensity,
        Self::PointDensity,
        Self::SceneCount,
        Self::SslColour,
        Self::SslDepth,
        Self::SslDensity,
    ];

    /// The term's name: its weight's key in a config's `weights` and its name in the metrics log.
    pub fn name(self) -> &'static str {
        match self {
            Self::ImageDensity => "image_density",
            Self::VolumeDensity => "volume_density",
            Self::PointDensity => "point_density",
            Self::SceneCount => "scene_count",
            Self::SslColour => "ssl_colour",
            Self::SslDepth => "ssl_depth",
            Self::SslDensity => "ssl_density",
        }
    }

    /// The term named `name` ([`LossTerm::name`]), if any.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Whether the term is self-supervised (needs no labels).
    pub fn is_ssl(self) -> bool {
        matches!(self, Self::SslColour | Self::SslDepth | Self::SslDensity)
    }

    /// The term's position in [`LossTerm::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

impl std::fmt::Display for LossTerm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One value per [`LossTerm`], indexed by the term.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PerTerm<T>(pub [T; LossTerm::COUNT]);

impl<T> PerTerm<T> {
    /// `(term, value)` for every term, in [`LossTerm::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (LossTerm, &T)> {
        LossTerm::ALL.into_iter().zip(self.0.iter())
    }
}

impl<T> Index<LossTerm> for PerTerm<T> {
    type Output = T;
    fn index(&self, term: LossTerm) -> &T {
        &self.0[term.index()]
    }
}

impl<T> IndexMut<LossTerm> for PerTerm<T> {
    fn index_mut(&mut self, term: LossTerm) -> &mut T {
        &mut self.0[term.index()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_round_trip_in_order() {
        for (i, t) in LossTerm::ALL.into_iter().enumerate() {
            assert_eq!(t.index(), i);
            assert_eq!(LossTerm::from_name(t.name()), Some(t));
            assert_eq!(t.to_string(), t.name());
        }
        assert_eq!(LossTerm::from_name("colour"), None);
        let ssl: Vec<_> = LossTerm::ALL.into_iter().filter(|t| t.is_ssl()).map(LossTerm::name).collect();
        assert_eq!(ssl, ["ssl_colour", "ssl_depth", "ssl_density"]);
    }

    #[test]
    fn per_term_values_are_indexed_by_term() {
        let mut sums = PerTerm::<f64>::default();
        sums[LossTerm::SslDepth] += 2.5;
        sums[LossTerm::ImageDensity] = 1.0;
        assert_eq!(sums.0, [1.0, 0.0, 0.0, 0.0, 0.0, 2.5, 0.0]);
        let listed: Vec<_> = sums.iter().filter(|(_, v)| **v > 0.0).map(|(t, _)| t).collect();
        assert_eq!(listed, [LossTerm::ImageDensity, LossTerm::SslDepth]);
    }
}
