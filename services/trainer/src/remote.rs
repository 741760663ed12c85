//! The remote training host's side of the keyspace: trials pulled from a storage node over zenoh
//! (no shared filesystem), and trained models published to `wakeline/models/<name>`.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use wakeline_estimator::Trial;
use wakeline_schema::{encode, keys, ModelRecord};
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
    let replies = session
        .get(key.clone())
        .timeout(Duration::from_secs(10))
        .await
        .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| anyhow::anyhow!("no storage node {node:?} answered {key}"))?;
    let sample = reply.result().map_err(|e| {
        anyhow::anyhow!(
            "{key}: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        )
    })?;
    serde_json::from_slice(&sample.payload().to_bytes())
        .with_context(|| format!("{key}: not a trial index"))
}

/// One trial's MCAP bytes from the node, parsed.
pub async fn fetch_trial(
    session: &zenoh::Session,
    node: &str,
    entry: &TrialEntry,
) -> Result<Trial> {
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
    Ok(Trial::from_mcap(&key, &sample.payload().to_bytes())?)
}

/// Every finished (complete or recovered) trial the node holds, optionally of one robot.
pub async fn fetch_trials(
    session: &zenoh::Session,
    node: &str,
    robot: Option<&str>,
) -> Result<Vec<Trial>> {
    let entries = list_trials(session, node, robot).await?;
    let mut out = Vec::new();
    for e in entries
        .iter()
        .filter(|e| e.is_trial && matches!(e.status, FileStatus::Complete | FileStatus::Recovered))
    {
        let t = fetch_trial(session, node, e).await?;
        tracing::info!(robot = %e.robot, trial = %e.name, samples = t.pressure.len(), "trial pulled from storage");
        out.push(t);
    }
    if out.is_empty() {
        bail!(
            "storage node {node:?} holds no finished trial{}",
            robot.map(|r| format!(" of robot {r}")).unwrap_or_default()
        );
    }
    Ok(out)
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
