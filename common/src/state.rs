//! Small state a service must keep across restarts (the highest model release run, the newest
//! trial event obeyed): one JSON file, written aside and renamed so a crash leaves the old state
//! or the new one, never half of either.

use std::path::{Path, PathBuf};

use serde::{de::DeserializeOwned, Serialize};

#[derive(Debug, thiserror::Error)]
#[error("state file {path}: {why}")]
pub struct StateError {
    pub path: String,
    pub why: String,
}

fn err(path: &Path, why: impl ToString) -> StateError {
    StateError {
        path: path.display().to_string(),
        why: why.to_string(),
    }
}

/// The state in `path`, or `None` when there is no such file. A file that does not parse is an
/// error: starting afresh would forget what it guards.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<Option<T>, StateError> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| err(path, e)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(err(path, e)),
    }
}

/// Writes `value` to `path` atomically (its directory is made if needed).
pub fn write<T: Serialize>(path: &Path, value: &T) -> Result<(), StateError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(path, e))?;
    }
    let text = serde_json::to_string_pretty(value).map_err(|e| err(path, e))?;
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).map_err(|e| err(path, e))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, e))
}

/// Where a service keeps `file` when no flag names one: systemd's `$STATE_DIRECTORY`, else
/// `~/.local/state/wakeline/`.
pub fn default_path(file: &str) -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("STATE_DIRECTORY") {
        return Some(Path::new(&d).join(file));
    }
    std::env::var_os("HOME").map(|h| Path::new(&h).join(".local/state/wakeline").join(file))
}
