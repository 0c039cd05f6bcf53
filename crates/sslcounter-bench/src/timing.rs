//! Timing and reporting helpers shared by the benchmark binaries.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::error::{BenchError, Result};

/// Wall-clock statistics of repeated runs, in milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    /// Median over the timed repetitions.
    pub median_ms: f64,
    /// Fastest repetition.
    pub min_ms: f64,
    /// Slowest repetition.
    pub max_ms: f64,
    /// Untimed warm-up runs before the timed ones.
    pub warmup: usize,
    /// Timed repetitions.
    pub repetitions: usize,
}

impl Timing {
    /// The statistics of `millis`, the timed repetitions in any order (at least one).
    pub fn from_millis(mut millis: Vec<f64>, warmup: usize) -> Result<Self> {
        let n = millis.len();
        if n == 0 {
            return Err(BenchError::Invalid {
                name: "repetitions",
                detail: "must be at least 1".to_string(),
            });
        }
        millis.sort_by(f64::total_cmp);
        let median_ms = if n % 2 == 1 { millis[n / 2] } else { 0.5 * (millis[n / 2 - 1] + millis[n / 2]) };
        Ok(Self { median_ms, min_ms: millis[0], max_ms: millis[n - 1], warmup, repetitions: n })
    }
}

/// Runs `f` `warmup` times untimed, then `repetitions` (`>= 1`) times timed; `f` gets the run's
/// index (`0..warmup` for the warm-up runs, then `warmup..warmup + repetitions`).
pub fn time_runs(
    warmup: usize,
    repetitions: usize,
    mut f: impl FnMut(usize) -> Result<f64>,
) -> Result<Timing> {
    if repetitions == 0 {
        return Err(BenchError::Invalid { name: "repetitions", detail: "must be at least 1".to_string() });
    }
    for i in 0..warmup {
        std::hint::black_box(f(i)?);
    }
    let mut ms = Vec::with_capacity(repetitions);
    for i in 0..repetitions {
        let start = Instant::now();
        std::hint::black_box(f(warmup + i)?);
        ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Timing::from_millis(ms, warmup)
}

/// Forward, backward and whole-step times of a step repeated after warm-up runs, for the
/// benchmarks that compare two builds (`benches/lifting_step.rs`, `benches/decoder_step.rs`).
#[derive(Debug, Clone, Default)]
pub struct SplitTimes {
    warmup: usize,
    seen: usize,
    forward: Vec<f64>,
    backward: Vec<f64>,
}

/// [`SplitTimes`]' statistics: forward, backward and their sum per step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitTiming {
    /// The forward half.
    pub forward: Timing,
    /// The backward half.
    pub backward: Timing,
    /// Both.
    pub step: Timing,
}

impl SplitTimes {
    /// Ignores the first `warmup` steps pushed.
    pub fn new(warmup: usize) -> Self {
        Self { warmup, ..Self::default() }
    }

    /// Records one step's halves, in milliseconds (dropped while warming up).
    pub fn push(&mut self, forward_ms: f64, backward_ms: f64) {
        self.seen += 1;
        if self.seen > self.warmup {
            self.forward.push(forward_ms);
            self.backward.push(backward_ms);
        }
    }

    /// The statistics of the timed steps (at least one).
    pub fn finish(self) -> Result<SplitTiming> {
        let step = self.forward.iter().zip(&self.backward).map(|(f, b)| f + b).collect();
        Ok(SplitTiming {
            forward: Timing::from_millis(self.forward, self.warmup)?,
            backward: Timing::from_millis(self.backward, self.warmup)?,
            step: Timing::from_millis(step, self.warmup)?,
        })
    }
}

/// The command line of the A/B benchmarks: `[OUT.json] [--repetitions=N] [--backends=...]`.
/// Returns the output path (`default_out` when none is given) and the repetitions (default 60,
/// at least 1); `--backends` is read by [`selected_backends`].
pub fn ab_args(default_out: &str) -> Result<(std::path::PathBuf, usize)> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = args.iter().find(|a| !a.starts_with("--")).map_or_else(|| default_out.into(), Into::into);
    let repetitions = match args.iter().find_map(|a| a.strip_prefix("--repetitions=")) {
        Some(n) => n
            .parse::<usize>()
            .map_err(|e| BenchError::Invalid { name: "--repetitions", detail: format!("{n}: {e}") })?,
        None => 60,
    };
    if repetitions == 0 {
        return Err(BenchError::Invalid { name: "--repetitions", detail: "must be at least 1".into() });
    }
    Ok((out, repetitions))
}

/// The command line every benchmark binary takes: `[OUT.json] [--quick]`. Returns the output
/// path (`default_out` when none is given) and whether `--quick` was passed.
pub fn bench_args(default_out: &str) -> (std::path::PathBuf, bool) {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let out = args.iter().find(|a| !a.starts_with("--")).map_or_else(|| default_out.into(), Into::into);
    (out, quick)
}

/// The backends named by a `--backends=a,b` argument among `known` (every one of `known`, in
/// order, when the argument is absent), each once; an unknown name is an error that lists
/// `known`.
pub fn selected_backends(known: &[&'static str]) -> Result<Vec<&'static str>> {
    let Some(list) = std::env::args().find_map(|a| a.strip_prefix("--backends=").map(str::to_string)) else {
        return Ok(known.to_vec());
    };
    let mut selected = Vec::new();
    for name in list.split(',') {
        let key = known.iter().copied().find(|b| *b == name.trim()).ok_or_else(|| BenchError::Invalid {
            name: "--backends",
            detail: format!("unknown backend '{name}' ({})", known.join(", ")),
        })?;
        if !selected.contains(&key) {
            selected.push(key);
        }
    }
    Ok(selected)
}

/// Measures each backend of `keys` in a process of its own: runs this benchmark binary again
/// as `OUT.KEY.part.json --backends=KEY [--quick]` per key, one after another, and returns the
/// `runs` of the reports they write, in order (the part files are removed).
///
/// A backend measured after another in the same process runs on the heap the first one left,
/// while a training run is a process with one backend. (Once, on the 2-core AMD EPYC of
/// 2026-12-24, flex's `small` training step took 296 ms after the ndarray runs in one process
/// and 270 and 271 ms alone, but runs alone spread from 247 to 313 ms that hour: one sample,
/// not a measured effect.) A part file is left behind only if this process is stopped while a
/// child runs; `bench/*.part.json` is ignored by git.
pub fn runs_in_own_processes(
    out: &std::path::Path,
    quick: bool,
    keys: &[&str],
) -> Result<Vec<serde_json::Value>> {
    let failed = |detail: String| BenchError::Invalid { name: "backend process", detail };
    let exe = std::env::current_exe().map_err(|e| failed(format!("cannot find this binary: {e}")))?;
    let mut runs = Vec::new();
    for key in keys {
        let part = out.with_extension(format!("{key}.part.json"));
        let mut command = std::process::Command::new(&exe);
        command.arg(&part).arg(format!("--backends={key}")).stdout(std::process::Stdio::null());
        if quick {
            command.arg("--quick");
        }
        let status = command.status().map_err(|e| failed(format!("running {}: {e}", exe.display())))?;
        if !status.success() {
            return Err(failed(format!("measuring {key} in its own process failed ({status})")));
        }
        let text = std::fs::read_to_string(&part).map_err(|e| failed(format!("{}: {e}", part.display())))?;
        let report: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| failed(format!("{}: {e}", part.display())))?;
        std::fs::remove_file(&part).map_err(|e| failed(format!("removing {}: {e}", part.display())))?;
        runs.extend(report["runs"].as_array().cloned().unwrap_or_default());
    }
    Ok(runs)
}

/// Writes `report` as pretty JSON to `out` (creating its directory), prints it on stdout and
/// says where it went on stderr.
pub fn write_report<T: Serialize>(out: &std::path::Path, report: &T) -> Result<()> {
    let failed = |detail: String| BenchError::Invalid { name: "report", detail };
    let json = serde_json::to_string_pretty(report).map_err(|e| failed(e.to_string()))?;
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).map_err(|e| failed(format!("{}: {e}", dir.display())))?;
    }
    std::fs::write(out, format!("{json}\n")).map_err(|e| failed(format!("{}: {e}", out.display())))?;
    println!("{json}");
    eprintln!("wrote {}", out.display());
    Ok(())
}

/// The current UTC time as `YYYY-MM-DD HH:MM UTC`, for stamping a report with when it was
/// measured or written.
pub fn utc_now() -> String {
    format_utc(time::OffsetDateTime::now_utc())
}

/// `t` as `YYYY-MM-DD HH:MM UTC` (converted to UTC first).
pub fn format_utc(t: time::OffsetDateTime) -> String {
    let t = t.to_offset(time::UtcOffset::UTC);
    format!("{:04}-{:02}-{:02} {:02}:{:02} UTC", t.year(), u8::from(t.month()), t.day(), t.hour(), t.minute())
}

/// Least-squares slope of `ln y` against `ln x` (1 for cost linear in `x`); `None` with fewer
/// than two distinct positive `x` or any non-positive value.
pub fn loglog_slope(points: &[(f64, f64)]) -> Option<f64> {
    if points.iter().any(|(x, y)| !(*x > 0.0 && *y > 0.0)) {
        return None;
    }
    let logs: Vec<(f64, f64)> = points.iter().map(|(x, y)| (x.ln(), y.ln())).collect();
    let n = logs.len() as f64;
    let mx = logs.iter().map(|p| p.0).sum::<f64>() / n;
    let my = logs.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = logs.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = logs.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 1e-12).then(|| sxy / sxx)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn split_times_drop_the_warm_up_and_add_the_halves() {
        let mut times = SplitTimes::new(1);
        for (f, b) in [(100.0, 100.0), (1.0, 4.0), (3.0, 2.0), (2.0, 9.0)] {
            times.push(f, b);
        }
        let t = times.finish().unwrap();
        assert_eq!((t.forward.median_ms, t.backward.median_ms, t.step.median_ms), (2.0, 4.0, 5.0));
        assert_eq!((t.step.min_ms, t.step.max_ms, t.step.repetitions, t.step.warmup), (5.0, 11.0, 3, 1));
        assert!(SplitTimes::new(2).finish().is_err());
    }

    #[test]
    fn statistics_of_known_samples() {
        let odd = Timing::from_millis(vec![3.0, 1.0, 2.0], 4).unwrap();
        assert_eq!(
            (odd.median_ms, odd.min_ms, odd.max_ms, odd.warmup, odd.repetitions),
            (2.0, 1.0, 3.0, 4, 3)
        );
        let even = Timing::from_millis(vec![4.0, 1.0, 3.0, 2.0], 0).unwrap();
        assert_eq!((even.median_ms, even.min_ms, even.max_ms), (2.5, 1.0, 4.0));
        assert!(Timing::from_millis(Vec::new(), 0).is_err());
    }

    #[test]
    fn warm_up_runs_come_first_and_are_not_counted() {
        let mut seen = Vec::new();
        let t = time_runs(2, 3, |i| {
            seen.push(i);
            Ok(0.0)
        })
        .unwrap();
        assert_eq!(seen, [0, 1, 2, 3, 4]);
        assert_eq!((t.warmup, t.repetitions), (2, 3));
        assert!(time_runs(0, 0, |_| Ok(0.0)).is_err());
        let failing = time_runs(1, 2, |i| {
            if i == 1 {
                Err(BenchError::Invalid { name: "x", detail: "y".into() })
            } else {
                Ok(0.0)
            }
        });
        assert!(failing.is_err());
    }

    #[test]
    fn slopes_of_power_laws() {
        let lin = [(1.0, 2.0), (2.0, 4.0), (8.0, 16.0)];
        assert!((loglog_slope(&lin).unwrap() - 1.0).abs() < 1e-12);
        let quad = [(1.0, 1.0), (3.0, 9.0)];
        assert!((loglog_slope(&quad).unwrap() - 2.0).abs() < 1e-12);
        assert!(loglog_slope(&[(1.0, 1.0)]).is_none());
        assert!(loglog_slope(&[(2.0, 1.0), (2.0, 3.0)]).is_none());
        assert!(loglog_slope(&[(1.0, 0.0), (2.0, 1.0)]).is_none());
    }

    #[test]
    fn timestamps_are_utc_to_the_minute() {
        let t = time::OffsetDateTime::from_unix_timestamp(1_781_740_800 + 3 * 3600 + 7 * 60 + 59).unwrap();
        assert_eq!(format_utc(t), "2026-06-18 03:07 UTC");
        let east = t.to_offset(time::UtcOffset::from_hms(5, 30, 0).unwrap());
        assert_eq!(format_utc(east), "2026-06-18 03:07 UTC");
        assert!(utc_now().ends_with(" UTC") && utc_now().len() == 20);
    }
}
