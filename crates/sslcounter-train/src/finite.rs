//! Numerical safety checks of a training step: non-finite gradients are found before the
//! optimiser applies them (AdamW would spread one NaN into every weight it touches).

use burn::module::{AutodiffModule, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::backend::AutodiffBackend;
use burn::tensor::{ElementConversion, Tensor};

/// The path (module names joined by `.`) of the first parameter whose gradient holds NaN or an
/// infinity, or `None` when every gradient is finite.
///
/// The common case costs one host read: `g - g` is zero for finite values and NaN otherwise, so
/// the sum of `g - g` over every gradient is finite exactly when all of them are; only then is
/// each parameter looked at to name the culprit.
pub fn non_finite_gradient<B: AutodiffBackend, M: AutodiffModule<B>>(
    module: &M,
    grads: &GradientsParams,
) -> Option<String> {
    let mut sum = SumProbe::<B> { grads, total: None };
    module.visit(&mut sum);
    let total = sum.total?;
    let value: f64 = total.into_scalar().elem();
    if value.is_finite() {
        return None;
    }
    let mut find = FindProbe::<B> { grads, path: Vec::new(), found: None, backend: std::marker::PhantomData };
    module.visit(&mut find);
    Some(find.found.unwrap_or_else(|| "(unnamed parameter)".into()))
}

fn probe<B: AutodiffBackend, const D: usize>(
    grads: &GradientsParams,
    param: &Param<Tensor<B, D>>,
) -> Option<Tensor<B::InnerBackend, 1>> {
    let g = grads.get::<B::InnerBackend, D>(param.id)?;
    Some((g.clone() - g).sum())
}

struct SumProbe<'a, B: AutodiffBackend> {
    grads: &'a GradientsParams,
    total: Option<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for SumProbe<'_, B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(p) = probe(self.grads, param) {
            self.total = Some(match self.total.take() {
                Some(t) => t + p,
                None => p,
            });
        }
    }
}

struct FindProbe<'a, B: AutodiffBackend> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    found: Option<String>,
    backend: std::marker::PhantomData<B>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for FindProbe<'_, B> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if self.found.is_some() {
            return;
        }
        if let Some(p) = probe(self.grads, param) {
            let value: f64 = p.into_scalar().elem();
            if !value.is_finite() {
                let mut path = self.path.join(".");
                if path.is_empty() {
                    path = format!("parameter {}", param.id);
                }
                self.found = Some(path);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::{Autodiff, NdArray};
    use burn::module::Module;
    use burn::nn::{Linear, LinearConfig};

    type B = Autodiff<NdArray>;

    #[derive(Module, Debug)]
    struct Net<B: burn::tensor::backend::Backend> {
        first: Linear<B>,
        second: Linear<B>,
    }

    fn net() -> Net<B> {
        let device = Default::default();
        Net { first: LinearConfig::new(2, 2).init(&device), second: LinearConfig::new(2, 1).init(&device) }
    }

    fn grads_of(net: &Net<B>, input: [f32; 2], f: impl Fn(Tensor<B, 2>) -> Tensor<B, 2>) -> GradientsParams {
        let x = Tensor::<B, 2>::from_floats([input], &Default::default());
        let y = f(net.second.forward(net.first.forward(x)));
        GradientsParams::from_grads(y.sum().backward(), net)
    }

    #[test]
    fn finite_gradients_pass() {
        let net = net();
        let grads = grads_of(&net, [1.0, 2.0], |y| y * 2.0);
        assert_eq!(non_finite_gradient(&net, &grads), None);
    }

    #[test]
    fn a_finite_loss_with_an_infinite_gradient_is_caught_and_named() {
        let net = net();
        // sqrt at exactly zero: the loss is 0 (finite) but its gradient 1 / (2 sqrt(0)) is not.
        let grads = grads_of(&net, [1.0, 2.0], |y| (y.clone() - y).sqrt());
        let found = non_finite_gradient(&net, &grads).expect("the infinite gradient is found");
        // The NaN reaches every layer; the first visited is named.
        assert!(found.starts_with("first"), "{found}");
    }
}
