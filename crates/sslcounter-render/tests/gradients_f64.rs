//! Gradient checks in f64 against central finite differences.
//!
//! These live in their own test binary because burn 0.21 keeps the default float dtype per
//! device *type* for the whole process (`DeviceSettingsRegistry`): `NdArray<f32>` and
//! `NdArray<f64>` share `NdArrayDevice`, so whichever runs first fixes the dtype of every later
//! tensor. This binary only uses `NdArray<f64>`.
//!
//! Tolerance: `|fd - autodiff| < 1e-6 (1 + |fd|)` with step `h = 1e-6` (f64 central
//! differences are accurate to about `1e-9` here).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use burn::tensor::{backend::Backend, Distribution, Tensor, TensorData};
use sslcounter_render::composite::composite;
use sslcounter_render::neus::neus_weights;
use sslcounter_render::pixels::PixelSample;
use sslcounter_render::rays::{HostRay, HostRays, RayBatch};
use sslcounter_render::sampling::{stratified_samples, StratifiedConfig};
use sslcounter_render::trilinear::{trilinear, TrilinearMethod};

type GradBackend = burn::backend::Autodiff<burn::backend::NdArray<f64>>;

const METHODS: [TrilinearMethod; 2] = [TrilinearMethod::Gather, TrilinearMethod::GridSampleSlices];

fn to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f64> {
    t.into_data().convert::<f64>().to_vec().unwrap()
}

/// `k` rays along +x from the origin, hitting the box over `[near, far]`.
fn rays<B: Backend>(k: usize, near: f64, far: f64) -> RayBatch<B> {
    let pixel = PixelSample { view: 0, x: 0, y: 0 };
    let v =
        (0..k).map(|_| HostRay::new(pixel, [0.0; 3], [1.0, 0.0, 0.0], Some((near, far))).unwrap()).collect();
    HostRays { rays: v }.to_batch(&Default::default()).unwrap()
}

/// Central finite differences of `sum(out * probe)` against the autodiff gradient, in f64.
#[test]
fn gradient_in_volume_and_points_matches_finite_differences() {
    type G = GradBackend;
    let device = Default::default();
    let dims = [1, 2, 3, 4, 5];
    let vol_data = Tensor::<G, 5>::random(dims, Distribution::Default, &device).into_data();
    // Points away from voxel-centre planes (where the lookup has kinks) and inside the hull.
    let pts_data = TensorData::new(
        vec![0.11f64, -0.23, 0.07, -0.52, 0.31, -0.38, 0.43, 0.17, 0.29, -0.13, 0.57, -0.09],
        [1, 4, 3],
    );
    let probe = Tensor::<G, 3>::random([1, 4, 2], Distribution::Default, &device);
    let probe_data = probe.into_data();
    for method in METHODS {
        let f = |vol: Tensor<G, 5>, pts: Tensor<G, 3>| -> Tensor<G, 1> {
            let probe = Tensor::<G, 3>::from_data(probe_data.clone(), &device);
            (trilinear(vol, pts, method).unwrap() * probe).sum()
        };
        let vol = Tensor::<G, 5>::from_data(vol_data.clone(), &device).require_grad();
        let pts = Tensor::<G, 3>::from_data(pts_data.clone(), &device).require_grad();
        let grads = f(vol.clone(), pts.clone()).backward();
        let g_vol: Vec<f64> = vol.grad(&grads).unwrap().into_data().to_vec().unwrap();
        let g_pts: Vec<f64> = pts.grad(&grads).unwrap().into_data().to_vec().unwrap();

        let h = 1e-6;
        let eval = |v: &[f64], p: &[f64]| -> f64 {
            let vol = Tensor::<G, 5>::from_data(TensorData::new(v.to_vec(), dims), &device);
            let pts = Tensor::<G, 3>::from_data(TensorData::new(p.to_vec(), [1, 4, 3]), &device);
            f(vol, pts).into_scalar()
        };
        let v0: Vec<f64> = vol_data.to_vec().unwrap();
        let p0: Vec<f64> = pts_data.to_vec().unwrap();
        for i in (0..v0.len()).step_by(7) {
            let (mut vp, mut vm) = (v0.clone(), v0.clone());
            vp[i] += h;
            vm[i] -= h;
            let fd = (eval(&vp, &p0) - eval(&vm, &p0)) / (2.0 * h);
            assert!((fd - g_vol[i]).abs() < 1e-6, "{method:?} volume {i}: fd {fd} vs {}", g_vol[i]);
        }
        for i in 0..p0.len() {
            let (mut pp, mut pm) = (p0.clone(), p0.clone());
            pp[i] += h;
            pm[i] -= h;
            let fd = (eval(&v0, &pp) - eval(&v0, &pm)) / (2.0 * h);
            assert!(
                (fd - g_pts[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "{method:?} point {i}: fd {fd} vs {}",
                g_pts[i]
            );
        }
    }
}

/// Central finite differences in f64 of a scalar function of the SDF and of `v`.
#[test]
fn weights_gradient_matches_finite_differences() {
    type G = GradBackend;
    let device = Default::default();
    let sdf0 = vec![0.4f64, 0.25, 0.08, -0.05, -0.2, -0.3, 0.1, 0.05, 0.0, -0.02, -0.1, -0.4];
    let probe: Vec<f64> = (0..12).map(|i| 0.3 + 0.1 * f64::from(i)).collect();
    let v0 = 0.12f64;
    let f = |sdf: Tensor<G, 2>, v: Tensor<G, 1>| -> Tensor<G, 1> {
        let beta = (v * 10.0).exp().clamp(1e-6, 1e6);
        let p = Tensor::<G, 2>::from_data(TensorData::new(probe.clone(), [2, 6]), &device);
        (neus_weights(sdf, beta) * p).sum()
    };
    let sdf = Tensor::<G, 2>::from_data(TensorData::new(sdf0.clone(), [2, 6]), &device).require_grad();
    let v = Tensor::<G, 1>::from_data(TensorData::new(vec![v0], [1]), &device).require_grad();
    let grads = f(sdf.clone(), v.clone()).backward();
    let g_sdf: Vec<f64> = sdf.grad(&grads).unwrap().into_data().to_vec().unwrap();
    let g_v: f64 = v.grad(&grads).unwrap().into_scalar();
    let eval = |s: &[f64], v: f64| -> f64 {
        f(
            Tensor::from_data(TensorData::new(s.to_vec(), [2, 6]), &device),
            Tensor::from_data(TensorData::new(vec![v], [1]), &device),
        )
        .into_scalar()
    };
    let h = 1e-6;
    for i in 0..12 {
        let (mut p, mut m) = (sdf0.clone(), sdf0.clone());
        p[i] += h;
        m[i] -= h;
        let fd = (eval(&p, v0) - eval(&m, v0)) / (2.0 * h);
        assert!((fd - g_sdf[i]).abs() < 1e-6 * (1.0 + fd.abs()), "sdf {i}: fd {fd} vs {}", g_sdf[i]);
    }
    let fd = (eval(&sdf0, v0 + h) - eval(&sdf0, v0 - h)) / (2.0 * h);
    assert!((fd - g_v).abs() < 1e-6 * (1.0 + fd.abs()), "v: fd {fd} vs {g_v}");
    assert!(g_v.abs() > 1e-3, "the beta gradient should not vanish here: {g_v}");
}

/// Central finite differences in f64 of the composited outputs with respect to the SDF
/// values and the sharpness parameter `v`.
#[test]
fn composite_gradient_matches_finite_differences() {
    type G = GradBackend;
    let device = Default::default();
    let r = rays::<G>(2, 0.2, 1.4);
    let s = stratified_samples(&r, &StratifiedConfig { samples_per_ray: 7, jitter: true }, 3).unwrap();
    let t0: Vec<f64> = to_vec(s.t.clone());
    let sdf0: Vec<f64> = t0.iter().enumerate().map(|(i, t)| (if i < 7 { 0.8 } else { 0.6 }) - t).collect();
    let colours = Tensor::<G, 3>::random([2, 7, 3], Distribution::Default, &device);
    let dens = Tensor::<G, 2>::random([2, 7], Distribution::Default, &device);
    let v0 = 0.15;
    let f = |sdf: Tensor<G, 2>, v: Tensor<G, 1>| -> Tensor<G, 1> {
        let b = (v * 10.0).exp().clamp(1e-6, 1e6);
        let out = composite(&s, sdf, colours.clone(), dens.clone(), b).unwrap();
        out.depth.sum() * 0.7 + out.colour.sum() * 0.3 + out.density.sum() * 1.1 + out.opacity.sum()
    };
    let sdf = Tensor::<G, 2>::from_data(TensorData::new(sdf0.clone(), [2, 7]), &device).require_grad();
    let v = Tensor::<G, 1>::from_data(TensorData::new(vec![v0], [1]), &device).require_grad();
    let grads = f(sdf.clone(), v.clone()).backward();
    let g_sdf = to_vec(sdf.grad(&grads).unwrap());
    let g_v = v.grad(&grads).unwrap().into_scalar();
    let eval = |x: &[f64], v: f64| -> f64 {
        f(
            Tensor::from_data(TensorData::new(x.to_vec(), [2, 7]), &device),
            Tensor::from_data(TensorData::new(vec![v], [1]), &device),
        )
        .into_scalar()
    };
    let h = 1e-6;
    for i in 0..14 {
        let (mut p, mut m) = (sdf0.clone(), sdf0.clone());
        p[i] += h;
        m[i] -= h;
        let fd = (eval(&p, v0) - eval(&m, v0)) / (2.0 * h);
        assert!((fd - g_sdf[i]).abs() < 1e-6 * (1.0 + fd.abs()), "sdf {i}: fd {fd} vs {}", g_sdf[i]);
    }
    let fd = (eval(&sdf0, v0 + h) - eval(&sdf0, v0 - h)) / (2.0 * h);
    assert!((fd - g_v).abs() < 1e-6 * (1.0 + fd.abs()), "v: fd {fd} vs {g_v}");
}
