//! `gradients`: each loss term's gradient norm per part of the system, on a run's last
//! checkpoint or its initial weights (`sslcounter_train::gradients`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;
use sslcounter_render::RenderAutodiff;
use sslcounter_train::step::StepKind;
use sslcounter_train::trainer::frame_grid;
use sslcounter_train::{init_system, term_gradient_norms, TermGradient};

use crate::args::{DataSource, SplitArg};
use crate::backend::{BackendChoice, BackendJob};
use crate::eval::split_name;
use crate::inspect::{load_run, open_run};

#[derive(Args)]
pub struct GradientsArgs {
    #[command(flatten)]
    pub data: DataSource,
    /// Run directory written by `train`.
    #[arg(long)]
    pub run: PathBuf,
    /// Split the frames are taken from (they need labels for the supervised terms).
    #[arg(long, default_value = "train")]
    pub split: SplitArg,
    /// Frames (the split's first ones); the norms are averaged over them.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Use the run's initial weights (its config's seed) instead of its last checkpoint.
    #[arg(long)]
    pub at_init: bool,
    /// Backend.
    #[arg(long, default_value = "ndarray")]
    pub backend: BackendChoice,
}

pub struct GradientsJob {
    pub args: GradientsArgs,
}

impl BackendJob for GradientsJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, _backend_name: &str) -> Result<()> {
        let a = self.args;
        if a.frames == 0 {
            anyhow::bail!("--frames must be at least 1");
        }
        let dataset = a.data.load()?;
        let split = a.split.into();
        // The initial weights need the run's configs only, not a checkpoint.
        let (system, step, config, run) = if a.at_init {
            let (config, network, run) = open_run(&a.run)?;
            (init_system::<B>(&network, config.seed, &device)?, 0, config, run)
        } else {
            let loaded = load_run::<B>(&a.run, &device)?;
            (loaded.system, loaded.step, loaded.config, loaded.run)
        };
        let config = config.resolved_for(dataset.depth_prior)?;
        let samples: Vec<_> = dataset.split(split).take(a.frames).collect();
        if samples.is_empty() {
            anyhow::bail!("the {} split has no frames", split_name(split));
        }
        // Sums over frames of each term's value and group norms, in first-seen order.
        let mut sums: Vec<TermGradient> = Vec::new();
        for (i, sample) in samples.iter().enumerate() {
            let frame = sample.frame();
            let grid = frame_grid(&dataset, frame)?;
            let kind = StepKind { supervised: true, ssl: true, seed: i as u64 };
            let terms =
                term_gradient_norms(&system, &config, frame, Some(sample.labels()), &grid, kind, &device)
                    .with_context(|| format!("frame {}", frame.id))?;
            for t in terms {
                match sums.iter_mut().find(|s| s.term == t.term) {
                    Some(s) => {
                        s.value += t.value;
                        for ((_, sum), (_, n)) in s.norms.iter_mut().zip(&t.norms) {
                            *sum += n;
                        }
                    }
                    None => sums.push(t),
                }
            }
        }
        let n = samples.len() as f64;
        let groups: Vec<String> =
            sums.first().map(|s| s.norms.iter().map(|(g, _)| g.clone()).collect()).unwrap_or_default();
        println!(
            "mean over {} {} frames, step {step}; L2 norm of each weighted term's gradient",
            samples.len(),
            split_name(split)
        );
        print!("{:<16} {:>10}", "term", "value");
        for g in &groups {
            print!(" {g:>14}");
        }
        println!();
        let mut rows = Vec::new();
        for s in &sums {
            print!("{:<16} {:>10.4e}", s.term.name(), s.value / n);
            let mut norms = serde_json::Map::new();
            for (g, v) in &s.norms {
                print!(" {:>14.4e}", v / n);
                norms.insert(g.clone(), json!(v / n));
            }
            println!();
            rows.push(json!({ "term": s.term.name(), "value": s.value / n, "norms": norms }));
        }
        let name = format!("gradients-{}-step{step}.json", split_name(split));
        let record = json!({
            "step": step,
            "at_init": a.at_init,
            "split": split_name(split),
            "frames": samples.len(),
            "note": "mean over the frames of each weighted loss term's value and of the L2 norm of its gradient per parameter group",
            "terms": rows,
        });
        sslcounter_train::run_dir::write_json_atomic(&run.path(&name), &record)?;
        println!("wrote {}", run.path(&name).display());
        Ok(())
    }
}
