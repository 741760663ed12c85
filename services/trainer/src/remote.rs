//! The remote training host's side of the keyspace: trials pulled from a storage node over zenoh
//! (no shared filesystem) or collected live from a robot's keys, and trained models published to
//! `wakeline/models/<name>`.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::data::dataset::Unused;
use crate::data::trial::Trial;
use anyhow::{bail, Context, Result};
use wakeline_schema::{
    decode_with_encoding, encode, keys, ModelRecord, PressureSample, RangeSample, RobotId,
    TrialEvent, TrialEventKind,
};
use wakeline_storage::index::{FileStatus, TrialEntry};
use zenoh::qos::CongestionControl;

/// The trial index a storage node serves (optionally one robot's).
pub async fn list_trials(
    session: &zenoh::Session,
    node: &str,
    robot: Option<&str>,
) -> Result<Vec<TrialEntry>> {
    let mut key = format!("{}/index", keys::storage_trials(node)?);
    if let Some(r) = robot {
        key.push_str(&format!("?robot={r}"));
    }
    // A queryable declared elsewhere reaches a new session a moment after it connects: ask
    // again for a few seconds before concluding that there is no such node.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    let reply = loop {
        let replies = session
            .get(key.clone())
            .timeout(Duration::from_secs(10))
            .await
            .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
        match replies.recv_async().await {
            Ok(r) => break r,
            Err(_) if tokio::time::Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(_) => bail!("no storage node {node:?} answered {key}"),
        }
    };
    let sample = reply.result().map_err(|e| {
        anyhow::anyhow!(
            "{key}: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        )
    })?;
    serde_json::from_slice(&sample.payload().to_bytes())
        .with_context(|| format!("{key}: not a trial index"))
}

/// One file's MCAP bytes from the node.
async fn fetch_bytes(session: &zenoh::Session, node: &str, entry: &TrialEntry) -> Result<Vec<u8>> {
    let key = format!(
        "{}/{}/{}",
        keys::storage_trials(node)?,
        entry.robot,
        entry.name
    );
    let replies = session
        .get(key.clone())
        .timeout(Duration::from_secs(60))
        .await
        .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| anyhow::anyhow!("no reply to {key}"))?;
    let sample = reply.result().map_err(|e| {
        anyhow::anyhow!(
            "{key}: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        )
    })?;
    Ok(sample.payload().to_bytes().into_owned())
}

/// Every finished (complete or recovered) trial the node holds, optionally of one robot, and the
/// files that could not be used with their reason. A trial that storage restarted in is one
/// trial: its continuation is joined to the part before it. One bad file never stops the others;
/// only a node with no usable trial at all is an error.
pub async fn fetch_trials(
    session: &zenoh::Session,
    node: &str,
    robot: Option<&str>,
) -> Result<(Vec<Trial>, Vec<Unused>)> {
    let entries = list_trials(session, node, robot).await?;
    let finished = |e: &&TrialEntry| {
        e.is_trial && matches!(e.status, FileStatus::Complete | FileStatus::Recovered)
    };
    let (mut out, mut unused) = (Vec::new(), Vec::new());
    for e in entries.iter().filter(|e| e.is_trial && !finished(e)) {
        unused.push(Unused {
            origin: format!("{node}:{}", e.file),
            reason: format!("file {:?}", e.status).to_lowercase(),
        });
    }
    for e in entries
        .iter()
        .filter(finished)
        .filter(|e| e.continues.is_none())
    {
        let origin = format!("{node}:{}", e.file);
        let mut parts = Vec::new();
        let mut chain = vec![e];
        let mut last = e.file.clone();
        while let Some(next) = entries
            .iter()
            .filter(finished)
            .find(|n| n.continues.as_deref() == Some(last.as_str()))
        {
            chain.push(next);
            last = next.file.clone();
        }
        let mut failed = None;
        for part in &chain {
            match fetch_bytes(session, node, part).await {
                Ok(b) => parts.push(b),
                Err(err) => {
                    failed = Some(format!("{err:#}"));
                    break;
                }
            }
        }
        if let Some(reason) = failed {
            unused.push(Unused { origin, reason });
            continue;
        }
        let refs: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
        match Trial::from_mcap_parts(&origin, &refs) {
            Ok(t) => {
                tracing::info!(robot = %e.robot, trial = %e.name, parts = parts.len(), samples = t.pressure.len(), "trial pulled from storage");
                out.push(t);
            }
            Err(err) => unused.push(Unused {
                origin,
                reason: err.reason(),
            }),
        }
    }
    if out.is_empty() {
        bail!(
            "storage node {node:?} holds no usable finished trial{}{}",
            robot.map(|r| format!(" of robot {r}")).unwrap_or_default(),
            unused
                .iter()
                .map(|u| format!("\n  {}: {}", u.origin, u.reason))
                .collect::<String>()
        );
    }
    Ok((out, unused))
}

/// Publishes a model record to `wakeline/models/<name>` (reliable, blocking on congestion).
pub async fn publish_model(session: &zenoh::Session, rec: &ModelRecord) -> Result<()> {
    let key = keys::model(&rec.header.name)?;
    session
        .put(key.clone(), encode(rec))
        .encoding(wakeline_common::encoding::<ModelRecord>())
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("publishing {key}: {e}"))?;
    tracing::info!(key, model = %rec.header.model_id, bytes = rec.weights.len(), "model published");
    Ok(())
}

/// Messages of the trial being recorded, and the trials finished so far.
#[derive(Debug, Default)]
struct Live {
    current: Option<(Vec<PressureSample>, Vec<RangeSample>, Vec<TrialEvent>)>,
    done: Vec<Result<Trial, String>>,
    ignored: u64,
}

/// Collects trials live from one robot's keys (`all/pressure`, `all/range`, `trial`): every
/// message from a trial's Start to its Stop, until `count` trials have ended or `timeout` passes.
pub async fn collect_trials(
    session: &zenoh::Session,
    robot: &RobotId,
    count: usize,
    timeout: Duration,
) -> Result<Vec<Trial>> {
    let live = Arc::new(Mutex::new(Live::default()));
    let mut subs = Vec::new();
    for key in [robot.pressure(), robot.range(), robot.trial()] {
        let (l, origin) = (live.clone(), robot.as_str().to_owned());
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |s| {
                let enc = s.encoding().to_string();
                let bytes = s.payload().to_bytes();
                let Ok(mut l) = l.lock() else { return };
                if let Ok(p) = decode_with_encoding::<PressureSample>(&enc, &bytes) {
                    match &mut l.current {
                        Some(c) => c.0.push(p),
                        None => l.ignored += 1,
                    }
                } else if let Ok(r) = decode_with_encoding::<RangeSample>(&enc, &bytes) {
                    if let Some(c) = &mut l.current {
                        c.1.push(r);
                    }
                } else if let Ok(e) = decode_with_encoding::<TrialEvent>(&enc, &bytes) {
                    match e.kind {
                        TrialEventKind::Start => {
                            l.current = Some((Vec::new(), Vec::new(), vec![e]))
                        }
                        TrialEventKind::Stop { .. } => {
                            if let Some((mut p, r, mut ev)) = l.current.take() {
                                ev.push(e.clone());
                                p.sort_by_key(|x| x.seq);
                                let t = Trial::from_messages(
                                    format!("live:{origin}/{}", e.trial_id),
                                    p,
                                    r,
                                    ev,
                                )
                                .map_err(|e| e.to_string());
                                l.done.push(t);
                            }
                        }
                        _ => {
                            if let Some(c) = &mut l.current {
                                c.2.push(e);
                            }
                        }
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
        subs.push(sub);
    }
    tracing::info!(robot = %robot, count, "collecting trials live");
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let n = live.lock().map_or(0, |l| l.done.len());
        if n >= count || tokio::time::Instant::now() >= deadline {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    drop(subs);
    let done = std::mem::take(
        &mut live
            .lock()
            .map_err(|_| anyhow::anyhow!("collector lock"))?
            .done,
    );
    let mut out = Vec::new();
    for t in done {
        match t {
            Ok(t) => {
                tracing::info!(trial = %t.trial_id, samples = t.pressure.len(), "trial collected live");
                out.push(t);
            }
            Err(e) => tracing::warn!(error = %e, "a live trial could not be used"),
        }
    }
    if out.len() < count {
        bail!(
            "collected {} of {count} trials of robot {robot} within {timeout:?}",
            out.len()
        );
    }
    Ok(out)
}
