//! The decoder's field network fused: positional encodings, the shared trunk and the heads of
//! `sslcounter_model::fields`, forward and backward, over blocks of points.
//!
//! One call evaluates, for `N` points,
//!
//! ```text
//! x0   = [PE_L(p), f]                               [N, 3 + 6 L + C]
//! h    = relu(... relu(x0 W_1 + b_1) ... W_T + b_T)  [N, W]      (T trunk layers; h = x0 if T = 0)
//! head = relu(... relu(in W'_1 + b'_1) ...) W'_o + b'_o,  in = h or [h, PE_Ld(d)]
//! out  = [head_1, head_2, ...]                      [N, sum of the heads' outputs]
//! ```
//!
//! with the heads' raw (pre-activation) outputs; the caller applies the SDF's plane term, the
//! density's softplus and the colour's sigmoid to its columns. `PE_L(x) = [x, sin(2^k pi x),
//! cos(2^k pi x)]`, `k = 0 .. L - 1`, each block 3 wide, frequency-major (the layout of
//! `sslcounter_render::fields::positional_encoding`); `L = 0` is `x` itself.
//!
//! **Parameters** are one flat `&[f32]`: every trunk layer, then every head's layers in order,
//! each layer its weight `[inputs, outputs]` row-major (burn's `Linear` layout) followed by its
//! bias `[outputs]` ([`FieldNetShape::param_count`]).
//!
//! **How.** Points are processed in blocks of [`POINTS_PER_BLOCK`], in parallel with rayon; within
//! a block each layer is one matrix product (the `gemm` crate, which picks AVX2 / AVX-512 / NEON
//! at run time, single-threaded per block) followed by a pass that adds the bias and applies the
//! ReLU. The backward reads a block's forward intermediates, kept by [`fields_forward_saved`]
//! ([`fields_backward_saved`]) or recomputed from the inputs ([`fields_backward`]: a third more
//! products, no memory held between the passes), then runs the chain rule layer by layer with
//! two products per layer (`d W += in^T d`, `d in = d W^T`). Why not burn's own ops: each layer there is a product, a broadcast bias add
//! and a ReLU, each an allocation and an autodiff node, and the encodings are a dozen more;
//! their backward copies transposed operands (see `docs/performance.md`).
//!
//! **Determinism.** Blocks have a fixed size; each block's parameter gradient is accumulated
//! separately and the blocks' gradients are summed in block order, so results do not depend on
//! the number of threads. `gemm` is called with `Parallelism::None` (one thread per product).

use rayon::prelude::*;

use crate::error::{check_len, KernelError, Result};

/// Points per block (and per parallel task). Fixed: the sum order of the parameter gradients
/// depends on it, never on the thread count.
pub const POINTS_PER_BLOCK: usize = 1024;

/// Width of the positional encoding of a 3-vector with `levels` octaves: `3 + 6 L`.
pub const fn encoded_width(levels: usize) -> usize {
    3 + 6 * levels
}

/// One head of the field network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HeadShape {
    /// Widths of the hidden ReLU layers, in order (empty: the output layer reads the input).
    pub hidden: Vec<usize>,
    /// Width of the output layer (no activation).
    pub outputs: usize,
    /// Whether the head's input is `[h, PE(d)]` (the colour head) rather than `h`.
    pub direction: bool,
}

/// The sizes of a field network (see the module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldNetShape {
    /// Octaves `L` of the position encoding.
    pub position_levels: usize,
    /// Octaves `L_d` of the direction encoding (used by heads with `direction`).
    pub direction_levels: usize,
    /// Channels `C` of the per-point features.
    pub feature_channels: usize,
    /// Output widths of the trunk's ReLU layers, in order.
    pub trunk: Vec<usize>,
    /// The heads, in the order of their output columns.
    pub heads: Vec<HeadShape>,
}

/// A layer's place in the flat parameters.
#[derive(Debug, Clone, Copy)]
struct Layer {
    inputs: usize,
    outputs: usize,
    /// Offset of the weight `[inputs, outputs]`; the bias follows it.
    offset: usize,
    relu: bool,
}

impl Layer {
    fn weight<'a>(&self, params: &'a [f32]) -> &'a [f32] {
        &params[self.offset..self.offset + self.inputs * self.outputs]
    }

    fn bias<'a>(&self, params: &'a [f32]) -> &'a [f32] {
        let start = self.offset + self.inputs * self.outputs;
        &params[start..start + self.outputs]
    }

    fn len(&self) -> usize {
        self.inputs * self.outputs + self.outputs
    }
}

/// The trunk's layers and every head's, with their parameter offsets.
#[derive(Debug)]
struct Plan {
    trunk: Vec<Layer>,
    heads: Vec<Vec<Layer>>,
    params: usize,
}

impl FieldNetShape {
    /// Width of the trunk's input, `3 + 6 L + C`.
    pub fn trunk_input(&self) -> usize {
        encoded_width(self.position_levels) + self.feature_channels
    }

    /// Width of the trunk's output `h`.
    pub fn trunk_output(&self) -> usize {
        self.trunk.last().copied().unwrap_or_else(|| self.trunk_input())
    }

    fn head_input(&self, head: &HeadShape) -> usize {
        self.trunk_output() + if head.direction { encoded_width(self.direction_levels) } else { 0 }
    }

    /// Columns of the output: the heads' output widths summed.
    pub fn outputs(&self) -> usize {
        self.heads.iter().map(|h| h.outputs).sum()
    }

    /// Whether some head reads the directions.
    pub fn needs_directions(&self) -> bool {
        self.heads.iter().any(|h| h.direction)
    }

    /// Columns per point that [`fields_forward_saved`] keeps (4 bytes each): the trunk's input,
    /// every layer's output, and the input of each head that reads the direction.
    pub fn activation_columns(&self) -> usize {
        let heads: usize = self
            .heads
            .iter()
            .map(|h| {
                h.hidden.iter().sum::<usize>() + h.outputs + if h.direction { self.head_input(h) } else { 0 }
            })
            .sum();
        self.trunk_input() + self.trunk.iter().sum::<usize>() + heads
    }

    /// Length of the flat parameter slice.
    pub fn param_count(&self) -> usize {
        self.plan().params
    }

    fn plan(&self) -> Plan {
        let mut offset = 0;
        let mut layer = |inputs: usize, outputs: usize, relu: bool| {
            let l = Layer { inputs, outputs, offset, relu };
            offset += l.len();
            l
        };
        let mut width = self.trunk_input();
        let mut trunk = Vec::with_capacity(self.trunk.len());
        for &w in &self.trunk {
            trunk.push(layer(width, w, true));
            width = w;
        }
        let mut heads = Vec::with_capacity(self.heads.len());
        for head in &self.heads {
            let mut width = self.head_input(head);
            let mut layers = Vec::with_capacity(head.hidden.len() + 1);
            for &w in &head.hidden {
                layers.push(layer(width, w, true));
                width = w;
            }
            layers.push(layer(width, head.outputs, false));
            heads.push(layers);
        }
        Plan { trunk, heads, params: offset }
    }
}

/// The inputs of a call; all row-major.
#[derive(Debug, Clone, Copy)]
pub struct FieldInputs<'a> {
    /// Points `[N, 3]` (normalised box coordinates).
    pub points: &'a [f32],
    /// Features `[N, C]`.
    pub features: &'a [f32],
    /// Unit directions `[N, 3]`; required when a head reads them, ignored otherwise.
    pub directions: Option<&'a [f32]>,
    /// The flat parameters ([`FieldNetShape::param_count`] values).
    pub params: &'a [f32],
}

/// Gradients of a call's inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldGrads {
    /// `d params`, the flat layout of the parameters.
    pub params: Vec<f32>,
    /// `d features` `[N, C]`.
    pub features: Vec<f32>,
    /// `d points` `[N, 3]` (through the position encoding), when asked for.
    pub points: Option<Vec<f32>>,
    /// `d directions` `[N, 3]` (through the direction encoding), when asked for and read.
    pub directions: Option<Vec<f32>>,
}

impl FieldInputs<'_> {
    /// Checks the lengths against `shape`; returns `N`.
    fn points_for(&self, shape: &FieldNetShape) -> Result<usize> {
        let n = self.points.len() / 3;
        check_len("points", self.points.len(), 3 * n, || format!("[N={n}, 3]"))?;
        let c = shape.feature_channels;
        check_len("features", self.features.len(), n * c, || format!("[N={n}, C={c}]"))?;
        check_len("params", self.params.len(), shape.param_count(), || "the field network's layers".into())?;
        if shape.needs_directions() {
            let d = self.directions.ok_or(KernelError::Invalid {
                what: "directions",
                detail: "a head reads the view direction but none was given".into(),
            })?;
            check_len("directions", d.len(), 3 * n, || format!("[N={n}, 3]"))?;
        }
        if shape.heads.is_empty() {
            return Err(KernelError::Invalid {
                what: "heads",
                detail: "a field network needs a head".into(),
            });
        }
        Ok(n)
    }
}

/// The positional encoding's frequencies `2^k pi`, `k = 0 .. L - 1`, as f32 (each f64 value
/// converted once; `sslcounter_render::fields::positional_encoding` uses the same).
pub fn frequencies(levels: usize) -> Vec<f32> {
    (0..levels).map(|k| (2.0f64.powi(k as i32) * std::f64::consts::PI) as f32).collect()
}

/// `sin` and `cos` of `x f_k` for every frequency `f_k = 2^k f_0` of `freqs`, written to
/// `sin[3 k]` and `cos[3 k]` (stride 3: one coordinate of an encoding block).
///
/// `f_k` is `f_0` times a power of two, so the f32 product `x f_k` is exactly `2^k` times the
/// f32 product `x f_0` whenever that product is a normal number (no rounding but the first
/// product's); one f64 `sin` and `cos` of that angle and the double-angle recurrence in f64 then
/// give every octave with an absolute error of about `2^k` f64 roundings (below 1e-13 for the 8
/// octaves tested) before the rounding to f32: the values of an f32 `sin` and `cos` of each
/// product to within one unit in the last place, with 2 calls per coordinate instead of `2 L`
/// (a fifth of them at the model's 6 + 4 octaves; they were 13 % of the decoder step: `perf
/// record` of `benches/decoder_step.rs`, flex, 2026-12-25). A coordinate whose top product
/// overflows falls back to f32 `sin` and `cos` of each product (NaN, as before). Hand-written
/// because the recurrence, not a faster `sin`, is what saves the calls.
fn octaves(x: f32, freqs: &[f32], sin: &mut [f32], cos: &mut [f32]) {
    let (Some(&f0), Some(&top)) = (freqs.first(), freqs.last()) else { return };
    debug_assert!(freqs.iter().enumerate().all(|(k, &f)| f == f0 * (1u64 << k) as f32));
    if !(x * top).is_finite() {
        for (k, &f) in freqs.iter().enumerate() {
            sin[3 * k] = (x * f).sin();
            cos[3 * k] = (x * f).cos();
        }
        return;
    }
    let (mut s, mut c) = f64::from(x * f0).sin_cos();
    for k in 0..freqs.len() {
        sin[3 * k] = s as f32;
        cos[3 * k] = c as f32;
        (s, c) = (2.0 * s * c, (c - s) * (c + s));
    }
}

/// Writes `PE(x)` of each row of `x [R, 3]` into columns `at .. at + 3 + 6 L` of `out [R, stride]`.
fn encode(x: &[f32], freqs: &[f32], out: &mut [f32], stride: usize, at: usize) {
    let l = freqs.len();
    for (row, p) in out.chunks_exact_mut(stride).zip(x.chunks_exact(3)) {
        let row = &mut row[at..at + encoded_width(l)];
        row[..3].copy_from_slice(p);
        if l == 0 {
            continue;
        }
        let (sin, cos) = row[3..].split_at_mut(3 * l);
        for d in 0..3 {
            octaves(p[d], freqs, &mut sin[d..], &mut cos[d..]);
        }
    }
}

/// Adds to `dx [R, 3]` the gradient through `PE` of `g`, columns `at .. at + 3 + 6 L` of
/// `[R, stride]`.
fn encode_backward(x: &[f32], freqs: &[f32], g: &[f32], stride: usize, at: usize, dx: &mut [f32]) {
    let l = freqs.len();
    let (mut sin, mut cos) = (vec![0.0f32; 3 * l], vec![0.0f32; 3 * l]);
    for ((out, p), row) in dx.chunks_exact_mut(3).zip(x.chunks_exact(3)).zip(g.chunks_exact(stride)) {
        let row = &row[at..];
        for d in 0..3 {
            if l > 0 {
                octaves(p[d], freqs, &mut sin[d..], &mut cos[d..]);
            }
            let mut acc = row[d];
            for (k, &f) in freqs.iter().enumerate() {
                acc +=
                    (row[3 + 3 * k + d] * cos[3 * k + d] - row[3 + 3 * l + 3 * k + d] * sin[3 * k + d]) * f;
            }
            out[d] += acc;
        }
    }
}

/// `c [m, n] (+)= a [m, k] b [k, n]`, each operand given by its slice and (row, column)
/// strides in elements; `accumulate` adds to `c`, else overwrites it.
///
/// The one place this crate calls into `unsafe` code: `gemm::gemm` takes raw pointers. Every
/// element it reads or writes lies inside the slices, which is checked here before the call.
#[allow(unsafe_code, clippy::too_many_arguments)]
fn matmul(
    c: &mut [f32],
    [m, n, k]: [usize; 3],
    a: (&[f32], usize, usize),
    b: (&[f32], usize, usize),
    accumulate: bool,
) {
    let (a, a_rs, a_cs) = a;
    let (b, b_rs, b_cs) = b;
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.0);
        }
        return;
    }
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    assert!(c.len() >= m * n, "matmul: output too short");
    assert!(a.len() > last(m, k, a_rs, a_cs), "matmul: lhs too short");
    assert!(b.len() > last(k, n, b_rs, b_cs), "matmul: rhs too short");
    // SAFETY: the asserts above bound every index gemm forms (row i < m, column j < n, inner
    // index l < k with the given strides) inside the three slices; `c` is borrowed mutably and
    // does not alias `a` or `b` (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `y = act(x W + b)` for `rows` rows of `x [rows, layer.inputs]`; `y [rows, layer.outputs]`.
fn dense(layer: &Layer, params: &[f32], x: &[f32], rows: usize, y: &mut [f32]) {
    let (i, o) = (layer.inputs, layer.outputs);
    matmul(y, [rows, o, i], (x, i, 1), (layer.weight(params), o, 1), false);
    let bias = layer.bias(params);
    for row in y[..rows * o].chunks_exact_mut(o) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += b;
        }
        if layer.relu {
            for v in row.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}

/// Backward of [`dense`] for rows of `x [rows, inputs]` and `d [rows, outputs]` (the gradient of
/// the layer's pre-activation): accumulates `d W`, `d b` into `grad` (the flat layout) and, with
/// `dx`, writes `d x = d W^T`.
fn dense_backward(
    layer: &Layer,
    params: &[f32],
    x: &[f32],
    d: &[f32],
    rows: usize,
    grad: &mut [f32],
    dx: Option<&mut [f32]>,
) {
    let (i, o) = (layer.inputs, layer.outputs);
    let (dw, db) = grad[layer.offset..layer.offset + layer.len()].split_at_mut(i * o);
    // d W [i, o] += x^T [i, rows] d [rows, o]
    matmul(dw, [i, o, rows], (x, 1, i), (d, o, 1), true);
    for row in d[..rows * o].chunks_exact(o) {
        for (g, v) in db.iter_mut().zip(row) {
            *g += v;
        }
    }
    if let Some(dx) = dx {
        // d x [rows, i] = d [rows, o] W^T [o, i]
        matmul(dx, [rows, i, o], (d, o, 1), (layer.weight(params), 1, o), false);
    }
}

/// Zeroes `d` where the ReLU's output `y` is not positive (burn's `relu` backward: gradient 0 at
/// and below 0). Written as a select with an unconditional store, which the compiler
/// vectorises; a conditional store (`if *v <= 0.0 { *g = 0.0 }`) stays a scalar loop with a
/// branch that about half the ReLU outputs mispredict, and took 18 % of the decoder step
/// (`perf record` of `benches/decoder_step.rs`, flex, 2026-12-25).
fn relu_mask(d: &mut [f32], y: &[f32]) {
    for (g, v) in d.iter_mut().zip(y) {
        *g = if *v <= 0.0 { 0.0 } else { *g };
    }
}

/// One block's forward intermediates.
#[derive(Debug, Default)]
struct Block {
    /// `[rows, trunk input]`.
    x0: Vec<f32>,
    /// Each trunk layer's output, `[rows, width]`.
    trunk: Vec<Vec<f32>>,
    /// Per head, in order.
    heads: Vec<HeadBlock>,
}

/// One head's intermediates in a block.
#[derive(Debug, Default)]
struct HeadBlock {
    /// Its input when it is `[h, PE(d)]` (else the head reads `h` directly).
    input: Option<Vec<f32>>,
    /// Each layer's output, the last one the raw head output.
    outputs: Vec<Vec<f32>>,
}

impl Block {
    /// The trunk's output `h`.
    fn h(&self) -> &[f32] {
        self.trunk.last().map_or(&self.x0, |v| v)
    }

    fn head_input(&self, head: usize) -> &[f32] {
        match &self.heads[head].input {
            Some(input) => input,
            None => self.h(),
        }
    }
}

/// The forward pass of one block of points `start .. start + rows`.
fn forward_block(
    shape: &FieldNetShape,
    plan: &Plan,
    inputs: &FieldInputs<'_>,
    start: usize,
    rows: usize,
) -> Block {
    let params = inputs.params;
    let (c, e) = (shape.feature_channels, encoded_width(shape.position_levels));
    let width0 = shape.trunk_input();
    let mut x0 = vec![0.0f32; rows * width0];
    encode(
        &inputs.points[3 * start..3 * (start + rows)],
        &frequencies(shape.position_levels),
        &mut x0,
        width0,
        0,
    );
    let feats = &inputs.features[c * start..c * (start + rows)];
    for (row, f) in x0.chunks_exact_mut(width0).zip(feats.chunks_exact(c.max(1))) {
        row[e..].copy_from_slice(&f[..c]);
    }
    let mut block = Block { x0, ..Block::default() };
    for layer in &plan.trunk {
        let mut y = vec![0.0f32; rows * layer.outputs];
        dense(layer, params, block.h(), rows, &mut y);
        block.trunk.push(y);
    }
    let dir_freqs = frequencies(shape.direction_levels);
    let w = shape.trunk_output();
    for (head, layers) in shape.heads.iter().zip(&plan.heads) {
        let input = head.direction.then(|| {
            let width = shape.head_input(head);
            let mut input = vec![0.0f32; rows * width];
            for (row, h) in input.chunks_exact_mut(width).zip(block.h().chunks_exact(w)) {
                row[..w].copy_from_slice(h);
            }
            // `points_for` checked that the directions exist when a head reads them.
            if let Some(d) = inputs.directions {
                encode(&d[3 * start..3 * (start + rows)], &dir_freqs, &mut input, width, w);
            }
            input
        });
        let mut outs: Vec<Vec<f32>> = Vec::with_capacity(layers.len());
        for layer in layers {
            let mut y = vec![0.0f32; rows * layer.outputs];
            let x: &[f32] = match (outs.last(), &input) {
                (Some(prev), _) => prev,
                (None, Some(input)) => input,
                (None, None) => block.h(),
            };
            dense(layer, params, x, rows, &mut y);
            outs.push(y);
        }
        block.heads.push(HeadBlock { input, outputs: outs });
    }
    block
}

/// The heads' raw outputs `[N, outputs]` (see the module docs).
pub fn fields_forward(shape: &FieldNetShape, inputs: &FieldInputs<'_>) -> Result<Vec<f32>> {
    Ok(forward_blocks(shape, inputs, false)?.0)
}

/// The forward pass's intermediates, every block's layer inputs and outputs, kept by
/// [`fields_forward_saved`] for [`fields_backward_saved`]: 4 bytes per point for each of
/// [`FieldNetShape::activation_columns`] (407 columns, 1.6 KB per point, at the model's `small`
/// widths), against a second forward pass inside the backward without them.
#[derive(Debug)]
pub struct FieldActivations {
    /// The network they belong to.
    shape: FieldNetShape,
    /// Points `N` of the call.
    n: usize,
    /// One per block of [`POINTS_PER_BLOCK`] points, in order.
    blocks: Vec<Block>,
}

impl FieldActivations {
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        let len = |v: &Vec<f32>| v.len() * std::mem::size_of::<f32>();
        self.blocks
            .iter()
            .map(|b| {
                len(&b.x0)
                    + b.trunk.iter().map(len).sum::<usize>()
                    + b.heads
                        .iter()
                        .map(|h| h.input.as_ref().map_or(0, len) + h.outputs.iter().map(len).sum::<usize>())
                        .sum::<usize>()
            })
            .sum()
    }
}

/// [`fields_forward`], keeping the intermediates for [`fields_backward_saved`] (the same
/// output bits).
pub fn fields_forward_saved(
    shape: &FieldNetShape,
    inputs: &FieldInputs<'_>,
) -> Result<(Vec<f32>, FieldActivations)> {
    let (out, blocks) = forward_blocks(shape, inputs, true)?;
    let n = out.len() / shape.outputs();
    Ok((out, FieldActivations { shape: shape.clone(), n, blocks }))
}

/// The forward over every block in parallel; returns the output and, with `keep`, the blocks.
fn forward_blocks(
    shape: &FieldNetShape,
    inputs: &FieldInputs<'_>,
    keep: bool,
) -> Result<(Vec<f32>, Vec<Block>)> {
    let n = inputs.points_for(shape)?;
    let plan = shape.plan();
    let outs = shape.outputs();
    let mut out = vec![0.0f32; n * outs];
    let blocks: Vec<Option<Block>> = out
        .par_chunks_mut(POINTS_PER_BLOCK * outs)
        .enumerate()
        .map(|(b, chunk)| {
            let start = b * POINTS_PER_BLOCK;
            let rows = chunk.len() / outs;
            let block = forward_block(shape, &plan, inputs, start, rows);
            let mut col = 0;
            for (head, h) in shape.heads.iter().zip(&block.heads) {
                let o = head.outputs;
                if let Some(last) = h.outputs.last() {
                    for (dst, src) in chunk.chunks_exact_mut(outs).zip(last.chunks_exact(o)) {
                        dst[col..col + o].copy_from_slice(src);
                    }
                }
                col += o;
            }
            keep.then_some(block)
        })
        .collect();
    Ok((out, blocks.into_iter().flatten().collect()))
}

/// One block's gradients: `d params` (its own buffer) and the per-point gradients of its rows.
struct BlockGrads {
    params: Vec<f32>,
    features: Vec<f32>,
    points: Option<Vec<f32>>,
    directions: Option<Vec<f32>>,
}

#[allow(clippy::too_many_arguments)]
fn backward_block(
    shape: &FieldNetShape,
    plan: &Plan,
    inputs: &FieldInputs<'_>,
    grad_out: &[f32],
    start: usize,
    rows: usize,
    want_points: bool,
    want_directions: bool,
    saved: Option<&Block>,
) -> BlockGrads {
    let params = inputs.params;
    let recomputed;
    let block = match saved {
        Some(block) => block,
        None => {
            recomputed = forward_block(shape, plan, inputs, start, rows);
            &recomputed
        }
    };
    let outs = shape.outputs();
    let w = shape.trunk_output();
    let mut grad = vec![0.0f32; plan.params];
    let mut dh = vec![0.0f32; rows * w];
    let mut d_dirs = (want_directions && shape.needs_directions()).then(|| vec![0.0f32; rows * 3]);
    let dir_freqs = frequencies(shape.direction_levels);
    let mut col = 0;
    for (hi, (head, layers)) in shape.heads.iter().zip(&plan.heads).enumerate() {
        let o = head.outputs;
        // The gradient of the head's raw output, its columns of `grad_out`.
        let mut d: Vec<f32> = grad_out[start * outs..(start + rows) * outs]
            .chunks_exact(outs)
            .flat_map(|row| row[col..col + o].iter().copied())
            .collect();
        col += o;
        let outputs = &block.heads[hi].outputs;
        for (li, layer) in layers.iter().enumerate().rev() {
            let x: &[f32] = if li == 0 { block.head_input(hi) } else { &outputs[li - 1] };
            let mut dx = vec![0.0f32; rows * layer.inputs];
            dense_backward(layer, params, x, &d, rows, &mut grad, Some(&mut dx));
            if li > 0 {
                relu_mask(&mut dx, &outputs[li - 1]);
                d = dx;
            } else {
                let width = layer.inputs;
                for (acc, row) in dh.chunks_exact_mut(w).zip(dx.chunks_exact(width)) {
                    for (a, v) in acc.iter_mut().zip(&row[..w]) {
                        *a += v;
                    }
                }
                if let (Some(dd), Some(dirs)) = (d_dirs.as_mut(), inputs.directions) {
                    if head.direction {
                        let dir = &dirs[3 * start..3 * (start + rows)];
                        encode_backward(dir, &dir_freqs, &dx, width, w, dd);
                    }
                }
            }
        }
    }
    // The trunk, last layer first: `dh` is the gradient of its output.
    let mut d = dh;
    for (li, layer) in plan.trunk.iter().enumerate().rev() {
        relu_mask(&mut d, &block.trunk[li]);
        let x: &[f32] = if li == 0 { &block.x0 } else { &block.trunk[li - 1] };
        let mut dx = vec![0.0f32; rows * layer.inputs];
        dense_backward(layer, params, x, &d, rows, &mut grad, Some(&mut dx));
        d = dx;
    }
    // `d` is now `d x0` `[rows, 3 + 6 L + C]`.
    let (c, e, width0) = (shape.feature_channels, encoded_width(shape.position_levels), shape.trunk_input());
    let mut features = vec![0.0f32; rows * c];
    for (dst, row) in features.chunks_exact_mut(c.max(1)).zip(d.chunks_exact(width0)) {
        dst[..c].copy_from_slice(&row[e..]);
    }
    let points = want_points.then(|| {
        let mut dp = vec![0.0f32; rows * 3];
        let p = &inputs.points[3 * start..3 * (start + rows)];
        encode_backward(p, &frequencies(shape.position_levels), &d, width0, 0, &mut dp);
        dp
    });
    BlockGrads { params: grad, features, points, directions: d_dirs }
}

/// Gradients of every input from `grad_out` `[N, outputs]`, the gradient of
/// [`fields_forward`]'s output. `want_points` / `want_directions` add the point and direction
/// gradients (through the encodings; the features' own dependence on the points is the caller's).
/// Recomputes the forward pass block by block; [`fields_backward_saved`] reads it instead.
pub fn fields_backward(
    shape: &FieldNetShape,
    inputs: &FieldInputs<'_>,
    grad_out: &[f32],
    want_points: bool,
    want_directions: bool,
) -> Result<FieldGrads> {
    backward_blocks(shape, inputs, None, grad_out, want_points, want_directions)
}

/// [`fields_backward`] with the forward's intermediates from [`fields_forward_saved`] of the
/// same `inputs` (the same bits, without the second forward pass).
pub fn fields_backward_saved(
    shape: &FieldNetShape,
    inputs: &FieldInputs<'_>,
    saved: &FieldActivations,
    grad_out: &[f32],
    want_points: bool,
    want_directions: bool,
) -> Result<FieldGrads> {
    backward_blocks(shape, inputs, Some(saved), grad_out, want_points, want_directions)
}

fn backward_blocks(
    shape: &FieldNetShape,
    inputs: &FieldInputs<'_>,
    saved: Option<&FieldActivations>,
    grad_out: &[f32],
    want_points: bool,
    want_directions: bool,
) -> Result<FieldGrads> {
    let n = inputs.points_for(shape)?;
    let outs = shape.outputs();
    check_len("grad_out", grad_out.len(), n * outs, || format!("[N={n}, {outs}]"))?;
    let blocks = n.div_ceil(POINTS_PER_BLOCK);
    if let Some(saved) = saved {
        if &saved.shape != shape {
            return Err(KernelError::Invalid {
                what: "saved activations",
                detail: "they come from a field network of another shape".into(),
            });
        }
        check_len("saved activations", saved.n, n, || format!("this call's N = {n} points"))?;
        check_len("saved activation blocks", saved.blocks.len(), blocks, || format!("{blocks} blocks"))?;
    }
    let plan = shape.plan();
    let blocks: Vec<BlockGrads> = (0..blocks)
        .into_par_iter()
        .map(|b| {
            let start = b * POINTS_PER_BLOCK;
            let rows = POINTS_PER_BLOCK.min(n - start);
            let block = saved.map(|s| &s.blocks[b]);
            backward_block(shape, &plan, inputs, grad_out, start, rows, want_points, want_directions, block)
        })
        .collect();
    let mut params = vec![0.0f32; plan.params];
    let c = shape.feature_channels;
    let mut features = Vec::with_capacity(n * c);
    let mut points = want_points.then(|| Vec::with_capacity(3 * n));
    let mut directions = (want_directions && shape.needs_directions()).then(|| Vec::with_capacity(3 * n));
    for block in blocks {
        for (acc, g) in params.iter_mut().zip(&block.params) {
            *acc += g;
        }
        features.extend(block.features);
        if let (Some(all), Some(p)) = (points.as_mut(), block.points) {
            all.extend(p);
        }
        if let (Some(all), Some(d)) = (directions.as_mut(), block.directions) {
            all.extend(d);
        }
    }
    Ok(FieldGrads { params, features, points, directions })
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    /// The model's `small` layout: a 1-layer trunk and three 1-hidden-layer heads (SDF, density,
    /// colour with the direction), shrunk.
    fn shape(levels: usize, trunk: usize) -> FieldNetShape {
        let head = |outputs, direction| HeadShape { hidden: vec![7], outputs, direction };
        FieldNetShape {
            position_levels: levels,
            direction_levels: 2,
            feature_channels: 5,
            trunk: vec![9; trunk],
            heads: vec![head(1, false), head(1, false), head(3, true)],
        }
    }

    struct Case {
        points: Vec<f32>,
        features: Vec<f32>,
        directions: Vec<f32>,
        params: Vec<f32>,
    }

    impl Case {
        fn new(shape: &FieldNetShape, n: usize, seed: u64) -> Self {
            let mut rng = rng_from(seed);
            let mut draw = |len: usize, scale: f32| {
                (0..len).map(|_| rng.random_range(-scale..scale)).collect::<Vec<f32>>()
            };
            Case {
                points: draw(3 * n, 1.0),
                features: draw(shape.feature_channels * n, 2.0),
                directions: draw(3 * n, 1.0),
                params: draw(shape.param_count(), 0.6),
            }
        }

        fn inputs(&self) -> FieldInputs<'_> {
            FieldInputs {
                points: &self.points,
                features: &self.features,
                directions: Some(&self.directions),
                params: &self.params,
            }
        }
    }

    fn rng_from(seed: u64) -> StdRng {
        StdRng::seed_from_u64(seed)
    }

    /// An f64 transcription of the network, point by point.
    fn reference(shape: &FieldNetShape, p: &[f64], f: &[f64], dir: &[f64], params: &[f64]) -> Vec<f64> {
        let pe = |x: &[f64], levels: usize| {
            let mut out = x.to_vec();
            let fr: Vec<f64> = (0..levels)
                .map(|k| f64::from((2.0f64.powi(k as i32) * std::f64::consts::PI) as f32))
                .collect();
            for &q in &fr {
                out.extend(x.iter().map(|v| (v * q).sin()));
            }
            for &q in &fr {
                out.extend(x.iter().map(|v| (v * q).cos()));
            }
            out
        };
        let plan = shape.plan();
        let apply = |layer: &Layer, x: &[f64]| -> Vec<f64> {
            (0..layer.outputs)
                .map(|j| {
                    let mut s = params[layer.offset + layer.inputs * layer.outputs + j];
                    for (i, xi) in x.iter().enumerate() {
                        s += xi * params[layer.offset + i * layer.outputs + j];
                    }
                    if layer.relu {
                        s.max(0.0)
                    } else {
                        s
                    }
                })
                .collect()
        };
        let mut h = pe(p, shape.position_levels);
        h.extend_from_slice(f);
        for layer in &plan.trunk {
            h = apply(layer, &h);
        }
        let mut out = Vec::new();
        for (head, layers) in shape.heads.iter().zip(&plan.heads) {
            let mut x = h.clone();
            if head.direction {
                x.extend(pe(dir, shape.direction_levels));
            }
            for layer in layers {
                x = apply(layer, &x);
            }
            out.extend(x);
        }
        out
    }

    fn widen(v: &[f32]) -> Vec<f64> {
        v.iter().map(|x| f64::from(*x)).collect()
    }

    /// The f32 spacing at `v` (one unit in the last place of `|v|` rounded to f32).
    fn ulp(v: f64) -> f64 {
        let a = (v.abs() as f32).max(f32::from_bits(1));
        f64::from(f32::from_bits(a.to_bits() + 1) - a)
    }

    /// The double-angle recurrence against `sin` / `cos` of each octave's own f32 argument
    /// `x f_k`, evaluated in f64: within half an f32 spacing plus the recurrence's own absolute
    /// error (1e-13), over the inputs' range and past it, at arguments next to zeros of the
    /// sine and cosine of the top octave, and at zero, tiny and overflowing inputs.
    #[test]
    fn octaves_equal_each_frequency_s_own_sine() {
        let freqs = frequencies(8);
        let mut rng = rng_from(11);
        let (mut sin, mut cos) = (vec![0.0f32; 3 * 8], vec![0.0f32; 3 * 8]);
        let top = f64::from(freqs[7]);
        // x with x f_7 next to a multiple of pi / 2 (a zero of the top octave's sine or cosine).
        let near_zeros = (1..200).map(|m| (f64::from(m) * std::f64::consts::FRAC_PI_2 / top) as f32);
        let fixed = [0.0, -0.0, 1.0, -1.0, 0.5, 1e-30, 3.0, -2.5, 0.25, 1e-7];
        let random = (0..20_000).map(|_| rng.random_range(-3.0f32..3.0));
        for x in fixed.into_iter().chain(near_zeros).chain(random) {
            octaves(x, &freqs, &mut sin, &mut cos);
            for (k, &f) in freqs.iter().enumerate() {
                let arg = f64::from(x * f);
                for (got, exact) in [(sin[3 * k], arg.sin()), (cos[3 * k], arg.cos())] {
                    let bound = 0.5 * ulp(exact) + 1e-13;
                    assert!((f64::from(got) - exact).abs() <= bound, "x {x}, octave {k}: {got} vs {exact}");
                }
            }
        }
        // An overflowing product gives NaN, as f32 `sin` of it does.
        octaves(3e38, &freqs, &mut sin, &mut cos);
        assert!(sin[3 * 7].is_nan() && cos[3 * 7].is_nan());
    }

    #[test]
    fn forward_equals_an_f64_transcription() {
        for (levels, trunk) in [(3, 1), (0, 0), (2, 2)] {
            let shape = shape(levels, trunk);
            let n = 2 * POINTS_PER_BLOCK + 37;
            let case = Case::new(&shape, n, 1);
            let out = fields_forward(&shape, &case.inputs()).unwrap();
            let o = shape.outputs();
            let c = shape.feature_channels;
            let params = widen(&case.params);
            for i in 0..n {
                let expected = reference(
                    &shape,
                    &widen(&case.points[3 * i..3 * i + 3]),
                    &widen(&case.features[c * i..c * (i + 1)]),
                    &widen(&case.directions[3 * i..3 * i + 3]),
                    &params,
                );
                for (a, b) in out[o * i..o * (i + 1)].iter().zip(&expected) {
                    assert!((f64::from(*a) - b).abs() < 1e-4 * b.abs().max(1.0), "point {i}: {a} vs {b}");
                }
            }
        }
    }

    /// Central finite differences of the f64 transcription of `sum(out * probe)`.
    #[test]
    fn backward_equals_finite_differences() {
        for (levels, trunk) in [(2, 1), (0, 2)] {
            let shape = shape(levels, trunk);
            let n = 6;
            let case = Case::new(&shape, n, 2);
            let o = shape.outputs();
            let mut rng = rng_from(9);
            let probe: Vec<f32> = (0..n * o).map(|_| rng.random_range(-1.0..1.0)).collect();
            let g = fields_backward(&shape, &case.inputs(), &probe, true, true).unwrap();
            let c = shape.feature_channels;
            let loss = |p: &[f64], f: &[f64], d: &[f64], w: &[f64]| -> f64 {
                (0..n)
                    .map(|i| {
                        let out = reference(
                            &shape,
                            &p[3 * i..3 * i + 3],
                            &f[c * i..c * (i + 1)],
                            &d[3 * i..3 * i + 3],
                            w,
                        );
                        out.iter()
                            .zip(&probe[o * i..o * (i + 1)])
                            .map(|(a, b)| a * f64::from(*b))
                            .sum::<f64>()
                    })
                    .sum()
            };
            let (p, f, d, w) =
                (widen(&case.points), widen(&case.features), widen(&case.directions), widen(&case.params));
            let eps = 1e-6;
            let check = |name: &str, which: usize, analytic: &[f32]| {
                let base = [p.clone(), f.clone(), d.clone(), w.clone()];
                for (j, a) in analytic.iter().enumerate() {
                    let (mut hi, mut lo) = (base.clone(), base.clone());
                    hi[which][j] += eps;
                    lo[which][j] -= eps;
                    let numeric = (loss(&hi[0], &hi[1], &hi[2], &hi[3])
                        - loss(&lo[0], &lo[1], &lo[2], &lo[3]))
                        / (2.0 * eps);
                    assert!(
                        (f64::from(*a) - numeric).abs() < 2e-3 * numeric.abs().max(1.0),
                        "{name}[{j}]: {a} vs {numeric} (levels {levels}, trunk {trunk})"
                    );
                }
            };
            check("points", 0, g.points.as_ref().unwrap());
            check("features", 1, &g.features);
            check("directions", 2, g.directions.as_ref().unwrap());
            check("params", 3, &g.params);
        }
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let shape = shape(3, 1);
        let n = 3 * POINTS_PER_BLOCK + 5;
        let case = Case::new(&shape, n, 3);
        let probe: Vec<f32> = (0..n * shape.outputs()).map(|i| ((i % 17) as f32 - 8.0) / 8.0).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                (
                    fields_forward(&shape, &case.inputs()).unwrap(),
                    fields_backward(&shape, &case.inputs(), &probe, true, true).unwrap(),
                )
            })
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(3));
    }

    #[test]
    fn the_saved_forward_gives_the_recomputing_backward_s_bits() {
        // The test layout; no trunk layer (h is the trunk's input); heads without hidden layers.
        let bare = FieldNetShape {
            trunk: vec![],
            heads: vec![
                HeadShape { hidden: vec![], outputs: 1, direction: false },
                HeadShape { hidden: vec![], outputs: 3, direction: true },
            ],
            ..shape(2, 0)
        };
        let columns = |s: &FieldNetShape| match s.trunk.len() {
            // Trunk input, trunk output, the colour head's input, each head's hidden and output columns.
            1 => s.trunk_input() + 9 + (9 + encoded_width(2)) + 2 * (7 + 1) + (7 + 3),
            // Trunk input, the direction head's input, the outputs.
            _ => s.trunk_input() + (s.trunk_input() + encoded_width(2)) + 1 + 3,
        };
        for shape in [shape(3, 1), bare] {
            let n = 2 * POINTS_PER_BLOCK + 9;
            let case = Case::new(&shape, n, 5);
            let probe: Vec<f32> = (0..n * shape.outputs()).map(|i| ((i % 13) as f32 - 6.0) / 6.0).collect();
            let (out, saved) = fields_forward_saved(&shape, &case.inputs()).unwrap();
            assert_eq!(out, fields_forward(&shape, &case.inputs()).unwrap());
            assert_eq!(shape.activation_columns(), columns(&shape));
            assert_eq!(saved.bytes(), 4 * n * columns(&shape));
            for (want_points, want_directions) in [(true, true), (false, false)] {
                assert_eq!(
                    fields_backward_saved(
                        &shape,
                        &case.inputs(),
                        &saved,
                        &probe,
                        want_points,
                        want_directions
                    )
                    .unwrap(),
                    fields_backward(&shape, &case.inputs(), &probe, want_points, want_directions).unwrap()
                );
            }
            // Activations of another call are refused, not read.
            let other = Case::new(&shape, n - POINTS_PER_BLOCK, 5);
            let short = &probe[..(n - POINTS_PER_BLOCK) * shape.outputs()];
            assert!(matches!(
                fields_backward_saved(&shape, &other.inputs(), &saved, short, false, false),
                Err(KernelError::Length { what: "saved activations", .. })
            ));
        }
        // And so are those of another network.
        let (a, b) = (shape(3, 1), shape(3, 2));
        let case = Case::new(&a, 10, 6);
        let (_, saved) = fields_forward_saved(&a, &case.inputs()).unwrap();
        let other = Case::new(&b, 10, 6);
        let probe = vec![0.5; 10 * b.outputs()];
        assert!(matches!(
            fields_backward_saved(&b, &other.inputs(), &saved, &probe, false, false),
            Err(KernelError::Invalid { what: "saved activations", .. })
        ));
    }

    #[test]
    fn bad_lengths_are_errors() {
        let shape = shape(2, 1);
        let case = Case::new(&shape, 4, 4);
        let short = &case.params[1..];
        let bad = FieldInputs { params: short, ..case.inputs() };
        assert!(matches!(fields_forward(&shape, &bad), Err(KernelError::Length { what: "params", .. })));
        let bad = FieldInputs { features: &case.features[..3], ..case.inputs() };
        assert!(matches!(fields_forward(&shape, &bad), Err(KernelError::Length { what: "features", .. })));
        let bad = FieldInputs { directions: None, ..case.inputs() };
        assert!(matches!(fields_forward(&shape, &bad), Err(KernelError::Invalid { what: "directions", .. })));
        let grad = vec![0.0; 3];
        assert!(matches!(
            fields_backward(&shape, &case.inputs(), &grad, false, false),
            Err(KernelError::Length { what: "grad_out", .. })
        ));
        // No points: empty outputs, not a panic.
        let empty = FieldInputs { points: &[], features: &[], directions: Some(&[]), params: &case.params };
        assert!(fields_forward(&shape, &empty).unwrap().is_empty());
        assert!(fields_backward(&shape, &empty, &[], true, true).unwrap().features.is_empty());
    }
}
