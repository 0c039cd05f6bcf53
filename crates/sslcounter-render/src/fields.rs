//! The decoder's field network as one operation: positional encodings, the shared trunk and the
//! heads (SSLCounter section 2.2), with their parameters in one flat tensor.
//!
//! `sslcounter_model::fields::Fields` owns the layers (burn `Linear` modules, so checkpoints keep
//! their layout) and calls [`crate::RenderOps::field_network`] with the layers' weights and
//! biases concatenated in the order of [`FieldNetShape`] (each layer its weight `[in, out]`
//! row-major, then its bias). The operation returns the heads' raw outputs; the model applies the
//! SDF's plane term, the density's softplus and the colour's sigmoid to their columns. The
//! reference here is written with burn tensor ops; the CPU backends run the fused kernel of
//! `sslcounter-kernels` (see [`crate::ops`]).

use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};
pub use sslcounter_kernels::fields::encoded_width;
use sslcounter_kernels::fields::frequencies;
pub use sslcounter_kernels::{FieldNetShape, HeadShape};

use crate::error::{check_shape, RenderError, Result};
use crate::ops::RenderOps;

/// Which implementation [`field_network`] uses. Both compute the same outputs (to rounding).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum FieldMethod {
    /// The backend's [`RenderOps::field_network`] (the default): the fused CPU kernel on
    /// burn-ndarray (f32) and burn-flex, one autodiff node with a hand-written backward under
    /// `Autodiff`, and [`field_network_reference`] on the other backends.
    #[default]
    Fused,
    /// [`field_network_reference`] on every backend (burn tensor ops).
    Reference,
}

/// The field network with the chosen implementation; shapes as [`field_network_reference`].
pub fn field_network<B: RenderOps>(
    method: FieldMethod,
    shape: &FieldNetShape,
    params: Tensor<B, 1>,
    points: Tensor<B, 2>,
    features: Tensor<B, 2>,
    directions: Option<Tensor<B, 2>>,
) -> Result<Tensor<B, 2>> {
    match method {
        FieldMethod::Fused => B::field_network(shape, params, points, features, directions),
        FieldMethod::Reference => field_network_reference(shape, params, points, features, directions),
    }
}

/// NeRF positional encoding of 3-vectors.
///
/// `x` is `[N, 3]`; returns `[N, 3 + 6 L]` laid out as `[x, sin(2^0 pi x), ..., sin(2^(L-1) pi
/// x), cos(2^0 pi x), ..., cos(2^(L-1) pi x)]` (each block 3 wide, frequency-major). `L = 0`
/// returns `x` itself.
pub fn positional_encoding<B: Backend>(x: Tensor<B, 2>, levels: usize) -> Tensor<B, 2> {
    if levels == 0 {
        return x;
    }
    let [n, d] = x.dims();
    let freqs =
        Tensor::<B, 1>::from_floats(frequencies(levels).as_slice(), &x.device()).reshape([1, levels, 1]);
    let scaled = x.clone().reshape([n, 1, d]) * freqs; // [N, L, 3]
    let sin = scaled.clone().sin().reshape([n, levels * d]);
    let cos = scaled.cos().reshape([n, levels * d]);
    Tensor::cat(vec![x, sin, cos], 1) // [N, 3 + 6 L]
}

/// Checks a field-network call: `points [N, 3]`, `features [N, C]`, `directions [N, 3]` when a
/// head reads them, `params [P]` with `P = shape.param_count()`, at least one head.
pub fn check_field_shapes<B: Backend>(
    shape: &FieldNetShape,
    params: &Tensor<B, 1>,
    points: &Tensor<B, 2>,
    features: &Tensor<B, 2>,
    directions: Option<&Tensor<B, 2>>,
) -> Result<()> {
    let n = points.dims()[0];
    check_shape("points", &points.dims(), &[None, Some(3)])?;
    check_shape("features", &features.dims(), &[Some(n), Some(shape.feature_channels)])?;
    check_shape("params", &params.dims(), &[Some(shape.param_count())])?;
    if shape.heads.is_empty() {
        return Err(RenderError::Invalid {
            name: "field network",
            detail: "it needs at least one head".into(),
        });
    }
    if shape.needs_directions() {
        let d = directions.ok_or(RenderError::Invalid {
            name: "directions",
            detail: "a head reads the view direction but none was given".into(),
        })?;
        check_shape("directions", &d.dims(), &[Some(n), Some(3)])?;
    }
    Ok(())
}

/// One layer `x W + b` (with a ReLU if `relu`) read from the flat parameters at `offset`;
/// returns the output and the offset after the layer.
fn layer<B: Backend>(
    params: &Tensor<B, 1>,
    offset: usize,
    x: Tensor<B, 2>,
    outputs: usize,
    relu_after: bool,
) -> (Tensor<B, 2>, usize) {
    let inputs = x.dims()[1];
    let w = params.clone().narrow(0, offset, inputs * outputs).reshape([inputs, outputs]);
    let b = params.clone().narrow(0, offset + inputs * outputs, outputs).reshape([1, outputs]);
    let y = x.matmul(w) + b; // [N, outputs]
    (if relu_after { relu(y) } else { y }, offset + inputs * outputs + outputs)
}

/// The field network with burn tensor ops: the heads' raw outputs `[N, shape.outputs()]`.
///
/// - `params`: `[P]`, the flat layout of [`FieldNetShape`].
/// - `points`: `[N, 3]` normalised; `features`: `[N, C]`; `directions`: `[N, 3]` unit vectors
///   (only read by heads with `direction`).
pub fn field_network_reference<B: Backend>(
    shape: &FieldNetShape,
    params: Tensor<B, 1>,
    points: Tensor<B, 2>,
    features: Tensor<B, 2>,
    directions: Option<Tensor<B, 2>>,
) -> Result<Tensor<B, 2>> {
    check_field_shapes(shape, &params, &points, &features, directions.as_ref())?;
    let pe = positional_encoding(points, shape.position_levels); // [N, 3 + 6 L]
    let mut h = Tensor::cat(vec![pe, features], 1); // [N, 3 + 6 L + C]
    let mut offset = 0;
    for &w in &shape.trunk {
        (h, offset) = layer(&params, offset, h, w, true);
    }
    let pe_d = directions
        .filter(|_| shape.needs_directions())
        .map(|d| positional_encoding(d, shape.direction_levels)); // [N, 3 + 6 L_d]
    let mut outputs = Vec::with_capacity(shape.heads.len());
    for head in &shape.heads {
        let mut x = match (&pe_d, head.direction) {
            (Some(pe_d), true) => Tensor::cat(vec![h.clone(), pe_d.clone()], 1),
            _ => h.clone(),
        };
        for &w in &head.hidden {
            (x, offset) = layer(&params, offset, x, w, true);
        }
        (x, offset) = layer(&params, offset, x, head.outputs, false);
        outputs.push(x);
    }
    Ok(Tensor::cat(outputs, 1)) // [N, outputs]
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    type Cpu = NdArray<f32>;

    #[test]
    fn positional_encoding_layout() {
        let d = Default::default();
        let x = Tensor::<Cpu, 2>::from_floats([[0.25, -0.5, 1.0]], &d);
        let e: Vec<f32> = positional_encoding(x, 2).into_data().to_vec().unwrap();
        assert_eq!(e.len(), encoded_width(2));
        assert_eq!((encoded_width(6), encoded_width(4)), (39, 27));
        assert_eq!(&e[..3], &[0.25, -0.5, 1.0]);
        let pi = std::f32::consts::PI;
        // sin(2 pi * 0.25) is the second frequency block's first entry.
        assert!((e[6] - (2.0 * pi * 0.25).sin()).abs() < 1e-6);
        assert!((e[9 + 3 + 1] - (2.0 * pi * -0.5).cos()).abs() < 1e-6);
    }

    #[test]
    fn bad_shapes_are_errors() {
        let d = Default::default();
        let shape = FieldNetShape {
            position_levels: 1,
            direction_levels: 1,
            feature_channels: 2,
            trunk: vec![4],
            heads: vec![HeadShape { hidden: vec![], outputs: 3, direction: true }],
        };
        let params = Tensor::<Cpu, 1>::zeros([shape.param_count()], &d);
        let points = Tensor::<Cpu, 2>::zeros([5, 3], &d);
        let features = Tensor::<Cpu, 2>::zeros([5, 2], &d);
        let out = field_network_reference(&shape, params.clone(), points.clone(), features.clone(), None);
        assert!(matches!(out, Err(RenderError::Invalid { name: "directions", .. })));
        let wrong = Tensor::<Cpu, 2>::zeros([5, 3], &d);
        let out = field_network_reference(&shape, params.clone(), points.clone(), wrong, None);
        assert!(matches!(out, Err(RenderError::Shape { what: "features", .. })));
        let dirs = Tensor::<Cpu, 2>::zeros([5, 3], &d);
        let out = field_network_reference(&shape, params, points, features, Some(dirs)).unwrap();
        assert_eq!(out.dims(), [5, 3]);
    }
}
