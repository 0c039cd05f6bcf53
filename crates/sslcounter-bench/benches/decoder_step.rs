//! The decoder step alone, many repetitions, forward and backward timed apart:
//! `cargo bench -p sslcounter-bench --bench decoder_step [--features flex] -- [OUT.json]
//! [--backends=flex] [--repetitions=N]`.
//!
//! The decoder harness (`benches/decoder.rs`) times its fixed step 15 times among many other
//! variants in one process; this one runs nothing but the default step (the fused lookup, the
//! fused field network, fused compositing), so that two builds can be compared by running their
//! binaries in turn (an A/B), and so that a profiler sees that step only. Same shape, weights,
//! rays and loss as the harness's (`sslcounter_bench::decoder`: 1024 rays x 32 samples, a
//! 16-channel 8 x 48 x 48 volume). Each backend named by `--backends` (default: every one
//! compiled in) runs in this process, one after the other. Writes JSON to `OUT.json` (default
//! `bench/repeats/decoder-step.json` at the workspace root).
#![allow(missing_docs)]

use serde::Serialize;
use sslcounter_bench::decoder::{bench_inputs, decoder_step_timed, BenchDecoder, DecoderShape};
use sslcounter_bench::{ab_args, selected_backends, utc_now, write_report, SplitTimes, SplitTiming};
use sslcounter_render::fields::FieldMethod;
use sslcounter_render::{RenderAutodiff, TrilinearMethod};

type Error = Box<dyn std::error::Error>;

const WARMUP: usize = 5;

#[derive(Serialize)]
struct Run {
    key: &'static str,
    backend: &'static str,
    measured: String,
    shape: DecoderShape,
    /// `forward`: ray sampling, the decoder and the loss, up to the loss read back; `backward`:
    /// `backward()` and one volume-gradient value read back; `step`: both.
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
    let shape = DecoderShape::default();
    let inputs = bench_inputs::<B>(&shape, 1, &device)?;
    let decoder = BenchDecoder::new(&shape, FieldMethod::Fused, &device);
    let mut times = SplitTimes::new(WARMUP);
    for r in 0..WARMUP + repetitions {
        let t = decoder_step_timed(&decoder, &inputs, shape.samples, TrilinearMethod::Fused, r as u64)?;
        std::hint::black_box(t.loss);
        times.push(t.forward_ms, t.backward_ms);
    }
    let run = Run { key, backend, measured: utc_now(), shape, timing: times.finish()? };
    let t = &run.timing;
    eprintln!(
        "{key}: step {:.1} ms (forward {:.1}, backward {:.1}), medians of {repetitions}",
        t.step.median_ms, t.forward.median_ms, t.backward.median_ms
    );
    Ok(run)
}

fn main() -> Result<(), Error> {
    let (out, repetitions) =
        ab_args(concat!(env!("CARGO_MANIFEST_DIR"), "/../../bench/repeats/decoder-step.json"))?;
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
    write_report(&out, &Report { schema: "sslcounter-bench/decoder-step/v1", runs })?;
    Ok(())
}
