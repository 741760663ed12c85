//! The storage service: subscribers feed a recording thread through a bounded queue (a full queue
//! back-pressures zenoh instead of dropping), files are flushed at least once a second, the index
//! and trial contents are served as queryables, and SIGINT/SIGTERM finish every open file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use wakeline_common::{Presence, Shutdown};
use wakeline_schema::{keys, ServiceStatus};

use crate::index::{self, FileStatus, TrialEntry};
use crate::record::{RecordCounters, Recorder};
use crate::recover;
use crate::snapshot::{Held, Snapshot};

#[derive(Debug, Clone)]
pub struct StorageConfig {
    pub dir: PathBuf,
    pub node: String,
    pub keys: Vec<String>,
    pub flush_interval: Duration,
    pub queue: usize,
    /// Payloads larger than this are dropped and counted (`oversize`), before they are queued.
    pub max_message_bytes: usize,
    /// When session files are split (`--split-size`, `--split-duration`).
    pub split: crate::record::SessionSplit,
    /// Snapshot mode: hold the last seconds, write only when asked.
    pub snapshot: Option<SnapshotConfig>,
}

/// `--snapshot S [--snapshot-max-mb M]`.
#[derive(Debug, Clone, Copy)]
pub struct SnapshotConfig {
    pub keep: Duration,
    pub max_bytes: u64,
}

impl StorageConfig {
    pub fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            node: "lab".into(),
            keys: default_keys(),
            flush_interval: Duration::from_millis(500),
            queue: 65_536,
            max_message_bytes: crate::record::DEFAULT_MAX_MESSAGE_BYTES,
            split: crate::record::SessionSplit::default(),
            snapshot: None,
        }
    }
}

impl StorageConfig {
    /// Checks what needs no network (node name, key expressions) and creates the directory:
    /// the binary calls it before its session opens, so a bad argument is named as such.
    pub fn check(&self) -> Result<()> {
        keys::validate_name("storage node", &self.node)?;
        for k in &self.keys {
            wakeline_common::validate_key_expr("--key", k)?;
        }
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("storage directory {}", self.dir.display()))
    }
}

/// The sensor, trial, estimate and status space of every robot: storage's subscriptions in the
/// schema's topology.
pub fn default_keys() -> Vec<String> {
    wakeline_schema::topology::storage_default_keys()
}

/// The index as served: finished files and files being written.
#[derive(Debug, Default)]
pub struct Index {
    pub done: BTreeMap<String, TrialEntry>,
    pub open: Vec<TrialEntry>,
}

impl Index {
    fn insert(&mut self, e: TrialEntry) {
        self.done.insert(e.file.clone(), e);
    }
    pub fn entries(&self) -> Vec<TrialEntry> {
        self.done
            .values()
            .cloned()
            .chain(self.open.iter().cloned())
            .collect()
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct StorageReport {
    pub counters: RecordCounters,
    pub recovered_files: usize,
}

/// The storage node's status, as every service publishes it.
fn status(presence: &Presence, state: &str, k: &RecordCounters, recovered: u64) -> ServiceStatus {
    presence.status(
        state,
        &[
            ("received", k.received),
            ("recorded", k.recorded),
            ("raw", k.raw),
            ("malformed", k.malformed),
            ("wrong_type", k.wrong_type),
            ("implausible", k.implausible),
            ("wildcard", k.wildcard),
            ("oversize", k.oversize),
            ("write_errors", k.write_errors),
            ("files_finished", k.files_finished),
            ("recovered_files", recovered),
            ("trials_resumed", k.trials_resumed),
            ("parts_unattributed", k.parts_unattributed),
            ("flushed", k.flushed),
            ("session_splits", k.session_splits),
            ("snapshots_written", k.snapshots_written),
            ("snapshots_refused", k.snapshots_refused),
        ],
    )
}

/// Runs the storage service until `shutdown` is set.
pub async fn run(
    cfg: StorageConfig,
    session: &zenoh::Session,
    shutdown: Shutdown,
) -> Result<StorageReport> {
    cfg.check()?;
    // Anything a crash left unfinished is recovered before new data arrives.
    let recoveries = recover::recover_all(&cfg.dir);
    for r in &recoveries {
        match (&r.output, &r.error) {
            (Some(out), why) => {
                tracing::warn!(part = %r.part.display(), out = %out.display(), messages = r.messages, truncation = ?why, "recovered an unfinished file")
            }
            (None, Some(e)) => {
                tracing::error!(part = %r.part.display(), error = %e, "unrecoverable file renamed .corrupt")
            }
            _ => {}
        }
    }
    let index = Arc::new(Mutex::new(Index::default()));
    {
        let mut ix = index.lock().map_err(|_| anyhow::anyhow!("index lock"))?;
        for e in index::scan(&cfg.dir) {
            if e.status == FileStatus::Corrupt {
                tracing::error!(file = %e.file, error = ?e.error, "corrupt file in storage (listed, not served)");
            }
            ix.insert(e);
        }
        tracing::info!(files = ix.done.len(), dir = %cfg.dir.display(), "storage index loaded");
    }

    let (tx, rx) = sync_channel::<Held>(cfg.queue);
    let oversize = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let mut subs = Vec::new();
    for k in &cfg.keys {
        let tx = tx.clone();
        let (max, over) = (cfg.max_message_bytes, oversize.clone());
        let sub = session
            .declare_subscriber(k.clone())
            .callback(move |s| {
                // Too large to queue: counted here, never copied.
                if s.payload().len() > max {
                    over.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    return;
                }
                let r = Held {
                    key: s.key_expr().as_str().to_owned(),
                    encoding: s.encoding().to_string(),
                    payload: s.payload().to_bytes().into_owned(),
                    recv_ns: wakeline_common::unix_ns(),
                };
                // Blocks when the recorder falls behind: back-pressure, not loss.
                let _ = tx.send(r);
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {k}: {e}"))?;
        subs.push(sub);
    }
    drop(tx);

    let prefix = keys::storage_trials(&cfg.node)?;
    let root = cfg.dir.clone();
    let ix = index.clone();
    let queryable = session
        .declare_queryable(format!("{prefix}/**"))
        .callback(move |q| serve_query(&q, &prefix, &root, &ix))
        .await
        .map_err(|e| anyhow::anyhow!("declaring queryable: {e}"))?;
    // Snapshot mode: a query asks the recorder thread to write what it holds.
    type SnapReply = tokio::sync::oneshot::Sender<Result<String, String>>;
    let (snap_tx, snap_rx) = std::sync::mpsc::channel::<SnapReply>();
    let snap_task = match cfg.snapshot {
        None => None,
        Some(_) => {
            let key = keys::storage_snapshot(&cfg.node)?;
            let q = session
                .declare_queryable(key.clone())
                .await
                .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
            Some(tokio::spawn(async move {
                while let Ok(query) = q.recv_async().await {
                    let (tx, rx) = tokio::sync::oneshot::channel();
                    let answer = match snap_tx.send(tx) {
                        Ok(()) => rx
                            .await
                            .unwrap_or_else(|_| Err("storage is stopping".into())),
                        Err(_) => Err("storage is stopping".into()),
                    };
                    let r = match answer {
                        Ok(dir) => query.reply(key.clone(), dir.into_bytes()).await,
                        Err(why) => query.reply_err(why.into_bytes()).await,
                    };
                    if let Err(e) = r {
                        tracing::warn!(error = %e, "snapshot reply failed");
                    }
                }
            }))
        }
    };
    let mut presence = Presence::declare(
        session,
        "storage",
        &cfg.node,
        keys::storage_status(&cfg.node)?,
        keys::storage_alive(&cfg.node)?,
        Duration::from_secs(1),
    )
    .await?;
    let dir = cfg.dir.clone();
    let (split, snapshot) = (cfg.split, cfg.snapshot);
    let flush_every = cfg.flush_interval.min(Duration::from_secs(1));
    let ix = index.clone();
    let recovered = recoveries.iter().filter(|r| r.output.is_some()).count() as u64;
    let interrupted: Vec<_> = recoveries
        .iter()
        .filter_map(|r| r.interrupted.clone())
        .collect();
    let (counters, presence) = tokio::task::spawn_blocking(move || {
        let mut rec = Recorder::new(&dir);
        rec.resume(interrupted);
        rec.split = split;
        let mut snap = snapshot.map(|c| Snapshot::new(c.keep.as_nanos() as u64, c.max_bytes));
        let take = |rec: &mut Recorder, snap: &mut Option<Snapshot>, r: Held| match snap {
            Some(s) => {
                rec.counters.received += 1;
                s.push(r);
            }
            None => rec.record(&r.key, &r.encoding, &r.payload, r.recv_ns),
        };
        let mut last_flush = Instant::now();
        // What the subscribers dropped for size (the recorder never sees it).
        let counted = |rec: &Recorder| {
            let mut k = rec.counters;
            k.oversize = oversize.load(std::sync::atomic::Ordering::Relaxed);
            k
        };
        let put_status = |presence: &mut Presence, rec: &Recorder, state: &str| {
            let st = status(presence, state, &counted(rec), recovered);
            presence.publish(&st);
        };
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(r) => take(&mut rec, &mut snap, r),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            while let Ok(reply) = snap_rx.try_recv() {
                let answer = match snap.as_mut() {
                    Some(s) => match s.write(&dir, wakeline_common::unix_ns()) {
                        Ok(w) => {
                            rec.counters.snapshots_written += 1;
                            tracing::info!(dir = %w.dir.display(), messages = w.messages, files = w.files, "snapshot written");
                            Ok(w.dir.display().to_string())
                        }
                        Err(e @ crate::snapshot::SnapshotError::TooSoon) => {
                            rec.counters.snapshots_refused += 1;
                            Err(e.to_string())
                        }
                        Err(e) => {
                            rec.counters.write_errors += 1;
                            Err(e.to_string())
                        }
                    },
                    None => Err("this storage node is not in snapshot mode".into()),
                };
                let _ = reply.send(answer);
            }
            if presence.due() {
                put_status(&mut presence, &rec, if snap.is_some() { "holding" } else { "running" });
            }
            if last_flush.elapsed() >= flush_every {
                last_flush = Instant::now();
                rec.flush();
                if let Ok(mut i) = ix.lock() {
                    for e in rec.take_finished() {
                        i.insert(e);
                    }
                    i.open = rec.open_entries();
                }
            }
            if shutdown.is_set() {
                // Take what is already queued, then finish every file.
                while let Ok(r) = rx.try_recv() {
                    take(&mut rec, &mut snap, r);
                }
                break;
            }
        }
        rec.finish_all();
        if let Ok(mut i) = ix.lock() {
            for e in rec.take_finished() {
                i.insert(e);
            }
            i.open.clear();
        }
        put_status(&mut presence, &rec, "stopped");
        (counted(&rec), presence)
    })
    .await
    .map_err(|e| anyhow::anyhow!("recorder thread: {e}"))?;
    drop(subs);
    drop(queryable);
    if let Some(t) = snap_task {
        t.abort();
    }
    drop(presence);
    tracing::info!(?counters, "storage stopped");
    Ok(StorageReport {
        counters,
        recovered_files: recoveries.iter().filter(|r| r.output.is_some()).count(),
    })
}

/// `…/trials/index[?robot=R]` → JSON list; `…/trials/<robot>/<name>` → the MCAP file's bytes.
fn serve_query(
    q: &zenoh::query::Query,
    prefix: &str,
    root: &std::path::Path,
    index: &Mutex<Index>,
) {
    use zenoh::Wait;
    let key = q.key_expr().as_str().to_owned();
    // The query may name this node or a wildcard over nodes (`wakeline/storage/*/trials/index`):
    // what follows `trials/` is the request either way.
    let chunks: Vec<&str> = key.split('/').collect();
    let rest = match chunks.as_slice() {
        ["wakeline", "storage", _node, "trials", rest @ ..] => rest.join("/"),
        _ => String::new(),
    };
    let rest = rest.as_str();
    let reply_err = |msg: String| {
        if let Err(e) = q.reply_err(msg.into_bytes()).wait() {
            tracing::warn!(error = %e, "query reply failed");
        }
    };
    let Ok(ix) = index.lock() else {
        return reply_err("index unavailable".into());
    };
    if rest == "index" || rest.contains('*') {
        let params = q.parameters();
        let robot = params.get("robot");
        let list: Vec<TrialEntry> = ix
            .entries()
            .into_iter()
            .filter(|e| robot.is_none_or(|r| e.robot == r))
            .collect();
        drop(ix);
        let body = serde_json::to_vec(&list).unwrap_or_default();
        let r = q
            .reply(format!("{prefix}/index"), body)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .wait();
        if let Err(e) = r {
            tracing::warn!(error = %e, "index reply failed");
        }
        return;
    }
    let Some((robot, name)) = rest.split_once('/') else {
        return reply_err(format!("unknown storage query {key:?}"));
    };
    let entry = ix
        .done
        .values()
        .find(|e| e.robot == robot && e.name == name)
        .cloned();
    let recording = ix.open.iter().any(|e| e.robot == robot && e.name == name);
    drop(ix);
    match entry {
        Some(e) if e.status == FileStatus::Corrupt => reply_err(format!(
            "{}: corrupt file: {}",
            e.file,
            e.error.unwrap_or_default()
        )),
        Some(e) => match std::fs::read(root.join(&e.file)) {
            Ok(bytes) => {
                // This node's own key: a concrete one, even when the query had a wildcard.
                let r = q
                    .reply(format!("{prefix}/{robot}/{name}"), bytes)
                    .encoding(zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM.with_schema("mcap"))
                    .wait();
                if let Err(err) = r {
                    tracing::warn!(error = %err, "trial reply failed");
                }
            }
            Err(err) => reply_err(format!("{}: {err}", e.file)),
        },
        None if recording => reply_err(format!("{robot}/{name} is still being recorded")),
        None => reply_err(format!("no trial {robot}/{name} in this storage")),
    }
}
