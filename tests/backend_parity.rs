//! Backend parity: encoder, lifting, trilinear lookup, NeuS compositing and one training step
//! (`sslcounter_suite::parity`, in `tests/support/parity.rs`) on burn-flex and burn-wgpu
//! against ndarray, output by output.
//!
//! Tolerances are relative to the largest magnitude of each reference output
//! (`max |a - b| / max |a|`, see [`sslcounter_suite::parity::compare`]):
//!
//! - [`FORWARD_TOLERANCE`] for values a pass computes,
//! - [`GRADIENT_TOLERANCE`] for gradients, whose long chains of products and sums (and, on the
//!   GPU, a different order of summation and different `exp` / `log` kernels) round differently,
//! - [`STEP_TOLERANCE`] for the loss terms before and after one AdamW step.
//!
//! Measured on lavapipe (Mesa's software Vulkan) and burn-flex against ndarray (with its SIMD
//! kernels, as the workspace's test build has them):
//!
//! - on an Intel Xeon (AVX-512): at most 6.3e-5 for forward values (compositing's colour and
//!   density, from different `exp` kernels), 1.1e-4 for gradients (compositing's `beta`), 1.7e-6
//!   for the step's loss terms; everything else 2.4e-6 or less;
//! - on an AMD EPYC (AVX2): at most 2.9e-4 forward (compositing's colour and density), 5.6e-4
//!   for gradients (compositing's SDF gradient; the lifting's feature-map gradients 2.6e-4),
//!   3.2e-6 for the step's losses. flex and wgpu differ from ndarray there by the same amount,
//!   output by output, which points at ndarray's side (likely its SIMD kernels; not confirmed).
//!
//! With colour and density composited at interval midpoints (and rays sampled past the floor),
//! the compositing SDF gradient on that AMD EPYC differs by 1.07e-3, for flex and wgpu alike (so
//! again ndarray's side); the gradient tolerance is 2e-3 since. The ndarray side's cause was found
//! later: burn-ndarray's SIMD `recip` is the approximate reciprocal instruction (relative error
//! about 3e-5), which the reference sigmoid then used and burn's division backward still uses
//! (docs/experiments.md section 12). Those numbers predate two changes: the sigmoid divides now,
//! and ndarray and flex composite with the same fused kernel, so `composite.*` compares the kernel
//! with itself there (and with wgpu's GPU kernel, within 8.8e-7 on lavapipe), while
//! `composite_reference.*` compares the tensor reference across all three. On wgpu
//! `trilinear_fused.*` and `lifting.*` run the GPU lookup kernels. The tolerances leave room for
//! other CPUs and GPUs, though the AVX2 numbers are within a factor of two of them.
//!
//! The wgpu part needs a Vulkan (or Metal / DirectX) adapter. CI installs Mesa's software
//! Vulkan driver (lavapipe) and sets `SSLCOUNTER_REQUIRE_WGPU=1`, which turns a missing adapter
//! into a failure; elsewhere the test prints that it skipped, on stderr, and passes.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

use burn::backend::{Autodiff, Flex, NdArray, Wgpu};
use burn::tensor::Tensor;
use sslcounter_suite::parity::{compare, run_passes, ParityCase, PassOutput};

/// Relative tolerance of forward values.
const FORWARD_TOLERANCE: f64 = 5e-4;
/// Relative tolerance of gradients.
const GRADIENT_TOLERANCE: f64 = 2e-3;
/// Relative tolerance of the loss terms of the training step.
const STEP_TOLERANCE: f64 = 1e-4;

type Reference = Autodiff<NdArray<f32>>;

fn reference() -> (ParityCase, Vec<PassOutput>) {
    let device = Default::default();
    let case = ParityCase::new::<Reference>(&device).unwrap();
    let outputs = run_passes::<Reference>(&case, &device).unwrap();
    (case, outputs)
}

fn tolerance(name: &str) -> f64 {
    if name.starts_with("step.") {
        STEP_TOLERANCE
    } else if name.contains(".grad_") {
        GRADIENT_TOLERANCE
    } else {
        FORWARD_TOLERANCE
    }
}

/// Prints every deviation (so a passing run still shows how close it was) and fails on the
/// first output beyond its tolerance.
fn check(backend: &str, reference: &[PassOutput], run: &[PassOutput]) {
    let deviations = compare(reference, run);
    assert_eq!(deviations.len(), reference.len());
    let mut failures = Vec::new();
    for d in &deviations {
        let tol = tolerance(&d.name);
        eprintln!("{backend:>6} {:<34} relative {:.2e} (tolerance {tol:.0e})", d.name, d.relative);
        if !(d.relative <= tol) {
            failures.push(format!("{}: relative {:.3e} > {tol:.0e}", d.name, d.relative));
        }
    }
    assert!(failures.is_empty(), "{backend} differs from ndarray:\n{}", failures.join("\n"));
}

#[test]
fn flex_matches_ndarray() {
    let (case, expected) = reference();
    let device = Default::default();
    let got = run_passes::<Autodiff<Flex>>(&case, &device).unwrap();
    check("flex", &expected, &got);
}

/// The default wgpu device if one works, with the adapter wgpu chose for it (so the output says
/// whether a GPU or a software driver ran the passes): burn panics when there is no adapter, so
/// the probe runs under `catch_unwind`.
fn wgpu_device() -> Option<(burn::backend::wgpu::WgpuDevice, String)> {
    use burn::backend::wgpu::{graphics::AutoGraphicsApi, init_setup, RuntimeOptions, WgpuDevice};
    let device = WgpuDevice::default();
    let probe = device.clone();
    let works = std::panic::catch_unwind(move || {
        let info = init_setup::<AutoGraphicsApi>(&probe, RuntimeOptions::default()).adapter.get_info();
        let sum = Tensor::<Wgpu, 1>::ones([4], &probe).sum().into_scalar();
        (sum == 4.0).then(|| format!("{}, {:?} via {:?}", info.name, info.device_type, info.backend))
    });
    works.ok().flatten().map(|adapter| (device, adapter))
}

#[test]
fn wgpu_matches_ndarray() {
    let required = std::env::var("SSLCOUNTER_REQUIRE_WGPU").is_ok_and(|v| v == "1");
    let Some((device, adapter)) = wgpu_device() else {
        assert!(
            !required,
            "SSLCOUNTER_REQUIRE_WGPU=1 but wgpu found no usable adapter \
             (on Debian: apt-get install mesa-vulkan-drivers)"
        );
        eprintln!(
            "\n*** SKIPPED wgpu parity: no usable wgpu adapter on this machine. Install a Vulkan \
             driver (Debian: apt-get install mesa-vulkan-drivers) or set SSLCOUNTER_REQUIRE_WGPU=1 \
             to make this a failure. ***\n"
        );
        return;
    };
    let (case, expected) = reference();
    eprintln!("wgpu adapter: {adapter}");
    let got = run_passes::<Autodiff<Wgpu>>(&case, &device).unwrap();
    check("wgpu", &expected, &got);
}
