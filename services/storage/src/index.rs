//! The trial index: what every file in the storage directory holds, read from MCAP summaries
//! (complete files) and kept up to date as trials finish. Corrupt files are listed with their
//! error, never fatal.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use wakeline_schema::TrialConfig;

use crate::file::PART_SUFFIX;

/// Metadata record names.
pub const META_TRIAL: &str = "wakeline.trial";
pub const META_END: &str = "wakeline.end";
pub const META_RECOVERY: &str = "wakeline.recovery";
/// On a trial's continuation file (storage restarted mid-trial): `file` (the part it continues,
/// relative to the storage directory) and `gap_ns` (the time between the two parts).
pub const META_CONTINUES: &str = "wakeline.continues";
/// On a file storage began as an interrupted trial's continuation that the robot's next trial
/// event refuted (another trial had begun while storage was down): `reason`. Not a trial.
pub const META_UNATTRIBUTED: &str = "wakeline.unattributed";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FileStatus {
    Recording,
    Complete,
    /// Rebuilt from an unfinished file after a crash.
    Recovered,
    Corrupt,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelInfo {
    pub topic: String,
    pub message_encoding: String,
    pub schema: String,
    pub messages: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialEntry {
    pub robot: String,
    /// Trial id, or `session-<ms>` for samples outside any trial.
    pub name: String,
    pub is_trial: bool,
    pub config: Option<TrialConfig>,
    pub start_ns: u64,
    pub end_ns: u64,
    pub messages: u64,
    pub channels: Vec<ChannelInfo>,
    /// Path relative to the storage directory.
    pub file: String,
    pub bytes: u64,
    pub status: FileStatus,
    pub error: Option<String>,
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// For the continuation of a trial that storage restarted in: the file of the part before
    /// it (the two are one trial with a gap).
    #[serde(default)]
    pub continues: Option<String>,
}

/// Reads a finished file's summary into an entry.
pub fn read_entry(root: &Path, path: &Path) -> TrialEntry {
    let rel = path
        .strip_prefix(root)
        .unwrap_or(path)
        .display()
        .to_string();
    let robot = path
        .parent()
        .and_then(|p| p.file_name())
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().trim_end_matches(".mcap").to_owned())
        .unwrap_or_default();
    let mut e = TrialEntry {
        robot,
        is_trial: !name.starts_with("session-"),
        name,
        config: None,
        start_ns: 0,
        end_ns: 0,
        messages: 0,
        channels: vec![],
        file: rel,
        bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
        status: FileStatus::Complete,
        error: None,
        metadata: BTreeMap::new(),
        continues: None,
    };
    if let Err(err) = fill(&mut e, path) {
        e.status = FileStatus::Corrupt;
        e.error = Some(err);
    }
    e
}

fn fill(e: &mut TrialEntry, path: &Path) -> Result<(), String> {
    let buf = std::fs::read(path).map_err(|x| x.to_string())?;
    let summary = mcap::Summary::read(&buf)
        .map_err(|x| format!("unreadable summary: {x}"))?
        .ok_or("no summary section")?;
    for idx in &summary.metadata_indexes {
        let m = mcap::read::metadata(&buf, idx).map_err(|x| format!("metadata: {x}"))?;
        e.metadata.insert(m.name.clone(), m.metadata);
    }
    if let Some(cfg) = e.metadata.get(META_TRIAL).and_then(|m| m.get("config")) {
        e.config = serde_json::from_str(cfg).ok();
    }
    if e.metadata.contains_key(META_RECOVERY) {
        e.status = FileStatus::Recovered;
    }
    if e.metadata.contains_key(META_UNATTRIBUTED) {
        e.is_trial = false;
    }
    e.continues = e
        .metadata
        .get(META_CONTINUES)
        .and_then(|m| m.get("file"))
        .cloned();
    let stats = summary.stats.as_ref();
    e.messages = stats.map(|s| s.message_count).unwrap_or(0);
    e.start_ns = stats.map(|s| s.message_start_time).unwrap_or(0);
    e.end_ns = stats.map(|s| s.message_end_time).unwrap_or(0);
    let mut channels: Vec<ChannelInfo> = summary
        .channels
        .values()
        .map(|c| ChannelInfo {
            topic: c.topic.clone(),
            message_encoding: c.message_encoding.clone(),
            schema: c
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default(),
            messages: stats
                .and_then(|s| s.channel_message_counts.get(&c.id).copied())
                .unwrap_or(0),
        })
        .collect();
    channels.sort_by(|a, b| a.topic.cmp(&b.topic));
    e.channels = channels;
    Ok(())
}

/// Every `.mcap` below `root` (robot folders), sorted.
pub fn files(root: &Path, suffix: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(robots) = std::fs::read_dir(root) else {
        return out;
    };
    for r in robots.flatten() {
        let Ok(entries) = std::fs::read_dir(r.path()) else {
            continue;
        };
        for f in entries.flatten() {
            let p = f.path();
            if p.file_name()
                .is_some_and(|n| n.to_string_lossy().ends_with(suffix))
            {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// Scans a storage directory.
pub fn scan(root: &Path) -> Vec<TrialEntry> {
    files(root, ".mcap")
        .iter()
        .filter(|p| !p.to_string_lossy().ends_with(PART_SUFFIX))
        .map(|p| read_entry(root, p))
        .collect()
}
