//! Prints the parameter count and forward FLOPs per multi-view frame of every preset:
//! `cargo run -p sslcounter-model --example model_cost`.
//!
//! Counts are analytic (see `sslcounter_model::cost`); no network is built.

use sslcounter_model::SslCounterConfig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("| preset | images | grid | parameters | backbone | views | GFLOP / frame | encoder | lifting | volume | scene density | FLOP / decoded point |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for name in ["tiny", "small", "paper"] {
        let cfg = SslCounterConfig::preset(name.parse()?);
        for views in [3, 5] {
            let c = cfg.cost(views)?;
            let g = |macs: u64| 2.0 * macs as f64 / 1e9;
            println!(
                "| {name} | {}x{} | {}x{}x{} | {} | {} | {views} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} |",
                cfg.image_size[0],
                cfg.image_size[1],
                cfg.grid_dims[0],
                cfg.grid_dims[1],
                cfg.grid_dims[2],
                c.parameters,
                c.backbone_parameters,
                g(c.frame_macs()),
                g(c.encoder_macs),
                g(c.lifting_macs),
                g(c.volume_macs),
                g(c.scene_density_macs),
                2 * c.field_macs_per_point,
            );
        }
    }
    Ok(())
}
