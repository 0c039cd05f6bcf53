//! `sslcounter eval`: a run's checkpoint on a split, and the table it prints.

use anyhow::Result;
use sslcounter_data::Split;
use sslcounter_render::RenderAutodiff;
use sslcounter_train::{evaluate, Evaluation};

use crate::args::EvalArgs;
use crate::backend::BackendJob;
use crate::inspect;

pub(crate) struct EvalJob {
    pub(crate) args: EvalArgs,
}

impl BackendJob for EvalJob {
    type Output = ();
    fn run<B: RenderAutodiff>(self, device: B::Device, _backend_name: &str) -> Result<()> {
        let loaded = inspect::load_run::<B::InnerBackend>(&self.args.run, &device)?;
        let (config, model, run) = (loaded.config, loaded.system, loaded.run);
        tracing::info!(step = loaded.step, "evaluating the last checkpoint");
        let dataset = self.args.data.load()?;
        let split: Split = self.args.split.into();
        let eval = evaluate(&model, &dataset, split, config.density_scale, &device)?;
        let name = format!("eval-{}.json", split_name(split));
        sslcounter_train::run_dir::write_json_atomic(&run.path(&name), &eval)?;
        if self.args.late_fusion {
            let fusion = sslcounter_train::evaluate_late_fusion(
                &model,
                &dataset,
                split,
                sslcounter_train::DEFAULT_PLANE_HEIGHT,
                config.density_scale,
                &device,
            )?;
            let name = format!("eval-{}-late-fusion.json", split_name(split));
            sslcounter_train::run_dir::write_json_atomic(&run.path(&name), &fusion)?;
            print_table(&[("model", &eval), ("late fusion (MVMS-style)", &fusion)]);
        } else {
            print_table(&[("model", &eval)]);
        }
        Ok(())
    }
}

pub(crate) fn split_name(split: Split) -> &'static str {
    match split {
        Split::Train => "train",
        Split::Val => "val",
        Split::Test => "test",
    }
}

pub(crate) fn print_table(rows: &[(&str, &Evaluation)]) {
    let views = rows.first().map_or(0, |(_, e)| e.per_view.len());
    let mut header = format!("{:<28} {:>14}", "method", "scene MAE/NAE");
    for v in 0..views {
        header.push_str(&format!(" {:>14}", format!("view {} MAE/NAE", v + 1)));
    }
    println!("{header}");
    for (name, e) in rows {
        let mut line = format!("{:<28} {:>14}", name, format!("{:.2}/{:.3}", e.scene.mae, e.scene.nae));
        for v in &e.per_view {
            line.push_str(&format!(" {:>14}", format!("{:.2}/{:.3}", v.mae, v.nae)));
        }
        println!("{line}");
    }
}
