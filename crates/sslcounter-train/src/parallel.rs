//! Data-parallel training on burn's collective operations (`burn-collective`).
//!
//! A run is spread over *peers*: several devices (threads) in one process, several processes
//! (nodes, on one machine or several), or both. Every peer holds the whole model. Each step's
//! global batch (`TrainConfig::batch_size` frames, drawn by the same seeded schedule as a
//! single-device run) is split into one disjoint slice per peer; each peer computes the mean
//! loss of its slice and its gradients, and one all-reduce (mean) per step gives every peer the
//! gradients of the whole batch, which each then applies with its own, identical, AdamW. So
//! `P` peers with `B / P` frames each make the same update as one peer with `B` frames, and a
//! run can be resumed with another number of peers (any that divides `batch_size`).
//!
//! Only the global peer 0 writes the run directory (model config, metrics, checkpoints); the
//! logged losses are the means over the whole batch, reduced with the gradients.
//!
//! burn-collective waits without a limit: a peer that never registers, or dies, leaves the
//! others blocked in `register` or `all_reduce` forever. Every collective call here therefore
//! runs on a helper thread that the peer waits for at most [`ParallelConfig::timeout`]; past
//! it, the peer stops with a [`TrainError::Parallel`] naming what it waited for. The helper is
//! left blocked; a command exits with the error, and an in-process caller starts the next run
//! with a reset collective (see [`train_parallel`]).

use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

use burn::collective::{self, CollectiveConfig, CollectiveError, PeerId, ReduceOperation};
use burn::module::{AutodiffModule, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{ElementConversion, Tensor, TensorPrimitive};
use sslcounter_data::Dataset;
use sslcounter_render::RenderAutodiff;

use crate::config::TrainConfig;
use crate::error::TrainError;
use crate::run_dir::RunDir;
use crate::system::System;
use crate::trainer::{run_peer, StepLog, TrainOptions};

/// How a data-parallel run is laid out beyond this process's devices.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParallelConfig {
    /// Processes (nodes) taking part; 1 keeps the run in this process.
    pub nodes: usize,
    /// This process's rank among the nodes, `0..nodes`; node 0 writes the run directory.
    pub node_rank: usize,
    /// The orchestrator every node registers with (`host:port` or `ws://host:port`), when
    /// `nodes > 1`; see `sslcounter orchestrator`.
    pub orchestrator: Option<String>,
    /// This node's address as the other nodes reach it (`host:port` or `ws://host:port`), when
    /// `nodes > 1`; its port is where this node serves its tensors to the others.
    pub node_address: Option<String>,
    /// How long a peer waits for the others: to join, and at each step's all-reduce.
    pub timeout: Duration,
}

impl Default for ParallelConfig {
    fn default() -> Self {
        Self { nodes: 1, node_rank: 0, orchestrator: None, node_address: None, timeout: DEFAULT_TIMEOUT }
    }
}

/// The default of [`ParallelConfig::timeout`].
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(120);

impl ParallelConfig {
    fn validate(&self, devices: usize, batch_size: usize) -> Result<(), TrainError> {
        let bad = |detail: String| TrainError::config("parallel", detail);
        if devices == 0 || self.nodes == 0 {
            return Err(bad("needs at least one device and one node".into()));
        }
        if self.node_rank >= self.nodes {
            return Err(bad(format!(
                "node rank {} is not below the node count {}",
                self.node_rank, self.nodes
            )));
        }
        if self.timeout.is_zero() {
            return Err(bad("the peer timeout must be positive".into()));
        }
        if self.nodes > 1 && (self.orchestrator.is_none() || self.node_address.is_none()) {
            return Err(bad(format!(
                "{} nodes need the orchestrator's address and this node's own address",
                self.nodes
            )));
        }
        let peers = devices * self.nodes;
        if !batch_size.is_multiple_of(peers) {
            return Err(TrainError::config(
                "batch_size",
                format!(
                    "{batch_size} frames per step cannot be split evenly over {peers} peers \
                     ({devices} device(s) x {} node(s)); make batch_size a multiple of {peers}",
                    self.nodes
                ),
            ));
        }
        Ok(())
    }

    /// burn-collective's config for `devices` peers in this process.
    fn collective(&self, devices: usize) -> Result<CollectiveConfig, TrainError> {
        let config = CollectiveConfig::default().with_num_devices(devices);
        if self.nodes == 1 {
            return Ok(config);
        }
        let (Some(orchestrator), Some(node)) = (&self.orchestrator, &self.node_address) else {
            return Err(TrainError::config("parallel", "several nodes need both addresses"));
        };
        let node = ws_address(node);
        let port = node
            .rsplit(':')
            .next()
            .map(|p| p.trim_end_matches('/'))
            .and_then(|p| p.parse::<u16>().ok())
            .ok_or_else(|| {
                TrainError::config("parallel", format!("the node address {node} does not end in :PORT"))
            })?;
        let address = |s: String| {
            s.parse::<burn_communication::Address>().map_err(|e| TrainError::config("parallel", e))
        };
        Ok(config
            .with_num_nodes(self.nodes as u32)
            .with_global_address(address(ws_address(orchestrator))?)
            .with_node_address(address(node)?)
            .with_data_service_port(port))
    }
}

/// `host:port` as the `ws://host:port` burn-communication needs (it refuses a bare address).
fn ws_address(s: &str) -> String {
    if s.contains("://") {
        s.to_string()
    } else {
        format!("ws://{s}")
    }
}

/// Where a peer reaches the run directory.
#[derive(Debug, Clone, Copy)]
pub enum RunAccess<'a> {
    /// The peer that writes the run (global peer 0): model config, metrics, checkpoints.
    Writer(&'a RunDir),
    /// Any other peer: it only reads the run's root (its model config and checkpoints, to
    /// resume), and takes no lock. On several machines this is the same directory on a shared
    /// file system, or a copy of it holding the checkpoint to resume from.
    Reader(&'a Path),
}

impl RunAccess<'_> {
    /// The run directory's root.
    pub fn root(&self) -> &Path {
        match self {
            RunAccess::Writer(run) => run.root(),
            RunAccess::Reader(root) => root,
        }
    }
}

/// Serialises collective sessions in one process: burn-collective keeps one local server per
/// backend type for the whole process, so two runs at once would join each other's collective.
static SESSION: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Trains like [`crate::train`], data-parallel over `devices` (one peer, on its own thread,
/// per device; on a CPU backend the same CPU device may be given several times) and, with
/// `parallel.nodes > 1`, over several processes through burn-collective's orchestrator.
///
/// `run` must be [`RunAccess::Writer`] on node 0 and is normally [`RunAccess::Reader`] on the
/// others. `on_step` sees the steps of this process's first peer (the logged values are the
/// batch means, the same on every peer). Returns that peer's model; every peer ends with the
/// same one. One device on one node is exactly [`crate::train`], without any collective.
///
/// Runs in one process take turns (burn-collective has one session per backend type and
/// process); each starts by resetting the collective, so a run that stopped on a timeout does
/// not leave its successor blocked.
pub fn train_parallel<B: RenderAutodiff>(
    config: &TrainConfig,
    dataset: &Dataset,
    run: RunAccess<'_>,
    options: &TrainOptions,
    devices: &[B::Device],
    parallel: &ParallelConfig,
    on_step: &mut dyn FnMut(&StepLog),
) -> Result<System<B>, TrainError> {
    config.validate()?;
    parallel.validate(devices.len(), config.batch_size)?;
    let writer = parallel.node_rank == 0;
    if writer != matches!(run, RunAccess::Writer(_)) {
        return Err(TrainError::config(
            "parallel",
            "node 0, and only node 0, writes the run directory (RunAccess::Writer)",
        ));
    }
    let peers = devices.len() * parallel.nodes;
    if peers == 1 {
        return run_peer(config, dataset, run, options, &devices[0], &Peer::alone(), on_step);
    }
    let collective_config = parallel.collective(devices.len())?;
    let _session = SESSION.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    collective::reset_collective::<B::InnerBackend>();
    let peer = |local: usize| {
        let rank = parallel.node_rank * devices.len() + local;
        Peer {
            rank,
            peers,
            local,
            sync: Some(Collective {
                id: PeerId::from(rank),
                rank,
                peers,
                timeout: parallel.timeout,
                config: collective_config.clone(),
            }),
        }
    };
    // Peers other than global rank 0 read the run directory; rank 0 (local 0 on node 0) writes.
    let reader = RunAccess::Reader(run.root());
    std::thread::scope(|scope| {
        let others: Vec<_> = devices
            .iter()
            .enumerate()
            .skip(1)
            .map(|(local, device)| {
                let peer = peer(local);
                scope.spawn(move || {
                    run_peer::<B>(config, dataset, reader, options, device, &peer, &mut |_| {})
                })
            })
            .collect();
        let first = run_peer::<B>(config, dataset, run, options, &devices[0], &peer(0), on_step);
        let mut results = vec![first.map(Some)];
        for handle in others {
            results.push(match handle.join() {
                Ok(r) => r.map(|_| None),
                Err(_) => {
                    Err(TrainError::Parallel { rank: 0, peers, detail: "a peer thread panicked".into() })
                }
            });
        }
        // The cause first: a peer's own failure explains the others' timeouts.
        let mut errors: Vec<TrainError> = Vec::new();
        let mut model = None;
        for r in results {
            match r {
                Ok(Some(m)) => model = Some(m),
                Ok(None) => {}
                Err(e) => errors.push(e),
            }
        }
        errors.sort_by_key(|e| matches!(e, TrainError::Parallel { .. }));
        match (errors.into_iter().next(), model) {
            (Some(e), _) => Err(e),
            (None, Some(m)) => Ok(m),
            (None, None) => Err(TrainError::config("parallel", "no peer returned a model")),
        }
    })
}

/// One peer's place in the run.
pub(crate) struct Peer {
    /// Global rank, `0..peers`; rank 0 writes the run.
    pub rank: usize,
    /// Peers in the run.
    pub peers: usize,
    /// Index among this process's peers; local peer 0 reports progress.
    pub local: usize,
    /// The collective, when there are other peers.
    pub sync: Option<Collective>,
}

impl Peer {
    /// The only peer of a run.
    pub fn alone() -> Self {
        Peer { rank: 0, peers: 1, local: 0, sync: None }
    }
}

/// A peer's handle on the collective.
pub(crate) struct Collective {
    id: PeerId,
    rank: usize,
    peers: usize,
    timeout: Duration,
    config: CollectiveConfig,
}

/// Runs `f` (a blocking collective call) on a helper thread and waits for it at most `timeout`;
/// `None` when it did not return in time (the helper stays blocked).
fn bounded<T: Send + 'static>(
    timeout: Duration,
    f: impl FnOnce() -> Result<T, CollectiveError> + Send + 'static,
) -> Option<Result<T, CollectiveError>> {
    let (tx, rx) = mpsc::sync_channel(1);
    let spawned = std::thread::Builder::new().name("collective-call".into()).spawn(move || {
        // The waiting side may have given up; nothing is left to tell then.
        let _ = tx.send(f());
    });
    if let Err(e) = spawned {
        return Some(Err(CollectiveError::Other(format!("could not start a thread: {e}"))));
    }
    match rx.recv_timeout(timeout) {
        Ok(r) => Some(r),
        Err(mpsc::RecvTimeoutError::Timeout) => None,
        Err(mpsc::RecvTimeoutError::Disconnected) => {
            Some(Err(CollectiveError::Other("the collective call panicked".into())))
        }
    }
}

impl Collective {
    fn error(&self, detail: String) -> TrainError {
        TrainError::Parallel { rank: self.rank, peers: self.peers, detail }
    }

    fn secs(&self) -> String {
        format!("{} s", self.timeout.as_secs_f64())
    }

    /// Registers with the collective; every peer must, within the timeout.
    pub fn join<B: Backend>(&self, device: &B::Device) -> Result<(), TrainError> {
        let (id, device, config) = (self.id, device.clone(), self.config.clone());
        match bounded(self.timeout, move || collective::register::<B>(id, device, config)) {
            Some(Ok(())) => Ok(()),
            Some(Err(e)) => Err(self.error(format!("could not join the collective: {e:?}"))),
            None => Err(self.error(format!(
                "the other peers did not all join within {} (a peer that was never started, \
                 crashed while starting or cannot reach the orchestrator stops the run)",
                self.secs()
            ))),
        }
    }

    /// Leaves the collective at the end of a run.
    pub fn leave<B: Backend>(&self) -> Result<(), TrainError> {
        let id = self.id;
        match bounded(self.timeout, move || collective::finish_collective::<B>(id)) {
            Some(Ok(())) => Ok(()),
            Some(Err(e)) => Err(self.error(format!("could not leave the collective: {e:?}"))),
            None => Err(self.error(format!("leaving the collective took more than {}", self.secs()))),
        }
    }

    /// The mean over all peers of `values`, a 1-d tensor of the same length on every peer.
    fn mean<B: Backend>(&self, values: Tensor<B, 1>, what: &str) -> Result<Tensor<B, 1>, TrainError> {
        let id = self.id;
        let primitive = values.into_primitive().tensor();
        match bounded(self.timeout, move || collective::all_reduce::<B>(id, primitive, ReduceOperation::Mean))
        {
            Some(Ok(t)) => Ok(Tensor::from_primitive(TensorPrimitive::Float(t))),
            Some(Err(e)) => Err(self.error(format!("{what}: the all-reduce failed: {e:?}"))),
            None => Err(self.error(format!(
                "{what}: the other peers did not answer within {} (a peer died, hung or lost its \
                 connection); training stopped",
                self.secs()
            ))),
        }
    }

    /// Checks that every peer starts the same run: `facts` (named values: config hash, peer
    /// count, batch, first and last step, a checksum of the initial weights) must agree.
    pub fn agree<B: Backend>(&self, facts: &[(&str, f64)], device: &B::Device) -> Result<(), TrainError> {
        // Each value and its square: their means equal this peer's values only when every peer
        // holds the same value.
        let own: Vec<f32> = facts.iter().flat_map(|(_, v)| [*v as f32, (*v * *v) as f32]).collect();
        let mean = self.mean(Tensor::<B, 1>::from_floats(own.as_slice(), device), "joining")?;
        let mean: Vec<f32> = mean.into_data().to_vec().map_err(|e| self.error(format!("{e:?}")))?;
        for (i, (name, v)) in facts.iter().enumerate() {
            let close = |a: f32, b: f32| (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1.0);
            if !(close(mean[2 * i], own[2 * i]) && close(mean[2 * i + 1], own[2 * i + 1])) {
                return Err(self.error(format!(
                    "the peers disagree on the run's {name} (this peer: {v}, mean over the peers: {}); \
                     start every peer with the same config, data, --devices / --nodes and run \
                     directory",
                    mean[2 * i]
                )));
            }
        }
        Ok(())
    }

    /// The all-reduce of one step: every gradient of `module` (a missing one counts as zero)
    /// and the step's statistics `stats`, in one vector, averaged over the peers. Returns the
    /// mean gradients (those no peer computed stay absent, as in a single-device step) and the
    /// mean statistics.
    pub fn reduce_step<B: AutodiffBackend, M: AutodiffModule<B>>(
        &self,
        module: &M,
        grads: GradientsParams,
        stats: &[f32],
        step: usize,
        device: &B::Device,
    ) -> Result<(GradientsParams, Vec<f32>), TrainError> {
        let mut flatten =
            Flatten::<B> { grads, parts: Vec::new(), present: Vec::new(), device: device.clone() };
        module.visit(&mut flatten);
        let params = flatten.present.len();
        let mut tail = flatten.present;
        tail.extend_from_slice(stats);
        let mut parts = flatten.parts;
        parts.push(Tensor::<B::InnerBackend, 1>::from_floats(tail.as_slice(), device));
        let flat = Tensor::cat(parts, 0);
        let len = flat.dims()[0];
        let mean = self.mean(flat, &format!("step {step}"))?;
        let tail_len = params + stats.len();
        let tail: Vec<f32> = mean
            .clone()
            .narrow(0, len - tail_len, tail_len)
            .into_data()
            .to_vec()
            .map_err(|e| self.error(format!("{e:?}")))?;
        let mut unflatten = Unflatten::<B> {
            flat: mean,
            offset: 0,
            index: 0,
            present: tail[..params].iter().map(|p| *p > 0.0).collect(),
            out: GradientsParams::new(),
        };
        module.visit(&mut unflatten);
        Ok((unflatten.out, tail[params..].to_vec()))
    }
}

/// Takes every parameter's gradient, flattened, in the module's (deterministic) visiting order.
struct Flatten<B: AutodiffBackend> {
    grads: GradientsParams,
    parts: Vec<Tensor<B::InnerBackend, 1>>,
    present: Vec<f32>,
    device: B::Device,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for Flatten<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let n = param.val().shape().num_elements();
        match self.grads.remove::<B::InnerBackend, D>(param.id) {
            Some(g) => {
                self.parts.push(g.reshape([n]));
                self.present.push(1.0);
            }
            None => {
                self.parts.push(Tensor::zeros([n], &self.device));
                self.present.push(0.0);
            }
        }
    }
}

/// Cuts the reduced vector back into gradients, in the same order as [`Flatten`].
struct Unflatten<B: AutodiffBackend> {
    flat: Tensor<B::InnerBackend, 1>,
    offset: usize,
    index: usize,
    present: Vec<bool>,
    out: GradientsParams,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for Unflatten<B> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let dims = param.val().dims();
        let n: usize = dims.iter().product();
        if self.present.get(self.index).copied().unwrap_or(false) {
            let g: Tensor<B::InnerBackend, D> = self.flat.clone().narrow(0, self.offset, n).reshape(dims);
            self.out.register(param.id, g);
        }
        self.offset += n;
        self.index += 1;
    }
}

/// The sum and the sum of squares of every weight of `module` (a checksum of its state).
pub(crate) fn weight_checksum<B: Backend, M: burn::module::Module<B>>(module: &M) -> (f64, f64) {
    struct Sums<B: Backend> {
        sum: f64,
        squares: f64,
        backend: std::marker::PhantomData<B>,
    }
    impl<B: Backend> ModuleVisitor<B> for Sums<B> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
            let v = param.val();
            self.sum += v.clone().sum().into_scalar().elem::<f64>();
            self.squares += (v.clone() * v).sum().into_scalar().elem::<f64>();
        }
    }
    let mut sums = Sums::<B> { sum: 0.0, squares: 0.0, backend: std::marker::PhantomData };
    module.visit(&mut sums);
    (sums.sum, sums.squares)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::backend::NdArray;

    type B = NdArray;

    #[test]
    fn a_peer_that_never_joins_stops_the_others_after_the_timeout() {
        let _session = SESSION.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        collective::reset_collective::<B>();
        let peer = Collective {
            id: PeerId::from(0usize),
            rank: 0,
            peers: 2,
            timeout: Duration::from_millis(300),
            config: CollectiveConfig::default().with_num_devices(2),
        };
        let start = std::time::Instant::now();
        let err = peer.join::<B>(&Default::default()).unwrap_err().to_string();
        assert!(err.starts_with("peer 0 of 2: the other peers did not all join within 0.3 s"), "{err}");
        assert!(start.elapsed() < Duration::from_secs(5));
        collective::reset_collective::<B>();
    }

    #[test]
    fn layouts_that_cannot_work_are_refused() {
        let p = ParallelConfig::default();
        assert!(p.validate(2, 2).is_ok());
        let err = p.validate(2, 3).unwrap_err().to_string();
        assert!(err.contains("batch_size") && err.contains("multiple of 2"), "{err}");
        let two = ParallelConfig { nodes: 2, ..ParallelConfig::default() };
        assert!(two.validate(1, 2).unwrap_err().to_string().contains("orchestrator"));
        let bad_rank = ParallelConfig { node_rank: 2, ..two.clone() };
        assert!(bad_rank.validate(1, 2).is_err());
        let ok = ParallelConfig {
            orchestrator: Some("127.0.0.1:4000".into()),
            node_address: Some("127.0.0.1:4001".into()),
            ..two
        };
        assert!(ok.validate(1, 2).is_ok() && ok.collective(1).is_ok());
        let no_port = ParallelConfig { node_address: Some("127.0.0.1".into()), ..ok };
        assert!(no_port.collective(1).is_err());
        assert_eq!(ws_address("h:1"), "ws://h:1");
        assert_eq!(ws_address("ws://h:1"), "ws://h:1");
    }
}
