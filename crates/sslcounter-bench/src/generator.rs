//! Generator throughput: frames per second of the synthetic generator for a preset and size.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use sslcounter_data::synth::{Generator, Preset, Size, SplitMode, SynthConfig};

use crate::error::Result;

/// One throughput measurement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeneratorSpeed {
    /// Preset measured.
    pub preset: Preset,
    /// Size measured.
    pub size: Size,
    /// Frames rendered (each with all its views, labels and priors).
    pub frames: usize,
    /// Views per frame.
    pub views_per_frame: usize,
    /// Image size `(width, height)`.
    pub image_size: (u32, u32),
    /// Seconds spent building scenes and simulating crowds.
    pub setup_seconds: f64,
    /// Seconds spent rendering the frames.
    pub render_seconds: f64,
    /// `frames / render_seconds`.
    pub frames_per_second: f64,
}

/// Measures how fast the generator renders `frames` frames (at most the preset's frame count)
/// of a preset at a size, one frame after another (each frame uses all threads of the rayon
/// pool). Scene building and crowd simulation are timed separately.
pub fn measure_generator_speed(
    preset: Preset,
    size: Size,
    frames: usize,
    seed: u64,
) -> Result<GeneratorSpeed> {
    let mut config = SynthConfig::preset(preset, size, seed);
    // Only training frames of one scene are needed; keep the simulation short.
    let wanted = frames.max(1);
    config.frames = [wanted, 0, 0];
    config.split_mode = match config.split_mode {
        SplitMode::CrossScene { .. } => SplitMode::CrossScene { scenes: [1, 0, 0], clips_per_scene: 1 },
        SplitMode::Clips { .. } => SplitMode::Clips { clips: [1, 0, 0] },
        SplitMode::Temporal => SplitMode::Temporal,
    };
    let start = Instant::now();
    let generator = Generator::new(&config)?;
    let setup_seconds = start.elapsed().as_secs_f64();
    let n = generator.len().min(wanted);
    let start = Instant::now();
    for i in 0..n {
        let frame = generator.frame(i)?;
        std::hint::black_box(&frame);
    }
    let render_seconds = start.elapsed().as_secs_f64();
    Ok(GeneratorSpeed {
        preset,
        size,
        frames: n,
        views_per_frame: config.rig.views_per_frame,
        image_size: (config.width, config.height),
        setup_seconds,
        render_seconds,
        frames_per_second: if render_seconds > 0.0 { n as f64 / render_seconds } else { f64::INFINITY },
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn measures_a_tiny_preset() {
        let s = measure_generator_speed(Preset::Pets, Size::Tiny, 2, 1).unwrap();
        assert_eq!(s.frames, 2);
        assert_eq!(s.views_per_frame, 3);
        assert!(s.frames_per_second > 0.0 && s.frames_per_second.is_finite());
    }
}
