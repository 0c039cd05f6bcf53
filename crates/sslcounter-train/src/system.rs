//! The trained system: the SSLCounter network plus the renderer's learnable NeuS sharpness.

use burn::module::Module;
use burn::tensor::backend::Backend;
use sslcounter_model::{SslCounter, SslCounterConfig};
use sslcounter_render::{Sharpness, SharpnessConfig};

use crate::error::TrainError;

/// Everything the optimiser updates: the network (encoder, lifting, volume net, fields) and
/// `beta` of the NeuS opacity (`beta = exp(10 v)`, [`Sharpness`]).
#[derive(Module, Debug)]
pub struct System<B: Backend> {
    /// The SSLCounter network.
    pub network: SslCounter<B>,
    /// The learnable sharpness of the NeuS opacity.
    pub sharpness: Sharpness<B>,
}

impl<B: Backend> System<B> {
    /// Initialises the network from `config` and the sharpness at NeuS's `v0 = 0.3`.
    pub fn new(config: &SslCounterConfig, device: &B::Device) -> Result<Self, TrainError> {
        Ok(Self {
            network: config.init::<B>(device).map_err(TrainError::model)?,
            sharpness: SharpnessConfig::new().init(device),
        })
    }
}
