//! Analytic parameter counts and forward cost of a configuration.
//!
//! Multiply-accumulates (MACs) are counted for convolutions, linear layers and sampling taps
//! (4 per channel for bilinear `grid_sample`, 8 for trilinear lookup); normalisation,
//! activations, fusion statistics and other element-wise operations are not counted (they are a
//! few percent of the total). FLOPs are `2 x MACs`.

use std::fmt;

use crate::error::{invalid, ModelResult};
use crate::model::SslCounterConfig;

/// Parameter count and forward cost of a configuration for one multi-view frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelCost {
    /// Trainable parameters of the whole network.
    pub parameters: usize,
    /// Parameters of the backbone alone (the part a pretrained record would replace).
    pub backbone_parameters: usize,
    /// Views V of the frame.
    pub views: usize,
    /// Encoder MACs for all V views (backbone, pyramid neck, image density head).
    pub encoder_macs: u64,
    /// Bilinear sampling MACs of the lifting (all levels and views).
    pub lifting_macs: u64,
    /// MACs of the volume network.
    pub volume_macs: u64,
    /// MACs of the scene density (density field at every voxel centre).
    pub scene_density_macs: u64,
    /// MACs of one decoder query point: trilinear lookup and all three fields.
    pub field_macs_per_point: u64,
}

impl ModelCost {
    /// MACs of one frame's forward pass (encoder to scene density, no ray decoding).
    pub fn frame_macs(&self) -> u64 {
        self.encoder_macs + self.lifting_macs + self.volume_macs + self.scene_density_macs
    }

    /// FLOPs of one frame's forward pass, `2 x` [`ModelCost::frame_macs`].
    pub fn frame_flops(&self) -> u64 {
        2 * self.frame_macs()
    }

    /// FLOPs of decoding `points` ray samples (lookup and fields, forward only).
    pub fn decoder_flops(&self, points: usize) -> u64 {
        2 * self.field_macs_per_point * points as u64
    }
}

impl fmt::Display for ModelCost {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let g = |macs: u64| 2.0 * macs as f64 / 1e9;
        write!(
            f,
            "{} parameters ({} in the backbone); {} views: {:.3} GFLOP per frame \
             (encoder {:.3}, lifting {:.3}, volume {:.3}, scene density {:.3}); \
             {} FLOP per decoded point",
            self.parameters,
            self.backbone_parameters,
            self.views,
            g(self.frame_macs()),
            g(self.encoder_macs),
            g(self.lifting_macs),
            g(self.volume_macs),
            g(self.scene_density_macs),
            2 * self.field_macs_per_point
        )
    }
}

impl SslCounterConfig {
    /// Parameter count and forward cost for a frame of `views` views at the config's nominal
    /// `image_size` and `grid_dims`.
    pub fn cost(&self, views: usize) -> ModelResult<ModelCost> {
        self.cost_for(views, self.image_size, self.grid_dims)
    }

    /// Parameter count and forward cost for `views` views of `image_size = [H, W]` and a grid of
    /// `grid_dims = [nx, ny, nz]` cells.
    pub fn cost_for(
        &self,
        views: usize,
        image_size: [usize; 2],
        grid_dims: [usize; 3],
    ) -> ModelResult<ModelCost> {
        self.validate()?;
        if views == 0 || grid_dims.contains(&0) {
            return Err(invalid("frame", "at least one view and one voxel are needed"));
        }
        let cells: usize = grid_dims.iter().product();
        let trilinear = 8 * self.fields.feature_channels as u64;
        Ok(ModelCost {
            parameters: self.num_params(),
            backbone_parameters: self.encoder.backbone.num_params(),
            views,
            encoder_macs: views as u64 * self.encoder.macs(image_size),
            lifting_macs: self.lifting.macs(views, cells),
            volume_macs: self.volume.macs(grid_dims),
            scene_density_macs: cells as u64 * self.fields.density_macs_per_point(),
            field_macs_per_point: trilinear + self.fields.macs_per_point(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cost_grows_with_views_and_sums_its_parts() {
        let c = SslCounterConfig::tiny();
        let three = c.cost(3).unwrap();
        let five = c.cost(5).unwrap();
        assert_eq!(three.parameters, five.parameters);
        assert!(five.encoder_macs > three.encoder_macs);
        assert_eq!(five.volume_macs, three.volume_macs);
        assert_eq!(
            three.frame_flops(),
            2 * (three.encoder_macs + three.lifting_macs + three.volume_macs + three.scene_density_macs)
        );
        assert!(three.to_string().contains("GFLOP per frame"));
        assert!(c.cost(0).is_err());
    }
}
