//! Times the two volume-network bodies (height-stacked 2D convolutions and 3D convolutions), each
//! with im2col and with the backend's native convolutions, and a whole frame on the `tiny` and
//! `small` presets, on burn's ndarray backend:
//! `cargo run -p sslcounter-model --example volume_timing [-- REPS] [--skip-native]`.
//!
//! Prints median milliseconds of forward (`NdArray`) and forward + backward (`Autodiff<NdArray>`);
//! native convolutions on `small` run once (their ndarray backward takes up to a minute).
//! Run it on a quiet machine: a concurrent compile distorts every number.

use std::time::Instant;

use burn::backend::ndarray::NdArrayDevice;
use burn::backend::{Autodiff, NdArray};
use burn::tensor::{Distribution, Tensor};
use nalgebra::{Point3, Vector3};
use sslcounter_geometry::{Aabb, Camera, Distortion, Intrinsics, Pose, VoxelGrid};
use sslcounter_model::{ConvKernel, SslCounterConfig, VolumeNetKind};

type Train = Autodiff<NdArray>;

fn median_ms(reps: usize, mut run: impl FnMut()) -> f64 {
    run(); // warm-up
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            run();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn cameras(count: usize, size: [usize; 2]) -> Result<Vec<Camera>, Error> {
    let [h, w] = size;
    let f = 2.2 * w as f64;
    let k = Intrinsics::new(f, f, w as f64 / 2.0 - 0.5, h as f64 / 2.0 - 0.5)?;
    let mut out = Vec::new();
    for i in 0..count {
        let a = 2.0 * std::f64::consts::PI * i as f64 / count as f64;
        let eye = Point3::new(12.0 * a.cos(), 12.0 * a.sin(), 7.0);
        let pose = Pose::look_at(eye, Point3::origin(), Vector3::z())?;
        out.push(Camera::new(k, Distortion::None, pose, w as u32, h as u32)?);
    }
    Ok(out)
}

type Error = Box<dyn std::error::Error>;

/// The volume-network bodies, each with im2col and native convolutions.
fn volume_bodies(reps: usize, skip_native: bool, device: &NdArrayDevice) -> Result<(), Error> {
    println!("| preset | body | convolution | input | forward ms | forward + backward ms |");
    println!("|---|---|---|---|---|---|");
    for name in ["tiny", "small"] {
        let cfg = SslCounterConfig::preset(name.parse()?);
        let [nx, ny, nz] = cfg.grid_dims;
        for kind in [VolumeNetKind::HeightStacked, VolumeNetKind::Conv3d] {
            for conv in [ConvKernel::Im2col, ConvKernel::Native] {
                if skip_native && conv == ConvKernel::Native {
                    continue;
                }
                // The native backward is slow on ndarray (seconds to a minute): time it once.
                let runs = if conv == ConvKernel::Native && name != "tiny" { 1 } else { reps };
                let vcfg = cfg.volume.clone().with_kind(kind).with_conv(conv);
                let input = Tensor::<NdArray, 3>::random(
                    [1, vcfg.in_channels, nx * ny * nz],
                    Distribution::Normal(0.0, 1.0),
                    device,
                );
                let inner = vcfg.init::<NdArray>(device);
                let fwd = median_ms(runs, || {
                    let v = inner.forward(input.clone(), [nx, ny, nz]);
                    drop(v);
                });
                let net = vcfg.init::<Train>(device);
                let train_input = Tensor::<Train, 3>::from_inner(input.clone());
                let bwd = median_ms(runs, || {
                    if let Ok(v) = net.forward(train_input.clone(), [nx, ny, nz]) {
                        let _grads = v.powi_scalar(2).mean().backward();
                    }
                });
                println!(
                    "| {name} | {kind:?} | {conv:?} | [1, {}, {nz}x{ny}x{nx}] | {fwd:.1} | {bwd:.1} |",
                    vcfg.in_channels
                );
            }
        }
    }
    Ok(())
}

/// A whole frame (3 views), forward and forward + backward.
fn whole_frames(reps: usize, device: &NdArrayDevice) -> Result<(), Error> {
    println!(
        "| preset | views | frame forward ms (NdArray) | frame forward + backward ms (Autodiff<NdArray>) |"
    );
    println!("|---|---|---|---|");
    for name in ["tiny", "small"] {
        let cfg = SslCounterConfig::preset(name.parse()?);
        let aabb = Aabb::new(Point3::new(-5.0, -5.0, 0.0), Point3::new(5.0, 5.0, 2.0))?;
        let grid = VoxelGrid::new(aabb, cfg.grid_dims)?;
        let [h, w] = cfg.image_size;
        let cams = cameras(3, cfg.image_size)?;
        let model = cfg.init::<NdArray>(device)?;
        let plan = model.plan(&cams, &grid, [h, w], device)?;
        let images = Tensor::<NdArray, 4>::random([3, 3, h, w], Distribution::Uniform(0.0, 1.0), device);
        let fwd = median_ms(reps, || {
            let out = model.forward_with_plan(images.clone(), &plan);
            drop(out);
        });
        let train = cfg.init::<Train>(device)?;
        let train_plan = train.plan(&cams, &grid, [h, w], device)?;
        let train_images = Tensor::<Train, 4>::from_inner(images.clone());
        let bwd = median_ms(reps, || {
            if let Ok(out) = train.forward_with_plan(train_images.clone(), &train_plan) {
                let count = out.scene_count().powi_scalar(2).mean();
                let loss = out.image_density.powi_scalar(2).mean() + count;
                let _grads = loss.backward();
            }
        });
        println!("| {name} | 3 | {fwd:.1} | {bwd:.1} |");
    }
    Ok(())
}

/// The frame's stages one at a time: encoder, lifting, volume network, scene density.
fn stages(reps: usize, device: &NdArrayDevice) -> Result<(), Error> {
    println!(
        "| preset | stage (3 views) | forward ms (NdArray) | forward + backward ms (Autodiff<NdArray>) |"
    );
    println!("|---|---|---|---|");
    for name in ["tiny", "small"] {
        let cfg = SslCounterConfig::preset(name.parse()?);
        let aabb = Aabb::new(Point3::new(-5.0, -5.0, 0.0), Point3::new(5.0, 5.0, 2.0))?;
        let grid = VoxelGrid::new(aabb, cfg.grid_dims)?;
        let [h, w] = cfg.image_size;
        let cams = cameras(3, cfg.image_size)?;
        let model = cfg.init::<NdArray>(device)?;
        let train = cfg.init::<Train>(device)?;
        let plan = model.plan(&cams, &grid, [h, w], device)?;
        let train_plan = train.plan(&cams, &grid, [h, w], device)?;
        let images = Tensor::<NdArray, 4>::random([3, 3, h, w], Distribution::Uniform(0.0, 1.0), device);
        let encoded = model.encoder.forward(images.clone())?;
        let fused = model.lifting.forward(&encoded.pyramid, &plan)?;
        let volume = model.volume_net.forward(fused.clone(), cfg.grid_dims)?;

        let fwd = median_ms(reps, || drop(model.encoder.forward(images.clone())));
        let train_images = Tensor::<Train, 4>::from_inner(images.clone());
        let bwd = median_ms(reps, || {
            if let Ok(out) = train.encoder.forward(train_images.clone()) {
                let [a, b, c] = out.pyramid;
                let loss = a.mean() + b.mean() + c.mean() + out.density.mean();
                let _grads = loss.backward();
            }
        });
        println!("| {name} | encoder | {fwd:.1} | {bwd:.1} |");

        let fwd = median_ms(reps, || drop(model.lifting.forward(&encoded.pyramid, &plan)));
        let pyramid = encoded.pyramid.clone().map(|t| Tensor::<Train, 4>::from_inner(t).require_grad());
        let bwd = median_ms(reps, || {
            if let Ok(f) = train.lifting.forward(&pyramid, &train_plan) {
                let _grads = f.powi_scalar(2).mean().backward();
            }
        });
        println!("| {name} | lifting (sampling and fusion) | {fwd:.1} | {bwd:.1} |");

        let fwd = median_ms(reps, || drop(model.volume_net.forward(fused.clone(), cfg.grid_dims)));
        let train_fused = Tensor::<Train, 3>::from_inner(fused.clone()).require_grad();
        let bwd = median_ms(reps, || {
            if let Ok(v) = train.volume_net.forward(train_fused.clone(), cfg.grid_dims) {
                let _grads = v.powi_scalar(2).mean().backward();
            }
        });
        println!("| {name} | volume network | {fwd:.1} | {bwd:.1} |");

        let fwd = median_ms(reps, || drop(model.scene_density(volume.clone(), &plan)));
        let train_volume = Tensor::<Train, 5>::from_inner(volume.clone()).require_grad();
        let bwd = median_ms(reps, || {
            if let Ok(d) = train.scene_density(train_volume.clone(), &train_plan) {
                let _grads = d.sum().backward();
            }
        });
        println!("| {name} | scene density | {fwd:.1} | {bwd:.1} |");
    }
    Ok(())
}

fn main() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let skip_native = args.iter().any(|a| a == "--skip-native");
    let reps: usize = args.iter().find(|a| !a.starts_with("--")).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let device = Default::default();
    volume_bodies(reps, skip_native, &device)?;
    println!();
    whole_frames(reps, &device)?;
    println!();
    stages(reps, &device)
}
