//! The run directory: one training run's config, checkpoints, metrics log and evaluation.
//!
//! ```text
//! RUN/
//!   run.json            what this directory holds (kind, config hash), written once
//!   config.json         the full training config, written once
//!   LOCK                present while a command writes here (holds its process id)
//!   metrics.jsonl       one JSON object per line, appended (a torn last line is ignored)
//!   checkpoints/
//!     step-000200/      written as .tmp-step-000200 and renamed when complete
//!       model.mpk  optim.mpk  state.json
//!   eval.json           the evaluation, written atomically
//! ```
//!
//! Every file is written to a temporary name and renamed, so a crash never leaves a half-written
//! file under its real name.

use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// What a run directory holds, written once at creation.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunManifest {
    /// Format version of the run directory layout.
    pub format_version: u32,
    /// A hash of the training config, so a directory is never reused for another run.
    pub config_hash: String,
}

/// The current run-directory layout version.
pub const RUN_FORMAT_VERSION: u32 = 1;

/// An open, locked run directory. The lock is released on drop.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    lock: PathBuf,
}

impl RunDir {
    /// Opens `root` for a run whose config hashes to `config_hash`: creates it when absent or
    /// empty, reopens it when it holds the same run (for `--resume` or evaluation), and refuses a
    /// directory holding another run or anything else. Takes the lock.
    pub fn open(root: &Path, config_hash: &str) -> Result<Self, TrainError> {
        fs::create_dir_all(root).map_err(|e| TrainError::io(root, e))?;
        let manifest_path = root.join("run.json");
        if manifest_path.exists() {
            let manifest: RunManifest = read_json(&manifest_path)?;
            if manifest.format_version > RUN_FORMAT_VERSION {
                return Err(TrainError::invalid(
                    &manifest_path,
                    "format_version",
                    format!("{} is newer than this program's {RUN_FORMAT_VERSION}", manifest.format_version),
                ));
            }
            if manifest.config_hash != config_hash {
                return Err(TrainError::invalid(
                    &manifest_path,
                    "config_hash",
                    format!(
                        "the directory holds another run (config {}, this one {config_hash}); choose a new output directory",
                        manifest.config_hash
                    ),
                ));
            }
        } else {
            let foreign = fs::read_dir(root)
                .map_err(|e| TrainError::io(root, e))?
                .filter_map(Result::ok)
                .any(|e| e.file_name() != "LOCK");
            if foreign {
                return Err(TrainError::invalid(
                    root,
                    "directory",
                    "is not empty and holds no run.json; refusing to write a run into it".into(),
                ));
            }
        }
        let lock = take_lock(root)?;
        let dir = Self { root: root.to_path_buf(), lock };
        if !manifest_path.exists() {
            let manifest =
                RunManifest { format_version: RUN_FORMAT_VERSION, config_hash: config_hash.to_string() };
            write_json_atomic(&manifest_path, &manifest)?;
        }
        Ok(dir)
    }

    /// The directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Path of a file in the run directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    /// The checkpoints folder.
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join("checkpoints")
    }

    /// Appends one JSON object as one line to `metrics.jsonl` (a single write, then flushed).
    pub fn append_metrics<T: Serialize>(&self, record: &T) -> Result<(), TrainError> {
        let path = self.path("metrics.jsonl");
        let mut line =
            serde_json::to_string(record).map_err(|e| TrainError::invalid(&path, "record", e.to_string()))?;
        line.push('\n');
        let mut file =
            OpenOptions::new().create(true).append(true).open(&path).map_err(|e| TrainError::io(&path, e))?;
        file.write_all(line.as_bytes()).map_err(|e| TrainError::io(&path, e))?;
        file.flush().map_err(|e| TrainError::io(&path, e))
    }

    /// Reads every complete line of `metrics.jsonl` (a torn last line, left by a crash, is
    /// skipped; a malformed line elsewhere is an error naming its line number).
    pub fn read_metrics(&self) -> Result<Vec<serde_json::Value>, TrainError> {
        read_jsonl(&self.path("metrics.jsonl"))
    }

    /// Rewrites `metrics.jsonl` keeping only records whose `step` is at most `last_step` (used on
    /// resume, so that steps after the last checkpoint are not logged twice).
    pub fn truncate_metrics(&self, last_step: usize) -> Result<(), TrainError> {
        let path = self.path("metrics.jsonl");
        if !path.exists() {
            return Ok(());
        }
        let kept: Vec<serde_json::Value> = self
            .read_metrics()?
            .into_iter()
            .filter(|v| {
                v.get("step").and_then(serde_json::Value::as_u64).is_none_or(|s| s as usize <= last_step)
            })
            .collect();
        let mut text = String::new();
        for v in kept {
            text.push_str(&v.to_string());
            text.push('\n');
        }
        write_atomic(&path, text.as_bytes())
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        // Best effort: a lock left behind by a crash is detected as stale by its process id.
        let _ = fs::remove_file(&self.lock);
    }
}

/// Takes `root/LOCK`, replacing it only when the process that wrote it is gone.
fn take_lock(root: &Path) -> Result<PathBuf, TrainError> {
    let lock = root.join("LOCK");
    for _ in 0..2 {
        match OpenOptions::new().write(true).create_new(true).open(&lock) {
            Ok(mut f) => {
                write!(f, "{}", std::process::id()).map_err(|e| TrainError::io(&lock, e))?;
                return Ok(lock);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                let holder = fs::read_to_string(&lock).unwrap_or_default();
                let pid: Option<u32> = holder.trim().parse().ok();
                let alive =
                    pid.is_some_and(|p| p == std::process::id() || Path::new(&format!("/proc/{p}")).exists());
                if alive {
                    return Err(TrainError::Locked {
                        path: root.to_path_buf(),
                        holder: holder.trim().to_string(),
                    });
                }
                fs::remove_file(&lock).map_err(|e| TrainError::io(&lock, e))?;
            }
            Err(e) => return Err(TrainError::io(&lock, e)),
        }
    }
    Err(TrainError::Locked { path: root.to_path_buf(), holder: "unknown".into() })
}

/// Writes `bytes` to `path` through a temporary file in the same folder, then renames it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let tmp = temp_name(path);
    {
        let mut f = File::create(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| TrainError::io(&tmp, e))?;
        f.sync_all().map_err(|e| TrainError::io(&tmp, e))?;
    }
    fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))
}

/// Serialises `value` as pretty JSON and writes it atomically.
pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let text =
        serde_json::to_string_pretty(value).map_err(|e| TrainError::invalid(path, "json", e.to_string()))?;
    write_atomic(path, text.as_bytes())
}

/// Reads and parses a JSON file, naming the file (and serde's line and column) on error.
pub fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, TrainError> {
    let text = fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| TrainError::invalid(path, "json", e.to_string()))
}

fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>, TrainError> {
    let text = match fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(TrainError::io(path, e)),
    };
    let complete = text.ends_with('\n');
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str(line) {
            Ok(v) => out.push(v),
            Err(_) if i + 1 == lines.len() && !complete => {}
            Err(e) => return Err(TrainError::invalid(path, &format!("line {}", i + 1), e.to_string())),
        }
    }
    Ok(out)
}

fn temp_name(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".tmp-{}-{name}", std::process::id()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_another_run_and_foreign_directories() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        drop(RunDir::open(&root, "aaa").unwrap());
        let again = RunDir::open(&root, "aaa");
        assert!(again.is_ok(), "same run reopens");
        drop(again);
        let err = RunDir::open(&root, "bbb").unwrap_err().to_string();
        assert!(err.contains("holds another run"), "{err}");
        let foreign = dir.path().join("foreign");
        fs::create_dir_all(&foreign).unwrap();
        fs::write(foreign.join("notes.txt"), "x").unwrap();
        let err = RunDir::open(&foreign, "aaa").unwrap_err().to_string();
        assert!(err.contains("not empty"), "{err}");
    }

    #[test]
    fn lock_refuses_a_live_holder_and_replaces_a_stale_one() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let first = RunDir::open(&root, "h").unwrap();
        // A live process holds the lock: pid 1 always exists.
        drop(first);
        fs::write(root.join("LOCK"), "1").unwrap();
        let err = RunDir::open(&root, "h").unwrap_err().to_string();
        assert!(err.contains("locked"), "{err}");
        // A stale lock from a dead process is taken over.
        fs::write(root.join("LOCK"), "4294967").unwrap();
        assert!(RunDir::open(&root, "h").is_ok());
    }

    #[test]
    fn metrics_skip_a_torn_last_line_and_truncate() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::open(&dir.path().join("r"), "h").unwrap();
        for step in 1..=4 {
            run.append_metrics(&serde_json::json!({ "step": step, "loss": 1.0 / step as f64 })).unwrap();
        }
        let path = run.path("metrics.jsonl");
        let mut text = fs::read_to_string(&path).unwrap();
        text.push_str("{\"step\": 5, \"lo");
        fs::write(&path, text).unwrap();
        assert_eq!(run.read_metrics().unwrap().len(), 4);
        run.truncate_metrics(2).unwrap();
        assert_eq!(run.read_metrics().unwrap().len(), 2);
        fs::write(&path, "{\"step\": 1}\nnot json\n{\"step\": 3}\n").unwrap();
        let err = run.read_metrics().unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
    }
}
