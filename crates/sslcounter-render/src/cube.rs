//! GPU kernels for [`crate::ops::RenderOps`] on burn's cubecl backends (burn-wgpu here): the
//! trilinear lookup and the NeuS compositing, forward and backward.
//!
//! The compositing replaces about 100 small tensor ops (and their backward) with two kernels of
//! one unit per ray, the transcription of `sslcounter_kernels::composite` (same formulas, clamp
//! conventions and summation order along a ray; the rays' `d beta` summed by burn).
//!
//! Why hand-written: burn 0.21's GPU backward of a row `select` (which the reference lookup,
//! [`crate::trilinear::trilinear_gather`], is made of) runs one thread per channel looping over
//! every selected row, so the volume gradient of 32,768 decoder samples is 16 serial threads;
//! and `scatter_nd` (the backward of `gather_nd`) loses concurrent additions to one row. These
//! kernels run one unit per (point, channel), so neighbouring units read and write neighbouring
//! channels of one voxel (the volume is channels last), and add the volume gradient with atomic
//! float adds: native `Atomic<f32>` adds where the device has them, else a compare-and-swap loop
//! on the value's bits.
//!
//! Semantics are those of `trilinear_gather` (border clamp, `align_corners = false`, NaN reads
//! the lower border cell, a single-cell axis has one corner), as spelled out in
//! `sslcounter_kernels::trilinear`. A single-cell axis is computed here as two corners on the
//! same cell with weights 1 and 0, which gives the same value and gradients for finite volumes.
//! The atomics let the volume gradient's summation order, and so its rounding, vary from run to
//! run (not measured on a GPU); every other output is deterministic.

use burn::tensor::{DType, Shape, Tensor as BurnTensor, TensorPrimitive};
use burn_cubecl::{
    cubecl,
    kernel::into_contiguous,
    ops::numeric::{empty_device, zeros_client},
    tensor::CubeTensor,
    CubeBackend, CubeRuntime,
};
use cubecl::{calculate_cube_count_elemwise, features::AtomicUsage, ir::FloatKind, prelude::*};

use crate::composite::check_composite_shapes;
use crate::error::Result;
use crate::trilinear::check_lookup_shapes;

/// The corners of one axis of `n >= 1` cells at normalised coordinate `u`: `(lo, hi, frac,
/// d frac / d u)`, the formula of `axis_corners` in [`crate::trilinear`] (see the module docs).
#[cube]
fn axis_corners(u: f32, n: usize) -> (usize, usize, f32, f32) {
    let mut lo = 0usize;
    let mut hi = 0usize;
    let mut frac = 0.0f32;
    let mut dfrac = 0.0f32;
    if n > 1 {
        let last = f32::cast_from(n - 1);
        let scale = f32::cast_from(n) * 0.5;
        let raw = (u + 1.0) * scale - 0.5;
        // The gradient passes on the clamp's boundary and stops strictly outside or at NaN.
        let passes = raw >= 0.0 && raw <= last;
        let pos = select(raw.is_nan(), 0.0f32, clamp(raw, 0.0f32, last));
        lo = min(usize::cast_from(pos.floor()), n - 1);
        hi = min(lo + 1, n - 1);
        frac = pos - f32::cast_from(lo);
        dfrac = select(passes, scale, 0.0f32);
    }
    (lo, hi, frac, dfrac)
}

/// The 8 corners of one point of batch entry `b`: the volume offsets of its 4 `(z, y)` rows
/// (`r<z><y>`, channel 0) and 2 x columns, the per-axis weights of the lower and upper corner,
/// and `d frac / d u` per axis.
#[derive(CubeType)]
struct Corners {
    r00: usize,
    r01: usize,
    r10: usize,
    r11: usize,
    x0: usize,
    x1: usize,
    wz: (f32, f32),
    wy: (f32, f32),
    wx: (f32, f32),
    dfrac: (f32, f32, f32),
}

/// The [`Corners`] of point `p` of batch entry `b` in `volume` `[B, Z, Y, X, C]`.
#[cube]
fn point_corners(volume: &Tensor<f32>, points: &Tensor<f32>, b: usize, p: usize) -> Corners {
    let at = b * points.stride(0) + p * points.stride(1);
    let (x0, x1, fx, dx) = axis_corners(points[at], volume.shape(3));
    let (y0, y1, fy, dy) = axis_corners(points[at + points.stride(2)], volume.shape(2));
    let (z0, z1, fz, dz) = axis_corners(points[at + 2 * points.stride(2)], volume.shape(1));
    let (sz, sy, sx) = (volume.stride(1), volume.stride(2), volume.stride(3));
    let base = b * volume.stride(0);
    Corners {
        r00: base + z0 * sz + y0 * sy,
        r01: base + z0 * sz + y1 * sy,
        r10: base + z1 * sz + y0 * sy,
        r11: base + z1 * sz + y1 * sy,
        x0: x0 * sx,
        x1: x1 * sx,
        wz: (1.0 - fz, fz),
        wy: (1.0 - fy, fy),
        wx: (1.0 - fx, fx),
        dfrac: (dx, dy, dz),
    }
}

/// `(batch entry, point, channel)` of this unit, one unit per value of `per_value` `[B, N, C]`.
#[cube]
fn unit_of(per_value: &Tensor<f32>) -> (usize, usize, usize) {
    let channels = per_value.shape(2);
    let point = ABSOLUTE_POS / channels;
    (point / per_value.shape(1), point % per_value.shape(1), ABSOLUTE_POS % channels)
}

/// `out [B, N, C] = lookup(volume [B, Z, Y, X, C], points [B, N, 3])`, one unit per output value.
#[cube(launch)]
fn trilinear_forward_kernel(volume: &Tensor<f32>, points: &Tensor<f32>, output: &mut Tensor<f32>) {
    if ABSOLUTE_POS >= output.shape(0) * output.shape(1) * output.shape(2) {
        terminate!();
    }
    let (b, p, ch) = unit_of(output);
    let k = point_corners(volume, points, b, p);
    let c = ch * volume.stride(4);
    let (gz0, gz1) = k.wz;
    let (gy0, gy1) = k.wy;
    let (gx0, gx1) = k.wx;
    // z-major, then y, then x, each weight `(w_z w_y) w_x`: the reference's order.
    let mut acc = volume[k.r00 + k.x0 + c] * ((gz0 * gy0) * gx0);
    acc += volume[k.r00 + k.x1 + c] * ((gz0 * gy0) * gx1);
    acc += volume[k.r01 + k.x0 + c] * ((gz0 * gy1) * gx0);
    acc += volume[k.r01 + k.x1 + c] * ((gz0 * gy1) * gx1);
    acc += volume[k.r10 + k.x0 + c] * ((gz1 * gy0) * gx0);
    acc += volume[k.r10 + k.x1 + c] * ((gz1 * gy0) * gx1);
    acc += volume[k.r11 + k.x0 + c] * ((gz1 * gy1) * gx0);
    acc += volume[k.r11 + k.x1 + c] * ((gz1 * gy1) * gx1);
    output[b * output.stride(0) + p * output.stride(1) + ch * output.stride(2)] = acc;
}

/// An atomic float add into a gradient buffer of f32 values.
#[cube]
trait FloatAdd: Send + Sync + 'static {
    /// What the buffer's values are declared as in the kernel (their bits are f32 either way).
    type Word: Numeric;

    /// `*slot += value`, atomically.
    fn add(slot: &mut Atomic<Self::Word>, value: f32);
}

/// The device's own atomic f32 add.
#[derive(CubeType)]
struct NativeAdd;

#[cube]
impl FloatAdd for NativeAdd {
    type Word = f32;

    fn add(slot: &mut Atomic<f32>, value: f32) {
        slot.fetch_add(value);
    }
}

/// A compare-and-swap loop on the value's bits, for devices without atomic float adds.
#[derive(CubeType)]
struct CasAdd;

#[cube]
impl FloatAdd for CasAdd {
    type Word = u32;

    fn add(slot: &mut Atomic<u32>, value: f32) {
        let mut seen = slot.load();
        loop {
            let expected = seen;
            let sum = (f32::from_bits(expected) + value).to_bits();
            seen = slot.compare_exchange_weak(expected, sum);
            if seen == expected {
                break;
            }
        }
    }
}

/// Adds `weight * g` into one corner of the volume gradient, skipping zero weights (single-cell
/// axes, points on a voxel centre) and zero gradients.
#[cube]
fn add_corner<A: FloatAdd>(grad_volume: &mut Tensor<Atomic<A::Word>>, at: usize, weight: f32, g: f32) {
    let value = weight * g;
    if value != 0.0 {
        A::add(&mut grad_volume[at], value);
    }
}

/// `grad_volume [B, Z, Y, X, C] += d lookup / d volume` for `grad [B, N, C]`, one unit per
/// (point, channel); `grad_volume` must hold zeros (or a gradient to add to) and be contiguous
/// with `volume`'s strides.
#[cube(launch)]
fn trilinear_volume_backward_kernel<A: FloatAdd>(
    volume: &Tensor<f32>,
    points: &Tensor<f32>,
    grad: &Tensor<f32>,
    grad_volume: &mut Tensor<Atomic<A::Word>>,
) {
    if ABSOLUTE_POS >= grad.shape(0) * grad.shape(1) * grad.shape(2) {
        terminate!();
    }
    let (b, p, ch) = unit_of(grad);
    let g = grad[b * grad.stride(0) + p * grad.stride(1) + ch * grad.stride(2)];

    let k = point_corners(volume, points, b, p);
    let c = ch * volume.stride(4);
    let (gz0, gz1) = k.wz;
    let (gy0, gy1) = k.wy;
    let (gx0, gx1) = k.wx;
    add_corner::<A>(grad_volume, k.r00 + k.x0 + c, (gz0 * gy0) * gx0, g);
    add_corner::<A>(grad_volume, k.r00 + k.x1 + c, (gz0 * gy0) * gx1, g);
    add_corner::<A>(grad_volume, k.r01 + k.x0 + c, (gz0 * gy1) * gx0, g);
    add_corner::<A>(grad_volume, k.r01 + k.x1 + c, (gz0 * gy1) * gx1, g);
    add_corner::<A>(grad_volume, k.r10 + k.x0 + c, (gz1 * gy0) * gx0, g);
    add_corner::<A>(grad_volume, k.r10 + k.x1 + c, (gz1 * gy0) * gx1, g);
    add_corner::<A>(grad_volume, k.r11 + k.x0 + c, (gz1 * gy1) * gx0, g);
    add_corner::<A>(grad_volume, k.r11 + k.x1 + c, (gz1 * gy1) * gx1, g);
}

/// `grad_points [B, N, 3] = d lookup / d points` for `grad [B, N, C]`, one unit per point: the
/// derivative of the corner weights through `frac` (0 where the clamp stops it, at NaN and on
/// single-cell axes), as `point_gradient` in `sslcounter_kernels::trilinear`.
#[cube(launch)]
fn trilinear_points_backward_kernel(
    volume: &Tensor<f32>,
    points: &Tensor<f32>,
    grad: &Tensor<f32>,
    grad_points: &mut Tensor<f32>,
) {
    let channels = grad.shape(2);
    let n_points = grad.shape(1);
    if ABSOLUTE_POS >= grad.shape(0) * n_points {
        terminate!();
    }
    let p = ABSOLUTE_POS % n_points;
    let b = ABSOLUTE_POS / n_points;

    let k = point_corners(volume, points, b, p);
    // s_zyx = sum over channels of g * corner value: d loss / d (corner weight).
    let mut s000 = 0.0f32;
    let mut s001 = 0.0f32;
    let mut s010 = 0.0f32;
    let mut s011 = 0.0f32;
    let mut s100 = 0.0f32;
    let mut s101 = 0.0f32;
    let mut s110 = 0.0f32;
    let mut s111 = 0.0f32;
    let gbase = b * grad.stride(0) + p * grad.stride(1);
    for ch in 0..channels {
        let g = grad[gbase + ch * grad.stride(2)];
        let c = ch * volume.stride(4);
        s000 += g * volume[k.r00 + k.x0 + c];
        s001 += g * volume[k.r00 + k.x1 + c];
        s010 += g * volume[k.r01 + k.x0 + c];
        s011 += g * volume[k.r01 + k.x1 + c];
        s100 += g * volume[k.r10 + k.x0 + c];
        s101 += g * volume[k.r10 + k.x1 + c];
        s110 += g * volume[k.r11 + k.x0 + c];
        s111 += g * volume[k.r11 + k.x1 + c];
    }
    let (gz0, gz1) = k.wz;
    let (gy0, gy1) = k.wy;
    let (gx0, gx1) = k.wx;
    let (dx, dy, dz) = k.dfrac;
    // weight = (w_z w_y) w_x; d weight_hi / d frac = 1, d weight_lo / d frac = -1.
    let ddx = (gz0 * gy0) * (s001 - s000)
        + (gz0 * gy1) * (s011 - s010)
        + (gz1 * gy0) * (s101 - s100)
        + (gz1 * gy1) * (s111 - s110);
    let ddy =
        gz0 * (gx0 * (s010 - s000) + gx1 * (s011 - s001)) + gz1 * (gx0 * (s110 - s100) + gx1 * (s111 - s101));
    let ddz =
        gy0 * (gx0 * (s100 - s000) + gx1 * (s101 - s001)) + gy1 * (gx0 * (s110 - s010) + gx1 * (s111 - s011));
    let out = b * grad_points.stride(0) + p * grad_points.stride(1);
    grad_points[out] = ddx * dx;
    grad_points[out + grad_points.stride(2)] = ddy * dy;
    grad_points[out + 2 * grad_points.stride(2)] = ddz * dz;
}

/// The float primitive of a tensor.
fn primitive<B: burn::tensor::backend::Backend, const D: usize>(
    t: BurnTensor<B, D>,
) -> B::FloatTensorPrimitive {
    t.into_primitive().tensor()
}

/// A tensor of a float primitive.
fn tensor<B: burn::tensor::backend::Backend, const D: usize>(p: B::FloatTensorPrimitive) -> BurnTensor<B, D> {
    BurnTensor::from_primitive(TensorPrimitive::Float(p))
}

/// `(units, cube dim, cube count)` of a launch with one unit per element of `units`.
fn launch_shape<R: CubeRuntime>(client: &ComputeClient<R>, units: usize) -> (CubeDim, CubeCount) {
    let dim = CubeDim::new(client, units);
    let count = calculate_cube_count_elemwise(client, units, dim);
    (dim, count)
}

/// Whether the device adds f32 atomically.
fn has_float_atomic_add<R: CubeRuntime>(client: &ComputeClient<R>) -> bool {
    client
        .properties()
        .atomic_type_usage(Type::new(StorageType::Atomic(FloatKind::F32.into())))
        .contains(AtomicUsage::Add)
}

/// The cubecl f32 backends the kernels run on.
type Cube<R> = CubeBackend<R, f32, i32, u32>;

/// `(d volume [B, C, Z, Y, X], d points [B, N, 3] if asked for)`.
type LookupGrads<R> = (BurnTensor<Cube<R>, 5>, Option<BurnTensor<Cube<R>, 3>>);

/// The channels-last copy `[B, Z, Y, X, C]` of a volume `[B, C, Z, Y, X]`.
fn channels_last<R: CubeRuntime>(volume: BurnTensor<Cube<R>, 5>) -> CubeTensor<R> {
    into_contiguous(primitive(volume.permute([0, 2, 3, 4, 1])))
}

/// The fused lookup: `volume [B, C, Z, Y, X]`, `points [B, N, 3]` -> `[B, N, C]`.
pub(crate) fn trilinear_forward<R: CubeRuntime>(
    volume: BurnTensor<Cube<R>, 5>,
    points: BurnTensor<Cube<R>, 3>,
) -> Result<BurnTensor<Cube<R>, 3>> {
    check_lookup_shapes(&volume, &points)?;
    let [batch, c, ..] = volume.dims();
    let n = points.dims()[1];
    let volume = channels_last(volume);
    let points = into_contiguous(primitive(points));
    let output =
        empty_device::<R, f32>(volume.client.clone(), volume.device.clone(), Shape::new([batch, n, c]));
    let units = batch * n * c;
    if units > 0 {
        let (dim, count) = launch_shape(&volume.client, units);
        trilinear_forward_kernel::launch::<R>(
            &output.client,
            count,
            dim,
            volume.into_tensor_arg(),
            points.into_tensor_arg(),
            output.clone().into_tensor_arg(),
        );
    }
    Ok(tensor(output))
}

/// The fused lookup's backward: `d volume [B, C, Z, Y, X]` and, with `want_points`, `d points
/// [B, N, 3]`, from the inputs of [`trilinear_forward`] and `grad [B, N, C]`.
pub(crate) fn trilinear_backward<R: CubeRuntime>(
    volume: BurnTensor<Cube<R>, 5>,
    points: BurnTensor<Cube<R>, 3>,
    grad: BurnTensor<Cube<R>, 3>,
    want_points: bool,
) -> Result<LookupGrads<R>> {
    let native = has_float_atomic_add(&R::client(&volume.device()));
    backward_with(volume, points, grad, want_points, native)
}

/// [`trilinear_backward`] with the native atomic add (`native`) or the compare-and-swap loop.
fn backward_with<R: CubeRuntime>(
    volume: BurnTensor<Cube<R>, 5>,
    points: BurnTensor<Cube<R>, 3>,
    grad: BurnTensor<Cube<R>, 3>,
    want_points: bool,
    native: bool,
) -> Result<LookupGrads<R>> {
    check_lookup_shapes(&volume, &points)?;
    let [batch, c, z, y, x] = volume.dims();
    let n = points.dims()[1];
    let volume = channels_last(volume);
    let points = into_contiguous(primitive(points));
    let grad = into_contiguous(primitive(grad));
    let client = volume.client.clone();
    let device = volume.device.clone();
    let grad_volume =
        zeros_client(client.clone(), device.clone(), Shape::new([batch, z, y, x, c]), DType::F32);
    let units = batch * n * c;
    if units > 0 {
        let (dim, count) = launch_shape(&client, units);
        let launch = if native {
            trilinear_volume_backward_kernel::launch::<NativeAdd, R>
        } else {
            trilinear_volume_backward_kernel::launch::<CasAdd, R>
        };
        launch(
            &client,
            count,
            dim,
            volume.clone().into_tensor_arg(),
            points.clone().into_tensor_arg(),
            grad.clone().into_tensor_arg(),
            grad_volume.clone().into_tensor_arg(),
        );
    }
    let grad_points = want_points.then(|| {
        let out = empty_device::<R, f32>(client.clone(), device.clone(), Shape::new([batch, n, 3]));
        if batch * n > 0 {
            let (dim, count) = launch_shape(&client, batch * n);
            trilinear_points_backward_kernel::launch::<R>(
                &client,
                count,
                dim,
                volume.into_tensor_arg(),
                points.into_tensor_arg(),
                grad.into_tensor_arg(),
                out.clone().into_tensor_arg(),
            );
        }
        tensor(out)
    });
    let grad_volume = tensor::<Cube<R>, 5>(grad_volume).permute([0, 4, 1, 2, 3]);
    Ok((grad_volume, grad_points))
}

/// The NeuS constants of the compositing kernels (`sslcounter_kernels::composite`): the opacity
/// ratio's guard, the transmittance floor and the sigmoid argument's clamp.
#[derive(CubeLaunch, CubeType, Clone, Copy)]
struct NeusConstants {
    guard: f32,
    floor: f32,
    limit: f32,
}

impl NeusConstants {
    fn launch_arg<R: CubeRuntime>() -> NeusConstantsLaunch<R> {
        NeusConstantsLaunch::new(
            sslcounter_kernels::composite::ALPHA_GUARD,
            sslcounter_kernels::composite::TRANSMITTANCE_EPS,
            sslcounter_kernels::composite::SIGMOID_LIMIT,
        )
    }
}

/// `(phi, exp(-clamp(x)))` of `x = beta s`: the clamped sigmoid of the reference.
#[cube]
fn sigmoid(x: f32, c: &NeusConstants) -> (f32, f32) {
    let e = (-clamp(x, -c.limit, c.limit)).exp();
    (1.0 / (e + 1.0), e)
}

/// `max(keep, floor)` (burn's `clamp_min`).
#[cube]
fn floor_keep(keep: f32, c: &NeusConstants) -> f32 {
    select(keep < c.floor, c.floor, keep)
}

/// The interval value of entry `i` of a ray's `m` values at `at + q * stride`: `(v_i + v_{i+1}) /
/// 2`, or `v_{m-1}` for the last entry.
#[cube]
fn interval(values: &Tensor<f32>, at: usize, stride: usize, i: usize, m: usize) -> f32 {
    let mut v = values[at + i * stride];
    if i + 1 < m {
        v = (v + values[at + (i + 1) * stride]) * 0.5;
    }
    v
}

/// NeuS compositing, one unit per ray: `packed [K, 6 + M]` = depth, colour (3), density,
/// opacity, then the `M` weights (the layout of `ops::PACKED_HEAD`), from `t`, `sdf`,
/// `densities` `[K, M]`, `colours` `[K, M, 3]` and `beta` `[1]`.
#[cube(launch)]
fn composite_forward_kernel(
    t: &Tensor<f32>,
    sdf: &Tensor<f32>,
    colours: &Tensor<f32>,
    densities: &Tensor<f32>,
    beta: &Tensor<f32>,
    packed: &mut Tensor<f32>,
    c: &NeusConstants,
) {
    let k = ABSOLUTE_POS;
    if k >= t.shape(0) {
        terminate!();
    }
    let m = t.shape(1);
    let b = beta[0];
    let (ts, ss, cs, ds) =
        (k * t.stride(0), k * sdf.stride(0), k * colours.stride(0), k * densities.stride(0));
    let out = k * packed.stride(0);
    let ps = packed.stride(1);
    let mut depth = 0.0f32;
    let mut r = 0.0f32;
    let mut g = 0.0f32;
    let mut bl = 0.0f32;
    let mut dens = 0.0f32;
    let mut opacity = 0.0f32;
    let (first, _e) = sigmoid(sdf[ss] * b, c);
    let mut phi = first;
    // The running log-transmittance `S_i = sum_{q < i} ln(max(1 - alpha_q, floor))`.
    let mut log_t = 0.0f32;
    let mut trans = 1.0f32;
    for i in 0..m {
        let mut alpha = 0.0f32;
        let mut next = phi;
        if i + 1 < m {
            let (n, _e) = sigmoid(sdf[ss + (i + 1) * sdf.stride(1)] * b, c);
            next = n;
            alpha = clamp((phi - next + c.guard) / (phi + c.guard), 0.0f32, 1.0f32);
        }
        let w = trans * alpha;
        depth += w * interval(t, ts, t.stride(1), i, m);
        r += w * interval(colours, cs, colours.stride(1), i, m);
        g += w * interval(colours, cs + colours.stride(2), colours.stride(1), i, m);
        bl += w * interval(colours, cs + 2 * colours.stride(2), colours.stride(1), i, m);
        dens += w * interval(densities, ds, densities.stride(1), i, m);
        opacity += w;
        packed[out + (6 + i) * ps] = w;
        log_t += floor_keep(1.0 - alpha, c).ln();
        trans = log_t.exp();
        phi = next;
    }
    packed[out] = depth;
    packed[out + ps] = r;
    packed[out + 2 * ps] = g;
    packed[out + 3 * ps] = bl;
    packed[out + 4 * ps] = dens;
    packed[out + 5 * ps] = opacity;
}

/// Adds a composited value's gradient `dv = w g` to its interval's inputs (half to each end, all
/// to the last entry) at `at + q * stride` of `grad`.
#[cube]
fn spread_interval(grad: &mut Tensor<f32>, at: usize, stride: usize, i: usize, m: usize, dv: f32) {
    if i + 1 < m {
        grad[at + i * stride] += 0.5 * dv;
        grad[at + (i + 1) * stride] += 0.5 * dv;
    } else {
        grad[at + i * stride] += dv;
    }
}

/// The backward of [`composite_forward_kernel`], one unit per ray (`m`, comptime, is `M`, the
/// length of the ray's working arrays): from the packed output's gradient `grad [K, 6 + M]` to
/// `d t`, `d sdf`, `d densities` `[K, M]`, `d colours` `[K, M, 3]` (all zeroed by the caller)
/// and the ray's part of `d beta`, `dbeta [K]`. The derivatives are those of
/// `sslcounter_kernels::composite_backward` (its clamp conventions and closed forms), with the
/// suffix sum of the transmittance taken in the same reverse order.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn composite_backward_kernel(
    t: &Tensor<f32>,
    sdf: &Tensor<f32>,
    colours: &Tensor<f32>,
    densities: &Tensor<f32>,
    beta: &Tensor<f32>,
    grad: &Tensor<f32>,
    dt: &mut Tensor<f32>,
    dsdf: &mut Tensor<f32>,
    dcolours: &mut Tensor<f32>,
    ddensities: &mut Tensor<f32>,
    dbeta: &mut Tensor<f32>,
    c: &NeusConstants,
    #[comptime] m: usize,
) {
    let k = ABSOLUTE_POS;
    if k >= t.shape(0) {
        terminate!();
    }
    let b = beta[0];
    let (ts, ss, cs, ds) =
        (k * t.stride(0), k * sdf.stride(0), k * colours.stride(0), k * densities.stride(0));
    let (tq, sq, cq, cc, dq) =
        (t.stride(1), sdf.stride(1), colours.stride(1), colours.stride(2), densities.stride(1));
    let gs = k * grad.stride(0);
    let gp = grad.stride(1);
    let (g_depth, g_r, g_g, g_b) = (grad[gs], grad[gs + gp], grad[gs + 2 * gp], grad[gs + 3 * gp]);
    let (g_dens, g_opacity) = (grad[gs + 4 * gp], grad[gs + 5 * gp]);

    let mut phi = Array::<f32>::new(m);
    let mut ratio = Array::<f32>::new(m);
    let mut trans = Array::<f32>::new(m);
    let mut dw = Array::<f32>::new(m);
    let mut dphi = Array::<f32>::new(m);
    // `d S_i`, the gradient of the log-transmittance sum: `d w_i w_i`.
    let mut d_log_t = Array::<f32>::new(m);
    for j in 0..m {
        let (p, _e) = sigmoid(sdf[ss + j * sq] * b, c);
        phi[j] = p;
        dphi[j] = 0.0;
    }
    // The forward again: ratio, alpha, transmittance, weights; d w and the interval inputs'
    // gradients.
    let mut log_t = 0.0f32;
    let mut tr = 1.0f32;
    for j in 0..m {
        let mut alpha = 0.0f32;
        if j + 1 < m {
            let r = (phi[j] - phi[j + 1] + c.guard) / (phi[j] + c.guard);
            ratio[j] = r;
            alpha = clamp(r, 0.0f32, 1.0f32);
        }
        trans[j] = tr;
        let w = tr * alpha;
        let mut d = g_depth * interval(t, ts, tq, j, m);
        d += g_r * interval(colours, cs, cq, j, m);
        d += g_g * interval(colours, cs + cc, cq, j, m);
        d += g_b * interval(colours, cs + 2 * cc, cq, j, m);
        d += g_dens * interval(densities, ds, dq, j, m);
        d += g_opacity;
        d += grad[gs + (6 + j) * gp];
        dw[j] = d;
        d_log_t[j] = d * w;
        spread_interval(dt, k * dt.stride(0), dt.stride(1), j, m, w * g_depth);
        let dc = k * dcolours.stride(0);
        spread_interval(dcolours, dc, dcolours.stride(1), j, m, w * g_r);
        spread_interval(dcolours, dc + dcolours.stride(2), dcolours.stride(1), j, m, w * g_g);
        spread_interval(dcolours, dc + 2 * dcolours.stride(2), dcolours.stride(1), j, m, w * g_b);
        spread_interval(ddensities, k * ddensities.stride(0), ddensities.stride(1), j, m, w * g_dens);
        log_t += floor_keep(1.0 - alpha, c).ln();
        tr = log_t.exp();
    }
    let mut dbeta_ray = 0.0f32;
    if m >= 2 {
        // w = T alpha, T_i = exp(S_i): d alpha_q = d w_q T_q - (sum_{i > q} d w_i w_i) / keep_q.
        let mut acc = 0.0f32;
        for step in 0..m - 1 {
            let q = m - 2 - step;
            acc += d_log_t[q + 1];
            let keep = 1.0 - clamp(ratio[q], 0.0f32, 1.0f32);
            let from_t = select(keep < c.floor, 0.0f32, -acc / keep);
            dw[q] = dw[q] * trans[q] + from_t;
        }
        // alpha_q = clamp(ratio_q) -> d phi.
        for q in 0..m - 1 {
            let r = ratio[q];
            let passes = !(r < 0.0) && !(r > 1.0);
            let dr = select(passes, dw[q], 0.0f32);
            let den = phi[q] + c.guard;
            dphi[q] += dr * phi[q + 1] / (den * den);
            dphi[q + 1] -= dr / den;
        }
        // phi = sigmoid(clamp(beta s)).
        for j in 0..m {
            let s = sdf[ss + j * sq];
            let x = s * b;
            let (p, e) = sigmoid(x, c);
            let passes = !(x < -c.limit) && !(x > c.limit);
            let dx = select(passes, dphi[j] * e * p * p, 0.0f32);
            dsdf[k * dsdf.stride(0) + j * dsdf.stride(1)] = dx * b;
            dbeta_ray += dx * s;
        }
    }
    dbeta[k] = dbeta_ray;
}

/// The tensors of a compositing call: `t`, `sdf`, `densities` `[K, M]`, `colours` `[K, M, 3]`,
/// `beta` `[1]`.
pub(crate) struct CompositeTensors<R: CubeRuntime> {
    pub(crate) t: BurnTensor<Cube<R>, 2>,
    pub(crate) sdf: BurnTensor<Cube<R>, 2>,
    pub(crate) colours: BurnTensor<Cube<R>, 3>,
    pub(crate) densities: BurnTensor<Cube<R>, 2>,
    pub(crate) beta: BurnTensor<Cube<R>, 1>,
}

/// The same as contiguous device tensors.
struct CompositeArgs<R: CubeRuntime> {
    t: CubeTensor<R>,
    sdf: CubeTensor<R>,
    colours: CubeTensor<R>,
    densities: CubeTensor<R>,
    beta: CubeTensor<R>,
}

impl<R: CubeRuntime> CompositeTensors<R> {
    fn contiguous(self) -> Result<(CompositeArgs<R>, usize, usize)> {
        check_composite_shapes(&self.t, &self.sdf, &self.colours, &self.densities, &self.beta)?;
        let [k, m] = self.t.dims();
        let args = CompositeArgs {
            t: into_contiguous(primitive(self.t)),
            sdf: into_contiguous(primitive(self.sdf)),
            colours: into_contiguous(primitive(self.colours)),
            densities: into_contiguous(primitive(self.densities)),
            beta: into_contiguous(primitive(self.beta)),
        };
        Ok((args, k, m))
    }
}

/// The packed compositing output `[K, 6 + M]` (depth, colour, density, opacity, weights).
pub(crate) fn composite_forward<R: CubeRuntime>(
    inputs: CompositeTensors<R>,
) -> Result<BurnTensor<Cube<R>, 2>> {
    let (a, k, m) = inputs.contiguous()?;
    let client = a.t.client.clone();
    let packed = zeros_client(client.clone(), a.t.device.clone(), Shape::new([k, 6 + m]), DType::F32);
    if k > 0 && m > 0 {
        let (dim, count) = launch_shape(&client, k);
        composite_forward_kernel::launch::<R>(
            &client,
            count,
            dim,
            a.t.into_tensor_arg(),
            a.sdf.into_tensor_arg(),
            a.colours.into_tensor_arg(),
            a.densities.into_tensor_arg(),
            a.beta.into_tensor_arg(),
            packed.clone().into_tensor_arg(),
            NeusConstants::launch_arg::<R>(),
        );
    }
    Ok(tensor(packed))
}

/// The gradients of a compositing call's inputs, in the order of [`CompositeTensors`].
pub(crate) type CompositeGradTensors<R> = (
    BurnTensor<Cube<R>, 2>,
    BurnTensor<Cube<R>, 2>,
    BurnTensor<Cube<R>, 3>,
    BurnTensor<Cube<R>, 2>,
    BurnTensor<Cube<R>, 1>,
);

/// The backward of [`composite_forward`] from the packed output's gradient `grad [K, 6 + M]`:
/// `(d t, d sdf, d colours, d densities, d beta)`.
pub(crate) fn composite_backward<R: CubeRuntime>(
    inputs: CompositeTensors<R>,
    grad: BurnTensor<Cube<R>, 2>,
) -> Result<CompositeGradTensors<R>> {
    let (a, k, m) = inputs.contiguous()?;
    let client = a.t.client.clone();
    let device = a.t.device.clone();
    let zeros = |shape: Shape| zeros_client(client.clone(), device.clone(), shape, DType::F32);
    let (dt, dsdf, dcolours, ddensities) = (
        zeros(Shape::new([k, m])),
        zeros(Shape::new([k, m])),
        zeros(Shape::new([k, m, 3])),
        zeros(Shape::new([k, m])),
    );
    let dbeta = zeros(Shape::new([k]));
    if k > 0 && m > 0 {
        let (dim, count) = launch_shape(&client, k);
        composite_backward_kernel::launch::<R>(
            &client,
            count,
            dim,
            a.t.into_tensor_arg(),
            a.sdf.into_tensor_arg(),
            a.colours.into_tensor_arg(),
            a.densities.into_tensor_arg(),
            a.beta.into_tensor_arg(),
            into_contiguous(primitive(grad)).into_tensor_arg(),
            dt.clone().into_tensor_arg(),
            dsdf.clone().into_tensor_arg(),
            dcolours.clone().into_tensor_arg(),
            ddensities.clone().into_tensor_arg(),
            dbeta.clone().into_tensor_arg(),
            NeusConstants::launch_arg::<R>(),
            m,
        );
    }
    let dbeta = tensor::<Cube<R>, 1>(dbeta).sum();
    Ok((tensor(dt), tensor(dsdf), tensor(dcolours), tensor(ddensities), dbeta))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::ops::RenderOps;
    use crate::trilinear::trilinear_gather;
    use burn::backend::wgpu::{WgpuDevice, WgpuRuntime};
    use burn::backend::{Autodiff, NdArray, Wgpu};

    type Host = NdArray<f32>;

    /// The default wgpu device if one works (burn panics without an adapter). A missing adapter
    /// fails under `SSLCOUNTER_REQUIRE_WGPU=1` (CI, with lavapipe) and skips elsewhere.
    fn device() -> Option<WgpuDevice> {
        let device = WgpuDevice::default();
        let probe = device.clone();
        let works = std::panic::catch_unwind(move || {
            BurnTensor::<Wgpu, 1>::ones([4], &probe).sum().into_scalar() == 4.0
        });
        if works.unwrap_or(false) {
            return Some(device);
        }
        let required = std::env::var("SSLCOUNTER_REQUIRE_WGPU").is_ok_and(|v| v == "1");
        assert!(!required, "SSLCOUNTER_REQUIRE_WGPU=1 but wgpu found no usable adapter");
        eprintln!("*** SKIPPED the wgpu kernel tests: no usable wgpu adapter ***");
        None
    }

    /// Deterministic values in `[lo, hi)`.
    fn values(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                lo + (hi - lo) * ((state >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect()
    }

    fn on<B: burn::tensor::backend::Backend, const D: usize>(
        data: &[f32],
        shape: [usize; D],
        device: &B::Device,
    ) -> BurnTensor<B, D> {
        BurnTensor::from_data(burn::tensor::TensorData::new(data.to_vec(), shape), device)
    }

    fn host<B: burn::tensor::backend::Backend, const D: usize>(t: BurnTensor<B, D>) -> Vec<f32> {
        t.into_data().convert::<f32>().to_vec().unwrap()
    }

    /// Max absolute difference over max absolute value (floored at 1).
    fn rel_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        let scale = a.iter().chain(b).fold(1.0f32, |m, v| m.max(v.abs()));
        a.iter().zip(b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs())) / scale
    }

    /// Shapes `[B, C, Z, Y, X]` with `N` points: a volume, a map viewed as a one-cell-high
    /// volume (the lifting's case), a batch of two with single-cell x.
    const CASES: [([usize; 5], usize); 3] =
        [([1, 5, 3, 4, 6], 300), ([3, 4, 1, 7, 9], 200), ([2, 3, 2, 5, 1], 100)];

    /// Points over `[-1.2, 1.2)` (some outside the box), one NaN coordinate.
    fn points(b: usize, n: usize, seed: u64) -> Vec<f32> {
        let mut p = values(b * n * 3, seed, -1.2, 1.2);
        p[4] = f32::NAN;
        p
    }

    #[test]
    fn the_kernels_equal_the_cpu_kernel_forward_and_backward() {
        let Some(device) = device() else { return };
        let native = has_float_atomic_add(&WgpuRuntime::client(&device));
        eprintln!("wgpu native f32 atomic add: {native}");
        for (case, (shape, n)) in CASES.into_iter().enumerate() {
            let [b, c, z, y, x] = shape;
            let volume = values(b * c * z * y * x, 10 + case as u64, -1.0, 1.0);
            let pts = points(b, n, 20 + case as u64);
            let grad = values(b * n * c, 30 + case as u64, -1.0, 1.0);
            let cpu = Default::default();
            let want =
                host(Host::trilinear_lookup(on(&volume, shape, &cpu), on(&pts, [b, n, 3], &cpu)).unwrap());
            let got = host(
                trilinear_forward::<WgpuRuntime>(on(&volume, shape, &device), on(&pts, [b, n, 3], &device))
                    .unwrap(),
            );
            assert!(
                rel_diff(&want, &got) < 1e-6,
                "case {case}: forward differs by {}",
                rel_diff(&want, &got)
            );
            let (want_v, want_p) = Host::trilinear_lookup_backward(
                on(&volume, shape, &cpu),
                on(&pts, [b, n, 3], &cpu),
                on(&grad, [b, n, c], &cpu),
                true,
            )
            .unwrap();
            let (want_v, want_p) = (host(want_v), host(want_p.unwrap()));
            // The compare-and-swap loop everywhere, the native add where the device has it.
            for atomic in [false, native].into_iter().collect::<std::collections::BTreeSet<_>>() {
                let (got_v, got_p) = backward_with::<WgpuRuntime>(
                    on(&volume, shape, &device),
                    on(&pts, [b, n, 3], &device),
                    on(&grad, [b, n, c], &device),
                    true,
                    atomic,
                )
                .unwrap();
                let (dv, dp) = (rel_diff(&want_v, &host(got_v)), rel_diff(&want_p, &host(got_p.unwrap())));
                assert!(dv < 1e-5 && dp < 1e-5, "case {case}, native {atomic}: d volume {dv}, d points {dp}");
            }
        }
    }

    #[test]
    fn autodiff_runs_the_kernels_as_one_node_with_the_references_gradients() {
        let Some(device) = device() else { return };
        type Ad = Autodiff<Wgpu>;
        const { assert!(<Ad as RenderOps>::DEVICE_TRILINEAR) };
        let (shape, n) = CASES[0];
        let [b, c, z, y, x] = shape;
        let volume = values(b * c * z * y * x, 40, -1.0, 1.0);
        // Inside the box, where the reference is differentiable in the points too.
        let pts = values(b * n * 3, 41, -0.9, 0.9);
        let weights = values(b * n * c, 42, -1.0, 1.0);
        let run = |fused: bool| {
            let v = on::<Ad, 5>(&volume, shape, &device).require_grad();
            let p = on::<Ad, 3>(&pts, [b, n, 3], &device).require_grad();
            let out = if fused {
                Ad::trilinear_lookup(v.clone(), p.clone())
            } else {
                trilinear_gather(v.clone(), p.clone())
            };
            let out = out.unwrap();
            let loss = (out.clone() * on::<Ad, 3>(&weights, [b, n, c], &device)).sum();
            let grads = loss.backward();
            (host(out), host(v.grad(&grads).unwrap()), host(p.grad(&grads).unwrap()))
        };
        let (fused, reference) = (run(true), run(false));
        assert!(rel_diff(&fused.0, &reference.0) < 1e-5);
        assert!(rel_diff(&fused.1, &reference.1) < 1e-5);
        assert!(rel_diff(&fused.2, &reference.2) < 1e-4);
    }

    /// `t`, `sdf`, `colours`, `densities` of `k` rays of `m` samples: increasing distances, an
    /// SDF that falls through zero with noise (so some opacity ratios clamp), values in `[0, 1)`.
    fn composite_inputs(k: usize, m: usize, seed: u64) -> [Vec<f32>; 4] {
        let jitter = values(k * m, seed, 0.0, 0.05);
        let noise = values(k * m, seed + 1, -0.15, 0.15);
        let t: Vec<f32> = (0..k * m).map(|i| 1.0 + (i % m) as f32 * 0.06 + jitter[i]).collect();
        let sdf: Vec<f32> = (0..k * m).map(|i| 0.5 - (i % m) as f32 / m as f32 + noise[i]).collect();
        [t, sdf, values(k * m * 3, seed + 2, 0.0, 1.0), values(k * m, seed + 3, 0.0, 1.0)]
    }

    #[test]
    fn the_compositing_kernels_equal_the_cpu_kernel_forward_and_backward() {
        let Some(device) = device() else { return };
        let cpu = Default::default();
        // M = 1 and 2 (the edge cases of the opacity), 32; beta sharp enough to saturate some
        // sigmoids at 300.
        for (case, (k, m, beta)) in
            [(5, 1, 20.0f32), (7, 2, 20.0), (300, 32, 20.0), (64, 32, 300.0)].into_iter().enumerate()
        {
            let [t, sdf, col, dens] = composite_inputs(k, m, 50 + case as u64);
            let grad = values(k * (6 + m), 60 + case as u64, -1.0, 1.0);
            let host_args = || {
                (
                    on::<Host, 2>(&t, [k, m], &cpu),
                    on::<Host, 2>(&sdf, [k, m], &cpu),
                    on::<Host, 3>(&col, [k, m, 3], &cpu),
                    on::<Host, 2>(&dens, [k, m], &cpu),
                    on::<Host, 1>(&[beta], [1], &cpu),
                )
            };
            let gpu_args = || CompositeTensors::<WgpuRuntime> {
                t: on(&t, [k, m], &device),
                sdf: on(&sdf, [k, m], &device),
                colours: on(&col, [k, m, 3], &device),
                densities: on(&dens, [k, m], &device),
                beta: on(&[beta], [1], &device),
            };
            let (ht, hs, hc, hd, hb) = host_args();
            let want = host(Host::neus_composite_packed(ht, hs, hc, hd, hb).unwrap());
            let got = host(composite_forward(gpu_args()).unwrap());
            let d = rel_diff(&want, &got);
            assert!(d < 1e-5, "case {case}: packed output differs by {d}");
            let (ht, hs, hc, hd, hb) = host_args();
            let want = Host::neus_composite_packed_backward(ht, hs, hc, hd, hb, on(&grad, [k, 6 + m], &cpu))
                .unwrap();
            let got = composite_backward(gpu_args(), on(&grad, [k, 6 + m], &device)).unwrap();
            let pairs = [
                ("t", host(want.0), host(got.0)),
                ("sdf", host(want.1), host(got.1)),
                ("colours", host(want.2), host(got.2)),
                ("densities", host(want.3), host(got.3)),
                ("beta", host(want.4), host(got.4)),
            ];
            for (name, w, g) in pairs {
                let d = rel_diff(&w, &g);
                assert!(d < 1e-4, "case {case}: d {name} differs by {d}");
            }
        }
    }

    #[test]
    fn autodiff_composites_on_the_device_with_the_references_gradients() {
        let Some(device) = device() else { return };
        type Ad = Autodiff<Wgpu>;
        const { assert!(<Ad as RenderOps>::DEVICE_COMPOSITE) };
        let (k, m) = (40, 16);
        let [t, sdf, col, dens] = composite_inputs(k, m, 70);
        let weights = values(k * (6 + m), 71, -1.0, 1.0);
        let run = |fused: bool| {
            let sdf_t = on::<Ad, 2>(&sdf, [k, m], &device).require_grad();
            let col_t = on::<Ad, 3>(&col, [k, m, 3], &device).require_grad();
            let dens_t = on::<Ad, 2>(&dens, [k, m], &device).require_grad();
            let beta_t = on::<Ad, 1>(&[20.0], [1], &device).require_grad();
            let args = (
                on::<Ad, 2>(&t, [k, m], &device),
                sdf_t.clone(),
                col_t.clone(),
                dens_t.clone(),
                beta_t.clone(),
            );
            let out = if fused {
                Ad::neus_composite(args.0, args.1, args.2, args.3, args.4)
            } else {
                crate::composite::composite_reference(args.0, args.1, args.2, args.3, args.4)
            }
            .unwrap();
            let packed = BurnTensor::cat(
                vec![
                    out.depth.unsqueeze_dim(1),
                    out.colour,
                    out.density.unsqueeze_dim(1),
                    out.opacity.unsqueeze_dim(1),
                    out.weights,
                ],
                1,
            );
            let loss = (packed.clone() * on::<Ad, 2>(&weights, [k, 6 + m], &device)).sum();
            let grads = loss.backward();
            let g = |x: BurnTensor<Ad, 2>| host(x.grad(&grads).unwrap());
            [
                host(packed),
                g(sdf_t),
                host(col_t.grad(&grads).unwrap()),
                g(dens_t),
                host(beta_t.grad(&grads).unwrap()),
            ]
        };
        let (fused, reference) = (run(true), run(false));
        for (i, name) in ["outputs", "d sdf", "d colours", "d densities", "d beta"].iter().enumerate() {
            let d = rel_diff(&fused[i], &reference[i]);
            assert!(d < 1e-3, "{name} differs from the reference by {d}");
        }
    }
}
