//! Several training cells at once (`reproduce-tables --jobs N`).
//!
//! One training run does not keep a small machine busy: most of a step is a chain of small
//! tensor operations on one thread, and the matrix products it hands to the thread pool are too
//! small to scale. Two runs with one thread each make more steps per second in all than one run
//! with two threads (docs/experiments.md section 11), so the reproduction can train `N` cells at
//! once, each child limited to `cores / N` threads.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::Result;

/// Threads each of `jobs` concurrent children may use on a machine with `cores` cores (at least
/// one).
pub(crate) fn threads_per_job(cores: usize, jobs: usize) -> usize {
    (cores / jobs.max(1)).max(1)
}

/// The environment that limits a child process to `threads` threads: rayon's pool (burn-flex's
/// matrix products, burn-ndarray's parallel loops, the project's kernels) and matrixmultiply's
/// own threads (burn-ndarray's matrix products).
pub(crate) fn thread_env(threads: usize) -> [(&'static str, String); 2] {
    [("RAYON_NUM_THREADS", threads.to_string()), ("MATMUL_NUM_THREADS", threads.to_string())]
}

/// Runs `f` on every item, at most `jobs` at a time, starting them in order. Returns one entry
/// per item, in the items' order: `Some(result)` for each item that ran, `None` for those never
/// started because an earlier one failed (after the first error no new item starts; the ones
/// already running finish).
pub(crate) fn run_all<T, R, F>(items: &[T], jobs: usize, f: F) -> Vec<Option<Result<R>>>
where
    T: Sync,
    R: Send,
    F: Fn(&T) -> Result<R> + Sync,
{
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Mutex<Vec<Option<Result<R>>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    let worker = || loop {
        if failed.load(Ordering::SeqCst) {
            break;
        }
        let i = next.fetch_add(1, Ordering::SeqCst);
        let Some(item) = items.get(i) else { break };
        let result = f(item);
        if result.is_err() {
            failed.store(true, Ordering::SeqCst);
        }
        // A worker that panicked poisons the lock; the entries it left are still valid.
        results.lock().unwrap_or_else(|e| e.into_inner())[i] = Some(result);
    };
    std::thread::scope(|s| {
        for _ in 1..jobs.clamp(1, items.len().max(1)) {
            s.spawn(worker);
        }
        worker();
    });
    results.into_inner().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn every_item_runs_once_with_at_most_jobs_at_a_time() {
        let items: Vec<usize> = (0..12).collect();
        let (running, most) = (AtomicUsize::new(0), AtomicUsize::new(0));
        let out = run_all(&items, 3, |&i| {
            let now = running.fetch_add(1, Ordering::SeqCst) + 1;
            most.fetch_max(now, Ordering::SeqCst);
            std::thread::sleep(Duration::from_millis(20));
            running.fetch_sub(1, Ordering::SeqCst);
            Ok(i * 10)
        });
        let values: Vec<usize> = out.into_iter().map(|r| r.unwrap().unwrap()).collect();
        assert_eq!(values, (0..12).map(|i| i * 10).collect::<Vec<_>>());
        let most = most.load(Ordering::SeqCst);
        // Three workers sleeping 20 ms each overlap; never more than three at once.
        assert!((2..=3).contains(&most), "{most} items ran at once");
    }

    #[test]
    fn after_an_error_no_new_item_starts() {
        let items: Vec<usize> = (0..10).collect();
        let out = run_all(&items, 1, |&i| if i == 3 { anyhow::bail!("cell {i} failed") } else { Ok(i) });
        assert!(out[..3].iter().all(|r| matches!(r, Some(Ok(_)))));
        assert_eq!(out[3].as_ref().unwrap().as_ref().unwrap_err().to_string(), "cell 3 failed");
        assert!(out[4..].iter().all(Option::is_none));
    }

    #[test]
    fn threads_are_shared_out_and_never_zero() {
        assert_eq!(threads_per_job(2, 1), 2);
        assert_eq!(threads_per_job(2, 2), 1);
        assert_eq!(threads_per_job(2, 4), 1);
        assert_eq!(threads_per_job(16, 3), 5);
        assert_eq!(threads_per_job(0, 0), 1);
    }
}
