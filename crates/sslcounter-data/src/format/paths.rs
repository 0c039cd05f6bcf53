//! Paths inside a dataset directory: safe components for written names, and checks that every
//! path a manifest names stays inside its directory.

use std::path::{Path, PathBuf};

use crate::error::DataError;

/// Makes a string safe as one path component: characters other than ASCII letters, digits,
/// `-`, `_` and `.` become `_`, and so do the whole of `""`, `.` and `..` (which would name
/// the directory itself or its parent).
pub(crate) fn safe_component(s: &str) -> String {
    let out: String = s
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') { c } else { '_' })
        .collect();
    match out.as_str() {
        "" | "." | ".." => "_".repeat(out.len().max(1)),
        _ => out,
    }
}

/// The [`DataError::PathOutside`] of `relative` (field `field` of `source`) and `reason`.
fn outside(relative: &str, reason: &str, root: &Path, source: &Path, field: &str) -> DataError {
    DataError::PathOutside {
        path: source.to_path_buf(),
        field: field.to_string(),
        detail: format!("`{relative}` {reason}; every path in a dataset must stay inside {}", root.display()),
    }
}

/// Checks, without touching the disk, that `relative` (field `field` of the file `source`) names
/// something inside the directory it is relative to: not empty, not absolute (no root, no drive
/// prefix), and never climbing above that directory with `..`.
pub fn check_relative(relative: &str, root: &Path, source: &Path, field: &str) -> Result<(), DataError> {
    use std::path::Component;
    let refuse = |reason: &str| outside(relative, reason, root, source, field);
    if relative.is_empty() {
        return Err(refuse("is empty"));
    }
    let mut depth = 0usize;
    for component in Path::new(relative).components() {
        match component {
            Component::Prefix(_) | Component::RootDir => {
                return Err(refuse("is absolute; write it relative to the dataset directory"))
            }
            Component::CurDir => {}
            Component::ParentDir => {
                depth = depth.checked_sub(1).ok_or_else(|| refuse("climbs out of the directory with `..`"))?
            }
            Component::Normal(_) => depth += 1,
        }
    }
    Ok(())
}

/// Resolves `relative` (field `field` of the file `source`) inside the directory `root`: the
/// checks of [`check_relative`], then, when the path exists, the real path (symbolic links
/// followed, [`std::fs::canonicalize`]) must lie inside `root`'s real path. Returns
/// `root/relative`; a path that does not exist is returned as it is, for the reader to report
/// as missing.
pub fn resolve_inside(relative: &str, root: &Path, source: &Path, field: &str) -> Result<PathBuf, DataError> {
    check_relative(relative, root, source, field)?;
    let joined = root.join(relative);
    let Ok(real) = std::fs::canonicalize(&joined) else { return Ok(joined) };
    let real_root = std::fs::canonicalize(root).map_err(|e| DataError::io(root, e))?;
    if real.starts_with(&real_root) {
        Ok(joined)
    } else {
        let reason =
            format!("resolves (through a symbolic link) to {}, outside the directory", real.display());
        Err(outside(relative, &reason, root, source, field))
    }
}
