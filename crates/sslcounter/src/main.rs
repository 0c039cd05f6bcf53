//! `sslcounter`: synthesise multi-view crowd data, train SSLCounter, evaluate it.
//!
//! A thin layer over the library crates; the only place (with benches and tests) that names a
//! concrete burn backend, chosen at run time with `--backend`.

mod args;
mod backend;
mod demo;
mod depth_prior;
mod eval;
mod gradients;
mod import;
mod inspect;
mod train;

use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use sslcounter_data::write_synthetic;

use args::{Cli, Command};
use backend::{dispatch, BackendChoice};
use demo::DemoJob;
use eval::EvalJob;
use import::import;
use train::TrainJob;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(log_colours())
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {}", error_message(&e));
        std::process::exit(1);
    }
}

/// Whether log lines carry ANSI colour codes: only when standard error is a terminal and
/// `NO_COLOR` is unset or empty (<https://no-color.org>), so that logs piped to a file or a CI
/// log stay plain text.
fn log_colours() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

/// The error and its causes joined by `: `, skipping a cause whose text the message already
/// holds (the library errors print their source in their own message).
fn error_message(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let part = cause.to_string();
        if !text.contains(&part) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&part);
        }
    }
    text
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Synth(a) => {
            let config = a.config()?;
            let start = Instant::now();
            let manifest = write_synthetic(&config, &a.out)?;
            println!("wrote {} in {:.1} s", manifest.display(), start.elapsed().as_secs_f64());
            let text = std::fs::read_to_string(&manifest)?;
            let written: sslcounter_data::format::Manifest = serde_json::from_str(&text)?;
            print!("{}", written.compute_count_stats().table());
            Ok(())
        }
        Command::Import(a) => import(&a),
        Command::Train(a) => {
            let backend = a.backend;
            dispatch(backend, TrainJob { args: a }).map(|_| ())
        }
        Command::Eval(a) => {
            let backend = a.backend;
            dispatch(backend, EvalJob { args: a })
        }
        Command::Predict(a) => {
            let backend = a.backend;
            dispatch(backend, inspect::PredictJob { args: a })
        }
        Command::Render(a) => {
            let backend = a.backend;
            dispatch(backend, inspect::RenderJob { args: a })
        }
        Command::Gradients(a) => {
            let backend = a.backend;
            dispatch(backend, gradients::GradientsJob { args: a })
        }
        Command::Demo(a) => {
            let backend = a.backend;
            dispatch(backend, DemoJob { args: a })
        }
        Command::DepthPrior(a) => depth_prior::run(a),
        Command::Orchestrator(a) => {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("starting the orchestrator's runtime")?;
            println!("orchestrator: listening on port {} (every interface); Ctrl-C stops it", a.port);
            runtime.block_on(burn_collective::start_global_orchestrator(a.port));
            Ok(())
        }
        Command::Backends => {
            for b in BackendChoice::compiled() {
                println!("{}", b.name());
            }
            Ok(())
        }
    }
}
