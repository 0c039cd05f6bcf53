//! Crash safety, end to end: `sslcounter train` is killed with SIGKILL at seeded random moments
//! and resumed, again and again; after every kill each checkpoint on disk must load and the
//! metrics log must hold consecutive steps (a torn last line at most); the resumed run must
//! finish with exactly the losses of an uninterrupted one. Two commands writing one run
//! directory are refused by its lock.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use burn::backend::NdArray;
use common::{command, path, run_is_locked, stderr, tiny_dataset};
use sslcounter_train::{load_model, read_model_config, TrainConfig};

const STEPS: usize = 30;

/// A tiny config that checkpoints every 3 steps and logs every step.
fn write_config(dir: &Path, steps: usize) -> PathBuf {
    let config = TrainConfig { steps, checkpoint_every: 3, log_every: 1, ..TrainConfig::tiny() };
    let p = dir.join("crash-config.json");
    std::fs::write(&p, serde_json::to_string_pretty(&config).unwrap()).unwrap();
    p
}

fn spawn_train(data: &Path, run: &Path, config: &Path) -> Child {
    command(&["train", "--data", path(data), "--out", path(run), "--config", path(config), "--resume"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// A small seeded generator (xorshift64*), so that the kill times are reproducible.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The steps logged in `metrics.jsonl`, checking that every complete line parses and that only
/// the last line may be torn (`allow_torn`). Returns (steps, losses).
fn logged_steps(run: &Path, allow_torn: bool) -> (Vec<usize>, Vec<f64>) {
    let Ok(text) = std::fs::read_to_string(run.join("metrics.jsonl")) else {
        return (Vec::new(), Vec::new());
    };
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    let (mut steps, mut losses) = (Vec::new(), Vec::new());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str::<serde_json::Value>(line) {
            Ok(v) => {
                steps.push(v["step"].as_u64().unwrap() as usize);
                losses.push(v["loss"].as_f64().unwrap());
            }
            Err(e) => {
                let last = i + 1 == lines.len() && !line.ends_with('\n');
                assert!(
                    allow_torn && last,
                    "metrics.jsonl line {} is torn or malformed ({e}): {line}",
                    i + 1
                );
            }
        }
    }
    (steps, losses)
}

/// Every `checkpoints/step-*` directory loads, and the newest is returned.
fn check_checkpoints(run: &Path) -> Option<usize> {
    let dir = run.join("checkpoints");
    let entries = std::fs::read_dir(&dir).ok()?;
    let config = TrainConfig::from_json_file(&run.join("config.json")).unwrap();
    let network = read_model_config(run).unwrap();
    let device = Default::default();
    let mut newest = None;
    for e in entries {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(step) = name.strip_prefix("step-").map(|s| s.parse::<usize>().unwrap()) else { continue };
        if let Err(err) = load_model::<NdArray>(&e.path(), &config, &network, &device) {
            panic!("checkpoint {} does not load: {err}", e.path().display());
        }
        newest = newest.max(Some(step));
    }
    newest
}

#[test]
fn killed_training_resumes_from_its_last_checkpoint_and_matches_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let config = write_config(dir.path(), STEPS);
    // The uninterrupted reference.
    let reference = dir.path().join("reference");
    let timer = Instant::now();
    let o = spawn_train(&data, &reference, &config).wait_with_output().unwrap();
    // Kill moments are drawn over the reference run's own duration, so that the trials land
    // inside a run however fast the machine and the build are.
    let duration = timer.elapsed().as_secs_f64();
    assert!(o.status.success(), "{}", stderr(&o));
    let (ref_steps, ref_losses) = logged_steps(&reference, false);
    assert_eq!(ref_steps, (1..=STEPS).collect::<Vec<_>>());

    let run = dir.path().join("run");
    let mut rng = Rng(0x5eed_c0ff_ee15_b00d);
    let mut kills = 0;
    let started = Instant::now();
    for trial in 0..6 {
        let mut child = spawn_train(&data, &run, &config);
        // Random moments over the run (startup, steps, checkpoint writes).
        std::thread::sleep(Duration::from_secs_f64(duration * (0.05 + 0.3 * rng.next_f64())));
        child.kill().unwrap(); // SIGKILL on unix
        let status = child.wait().unwrap();
        if status.success() {
            break; // finished before the kill
        }
        kills += 1;
        let newest = check_checkpoints(&run);
        let (steps, _) = logged_steps(&run, true);
        eprintln!("trial {trial}: killed; newest checkpoint {newest:?}, {} steps logged", steps.len());
        assert_eq!(
            steps,
            (1..=steps.len()).collect::<Vec<_>>(),
            "trial {trial}: steps logged once, in order"
        );
        if let Some(n) = newest {
            assert!(steps.len() >= n, "trial {trial}: checkpoint {n} but only {} steps logged", steps.len());
        }
    }
    assert!(kills >= 3, "only {kills} trials were killed before finishing");
    // Resume to the end.
    let o = spawn_train(&data, &run, &config).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(check_checkpoints(&run), Some(STEPS));
    let (steps, losses) = logged_steps(&run, false);
    assert_eq!(steps, ref_steps, "every step logged exactly once after the kills");
    for (i, (a, b)) in losses.iter().zip(&ref_losses).enumerate() {
        // Not bitwise: two uninterrupted runs in separate processes already differ (by up to
        // 3e-4 relative at step 10 of this run, measured; threaded kernels), so 1 % is allowed.
        let close = (a - b).abs() <= 1e-2 * b.abs().max(1.0);
        assert!(close, "step {}: loss {a} after resumes, {b} uninterrupted", i + 1);
    }
    assert!(!run_is_locked(&run), "the finished run released its lock");
    assert!(started.elapsed() < Duration::from_secs(120), "took {:?}", started.elapsed());
}

#[test]
fn two_commands_writing_one_run_directory_are_refused_by_the_lock() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let config = write_config(dir.path(), 100_000);
    let run = dir.path().join("run");
    let mut first = spawn_train(&data, &run, &config);
    // Wait until the first command is training (it holds the lock and has logged a step).
    let deadline = Instant::now() + Duration::from_secs(60);
    while !(run.join("LOCK").exists() && run.join("metrics.jsonl").exists()) {
        assert!(Instant::now() < deadline, "the first command never started training");
        assert!(first.try_wait().unwrap().is_none(), "the first command exited early");
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid = first.id().to_string();
    let o = command(&[
        "train",
        "--data",
        path(&data),
        "--out",
        path(&run),
        "--config",
        path(&config),
        "--resume",
    ])
    .output()
    .unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains(&format!("is locked by process {pid}")), "{e}");
    let o = command(&["eval", "--data", path(&data), "--run", path(&run)]).output().unwrap();
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains(&format!("is locked by process {pid}")), "{e}");
    assert!(!run.join("eval-test.json").exists());
    assert!(first.try_wait().unwrap().is_none(), "the refused commands disturbed the first");
    first.kill().unwrap();
    first.wait().unwrap();
    // The killed process could not clean up: its id is still in LOCK, but the operating system
    // released its lock, and a new command takes the file over.
    assert_eq!(std::fs::read_to_string(run.join("LOCK")).unwrap().trim(), pid);
    assert!(!run_is_locked(&run), "the killed process's lock was released");
    let short = write_config(dir.path(), 3);
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(run.join("LOCK"), other.join("LOCK")).unwrap();
    let o = command(&["train", "--data", path(&data), "--out", path(&other), "--config", path(&short)])
        .output()
        .unwrap();
    assert!(o.status.success(), "a left-behind LOCK file was not taken over: {}", stderr(&o));
}
