//! Count people with a trained run: load its checkpoint and predict scene and per-view counts
//! for the test frames of a dataset.
//!
//! ```text
//! cargo run --release -p sslcounter -- train --size tiny --steps 20 --out my-run
//! cargo run --release --example count_people -- my-run
//! ```

use sslcounter_data::{generate, Preset, Size, Split, SynthConfig};
use sslcounter_suite::TestBackend;
use sslcounter_train::trainer::frame_grid;
use sslcounter_train::{
    latest_checkpoint, load_model, predict_counts, read_model_config, RunDir, TrainConfig,
};

fn main() -> anyhow::Result<()> {
    let run_path = std::path::PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "my-run".into()));
    let config = TrainConfig::from_json_file(&run_path.join("config.json"))?;
    let run = RunDir::open_config(&run_path, &config)?;
    let (step, checkpoint) = latest_checkpoint(&run)?.ok_or_else(|| anyhow::anyhow!("no checkpoint"))?;
    let device = Default::default();
    let system = load_model::<TestBackend>(&checkpoint, &config, &read_model_config(&run_path)?, &device)?;
    println!("loaded step {step} from {}", checkpoint.display());
    // The same synthetic set `sslcounter train --size tiny` uses by default.
    let dataset = generate(&SynthConfig::preset(Preset::CityStreet, Size::Tiny, 0))?;
    for sample in dataset.split(Split::Test) {
        let grid = frame_grid(&dataset, sample.frame())?;
        let counts = predict_counts(&system, sample.frame(), &grid, config.density_scale, &device)?;
        let views: Vec<String> = counts.views.iter().map(|c| format!("{c:.1}")).collect();
        println!(
            "{}: predicted {:.1} people (ground truth {}), per view [{}]",
            sample.frame().id,
            counts.scene,
            sample.labels().scene_count,
            views.join(", ")
        );
    }
    Ok(())
}
