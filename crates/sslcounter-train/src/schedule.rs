//! The learning-rate schedule: linear warm-up, then cosine decay to a floor.

use serde::{Deserialize, Serialize};

/// Linear warm-up over `warmup_steps`, then cosine decay from `peak` to `peak * final_fraction`
/// at `total_steps`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WarmupCosine {
    /// Peak learning rate.
    pub peak: f64,
    /// Steps of linear warm-up from `peak / warmup_steps`.
    pub warmup_steps: usize,
    /// Total steps of the run.
    pub total_steps: usize,
    /// The final learning rate as a fraction of the peak.
    pub final_fraction: f64,
}

impl WarmupCosine {
    /// The schedule of `config` (`learning_rate`, `warmup_steps`, `final_lr_fraction`) over a
    /// run of `total_steps`.
    pub fn of(config: &crate::config::TrainConfig, total_steps: usize) -> Self {
        WarmupCosine {
            peak: config.learning_rate,
            warmup_steps: config.warmup_steps,
            total_steps,
            final_fraction: config.final_lr_fraction,
        }
    }

    /// The learning rate at (0-based) `step`.
    pub fn at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.peak * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = self.total_steps.saturating_sub(self.warmup_steps).max(1) as f64;
        let progress = ((step - self.warmup_steps) as f64 / span).min(1.0);
        let floor = self.peak * self.final_fraction;
        floor + (self.peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warms_up_then_decays() {
        let s = WarmupCosine { peak: 1e-3, warmup_steps: 10, total_steps: 110, final_fraction: 0.1 };
        assert!((s.at(0) - 1e-4).abs() < 1e-12);
        assert!((s.at(9) - 1e-3).abs() < 1e-12);
        assert!((s.at(10) - 1e-3).abs() < 1e-12);
        assert!((s.at(60) - 0.55e-3).abs() < 1e-9);
        assert!((s.at(110) - 1e-4).abs() < 1e-12);
        assert!((s.at(1000) - 1e-4).abs() < 1e-12);
    }
}
