//! The renderer's backend extension: operations a backend may run as fused kernels.
//!
//! [`RenderOps`] is a burn backend extension trait (the pattern of the burn book's "backend
//! extension" chapter). Its default methods are the tensor-level reference code, so every burn
//! backend can implement it with an empty `impl`; a backend with a faster kernel overrides the
//! method. Code that renders is generic over `B: RenderOps` (and, for training,
//! [`RenderAutodiff`]) instead of `B: Backend`.
//!
//! What runs where:
//!
//! | backend | [`RenderOps::trilinear_lookup`] |
//! | --- | --- |
//! | burn-ndarray (f32), burn-flex | the fused CPU kernel of `sslcounter-kernels`, forward and backward |
//! | `Autodiff<B>` | B's fused kernel as one autodiff node with a hand-written backward, if B has one; else the reference under burn's autodiff |
//! | burn-ndarray (f64), burn-wgpu | the reference ([`crate::trilinear::trilinear_gather`]) |
//!
//! The implementations for the concrete backends are behind this crate's features `ndarray`,
//! `flex` and `wgpu` (a binary that names a backend turns on the matching feature); they are the
//! only places where the crate names a backend.
//!
//! **How the CPU kernels are reached.** On the CPU backends a tensor's data is in host memory, so
//! the fused path reads its inputs with `into_data` (one copy of the volume, permuted to
//! channels last, and of the points), runs the kernel over the slices and uploads the result with
//! `from_data`. The copies are linear in the inputs' size and cost a fraction of a millisecond at
//! the decoder's shape, against the reference's eight row selects with their autodiff nodes. The
//! autodiff node keeps these host copies as its state, so the backward needs no second read.
//!
//! **Numerics.** The kernels compute in f32 with the reference's operation order; the forward
//! agrees with the reference to rounding (the kernel's sums run in a different order), and the
//! kernel is deterministic: two runs, or runs under any number of threads, give the same bits
//! (see `sslcounter-kernels`). The f64 ndarray backend keeps the reference, so the f64
//! finite-difference tests still check the reference itself.

use std::sync::Arc;

use burn::backend::autodiff::{
    checkpoint::{base::Checkpointer, strategy::CheckpointStrategy},
    grads::Gradients,
    ops::{Backward, Ops, OpsKind},
    Autodiff,
};
use burn::tensor::{
    backend::{AutodiffBackend, Backend},
    Tensor, TensorData, TensorPrimitive,
};
use sslcounter_kernels::{trilinear_backward, trilinear_forward, VolumeShape};

use crate::error::{RenderError, Result};
use crate::trilinear::{check_lookup_shapes, trilinear_gather};

/// A burn backend with the renderer's operations; every method has the reference as its default.
pub trait RenderOps: Backend {
    /// Whether [`RenderOps::trilinear_lookup`] runs the fused kernel (for an `Autodiff<B>`: whether
    /// B does).
    const FUSED_TRILINEAR: bool = false;

    /// Trilinear lookup (semantics of [`crate::trilinear::trilinear_gather`]: border-clamped,
    /// `align_corners = false`, differentiable in the volume and the points).
    ///
    /// - `volume`: `[B, C, Z, Y, X]`.
    /// - `points`: `[B, N, 3]`, normalised `(x, y, z)`.
    /// - returns `[B, N, C]`.
    fn trilinear_lookup(volume: Tensor<Self, 5>, points: Tensor<Self, 3>) -> Result<Tensor<Self, 3>> {
        if Self::FUSED_TRILINEAR {
            Ok(HostLookup::read(volume, points)?.forward())
        } else {
            trilinear_gather(volume, points)
        }
    }
}

/// What training code bounds on: an autodiff backend whose inner backend (evaluation, the
/// optimiser's views) has the renderer's operations too.
pub trait RenderAutodiff: RenderOps + AutodiffBackend<InnerBackend: RenderOps> {}

impl<B: RenderOps + AutodiffBackend<InnerBackend: RenderOps>> RenderAutodiff for B {}

/// A trilinear lookup's inputs copied to the host: the volume channels last, the points.
#[derive(Debug)]
struct HostLookup<B: Backend> {
    /// `[B, Z, Y, X, C]`, row-major.
    volume: Vec<f32>,
    /// `[B, N, 3]`, row-major.
    points: Vec<f32>,
    /// `B`.
    batch: usize,
    /// `N`.
    n: usize,
    /// One batch entry's volume shape.
    shape: VolumeShape,
    device: B::Device,
}

impl<B: Backend> HostLookup<B> {
    /// Checks the shapes and copies the inputs (the volume permuted to channels last).
    fn read(volume: Tensor<B, 5>, points: Tensor<B, 3>) -> Result<Self> {
        check_lookup_shapes(&volume, &points)?;
        let [batch, c, z, y, x] = volume.dims();
        let n = points.dims()[1];
        let device = points.device();
        let volume = host_f32("volume", volume.permute([0, 2, 3, 4, 1]).into_data())?;
        let points = host_f32("points", points.into_data())?;
        Ok(Self { volume, points, batch, n, shape: VolumeShape::new(z, y, x, c), device })
    }

    /// Values of one batch entry's volume, `Z Y X C`.
    fn volume_len(&self) -> usize {
        self.shape.z * self.shape.y * self.shape.x * self.shape.channels
    }

    /// `(volume [Z, Y, X, C], points [N, 3])` of batch entry `e`.
    fn entry(&self, e: usize) -> (&[f32], &[f32]) {
        let (v, p) = (self.volume_len(), self.n * 3);
        (&self.volume[e * v..(e + 1) * v], &self.points[e * p..(e + 1) * p])
    }

    /// The lookup `[B, N, C]`.
    fn forward(&self) -> Tensor<B, 3> {
        let c = self.shape.channels;
        let mut out = Vec::with_capacity(self.batch * self.n * c);
        for e in 0..self.batch {
            let (volume, points) = self.entry(e);
            out.extend(kernel_result(trilinear_forward(volume, self.shape, points)));
        }
        Tensor::from_data(TensorData::new(out, [self.batch, self.n, c]), &self.device)
    }

    /// `d volume` `[B, C, Z, Y, X]` and, with `want_points`, `d points` `[B, N, 3]`, from
    /// `grad_out` `[B, N, C]` (host, row-major).
    fn backward(&self, grad_out: &[f32], want_points: bool) -> (Tensor<B, 5>, Option<Tensor<B, 3>>) {
        let VolumeShape { z, y, x, channels: c } = self.shape;
        let mut d_volume = Vec::with_capacity(self.batch * self.volume_len());
        let mut d_points = want_points.then(|| Vec::with_capacity(self.batch * self.n * 3));
        let per_entry = self.n * c;
        for e in 0..self.batch {
            let (volume, points) = self.entry(e);
            let g = &grad_out[e * per_entry..(e + 1) * per_entry];
            let grads = kernel_result(trilinear_backward(volume, self.shape, points, g, want_points));
            d_volume.extend(grads.volume);
            if let (Some(all), Some(p)) = (d_points.as_mut(), grads.points) {
                all.extend(p);
            }
        }
        let d_volume =
            Tensor::<B, 5>::from_data(TensorData::new(d_volume, [self.batch, z, y, x, c]), &self.device)
                .permute([0, 4, 1, 2, 3]);
        let d_points =
            d_points.map(|p| Tensor::from_data(TensorData::new(p, [self.batch, self.n, 3]), &self.device));
        (d_volume, d_points)
    }
}

/// A tensor's values as f32 on the host.
fn host_f32(what: &'static str, data: TensorData) -> Result<Vec<f32>> {
    data.convert::<f32>().into_vec::<f32>().map_err(|e| RenderError::Invalid {
        name: what,
        detail: format!("cannot read the values as f32: {e:?}"),
    })
}

/// A kernel's result on inputs this module has checked: the shapes were validated by
/// [`check_lookup_shapes`] and the buffers built from them, so an error is a defect here.
#[allow(clippy::expect_used)]
fn kernel_result<T>(result: sslcounter_kernels::Result<T>) -> T {
    result.expect("sslcounter-render: the fused trilinear kernel rejected inputs whose shapes were checked")
}

/// The upstream gradient on the host: burn hands the node a float tensor of its output's shape.
#[allow(clippy::expect_used)]
fn host_gradient(data: TensorData) -> Vec<f32> {
    host_f32("grad", data)
        .expect("sslcounter-render: the fused trilinear lookup's gradient is a float tensor")
}

/// The autodiff node of the fused lookup: parents `[volume, points]`, state the host inputs.
#[derive(Debug)]
struct TrilinearBackward;

impl<B: Backend> Backward<B, 2> for TrilinearBackward {
    type State = Arc<HostLookup<B>>;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [volume_node, points_node] = ops.parents;
        let grad = Tensor::<B, 3>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let host = ops.state;
        let grad = host_gradient(grad.into_data());
        let (d_volume, d_points) = host.backward(&grad, points_node.is_some());
        if let Some(node) = volume_node {
            grads.register::<B>(node.id, d_volume.into_primitive().tensor());
        }
        if let (Some(node), Some(d_points)) = (points_node, d_points) {
            grads.register::<B>(node.id, d_points.into_primitive().tensor());
        }
    }
}

impl<B: RenderOps, C: CheckpointStrategy> RenderOps for Autodiff<B, C> {
    const FUSED_TRILINEAR: bool = B::FUSED_TRILINEAR;

    fn trilinear_lookup(volume: Tensor<Self, 5>, points: Tensor<Self, 3>) -> Result<Tensor<Self, 3>> {
        if !B::FUSED_TRILINEAR {
            return trilinear_gather(volume, points);
        }
        // `HostLookup::read` checks the shapes before anything is copied.
        let volume = volume.into_primitive().tensor();
        let points = points.into_primitive().tensor();
        let host = HostLookup::<B>::read(
            Tensor::from_primitive(TensorPrimitive::Float(volume.primitive.clone())),
            Tensor::from_primitive(TensorPrimitive::Float(points.primitive.clone())),
        )?;
        let out = host.forward().into_primitive().tensor();
        let out = match TrilinearBackward
            .prepare::<C>([volume.node.clone(), points.node.clone()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(host), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        Ok(Tensor::from_primitive(TensorPrimitive::Float(out)))
    }
}

#[cfg(any(feature = "ndarray", test))]
impl RenderOps for burn::backend::NdArray<f32> {
    const FUSED_TRILINEAR: bool = true;
}

/// The reference: the f64 finite-difference tests check it, and the kernels are f32.
#[cfg(any(feature = "ndarray", test))]
impl RenderOps for burn::backend::NdArray<f64> {}

#[cfg(feature = "flex")]
impl RenderOps for burn::backend::Flex {
    const FUSED_TRILINEAR: bool = true;
}

/// The reference (no GPU kernel yet).
#[cfg(feature = "wgpu")]
impl RenderOps for burn::backend::Wgpu {}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    type Cpu = burn::backend::NdArray<f32>;
    type Ad = Autodiff<Cpu>;

    /// Max absolute difference over max absolute value (floored at 1).
    fn rel_diff<const D: usize>(a: Tensor<Cpu, D>, b: Tensor<Cpu, D>) -> f32 {
        let a: Vec<f32> = a.into_data().to_vec().unwrap();
        let b: Vec<f32> = b.into_data().to_vec().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = a.iter().chain(&b).fold(1.0f32, |m, v| m.max(v.abs()));
        a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// Random volume `[B, C, Z, Y, X]` and points `[B, N, 3]` (some outside the box).
    fn inputs(shape: [usize; 5], n: usize, seed: u64) -> (Tensor<Cpu, 5>, Tensor<Cpu, 3>) {
        let device = Default::default();
        Cpu::seed(&device, seed);
        let volume = Tensor::random(shape, Distribution::Normal(0.0, 1.0), &device);
        let points = Tensor::random([shape[0], n, 3], Distribution::Uniform(-1.2, 1.2), &device);
        (volume, points)
    }

    #[test]
    fn fused_forward_and_backward_equal_the_reference() {
        // A volume, and a feature map viewed as a one-cell-high volume (the lifting's case).
        for (shape, n) in [([1, 5, 3, 4, 6], 200), ([3, 4, 1, 7, 9], 150)] {
            let (volume, points) = inputs(shape, n, 7);
            let fused = Cpu::trilinear_lookup(volume.clone(), points.clone()).unwrap();
            let reference = trilinear_gather(volume.clone(), points.clone()).unwrap();
            assert!(rel_diff(fused, reference) < 1e-5);

            // Gradients through a non-uniform upstream gradient.
            let weights = Tensor::<Ad, 3>::from_inner(Tensor::random(
                [shape[0], n, shape[1]],
                Distribution::Normal(0.0, 1.0),
                &Default::default(),
            ));
            let grads = |fused: bool| {
                let v = Tensor::<Ad, 5>::from_inner(volume.clone()).require_grad();
                let p = Tensor::<Ad, 3>::from_inner(points.clone()).require_grad();
                let out = if fused {
                    Ad::trilinear_lookup(v.clone(), p.clone()).unwrap()
                } else {
                    trilinear_gather(v.clone(), p.clone()).unwrap()
                };
                let g = (out * weights.clone()).sum().backward();
                (v.grad(&g).unwrap(), p.grad(&g).unwrap())
            };
            let (fv, fp) = grads(true);
            let (rv, rp) = grads(false);
            assert!(rel_diff(fv, rv) < 1e-5, "volume gradient");
            assert!(rel_diff(fp, rp) < 1e-5, "point gradient");
        }
    }

    #[test]
    fn fused_lookup_tracks_only_what_requires_grad() {
        let (volume, points) = inputs([1, 3, 2, 3, 4], 50, 3);
        // Volume tracked, points not: the volume gets its gradient and the points none.
        let v = Tensor::<Ad, 5>::from_inner(volume.clone()).require_grad();
        let p = Tensor::<Ad, 3>::from_inner(points.clone());
        let g = Ad::trilinear_lookup(v.clone(), p.clone()).unwrap().sum().backward();
        assert!(v.grad(&g).is_some() && p.grad(&g).is_none());
        // Nothing tracked: a plain forward.
        let out =
            Ad::trilinear_lookup(Tensor::from_inner(volume.clone()), Tensor::from_inner(points.clone()));
        assert!(rel_diff(out.unwrap().inner(), Cpu::trilinear_lookup(volume, points).unwrap()) == 0.0);
    }

    #[test]
    fn fused_lookup_is_deterministic_and_rejects_bad_shapes() {
        let (volume, points) = inputs([2, 4, 3, 5, 5], 300, 11);
        let a: Vec<f32> =
            Cpu::trilinear_lookup(volume.clone(), points.clone()).unwrap().into_data().to_vec().unwrap();
        let b: Vec<f32> =
            Cpu::trilinear_lookup(volume.clone(), points).unwrap().into_data().to_vec().unwrap();
        assert_eq!(a, b);
        let wrong = Tensor::<Cpu, 3>::zeros([1, 4, 3], &Default::default()); // batch 1 against 2
        assert!(matches!(
            Cpu::trilinear_lookup(volume, wrong),
            Err(RenderError::Shape { what: "points", .. })
        ));
    }
}
