//! The run directory: one training run's config, checkpoints, metrics log and evaluation.
//!
//! ```text
//! RUN/
//!   run.json            what this directory holds (kind, config hash), written once
//!   config.json         the full training config, written once
//!   LOCK                locked (an OS file lock) while a command writes here; holds its process id
//!   metrics.jsonl       one JSON object per line, appended (a torn last line is ignored)
//!   checkpoints/
//!     step-000200/      written as .tmp-step-000200 and renamed when complete
//!       model.mpk  optim.mpk  state.json
//!       timing.json     the training seconds up to it (when every invocation's are known)
//!   eval.json           the evaluation, written atomically
//! ```
//!
//! Every file is written to a temporary name and renamed, so a crash never leaves a half-written
//! file under its real name.

use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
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

/// An open, locked run directory. The lock is released on drop, and by the operating system
/// when the process ends however it ends, so a crash never leaves a stale lock behind.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    /// `root/LOCK`, held with an exclusive OS lock for the life of this value.
    lock: File,
}

impl RunDir {
    /// Opens `root` for a run whose config hashes to `config_hash`: creates it when absent or
    /// empty, reopens it when it holds the same run (for `--resume` or evaluation), and refuses a
    /// directory holding another run or anything else. Takes the lock.
    pub fn open(root: &Path, config_hash: &str) -> Result<Self, TrainError> {
        Self::open_accepting(root, config_hash, None)
    }

    /// [`RunDir::open`] for the run of `config`: a directory written under the config's
    /// [`TrainConfig::legacy_hash`] opens too, and its `run.json` is rewritten to the canonical
    /// [`TrainConfig::hash`] (nothing else in it changes).
    pub fn open_config(root: &Path, config: &TrainConfig) -> Result<Self, TrainError> {
        Self::open_accepting(root, &config.hash(), Some(&config.legacy_hash()))
    }

    fn open_accepting(root: &Path, config_hash: &str, legacy: Option<&str>) -> Result<Self, TrainError> {
        fs::create_dir_all(root).map_err(|e| TrainError::io(root, e))?;
        let manifest_path = root.join("run.json");
        // A foreign directory is refused before a LOCK file is created in it.
        if !manifest_path.exists() {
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
        // The manifest is read and written under the lock, so that two commands starting at once
        // cannot both find no run.json and the second overwrite the first's.
        let lock = take_lock(root)?;
        let dir = Self { root: root.to_path_buf(), lock };
        if manifest_path.exists() {
            let manifest: RunManifest = read_json(&manifest_path)?;
            if manifest.format_version > RUN_FORMAT_VERSION {
                return Err(TrainError::invalid(
                    &manifest_path,
                    "format_version",
                    format!("{} is newer than this program's {RUN_FORMAT_VERSION}", manifest.format_version),
                ));
            }
            if legacy == Some(manifest.config_hash.as_str()) && manifest.config_hash != config_hash {
                let upgraded = RunManifest { config_hash: config_hash.to_string(), ..manifest };
                write_json_atomic(&manifest_path, &upgraded)?;
            } else if manifest.config_hash != config_hash {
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
        // Empty the holder's id; closing the file (right after) releases the OS lock. The file
        // itself stays: removing it would let a process that opened the old file and one that
        // creates a new one both hold "the" lock.
        let _ = self.lock.set_len(0);
        let _ = self.lock.unlock();
    }
}

/// Takes `root/LOCK` with an exclusive, non-blocking OS file lock (`flock` on Unix, `LockFileEx`
/// on Windows) and writes this process's id into it for the message another command shows (on
/// Unix: Windows' locks are mandatory, so there the message says "unknown"). The
/// file is never removed, so every command locks the same file; a holder that died has released
/// its lock with its last file handle.
fn take_lock(root: &Path) -> Result<File, TrainError> {
    let path = root.join("LOCK");
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| TrainError::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            let holder = holder.trim();
            return Err(TrainError::Locked {
                path: root.to_path_buf(),
                holder: if holder.is_empty() { "unknown".into() } else { holder.to_string() },
            });
        }
        Err(TryLockError::Error(e)) => return Err(TrainError::io(&path, e)),
    }
    file.set_len(0).map_err(|e| TrainError::io(&path, e))?;
    write!(file, "{}", std::process::id()).map_err(|e| TrainError::io(&path, e))?;
    file.flush().map_err(|e| TrainError::io(&path, e))?;
    Ok(file)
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
    fn a_run_written_under_the_legacy_hash_opens_and_is_renamed() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let config = TrainConfig::tiny();
        drop(RunDir::open(&root, &config.legacy_hash()).unwrap());
        drop(RunDir::open_config(&root, &config).unwrap());
        let manifest: RunManifest = read_json(&root.join("run.json")).unwrap();
        assert_eq!(manifest.config_hash, config.hash());
        drop(RunDir::open(&root, &config.hash()).unwrap());
        let other = TrainConfig { seed: 5, ..TrainConfig::tiny() };
        let err = RunDir::open_config(&root, &other).unwrap_err().to_string();
        assert!(err.contains("holds another run"), "{err}");
    }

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

    /// Whether some open file handle holds `root/LOCK`'s OS lock.
    fn is_locked(root: &Path) -> bool {
        let file = File::open(root.join("LOCK")).unwrap();
        matches!(file.try_lock(), Err(TryLockError::WouldBlock))
    }

    #[test]
    fn lock_refuses_a_second_opener_and_is_released_on_drop() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let first = RunDir::open(&root, "h").unwrap();
        assert!(is_locked(&root));
        // The lock belongs to the open file, so a second opener is refused even in this process.
        let err = RunDir::open(&root, "h").unwrap_err().to_string();
        // Windows' locks are mandatory: another handle cannot read the holder's id there.
        if cfg!(unix) {
            assert_eq!(fs::read_to_string(root.join("LOCK")).unwrap(), std::process::id().to_string());
            assert!(err.contains(&format!("locked by process {}", std::process::id())), "{err}");
        } else {
            assert!(err.contains("is locked by process"), "{err}");
        }
        drop(first);
        assert!(!is_locked(&root), "dropping the run directory releases its lock");
        assert_eq!(fs::read_to_string(root.join("LOCK")).unwrap(), "");
        // A LOCK file left by a process that died (its id inside, no OS lock) is simply taken.
        fs::write(root.join("LOCK"), "4294967").unwrap();
        let again = RunDir::open(&root, "h").unwrap();
        assert!(is_locked(&root));
        drop(again);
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
