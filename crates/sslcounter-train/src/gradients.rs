//! What each loss term pulls on: the norm of one term's gradient over each part of the system.
//!
//! The SSL terms share parameters with the count: the colour and depth terms reach the scene
//! density only through the fields' shared trunk and the volume network beneath it. Comparing
//! each term's gradient norm over the encoder, the lifting, the 3D network, the fields' trunk
//! and each head says which term shapes the features the count is read from
//! ([`term_gradient_norms`]; the command line's `sslcounter gradients` runs it on a run's
//! checkpoint or its initial weights).

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{ElementConversion, Tensor};
use sslcounter_data::{Frame, Labels};
use sslcounter_geometry::VoxelGrid;
use sslcounter_render::RenderOps;

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::step::{frame_losses, StepKind};
use crate::system::System;
use crate::terms::LossTerm;

/// One weighted loss term of one frame and the L2 norm of its gradient per parameter group.
#[derive(Debug, Clone, PartialEq)]
pub struct TermGradient {
    /// The term.
    pub term: LossTerm,
    /// Its weighted value (as logged in training).
    pub value: f64,
    /// `(group, ||d value / d params of the group||_2)`, in [`parameter_group`]'s order of first
    /// appearance in the system; a group the term does not reach has norm 0.
    pub norms: Vec<(String, f64)>,
}

/// The parameter group of a parameter's dotted module path in [`System`]: the network's
/// top-level module (`encoder`, `lifting`, `volume_net`), or for the fields the part
/// (`fields.trunk`, `fields.sdf`, `fields.rgb`, `fields.density`); `sharpness` for the NeuS
/// sharpness.
pub fn parameter_group(path: &[String]) -> String {
    let path: Vec<&str> = path.iter().map(String::as_str).skip_while(|p| *p == "network").collect();
    match path.as_slice() {
        ["fields", part, ..] => format!("fields.{part}"),
        [first, ..] => (*first).to_string(),
        [] => "root".to_string(),
    }
}

/// Sums the squared gradient of every float parameter per group.
struct GroupSquares<'a, B: AutodiffBackend> {
    grads: &'a B::Gradients,
    path: Vec<String>,
    order: Vec<String>,
    squares: BTreeMap<String, f64>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for GroupSquares<'_, B> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let group = parameter_group(&self.path);
        let square =
            param.val().grad(self.grads).map_or(0.0, |g| g.powi_scalar(2).sum().into_scalar().elem::<f64>());
        if !self.squares.contains_key(&group) {
            self.order.push(group.clone());
        }
        *self.squares.entry(group).or_insert(0.0) += square;
    }
}

/// The gradient norm of every loss term `frame_losses` computes for `frame` (with `kind`), per
/// parameter group of `system`. Each term is differentiated on its own forward pass (the same
/// rays, drawn from `kind.seed`), so the terms do not share one backward graph.
///
/// `config` must be resolved against the dataset's prior kind when the depth term is on
/// ([`TrainConfig::resolved_for`]).
pub fn term_gradient_norms<B: RenderOps + AutodiffBackend>(
    system: &System<B>,
    config: &TrainConfig,
    frame: &Frame,
    labels: Option<&Labels>,
    grid: &VoxelGrid,
    kind: StepKind,
    device: &B::Device,
) -> Result<Vec<TermGradient>, TrainError> {
    let mut out: Vec<TermGradient> = Vec::new();
    let mut names: Vec<LossTerm> = Vec::new();
    // Pass `i` differentiates the `i`-th term; the first pass also says which terms there are.
    loop {
        let losses = frame_losses(system, config, frame, labels, grid, kind, device)?;
        let these: Vec<LossTerm> = losses.terms.iter().map(|(t, _)| *t).collect();
        if out.is_empty() {
            names = these;
        } else if these != names {
            return Err(TrainError::config(
                "loss terms",
                format!("a second pass over the frame computed {these:?}, the first {names:?}"),
            ));
        }
        let Some((term, value)) = losses.terms.into_iter().nth(out.len()) else { break };
        let scalar = value.clone().into_scalar().elem::<f64>();
        let grads = value.backward();
        let mut visitor = GroupSquares::<B> {
            grads: &grads,
            path: Vec::new(),
            order: Vec::new(),
            squares: BTreeMap::new(),
        };
        system.visit(&mut visitor);
        let norms = visitor.order.iter().map(|g| (g.clone(), visitor.squares[g].sqrt())).collect();
        out.push(TermGradient { term, value: scalar, norms });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn path(p: &[&str]) -> Vec<String> {
        p.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn groups_are_the_top_level_modules_and_the_field_parts() {
        assert_eq!(parameter_group(&path(&["network", "encoder", "backbone", "0", "weight"])), "encoder");
        assert_eq!(parameter_group(&path(&["network", "fields", "trunk", "0", "weight"])), "fields.trunk");
        assert_eq!(
            parameter_group(&path(&["network", "fields", "density", "output", "bias"])),
            "fields.density"
        );
        assert_eq!(parameter_group(&path(&["network", "volume_net", "blocks"])), "volume_net");
        assert_eq!(parameter_group(&path(&["sharpness", "v"])), "sharpness");
    }
}
