//! `wakeline retrain`: remote training end to end, every service its own process. A storage
//! node records a few training trials of robot `lab`; an estimator runs the shipped model on a
//! live robot; while that robot streams, the trainer (the "remote host": it shares no files with
//! anyone) pulls the trials from storage over zenoh, trains and publishes
//! `wakeline/models/<name>`; the estimator swaps to the new model between two batches. This
//! process watches the live robot's pressure samples and estimates and counts every sample that
//! did not get an estimate after the first one (the samples dropped; the target is 0).

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use wakeline_common::ZenohArgs;
use wakeline_schema::keys::{parse_robot_key, RobotTopic};
use wakeline_schema::{decode_with_encoding, Estimate, PressureSample, ServiceStatus};

use crate::{peer_flags, sibling, Service};

#[derive(clap::Args, Debug)]
pub struct RetrainArgs {
    /// Training trials recorded first (speeds 800, 400, 600, 500, 700 in turn).
    #[arg(long, default_value_t = 2)]
    trials: u32,
    /// Round trips per training trial.
    #[arg(long, default_value_t = 3)]
    repetitions: u32,
    /// Round trips of the live robot's trial (it must outlast the training).
    #[arg(long, default_value_t = 2)]
    live_repetitions: u32,
    /// Simulated seconds per wall second of the training trials (finite: the edge maps the
    /// board's clock to host time from arrival times, which an unpaced stream does not carry).
    #[arg(long, default_value_t = 100.0)]
    train_rate: f64,
    /// Simulated seconds per wall second of the live robot.
    #[arg(long, default_value_t = 4.0)]
    rate: f64,
    /// Estimates with the running model before the trainer starts.
    #[arg(long, default_value_t = 50)]
    before: usize,
    /// Name of the model the estimator follows and the trainer publishes.
    #[arg(long, default_value = "retrain-demo")]
    name: String,
    /// Trainer's budget: epochs.
    #[arg(long, default_value_t = 5)]
    epochs: usize,
    /// Trainer's budget: a training window every N samples.
    #[arg(long, default_value_t = 4)]
    stride: usize,
    /// Loopback port this process listens on (every service connects to it).
    #[arg(long, default_value_t = 17457)]
    port: u16,
    /// Write the summary as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Keep the recordings and the trained model in this directory (default: a temporary one,
    /// removed at the end).
    #[arg(long)]
    keep: Option<PathBuf>,
}

#[derive(Debug, Default)]
struct Seen {
    /// Pressure sample seqs of the live robot.
    pressure: BTreeSet<u64>,
    /// (seq, model id) of every estimate of the live robot, in arrival order.
    estimates: Vec<(u64, String)>,
    /// Latest status per key.
    status: BTreeMap<String, ServiceStatus>,
}

/// Connect to the hub; listen on loopback only, so that what gossip tells the other peers about
/// this one is an address they can reach.
fn zenoh_args(endpoint: &str) -> Vec<String> {
    peer_flags(&["tcp/127.0.0.1:0"], &[endpoint])
}

async fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) -> Result<()> {
    let t0 = Instant::now();
    while !ok() {
        if t0.elapsed() > timeout {
            bail!(
                "timed out after {:.0} s waiting for {what}",
                timeout.as_secs_f64()
            );
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Ok(())
}

/// Finished trials of `robot` in the node's index (asked over zenoh, like the trainer does).
async fn finished_trials(session: &zenoh::Session, node: &str, robot: &str) -> Result<usize> {
    let key = format!(
        "{}/index?robot={robot}",
        wakeline_schema::keys::storage_trials(node)?
    );
    let replies = session
        .get(key.clone())
        .timeout(Duration::from_secs(5))
        .await
        .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
    let Ok(reply) = replies.recv_async().await else {
        return Ok(0);
    };
    let Ok(sample) = reply.result() else {
        return Ok(0);
    };
    let index: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes())
        .with_context(|| format!("{key}: not JSON"))?;
    Ok(index.as_array().map_or(0, |a| {
        a.iter()
            .filter(|e| {
                e["is_trial"] == true && (e["status"] == "complete" || e["status"] == "recovered")
            })
            .count()
    }))
}

pub async fn run(a: RetrainArgs) -> Result<()> {
    if a.trials == 0 || a.repetitions == 0 || a.live_repetitions == 0 {
        bail!("--trials, --repetitions and --live-repetitions must be at least 1");
    }
    if !(a.rate.is_finite() && a.rate > 0.0 && a.train_rate.is_finite() && a.train_rate > 0.0) {
        bail!("--rate and --train-rate must be positive numbers");
    }
    let (edge, storage, estimator, trainer) = (
        sibling("wakeline-edge")?,
        sibling("wakeline-storage")?,
        sibling("wakeline-estimator")?,
        sibling("wakeline-trainer")?,
    );
    let dir = a.keep.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("wakeline-retrain-{}", std::process::id()))
    });
    if std::fs::read_dir(&dir).is_ok_and(|mut d| d.next().is_some()) {
        bail!(
            "{} is not empty: its trials would be trained on too (give a new directory)",
            dir.display()
        );
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let endpoint = format!("tcp/127.0.0.1:{}", a.port);
    let node = "retrain";
    println!("wakeline retrain: every service a process; storage listens on {endpoint}, the others connect");
    // Storage is the hub: every other process connects to it, so the trial events of an edge
    // that has just started reach it directly (through a third process, before the edge waited
    // for its links to settle, they were sometimes lost while zenoh set up the direct link).
    let store = Service::spawn(
        "storage",
        &storage,
        &[
            "run".into(),
            "--dir".into(),
            dir.join("store").display().to_string(),
            "--node".into(),
            node.into(),
        ]
        .into_iter()
        .chain(peer_flags(&[&endpoint], &[]))
        .collect::<Vec<_>>(),
    )?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let z = ZenohArgs::loopback(vec!["tcp/127.0.0.1:0".into()], vec![endpoint.clone()]);
    let session = match z.open_connected().await {
        Ok(s) => s,
        Err(e) => {
            store.stop();
            return Err(e);
        }
    };
    let seen = Arc::new(Mutex::new(Seen::default()));
    let _sub = {
        let seen = seen.clone();
        session
            .declare_subscriber(wakeline_schema::keys::EVERYTHING)
            .callback(move |s| {
                let key = s.key_expr().as_str().to_owned();
                let enc = wakeline_common::encoding_of(&s);
                let bytes = s.payload().to_bytes();
                let Ok(mut g) = seen.lock() else { return };
                match parse_robot_key(&key) {
                    Ok((r, RobotTopic::Pressure)) if r.as_str() == "live" => {
                        if let Ok(p) = decode_with_encoding::<PressureSample>(&enc, &bytes) {
                            g.pressure.insert(p.seq);
                        }
                    }
                    Ok((r, RobotTopic::Estimate)) if r.as_str() == "live" => {
                        if let Ok(e) = decode_with_encoding::<Estimate>(&enc, &bytes) {
                            g.estimates.push((e.seq, e.model_id));
                        }
                    }
                    _ => {
                        if key.contains("/status/") {
                            if let Ok(st) = decode_with_encoding::<ServiceStatus>(&enc, &bytes) {
                                g.status.insert(key, st);
                            }
                        }
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing: {e}"))?
    };
    let result = async {
        tokio::time::sleep(Duration::from_millis(800)).await;
        // 1. Training trials of robot "lab", recorded by storage.
        let speeds = [800.0, 400.0, 600.0, 500.0, 700.0];
        for k in 0..a.trials {
            let speed = speeds[k as usize % speeds.len()];
            let t0 = Instant::now();
            let st = std::process::Command::new(&edge)
                .args([
                    "--robot",
                    "lab",
                    "--simulate",
                    "--rate",
                    &a.train_rate.to_string(),
                    "--speed",
                    &speed.to_string(),
                    "--repetitions",
                    &a.repetitions.to_string(),
                    "--seed",
                    &(100 + u64::from(k)).to_string(),
                ])
                .args(zenoh_args(&endpoint))
                .stdout(std::process::Stdio::null())
                .status()
                .context("running wakeline-edge")?;
            if !st.success() {
                bail!("the edge of training trial {} exited with {st}", k + 1);
            }
            println!(
                "  1. training trial {} of robot lab recorded ({speed} mm/min, {} round trips, {:.1} s)",
                k + 1,
                a.repetitions,
                t0.elapsed().as_secs_f64()
            );
        }
        let t0 = Instant::now();
        loop {
            if finished_trials(&session, node, "lab").await? >= a.trials as usize {
                break;
            }
            if t0.elapsed() > Duration::from_secs(30) {
                bail!("storage did not finish the {} training trials", a.trials);
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        // 2. The estimator runs the shipped model and follows wakeline/models/<name>.
        let est = Service::spawn(
            "estimator",
            &estimator,
            &[
                vec![
                    "run".into(),
                    "--node".into(),
                    ESTIMATOR_NODE.into(),
                    "--follow".into(),
                    a.name.clone(),
                ],
                zenoh_args(&endpoint),
            ]
            .concat(),
        )?;
        let status_key = estimator_status_key()?;
        let r = async {
            wait_for("the estimator's status", Duration::from_secs(60), || {
                seen.lock().is_ok_and(|g| g.status.contains_key(&status_key))
            })
            .await?;
            // 3. The live robot streams; once estimates flow the trainer starts.
            let mut live = std::process::Command::new(&edge)
                .args([
                    "--robot",
                    "live",
                    "--simulate",
                    "--rate",
                    &a.rate.to_string(),
                    "--speed",
                    "800",
                    "--repetitions",
                    &a.live_repetitions.to_string(),
                    "--seed",
                    "7",
                ])
                .args(zenoh_args(&endpoint))
                .stdout(std::process::Stdio::null())
                .spawn()
                .context("starting the live edge")?;
            let before = a.before.max(1);
            wait_for("estimates of the live robot", Duration::from_secs(120), || {
                seen.lock().is_ok_and(|g| g.estimates.len() >= before)
            })
            .await?;
            println!("  2. estimator running the shipped model on robot live; trainer starting");
            let t_train = Instant::now();
            let out = tokio::process::Command::new(&trainer)
                .args([
                    "train",
                    "--storage",
                    node,
                    "--robot",
                    "lab",
                    "--name",
                    &a.name,
                    "--epochs",
                    &a.epochs.to_string(),
                    "--patience",
                    &a.epochs.to_string(),
                    "--stride",
                    &a.stride.to_string(),
                    "--lr",
                    "1e-3",
                    "--out",
                    &dir.join("trained.wlm").display().to_string(),
                ])
                .args(zenoh_args(&endpoint))
                .stdin(std::process::Stdio::null())
                .output()
                .await
                .context("running wakeline-trainer")?;
            if !out.status.success() {
                bail!(
                    "the trainer exited with {}: {}",
                    out.status,
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            let train_s = t_train.elapsed().as_secs_f64();
            for l in String::from_utf8_lossy(&out.stdout).lines() {
                println!("     trainer: {l}");
            }
            let streaming = matches!(live.try_wait(), Ok(None));
            println!(
                "  3. trainer (separate process) done in {train_s:.1} s; live robot still streaming: {streaming}"
            );
            let st = tokio::task::spawn_blocking(move || live.wait())
                .await
                .context("waiting for the live edge")??;
            if !st.success() {
                bail!("the live edge exited with {st}");
            }
            // Until the estimator has caught up with the last sample.
            let mut last = (0, Instant::now());
            loop {
                let n = seen.lock().map_or(0, |g| g.estimates.len());
                if n != last.0 {
                    last = (n, Instant::now());
                } else if last.1.elapsed() > Duration::from_secs(2) {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            // One more status period, so the counters include the end.
            tokio::time::sleep(Duration::from_millis(1200)).await;
            Ok((train_s, streaming))
        }
        .await;
        est.stop();
        r
    }
    .await;
    store.stop();
    if a.keep.is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    let (train_s, streaming) = result?;
    let g = seen
        .lock()
        .map_err(|_| anyhow::anyhow!("summary lock poisoned"))?;
    let first = g.estimates.first().map(|e| e.0).unwrap_or(0);
    let estimated: BTreeSet<u64> = g.estimates.iter().map(|e| e.0).collect();
    let dropped = g
        .pressure
        .range(first..)
        .filter(|s| !estimated.contains(s))
        .count();
    let in_order = g.estimates.windows(2).all(|w| w[1].0 == w[0].0 + 1);
    // What this process itself missed of the stream (then `dropped` could not see it).
    let unseen = match (g.pressure.first(), g.pressure.last()) {
        (Some(a), Some(b)) => (b - a + 1) as usize - g.pressure.len(),
        _ => 0,
    };
    let mut models: Vec<(String, usize)> = Vec::new();
    for (_, m) in &g.estimates {
        match models.last_mut() {
            Some((id, n)) if id == m => *n += 1,
            _ => models.push((m.clone(), 1)),
        }
    }
    let status = estimator_status_key().ok().and_then(|k| g.status.get(&k));
    let counter = |n: &str| status.and_then(|s| s.counter(n)).unwrap_or(0);
    let summary = serde_json::json!({
        "pressure_samples": g.pressure.len(),
        "estimates": g.estimates.len(),
        "first_pressure_seq": g.pressure.first().copied().unwrap_or(0),
        "first_estimate_seq": first,
        "samples_dropped": dropped,
        "pressure_unseen_here": unseen,
        "estimates_in_order": in_order,
        "models": models.iter().map(|(m, n)| serde_json::json!({"model_id": m, "estimates": n})).collect::<Vec<_>>(),
        "trainer_s": train_s,
        "swapped_while_streaming": streaming,
        "estimator_models_loaded": counter("models_loaded"),
        "estimator_models_refused": counter("models_refused"),
        "estimator_gaps": counter("gaps"),
    });
    println!(
        "\nrobot live: {} pressure samples ({unseen} missing from this process's view), {} estimates (the first at seq {first}, when its window was full)",
        g.pressure.len(),
        g.estimates.len()
    );
    for (m, n) in &models {
        println!("  {n:>6} estimates with model {m}");
    }
    println!(
        "samples dropped across the swap: {dropped}; estimates in seq order: {in_order}; estimator: {} model(s) loaded, {} refused, {} gaps",
        counter("models_loaded"),
        counter("models_refused"),
        counter("gaps")
    );
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    drop(g);
    wakeline_common::close(session).await?;
    if models.len() < 2 {
        bail!("the estimator never swapped to the trained model");
    }
    if dropped > 0 {
        bail!("{dropped} samples got no estimate");
    }
    Ok(())
}

/// The retraining estimator's node, and the key of its status.
const ESTIMATOR_NODE: &str = "retrain-est";

fn estimator_status_key() -> anyhow::Result<String> {
    Ok(wakeline_schema::RobotId::new(ESTIMATOR_NODE)?.status("estimator")?)
}
