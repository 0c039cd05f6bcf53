//! Generate one synthetic multi-view frame and write its views, depth prior and density maps
//! as PNG files.
//!
//! ```text
//! cargo run --release --example synthetic_scene -- [OUT_DIR]
//! ```

use sslcounter_data::{generate, Map2, Preset, Size, SynthConfig};

fn save_map(map: &Map2, path: &std::path::Path) -> anyhow::Result<()> {
    let max = map.data.iter().copied().fold(0.0f32, f32::max).max(1e-6);
    let img = image::GrayImage::from_fn(map.width as u32, map.height as u32, |x, y| {
        image::Luma([(255.0 * map.get(y as usize, x as usize) / max) as u8])
    });
    img.save(path)?;
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let out = std::path::PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "synthetic-scene".into()));
    std::fs::create_dir_all(&out)?;
    let dataset = generate(&SynthConfig::preset(Preset::CityStreet, Size::Tiny, 1))?;
    let sample = &dataset.samples[0];
    println!("frame {}: {} people in the scene box", sample.frame().id, sample.labels().scene_count);
    for (v, (view, labels)) in sample.frame().views.iter().zip(&sample.labels().views).enumerate() {
        let rgb = image::RgbImage::from_raw(view.image.width, view.image.height, view.image.data.clone())
            .ok_or_else(|| anyhow::anyhow!("image buffer size"))?;
        rgb.save(out.join(format!("view{v}-rgb.png")))?;
        if let Some(prior) = &view.depth_prior {
            save_map(prior, &out.join(format!("view{v}-depth-prior.png")))?;
        }
        save_map(&labels.density, &out.join(format!("view{v}-density.png")))?;
        println!(
            "view {v}: {} heads in the image, density map sums to {:.3}",
            labels.count,
            labels.density.sum()
        );
    }
    println!("wrote {}", out.display());
    Ok(())
}
