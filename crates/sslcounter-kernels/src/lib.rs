//! Fused CPU kernels of the SSLCounter renderer, forward and backward, over plain contiguous
//! `&[f32]` slices: no tensor library, no backend.
//!
//! # What
//! - [`trilinear`]: trilinear sampling of a feature volume at normalised points
//!   ([`trilinear_forward`], [`trilinear_backward`]), the semantics of
//!   `sslcounter_render::trilinear::trilinear_gather`.
//! - [`composite`]: NeuS compositing along rays ([`composite_forward`], [`composite_backward`]),
//!   the semantics of `sslcounter_render::composite::composite_reference`.
//! - [`fields`]: the decoder's field network (positional encodings, trunk, heads) over blocks of
//!   points ([`fields_forward`], [`fields_backward`]; [`fields_forward_saved`] and
//!   [`fields_backward_saved`] keep the forward's intermediates instead of recomputing them), the
//!   semantics of
//!   `sslcounter_render::fields::field_network_reference`.
//! - [`lifting`]: one pyramid level of the lifting (bilinear samples of every view, masked mean
//!   and variance over the views, the empty feature where none sees a voxel; [`lift_forward`],
//!   [`lift_backward`]), the semantics of `sslcounter_render::lifting::lift_views_reference`;
//!   and every level at once into one channels-first output ([`lift_pyramid_forward`],
//!   [`lift_pyramid_backward`]), the semantics of `sslcounter_render::lifting::lift_pyramid_reference`.
//! - [`columns`]: the column matrix of a 2D convolution (im2col, [`columns_forward`]) and its
//!   adjoint (col2im, [`columns_backward`]), the semantics of
//!   `sslcounter_render::columns::conv_columns_reference`; the model's convolutions multiply it
//!   with their weights.
//!
//! Why hand-written: with burn's CPU backends each of these is a long chain of small tensor
//! operations (the trilinear lookup alone is 8 row selects, the weight products and sums, each
//! with its own allocation and autodiff node; compositing is a dozen ops plus a cumulative sum),
//! and no crate provides them fused for burn. Here each kernel reads its inputs once per point
//! or ray and keeps the intermediates in registers or small per-ray buffers.
//! `sslcounter-render`'s `RenderOps` wraps both as burn operations (one autodiff node each, with
//! these backward passes) on the CPU backends.
//!
//! # Layouts (all row-major, contiguous)
//! | kernel | argument | shape |
//! | --- | --- | --- |
//! | trilinear | `volume` | `[Z, Y, X, C]`, channels last ([`VolumeShape`]) |
//! | | `points` | `[N, 3]`, normalised `(x, y, z)` (box faces at `-1`, `+1`) |
//! | | output / `grad_out` | `[N, C]` |
//! | | `d volume`, `d points` | `[Z, Y, X, C]`, `[N, 3]` |
//! | composite | `sdf`, `t`, `density` | `[K, M]` |
//! | | `colour` | `[K, M, 3]` |
//! | | `beta` | a scalar |
//! | | outputs | depth `[K]`, colour `[K, 3]`, density `[K]`, opacity `[K]`, weights `[K, M]` |
//! | lifting | `features` (per level) | `[V, H_l, W_l, F]`, channels last |
//! | | `points`, `mask` (per level) | `[V, N, 3]`, `[V, N]` |
//! | | output / `grad_out`, one level | `[N, 2 F]` |
//! | | output / `grad_out`, pyramid | `[sum_l 2 F_l, N]`, channels first |
//!
//! The reference's volume is `[B, C, Z, Y, X]` and its points `[B, N, 3]`: a caller permutes the
//! volume to channels last and runs one call per batch entry (folding the batch into `Z` would
//! interpolate across entries).
//!
//! # Determinism
//! Every result is a function of the inputs alone: two runs give the same bits, and so do runs
//! under any number of rayon threads (the tests compare pools of 1, 2 and 3 threads). Work is
//! split into chunks of fixed sizes ([`trilinear::POINTS_PER_CHUNK`],
//! [`trilinear::ROWS_PER_TASK`], [`composite::RAYS_PER_CHUNK`], [`fields::POINTS_PER_BLOCK`],
//! [`lifting::POINTS_PER_CHUNK`])
//! that never depend on the number of threads, and no sum's order depends on the scheduling:
//! - per-point and per-ray outputs are computed independently, each in a fixed order;
//! - the trilinear volume gradient, where many points add into one voxel, is computed by owner
//!   rows rather than by scattering: points are sorted (by a unique key) by the `(z, y)` row of
//!   their lower corner, and every gradient row sums the contributions of the point rows that
//!   reach it in a fixed order (see [`trilinear_backward`]). This needs no per-thread copy of
//!   the volume gradient;
//! - the lifting's map gradient is scattered by work items of a fixed number of voxels
//!   ([`lifting::SCATTER_POINTS`], or more for large maps, a function of the shape alone) into
//!   map-sized buffers of their own (the maps are small against the voxels that sample them),
//!   summed in item order;
//! - the convolution columns' input gradient is owned by input planes (`(b, c)`), each summed in
//!   tap order;
//! - the field network's parameter gradient is accumulated per block of points and the blocks'
//!   gradients are summed in block order;
//! - `d beta` is summed in f64 ray by ray within each chunk of [`composite::RAYS_PER_CHUNK`]
//!   rays, and then over the chunks in order.
//!
//! # Numerics and parity with the burn reference
//! The kernels compute in f32 with the reference's elementwise operation order and the same
//! scalar constants (converted to f32 as burn converts them), so elementwise intermediates are
//! meant to agree with burn bit for bit (not yet checked on burn tensors); sums (burn's
//! `sum_dim`, `cumsum` and `select_assign`, the kernels' sequential, fixed-lane, owner-row or
//! per-item sums) and the gradients (closed forms here, a chain of elementary backward steps in burn)
//! agree to rounding only. The unit tests compare the forward passes with an f64 transcription
//! of the reference and the backward passes with finite differences of it.
//!
//! Points where the reference's behaviour needed a decision, and what the kernels do:
//! - **Clamp gradients.** burn 0.21's `clamp` under autodiff is `clamp_min(clamp_max(x))`, each a
//!   `mask_fill` of a strict comparison: the gradient passes on the boundary itself and is 0
//!   strictly outside. The kernels use the same convention for every clamp (trilinear index,
//!   sigmoid argument, opacity ratio, transmittance floor).
//! - **Trilinear at kinks.** At a voxel centre (`frac = 0`) the point gradient is the derivative
//!   towards the upper neighbour (as `floor` gives); on the lower clamp boundary (`pos = 0`
//!   exactly) it is the inside derivative; on the upper one (`pos = n - 1`) it is 0, because
//!   both corners are the last cell.
//! - **Trilinear NaN and infinities.** A NaN coordinate reads index 0 along that axis (the
//!   reference's `mask_fill(is_nan, 0)` before the clamp, on the continuous index, so index 0,
//!   not the box centre) with zero gradient; `+-inf` clamp to the border with zero gradient.
//! - **Single-cell axes.** An axis of one cell contributes one corner of weight 1 and the
//!   coordinate is ignored (zero gradient), as the reference's `axis_terms` does; its missing
//!   weight is an exact 1 in the products.
//! - **Trilinear upper border, volume gradient.** At `pos = n - 1` the reference adds two terms
//!   into the last cell, weights 1 and 0. Along x the kernel does the same; along y and z it
//!   drops the weight-0 term, which changes nothing unless `grad_out` holds infinities (the
//!   reference's `inf * 0` is NaN there).
//! - **The last sample of a ray.** The reference keeps `[K, M]` layouts with the last alpha and
//!   weight padded to 0, and the last interval value is the last sample's own value (times the
//!   weight 0). The kernels match this: `weights[.., M - 1] == 0`, and the last sample's colour,
//!   density and `t` get gradient only through the mean of the last interval (plus `0 * g`).
//! - **`M = 1`.** Zero opacity, outputs `0 * value`, no gradient into the SDF or `beta` (the
//!   reference returns `zeros_like`). **`M = 0`** (which the reference's samplers never make):
//!   accepted, all outputs 0 and weights empty.
//! - **NaN in the SDF or `beta`.** It propagates (NaN outputs), as under burn's autodiff, whose
//!   mask-based clamps keep NaN; burn-ndarray's plain (non-autodiff) SIMD clamp may map NaN to a
//!   bound instead.
//! - **`beta`.** The kernels take `beta` itself, as the reference's `composite` does (a `[1]`
//!   tensor computed by `Sharpness::beta() = clamp(exp(10 v), min, max)`); chaining `d beta` to
//!   `v` is the caller's.
//! - **`d t`.** Returned as well (through the interval midpoints of the depth), although the
//!   reference's sample distances usually do not require a gradient.
//!
//! Everything is safe Rust except one function: the field network's matrix products call the
//! `gemm` crate (runtime-dispatched SIMD kernels, the ones burn-flex uses), whose entry point
//! takes raw pointers; `fields::matmul` checks every extent before that call. `unsafe` is denied
//! everywhere else. The other inner loops are written over slices so that they auto-vectorise
//! (channel loops, the fixed-lane dot product, elementwise passes along a ray).

#![deny(unsafe_code)]

pub mod columns;
pub mod composite;
pub mod error;
pub mod fields;
pub mod lifting;
pub mod trilinear;

pub use columns::{columns_backward, columns_forward, conv_out_len, ColumnsShape};
pub use composite::{
    composite_backward, composite_forward, CompositeGrads, CompositeInputs, CompositeOutputGrads, Composited,
};
pub use error::{KernelError, Result};
pub use fields::{
    fields_backward, fields_backward_saved, fields_forward, fields_forward_saved, FieldActivations,
    FieldGrads, FieldInputs, FieldNetShape, HeadShape,
};
pub use lifting::{
    lift_backward, lift_forward, lift_pyramid_backward, lift_pyramid_forward, LiftGrads, LiftInputs,
    LiftLevel, LiftShape,
};
pub use trilinear::{trilinear_backward, trilinear_forward, TrilinearGrads, VolumeShape};
