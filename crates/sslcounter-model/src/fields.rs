//! The decoder's fields (SSLCounter section 2.2): `phi_SDF(p, f) -> s`, `phi_RGB(p, f, d) -> c`
//! and `phi_Density(p, f) -> d`.
//!
//! - `p` is a point in the scene box's normalised coordinates (`[-1, 1]` on every axis, see
//!   [`sslcounter_geometry::voxel`]); it enters through a positional encoding with
//!   `position_frequencies` octaves (39 values for 6).
//! - `f` is the feature of the scene volume V at `p` (trilinear lookup,
//!   [`sslcounter_render::trilinear()`]).
//! - `d` is the unit viewing direction in world coordinates, encoded with `direction_frequencies`
//!   octaves (27 values for 4); only the colour depends on it.
//!
//! A shared trunk (`trunk_layers` ReLU layers over `[PE(p), f]`) feeds three heads. The layers
//! are burn `Linear` modules (checkpoints keep their layout); a forward pass concatenates their
//! weights and runs them as one operation, [`sslcounter_render::RenderOps::field_network`]
//! (a fused kernel on the CPU backends, burn tensor ops elsewhere).
//!
//! **SDF and its geometric initialisation.** `s(p) = (p_z - ground_z) + h_SDF(p, f)`: a fixed
//! plane term plus a learned residual whose output layer starts with weights in
//! `[-sdf_init_scale, sdf_init_scale]` and zero bias. At initialisation the field is therefore
//! (within about `sdf_init_scale` times the hidden activations' norm) the signed distance to the
//! ground plane `u_z = ground_z`, positive above it, in *normalised z units* (one unit is half the
//! box height), so NeuS rendering sees a well-posed surface from step one: rays that leave the
//! box through its floor are sampled past it ([`sslcounter_render::rays::FLOOR_MARGIN`]), so this
//! zero level lies inside their samples and they can become opaque. The residual can reshape it
//! freely during training.
//!
//! **Colour** `c = sigmoid(h_RGB(trunk, PE(d)))`, in `[0, 1]`.
//!
//! **Density** `d = softplus(h_Density(trunk))`, non-negative. Evaluated at the centres of the
//! model's voxel grid it is in *people per voxel* of that grid, so its sum over the grid is the
//! scene count (see [`crate::SslCounterOutput::scene_count`]). The output bias starts at the inverse
//! softplus of `init_density`.
//!
//! A ray composite `D_r = sum_i w_i d_i` of this field is therefore in people per voxel too;
//! the trainer compares the field with the encoder's image density (people per map cell) by
//! integrating it along each ray over the cone of the ray's map cell
//! (`sslcounter_train::losses::density_per_cell`).

use burn::config::Config;
use burn::module::{Initializer, Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use sslcounter_render::fields::{field_network, FieldMethod, FieldNetShape, HeadShape};
use sslcounter_render::RenderOps;

use crate::blocks::{encoded_width, inverse_softplus, softplus, Mlp, MlpConfig};
use crate::error::{invalid, ModelError, ModelResult};

/// The three fields and their shared trunk.
#[derive(Config, Debug)]
pub struct FieldsConfig {
    /// Channels `C` of the volume feature `f`.
    pub feature_channels: usize,
    /// Hidden width of the trunk and the heads.
    pub hidden: usize,
    /// ReLU layers of the shared trunk (0: the heads read `[PE(p), f]` directly).
    #[config(default = 1)]
    pub trunk_layers: usize,
    /// Hidden ReLU layers of each head before its output layer.
    #[config(default = 1)]
    pub head_layers: usize,
    /// Octaves of the position encoding (`3 + 6 L` values).
    #[config(default = 6)]
    pub position_frequencies: usize,
    /// Octaves of the direction encoding (`3 + 6 L` values).
    #[config(default = 4)]
    pub direction_frequencies: usize,
    /// Height of the ground plane in normalised box coordinates (`-1` is the box's floor).
    #[config(default = -1.0)]
    pub ground_z: f64,
    /// Half-range of the uniform initialisation of the SDF residual's output weights.
    #[config(default = 1e-3)]
    pub sdf_init_scale: f64,
    /// Density (people per voxel) the density head predicts at initialisation.
    #[config(default = 1e-4)]
    pub init_density: f64,
}

/// See [`FieldsConfig`].
#[derive(Module, Debug)]
pub struct Fields<B: Backend> {
    /// Shared trunk layers, each followed by a ReLU.
    pub trunk: Vec<Linear<B>>,
    /// SDF residual head.
    pub sdf: Mlp<B>,
    /// Colour head (its input also holds the direction encoding).
    pub rgb: Mlp<B>,
    /// Density head.
    pub density: Mlp<B>,
    /// Octaves of the position encoding.
    pub position_frequencies: usize,
    /// Octaves of the direction encoding.
    pub direction_frequencies: usize,
    /// Ground-plane height of the SDF's plane term, normalised units.
    pub ground_z: f64,
    /// Implementation of the network ([`FieldMethod`]; the same values to rounding). A run-time
    /// choice, not part of the config or the record: [`FieldsConfig::init`] picks the default
    /// (fused where the backend has the kernel); set it on the module to compare.
    #[module(skip)]
    pub method: FieldMethod,
}

/// Per-point outputs of the fields.
#[derive(Debug, Clone)]
pub struct FieldOutputs<B: Backend> {
    /// Signed distance `[N, 1]`, normalised z units, positive above the surface.
    pub sdf: Tensor<B, 2>,
    /// Colour `[N, 3]` in `[0, 1]`.
    pub rgb: Tensor<B, 2>,
    /// Scene density `[N, 1]`, non-negative (people per voxel of the model's grid).
    pub density: Tensor<B, 2>,
}

impl FieldsConfig {
    /// Width of the trunk's output (the heads' input).
    fn trunk_width(&self) -> usize {
        if self.trunk_layers == 0 {
            self.trunk_input()
        } else {
            self.hidden
        }
    }

    fn trunk_input(&self) -> usize {
        encoded_width(self.position_frequencies) + self.feature_channels
    }

    fn head(&self, d_output: usize) -> MlpConfig {
        MlpConfig::new(self.trunk_width(), self.hidden, self.head_layers, d_output)
    }

    fn rgb_head(&self) -> MlpConfig {
        MlpConfig::new(
            self.trunk_width() + encoded_width(self.direction_frequencies),
            self.hidden,
            self.head_layers,
            3,
        )
    }

    /// Checks the sizes and initial values.
    pub fn validate(&self) -> ModelResult<()> {
        if self.feature_channels == 0 || self.hidden == 0 {
            return Err(invalid("fields", "feature channels and hidden width must be at least 1"));
        }
        if !(self.init_density > 0.0 && self.init_density.is_finite()) {
            return Err(invalid(
                "fields.init_density",
                format!("{} is not a positive density", self.init_density),
            ));
        }
        if !(self.sdf_init_scale >= 0.0 && self.sdf_init_scale.is_finite()) {
            return Err(invalid("fields.sdf_init_scale", "must be finite and non-negative"));
        }
        if !self.ground_z.is_finite() {
            return Err(invalid("fields.ground_z", "must be finite"));
        }
        Ok(())
    }

    /// Builds the fields with the geometric initialisation described in the module docs.
    pub fn init<B: Backend>(&self, device: &B::Device) -> Fields<B> {
        let mut trunk = Vec::with_capacity(self.trunk_layers);
        let mut width = self.trunk_input();
        for _ in 0..self.trunk_layers {
            trunk.push(LinearConfig::new(width, self.hidden).init(device));
            width = self.hidden;
        }
        let sdf_cfg = self.head(1);
        let mut sdf = sdf_cfg.init(device);
        let last = if self.head_layers == 0 { self.trunk_width() } else { self.hidden };
        let s = self.sdf_init_scale;
        let mut out = LinearConfig::new(last, 1)
            .with_initializer(Initializer::Uniform { min: -s, max: s })
            .init(device);
        out.bias = Some(Param::from_tensor(Tensor::zeros([1], device)));
        sdf.output = out;

        let mut density = self.head(1).init(device);
        let bias = inverse_softplus(self.init_density);
        density.output.bias = Some(Param::from_tensor(Tensor::full([1], bias, device)));
        Fields {
            trunk,
            sdf,
            rgb: self.rgb_head().init(device),
            density,
            position_frequencies: self.position_frequencies,
            direction_frequencies: self.direction_frequencies,
            ground_z: self.ground_z,
            method: FieldMethod::default(),
        }
    }

    /// Parameters of the fields.
    pub fn num_params(&self) -> usize {
        let mut trunk = 0;
        let mut width = self.trunk_input();
        for _ in 0..self.trunk_layers {
            trunk += width * self.hidden + self.hidden;
            width = self.hidden;
        }
        trunk + 2 * self.head(1).num_params() + self.rgb_head().num_params()
    }

    /// Multiply-accumulates of the trunk for one point.
    pub fn trunk_macs_per_point(&self) -> u64 {
        let mut macs = 0;
        let mut width = self.trunk_input();
        for _ in 0..self.trunk_layers {
            macs += width * self.hidden;
            width = self.hidden;
        }
        macs as u64
    }

    /// Multiply-accumulates of the density alone (trunk and density head) for one point.
    pub fn density_macs_per_point(&self) -> u64 {
        self.trunk_macs_per_point() + self.head(1).macs_per_row()
    }

    /// Multiply-accumulates of all three fields for one point (trunk once, three heads).
    pub fn macs_per_point(&self) -> u64 {
        self.trunk_macs_per_point() + 2 * self.head(1).macs_per_row() + self.rgb_head().macs_per_row()
    }
}

/// Which heads a forward pass evaluates (the output columns, in this order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Heads {
    /// SDF, density, colour: `[N, 5]`.
    All,
    /// SDF alone: `[N, 1]`.
    Sdf,
    /// Density alone: `[N, 1]`.
    Density,
}

/// A linear layer's weight `[in, out]` and bias `[out]`, flattened, for the flat parameters.
fn flat_layer<B: Backend>(layer: &Linear<B>, parts: &mut Vec<Tensor<B, 1>>) {
    let weight = layer.weight.val();
    let [_, outputs] = weight.dims();
    parts.push(weight.flatten(0, 1));
    parts.push(match &layer.bias {
        Some(b) => b.val(),
        None => Tensor::zeros([outputs], &layer.weight.device()),
    });
}

/// The output widths of a head's hidden layers.
fn hidden_widths<B: Backend>(mlp: &Mlp<B>) -> Vec<usize> {
    mlp.hidden.iter().map(|l| l.weight.dims()[1]).collect()
}

impl<B: RenderOps> Fields<B> {
    /// The network's shape for `heads`, and its parameters in that shape's flat layout.
    fn network(&self, features: usize, heads: Heads) -> (FieldNetShape, Tensor<B, 1>) {
        let mut parts = Vec::new();
        for layer in &self.trunk {
            flat_layer(layer, &mut parts);
        }
        let picked: &[(&Mlp<B>, bool)] = match heads {
            Heads::All => &[(&self.sdf, false), (&self.density, false), (&self.rgb, true)],
            Heads::Sdf => &[(&self.sdf, false)],
            Heads::Density => &[(&self.density, false)],
        };
        let mut shapes = Vec::with_capacity(picked.len());
        for &(mlp, direction) in picked {
            for layer in &mlp.hidden {
                flat_layer(layer, &mut parts);
            }
            flat_layer(&mlp.output, &mut parts);
            let outputs = mlp.output.weight.dims()[1];
            shapes.push(HeadShape { hidden: hidden_widths(mlp), outputs, direction });
        }
        let shape = FieldNetShape {
            position_levels: self.position_frequencies,
            direction_levels: self.direction_frequencies,
            feature_channels: features,
            trunk: self.trunk.iter().map(|l| l.weight.dims()[1]).collect(),
            heads: shapes,
        };
        (shape, Tensor::cat(parts, 0))
    }

    /// The picked heads' raw outputs at normalised points `[N, 3]` with features `[N, C]` (and
    /// directions `[N, 3]` for the colour).
    fn raw(
        &self,
        heads: Heads,
        points: Tensor<B, 2>,
        features: Tensor<B, 2>,
        directions: Option<Tensor<B, 2>>,
    ) -> ModelResult<Tensor<B, 2>> {
        let (shape, params) = self.network(features.dims()[1], heads);
        field_network(self.method, &shape, params, points, features, directions).map_err(ModelError::from)
    }

    /// The SDF's plane term `p_z - ground_z` `[N, 1]` of points `[N, 3]`.
    fn plane(&self, points: Tensor<B, 2>) -> Tensor<B, 2> {
        points.narrow(1, 2, 1) - self.ground_z
    }

    /// All three fields at normalised points `[N, 3]` with volume features `[N, C]` and unit
    /// directions `[N, 3]`.
    pub fn forward(
        &self,
        points: Tensor<B, 2>,
        features: Tensor<B, 2>,
        directions: Tensor<B, 2>,
    ) -> ModelResult<FieldOutputs<B>> {
        let out = self.raw(Heads::All, points.clone(), features, Some(directions))?; // [N, 5]
        Ok(FieldOutputs {
            sdf: self.plane(points) + out.clone().narrow(1, 0, 1),
            density: softplus(out.clone().narrow(1, 1, 1)),
            rgb: sigmoid(out.narrow(1, 2, 3)),
        })
    }

    /// The SDF alone at normalised points `[N, 3]` with features `[N, C]`; `[N, 1]`.
    pub fn sdf(&self, points: Tensor<B, 2>, features: Tensor<B, 2>) -> ModelResult<Tensor<B, 2>> {
        let raw = self.raw(Heads::Sdf, points.clone(), features, None)?;
        Ok(self.plane(points) + raw)
    }

    /// The density alone at normalised points `[N, 3]` with features `[N, C]`; `[N, 1]`,
    /// non-negative.
    pub fn density(&self, points: Tensor<B, 2>, features: Tensor<B, 2>) -> ModelResult<Tensor<B, 2>> {
        Ok(softplus(self.raw(Heads::Density, points, features, None)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;
    use burn::tensor::Distribution;

    type TestBackend = NdArray;

    fn values<const D: usize>(t: Tensor<TestBackend, D>) -> Vec<f32> {
        t.into_data().convert::<f32>().to_vec().unwrap()
    }

    #[test]
    fn shapes_ranges_and_parameter_count() {
        let d = Default::default();
        for (trunk, heads) in [(0, 0), (1, 1), (2, 2)] {
            let cfg = FieldsConfig::new(8, 16).with_trunk_layers(trunk).with_head_layers(heads);
            let fields = cfg.init::<TestBackend>(&d);
            assert_eq!(fields.num_params(), cfg.num_params());
            let p = Tensor::<TestBackend, 2>::random([50, 3], Distribution::Uniform(-1.0, 1.0), &d);
            let f = Tensor::<TestBackend, 2>::random([50, 8], Distribution::Normal(0.0, 3.0), &d);
            let dir = Tensor::<TestBackend, 2>::random([50, 3], Distribution::Uniform(-1.0, 1.0), &d);
            let out = fields.forward(p.clone(), f.clone(), dir).unwrap();
            assert_eq!(out.sdf.dims(), [50, 1]);
            assert_eq!(out.rgb.dims(), [50, 3]);
            assert_eq!(out.density.dims(), [50, 1]);
            assert!(values(out.rgb).iter().all(|c| (0.0..=1.0).contains(c)));
            let density = values(out.density.clone());
            assert!(density.iter().all(|x| *x >= 0.0));
            assert_eq!(values(fields.density(p.clone(), f.clone()).unwrap()), density);
            assert_eq!(values(fields.sdf(p, f).unwrap()), values(out.sdf));
        }
    }

    /// The fused network (the test backend, ndarray f32, has the kernel) and the burn reference
    /// give the same fields and the same parameter and feature gradients.
    #[test]
    fn fused_and_reference_methods_agree() {
        use burn::backend::Autodiff;
        type Ad = Autodiff<TestBackend>;
        let d = Default::default();
        let cfg = FieldsConfig::new(6, 12).with_position_frequencies(3).with_direction_frequencies(2);
        let fused = cfg.init::<Ad>(&d);
        let p = Tensor::<Ad, 2>::random([70, 3], Distribution::Uniform(-1.0, 1.0), &d);
        let f = Tensor::<Ad, 2>::random([70, 6], Distribution::Normal(0.0, 1.0), &d);
        let dir = Tensor::<Ad, 2>::random([70, 3], Distribution::Uniform(-1.0, 1.0), &d);
        // burn draws parameters on first access: a forward pass draws them all, so that the
        // copy below shares them.
        let _ = fused.forward(p.clone(), f.clone(), dir.clone()).unwrap();
        let reference = Fields { method: FieldMethod::Reference, ..fused.clone() };
        let run = |fields: &Fields<Ad>| {
            let f = f.clone().require_grad();
            let out = fields.forward(p.clone(), f.clone(), dir.clone()).unwrap();
            let loss = out.sdf.clone().sum() * 0.3
                + out.rgb.clone().powi_scalar(2).sum()
                + out.density.clone().sum();
            let grads = loss.backward();
            let trunk = fields.trunk[0].weight.grad(&grads).unwrap();
            let rgb = fields.rgb.output.weight.grad(&grads).unwrap();
            (out.sdf.inner(), out.rgb.inner(), out.density.inner(), f.grad(&grads).unwrap(), trunk, rgb)
        };
        let close = |a: Vec<f32>, b: Vec<f32>, what: &str| {
            let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let diff = a.iter().zip(&b).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(diff <= 1e-5 * scale, "{what}: {diff}");
        };
        let (a, b) = (run(&fused), run(&reference));
        close(values(a.0), values(b.0), "sdf");
        close(values(a.1), values(b.1), "rgb");
        close(values(a.2), values(b.2), "density");
        close(values(a.3), values(b.3), "feature gradient");
        close(values(a.4), values(b.4), "trunk weight gradient");
        close(values(a.5), values(b.5), "colour head weight gradient");
    }
}
