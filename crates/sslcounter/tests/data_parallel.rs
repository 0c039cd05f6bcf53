//! Data-parallel training on burn-collective, end to end with the ndarray backend:
//! - 2 peers with 1 frame each make the same updates as 1 peer with a batch of 2 frames, as 2
//!   threads in one process and as 2 processes talking over 127.0.0.1 through the orchestrator;
//! - a peer that never joins, or dies, stops the others with a clear error after the timeout;
//! - a run resumes from its last checkpoint with another number of peers.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers may panic

mod common;

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

use burn::backend::{Autodiff, NdArray};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;
use common::{command, path, run_is_locked, stderr, tiny_dataset};
use sslcounter_data::{generate, Dataset, Preset, Size, SynthConfig};
use sslcounter_train::{
    latest_checkpoint, load_model, read_model_config, train_parallel, ParallelConfig, RunAccess, RunDir,
    System, TrainConfig, TrainOptions,
};

type B = Autodiff<NdArray>;

/// Largest weight difference allowed between 2 peers x 1 frame and 1 peer x 2 frames after
/// `STEPS` AdamW steps of learning rate <= 2e-3 (measured: 1.2e-7 as threads, 1.8e-7 as
/// processes, 1.3e-7 resuming on another peer count; only the order of the additions differs,
/// and the weights are of order 0.1-1, so this is float rounding).
const WEIGHT_TOL: f32 = 2e-5;
/// Relative difference allowed between their logged batch losses (measured: at most 4e-7, the
/// reduced losses travel as f32).
const LOSS_TOL: f64 = 1e-4;
const STEPS: usize = 4;

fn config(steps: usize) -> TrainConfig {
    TrainConfig { steps, batch_size: 2, checkpoint_every: 2, log_every: 1, ..TrainConfig::tiny() }
}

fn dataset() -> Dataset {
    generate(&SynthConfig::preset(Preset::CityStreet, Size::Tiny, 0)).unwrap()
}

/// Every weight, flattened, in the module's order.
fn weights<Bk: Backend, M: Module<Bk>>(m: &M) -> Vec<f32> {
    struct Collect(Vec<f32>);
    impl<Bk: Backend> ModuleVisitor<Bk> for Collect {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<Bk, D>>) {
            self.0.extend(p.val().into_data().to_vec::<f32>().unwrap());
        }
    }
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
    c.0
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// The logged (step, loss) pairs of a run directory.
fn losses(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
        })
        .collect()
}

fn assert_same_losses(a: &Path, b: &Path) {
    let (la, lb) = (losses(a), losses(b));
    assert_eq!(la.len(), lb.len(), "{la:?} vs {lb:?}");
    let mut worst = 0.0f64;
    for ((sa, va), (sb, vb)) in la.iter().zip(&lb) {
        assert_eq!(sa, sb);
        let rel = (va - vb).abs() / va.abs().max(1e-12);
        assert!(rel <= LOSS_TOL, "step {sa}: loss {va} vs {vb} (relative {rel:e})");
        worst = worst.max(rel);
    }
    eprintln!("largest relative loss difference: {worst:e}");
}

/// The model of a run's last checkpoint.
fn checkpoint_weights(run: &Path) -> (usize, Vec<f32>) {
    let config = TrainConfig::from_json_file(&run.join("config.json")).unwrap();
    let network = read_model_config(run).unwrap();
    let dir = RunDir::open(run, &config.hash()).unwrap();
    let (step, ck) = latest_checkpoint(&dir).unwrap().unwrap();
    let model: System<NdArray> = load_model(&ck, &config, &network, &Default::default()).unwrap();
    (step, weights(&model))
}

/// Trains in this process on `devices` CPU peers (threads).
fn train_threads(
    config: &TrainConfig,
    data: &Dataset,
    out: &Path,
    devices: usize,
    options: TrainOptions,
) -> System<B> {
    let run = RunDir::open(out, &config.hash()).unwrap();
    sslcounter_train::run_dir::write_json_atomic(&run.path("config.json"), config).unwrap();
    let devices = vec![Default::default(); devices];
    let parallel = ParallelConfig { timeout: Duration::from_secs(60), ..ParallelConfig::default() };
    train_parallel::<B>(config, data, RunAccess::Writer(&run), &options, &devices, &parallel, &mut |_| {})
        .unwrap()
}

#[test]
fn two_threads_with_one_frame_each_make_the_update_of_one_peer_with_two() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let config = config(STEPS);
    let one = train_threads(&config, &data, &dir.path().join("one"), 1, TrainOptions::default());
    let two = train_threads(&config, &data, &dir.path().join("two"), 2, TrainOptions::default());
    let diff = max_diff(&weights(&one), &weights(&two));
    eprintln!("threads: largest weight difference after {STEPS} steps: {diff:e}");
    assert!(diff <= WEIGHT_TOL, "{diff:e}");
    assert_same_losses(&dir.path().join("one"), &dir.path().join("two"));
}

#[test]
fn a_run_resumes_with_another_number_of_peers() {
    let dir = tempfile::tempdir().unwrap();
    let data = dataset();
    let config = config(STEPS);
    let straight = train_threads(&config, &data, &dir.path().join("straight"), 1, TrainOptions::default());
    // Two peers for the first half, then one peer from its checkpoint at step 2.
    let mixed = dir.path().join("mixed");
    let half = TrainOptions { resume: false, stop_after: Some(STEPS / 2) };
    train_threads(&config, &data, &mixed, 2, half);
    let resumed = train_threads(&config, &data, &mixed, 1, TrainOptions { resume: true, stop_after: None });
    let diff = max_diff(&weights(&straight), &weights(&resumed));
    eprintln!("resume 2 -> 1 peers: largest weight difference: {diff:e}");
    assert!(diff <= WEIGHT_TOL, "{diff:e}");
    assert_same_losses(&dir.path().join("straight"), &mixed);
}

/// A free TCP port on 127.0.0.1 (bound, then released for the command to take).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A child process killed when dropped (a failing test leaves nothing running).
struct Guard(Option<Child>);

impl Guard {
    fn child(&mut self) -> &mut Child {
        self.0.as_mut().unwrap()
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn orchestrator() -> (Guard, u16) {
    let port = free_port();
    let child = command(&["orchestrator", "--port", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until it accepts connections (bounded).
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(Instant::now() < deadline, "the orchestrator did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    (Guard(Some(child)), port)
}

fn write_config(dir: &Path, config: &TrainConfig) -> PathBuf {
    let p = dir.join("dp-config.json");
    std::fs::write(&p, serde_json::to_string_pretty(config).unwrap()).unwrap();
    p
}

/// `sslcounter train` as node `rank` of `nodes`, spawned.
fn spawn_node(
    data: &Path,
    out: &Path,
    config: &Path,
    (rank, nodes): (usize, usize),
    orchestrator: u16,
    timeout_s: u32,
    extra: &[&str],
) -> Child {
    let node = format!("127.0.0.1:{}", free_port());
    let orch = format!("127.0.0.1:{orchestrator}");
    let (rank, nodes, timeout) = (rank.to_string(), nodes.to_string(), timeout_s.to_string());
    let mut args = vec![
        "train",
        "--data",
        path(data),
        "--out",
        path(out),
        "--config",
        path(config),
        "--nodes",
        &nodes,
        "--node-rank",
        &rank,
        "--orchestrator",
        &orch,
        "--node-address",
        &node,
        "--peer-timeout",
        &timeout,
    ];
    args.extend_from_slice(extra);
    command(&args).stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
}

/// Waits for `child` at most `limit`, killing it past that.
fn wait_bounded(child: Child, limit: Duration) -> (Output, Duration) {
    let start = Instant::now();
    let mut guard = Guard(Some(child));
    while guard.child().try_wait().unwrap().is_none() {
        assert!(start.elapsed() < limit, "the command ran past {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let child = guard.0.take().unwrap();
    (child.wait_with_output().unwrap(), start.elapsed())
}

#[test]
fn two_processes_over_loopback_make_the_update_of_one_peer_with_two() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let config = write_config(dir.path(), &config(STEPS));
    // The reference: one process, one peer, batch 2.
    let single = dir.path().join("single");
    let o = command(&["train", "--data", path(&data), "--out", path(&single), "--config", path(&config)])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let (_orchestrator, port) = orchestrator();
    let run = dir.path().join("run");
    let limit = Duration::from_secs(300);
    let a = spawn_node(&data, &run, &config, (0, 2), port, 60, &[]);
    let b = spawn_node(&data, &run, &config, (1, 2), port, 60, &[]);
    let (oa, _) = wait_bounded(a, limit);
    let (ob, _) = wait_bounded(b, limit);
    assert!(oa.status.success(), "node 0: {}", stderr(&oa));
    assert!(ob.status.success(), "node 1: {}", stderr(&ob));
    let (step_a, wa) = checkpoint_weights(&single);
    let (step_b, wb) = checkpoint_weights(&run);
    assert_eq!((step_a, step_b), (STEPS, STEPS));
    let diff = max_diff(&wa, &wb);
    eprintln!("processes: largest weight difference after {STEPS} steps: {diff:e}");
    assert!(diff <= WEIGHT_TOL, "{diff:e}");
    assert_same_losses(&single, &run);
}

#[test]
fn a_node_that_never_joins_stops_the_other_after_the_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let config = write_config(dir.path(), &config(STEPS));
    let (_orchestrator, port) = orchestrator();
    let run = dir.path().join("run");
    // Node 1 of 2 is never started.
    let a = spawn_node(&data, &run, &config, (0, 2), port, 3, &[]);
    let (o, took) = wait_bounded(a, Duration::from_secs(120));
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("peer 0 of 2: the other peers did not all join within 3 s"), "{e}");
    eprintln!("never joined, after {took:?}: {}", e.lines().last().unwrap_or(""));
    assert!(took < Duration::from_secs(60), "took {took:?}");
    assert!(!run_is_locked(&run), "the stopped run released its lock");
}

#[test]
fn a_node_that_dies_stops_the_other_and_the_run_resumes_on_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let data = tiny_dataset(dir.path());
    let steps = 400;
    let config = write_config(dir.path(), &config(steps));
    let (_orchestrator, port) = orchestrator();
    let run = dir.path().join("run");
    let a = spawn_node(&data, &run, &config, (0, 2), port, 5, &[]);
    let mut b = Guard(Some(spawn_node(&data, &run, &config, (1, 2), port, 5, &[])));
    // Kill node 1 once a checkpoint is written (bounded wait).
    let deadline = Instant::now() + Duration::from_secs(120);
    while !run.join("checkpoints").join("step-000002").exists() {
        assert!(Instant::now() < deadline, "no checkpoint was written");
        std::thread::sleep(Duration::from_millis(20));
    }
    b.child().kill().unwrap();
    let killed = Instant::now();
    let (o, _) = wait_bounded(a, Duration::from_secs(120));
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("peer 0 of 2: step "), "{e}");
    eprintln!("killed, stopped after {:?}: {}", killed.elapsed(), e.lines().last().unwrap_or(""));
    assert!(killed.elapsed() < Duration::from_secs(60), "took {:?}", killed.elapsed());
    assert!(!run_is_locked(&run), "the stopped run released its lock");
    let newest = checkpoint_weights(&run).0;
    assert!((2..steps).contains(&newest), "{newest}");
    // Resume on 2 threads of one process for two more steps: the run continues from its last
    // checkpoint and logs every step once.
    let stop = (newest + 2).to_string();
    let o = command(&["train", "--data", path(&data), "--out", path(&run), "--config", path(&config)])
        .args(["--resume", "--devices", "2", "--stop-after", &stop])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(checkpoint_weights(&run).0, newest + 2);
    let steps: Vec<u64> = losses(&run).into_iter().map(|(s, _)| s).collect();
    assert_eq!(steps, (1..=newest as u64 + 2).collect::<Vec<_>>());
}
