//! The lifting step alone, many repetitions, forward and backward timed apart:
//! `cargo bench -p sslcounter-bench --bench lifting_step [--features flex] -- [OUT.json]
//! [--backends=flex] [--repetitions=N]`.
//!
//! The pipeline harness times the lifting step 9 times, among many other measurements in one
//! process; this one runs nothing else, so that two builds can be compared by running their
//! binaries in turn (an A/B): the pipeline harness's fixed shape (3 views, 32 channels at strides
//! 4, 8 and 16 of 96 x 128 images, 48 x 48 x 8 voxels), the model's own `Lifting` with the fused
//! operations, `sum().backward()` as the loss. Each backend named by `--backends` (default: every
//! one compiled in) runs in this process, one after the other. Writes JSON to `OUT.json`
//! (default `bench/repeats/lifting-step.json` at the workspace root).
#![allow(missing_docs)]

use std::time::Instant;

use burn::tensor::{Distribution, ElementConversion, Tensor};
use serde::Serialize;
use sslcounter_bench::{ab_args, selected_backends, utc_now, write_report, SplitTimes, SplitTiming};
use sslcounter_data::{generate, Preset, Size, SynthConfig};
use sslcounter_geometry::VoxelGrid;
use sslcounter_model::encoder::pyramid_sizes;
use sslcounter_model::{FeatureSampler, LiftingConfig, LiftingPlan};
use sslcounter_render::RenderAutodiff;

type Error = Box<dyn std::error::Error>;

const VIEWS: usize = 3;
const CHANNELS: usize = 32;
const IMAGE: [usize; 2] = [96, 128];
const GRID: [usize; 3] = [48, 48, 8];
const WARMUP: usize = 5;

#[derive(Serialize)]
struct Run {
    key: &'static str,
    backend: &'static str,
    measured: String,
    views: usize,
    channels: usize,
    image: [usize; 2],
    grid: [usize; 3],
    /// `forward`: `Lifting::forward` and the loss's value; `backward`: `backward()` and the
    /// first level's gradient read back; `step`: both.
    #[serde(flatten)]
    timing: SplitTiming,
}

#[derive(Serialize)]
struct Report {
    schema: &'static str,
    runs: Vec<Run>,
}

fn run<B: RenderAutodiff>(
    key: &'static str,
    backend: &'static str,
    repetitions: usize,
) -> Result<Run, Error> {
    let device = B::Device::default();
    let mut cfg = SynthConfig::preset(Preset::CityStreet, Size::Tiny, 0);
    cfg.frames = [1, 0, 0];
    let data = generate(&cfg)?;
    let frame = data.samples.first().ok_or("no frame generated")?.frame();
    let cameras: Vec<_> = frame.views.iter().take(VIEWS).map(|v| v.camera.clone()).collect();
    let grid = VoxelGrid::new(frame.scene_box, GRID)?;
    let plan = LiftingPlan::<B>::new(&cameras, &grid, IMAGE, &device)?;
    let lifting = LiftingConfig { channels: CHANNELS, sampler: FeatureSampler::Trilinear }.init::<B>(&device);
    let features: Vec<Tensor<B, 4>> = pyramid_sizes(IMAGE)
        .iter()
        .map(|&[h, w]| Tensor::random([VIEWS, CHANNELS, h, w], Distribution::Uniform(-1.0, 1.0), &device))
        .collect();
    let mut times = SplitTimes::new(WARMUP);
    for _ in 0..WARMUP + repetitions {
        let levels: Vec<Tensor<B, 4>> = features.iter().map(|f| f.clone().require_grad()).collect();
        let pyramid = [levels[0].clone(), levels[1].clone(), levels[2].clone()];
        let start = Instant::now();
        let loss = lifting.forward(&pyramid, &plan)?.sum();
        std::hint::black_box(loss.clone().into_scalar().elem::<f64>());
        let mid = Instant::now();
        let grads = loss.backward();
        let g = levels[0].grad(&grads).ok_or("no gradient")?.sum().into_scalar().elem::<f64>();
        let end = Instant::now();
        std::hint::black_box(g);
        times.push((mid - start).as_secs_f64() * 1e3, (end - mid).as_secs_f64() * 1e3);
    }
    let run = Run {
        key,
        backend,
        measured: utc_now(),
        views: VIEWS,
        channels: CHANNELS,
        image: IMAGE,
        grid: GRID,
        timing: times.finish()?,
    };
    let t = &run.timing;
    eprintln!(
        "{key}: step {:.1} ms (forward {:.1}, backward {:.1}), medians of {repetitions}",
        t.step.median_ms, t.forward.median_ms, t.backward.median_ms
    );
    Ok(run)
}

fn main() -> Result<(), Error> {
    let (out, repetitions) =
        ab_args(concat!(env!("CARGO_MANIFEST_DIR"), "/../../bench/repeats/lifting-step.json"))?;
    let selected = selected_backends(&["ndarray", "flex"])?;
    let mut runs = Vec::new();
    if selected.contains(&"ndarray") {
        runs.push(run::<burn::backend::Autodiff<burn::backend::NdArray<f32>>>(
            "ndarray",
            "ndarray (simd, multi-threads): Autodiff<NdArray<f32>>",
            repetitions,
        )?);
    }
    #[cfg(feature = "flex")]
    if selected.contains(&"flex") {
        runs.push(run::<burn::backend::Autodiff<burn::backend::Flex>>(
            "flex",
            "flex (simd, rayon): Autodiff<Flex<f32>>",
            repetitions,
        )?);
    }
    #[cfg(not(feature = "flex"))]
    if selected.contains(&"flex") {
        eprintln!("*** flex: not compiled in (--features flex), skipped ***");
    }
    write_report(&out, &Report { schema: "sslcounter-bench/lifting-step/v1", runs })?;
    Ok(())
}
