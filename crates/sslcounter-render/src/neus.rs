//! NeuS opacity from SDF samples, and weights from opacity.
//!
//! The paper's form (SSLCounter eq. 2, NeuS eq. 13):
//! `alpha_k = max((Phi(s_k) - Phi(s_{k+1})) / Phi(s_k), 0)` with `Phi(s) = sigmoid(beta s)`,
//! guarded as NeuS's code does: `((Phi_k - Phi_{k+1} + 1e-5) / (Phi_k + 1e-5)).clip(0, 1)`.
//!
//! **Last sample.** `M` samples bound `M - 1` intervals; `alpha_k` belongs to the interval
//! between samples `k` and `k + 1`. The alpha (and so the weight) tensors keep the sample layout
//! `[K, M]` with the last entry padded to 0: the last sample only closes the last interval.
//!
//! **Transmittance.** `T_i = prod_{k < i} max(1 - alpha_k, 1e-7)` is computed as
//! `exp(exclusive cumsum(log(max(1 - alpha, 1e-7))))`, the exclusive sum being the inclusive one
//! shifted by one sample. This avoids burn 0.21's `cumprod` backward (NaN at zero factors), is
//! finite for `alpha = 1` (`log(1e-7)`), and unlike NeuS's `1 - alpha + 1e-7` never lets `T`
//! exceed 1 (which would push a weight above 1 after a run of transparent intervals).

use burn::{
    config::Config,
    module::{Module, Param},
    tensor::{backend::Backend, Tensor},
};

/// The guard NeuS adds to numerator and denominator of the opacity ratio.
pub const ALPHA_GUARD: f64 = 1e-5;
/// The floor of `1 - alpha` inside the transmittance.
pub const TRANSMITTANCE_EPS: f64 = 1e-7;
/// `|beta s|` beyond which [`stable_sigmoid`] saturates (its value then differs from the exact
/// sigmoid by less than `1e-17`, and its gradient is zero).
pub const SIGMOID_LIMIT: f64 = 40.0;

/// Configuration of [`Sharpness`].
#[derive(Config, Debug)]
pub struct SharpnessConfig {
    /// Initial value of the stored parameter `v` (`beta = exp(10 v)`; NeuS uses 0.3, beta ~ 20).
    #[config(default = 0.3)]
    pub init_v: f64,
    /// Lower clamp of beta.
    #[config(default = 1e-6)]
    pub min_beta: f64,
    /// Upper clamp of beta.
    #[config(default = 1e6)]
    pub max_beta: f64,
}

impl SharpnessConfig {
    /// Builds the module on `device`.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Sharpness<B> {
        Sharpness {
            v: Param::from_tensor(Tensor::from_floats([self.init_v as f32], device)),
            min_beta: self.min_beta,
            max_beta: self.max_beta,
        }
    }
}

/// The learnable sharpness `beta` of the NeuS sigmoid, positive by parameterisation:
/// `beta = clamp(exp(10 v), min_beta, max_beta)`.
#[derive(Module, Debug)]
pub struct Sharpness<B: Backend> {
    /// The stored parameter `v`, `[1]`.
    pub v: Param<Tensor<B, 1>>,
    /// Lower clamp of beta.
    pub min_beta: f64,
    /// Upper clamp of beta.
    pub max_beta: f64,
}

impl<B: Backend> Sharpness<B> {
    /// `beta`, `[1]` (differentiable in `v` between the clamps).
    pub fn beta(&self) -> Tensor<B, 1> {
        (self.v.val() * 10.0).exp().clamp(self.min_beta, self.max_beta)
    }
}

/// `1 / (1 + exp(-x))` computed in the tensor's own precision with its argument clamped to
/// `[-SIGMOID_LIMIT, SIGMOID_LIMIT]`: finite value and gradient for any finite input, including
/// `beta s = +-1e12`. (burn's `sigmoid` runs in f32 whatever the float type, which would spoil
/// f64 gradient checks.)
///
/// The reciprocal is a division, not `Tensor::recip`: burn-ndarray 0.21's SIMD build computes
/// `recip` with the CPU's approximate reciprocal instruction (relative error up to about 3e-5),
/// which quantises `phi` near 1 into steps of about 3e-5, larger than the opacity's guard
/// `ALPHA_GUARD`, so the NeuS opacity of an interval in front of the surface came out up to
/// four times too large (see the test `sigmoid_near_saturation_is_accurate_in_f32`).
pub fn stable_sigmoid<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    let denominator = x.clamp(-SIGMOID_LIMIT, SIGMOID_LIMIT).neg().exp() + 1.0;
    denominator.ones_like() / denominator
}

/// NeuS opacity of every interval.
///
/// - `sdf`: `[K, M]`, SDF values at the samples (positive outside).
/// - `beta`: `[1]`, the sharpness.
/// - returns `[K, M]` in `[0, 1]`: entry `k < M - 1` is the opacity of the interval between
///   samples `k` and `k + 1`; entry `M - 1` is 0.
pub fn neus_alpha<B: Backend>(sdf: Tensor<B, 2>, beta: Tensor<B, 1>) -> Tensor<B, 2> {
    let [k, m] = sdf.dims();
    if m < 2 {
        return sdf.zeros_like();
    }
    let phi = stable_sigmoid(sdf * beta.reshape([1, 1])); // [K, M]
    let prev = phi.clone().slice([0..k, 0..m - 1]); // [K, M-1]
    let next = phi.slice([0..k, 1..m]); // [K, M-1]
    let alpha = ((prev.clone() - next + ALPHA_GUARD) / (prev + ALPHA_GUARD)).clamp(0.0, 1.0); // [K, M-1]
    let pad = Tensor::zeros([k, 1], &alpha.device());
    Tensor::cat(vec![alpha, pad], 1)
}

/// Exclusive transmittance `T_i = prod_{k < i} max(1 - alpha_k, 1e-7)` for `alpha` `[K, M]`,
/// returned as `[K, M]` with `T_0 = 1`.
pub fn exclusive_transmittance<B: Backend>(alpha: Tensor<B, 2>) -> Tensor<B, 2> {
    let [k, m] = alpha.dims();
    let log_keep = (alpha.neg() + 1.0).clamp_min(TRANSMITTANCE_EPS).log(); // [K, M]
    let zeros = Tensor::zeros([k, 1], &log_keep.device());
    if m < 2 {
        return zeros.exp();
    }
    let inclusive = log_keep.slice([0..k, 0..m - 1]).cumsum(1); // [K, M-1]
    Tensor::cat(vec![zeros, inclusive], 1).exp() // [K, M]
}

/// Compositing weights `w_i = T_i alpha_i`, `[K, M]`, from opacities `[K, M]` in `[0, 1]`.
///
/// Each weight is in `[0, 1]`; per ray they sum to at most 1 (plus `1e-7` for every interval
/// of opacity 1 after the first, from the transmittance floor, and rounding).
pub fn weights_from_alpha<B: Backend>(alpha: Tensor<B, 2>) -> Tensor<B, 2> {
    exclusive_transmittance(alpha.clone()) * alpha
}

/// NeuS weights `[K, M]` for SDF samples `[K, M]` and a tensor sharpness `beta` `[1]`.
pub fn neus_weights<B: Backend>(sdf: Tensor<B, 2>, beta: Tensor<B, 1>) -> Tensor<B, 2> {
    weights_from_alpha(neus_alpha(sdf, beta))
}

/// NeuS weights `[K, M]` at a fixed sharpness, detached: the guide of hierarchical
/// up-sampling (NeuS uses 64, 128, 256, 512 over four rounds).
pub fn neus_weights_fixed<B: Backend>(sdf: Tensor<B, 2>, beta: f64) -> Tensor<B, 2> {
    let beta = Tensor::from_floats([beta as f32], &sdf.device());
    neus_weights(sdf.detach(), beta).detach()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    type TestBackend = burn::backend::NdArray;

    fn to_vec<const D: usize>(t: Tensor<TestBackend, D>) -> Vec<f32> {
        t.into_data().to_vec().unwrap()
    }

    /// `1 - phi` near saturation, in f32, over more values than a SIMD register holds: within
    /// f32's spacing below 1 (6e-8) of the exact `e / (1 + e)`, `e = exp(-x)`. With
    /// `Tensor::recip` the workspace's SIMD build of burn-ndarray gave 3.05e-5 at x = 13.93
    /// (exactly 8.92e-7).
    #[test]
    fn sigmoid_near_saturation_is_accurate_in_f32() {
        let xs = [5.0f32, 11.86, 13.93, 17.0];
        let many: Vec<f32> = (0..64).map(|i| xs[i % 4]).collect();
        let phi = to_vec(stable_sigmoid(Tensor::<TestBackend, 1>::from_floats(
            many.as_slice(),
            &Default::default(),
        )));
        for (x, p) in many.iter().zip(&phi) {
            let e = (-f64::from(*x)).exp();
            let exact = e / (1.0 + e);
            let err = (1.0 - f64::from(*p) - exact).abs();
            assert!(err < 1.5e-7 + 1e-6 * exact, "x {x}: 1 - phi {} against {exact}", 1.0 - p);
        }
    }

    fn tensor2(v: Vec<f32>, k: usize, m: usize) -> Tensor<TestBackend, 2> {
        Tensor::from_data(TensorData::new(v, [k, m]), &Default::default())
    }

    #[test]
    fn sharpness_starts_at_neus_value_and_clamps() {
        let device = Default::default();
        let s = SharpnessConfig::new().init::<TestBackend>(&device);
        let beta = to_vec(s.beta())[0];
        assert!((beta - 3.0f32.exp()).abs() < 1e-3, "{beta}");
        let hi = SharpnessConfig::new().with_init_v(5.0).init::<TestBackend>(&device);
        assert_eq!(to_vec(hi.beta())[0], 1e6);
        let lo = SharpnessConfig::new().with_init_v(-5.0).init::<TestBackend>(&device);
        assert!((to_vec(lo.beta())[0] - 1e-6).abs() < 1e-12);
        assert_eq!(s.num_params(), 1);
    }

    #[test]
    fn alpha_matches_the_guarded_formula() {
        let sdf = vec![0.3f32, 0.1, -0.2, -0.25, 0.4];
        let beta = 7.0f32;
        let alpha =
            to_vec(neus_alpha(tensor2(sdf.clone(), 1, 5), Tensor::from_floats([beta], &Default::default())));
        let phi = |s: f32| 1.0 / (1.0 + (-beta * s).exp());
        for k in 0..4 {
            let want = ((phi(sdf[k]) - phi(sdf[k + 1]) + 1e-5) / (phi(sdf[k]) + 1e-5)).clamp(0.0, 1.0);
            assert!((alpha[k] - want).abs() < 1e-6);
        }
        // SDF increasing from -0.25 to 0.4: leaving the surface, no opacity.
        assert!(alpha[3] < 1e-4);
        assert_eq!(alpha[4], 0.0);
    }

    #[test]
    fn transmittance_is_an_exclusive_product() {
        let alpha = vec![0.2f32, 0.5, 1.0, 0.3, 0.0, 0.0];
        let t = to_vec(exclusive_transmittance(tensor2(alpha.clone(), 1, 6)));
        let mut want = 1.0f64;
        for i in 0..6 {
            assert!((f64::from(t[i]) - want).abs() < 1e-6, "{i}: {} vs {want}", t[i]);
            want *= (1.0 - f64::from(alpha[i])).max(1e-7);
        }
        let w = to_vec(weights_from_alpha(tensor2(alpha, 1, 6)));
        assert!((w[0] - 0.2).abs() < 1e-6 && (w[1] - 0.4).abs() < 1e-6 && (w[2] - 0.4).abs() < 1e-6);
        assert!(w[3] < 1e-6);
    }

    #[test]
    fn single_sample_rays_have_no_opacity() {
        let device = Default::default();
        let alpha = neus_alpha(tensor2(vec![0.5, -0.5], 2, 1), Tensor::from_floats([10.0], &device));
        assert_eq!(to_vec(alpha), vec![0.0, 0.0]);
        assert_eq!(to_vec(exclusive_transmittance(tensor2(vec![0.3, 1.0], 2, 1))), vec![1.0, 1.0]);
    }
}
