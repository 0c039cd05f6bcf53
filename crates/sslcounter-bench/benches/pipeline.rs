//! Pipeline benchmark: `cargo bench -p sslcounter-bench --bench pipeline [-- OUT.json] [--quick]`.
//!
//! Measures, per backend (ndarray always; burn-flex under `--features flex`; burn-wgpu under
//! `--features wgpu` when an adapter works):
//!
//! - the lifting step at a fixed shape: 3 views, 32-channel features at strides 4, 8 and 16 of
//!   96 x 128 images, 48 x 48 x 8 voxel centres, bilinear sampling per level, masked mean and
//!   variance over the views that see each voxel, forward plus backward (voxel-views per second),
//!   fused and with burn's tensor ops (and with `grid_sample_2d`), and its sweep over voxels x
//!   views;
//! - a full training step (forward, backward, AdamW) and an inference pass per multi-view frame
//!   for the `small` configuration on the synthetic CityStreet preset (the step also with the
//!   fields, then the lifting, run by burn's tensor ops instead of the fused kernels, same
//!   weights), with the achieved FLOP/s
//!   of the training step from the analytic cost model (`SslCounterConfig::cost_for`: forward
//!   FLOPs of the frame plus the decoded ray samples, times 3 for forward and backward);
//! - the training step against image size (the sweep's log-log slope in pixels).
//!
//! Medians after warm-up. Writes JSON to `OUT.json` (default `bench/pipeline.json` at the
//! workspace root). `--backends=ndarray,flex` measures only those backends and keeps the other
//! backends' runs already in `OUT.json`; every run records when it was measured.
#![allow(missing_docs)]

use burn::module::AutodiffModule;
use burn::optim::{AdamWConfig, GradientsParams, Optimizer};
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{Distribution, ElementConversion, Tensor};
use serde::Serialize;
use sslcounter_bench::{
    bench_args, loglog_slope, runs_in_own_processes, selected_backends, time_runs, utc_now, write_report,
    BenchError, Timing,
};
use sslcounter_data::{generate, Dataset, Frame, Labels, Preset, Size, Split, SynthConfig};
use sslcounter_geometry::{Camera, VoxelGrid};
use sslcounter_model::encoder::pyramid_sizes;
use sslcounter_model::{ConvKernel, FeatureSampler, LiftingConfig, LiftingPlan};
use sslcounter_render::fields::FieldMethod;
use sslcounter_render::lifting::LiftMethod;
use sslcounter_render::RenderAutodiff;
use sslcounter_train::batch::frame_inputs;
use sslcounter_train::step::{frame_losses, StepKind};
use sslcounter_train::trainer::{frame_grid, init_system, model_config};
use sslcounter_train::{System, TrainConfig};

type Error = Box<dyn std::error::Error>;

/// The fixed lifting shape of the benchmark.
const LIFT_VIEWS: usize = 3;
const LIFT_CHANNELS: usize = 32;
const LIFT_IMAGE: [usize; 2] = [96, 128];
const LIFT_GRID: [usize; 3] = [48, 48, 8];

#[derive(Serialize)]
struct LiftingTiming {
    sampler: FeatureSampler,
    /// The implementation of a level with the `Trilinear` sampler (`None` for `GridSample`,
    /// which always runs burn ops).
    method: Option<LiftMethod>,
    views: usize,
    channels: usize,
    image: [usize; 2],
    grid: [usize; 3],
    voxels: usize,
    #[serde(flatten)]
    timing: Timing,
    voxel_views_per_s: f64,
}

#[derive(Serialize)]
struct LiftingPoint {
    views: usize,
    grid: [usize; 3],
    voxel_views: usize,
    median_ms: f64,
}

#[derive(Serialize)]
struct StepTiming {
    preset: &'static str,
    image: [usize; 2],
    views: usize,
    rays_per_view: usize,
    samples_per_ray: usize,
    #[serde(flatten)]
    timing: Timing,
    frames_per_s: f64,
    /// Analytic FLOPs of one step (3 x forward: frame encoder to scene density plus the decoded
    /// ray samples).
    flops_per_step: f64,
    achieved_gflops: f64,
}

#[derive(Serialize)]
struct InferenceTiming {
    #[serde(flatten)]
    timing: Timing,
    frames_per_s: f64,
    flops_per_frame: f64,
    achieved_gflops: f64,
}

#[derive(Serialize)]
struct ImagePoint {
    image: [usize; 2],
    pixels: usize,
    median_ms: f64,
}

#[derive(Serialize)]
struct BackendRun {
    /// `ndarray`, `flex` or `wgpu`.
    key: &'static str,
    backend: String,
    /// When the run was measured (UTC).
    measured: String,
    lifting: Vec<LiftingTiming>,
    lifting_sweep: Vec<LiftingPoint>,
    lifting_sweep_loglog_slope: Option<f64>,
    train_step: StepTiming,
    /// The same training step with the fields run by burn's tensor ops
    /// (`FieldMethod::Reference`) instead of the fused kernel.
    train_step_reference_fields: Timing,
    /// The same training step with the lifting run by burn's tensor ops
    /// (`LiftMethod::Reference`) instead of the fused kernel (fields fused).
    train_step_reference_lifting: Timing,
    /// The same training step with the convolutions' column matrices gathered by burn's strided
    /// slices (`ConvKernel::Im2colSlices`) instead of the fused kernel.
    train_step_reference_columns: Timing,
    inference: InferenceTiming,
    image_sweep: Vec<ImagePoint>,
    image_sweep_loglog_slope: Option<f64>,
}

#[derive(Serialize)]
struct Peak {
    /// `cores x clock x FLOP per cycle` (f32 FMA lanes from the CPU's instruction-set flags).
    gflops: f64,
    how: String,
}

#[derive(Serialize)]
struct Report {
    schema: &'static str,
    optimised: bool,
    available_parallelism: usize,
    cpu_peak: Option<Peak>,
    runs: Vec<serde_json::Value>,
}

/// The backends this binary can measure, in report order.
const BACKENDS: [&str; 3] = ["ndarray", "flex", "wgpu"];

/// A run's backend key; runs written before the key existed are named by the first word of
/// their backend label.
fn run_key(run: &serde_json::Value) -> String {
    match run["key"].as_str() {
        Some(k) => k.to_string(),
        None => run["backend"].as_str().unwrap_or("").split([' ', ':']).next().unwrap_or("").to_string(),
    }
}

struct Plan {
    warmup: usize,
    repetitions: usize,
    sweep_repetitions: usize,
    lift_grids: &'static [[usize; 3]],
    image_scales: &'static [f64],
}

/// The cameras and scene box of a synthetic rig with `views` views.
fn rig(views: usize) -> Result<(Vec<Camera>, sslcounter_geometry::Aabb), Error> {
    let mut cfg = SynthConfig::preset(Preset::CityStreet, Size::Tiny, 0);
    cfg.frames = [1, 0, 0];
    let data = generate(&cfg)?;
    let frame = data.samples.first().ok_or("no frame generated")?.frame();
    let cameras: Vec<Camera> = frame.views.iter().take(views).map(|v| v.camera.clone()).collect();
    if cameras.len() < views {
        return Err(format!("the rig has {} views, {views} wanted", cameras.len()).into());
    }
    Ok((cameras, frame.scene_box))
}

fn lifting_step<B: RenderAutodiff>(
    sampler: FeatureSampler,
    method: LiftMethod,
    views: usize,
    grid_dims: [usize; 3],
    plan: &Plan,
    repetitions: usize,
    device: &B::Device,
) -> Result<Timing, Error> {
    let (cameras, aabb) = rig(views)?;
    let grid = VoxelGrid::new(aabb, grid_dims)?;
    let lift_plan = LiftingPlan::<B>::new(&cameras, &grid, LIFT_IMAGE, device)?;
    let mut lifting = LiftingConfig { channels: LIFT_CHANNELS, sampler }.init::<B>(device);
    lifting.method = method;
    let features: Vec<Tensor<B, 4>> = pyramid_sizes(LIFT_IMAGE)
        .iter()
        .map(|&[h, w]| Tensor::random([views, LIFT_CHANNELS, h, w], Distribution::Uniform(-1.0, 1.0), device))
        .collect();
    Ok(time_runs(plan.warmup, repetitions, |_| {
        let levels: Vec<Tensor<B, 4>> = features.iter().map(|f| f.clone().require_grad()).collect();
        let pyramid = [levels[0].clone(), levels[1].clone(), levels[2].clone()];
        let fused = lifting
            .forward(&pyramid, &lift_plan)
            .map_err(|e| BenchError::Invalid { name: "lifting", detail: e.to_string() })?;
        let grads = fused.sum().backward();
        let g = levels[0].grad(&grads).map(|g| g.sum().into_scalar().elem::<f64>()).unwrap_or(0.0);
        Ok(g)
    })?)
}

struct StepSetup<B: AutodiffBackend> {
    dataset: Dataset,
    config: TrainConfig,
    system: System<B>,
}

/// Which implementation the fused operations of the `small` model run with.
#[derive(Clone, Copy)]
struct Methods {
    fields: FieldMethod,
    lifting: LiftMethod,
    conv: ConvKernel,
}

/// Every operation fused (the defaults).
const FUSED: Methods =
    Methods { fields: FieldMethod::Fused, lifting: LiftMethod::Fused, conv: ConvKernel::Im2col };

/// The `small` training setup on two synthetic CityStreet frames, images scaled by `scale`, the
/// fields and the lifting run with `methods`.
fn small_setup<B: RenderAutodiff>(
    scale: f64,
    methods: Methods,
    device: &B::Device,
) -> Result<StepSetup<B>, Error> {
    let mut cfg = SynthConfig::preset(Preset::CityStreet, Size::Small, 0);
    cfg.frames = [2, 0, 0];
    cfg.width = ((f64::from(cfg.width) * scale) as u32).max(16);
    cfg.height = ((f64::from(cfg.height) * scale) as u32).max(16);
    let dataset = generate(&cfg)?;
    let config = TrainConfig::small().resolved_for(dataset.depth_prior)?;
    let network = model_config(&config, &dataset)?.with_conv_kernel(methods.conv);
    let mut system = init_system::<B>(&network, 0, device)?;
    system.network.fields.method = methods.fields;
    system.network.lifting.method = methods.lifting;
    Ok(StepSetup { dataset, config, system })
}

fn first_frame(dataset: &Dataset) -> Result<(&Frame, &Labels), Error> {
    let s = dataset.split(Split::Train).next().ok_or("no training frame")?;
    Ok((s.frame(), s.labels()))
}

/// Median time of one full training step (supervised and SSL terms, backward, AdamW).
fn train_steps<B: RenderAutodiff>(
    setup: StepSetup<B>,
    warmup: usize,
    repetitions: usize,
    device: &B::Device,
) -> Result<(Timing, StepSetup<B>), Error> {
    let StepSetup { dataset, config, system } = setup;
    let (frame, labels) = first_frame(&dataset)?;
    let grid = frame_grid(&dataset, frame)?;
    let mut optim = AdamWConfig::new().init::<B, System<B>>();
    let mut model = Some(system);
    let timing = time_runs(warmup, repetitions, |i| {
        let Some(current) = model.take() else { return Ok(0.0) };
        let kind = StepKind { supervised: true, ssl: true, seed: i as u64 };
        let losses = frame_losses(&current, &config, frame, Some(labels), &grid, kind, device)
            .map_err(|e| BenchError::Invalid { name: "step", detail: e.to_string() })?;
        let Some(total) = losses.total() else { return Ok(0.0) };
        let value = total.clone().into_scalar().elem::<f64>();
        let grads = GradientsParams::from_grads(total.backward(), &current);
        let next = optim.step(1e-4, current, grads);
        // Wait for the update on asynchronous backends.
        let _ = B::sync(device);
        model = Some(next);
        Ok(value)
    })?;
    let system = model.ok_or("the model was lost in a step")?;
    Ok((timing, StepSetup { dataset, config, system }))
}

/// The lifting step at the fixed shape, fused, as burn tensor ops and with `grid_sample_2d`.
fn lifting_at_fixed_shape<B: RenderAutodiff>(
    plan: &Plan,
    device: &B::Device,
) -> Result<Vec<LiftingTiming>, Error> {
    let variants = [
        (FeatureSampler::Trilinear, Some(LiftMethod::Fused)),
        (FeatureSampler::Trilinear, Some(LiftMethod::Reference)),
        (FeatureSampler::GridSample, None),
    ];
    let mut lifting = Vec::new();
    for (sampler, method) in variants {
        let timing = lifting_step::<B>(
            sampler,
            method.unwrap_or_default(),
            LIFT_VIEWS,
            LIFT_GRID,
            plan,
            plan.repetitions,
            device,
        )?;
        let voxels = LIFT_GRID.iter().product::<usize>();
        let voxel_views_per_s = (voxels * LIFT_VIEWS) as f64 / (timing.median_ms * 1e-3);
        eprintln!(
            "lifting {sampler:?} {method:?}: {:.2} ms, {:.3e} voxel-views/s",
            timing.median_ms, voxel_views_per_s
        );
        lifting.push(LiftingTiming {
            sampler,
            method,
            views: LIFT_VIEWS,
            channels: LIFT_CHANNELS,
            image: LIFT_IMAGE,
            grid: LIFT_GRID,
            voxels,
            timing,
            voxel_views_per_s,
        });
    }
    Ok(lifting)
}

/// The default lifting over the plan's grids and one to three views, with its log-log slope in
/// voxels x views.
fn lifting_sweep<B: RenderAutodiff>(
    plan: &Plan,
    device: &B::Device,
) -> Result<(Vec<LiftingPoint>, Option<f64>), Error> {
    let mut sweep = Vec::new();
    for &grid in plan.lift_grids {
        for views in 1..=LIFT_VIEWS {
            let t = lifting_step::<B>(
                FeatureSampler::default(),
                LiftMethod::default(),
                views,
                grid,
                plan,
                plan.sweep_repetitions,
                device,
            )?;
            let voxel_views = grid.iter().product::<usize>() * views;
            eprintln!("lifting sweep {grid:?} x {views} views: {:.2} ms", t.median_ms);
            sweep.push(LiftingPoint { views, grid, voxel_views, median_ms: t.median_ms });
        }
    }
    let fit: Vec<(f64, f64)> = sweep.iter().map(|p| (p.voxel_views as f64, p.median_ms)).collect();
    Ok((sweep, loglog_slope(&fit)))
}

/// The `small` config's training step (fused), with the analytic FLOPs of a step; returns the
/// trained setup too, and the FLOPs of one frame's forward pass, for the inference pass.
fn fused_train_step<B: RenderAutodiff>(
    plan: &Plan,
    device: &B::Device,
) -> Result<(StepTiming, StepSetup<B>, f64), Error> {
    let setup = small_setup::<B>(1.0, FUSED, device)?;
    let (frame, _) = first_frame(&setup.dataset)?;
    let views = frame.views.len();
    let image = [frame.views[0].image.height as usize, frame.views[0].image.width as usize];
    let network = model_config(&setup.config, &setup.dataset)?;
    let grid = frame_grid(&setup.dataset, frame)?;
    let cost = network.cost_for(views, image, grid.dims)?;
    let points = views * setup.config.rays_per_view * setup.config.samples_per_ray;
    let flops_per_step = 3.0 * (cost.frame_flops() + cost.decoder_flops(points)) as f64;
    let (rays_per_view, samples_per_ray) = (setup.config.rays_per_view, setup.config.samples_per_ray);
    let (timing, setup) = train_steps(setup, plan.warmup, plan.repetitions, device)?;
    let achieved_gflops = flops_per_step / (timing.median_ms * 1e-3) / 1e9;
    eprintln!("train step: {:.1} ms, {:.2} GFLOP/s", timing.median_ms, achieved_gflops);
    let step = StepTiming {
        preset: "citystreet small",
        image,
        views,
        rays_per_view,
        samples_per_ray,
        frames_per_s: 1e3 / timing.median_ms,
        timing,
        flops_per_step,
        achieved_gflops,
    };
    Ok((step, setup, cost.frame_flops() as f64))
}

/// The same training step with one part run by burn's tensor ops (the reference), same weights.
fn reference_train_step<B: RenderAutodiff>(
    methods: Methods,
    what: &str,
    plan: &Plan,
    device: &B::Device,
) -> Result<Timing, Error> {
    let reference = small_setup::<B>(1.0, methods, device)?;
    let (timing, _) = train_steps(reference, plan.warmup, plan.repetitions, device)?;
    eprintln!("train step, reference {what}: {:.1} ms", timing.median_ms);
    Ok(timing)
}

/// An inference pass (forward only) of the trained `setup` on its first frame, of
/// `flops_per_frame`.
fn inference<B: RenderAutodiff>(
    setup: &StepSetup<B>,
    flops_per_frame: f64,
    plan: &Plan,
    device: &B::Device,
) -> Result<InferenceTiming, Error> {
    let (frame, _) = first_frame(&setup.dataset)?;
    let model = setup.system.valid();
    let inputs = frame_inputs::<B::InnerBackend>(frame, device)?;
    let grid = frame_grid(&setup.dataset, frame)?;
    let timing = time_runs(plan.warmup, plan.repetitions, |_| {
        let out = model
            .network
            .forward(inputs.images.clone(), &inputs.cameras, &grid)
            .map_err(|e| BenchError::Invalid { name: "forward", detail: e.to_string() })?;
        Ok(out.scene_count().into_scalar().elem::<f64>())
    })?;
    eprintln!("inference: {:.1} ms/frame", timing.median_ms);
    Ok(InferenceTiming {
        frames_per_s: 1e3 / timing.median_ms,
        achieved_gflops: flops_per_frame / (timing.median_ms * 1e-3) / 1e9,
        flops_per_frame,
        timing,
    })
}

/// The training step against image size, with its log-log slope in pixels.
fn image_sweep<B: RenderAutodiff>(
    plan: &Plan,
    device: &B::Device,
) -> Result<(Vec<ImagePoint>, Option<f64>), Error> {
    let mut sweep = Vec::new();
    for &scale in plan.image_scales {
        let setup = small_setup::<B>(scale, FUSED, device)?;
        let (frame, _) = first_frame(&setup.dataset)?;
        let image = [frame.views[0].image.height as usize, frame.views[0].image.width as usize];
        let (t, _) = train_steps(setup, 1, plan.sweep_repetitions, device)?;
        eprintln!("train step at {image:?}: {:.1} ms", t.median_ms);
        sweep.push(ImagePoint { image, pixels: image[0] * image[1], median_ms: t.median_ms });
    }
    let fit: Vec<(f64, f64)> = sweep.iter().map(|p| (p.pixels as f64, p.median_ms)).collect();
    Ok((sweep, loglog_slope(&fit)))
}

/// Every measurement of one backend.
fn run<B: RenderAutodiff>(
    key: &'static str,
    backend: &str,
    plan: &Plan,
    device: B::Device,
) -> Result<serde_json::Value, Error> {
    eprintln!("== {backend}");
    let measured = utc_now();
    let lifting = lifting_at_fixed_shape::<B>(plan, &device)?;
    let (lifting_sweep, lifting_sweep_loglog_slope) = lifting_sweep::<B>(plan, &device)?;
    let (train_step, setup, flops_per_frame) = fused_train_step::<B>(plan, &device)?;
    let train_step_reference_fields = reference_train_step::<B>(
        Methods { fields: FieldMethod::Reference, ..FUSED },
        "fields",
        plan,
        &device,
    )?;
    let train_step_reference_lifting = reference_train_step::<B>(
        Methods { lifting: LiftMethod::Reference, ..FUSED },
        "lifting",
        plan,
        &device,
    )?;
    let train_step_reference_columns = reference_train_step::<B>(
        Methods { conv: ConvKernel::Im2colSlices, ..FUSED },
        "convolution columns",
        plan,
        &device,
    )?;
    let inference = inference(&setup, flops_per_frame, plan, &device)?;
    let (image_sweep, image_sweep_loglog_slope) = image_sweep::<B>(plan, &device)?;
    Ok(serde_json::to_value(BackendRun {
        key,
        backend: backend.to_string(),
        measured,
        lifting,
        lifting_sweep,
        lifting_sweep_loglog_slope,
        train_step,
        train_step_reference_fields,
        train_step_reference_lifting,
        train_step_reference_columns,
        inference,
        image_sweep_loglog_slope,
        image_sweep,
    })?)
}

/// Nominal f32 peak of this CPU: logical cores x clock x FLOP per cycle per core (two FMA units
/// of 16 lanes with AVX-512, of 8 with AVX2 + FMA, else 4-lane SSE without FMA).
fn cpu_peak() -> Option<Peak> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let flags = info.lines().find(|l| l.starts_with("flags"))?.to_string();
    let has = |f: &str| flags.split_whitespace().any(|x| x == f);
    let mhz: f64 = info.lines().find(|l| l.starts_with("cpu MHz"))?.split(':').nth(1)?.trim().parse().ok()?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
    let (per_cycle, isa) = if has("avx512f") {
        (64.0, "AVX-512: 2 FMA x 16 lanes x 2")
    } else if has("avx2") && has("fma") {
        (32.0, "AVX2: 2 FMA x 8 lanes x 2")
    } else {
        (8.0, "SSE: 2 x 4 lanes")
    };
    Some(Peak {
        gflops: cores * mhz * 1e-3 * per_cycle,
        how: format!("{cores} logical cores x {mhz:.0} MHz x {per_cycle} FLOP/cycle ({isa})"),
    })
}

/// The default wgpu device and the adapter wgpu chose for it (name, device type, API, driver),
/// or `None` where there is no usable adapter (burn panics then; the probe catches it).
#[cfg(feature = "wgpu")]
fn wgpu_device() -> Option<(burn::backend::wgpu::WgpuDevice, String)> {
    use burn::backend::wgpu::{graphics::AutoGraphicsApi, init_setup, RuntimeOptions, WgpuDevice};
    let device = WgpuDevice::default();
    let probe = device.clone();
    std::panic::catch_unwind(move || {
        let info = init_setup::<AutoGraphicsApi>(&probe, RuntimeOptions::default()).adapter.get_info();
        Tensor::<burn::backend::Wgpu, 1>::ones([4], &probe).sum().into_scalar();
        format!("{}, {:?} via {:?}, driver {}", info.name, info.device_type, info.backend, info.driver_info)
    })
    .ok()
    .map(|adapter| (device, adapter))
}

impl Plan {
    /// The full plan, or a quick look (`--quick`: fewer repetitions and sweep points).
    fn new(quick: bool) -> Self {
        if quick {
            Plan {
                warmup: 1,
                repetitions: 3,
                sweep_repetitions: 1,
                lift_grids: &[[24, 24, 4], [48, 48, 8]],
                image_scales: &[0.5, 1.0],
            }
        } else {
            Plan {
                warmup: 2,
                repetitions: 9,
                sweep_repetitions: 3,
                lift_grids: &[[24, 24, 4], [48, 48, 8], [96, 96, 8]],
                image_scales: &[0.5, 1.0, 1.5, 2.0],
            }
        }
    }
}

/// The runs to write: the `measured` ones, and for the backends not `selected` their earlier
/// runs from `out`, in the order of [`BACKENDS`].
fn merge_with_earlier(
    out: &std::path::Path,
    selected: &[&str],
    measured: Vec<serde_json::Value>,
) -> Result<Vec<serde_json::Value>, Error> {
    let earlier: Vec<serde_json::Value> = if selected.len() < BACKENDS.len() {
        match std::fs::read_to_string(out) {
            Ok(text) => serde_json::from_str::<serde_json::Value>(&text)
                .map_err(|e| format!("{}: cannot keep its other runs: {e}", out.display()))?["runs"]
                .as_array()
                .cloned()
                .unwrap_or_default(),
            Err(_) => Vec::new(),
        }
    } else {
        Vec::new()
    };
    let mut runs = Vec::new();
    for key in BACKENDS {
        let fresh = measured.iter().find(|r| run_key(r) == key);
        let kept = earlier.iter().find(|r| run_key(r) == key && !selected.contains(&key));
        runs.extend(fresh.or(kept).cloned());
    }
    Ok(runs)
}

fn main() -> Result<(), Error> {
    let (out, quick) = bench_args(concat!(env!("CARGO_MANIFEST_DIR"), "/../../bench/pipeline.json"));
    let plan = Plan::new(quick);
    let selected = selected_backends(&BACKENDS)?;
    let measured = if selected.len() > 1 {
        runs_in_own_processes(&out, quick, &selected)?
    } else {
        measure(&plan, &selected)?
    };
    let runs = merge_with_earlier(&out, &selected, measured)?;
    let report = Report {
        schema: "sslcounter-train/pipeline-bench/v2",
        optimised: !cfg!(debug_assertions),
        available_parallelism: std::thread::available_parallelism().map_or(1, |n| n.get()),
        cpu_peak: cpu_peak(),
        runs,
    };
    write_report(&out, &report)?;
    Ok(())
}

/// Every backend of `selected` compiled in, measured in this process, in report order.
fn measure(plan: &Plan, selected: &[&str]) -> Result<Vec<serde_json::Value>, Error> {
    let ndarray_name = "ndarray (simd, multi-threads): Autodiff<NdArray<f32>>";
    let mut measured: Vec<serde_json::Value> = Vec::new();
    if selected.contains(&"ndarray") {
        measured.push(run::<burn::backend::Autodiff<burn::backend::NdArray<f32>>>(
            "ndarray",
            ndarray_name,
            plan,
            Default::default(),
        )?);
    }
    #[cfg(feature = "flex")]
    if selected.contains(&"flex") {
        measured.push(run::<burn::backend::Autodiff<burn::backend::Flex>>(
            "flex",
            "flex (simd, rayon): Autodiff<Flex<f32>>",
            plan,
            Default::default(),
        )?);
    }
    for (key, compiled) in [("flex", cfg!(feature = "flex")), ("wgpu", cfg!(feature = "wgpu"))] {
        if selected.contains(&key) && !compiled {
            eprintln!("*** {key}: not compiled in (--features {key}), skipped ***");
        }
    }
    #[cfg(feature = "wgpu")]
    if selected.contains(&"wgpu") {
        match wgpu_device() {
            Some((device, adapter)) => {
                let name = format!("wgpu ({adapter}): Autodiff<Wgpu<f32>>");
                measured
                    .push(run::<burn::backend::Autodiff<burn::backend::Wgpu>>("wgpu", &name, plan, device)?)
            }
            None => eprintln!("*** wgpu: no usable adapter, skipped ***"),
        }
    }
    Ok(measured)
}
