//! Decoder benchmark: `cargo bench -p sslcounter-bench --bench decoder [-- OUT.json] [--quick]`.
//!
//! Writes the JSON report described in `sslcounter_bench::decoder` to `OUT.json` (default
//! `bench/decoder.json` at the workspace root) and prints it. `--quick` shrinks repetitions and
//! the sweep for a smoke run. Backends: burn's ndarray (f32, SIMD and threads) under autodiff,
//! and burn-flex too under `--features flex`, each measured in a process of its own
//! (`--backends=ndarray` or `--backends=flex` measures one, in this process).
#![allow(missing_docs)]

use serde::Serialize;
use sslcounter_bench::decoder::{
    bench_inputs, decoder_step, decoder_step_chunked, lookup_step, random_points, random_volume,
    BenchDecoder, DecoderShape,
};
use sslcounter_bench::{
    bench_args, loglog_slope, runs_in_own_processes, selected_backends, time_runs, write_report, Timing,
};
use sslcounter_render::fields::FieldMethod;
use sslcounter_render::trilinear::TrilinearMethod;

#[derive(Serialize)]
struct MethodTiming {
    /// The field network's implementation.
    fields: FieldMethod,
    /// The lookup's.
    method: TrilinearMethod,
    #[serde(flatten)]
    timing: Timing,
    samples_per_s: f64,
}

#[derive(Serialize)]
struct ChunkedTiming {
    chunk_rays: usize,
    #[serde(flatten)]
    timing: Timing,
    samples_per_s: f64,
}

#[derive(Serialize)]
struct LookupTiming {
    method: TrilinearMethod,
    #[serde(flatten)]
    timing: Timing,
    points_per_s: f64,
}

#[derive(Serialize)]
struct SweepPoint {
    rays: usize,
    samples: usize,
    samples_per_step: usize,
    median_ms: f64,
    samples_per_s: f64,
}

#[derive(Serialize)]
struct Sweep {
    method: TrilinearMethod,
    warmup: usize,
    repetitions: usize,
    points: Vec<SweepPoint>,
    loglog_slope: Option<f64>,
}

#[derive(Serialize)]
struct BackendRun {
    backend: &'static str,
    decoder: Vec<MethodTiming>,
    decoder_chunked: Vec<ChunkedTiming>,
    lookup_points: usize,
    lookup: Vec<LookupTiming>,
    sweep: Sweep,
}

#[derive(Serialize)]
struct Report {
    schema: &'static str,
    optimised: bool,
    available_parallelism: usize,
    shape: DecoderShape,
    runs: Vec<serde_json::Value>,
}

/// The backends this binary can measure, in report order (flex only under `--features flex`).
const BACKENDS: [&str; 2] = ["ndarray", "flex"];

const METHODS: [TrilinearMethod; 3] =
    [TrilinearMethod::Fused, TrilinearMethod::Gather, TrilinearMethod::GridSampleSlices];

/// The decoder variants timed at the fixed shape: everything fused, the reference (burn tensor
/// ops for both the fields and the lookup), and each other combination but the slow
/// slice-wise lookup under the reference fields.
const VARIANTS: [(FieldMethod, TrilinearMethod); 5] = [
    (FieldMethod::Fused, TrilinearMethod::Fused),
    (FieldMethod::Reference, TrilinearMethod::Gather),
    (FieldMethod::Fused, TrilinearMethod::Gather),
    (FieldMethod::Reference, TrilinearMethod::Fused),
    (FieldMethod::Fused, TrilinearMethod::GridSampleSlices),
];

struct Plan {
    warmup: usize,
    repetitions: usize,
    sweep_warmup: usize,
    sweep_repetitions: usize,
    sweep_rays: &'static [usize],
    sweep_samples: &'static [usize],
    chunk_rays: &'static [usize],
}

fn run<B: sslcounter_render::RenderAutodiff>(
    backend: &'static str,
    shape: DecoderShape,
    plan: &Plan,
) -> Result<BackendRun, Box<dyn std::error::Error>> {
    let device = B::Device::default();
    eprintln!("== {backend}");

    // The decoder at the fixed shape: the same weights under every variant.
    let inputs = bench_inputs::<B>(&shape, 7, &device)?;
    let decoder = BenchDecoder::<B>::new(&shape, FieldMethod::Fused, &device);
    let mut decoder_timings = Vec::new();
    for (fields, method) in VARIANTS {
        let variant = decoder.clone().with_method(fields);
        let timing = time_runs(plan.warmup, plan.repetitions, |i| {
            decoder_step(&variant, &inputs, shape.samples, method, i as u64)
        })?;
        let samples_per_s = shape.samples_per_step() as f64 / (timing.median_ms * 1e-3);
        eprintln!(
            "decoder fields {fields:?}, lookup {method:?}: {:.2} ms/step, {:.0} samples/s",
            timing.median_ms, samples_per_s
        );
        decoder_timings.push(MethodTiming { fields, method, timing, samples_per_s });
    }

    // The same step in chunks of rays.
    let mut decoder_chunked = Vec::new();
    for &chunk_rays in plan.chunk_rays {
        let timing = time_runs(plan.warmup, plan.repetitions, |i| {
            decoder_step_chunked(
                &decoder,
                &inputs,
                shape.samples,
                TrilinearMethod::default(),
                i as u64,
                chunk_rays,
            )
        })?;
        let samples_per_s = shape.samples_per_step() as f64 / (timing.median_ms * 1e-3);
        eprintln!("decoder in chunks of {chunk_rays} rays: {:.2} ms/step", timing.median_ms);
        decoder_chunked.push(ChunkedTiming { chunk_rays, timing, samples_per_s });
    }

    let n = shape.samples_per_step();
    let lookup = lookup_alone::<B>(&shape, plan, &device)?;
    let sweep = sweep::<B>(&decoder, &shape, plan, &device)?;
    Ok(BackendRun { backend, decoder: decoder_timings, decoder_chunked, lookup_points: n, lookup, sweep })
}

/// The lookup alone (forward + backward into the volume) at the decoder step's number of
/// points, by each method.
fn lookup_alone<B: sslcounter_render::RenderAutodiff>(
    shape: &DecoderShape,
    plan: &Plan,
    device: &B::Device,
) -> Result<Vec<LookupTiming>, Box<dyn std::error::Error>> {
    let n = shape.samples_per_step();
    let volume = random_volume::<B>(shape, device);
    let points = random_points::<B>(n, 5, device);
    let mut lookup = Vec::new();
    for method in METHODS {
        let timing = time_runs(plan.warmup, plan.repetitions, |_| lookup_step(&volume, &points, method))?;
        let points_per_s = n as f64 / (timing.median_ms * 1e-3);
        eprintln!("lookup {method:?}: {:.2} ms", timing.median_ms);
        lookup.push(LookupTiming { method, timing, points_per_s });
    }
    Ok(lookup)
}

/// The decoder step's cost against K x M with the default lookup, and its log-log slope.
fn sweep<B: sslcounter_render::RenderAutodiff>(
    decoder: &BenchDecoder<B>,
    shape: &DecoderShape,
    plan: &Plan,
    device: &B::Device,
) -> Result<Sweep, Box<dyn std::error::Error>> {
    let method = TrilinearMethod::default();
    let mut points = Vec::new();
    for &k in plan.sweep_rays {
        let sweep_shape = DecoderShape { rays: k, ..*shape };
        let inputs = bench_inputs::<B>(&sweep_shape, 11, device)?;
        for &m in plan.sweep_samples {
            let timing = time_runs(plan.sweep_warmup, plan.sweep_repetitions, |i| {
                decoder_step(decoder, &inputs, m, method, i as u64)
            })?;
            let samples_per_step = k * m;
            let samples_per_s = samples_per_step as f64 / (timing.median_ms * 1e-3);
            eprintln!("sweep K={k} M={m}: {:.2} ms", timing.median_ms);
            points.push(SweepPoint {
                rays: k,
                samples: m,
                samples_per_step,
                median_ms: timing.median_ms,
                samples_per_s,
            });
        }
    }
    let fit: Vec<(f64, f64)> = points.iter().map(|p| (p.samples_per_step as f64, p.median_ms)).collect();
    Ok(Sweep {
        method,
        warmup: plan.sweep_warmup,
        repetitions: plan.sweep_repetitions,
        loglog_slope: loglog_slope(&fit),
        points,
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let (out, quick) = bench_args(concat!(env!("CARGO_MANIFEST_DIR"), "/../../bench/decoder.json"));
    let plan = if quick {
        Plan {
            warmup: 1,
            repetitions: 3,
            sweep_warmup: 0,
            sweep_repetitions: 1,
            sweep_rays: &[256, 512],
            sweep_samples: &[8, 16],
            chunk_rays: &[256],
        }
    } else {
        Plan {
            warmup: 3,
            repetitions: 15,
            sweep_warmup: 1,
            sweep_repetitions: 3,
            sweep_rays: &[512, 1024, 2048, 4096],
            sweep_samples: &[16, 32, 64],
            chunk_rays: &[64, 128, 256, 512],
        }
    };
    let shape = DecoderShape::default();
    let selected: Vec<&str> = selected_backends(&BACKENDS)?
        .into_iter()
        .filter(|&key| {
            let compiled = key != "flex" || cfg!(feature = "flex");
            if !compiled {
                eprintln!("*** {key}: not compiled in (--features {key}), skipped ***");
            }
            compiled
        })
        .collect();
    if selected.is_empty() {
        return Err("--backends: none of the backends named is compiled in; nothing measured".into());
    }
    let mut runs = Vec::new();
    if selected.len() > 1 {
        runs = runs_in_own_processes(&out, quick, &selected)?;
    } else if selected.contains(&"ndarray") {
        let name = "ndarray (simd, multi-threads): Autodiff<NdArray<f32>>";
        runs.push(serde_json::to_value(run::<burn::backend::Autodiff<burn::backend::NdArray>>(
            name, shape, &plan,
        )?)?);
    }
    #[cfg(feature = "flex")]
    if selected == ["flex"] {
        let name = "flex: Autodiff<Flex<f32>>";
        runs.push(serde_json::to_value(run::<burn::backend::Autodiff<burn::backend::Flex>>(
            name, shape, &plan,
        )?)?);
    }
    let report = Report {
        schema: "sslcounter-bench/decoder-bench/v4",
        optimised: !cfg!(debug_assertions),
        available_parallelism: std::thread::available_parallelism().map_or(1, |n| n.get()),
        shape,
        runs,
    };
    write_report(&out, &report)?;
    Ok(())
}
