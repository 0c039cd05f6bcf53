//! The library is generic over burn backends: write a function once for any backend with the
//! renderer's operations (`B: RenderOps`, implemented for ndarray, flex and wgpu by
//! `sslcounter-render`'s features of those names) and pick the backend at the call site. This example runs the tiny network's forward pass on the
//! ndarray backend; the `sslcounter` binary shows the same with `--backend flex|wgpu` when built
//! with `--features flex` or `--features wgpu`.
//!
//! ```text
//! cargo run --release --example switch_backends
//! ```

use burn::tensor::{Tensor, TensorData};
use sslcounter_data::{generate, Preset, Size, SynthConfig};
use sslcounter_model::SslCounterConfig;
use sslcounter_render::RenderOps;
use sslcounter_train::trainer::frame_grid;

/// Predicted scene count of one frame on any backend.
fn scene_count<B: RenderOps>(device: &B::Device) -> anyhow::Result<f32> {
    let dataset = generate(&SynthConfig::preset(Preset::Pets, Size::Tiny, 0))?;
    let frame = dataset.samples[0].frame();
    let mut config = SslCounterConfig::tiny();
    config.volume.depth = dataset.density.volume_cells[2];
    let model = config.init::<B>(device)?;
    let (w, h) = (frame.views[0].image.width as usize, frame.views[0].image.height as usize);
    let pixels: Vec<f32> = frame.views.iter().flat_map(|v| v.image.to_chw_f32()).collect();
    let images = Tensor::<B, 4>::from_data(TensorData::new(pixels, [frame.views.len(), 3, h, w]), device);
    let cameras: Vec<_> = frame.views.iter().map(|v| v.camera.clone()).collect();
    let out = model.forward(images, &cameras, &frame_grid(&dataset, frame)?)?;
    Ok(out.scene_count().into_scalar().elem())
}

use burn::tensor::ElementConversion;

fn main() -> anyhow::Result<()> {
    let count = scene_count::<burn::backend::NdArray<f32>>(&Default::default())?;
    println!("ndarray: an untrained tiny network predicts {count:.2} people");
    Ok(())
}
