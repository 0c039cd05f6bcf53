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
//! | backend | [`RenderOps::trilinear_lookup`] | [`RenderOps::neus_composite`] | [`RenderOps::field_network`] | [`RenderOps::lift_views`], [`RenderOps::lift_pyramid`] | [`RenderOps::conv_columns`] |
//! | --- | --- | --- | --- | --- | --- |
//! | burn-ndarray (f32), burn-flex | the fused CPU kernel of `sslcounter-kernels`, forward and backward | the same | the same | the same | the same |
//! | `Autodiff<B>` | B's fused kernel as one autodiff node with a hand-written backward, if B has one; else the reference under burn's autodiff | the same | the same | the same | the same |
//! | burn-wgpu | GPU kernels (`crate::cube`: cubecl, atomic-add backward), one autodiff node with their backward under `Autodiff` ([`RenderOps::DEVICE_TRILINEAR`]) | a GPU kernel, one unit per ray, the same under `Autodiff` ([`RenderOps::DEVICE_COMPOSITE`]) | the reference ([`crate::fields::field_network_reference`]) | the GPU lookup on each map, then [`crate::lifting::view_statistics`] (per level) | the reference ([`crate::columns::conv_columns_reference`]) |
//! | burn-ndarray (f64) | the reference ([`crate::trilinear::trilinear_gather`]) | the reference | the reference | the reference ([`crate::lifting::lift_views_reference`], [`crate::lifting::lift_pyramid_reference`]) | the reference |
//!
//! burn's autodiff nodes have one output each, so the compositing node's output packs every
//! per-ray result into `[K, 6 + M]` (depth, colour, density, opacity, then the weights); the
//! [`Composited`] it returns holds views (`narrow`) of that tensor, whose backward burn
//! assembles into the packed gradient the node's backward unpacks.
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
    Autodiff, NodeId,
};
use burn::tensor::{
    backend::{AutodiffBackend, Backend},
    Tensor, TensorData, TensorPrimitive,
};
use sslcounter_kernels::{
    columns_backward, columns_forward, composite_backward, composite_forward, fields_backward,
    fields_backward_saved, fields_forward, fields_forward_saved, lift_backward, lift_forward,
    lift_pyramid_backward, lift_pyramid_forward, trilinear_backward, trilinear_forward, ColumnsShape,
    CompositeInputs, CompositeOutputGrads, FieldActivations, FieldInputs, FieldNetShape, LiftInputs,
    LiftLevel, LiftShape, VolumeShape,
};

use crate::columns::{conv_columns_reference, ColumnSpec};
use crate::composite::{check_composite_shapes, composite_reference, Composited};
use crate::error::{RenderError, Result};
use crate::fields::{check_field_shapes, field_network_reference};
use crate::lifting::{
    check_lift_shapes, check_pyramid_shapes, lift_pyramid_with, lift_views_reference, lift_views_with,
    LiftLevelInputs,
};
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

    /// Whether [`RenderOps::trilinear_lookup`] is a device kernel of the backend itself (the GPU
    /// kernels of `crate::cube` on burn-wgpu) whose backward is
    /// [`RenderOps::trilinear_lookup_backward`]: an `Autodiff<B>` then makes one node of B's
    /// lookup, and the lifting samples its maps with it.
    const DEVICE_TRILINEAR: bool = false;

    /// The backward of [`RenderOps::trilinear_lookup`]: `d volume` `[B, C, Z, Y, X]` and, with
    /// `want_points`, `d points` `[B, N, 3]`, from the lookup's inputs and `grad` `[B, N, C]`.
    /// The default runs the CPU kernel on host copies; a backend with
    /// [`RenderOps::DEVICE_TRILINEAR`] overrides it with its device kernel.
    fn trilinear_lookup_backward(
        volume: Tensor<Self, 5>,
        points: Tensor<Self, 3>,
        grad: Tensor<Self, 3>,
        want_points: bool,
    ) -> Result<(Tensor<Self, 5>, Option<Tensor<Self, 3>>)> {
        let grad = host_f32("grad", grad.into_data())?;
        Ok(HostLookup::read(volume, points)?.backward(&grad, want_points))
    }

    /// Whether [`RenderOps::neus_composite`] runs the fused kernel (for an `Autodiff<B>`: whether
    /// B does).
    const FUSED_COMPOSITE: bool = false;

    /// NeuS compositing (semantics of [`crate::composite::composite_reference`]), differentiable in
    /// every input.
    ///
    /// - `t`: `[K, M]` sample distances along the rays.
    /// - `sdf`: `[K, M]`; `colours`: `[K, M, 3]`; `densities`: `[K, M]`.
    /// - `beta`: `[1]` sharpness.
    fn neus_composite(
        t: Tensor<Self, 2>,
        sdf: Tensor<Self, 2>,
        colours: Tensor<Self, 3>,
        densities: Tensor<Self, 2>,
        beta: Tensor<Self, 1>,
    ) -> Result<Composited<Self>> {
        if Self::FUSED_COMPOSITE {
            let host = HostComposite::read(t, sdf, colours, densities, beta)?;
            Ok(unpack(host.forward(), host.m))
        } else if Self::DEVICE_COMPOSITE {
            let m = t.dims()[1];
            Ok(unpack(Self::neus_composite_packed(t, sdf, colours, densities, beta)?, m))
        } else {
            composite_reference(t, sdf, colours, densities, beta)
        }
    }

    /// Whether [`RenderOps::neus_composite_packed`] is a device kernel of the backend itself
    /// (the GPU kernel of `crate::cube` on burn-wgpu) with the backward
    /// [`RenderOps::neus_composite_packed_backward`]: [`RenderOps::neus_composite`] then runs it,
    /// and an `Autodiff<B>` makes one node of it.
    const DEVICE_COMPOSITE: bool = false;

    /// NeuS compositing (inputs as [`RenderOps::neus_composite`]) packed into one tensor
    /// `[K, 6 + M]`: depth, colour (3), density, opacity, then the `M` weights. The default runs
    /// the CPU kernel on host copies.
    fn neus_composite_packed(
        t: Tensor<Self, 2>,
        sdf: Tensor<Self, 2>,
        colours: Tensor<Self, 3>,
        densities: Tensor<Self, 2>,
        beta: Tensor<Self, 1>,
    ) -> Result<Tensor<Self, 2>> {
        Ok(HostComposite::read(t, sdf, colours, densities, beta)?.forward())
    }

    /// The backward of [`RenderOps::neus_composite_packed`] from the packed output's gradient
    /// `grad` `[K, 6 + M]`: `(d t, d sdf, d colours, d densities, d beta)`. The default runs
    /// the CPU kernel on host copies.
    fn neus_composite_packed_backward(
        t: Tensor<Self, 2>,
        sdf: Tensor<Self, 2>,
        colours: Tensor<Self, 3>,
        densities: Tensor<Self, 2>,
        beta: Tensor<Self, 1>,
        grad: Tensor<Self, 2>,
    ) -> Result<CompositeInputGrads<Self>> {
        let grad = host_f32("grad", grad.into_data())?;
        Ok(HostComposite::read(t, sdf, colours, densities, beta)?.backward(&grad))
    }

    /// Whether [`RenderOps::field_network`] runs the fused kernel (for an `Autodiff<B>`: whether
    /// B does).
    const FUSED_FIELDS: bool = false;

    /// The field network (semantics of [`crate::fields::field_network_reference`]),
    /// differentiable in every input.
    ///
    /// - `params`: `[P]`, the layers' weights and biases in the flat layout of `shape`.
    /// - `points`: `[N, 3]`; `features`: `[N, C]`; `directions`: `[N, 3]` (heads that read it).
    /// - returns the heads' raw outputs `[N, shape.outputs()]`.
    fn field_network(
        shape: &FieldNetShape,
        params: Tensor<Self, 1>,
        points: Tensor<Self, 2>,
        features: Tensor<Self, 2>,
        directions: Option<Tensor<Self, 2>>,
    ) -> Result<Tensor<Self, 2>> {
        if Self::FUSED_FIELDS {
            Ok(HostFields::read(shape, params, points, features, directions)?.forward())
        } else {
            field_network_reference(shape, params, points, features, directions)
        }
    }

    /// Whether [`RenderOps::lift_views`] runs the fused kernel (for an `Autodiff<B>`: whether B
    /// does).
    const FUSED_LIFT: bool = false;

    /// One pyramid level of the lifting (semantics of
    /// [`crate::lifting::lift_views_reference`]), differentiable in `features` and `empty`. The
    /// points and the mask are the lifting plan's constant data: the fused path gives them no
    /// gradient.
    ///
    /// - `features`: `[V, F, H, W]`; `points`: `[V, N, 3]`; `mask`: `[V, N, 1]`; `empty`: `[2 F]`.
    /// - returns `[N, 2 F]`.
    fn lift_views(
        features: Tensor<Self, 4>,
        points: Tensor<Self, 3>,
        mask: Tensor<Self, 3>,
        empty: Tensor<Self, 1>,
    ) -> Result<Tensor<Self, 2>> {
        if Self::FUSED_LIFT {
            Ok(HostLift::read(features, points, mask, empty)?.forward())
        } else if Self::DEVICE_TRILINEAR {
            lift_views_with(Self::trilinear_lookup, features, points, mask, empty)
        } else {
            lift_views_reference(features, points, mask, empty)
        }
    }

    /// Every pyramid level of the lifting at once, channels first (semantics of
    /// [`crate::lifting::lift_pyramid_reference`]: [`RenderOps::lift_views`] per level, the
    /// results side by side and transposed), differentiable in every level's `features` and in
    /// `empty`. The fused path ([`RenderOps::FUSED_LIFT`]) writes the channels-first output
    /// directly, with no per-level intermediate, concatenation or transposition.
    ///
    /// - `levels`: `L >= 1` levels over the same `N` voxels with the same `F` channels.
    /// - `empty`: `[L, 2 F]`.
    /// - returns `[2 F L, N]`.
    fn lift_pyramid(levels: Vec<LiftLevelInputs<Self>>, empty: Tensor<Self, 2>) -> Result<Tensor<Self, 2>> {
        if Self::FUSED_LIFT {
            check_pyramid_shapes(&levels, &empty)?;
            Ok(HostPyramid::read(channels_last_maps(&levels), &levels, empty)?.forward())
        } else {
            lift_pyramid_with(Self::lift_views, levels, empty)
        }
    }

    /// Whether [`RenderOps::conv_columns`] runs the fused kernel (for an `Autodiff<B>`: whether B
    /// does).
    const FUSED_COLUMNS: bool = false;

    /// The column matrix of a 2D convolution (semantics of
    /// [`crate::columns::conv_columns_reference`]), differentiable in `x`.
    ///
    /// - `x`: `[B, C, H, W]`.
    /// - returns `[B, C k k, H_out W_out]` (`H_out = spec.out_len(H)`).
    ///
    /// # Panics
    /// If the dilated kernel does not fit the padded input (as burn's `conv2d` does).
    fn conv_columns(x: Tensor<Self, 4>, spec: ColumnSpec) -> Tensor<Self, 3> {
        if Self::FUSED_COLUMNS {
            HostColumns::new(x.dims(), spec, x.device()).forward(x)
        } else {
            conv_columns_reference(x, spec)
        }
    }
}

/// The gradients of a compositing call's inputs: `(d t [K, M], d sdf [K, M], d colours
/// [K, M, 3], d densities [K, M], d beta [1])`.
pub type CompositeInputGrads<B> = (Tensor<B, 2>, Tensor<B, 2>, Tensor<B, 3>, Tensor<B, 2>, Tensor<B, 1>);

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
            out.extend(kernel_result("trilinear", trilinear_forward(volume, self.shape, points)));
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
            let grads =
                kernel_result("trilinear", trilinear_backward(volume, self.shape, points, g, want_points));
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

/// A kernel's result on inputs this module has checked: the shapes were validated (by
/// [`check_lookup_shapes`], [`check_composite_shapes`], [`check_field_shapes`]) and the buffers
/// built from them, so an error is a defect here. `kernel` names it in the panic message.
fn kernel_result<T, E: std::fmt::Display>(kernel: &str, result: std::result::Result<T, E>) -> T {
    result.unwrap_or_else(|e| {
        panic!("sslcounter-render: the fused {kernel} kernel rejected inputs whose shapes were checked: {e}")
    })
}

/// The upstream gradient on the host: burn hands the node a float tensor of its output's shape.
#[allow(clippy::expect_used)]
fn host_gradient(data: TensorData) -> Vec<f32> {
    host_f32("grad", data).expect("sslcounter-render: a fused operation's gradient is a float tensor")
}

/// A float tensor's values on the host (`what` names it in the panic message, which a float
/// tensor never reaches: its values always convert to f32).
#[allow(clippy::expect_used)]
fn host_values(what: &'static str, data: TensorData) -> Vec<f32> {
    host_f32(what, data).expect("sslcounter-render: a float tensor's values convert to f32")
}

/// The autodiff node of the fused lookup: parents `[volume, points]`, state the host inputs.
#[derive(Debug)]
struct TrilinearBackward;

impl<B: Backend> Backward<B, 2> for TrilinearBackward {
    type State = Arc<HostLookup<B>>;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [volume_node, points_node] = ops.parents.map(|n| n.map(|n| n.id));
        let grad = Tensor::<B, 3>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let host = ops.state;
        let grad = host_gradient(grad.into_data());
        let (d_volume, d_points) = host.backward(&grad, points_node.is_some());
        register_lookup_grads::<B>(grads, [volume_node, points_node], d_volume, d_points);
    }
}

/// Registers a lookup's gradients with the parents `[volume, points]` that are tracked.
fn register_lookup_grads<B: Backend>(
    grads: &mut Gradients,
    [volume_node, points_node]: [Option<NodeId>; 2],
    d_volume: Tensor<B, 5>,
    d_points: Option<Tensor<B, 3>>,
) {
    if let Some(id) = volume_node {
        grads.register::<B>(id, d_volume.into_primitive().tensor());
    }
    if let (Some(id), Some(d_points)) = (points_node, d_points) {
        grads.register::<B>(id, d_points.into_primitive().tensor());
    }
}

/// Registers a compositing's input gradients with the parents `[t, sdf, colours, densities,
/// beta]` that are tracked.
fn register_composite_grads<B: Backend>(
    grads: &mut Gradients,
    parents: [Option<NodeId>; 5],
    (dt, dsdf, dcolour, ddensity, dbeta): CompositeInputGrads<B>,
) {
    let [t, sdf, colour, density, beta] = parents;
    for (node, g) in [(t, dt.into_primitive().tensor()), (sdf, dsdf.into_primitive().tensor())]
        .into_iter()
        .chain([(colour, dcolour.into_primitive().tensor())])
        .chain([(density, ddensity.into_primitive().tensor()), (beta, dbeta.into_primitive().tensor())])
    {
        if let Some(id) = node {
            grads.register::<B>(id, g);
        }
    }
}

/// The autodiff node of a device lookup ([`RenderOps::DEVICE_TRILINEAR`]): it keeps the inputs
/// (device tensors) and runs B's backward kernel.
#[derive(Debug)]
struct DeviceTrilinearBackward;

impl<B: RenderOps> Backward<B, 2> for DeviceTrilinearBackward {
    /// The volume `[B, C, Z, Y, X]` and the points `[B, N, 3]`.
    type State = (B::FloatTensorPrimitive, B::FloatTensorPrimitive);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [volume_node, points_node] = ops.parents.map(|n| n.map(|n| n.id));
        let grad = Tensor::<B, 3>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let (volume, points) = ops.state;
        let (d_volume, d_points) = kernel_result(
            "trilinear",
            B::trilinear_lookup_backward(
                Tensor::from_primitive(TensorPrimitive::Float(volume)),
                Tensor::from_primitive(TensorPrimitive::Float(points)),
                grad,
                points_node.is_some(),
            ),
        );
        register_lookup_grads::<B>(grads, [volume_node, points_node], d_volume, d_points);
    }
}

/// B's device lookup as one autodiff node ([`DeviceTrilinearBackward`]).
fn device_lookup<B: RenderOps, C: CheckpointStrategy>(
    volume: Tensor<Autodiff<B, C>, 5>,
    points: Tensor<Autodiff<B, C>, 3>,
) -> Result<Tensor<Autodiff<B, C>, 3>> {
    // B's lookup checks the shapes before anything runs or any node is made.
    let volume = volume.into_primitive().tensor();
    let points = points.into_primitive().tensor();
    let out = B::trilinear_lookup(
        Tensor::from_primitive(TensorPrimitive::Float(volume.primitive.clone())),
        Tensor::from_primitive(TensorPrimitive::Float(points.primitive.clone())),
    )?
    .into_primitive()
    .tensor();
    let out = match DeviceTrilinearBackward
        .prepare::<C>([volume.node.clone(), points.node.clone()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish((volume.primitive, points.primitive), out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Ok(Tensor::from_primitive(TensorPrimitive::Float(out)))
}

/// Values per ray of the fused compositing's packed output: depth, colour (3), density, opacity,
/// then the `M` weights.
const PACKED_HEAD: usize = 6;

/// A compositing call's inputs copied to the host (row-major, the reference's layouts).
#[derive(Debug)]
struct HostComposite<B: Backend> {
    /// `[K, M]`.
    t: Vec<f32>,
    /// `[K, M]`.
    sdf: Vec<f32>,
    /// `[K, M, 3]`.
    colour: Vec<f32>,
    /// `[K, M]`.
    density: Vec<f32>,
    beta: f32,
    /// `K`.
    k: usize,
    /// `M`.
    m: usize,
    device: B::Device,
}

impl<B: Backend> HostComposite<B> {
    /// Checks the shapes and copies the inputs.
    fn read(
        t: Tensor<B, 2>,
        sdf: Tensor<B, 2>,
        colours: Tensor<B, 3>,
        densities: Tensor<B, 2>,
        beta: Tensor<B, 1>,
    ) -> Result<Self> {
        check_composite_shapes(&t, &sdf, &colours, &densities, &beta)?;
        let [k, m] = t.dims();
        let device = t.device();
        let beta = host_f32("beta", beta.into_data())?[0];
        Ok(Self {
            t: host_f32("t", t.into_data())?,
            sdf: host_f32("sdf", sdf.into_data())?,
            colour: host_f32("colours", colours.into_data())?,
            density: host_f32("densities", densities.into_data())?,
            beta,
            k,
            m,
            device,
        })
    }

    fn inputs(&self) -> CompositeInputs<'_> {
        CompositeInputs {
            rays: self.k,
            samples: self.m,
            sdf: &self.sdf,
            t: &self.t,
            colour: &self.colour,
            density: &self.density,
            beta: self.beta,
        }
    }

    /// The packed outputs `[K, 6 + M]` (see [`PACKED_HEAD`]).
    fn forward(&self) -> Tensor<B, 2> {
        let out = kernel_result("compositing", composite_forward(&self.inputs()));
        let (k, m) = (self.k, self.m);
        let width = PACKED_HEAD + m;
        let mut packed = vec![0.0f32; k * width];
        for (r, row) in packed.chunks_exact_mut(width).enumerate() {
            row[0] = out.depth[r];
            row[1..4].copy_from_slice(&out.colour[3 * r..3 * r + 3]);
            row[4] = out.density[r];
            row[5] = out.opacity[r];
            row[PACKED_HEAD..].copy_from_slice(&out.weights[m * r..m * (r + 1)]);
        }
        Tensor::from_data(TensorData::new(packed, [k, width]), &self.device)
    }

    /// The input gradients from the packed output's gradient `[K, 6 + M]` (host, row-major):
    /// `(d t, d sdf, d colours, d densities, d beta)`.
    fn backward(&self, grad: &[f32]) -> CompositeInputGrads<B> {
        let (k, m) = (self.k, self.m);
        let width = PACKED_HEAD + m;
        let (mut depth, mut colour, mut density, mut opacity) =
            (vec![0.0; k], vec![0.0; 3 * k], vec![0.0; k], vec![0.0; k]);
        let mut weights = vec![0.0; k * m];
        for (r, row) in grad.chunks_exact(width).enumerate() {
            depth[r] = row[0];
            colour[3 * r..3 * r + 3].copy_from_slice(&row[1..4]);
            density[r] = row[4];
            opacity[r] = row[5];
            weights[m * r..m * (r + 1)].copy_from_slice(&row[PACKED_HEAD..]);
        }
        let upstream = CompositeOutputGrads {
            depth: Some(&depth),
            colour: Some(&colour),
            density: Some(&density),
            opacity: Some(&opacity),
            weights: Some(&weights),
        };
        let g = kernel_result("compositing", composite_backward(&self.inputs(), &upstream));
        let d = &self.device;
        (
            Tensor::from_data(TensorData::new(g.t, [k, m]), d),
            Tensor::from_data(TensorData::new(g.sdf, [k, m]), d),
            Tensor::from_data(TensorData::new(g.colour, [k, m, 3]), d),
            Tensor::from_data(TensorData::new(g.density, [k, m]), d),
            Tensor::from_data(TensorData::new(vec![g.beta], [1]), d),
        )
    }
}

/// The [`Composited`] views of a packed output `[K, 6 + M]`.
fn unpack<B: Backend>(packed: Tensor<B, 2>, m: usize) -> Composited<B> {
    let column = |i: usize| packed.clone().narrow(1, i, 1).squeeze_dim::<1>(1);
    Composited {
        depth: column(0),
        colour: packed.clone().narrow(1, 1, 3),
        density: column(4),
        opacity: column(5),
        weights: packed.clone().narrow(1, PACKED_HEAD, m),
    }
}

/// The autodiff node of the fused compositing: parents `[t, sdf, colours, densities, beta]`, one
/// packed output (burn's nodes have one output each), state the host inputs.
#[derive(Debug)]
struct CompositeBackward;

impl<B: Backend> Backward<B, 5> for CompositeBackward {
    type State = Arc<HostComposite<B>>;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<B, 2>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let grad = host_gradient(grad.into_data());
        register_composite_grads::<B>(grads, ops.parents.map(|n| n.map(|n| n.id)), ops.state.backward(&grad));
    }
}

/// The autodiff node of a device compositing ([`RenderOps::DEVICE_COMPOSITE`]): parents and
/// packed output as [`CompositeBackward`], state the input device tensors.
#[derive(Debug)]
struct DeviceCompositeBackward;

impl<B: RenderOps> Backward<B, 5> for DeviceCompositeBackward {
    /// `t`, `sdf`, `colours`, `densities`, `beta`.
    type State = [B::FloatTensorPrimitive; 5];

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<B, 2>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let [t, sdf, colours, densities, beta] = ops.state;
        let input_grads = kernel_result(
            "compositing",
            B::neus_composite_packed_backward(
                Tensor::from_primitive(TensorPrimitive::Float(t)),
                Tensor::from_primitive(TensorPrimitive::Float(sdf)),
                Tensor::from_primitive(TensorPrimitive::Float(colours)),
                Tensor::from_primitive(TensorPrimitive::Float(densities)),
                Tensor::from_primitive(TensorPrimitive::Float(beta)),
                grad,
            ),
        );
        register_composite_grads::<B>(grads, ops.parents.map(|n| n.map(|n| n.id)), input_grads);
    }
}

/// B's device compositing as one autodiff node ([`DeviceCompositeBackward`]).
fn device_composite<B: RenderOps, C: CheckpointStrategy>(
    t: Tensor<Autodiff<B, C>, 2>,
    sdf: Tensor<Autodiff<B, C>, 2>,
    colours: Tensor<Autodiff<B, C>, 3>,
    densities: Tensor<Autodiff<B, C>, 2>,
    beta: Tensor<Autodiff<B, C>, 1>,
) -> Result<Composited<Autodiff<B, C>>> {
    // B's compositing checks the shapes before anything runs or any node is made.
    let m = t.dims()[1];
    let [t, sdf, colours, densities, beta] = [
        t.into_primitive().tensor(),
        sdf.into_primitive().tensor(),
        colours.into_primitive().tensor(),
        densities.into_primitive().tensor(),
        beta.into_primitive().tensor(),
    ];
    let out = B::neus_composite_packed(
        Tensor::from_primitive(TensorPrimitive::Float(t.primitive.clone())),
        Tensor::from_primitive(TensorPrimitive::Float(sdf.primitive.clone())),
        Tensor::from_primitive(TensorPrimitive::Float(colours.primitive.clone())),
        Tensor::from_primitive(TensorPrimitive::Float(densities.primitive.clone())),
        Tensor::from_primitive(TensorPrimitive::Float(beta.primitive.clone())),
    )?
    .into_primitive()
    .tensor();
    let state = [
        t.primitive.clone(),
        sdf.primitive.clone(),
        colours.primitive.clone(),
        densities.primitive.clone(),
        beta.primitive.clone(),
    ];
    let nodes = [t.node, sdf.node, colours.node, densities.node, beta.node];
    let out = match DeviceCompositeBackward.prepare::<C>(nodes).compute_bound().stateful() {
        OpsKind::Tracked(prep) => prep.finish(state, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    Ok(unpack(Tensor::from_primitive(TensorPrimitive::Float(out)), m))
}

/// A field-network call's inputs copied to the host (row-major).
#[derive(Debug)]
struct HostFields<B: Backend> {
    shape: FieldNetShape,
    /// `[P]`.
    params: Vec<f32>,
    /// `[N, 3]`.
    points: Vec<f32>,
    /// `[N, C]`.
    features: Vec<f32>,
    /// `[N, 3]`, when a head reads them.
    directions: Option<Vec<f32>>,
    device: B::Device,
}

impl<B: Backend> HostFields<B> {
    /// Checks the shapes and copies the inputs (the directions only when a head reads them).
    fn read(
        shape: &FieldNetShape,
        params: Tensor<B, 1>,
        points: Tensor<B, 2>,
        features: Tensor<B, 2>,
        directions: Option<Tensor<B, 2>>,
    ) -> Result<Self> {
        check_field_shapes(shape, &params, &points, &features, directions.as_ref())?;
        let device = points.device();
        let directions = match directions.filter(|_| shape.needs_directions()) {
            Some(d) => Some(host_f32("directions", d.into_data())?),
            None => None,
        };
        Ok(Self {
            shape: shape.clone(),
            params: host_f32("params", params.into_data())?,
            points: host_f32("points", points.into_data())?,
            features: host_f32("features", features.into_data())?,
            directions,
            device,
        })
    }

    fn inputs(&self) -> FieldInputs<'_> {
        FieldInputs {
            points: &self.points,
            features: &self.features,
            directions: self.directions.as_deref(),
            params: &self.params,
        }
    }

    fn n(&self) -> usize {
        self.points.len() / 3
    }

    /// The heads' raw outputs `[N, outputs]`.
    fn forward(&self) -> Tensor<B, 2> {
        let out = kernel_result("field network", fields_forward(&self.shape, &self.inputs()));
        self.upload(out)
    }

    /// The same, keeping the intermediates for the backward when they take at most
    /// [`SAVED_FIELDS_MAX_BYTES`] (else the backward recomputes them).
    fn forward_saved(&self) -> (Tensor<B, 2>, Option<FieldActivations>) {
        let bytes = self.n().saturating_mul(4 * self.shape.activation_columns());
        if bytes > SAVED_FIELDS_MAX_BYTES {
            return (self.forward(), None);
        }
        let (out, saved) = kernel_result("field network", fields_forward_saved(&self.shape, &self.inputs()));
        (self.upload(out), Some(saved))
    }

    fn upload(&self, out: Vec<f32>) -> Tensor<B, 2> {
        Tensor::from_data(TensorData::new(out, [self.n(), self.shape.outputs()]), &self.device)
    }
}

/// The largest forward intermediates a tracked fused field-network call keeps for its backward
/// (512 MiB: about 330,000 points at the model's `small` widths, 1.6 KB each); a larger call's
/// backward recomputes its forward pass instead (a third more products, no memory held). The
/// cap is per call: a graph over several frames holds each call's intermediates until its
/// backward.
const SAVED_FIELDS_MAX_BYTES: usize = 512 << 20;

/// The autodiff node of the fused field network: parents `[params, points, features,
/// directions]` (the last an untracked placeholder when no head reads directions), state the
/// host inputs and, when they fit [`SAVED_FIELDS_MAX_BYTES`], the forward's intermediates.
#[derive(Debug)]
struct FieldsBackward;

impl<B: Backend> Backward<B, 4> for FieldsBackward {
    type State = Arc<(HostFields<B>, Option<FieldActivations>)>;

    fn backward(self, ops: Ops<Self::State, 4>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<B, 2>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let grad = host_gradient(grad.into_data());
        let (host, saved) = &*ops.state;
        let [params, points, features, directions] = ops.parents;
        let want_directions = directions.is_some() && host.directions.is_some();
        let want_points = points.is_some();
        let g = kernel_result(
            "field network",
            match saved {
                Some(saved) => fields_backward_saved(
                    &host.shape,
                    &host.inputs(),
                    saved,
                    &grad,
                    want_points,
                    want_directions,
                ),
                None => fields_backward(&host.shape, &host.inputs(), &grad, want_points, want_directions),
            },
        );
        let (n, c, d) = (host.n(), host.shape.feature_channels, &host.device);
        let upload =
            |values: Vec<f32>, shape: Vec<usize>| B::float_from_data(TensorData::new(values, shape), d);
        if let Some(node) = params {
            grads.register::<B>(node.id, upload(g.params, vec![host.params.len()]));
        }
        if let (Some(node), Some(p)) = (points, g.points) {
            grads.register::<B>(node.id, upload(p, vec![n, 3]));
        }
        if let Some(node) = features {
            grads.register::<B>(node.id, upload(g.features, vec![n, c]));
        }
        if let (Some(node), Some(dir)) = (directions, g.directions) {
            grads.register::<B>(node.id, upload(dir, vec![n, 3]));
        }
    }
}

/// A lifting call's inputs copied to the host: the maps channels last, points, mask, empty row.
#[derive(Debug)]
struct HostLift<B: Backend> {
    shape: LiftShape,
    /// `[V, H, W, F]`.
    features: Vec<f32>,
    /// `[V, N, 3]`.
    points: Vec<f32>,
    /// `[V, N]`.
    mask: Vec<f32>,
    /// `[2 F]`.
    empty: Vec<f32>,
    device: B::Device,
}

impl<B: Backend> HostLift<B> {
    /// Checks the shapes and copies the inputs (the maps permuted to channels last).
    fn read(
        features: Tensor<B, 4>,
        points: Tensor<B, 3>,
        mask: Tensor<B, 3>,
        empty: Tensor<B, 1>,
    ) -> Result<Self> {
        check_lift_shapes(&features, &points, &mask, &empty)?;
        let [views, channels, height, width] = features.dims();
        let shape = LiftShape { views, points: points.dims()[1], channels, height, width };
        let device = points.device();
        Ok(Self {
            shape,
            features: host_f32("features", features.permute([0, 2, 3, 1]).into_data())?,
            points: host_f32("points", points.into_data())?,
            mask: host_f32("mask", mask.into_data())?,
            empty: host_f32("empty", empty.into_data())?,
            device,
        })
    }

    fn inputs(&self) -> LiftInputs<'_> {
        LiftInputs { features: &self.features, points: &self.points, mask: &self.mask, empty: &self.empty }
    }

    /// The fused statistics `[N, 2 F]`.
    fn forward(&self) -> Tensor<B, 2> {
        let out = kernel_result("lifting", lift_forward(&self.shape, &self.inputs()));
        Tensor::from_data(TensorData::new(out, [self.shape.points, 2 * self.shape.channels]), &self.device)
    }

    /// `(d features [V, F, H, W], d empty [2 F])` from `grad` `[N, 2 F]` (host, row-major).
    fn backward(&self, grad: &[f32]) -> (Tensor<B, 4>, Tensor<B, 1>) {
        let g = kernel_result("lifting", lift_backward(&self.shape, &self.inputs(), grad));
        let LiftShape { views, channels, height, width, .. } = self.shape;
        let d_features = Tensor::<B, 4>::from_data(
            TensorData::new(g.features, [views, height, width, channels]),
            &self.device,
        )
        .permute([0, 3, 1, 2]);
        (d_features, Tensor::from_data(TensorData::new(g.empty, [2 * channels]), &self.device))
    }
}

/// The host state of a fused lifting node whose backward yields its two parents' gradients
/// (`[maps, empty]`), in that order.
trait LiftParentGrads<B: Backend>: std::fmt::Debug + Send + Sync + 'static {
    /// The parents' gradients from the output gradient `grad` (host, row-major).
    fn parent_grads(&self, grad: &[f32]) -> [B::FloatTensorPrimitive; 2];
}

impl<B: Backend> LiftParentGrads<B> for HostLift<B> {
    fn parent_grads(&self, grad: &[f32]) -> [B::FloatTensorPrimitive; 2] {
        let (d_features, d_empty) = self.backward(grad);
        [d_features.into_primitive().tensor(), d_empty.into_primitive().tensor()]
    }
}

/// The autodiff node of a fused lifting ([`HostLift`]: parents `[features, empty]`;
/// [`HostPyramid`]: parents `[maps, empty]`, the maps as [`channels_last_maps`]); the points and
/// masks are constant. Its state is the host inputs.
#[derive(Debug)]
struct LiftBackward<S>(std::marker::PhantomData<S>);

impl<S> LiftBackward<S> {
    fn new() -> Self {
        Self(std::marker::PhantomData)
    }
}

impl<B: Backend, S: LiftParentGrads<B>> Backward<B, 2> for LiftBackward<S> {
    type State = Arc<S>;

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<B, 2>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let grad = host_gradient(grad.into_data());
        for (node, g) in ops.parents.into_iter().zip(ops.state.parent_grads(&grad)) {
            if let Some(node) = node {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

/// The levels' maps `[V, F, H_l, W_l]`, each permuted to channels last and flattened, end to end:
/// `[sum_l V H_l W_l F]`, the fused pyramid's one differentiable map input (the maps are small;
/// their gradient returns to each level through these burn operations).
fn channels_last_maps<B: Backend>(levels: &[LiftLevelInputs<B>]) -> Tensor<B, 1> {
    let flat = levels
        .iter()
        .map(|level| {
            let [v, f, h, w] = level.features.dims();
            level.features.clone().permute([0, 2, 3, 1]).reshape([v * h * w * f])
        })
        .collect();
    Tensor::cat(flat, 0)
}

/// A pyramid lifting call's inputs copied to the host: every level's shape, the maps (channels
/// last, end to end, as [`channels_last_maps`]), points and masks, and the empty rows.
#[derive(Debug)]
struct HostPyramid<B: Backend> {
    shapes: Vec<LiftShape>,
    /// `[sum_l V H_l W_l F]`.
    maps: Vec<f32>,
    /// Per level `[V, N, 3]`.
    points: Vec<Vec<f32>>,
    /// Per level `[V, N]`.
    masks: Vec<Vec<f32>>,
    /// `[L, 2 F]`.
    empty: Vec<f32>,
    device: B::Device,
}

impl<B: Backend> HostPyramid<B> {
    /// Copies the inputs; `maps` is [`channels_last_maps`] of `levels`, whose shapes the caller
    /// has checked ([`check_pyramid_shapes`]).
    fn read(maps: Tensor<B, 1>, levels: &[LiftLevelInputs<B>], empty: Tensor<B, 2>) -> Result<Self> {
        let shapes = levels
            .iter()
            .map(|level| {
                let [views, channels, height, width] = level.features.dims();
                LiftShape { views, points: level.points.dims()[1], channels, height, width }
            })
            .collect();
        let device = empty.device();
        let mut points = Vec::with_capacity(levels.len());
        let mut masks = Vec::with_capacity(levels.len());
        for level in levels {
            points.push(host_f32("points", level.points.clone().into_data())?);
            masks.push(host_f32("mask", level.mask.clone().into_data())?);
        }
        Ok(Self {
            shapes,
            maps: host_f32("features", maps.into_data())?,
            points,
            masks,
            empty: host_f32("empty", empty.into_data())?,
            device,
        })
    }

    /// The kernel's view of every level.
    fn levels(&self) -> Vec<LiftLevel<'_>> {
        let (mut at, mut row) = (0, 0);
        self.shapes
            .iter()
            .zip(self.points.iter().zip(&self.masks))
            .map(|(shape, (points, mask))| {
                let len = shape.views * shape.height * shape.width * shape.channels;
                let inputs = LiftInputs {
                    features: &self.maps[at..at + len],
                    points,
                    mask,
                    empty: &self.empty[row..row + 2 * shape.channels],
                };
                (at, row) = (at + len, row + 2 * shape.channels);
                LiftLevel { shape: *shape, inputs }
            })
            .collect()
    }

    /// The output rows `2 F L`.
    fn rows(&self) -> usize {
        self.shapes.iter().map(|s| 2 * s.channels).sum()
    }

    /// The fused statistics `[2 F L, N]`.
    fn forward(&self) -> Tensor<B, 2> {
        let out = kernel_result("lifting", lift_pyramid_forward(&self.levels()));
        let n = self.shapes.first().map_or(0, |s| s.points);
        Tensor::from_data(TensorData::new(out, [self.rows(), n]), &self.device)
    }

    /// `(d maps [sum_l V H_l W_l F], d empty [L, 2 F])` from `grad` `[2 F L, N]` (host,
    /// row-major).
    fn backward(&self, grad: &[f32]) -> (Tensor<B, 1>, Tensor<B, 2>) {
        let grads = kernel_result("lifting", lift_pyramid_backward(&self.levels(), grad));
        let (mut d_maps, mut d_empty) =
            (Vec::with_capacity(self.maps.len()), Vec::with_capacity(self.empty.len()));
        for g in grads {
            d_maps.extend(g.features);
            d_empty.extend(g.empty);
        }
        // Every level has the same `F` (`check_pyramid_shapes`).
        let width = self.shapes.first().map_or(0, |s| 2 * s.channels);
        (
            Tensor::from_data(TensorData::new(d_maps, [self.maps.len()]), &self.device),
            Tensor::from_data(TensorData::new(d_empty, [self.shapes.len(), width]), &self.device),
        )
    }
}

impl<B: Backend> LiftParentGrads<B> for HostPyramid<B> {
    fn parent_grads(&self, grad: &[f32]) -> [B::FloatTensorPrimitive; 2] {
        let (d_maps, d_empty) = self.backward(grad);
        [d_maps.into_primitive().tensor(), d_empty.into_primitive().tensor()]
    }
}

/// A column-matrix call's shape; the backward needs nothing else (it is linear in the gradient).
#[derive(Debug)]
struct HostColumns<B: Backend> {
    shape: ColumnsShape,
    device: B::Device,
}

impl<B: Backend> HostColumns<B> {
    /// The call on an input of `dims` `[B, C, H, W]`.
    ///
    /// # Panics
    /// If the dilated kernel does not fit the padded input.
    fn new([batch, channels, height, width]: [usize; 4], spec: ColumnSpec, device: B::Device) -> Self {
        // `out_len` panics, as the reference does, where the kernel does not fit.
        let _ = (spec.out_len(height), spec.out_len(width));
        let ColumnSpec { kernel, stride, padding, dilation } = spec;
        let shape = ColumnsShape { batch, channels, height, width, kernel, stride, padding, dilation };
        Self { shape, device }
    }

    /// The columns `[B, C k k, H_out W_out]` of `x` `[B, C, H, W]`.
    fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 3> {
        let x = host_values("x", x.into_data());
        let cols = kernel_result("columns", columns_forward(&self.shape, &x));
        let ColumnsShape { batch, channels, kernel, .. } = self.shape;
        let dims = [batch, channels * kernel * kernel, self.shape.out_height() * self.shape.out_width()];
        Tensor::from_data(TensorData::new(cols, dims), &self.device)
    }

    /// `d x` `[B, C, H, W]` from `grad` `[B, C k k, H_out W_out]` (host, row-major).
    fn backward(&self, grad: &[f32]) -> Tensor<B, 4> {
        let d_x = kernel_result("columns", columns_backward(&self.shape, grad));
        let ColumnsShape { batch, channels, height, width, .. } = self.shape;
        Tensor::from_data(TensorData::new(d_x, [batch, channels, height, width]), &self.device)
    }
}

/// The autodiff node of the fused columns: parent `[x]`, state the call's shape.
#[derive(Debug)]
struct ColumnsBackward;

impl<B: Backend> Backward<B, 1> for ColumnsBackward {
    type State = Arc<HostColumns<B>>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = Tensor::<B, 3>::from_primitive(TensorPrimitive::Float(grads.consume::<B>(&ops.node)));
        let grad = host_gradient(grad.into_data());
        let [x] = ops.parents;
        if let Some(node) = x {
            grads.register::<B>(node.id, ops.state.backward(&grad).into_primitive().tensor());
        }
    }
}

impl<B: RenderOps, C: CheckpointStrategy> RenderOps for Autodiff<B, C> {
    const FUSED_TRILINEAR: bool = B::FUSED_TRILINEAR;

    fn trilinear_lookup(volume: Tensor<Self, 5>, points: Tensor<Self, 3>) -> Result<Tensor<Self, 3>> {
        if B::DEVICE_TRILINEAR && !B::FUSED_TRILINEAR {
            return device_lookup::<B, C>(volume, points);
        }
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

    const DEVICE_TRILINEAR: bool = B::DEVICE_TRILINEAR;

    const FUSED_COMPOSITE: bool = B::FUSED_COMPOSITE;

    fn neus_composite(
        t: Tensor<Self, 2>,
        sdf: Tensor<Self, 2>,
        colours: Tensor<Self, 3>,
        densities: Tensor<Self, 2>,
        beta: Tensor<Self, 1>,
    ) -> Result<Composited<Self>> {
        if B::DEVICE_COMPOSITE && !B::FUSED_COMPOSITE {
            return device_composite::<B, C>(t, sdf, colours, densities, beta);
        }
        if !B::FUSED_COMPOSITE {
            return composite_reference(t, sdf, colours, densities, beta);
        }
        let t = t.into_primitive().tensor();
        let sdf = sdf.into_primitive().tensor();
        let colours = colours.into_primitive().tensor();
        let densities = densities.into_primitive().tensor();
        let beta = beta.into_primitive().tensor();
        // `HostComposite::read` checks the shapes before anything is copied.
        let host = HostComposite::<B>::read(
            Tensor::from_primitive(TensorPrimitive::Float(t.primitive.clone())),
            Tensor::from_primitive(TensorPrimitive::Float(sdf.primitive.clone())),
            Tensor::from_primitive(TensorPrimitive::Float(colours.primitive.clone())),
            Tensor::from_primitive(TensorPrimitive::Float(densities.primitive.clone())),
            Tensor::from_primitive(TensorPrimitive::Float(beta.primitive.clone())),
        )?;
        let m = host.m;
        let out = host.forward().into_primitive().tensor();
        let nodes = [t.node, sdf.node, colours.node, densities.node, beta.node];
        let out = match CompositeBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(host), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        Ok(unpack(Tensor::from_primitive(TensorPrimitive::Float(out)), m))
    }

    const DEVICE_COMPOSITE: bool = B::DEVICE_COMPOSITE;

    const FUSED_FIELDS: bool = B::FUSED_FIELDS;

    fn field_network(
        shape: &FieldNetShape,
        params: Tensor<Self, 1>,
        points: Tensor<Self, 2>,
        features: Tensor<Self, 2>,
        directions: Option<Tensor<Self, 2>>,
    ) -> Result<Tensor<Self, 2>> {
        if !B::FUSED_FIELDS {
            return field_network_reference(shape, params, points, features, directions);
        }
        // `HostFields::read` checks the shapes before anything is copied.
        let directions = directions.filter(|_| shape.needs_directions());
        let host = HostFields::<B>::read(
            shape,
            params.clone().inner(),
            points.clone().inner(),
            features.clone().inner(),
            directions.clone().map(Tensor::inner),
        )?;
        // A placeholder parent when no head reads directions (untracked: no gradient).
        let directions = directions.unwrap_or_else(|| Tensor::zeros([0, 3], &points.device()));
        let [params, points, features, directions] = [
            params.into_primitive().tensor(),
            points.into_primitive().tensor(),
            features.into_primitive().tensor(),
            directions.into_primitive().tensor(),
        ];
        let nodes = [params.node, points.node, features.node, directions.node];
        let out = match FieldsBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (out, saved) = host.forward_saved();
                prep.finish(Arc::new((host, saved)), out.into_primitive().tensor())
            }
            OpsKind::UnTracked(prep) => prep.finish(host.forward().into_primitive().tensor()),
        };
        Ok(Tensor::from_primitive(TensorPrimitive::Float(out)))
    }

    const FUSED_LIFT: bool = B::FUSED_LIFT;

    fn lift_views(
        features: Tensor<Self, 4>,
        points: Tensor<Self, 3>,
        mask: Tensor<Self, 3>,
        empty: Tensor<Self, 1>,
    ) -> Result<Tensor<Self, 2>> {
        if !B::FUSED_LIFT && B::DEVICE_TRILINEAR {
            return lift_views_with(Self::trilinear_lookup, features, points, mask, empty);
        }
        if !B::FUSED_LIFT {
            return lift_views_reference(features, points, mask, empty);
        }
        // `HostLift::read` checks the shapes before anything is copied; the points and the mask
        // are read untracked (constant plan data).
        let host = HostLift::<B>::read(
            features.clone().inner(),
            points.inner(),
            mask.inner(),
            empty.clone().inner(),
        )?;
        let [features, empty] = [features.into_primitive().tensor(), empty.into_primitive().tensor()];
        let out = host.forward().into_primitive().tensor();
        let node = LiftBackward::<HostLift<B>>::new();
        let out = match node.prepare::<C>([features.node, empty.node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(host), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        Ok(Tensor::from_primitive(TensorPrimitive::Float(out)))
    }

    fn lift_pyramid(levels: Vec<LiftLevelInputs<Self>>, empty: Tensor<Self, 2>) -> Result<Tensor<Self, 2>> {
        if !B::FUSED_LIFT {
            return lift_pyramid_with(Self::lift_views, levels, empty);
        }
        check_pyramid_shapes(&levels, &empty)?;
        // The maps' permutation and concatenation are burn operations (tracked, small); the
        // points and the masks are read untracked (constant plan data).
        let maps = channels_last_maps(&levels);
        let inner: Vec<LiftLevelInputs<B>> = levels
            .into_iter()
            .map(|level| LiftLevelInputs {
                features: level.features.inner(),
                points: level.points.inner(),
                mask: level.mask.inner(),
            })
            .collect();
        let host = HostPyramid::<B>::read(maps.clone().inner(), &inner, empty.clone().inner())?;
        let [maps, empty] = [maps.into_primitive().tensor(), empty.into_primitive().tensor()];
        let out = host.forward().into_primitive().tensor();
        let node = LiftBackward::<HostPyramid<B>>::new();
        let out = match node.prepare::<C>([maps.node, empty.node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(host), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        Ok(Tensor::from_primitive(TensorPrimitive::Float(out)))
    }

    const FUSED_COLUMNS: bool = B::FUSED_COLUMNS;

    fn conv_columns(x: Tensor<Self, 4>, spec: ColumnSpec) -> Tensor<Self, 3> {
        if !B::FUSED_COLUMNS {
            return conv_columns_reference(x, spec);
        }
        let inner = x.clone().inner();
        let host = HostColumns::<B>::new(inner.dims(), spec, inner.device());
        let out = host.forward(inner).into_primitive().tensor();
        let x = x.into_primitive().tensor();
        let out = match ColumnsBackward.prepare::<C>([x.node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(Arc::new(host), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        };
        Tensor::from_primitive(TensorPrimitive::Float(out))
    }
}

#[cfg(any(feature = "ndarray", test))]
impl RenderOps for burn::backend::NdArray<f32> {
    const FUSED_TRILINEAR: bool = true;
    const FUSED_COMPOSITE: bool = true;
    const FUSED_FIELDS: bool = true;
    const FUSED_LIFT: bool = true;
    const FUSED_COLUMNS: bool = true;
}

/// The reference: the f64 finite-difference tests check it, and the kernels are f32.
#[cfg(any(feature = "ndarray", test))]
impl RenderOps for burn::backend::NdArray<f64> {}

#[cfg(feature = "flex")]
impl RenderOps for burn::backend::Flex {
    const FUSED_TRILINEAR: bool = true;
    const FUSED_COMPOSITE: bool = true;
    const FUSED_FIELDS: bool = true;
    const FUSED_LIFT: bool = true;
    const FUSED_COLUMNS: bool = true;
}

/// The trilinear lookup (and with it the lifting's sampling) and the NeuS compositing as GPU
/// kernels (`crate::cube`); the field network runs the reference.
#[cfg(feature = "wgpu")]
impl RenderOps for burn::backend::Wgpu {
    const DEVICE_TRILINEAR: bool = true;

    fn trilinear_lookup(volume: Tensor<Self, 5>, points: Tensor<Self, 3>) -> Result<Tensor<Self, 3>> {
        crate::cube::trilinear_forward(volume, points)
    }

    fn trilinear_lookup_backward(
        volume: Tensor<Self, 5>,
        points: Tensor<Self, 3>,
        grad: Tensor<Self, 3>,
        want_points: bool,
    ) -> Result<(Tensor<Self, 5>, Option<Tensor<Self, 3>>)> {
        crate::cube::trilinear_backward(volume, points, grad, want_points)
    }

    const DEVICE_COMPOSITE: bool = true;

    fn neus_composite_packed(
        t: Tensor<Self, 2>,
        sdf: Tensor<Self, 2>,
        colours: Tensor<Self, 3>,
        densities: Tensor<Self, 2>,
        beta: Tensor<Self, 1>,
    ) -> Result<Tensor<Self, 2>> {
        crate::cube::composite_forward(crate::cube::CompositeTensors { t, sdf, colours, densities, beta })
    }

    fn neus_composite_packed_backward(
        t: Tensor<Self, 2>,
        sdf: Tensor<Self, 2>,
        colours: Tensor<Self, 3>,
        densities: Tensor<Self, 2>,
        beta: Tensor<Self, 1>,
        grad: Tensor<Self, 2>,
    ) -> Result<CompositeInputGrads<Self>> {
        crate::cube::composite_backward(
            crate::cube::CompositeTensors { t, sdf, colours, densities, beta },
            grad,
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::lifting::lift_pyramid_reference;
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

    /// Random compositing inputs: sorted `t`, an SDF that crosses zero along each ray, colours,
    /// densities, and `beta`.
    fn composite_inputs(k: usize, m: usize, beta: f32, seed: u64) -> [Tensor<Cpu, 2>; 4] {
        let device = Default::default();
        Cpu::seed(&device, seed);
        let steps = Tensor::<Cpu, 2>::random([k, m], Distribution::Uniform(0.01, 0.2), &device);
        let t = steps.cumsum(1) + 0.5; // [K, M], increasing
        let offset = Tensor::<Cpu, 2>::random([k, 1], Distribution::Uniform(0.8, 2.5), &device);
        let noise = Tensor::<Cpu, 2>::random([k, m], Distribution::Normal(0.0, 0.05), &device);
        let sdf = offset.expand([k, m]) - t.clone() + noise; // positive in front, negative behind
        let density = Tensor::<Cpu, 2>::random([k, m], Distribution::Uniform(0.0, 1.0), &device);
        let b = Tensor::<Cpu, 2>::full([1, 1], beta, &device);
        [t, sdf, density, b]
    }

    /// Fused compositing against the reference, both in f32, on random inputs (the kernel's own
    /// tests compare it with an f64 transcription and finite differences; this one checks the
    /// burn operation around it: packing, views, the node's parents and gradients).
    #[test]
    fn fused_composite_forward_and_backward_equal_the_reference() {
        for seed in [5, 6] {
            for (k, m, beta) in [(70, 16, 20.0), (130, 9, 3.0), (5, 1, 10.0), (3, 2, 400.0)] {
                let [t, sdf, density, b] = composite_inputs(k, m, beta, seed);
                let device = Default::default();
                let colour = Tensor::<Cpu, 3>::random([k, m, 3], Distribution::Uniform(0.0, 1.0), &device);
                let beta = b.reshape([1]);
                let fused = Cpu::neus_composite(
                    t.clone(),
                    sdf.clone(),
                    colour.clone(),
                    density.clone(),
                    beta.clone(),
                )
                .unwrap();
                let reference = composite_reference(
                    t.clone(),
                    sdf.clone(),
                    colour.clone(),
                    density.clone(),
                    beta.clone(),
                )
                .unwrap();
                let case = format!("seed {seed}, K {k}, M {m}");
                assert!(rel_diff(fused.depth, reference.depth) < 1e-5, "depth, {case}");
                assert!(rel_diff(fused.colour, reference.colour) < 1e-5, "colour, {case}");
                assert!(rel_diff(fused.density, reference.density) < 1e-5, "density, {case}");
                assert!(rel_diff(fused.opacity, reference.opacity) < 1e-5, "opacity, {case}");
                assert!(rel_diff(fused.weights, reference.weights) < 1e-5, "weights, {case}");

                // Gradients of a loss that reads every output with its own random weights.
                let probes: Vec<Tensor<Ad, 2>> = [[k, 1], [k, 3], [k, 1], [k, 1], [k, m]]
                    .into_iter()
                    .map(|shape| {
                        Tensor::from_inner(Tensor::random(shape, Distribution::Normal(0.0, 1.0), &device))
                    })
                    .collect();
                let grads = |fused: bool| {
                    let tt = Tensor::<Ad, 2>::from_inner(t.clone()).require_grad();
                    let s = Tensor::<Ad, 2>::from_inner(sdf.clone()).require_grad();
                    let c = Tensor::<Ad, 3>::from_inner(colour.clone()).require_grad();
                    let d = Tensor::<Ad, 2>::from_inner(density.clone()).require_grad();
                    let bb = Tensor::<Ad, 1>::from_inner(beta.clone()).require_grad();
                    let out = if fused {
                        Ad::neus_composite(tt.clone(), s.clone(), c.clone(), d.clone(), bb.clone())
                    } else {
                        composite_reference(tt.clone(), s.clone(), c.clone(), d.clone(), bb.clone())
                    }
                    .unwrap();
                    let loss = (out.depth.unsqueeze_dim::<2>(1) * probes[0].clone()).sum()
                        + (out.colour * probes[1].clone()).sum()
                        + (out.density.unsqueeze_dim::<2>(1) * probes[2].clone()).sum()
                        + (out.opacity.unsqueeze_dim::<2>(1) * probes[3].clone()).sum()
                        + (out.weights * probes[4].clone()).sum();
                    let g = loss.backward();
                    // The reference leaves the SDF and beta untouched at M = 1 (no gradient at all).
                    (
                        tt.grad(&g).unwrap(),
                        s.grad(&g).unwrap_or_else(|| sdf.zeros_like()),
                        c.grad(&g).unwrap(),
                        d.grad(&g).unwrap(),
                        bb.grad(&g).unwrap_or_else(|| beta.zeros_like()),
                    )
                };
                let (ft, fs, fc, fd, fb) = grads(true);
                let (rt, rs, rc, rd, rb) = grads(false);
                // The reference's gradients are good to a few 1e-5 only on burn-ndarray's SIMD
                // build (the workspace's): burn's division backward multiplies by `recip`, the
                // CPU's approximate reciprocal there (see `neus::stable_sigmoid`): relative error up
                // to 6e-5 with AVX-512's `rcp14` (measured 4.7e-5 of the largest SDF gradient at
                // seed 5 on an Intel Xeon) and 3.7e-4 with AVX2's `rcpps` (the SDF gradient at seed
                // 5 failed a 2e-4 tolerance on an AMD EPYC). The kernel's own tests hold it to an
                // f64 transcription and finite differences.
                let tol = 1e-3;
                assert!(rel_diff(ft, rt) < tol, "t gradient, {case}");
                assert!(rel_diff(fs, rs) < tol, "sdf gradient, {case}");
                assert!(rel_diff(fc, rc) < tol, "colour gradient, {case}");
                assert!(rel_diff(fd, rd) < tol, "density gradient, {case}");
                // beta's gradient is a sum over all rays: relative to its own size.
                let (fb, rb): (Vec<f32>, Vec<f32>) =
                    (fb.into_data().to_vec().unwrap(), rb.into_data().to_vec().unwrap());
                assert!(
                    (fb[0] - rb[0]).abs() <= tol * rb[0].abs().max(1.0),
                    "beta gradient {fb:?} vs {rb:?}, {case}"
                );
            }
        }
    }

    #[test]
    fn fused_composite_tracks_only_what_requires_grad_and_is_deterministic() {
        let (k, m) = (40, 12);
        let [t, sdf, density, b] = composite_inputs(k, m, 30.0, 9);
        let colour = Tensor::<Cpu, 3>::ones([k, m, 3], &Default::default());
        let beta = b.reshape([1]);
        // Only the SDF tracked (the training case: t detached, beta a parameter elsewhere).
        let s = Tensor::<Ad, 2>::from_inner(sdf.clone()).require_grad();
        let tt = Tensor::<Ad, 2>::from_inner(t.clone());
        let out = Ad::neus_composite(
            tt.clone(),
            s.clone(),
            Tensor::from_inner(colour.clone()),
            Tensor::from_inner(density.clone()),
            Tensor::from_inner(beta.clone()),
        )
        .unwrap();
        let g = out.depth.sum().backward();
        assert!(s.grad(&g).is_some() && tt.grad(&g).is_none());
        let run = || {
            let out =
                Cpu::neus_composite(t.clone(), sdf.clone(), colour.clone(), density.clone(), beta.clone())
                    .unwrap();
            out.weights.into_data().to_vec::<f32>().unwrap()
        };
        assert_eq!(run(), run());
        let wrong = Tensor::<Cpu, 2>::zeros([k, m + 1], &Default::default());
        assert!(matches!(
            Cpu::neus_composite(t, wrong, colour, density, beta.clone()),
            Err(RenderError::Shape { what: "sdf", .. })
        ));
        // No samples: an error, not a panic in the packed output's views.
        let d = Default::default();
        let empty = Tensor::<Cpu, 2>::zeros([k, 0], &d);
        assert!(matches!(
            Cpu::neus_composite(empty.clone(), empty.clone(), Tensor::zeros([k, 0, 3], &d), empty, beta),
            Err(RenderError::Invalid { name: "samples per ray", .. })
        ));
    }

    /// A shrunk version of the model's fields: a trunk layer and SDF, density and colour heads.
    fn field_shape(trunk: usize) -> FieldNetShape {
        use crate::fields::HeadShape;
        let head = |outputs, direction| HeadShape { hidden: vec![6], outputs, direction };
        FieldNetShape {
            position_levels: 3,
            direction_levels: 2,
            feature_channels: 4,
            trunk: vec![8; trunk],
            heads: vec![head(1, false), head(1, false), head(3, true)],
        }
    }

    /// The fused field network against the reference, both f32, forward and every gradient
    /// (params, points, features, directions), over more points than one kernel block.
    #[test]
    fn fused_field_network_equals_the_reference() {
        let device = Default::default();
        for trunk in [1, 0, 2] {
            let shape = field_shape(trunk);
            let n = sslcounter_kernels::fields::POINTS_PER_BLOCK + 300;
            Cpu::seed(&device, 21);
            let params =
                Tensor::<Cpu, 1>::random([shape.param_count()], Distribution::Uniform(-0.5, 0.5), &device);
            let points = Tensor::<Cpu, 2>::random([n, 3], Distribution::Uniform(-1.0, 1.0), &device);
            let features = Tensor::<Cpu, 2>::random([n, 4], Distribution::Normal(0.0, 1.0), &device);
            let dirs = Tensor::<Cpu, 2>::random([n, 3], Distribution::Uniform(-1.0, 1.0), &device);
            let fused = Cpu::field_network(
                &shape,
                params.clone(),
                points.clone(),
                features.clone(),
                Some(dirs.clone()),
            )
            .unwrap();
            let reference = field_network_reference(
                &shape,
                params.clone(),
                points.clone(),
                features.clone(),
                Some(dirs.clone()),
            )
            .unwrap();
            assert!(rel_diff(fused, reference) < 1e-5, "forward, trunk {trunk}");

            let probe =
                Tensor::<Ad, 2>::from_inner(Tensor::random([n, 5], Distribution::Normal(0.0, 1.0), &device));
            let grads = |fused: bool| {
                let w = Tensor::<Ad, 1>::from_inner(params.clone()).require_grad();
                let p = Tensor::<Ad, 2>::from_inner(points.clone()).require_grad();
                let f = Tensor::<Ad, 2>::from_inner(features.clone()).require_grad();
                let d = Tensor::<Ad, 2>::from_inner(dirs.clone()).require_grad();
                let out = if fused {
                    Ad::field_network(&shape, w.clone(), p.clone(), f.clone(), Some(d.clone()))
                } else {
                    field_network_reference(&shape, w.clone(), p.clone(), f.clone(), Some(d.clone()))
                }
                .unwrap();
                let g = (out * probe.clone()).sum().backward();
                (w.grad(&g).unwrap(), p.grad(&g).unwrap(), f.grad(&g).unwrap(), d.grad(&g).unwrap())
            };
            let (fw, fp, ff, fd) = grads(true);
            let (rw, rp, rf, rd) = grads(false);
            assert!(rel_diff(fw, rw) < 1e-5, "params gradient, trunk {trunk}");
            assert!(rel_diff(fp, rp) < 1e-5, "points gradient, trunk {trunk}");
            assert!(rel_diff(ff, rf) < 1e-5, "features gradient, trunk {trunk}");
            assert!(rel_diff(fd, rd) < 1e-5, "directions gradient, trunk {trunk}");
        }
    }

    #[test]
    fn fused_field_network_without_directions_tracks_what_requires_grad() {
        use crate::fields::HeadShape;
        let device = Default::default();
        // Density alone: no head reads directions, none given.
        let shape = FieldNetShape {
            heads: vec![HeadShape { hidden: vec![6], outputs: 1, direction: false }],
            ..field_shape(1)
        };
        let params =
            Tensor::<Cpu, 1>::random([shape.param_count()], Distribution::Uniform(-0.5, 0.5), &device);
        let points = Tensor::<Cpu, 2>::random([50, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let features = Tensor::<Cpu, 2>::random([50, 4], Distribution::Normal(0.0, 1.0), &device);
        let w = Tensor::<Ad, 1>::from_inner(params.clone()).require_grad();
        let f = Tensor::<Ad, 2>::from_inner(features.clone()).require_grad();
        let p = Tensor::<Ad, 2>::from_inner(points.clone());
        let out = Ad::field_network(&shape, w.clone(), p.clone(), f.clone(), None).unwrap();
        assert_eq!(out.dims(), [50, 1]);
        let g = out.sum().backward();
        assert!(w.grad(&g).is_some() && f.grad(&g).is_some() && p.grad(&g).is_none());
        let a = Cpu::field_network(&shape, params.clone(), points.clone(), features.clone(), None).unwrap();
        let b = Cpu::field_network(&shape, params, points, features.clone(), None).unwrap();
        assert_eq!(a.into_data().to_vec::<f32>().unwrap(), b.into_data().to_vec::<f32>().unwrap());
        let wrong = Tensor::<Cpu, 1>::zeros([3], &device);
        assert!(matches!(
            Cpu::field_network(&shape, wrong, Tensor::zeros([50, 3], &device), features, None),
            Err(RenderError::Shape { what: "params", .. })
        ));
    }

    /// Random lifting inputs: maps `[V, F, H, W]`, points `[V, N, 3]` (some outside the map),
    /// a 0/1 mask with some voxels seen by no view, an empty row `[2 F]`.
    fn lift_inputs(
        [v, f, h, w]: [usize; 4],
        n: usize,
        seed: u64,
    ) -> (Tensor<Cpu, 4>, Tensor<Cpu, 3>, Tensor<Cpu, 3>, Tensor<Cpu, 1>) {
        let device = Default::default();
        Cpu::seed(&device, seed);
        let features = Tensor::random([v, f, h, w], Distribution::Normal(0.0, 1.0), &device);
        let points = Tensor::random([v, n, 3], Distribution::Uniform(-1.2, 1.2), &device);
        let mask = Tensor::<Cpu, 3>::random([v, n, 1], Distribution::Uniform(0.0, 1.0), &device)
            .greater_elem(0.6)
            .float();
        let empty = Tensor::random([2 * f], Distribution::Normal(0.0, 1.0), &device);
        (features, points, mask, empty)
    }

    /// The fused lifting against the reference, both f32, forward and both gradients (the
    /// kernel's own tests compare it with an f64 transcription and finite differences).
    #[test]
    fn fused_lift_equals_the_reference() {
        let device = Default::default();
        for (dims, n, seed) in [([3, 5, 6, 7], 1100, 1), ([1, 4, 3, 9], 300, 2), ([4, 2, 1, 5], 80, 3)] {
            let (features, points, mask, empty) = lift_inputs(dims, n, seed);
            let fused =
                Cpu::lift_views(features.clone(), points.clone(), mask.clone(), empty.clone()).unwrap();
            let reference =
                lift_views_reference(features.clone(), points.clone(), mask.clone(), empty.clone()).unwrap();
            assert!(rel_diff(fused, reference) < 1e-5, "forward, {dims:?}");
            let probe = Tensor::<Ad, 2>::from_inner(Tensor::random(
                [n, 2 * dims[1]],
                Distribution::Normal(0.0, 1.0),
                &device,
            ));
            let grads = |fused: bool| {
                let f = Tensor::<Ad, 4>::from_inner(features.clone()).require_grad();
                let e = Tensor::<Ad, 1>::from_inner(empty.clone()).require_grad();
                let (p, m) = (Tensor::from_inner(points.clone()), Tensor::from_inner(mask.clone()));
                let out = if fused {
                    Ad::lift_views(f.clone(), p, m, e.clone())
                } else {
                    lift_views_reference(f.clone(), p, m, e.clone())
                }
                .unwrap();
                let g = (out * probe.clone()).sum().backward();
                (f.grad(&g).unwrap(), e.grad(&g).unwrap())
            };
            let (ff, fe) = grads(true);
            let (rf, re) = grads(false);
            assert!(rel_diff(ff, rf) < 1e-5, "features gradient, {dims:?}");
            assert!(rel_diff(fe, re) < 1e-5, "empty gradient, {dims:?}");
        }
    }

    #[test]
    fn fused_lift_tracks_only_what_requires_grad_and_is_deterministic() {
        let (features, points, mask, empty) = lift_inputs([2, 3, 4, 5], 200, 4);
        let f = Tensor::<Ad, 4>::from_inner(features.clone()).require_grad();
        let e = Tensor::<Ad, 1>::from_inner(empty.clone());
        let out = Ad::lift_views(
            f.clone(),
            Tensor::from_inner(points.clone()),
            Tensor::from_inner(mask.clone()),
            e.clone(),
        )
        .unwrap();
        let g = out.sum().backward();
        assert!(f.grad(&g).is_some() && e.grad(&g).is_none());
        let run = || {
            Cpu::lift_views(features.clone(), points.clone(), mask.clone(), empty.clone())
                .unwrap()
                .into_data()
                .to_vec::<f32>()
                .unwrap()
        };
        assert_eq!(run(), run());
        let wrong = Tensor::<Cpu, 3>::zeros([2, 199, 1], &Default::default());
        assert!(matches!(
            Cpu::lift_views(features, points, wrong, empty),
            Err(RenderError::Shape { what: "mask", .. })
        ));
    }

    /// Random pyramid inputs: three levels of `V` views, `F` channels over `N` voxels (maps of
    /// decreasing size, one a single row), and an empty row per level `[3, 2 F]`.
    fn pyramid_inputs(
        v: usize,
        f: usize,
        n: usize,
        seed: u64,
    ) -> (Vec<LiftLevelInputs<Cpu>>, Tensor<Cpu, 2>) {
        let levels = [[6, 8], [3, 4], [1, 2]]
            .into_iter()
            .enumerate()
            .map(|(l, [h, w])| {
                let (features, points, mask, _) = lift_inputs([v, f, h, w], n, seed + l as u64);
                LiftLevelInputs { features, points, mask }
            })
            .collect();
        let empty = Tensor::random([3, 2 * f], Distribution::Normal(0.0, 1.0), &Default::default());
        (levels, empty)
    }

    /// `levels` under autodiff: each level's maps requiring a gradient, and the levels' inputs
    /// with them (points and masks untracked).
    fn tracked_levels(levels: &[LiftLevelInputs<Cpu>]) -> (Vec<Tensor<Ad, 4>>, Vec<LiftLevelInputs<Ad>>) {
        let maps: Vec<Tensor<Ad, 4>> =
            levels.iter().map(|l| Tensor::from_inner(l.features.clone()).require_grad()).collect();
        let inputs = maps
            .iter()
            .zip(levels)
            .map(|(m, l)| LiftLevelInputs {
                features: m.clone(),
                points: Tensor::from_inner(l.points.clone()),
                mask: Tensor::from_inner(l.mask.clone()),
            })
            .collect();
        (maps, inputs)
    }

    /// The fused pyramid against the reference (the per-level reference side by side), forward
    /// and the gradients of every level's maps and of the empty rows; only what requires a
    /// gradient gets one.
    #[test]
    fn fused_pyramid_equals_the_reference() {
        let device = Default::default();
        for (v, f, n, seed) in [(3, 5, 1100, 11), (1, 2, 70, 12)] {
            let (levels, empty) = pyramid_inputs(v, f, n, seed);
            let fused = Cpu::lift_pyramid(levels.clone(), empty.clone()).unwrap();
            assert_eq!(fused.dims(), [6 * f, n]);
            let reference = lift_pyramid_reference(levels.clone(), empty.clone()).unwrap();
            assert!(rel_diff(fused, reference) < 1e-5, "forward, V={v} F={f}");
            let probe = Tensor::<Ad, 2>::from_inner(Tensor::random(
                [6 * f, n],
                Distribution::Normal(0.0, 1.0),
                &device,
            ));
            let grads = |fused: bool| {
                let (maps, inputs) = tracked_levels(&levels);
                let e = Tensor::<Ad, 2>::from_inner(empty.clone()).require_grad();
                let out = if fused {
                    Ad::lift_pyramid(inputs, e.clone())
                } else {
                    lift_pyramid_reference(inputs, e.clone())
                }
                .unwrap();
                let g = (out * probe.clone()).sum().backward();
                let d_maps: Vec<Tensor<Cpu, 4>> = maps.iter().map(|m| m.grad(&g).unwrap()).collect();
                (d_maps, e.grad(&g).unwrap())
            };
            let (fm, fe) = grads(true);
            let (rm, re) = grads(false);
            for (l, (a, b)) in fm.into_iter().zip(rm).enumerate() {
                assert!(rel_diff(a, b) < 1e-5, "level {l} features gradient, V={v} F={f}");
            }
            assert!(rel_diff(fe, re) < 1e-5, "empty gradient, V={v} F={f}");
        }
        // Untracked empty rows get no gradient; the maps still do.
        let (levels, empty) = pyramid_inputs(2, 3, 200, 13);
        let (maps, inputs) = tracked_levels(&levels);
        let e = Tensor::<Ad, 2>::from_inner(empty.clone());
        let g = Ad::lift_pyramid(inputs, e.clone()).unwrap().sum().backward();
        assert!(maps.iter().all(|m| m.grad(&g).is_some()) && e.grad(&g).is_none());
    }

    #[test]
    fn pyramid_shapes_are_checked() {
        let (levels, empty) = pyramid_inputs(2, 3, 50, 14);
        let two_rows = empty.clone().narrow(0, 0, 2);
        assert!(matches!(
            Cpu::lift_pyramid(levels.clone(), two_rows),
            Err(RenderError::Shape { what: "empty", .. })
        ));
        let mut fewer = levels.clone();
        fewer[1].points = fewer[1].points.clone().narrow(1, 0, 49);
        fewer[1].mask = fewer[1].mask.clone().narrow(1, 0, 49);
        assert!(matches!(
            Cpu::lift_pyramid(fewer, empty.clone()),
            Err(RenderError::Shape { what: "points", .. })
        ));
        assert!(matches!(
            Cpu::lift_pyramid(Vec::new(), Tensor::zeros([0, 6], &Default::default())),
            Err(RenderError::Shape { what: "pyramid levels", .. })
        ));
    }

    #[test]
    fn fused_columns_equal_the_reference_forward_and_backward() {
        // The encoder's cases: 3x3 stride 1 and 2 with padding 1, a dilated kernel, a 1x1
        // stride-2 kernel, and an input smaller than the kernel span in one axis (padding only).
        let cases = [
            ([2, 3, 7, 9], ColumnSpec { kernel: 3, stride: 1, padding: 1, dilation: 1 }),
            ([2, 3, 7, 10], ColumnSpec { kernel: 3, stride: 2, padding: 1, dilation: 1 }),
            ([1, 2, 8, 8], ColumnSpec { kernel: 3, stride: 1, padding: 2, dilation: 2 }),
            ([3, 4, 5, 6], ColumnSpec { kernel: 1, stride: 2, padding: 0, dilation: 1 }),
            ([1, 2, 1, 5], ColumnSpec { kernel: 3, stride: 1, padding: 1, dilation: 1 }),
        ];
        let device = Default::default();
        for (seed, (dims, spec)) in cases.into_iter().enumerate() {
            Cpu::seed(&device, seed as u64);
            let x = Tensor::<Cpu, 4>::random(dims, Distribution::Normal(0.0, 1.0), &device);
            let fused = Cpu::conv_columns(x.clone(), spec);
            let reference = conv_columns_reference(x.clone(), spec);
            assert_eq!(fused.dims(), reference.dims(), "{spec:?}");
            assert!(rel_diff(fused.clone(), reference) == 0.0, "{spec:?}: the columns are copies");
            let probe = Tensor::<Ad, 3>::from_inner(Tensor::random(
                fused.dims(),
                Distribution::Normal(0.0, 1.0),
                &device,
            ));
            let grad = |fused: bool| {
                let xa = Tensor::<Ad, 4>::from_inner(x.clone()).require_grad();
                let out = if fused {
                    Ad::conv_columns(xa.clone(), spec)
                } else {
                    conv_columns_reference(xa.clone(), spec)
                };
                let g = (out * probe.clone()).sum().backward();
                xa.grad(&g).unwrap()
            };
            assert!(rel_diff(grad(true), grad(false)) < 1e-6, "{spec:?}: input gradient");
        }
        // Untracked input: a plain forward with the same values.
        let x = Tensor::<Cpu, 4>::random([1, 2, 4, 4], Distribution::Normal(0.0, 1.0), &device);
        let spec = ColumnSpec { kernel: 3, stride: 1, padding: 1, dilation: 1 };
        let out = Ad::conv_columns(Tensor::from_inner(x.clone()), spec).inner();
        assert!(rel_diff(out, Cpu::conv_columns(x, spec)) == 0.0);
    }

    #[test]
    #[should_panic(expected = "does not fit")]
    fn fused_columns_refuse_a_kernel_larger_than_the_padded_input() {
        let x = Tensor::<Cpu, 4>::zeros([1, 1, 2, 2], &Default::default());
        let _ = Cpu::conv_columns(x, ColumnSpec { kernel: 5, stride: 1, padding: 0, dilation: 1 });
    }
}
