//! Replays the saved inputs of a fuzz target (its corpus, `corpus/<target>/`, and any crash kept
//! under `artifacts/<target>/`) through a harness, for the crates' ordinary tests, which include
//! this file with `#[path]` (see `geometry.rs` for why a file and not a crate).

use std::path::Path;

/// The saved inputs of fuzz target `target` under the `fuzz/` directory `fuzz_dir`: its corpus
/// (`corpus/<target>/`) and any crash kept from a run (`artifacts/<target>/`), sorted.
pub fn saved_inputs(fuzz_dir: &Path, target: &str) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut files = Vec::new();
    for kind in ["corpus", "artifacts"] {
        let dir = fuzz_dir.join(kind).join(target);
        if !dir.exists() {
            continue;
        }
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            if path.is_file() {
                files.push(path);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Runs every saved input of `target` through `harness`; the first input that panics is
/// returned (`Ok(None)` when none does). Only for tests: it catches panics.
pub fn replay_saved_inputs(
    fuzz_dir: &Path,
    target: &str,
    harness: fn(&[u8]),
) -> std::io::Result<(usize, Option<std::path::PathBuf>)> {
    let files = saved_inputs(fuzz_dir, target)?;
    for file in &files {
        let bytes = std::fs::read(file)?;
        if std::panic::catch_unwind(|| harness(&bytes)).is_err() {
            return Ok((files.len(), Some(file.clone())));
        }
    }
    Ok((files.len(), None))
}
