//! NeuS compositing along rays, forward and backward.
//!
//! The spec is `sslcounter_render::composite::composite_reference` with `neus::neus_alpha`,
//! `neus::exclusive_transmittance`, `neus::weights_from_alpha`, `composite::interval_values` and
//! `RaySamples::interval_midpoints`. Per ray with `M >= 2` samples, in float32 and the
//! reference's operation order:
//! - `phi_j = 1 / (exp(-clamp(beta s_j, -40, 40)) + 1)`;
//! - `alpha_j = clamp((phi_j - phi_{j+1} + 1e-5) / (phi_j + 1e-5), 0, 1)` for `j < M - 1`,
//!   `alpha_{M-1} = 0` (the last sample only closes the last interval);
//! - `T_0 = 1`, `T_i = exp(sum_{k < i} ln(max(1 - alpha_k, 1e-7)))` (the sum accumulated
//!   sample by sample, as a cumulative sum);
//! - `w_i = T_i alpha_i` (so `w_{M-1} = 0`);
//! - depth `sum_i w_i t'_i`, colour `sum_i w_i c'_i`, density `sum_i w_i d'_i`, opacity
//!   `sum_i w_i`, where a primed value is the interval value: `(v_i + v_{i+1}) / 2` for
//!   `i < M - 1` and `v_{M-1}` itself for the last entry (whose weight is 0).
//!
//! With `M = 1` the opacity is 0, the weight is `1 * 0`, the outputs are `0 * value` and no
//! gradient reaches the SDF or `beta`.

use rayon::prelude::*;

use crate::error::{check_len, checked_product, Result};

/// Rays per parallel work item. The outputs do not depend on it except `d beta`, which is
/// summed per chunk of this many rays (in f64, ray by ray) and then over the chunks in order:
/// a fixed order whatever the number of threads.
pub const RAYS_PER_CHUNK: usize = 64;

/// The guard added to the numerator and the denominator of the opacity ratio
/// (`sslcounter_render::neus::ALPHA_GUARD`, as the f32 scalar burn makes of it).
pub const ALPHA_GUARD: f32 = 1e-5_f64 as f32;
/// The floor of `1 - alpha` inside the transmittance (`neus::TRANSMITTANCE_EPS`).
pub const TRANSMITTANCE_EPS: f32 = 1e-7_f64 as f32;
/// The clamp of the sigmoid's argument (`neus::SIGMOID_LIMIT`).
pub const SIGMOID_LIMIT: f32 = 40.0;

/// The inputs of [`composite_forward`] and [`composite_backward`]: `K` rays of `M` samples.
#[derive(Debug, Clone, Copy)]
pub struct CompositeInputs<'a> {
    /// Rays `K`.
    pub rays: usize,
    /// Samples per ray `M` (0 is accepted and gives zero outputs; see the crate docs).
    pub samples: usize,
    /// SDF at the samples, `[K, M]`.
    pub sdf: &'a [f32],
    /// Sample distances along the ray, `[K, M]` (`RaySamples::t`).
    pub t: &'a [f32],
    /// Colours at the samples, `[K, M, 3]`.
    pub colour: &'a [f32],
    /// Scene densities at the samples, `[K, M]`.
    pub density: &'a [f32],
    /// The sharpness `beta` itself (the reference's `Sharpness::beta()`, already
    /// `clamp(exp(10 v), min, max)`; the caller chains `d beta` through that).
    pub beta: f32,
}

impl CompositeInputs<'_> {
    /// Checks every slice length; returns `K M`.
    fn validate(&self) -> Result<usize> {
        let (k, m) = (self.rays, self.samples);
        let km = checked_product("rays x samples", &[k, m, 3])? / 3;
        let shape = || format!("[K={k}, M={m}]");
        check_len("sdf", self.sdf.len(), km, shape)?;
        check_len("t", self.t.len(), km, shape)?;
        check_len("colour", self.colour.len(), 3 * km, || format!("[K={k}, M={m}, 3]"))?;
        check_len("density", self.density.len(), km, shape)?;
        Ok(km)
    }
}

/// Per-ray outputs of [`composite_forward`] (the reference's `Composited`).
#[derive(Debug, Clone, PartialEq)]
pub struct Composited {
    /// Rendered depth, `[K]`.
    pub depth: Vec<f32>,
    /// Rendered colour, `[K, 3]`.
    pub colour: Vec<f32>,
    /// Rendered image-level density, `[K]`.
    pub density: Vec<f32>,
    /// Accumulated opacity `sum_i w_i`, `[K]`.
    pub opacity: Vec<f32>,
    /// Compositing weights, `[K, M]`, the last entry of every ray 0.
    pub weights: Vec<f32>,
}

/// The gradients of a loss in the outputs of [`composite_forward`]; `None` stands for zeros
/// (an output the loss does not use).
#[derive(Debug, Clone, Copy, Default)]
pub struct CompositeOutputGrads<'a> {
    /// `d depth`, `[K]`.
    pub depth: Option<&'a [f32]>,
    /// `d colour`, `[K, 3]`.
    pub colour: Option<&'a [f32]>,
    /// `d density`, `[K]`.
    pub density: Option<&'a [f32]>,
    /// `d opacity`, `[K]`.
    pub opacity: Option<&'a [f32]>,
    /// `d weights`, `[K, M]`.
    pub weights: Option<&'a [f32]>,
}

impl CompositeOutputGrads<'_> {
    fn validate(&self, k: usize, m: usize) -> Result<()> {
        let check = |what, g: Option<&[f32]>, len: usize, shape: &str| match g {
            Some(g) => check_len(what, g.len(), len, || shape.to_string()),
            None => Ok(()),
        };
        check("grad depth", self.depth, k, &format!("[K={k}]"))?;
        check("grad colour", self.colour, 3 * k, &format!("[K={k}, 3]"))?;
        check("grad density", self.density, k, &format!("[K={k}]"))?;
        check("grad opacity", self.opacity, k, &format!("[K={k}]"))?;
        check("grad weights", self.weights, k * m, &format!("[K={k}, M={m}]"))
    }
}

/// Gradients of [`composite_backward`].
#[derive(Debug, Clone, PartialEq)]
pub struct CompositeGrads {
    /// `d sdf`, `[K, M]`.
    pub sdf: Vec<f32>,
    /// `d t`, `[K, M]` (through the interval midpoints of the depth; the reference's samples
    /// usually do not require a gradient).
    pub t: Vec<f32>,
    /// `d colour`, `[K, M, 3]`.
    pub colour: Vec<f32>,
    /// `d density`, `[K, M]`.
    pub density: Vec<f32>,
    /// `d beta` (a scalar, the reference's `[1]`).
    pub beta: f32,
}

/// Per-ray working arrays, `[M]` each.
#[derive(Default)]
struct Scratch {
    /// `beta s_j`.
    x: Vec<f32>,
    /// `exp(-clamp(x))`.
    e: Vec<f32>,
    /// `1 / (e + 1)`.
    phi: Vec<f32>,
    /// The unclamped opacity ratio (`[M - 1]` used).
    ratio: Vec<f32>,
    /// `alpha_j`.
    alpha: Vec<f32>,
    /// `1 - alpha_j`, before the floor.
    keep: Vec<f32>,
    /// `T_i`.
    trans: Vec<f32>,
    /// `w_i`.
    w: Vec<f32>,
    /// `d w_i`, then `d alpha_i`.
    grad: Vec<f32>,
    /// `d S_i = d w_i alpha_i T_i` (the gradient of the log-transmittance sum `S_i`).
    ds: Vec<f32>,
    /// `d phi_j`.
    dphi: Vec<f32>,
}

impl Scratch {
    fn new(m: usize) -> Self {
        let v = || vec![0.0f32; m];
        Self {
            x: v(),
            e: v(),
            phi: v(),
            ratio: v(),
            alpha: v(),
            keep: v(),
            trans: v(),
            w: v(),
            grad: v(),
            ds: v(),
            dphi: v(),
        }
    }

    /// The forward of one ray with SDF `sdf` (`[M]`, `M >= 1`): fills every array up to `w`.
    fn forward(&mut self, sdf: &[f32], beta: f32) {
        let m = sdf.len();
        if m < 2 {
            // `neus_alpha` returns zeros and the transmittance is `exp(0)`.
            self.alpha.fill(0.0);
            self.trans.fill(1.0);
            self.w.fill(0.0);
            return;
        }
        for (x, s) in self.x.iter_mut().zip(sdf) {
            *x = s * beta;
        }
        for ((e, phi), x) in self.e.iter_mut().zip(&mut self.phi).zip(&self.x) {
            // `f32::clamp` keeps NaN, as burn's mask-based clamp under autodiff does.
            *e = (-x.clamp(-SIGMOID_LIMIT, SIGMOID_LIMIT)).exp();
            *phi = 1.0 / (*e + 1.0);
        }
        for j in 0..m - 1 {
            let (prev, next) = (self.phi[j], self.phi[j + 1]);
            let r = (prev - next + ALPHA_GUARD) / (prev + ALPHA_GUARD);
            self.ratio[j] = r;
            self.alpha[j] = r.clamp(0.0, 1.0);
        }
        self.alpha[m - 1] = 0.0;
        for (k, a) in self.keep.iter_mut().zip(&self.alpha) {
            *k = 1.0 - a;
        }
        // T_i = exp(inclusive cumsum of ln(max(keep, eps)) up to i - 1), T_0 = exp(0) = 1.
        self.trans[0] = 1.0;
        let mut sum = 0.0f32;
        for i in 1..m {
            sum += floor_keep(self.keep[i - 1]).ln();
            self.trans[i] = sum.exp();
        }
        for ((w, t), a) in self.w.iter_mut().zip(&self.trans).zip(&self.alpha) {
            *w = t * a;
        }
    }
}

/// One ray's inputs to the backward, `[M]` each (`colour` `[M, 3]`).
struct RayInputs<'a> {
    sdf: &'a [f32],
    t: &'a [f32],
    colour: &'a [f32],
    density: &'a [f32],
}

/// The gradients of one ray's outputs (`None`: zero); `weights` `[M]`.
struct RayOutputGrads<'a> {
    depth: Option<f32>,
    colour: Option<[f32; 3]>,
    density: Option<f32>,
    opacity: Option<f32>,
    weights: Option<&'a [f32]>,
}

impl Scratch {
    /// `d w_j` of one ray (after [`Scratch::forward`]) into `grad`.
    fn weight_grads(&mut self, input: &RayInputs<'_>, g: &RayOutputGrads<'_>) {
        let m = input.sdf.len();
        let (t, col, dens) = (input.t, input.colour, input.density);
        for j in 0..m {
            let mut d = 0.0f32;
            if let Some(gd) = g.depth {
                d += gd * interval(j, m, |q| t[q]);
            }
            if let Some(gc) = g.colour {
                for (ch, gc) in gc.iter().enumerate() {
                    d += gc * interval(j, m, |q| col[3 * q + ch]);
                }
            }
            if let Some(gr) = g.density {
                d += gr * interval(j, m, |q| dens[q]);
            }
            if let Some(go) = g.opacity {
                d += go;
            }
            if let Some(gw) = g.weights {
                d += gw[j];
            }
            self.grad[j] = d;
        }
    }

    /// The gradients of the composited values' interval inputs: `d v'_i = w_i g`, half to each
    /// end of the interval (all to the last entry), added to `dt` `[M]`, `dcol` `[M, 3]` and
    /// `ddens` `[M]`.
    fn spread_interval_grads(
        &self,
        g: &RayOutputGrads<'_>,
        dt: &mut [f32],
        dcol: &mut [f32],
        ddens: &mut [f32],
    ) {
        let m = self.w.len();
        let spread = |d: &mut [f32], stride: usize, ch: usize, g: f32| {
            for j in 0..m {
                let dv = self.w[j] * g;
                if j + 1 < m {
                    d[stride * j + ch] += 0.5 * dv;
                    d[stride * (j + 1) + ch] += 0.5 * dv;
                } else {
                    d[stride * j + ch] += dv;
                }
            }
        };
        if let Some(gd) = g.depth {
            spread(dt, 1, 0, gd);
        }
        if let Some(gc) = g.colour {
            for (ch, &g) in gc.iter().enumerate() {
                spread(dcol, 3, ch, g);
            }
        }
        if let Some(gr) = g.density {
            spread(ddens, 1, 0, gr);
        }
    }

    /// From `d w` (in `grad`, `M >= 2`) to `d sdf` (written to `dsdf` `[M]`), this ray's part of
    /// `d beta` added to `dbeta` term by term (the sum order of one pass over the chunk's rays).
    /// Overwrites `grad` with `d alpha`.
    fn sdf_grads(&mut self, sdf: &[f32], beta: f32, dsdf: &mut [f32], dbeta: &mut f64) {
        let m = sdf.len();
        // w = T alpha; T_i = exp(S_i), S_i = sum_{k < i} ln(max(keep_k, eps)).
        // Reverse scan: d ln(...)_k = sum_{i > k} d S_i, d S_i = d w_i alpha_i T_i.
        for (((ds, g), a), t) in self.ds.iter_mut().zip(&self.grad).zip(&self.alpha).zip(&self.trans) {
            *ds = g * a * t;
        }
        let mut acc = 0.0f32;
        for kk in (0..m - 1).rev() {
            acc += self.ds[kk + 1];
            let keep = self.keep[kk];
            // d alpha_kk from the transmittance (log backward, floor mask, 1 - alpha).
            let from_t = if keep < TRANSMITTANCE_EPS { 0.0 } else { -acc / keep };
            // d alpha_kk = d w_kk T_kk + from_t (overwrites d w_kk, read just now).
            self.grad[kk] = self.grad[kk] * self.trans[kk] + from_t;
        }
        // alpha_j = clamp(ratio_j): d phi.
        self.dphi.fill(0.0);
        for j in 0..m - 1 {
            let ratio = self.ratio[j];
            let passes = !(ratio < 0.0) && !(ratio > 1.0);
            let dr = if passes { self.grad[j] } else { 0.0 };
            let (prev, next) = (self.phi[j], self.phi[j + 1]);
            let b = prev + ALPHA_GUARD;
            self.dphi[j] += dr * next / (b * b);
            self.dphi[j + 1] -= dr / b;
        }
        // phi = sigmoid(clamp(beta s)).
        for (j, ds) in dsdf.iter_mut().enumerate() {
            let x = self.x[j];
            let passes = !(x < -SIGMOID_LIMIT) && !(x > SIGMOID_LIMIT);
            let dx = if passes { self.dphi[j] * self.e[j] * self.phi[j] * self.phi[j] } else { 0.0 };
            *ds = dx * beta;
            *dbeta += f64::from(dx) * f64::from(sdf[j]);
        }
    }
}

/// `max(keep, eps)` as burn's `clamp_min` (a `mask_fill` of `keep < eps`: NaN stays NaN).
#[inline]
fn floor_keep(keep: f32) -> f32 {
    if keep < TRANSMITTANCE_EPS {
        TRANSMITTANCE_EPS
    } else {
        keep
    }
}

/// The interval value of entry `i` of `[M]` values read through `at`: `(v_i + v_{i+1}) / 2`,
/// or `v_{M-1}` for the last entry.
#[inline]
fn interval(i: usize, m: usize, at: impl Fn(usize) -> f32) -> f32 {
    if i + 1 < m {
        (at(i) + at(i + 1)) * 0.5
    } else {
        at(i)
    }
}

/// NeuS compositing of `K` rays of `M` samples.
///
/// - inputs: `sdf` `[K, M]`, `t` `[K, M]`, `colour` `[K, M, 3]`, `density` `[K, M]`, `beta`.
/// - returns depth `[K]`, colour `[K, 3]`, density `[K]`, opacity `[K]`, weights `[K, M]`.
///
/// Errors: a slice whose length does not match `K` and `M`.
pub fn composite_forward(inputs: &CompositeInputs<'_>) -> Result<Composited> {
    let km = inputs.validate()?;
    let (k, m) = (inputs.rays, inputs.samples);
    let mut out = Composited {
        depth: vec![0.0; k],
        colour: vec![0.0; 3 * k],
        density: vec![0.0; k],
        opacity: vec![0.0; k],
        weights: vec![0.0; km],
    };
    if m == 0 || k == 0 {
        return Ok(out);
    }
    let r = RAYS_PER_CHUNK;
    (
        out.depth.par_chunks_mut(r),
        out.colour.par_chunks_mut(3 * r),
        out.density.par_chunks_mut(r),
        out.opacity.par_chunks_mut(r),
        out.weights.par_chunks_mut(r * m),
    )
        .into_par_iter()
        .enumerate()
        .for_each(|(chunk, (depth, colour, density, opacity, weights))| {
            let mut s = Scratch::new(m);
            for (i, (((depth, colour), density), opacity)) in
                depth.iter_mut().zip(colour.chunks_exact_mut(3)).zip(density).zip(opacity).enumerate()
            {
                let ray = chunk * r + i;
                let span = ray * m..(ray + 1) * m;
                let (t, dens) = (&inputs.t[span.clone()], &inputs.density[span.clone()]);
                let col = &inputs.colour[3 * span.start..3 * span.end];
                s.forward(&inputs.sdf[span], inputs.beta);
                let (mut z, mut c, mut d, mut o) = (0.0f32, [0.0f32; 3], 0.0f32, 0.0f32);
                for (j, &w) in s.w.iter().enumerate() {
                    z += w * interval(j, m, |q| t[q]);
                    for (ch, c) in c.iter_mut().enumerate() {
                        *c += w * interval(j, m, |q| col[3 * q + ch]);
                    }
                    d += w * interval(j, m, |q| dens[q]);
                    o += w;
                }
                *depth = z;
                colour.copy_from_slice(&c);
                *density = d;
                *opacity = o;
                weights[i * m..(i + 1) * m].copy_from_slice(&s.w);
            }
        });
    Ok(out)
}

/// Backward of [`composite_forward`]: recomputes the forward of each ray, then runs a reverse
/// scan along it.
///
/// - `inputs`: as for [`composite_forward`].
/// - `grads`: the gradients of the outputs (`None`: zero).
/// - returns `d sdf` `[K, M]`, `d t` `[K, M]`, `d colour` `[K, M, 3]`, `d density` `[K, M]`
///   and `d beta`.
///
/// The derivatives follow the reference's autodiff, with its clamp convention (the gradient
/// passes on a clamp boundary and stops strictly outside): zero through a saturated sigmoid
/// (`|beta s| > 40`), through an opacity ratio clamped to 0 (an SDF rising by more than the
/// guard), and through a transmittance factor at its `1e-7` floor. The local derivatives are
/// written in their stable closed forms (`d phi / d x = e phi^2`,
/// `d ratio / d phi_j = phi_{j+1} / (phi_j + g)^2`), so they agree with burn's chain of
/// elementary backward steps to rounding, not bit for bit.
///
/// Errors: those of [`composite_forward`], and an output gradient of the wrong length.
pub fn composite_backward(
    inputs: &CompositeInputs<'_>,
    grads: &CompositeOutputGrads<'_>,
) -> Result<CompositeGrads> {
    let km = inputs.validate()?;
    let (k, m) = (inputs.rays, inputs.samples);
    grads.validate(k, m)?;
    let mut out = CompositeGrads {
        sdf: vec![0.0; km],
        t: vec![0.0; km],
        colour: vec![0.0; 3 * km],
        density: vec![0.0; km],
        beta: 0.0,
    };
    if m == 0 || k == 0 {
        return Ok(out);
    }
    let r = RAYS_PER_CHUNK;
    let beta = inputs.beta;
    let partials: Vec<f64> = (
        out.sdf.par_chunks_mut(r * m),
        out.t.par_chunks_mut(r * m),
        out.colour.par_chunks_mut(3 * r * m),
        out.density.par_chunks_mut(r * m),
    )
        .into_par_iter()
        .enumerate()
        .map(|(chunk, (dsdf, dt, dcol, ddens))| {
            let mut s = Scratch::new(m);
            let mut dbeta = 0.0f64;
            let rays = dsdf.len() / m;
            for i in 0..rays {
                let ray = chunk * r + i;
                let span = ray * m..(ray + 1) * m;
                let local = i * m..(i + 1) * m;
                let input = RayInputs {
                    sdf: &inputs.sdf[span.clone()],
                    t: &inputs.t[span.clone()],
                    colour: &inputs.colour[3 * span.start..3 * span.end],
                    density: &inputs.density[span.clone()],
                };
                let g = RayOutputGrads {
                    depth: grads.depth.map(|g| g[ray]),
                    colour: grads.colour.map(|g| [g[3 * ray], g[3 * ray + 1], g[3 * ray + 2]]),
                    density: grads.density.map(|g| g[ray]),
                    opacity: grads.opacity.map(|g| g[ray]),
                    weights: grads.weights.map(|g| &g[span.clone()]),
                };
                s.forward(input.sdf, beta);
                s.weight_grads(&input, &g);
                s.spread_interval_grads(
                    &g,
                    &mut dt[local.clone()],
                    &mut dcol[3 * local.start..3 * local.end],
                    &mut ddens[local.clone()],
                );
                if m < 2 {
                    continue;
                }
                s.sdf_grads(input.sdf, beta, &mut dsdf[local], &mut dbeta);
            }
            dbeta
        })
        .collect();
    out.beta = partials.iter().sum::<f64>() as f32;
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::error::KernelError;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    // ---- The f64 reference, transcribed from `composite` / `neus_alpha` /
    // `exclusive_transmittance` / `interval_values` / `interval_midpoints`. ----

    struct Ref {
        depth: Vec<f64>,
        colour: Vec<f64>,
        density: Vec<f64>,
        opacity: Vec<f64>,
        weights: Vec<f64>,
        /// The side of every clamp, which finite differences must not cross.
        signature: Vec<i8>,
    }

    fn side(x: f64, lo: f64, hi: f64) -> i8 {
        if x < lo {
            -1
        } else if x > hi {
            1
        } else {
            0
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn ref_composite(
        k: usize,
        m: usize,
        sdf: &[f64],
        t: &[f64],
        col: &[f64],
        dens: &[f64],
        beta: f64,
    ) -> Ref {
        let (guard, eps, limit) = (1e-5, 1e-7, 40.0);
        let mut r = Ref {
            depth: vec![0.0; k],
            colour: vec![0.0; 3 * k],
            density: vec![0.0; k],
            opacity: vec![0.0; k],
            weights: vec![0.0; k * m],
            signature: Vec::new(),
        };
        for ray in 0..k {
            let s = &sdf[ray * m..(ray + 1) * m];
            let mut alpha = vec![0.0; m];
            if m >= 2 {
                let phi: Vec<f64> = s
                    .iter()
                    .map(|&v| {
                        let x = v * beta;
                        r.signature.push(side(x, -limit, limit));
                        1.0 / ((-x.clamp(-limit, limit)).exp() + 1.0)
                    })
                    .collect();
                for j in 0..m - 1 {
                    let ratio = (phi[j] - phi[j + 1] + guard) / (phi[j] + guard);
                    r.signature.push(side(ratio, 0.0, 1.0));
                    alpha[j] = ratio.clamp(0.0, 1.0);
                }
            }
            let mut trans = vec![1.0; m];
            let mut sum = 0.0;
            for i in 1..m {
                let keep = 1.0 - alpha[i - 1];
                r.signature.push(side(keep, eps, f64::INFINITY));
                sum += keep.max(eps).ln();
                trans[i] = sum.exp();
            }
            let at = |v: &[f64], stride: usize, ch: usize, i: usize| {
                let row = &v[ray * m * stride..(ray + 1) * m * stride];
                if i + 1 < m {
                    (row[stride * i + ch] + row[stride * (i + 1) + ch]) * 0.5
                } else {
                    row[stride * i + ch]
                }
            };
            for i in 0..m {
                let w = trans[i] * alpha[i];
                r.weights[ray * m + i] = w;
                r.depth[ray] += w * at(t, 1, 0, i);
                for ch in 0..3 {
                    r.colour[3 * ray + ch] += w * at(col, 3, ch, i);
                }
                r.density[ray] += w * at(dens, 1, 0, i);
                r.opacity[ray] += w;
            }
        }
        r
    }

    fn to64(v: &[f32]) -> Vec<f64> {
        v.iter().map(|&x| f64::from(x)).collect()
    }

    fn random(rng: &mut StdRng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    struct Case {
        k: usize,
        m: usize,
        sdf: Vec<f32>,
        t: Vec<f32>,
        colour: Vec<f32>,
        density: Vec<f32>,
        beta: f32,
    }

    impl Case {
        /// `k` rays: SDFs falling through a surface with noise (so some intervals rise and get
        /// opacity 0), plus, for `k >= 3`, a ray of huge SDF steps (saturated sigmoid, opacity 1,
        /// the transmittance floor) and a ray entirely inside.
        fn random(rng: &mut StdRng, k: usize, m: usize, beta: f32) -> Self {
            let mut sdf = Vec::with_capacity(k * m);
            let mut t = Vec::with_capacity(k * m);
            for ray in 0..k {
                let start = rng.random_range(0.5f32..1.5);
                let mut tt = rng.random_range(0.0f32..1.0);
                for j in 0..m {
                    tt += rng.random_range(0.05f32..0.4);
                    t.push(tt);
                    let v = match ray {
                        1 => {
                            if j < m / 2 {
                                50.0 / beta
                            } else {
                                -50.0 / beta
                            }
                        }
                        2 => -rng.random_range(0.1f32..2.0),
                        _ => start - 0.3 * j as f32 + rng.random_range(-0.2f32..0.2),
                    };
                    sdf.push(v);
                }
            }
            let colour = random(rng, 3 * k * m, 0.0, 1.0);
            let density = random(rng, k * m, 0.0, 3.0);
            Self { k, m, sdf, t, colour, density, beta }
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

        fn reference(&self) -> Ref {
            ref_composite(
                self.k,
                self.m,
                &to64(&self.sdf),
                &to64(&self.t),
                &to64(&self.colour),
                &to64(&self.density),
                f64::from(self.beta),
            )
        }
    }

    fn close(a: f64, b: f64, rel: f64, scale: f64) -> bool {
        (a - b).abs() <= rel * b.abs().max(scale)
    }

    const SAMPLES: [usize; 6] = [1, 2, 3, 5, 16, 33];
    const BETAS: [f32; 4] = [0.7, 5.0, 20.0, 300.0];

    #[test]
    fn forward_matches_the_f64_reference() {
        let mut rng = StdRng::seed_from_u64(11);
        for m in SAMPLES {
            for beta in BETAS {
                let case = Case::random(&mut rng, 5, m, beta);
                let out = composite_forward(&case.inputs()).unwrap();
                let want = case.reference();
                let pairs = [
                    ("depth", &out.depth, &want.depth),
                    ("colour", &out.colour, &want.colour),
                    ("density", &out.density, &want.density),
                    ("opacity", &out.opacity, &want.opacity),
                    ("weights", &out.weights, &want.weights),
                ];
                for (name, got, want) in pairs {
                    assert_eq!(got.len(), want.len());
                    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
                        assert!(
                            close(f64::from(g), w, 1e-5, 1.0),
                            "M {m} beta {beta} {name} {i}: {g} vs {w}"
                        );
                    }
                }
                for ray in out.weights.chunks(m) {
                    assert_eq!(ray[m - 1], 0.0, "the last weight is padding");
                }
            }
        }
    }

    #[test]
    fn single_sample_rays_have_no_opacity() {
        let case = Case::random(&mut StdRng::seed_from_u64(3), 4, 1, 10.0);
        let out = composite_forward(&case.inputs()).unwrap();
        assert!(out
            .weights
            .iter()
            .chain(&out.opacity)
            .chain(&out.depth)
            .chain(&out.colour)
            .all(|&v| v == 0.0));
        let ones = vec![1.0f32; 12];
        let g = CompositeOutputGrads {
            depth: Some(&ones[..4]),
            colour: Some(&ones),
            density: Some(&ones[..4]),
            opacity: Some(&ones[..4]),
            weights: Some(&ones[..4]),
        };
        let d = composite_backward(&case.inputs(), &g).unwrap();
        assert!(d.sdf.iter().chain(&d.t).chain(&d.colour).chain(&d.density).all(|&v| v == 0.0));
        assert_eq!(d.beta, 0.0);
    }

    /// Random probes `(depth, colour, density, opacity, weights)` of a `K`-ray, `M`-sample case.
    fn probes(rng: &mut StdRng, k: usize, m: usize) -> [Vec<f32>; 5] {
        [
            random(rng, k, -1.0, 1.0),
            random(rng, 3 * k, -1.0, 1.0),
            random(rng, k, -1.0, 1.0),
            random(rng, k, -1.0, 1.0),
            random(rng, k * m, -1.0, 1.0),
        ]
    }

    fn probe_loss(r: &Ref, p: &[Vec<f64>; 5]) -> f64 {
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        dot(&r.depth, &p[0])
            + dot(&r.colour, &p[1])
            + dot(&r.density, &p[2])
            + dot(&r.opacity, &p[3])
            + dot(&r.weights, &p[4])
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = StdRng::seed_from_u64(12);
        let mut checked = 0usize;
        for m in SAMPLES {
            for beta in BETAS {
                let case = Case::random(&mut rng, 4, m, beta);
                let p = probes(&mut rng, case.k, m);
                let grads = CompositeOutputGrads {
                    depth: Some(&p[0]),
                    colour: Some(&p[1]),
                    density: Some(&p[2]),
                    opacity: Some(&p[3]),
                    weights: Some(&p[4]),
                };
                let got = composite_backward(&case.inputs(), &grads).unwrap();
                let p64 = [to64(&p[0]), to64(&p[1]), to64(&p[2]), to64(&p[3]), to64(&p[4])];
                let mut base = [
                    to64(&case.sdf),
                    to64(&case.t),
                    to64(&case.colour),
                    to64(&case.density),
                    vec![f64::from(beta)],
                ];
                let eval = |b: &[Vec<f64>; 5]| {
                    let r = ref_composite(case.k, m, &b[0], &b[1], &b[2], &b[3], b[4][0]);
                    (probe_loss(&r, &p64), r.signature)
                };
                let (_, sig0) = eval(&base);
                let names = ["sdf", "t", "colour", "density", "beta"];
                let kernel: [Vec<f32>; 5] =
                    [got.sdf.clone(), got.t.clone(), got.colour.clone(), got.density.clone(), vec![got.beta]];
                for arg in 0..5 {
                    for i in 0..base[arg].len() {
                        let x = base[arg][i];
                        let h = 1e-6 * x.abs().max(1.0);
                        base[arg][i] = x + h;
                        let (up, su) = eval(&base);
                        base[arg][i] = x - h;
                        let (down, sd) = eval(&base);
                        base[arg][i] = x;
                        if su != sig0 || sd != sig0 {
                            continue; // a clamp boundary within the step
                        }
                        let fd = (up - down) / (2.0 * h);
                        let g = f64::from(kernel[arg][i]);
                        assert!(
                            close(g, fd, 1e-4, 1e-2),
                            "M {m} beta {beta}: d {}[{i}] = {g}, finite differences {fd}",
                            names[arg]
                        );
                        checked += 1;
                    }
                }
            }
        }
        assert!(checked > 2000, "{checked} derivatives checked");
    }

    #[test]
    fn saturated_and_clamped_regions_have_zero_sdf_gradient() {
        // Rising SDF (opacity ratio clamped to 0) and saturated sigmoids (|beta s| > 40).
        let sdf = [0.1f32, 0.5, 1.0, 100.0, 200.0, -100.0, -200.0];
        let m = sdf.len();
        let t: Vec<f32> = (0..m).map(|j| j as f32).collect();
        let (colour, density) = (vec![0.5f32; 3 * m], vec![1.0f32; m]);
        let inputs = CompositeInputs {
            rays: 1,
            samples: m,
            sdf: &sdf,
            t: &t,
            colour: &colour,
            density: &density,
            beta: 10.0,
        };
        let ones = [1.0f32; 3];
        let g = CompositeOutputGrads { depth: Some(&ones[..1]), colour: Some(&ones), ..Default::default() };
        let d = composite_backward(&inputs, &g).unwrap();
        // Samples 3..7 are saturated (no gradient through the sigmoid); the SDF rises from
        // sample 0 to sample 3, so the ratios of intervals 0, 1 and 2 are clamped to 0.
        assert_eq!(&d.sdf[3..], &[0.0; 4]);
        assert_eq!(&d.sdf[..3], &[0.0; 3]);
        let out = composite_forward(&inputs).unwrap();
        assert!(out.weights[4] > 0.99, "{:?}", out.weights);
    }

    fn run_all(case: &Case, p: &[Vec<f32>; 5]) -> Vec<u32> {
        let out = composite_forward(&case.inputs()).unwrap();
        let g = CompositeOutputGrads {
            depth: Some(&p[0]),
            colour: Some(&p[1]),
            density: Some(&p[2]),
            opacity: Some(&p[3]),
            weights: Some(&p[4]),
        };
        let d = composite_backward(&case.inputs(), &g).unwrap();
        [
            &out.depth,
            &out.colour,
            &out.density,
            &out.opacity,
            &out.weights,
            &d.sdf,
            &d.t,
            &d.colour,
            &d.density,
        ]
        .iter()
        .flat_map(|v| v.iter())
        .chain(std::iter::once(&d.beta))
        .map(|v| v.to_bits())
        .collect()
    }

    #[test]
    fn results_are_bitwise_identical_across_runs_and_thread_counts() {
        let mut rng = StdRng::seed_from_u64(13);
        let k = 5 * RAYS_PER_CHUNK + 17;
        let case = Case::random(&mut rng, k, 24, 12.0);
        let p = probes(&mut rng, k, 24);
        let first = run_all(&case, &p);
        assert_eq!(first, run_all(&case, &p));
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            assert_eq!(first, pool.install(|| run_all(&case, &p)), "{threads} threads");
        }
    }

    #[test]
    fn degenerate_sizes() {
        for (k, m) in [(0, 8), (3, 0), (0, 0)] {
            let (sdf, colour) = (vec![0.0f32; k * m], vec![0.0f32; 3 * k * m]);
            let inputs = CompositeInputs {
                rays: k,
                samples: m,
                sdf: &sdf,
                t: &sdf,
                colour: &colour,
                density: &sdf,
                beta: 3.0,
            };
            let out = composite_forward(&inputs).unwrap();
            assert_eq!((out.depth.len(), out.colour.len(), out.weights.len()), (k, 3 * k, k * m));
            assert!(out.depth.iter().chain(&out.colour).chain(&out.opacity).all(|&v| v == 0.0));
            let d = composite_backward(&inputs, &CompositeOutputGrads::default()).unwrap();
            assert_eq!((d.sdf.len(), d.colour.len(), d.beta), (k * m, 3 * k * m, 0.0));
        }
        // Two samples: one interval.
        let inputs = CompositeInputs {
            rays: 1,
            samples: 2,
            sdf: &[0.2, -0.2],
            t: &[1.0, 2.0],
            colour: &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
            density: &[1.0, 3.0],
            beta: 10.0,
        };
        let out = composite_forward(&inputs).unwrap();
        let w = out.weights[0];
        assert!(w > 0.7 && out.weights[1] == 0.0);
        assert!((out.depth[0] - 1.5 * w).abs() < 1e-6 && (out.density[0] - 2.0 * w).abs() < 1e-6);
        assert!((out.colour[0] - 0.5 * w).abs() < 1e-6 && (out.colour[1] - 0.5 * w).abs() < 1e-6);
    }

    #[test]
    fn shape_errors_name_the_argument() {
        let v = vec![0.0f32; 6];
        let c = vec![0.0f32; 18];
        let ok = CompositeInputs { rays: 2, samples: 3, sdf: &v, t: &v, colour: &c, density: &v, beta: 1.0 };
        assert!(composite_forward(&ok).is_ok());
        let what = |e: KernelError| match e {
            KernelError::Length { what, .. } | KernelError::Invalid { what, .. } => what,
        };
        let cases = [
            CompositeInputs { sdf: &v[..5], ..ok },
            CompositeInputs { t: &v[..5], ..ok },
            CompositeInputs { colour: &c[..17], ..ok },
            CompositeInputs { density: &c, ..ok },
        ];
        let names: Vec<_> = cases.iter().map(|i| what(composite_forward(i).unwrap_err())).collect();
        assert_eq!(names, ["sdf", "t", "colour", "density"]);
        let bad = CompositeOutputGrads { colour: Some(&v[..5]), ..Default::default() };
        assert_eq!(what(composite_backward(&ok, &bad).unwrap_err()), "grad colour");
        let bad = CompositeOutputGrads { weights: Some(&v[..5]), ..Default::default() };
        assert_eq!(what(composite_backward(&ok, &bad).unwrap_err()), "grad weights");
    }
}
