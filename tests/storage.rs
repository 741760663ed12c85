//! testbed → edge → zenoh → storage → MCAP, read back in Rust, and served to another session.

use std::sync::Arc;
use std::time::Duration;

use wakeline_common::Shutdown;
use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self as edge, EdgeConfig};
use wakeline_schema::{PressureSample, RangeSample, RobotId, ServiceStatus, TrialEvent};
use wakeline_storage::index::{FileStatus, TrialEntry};
use wakeline_storage::read;
use wakeline_storage::service::{self as storage, StorageConfig};
use wakeline_testbed::{FaultPlan, TestbedParams};
use wakeline_tests::*;

fn tmpdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("wakeline-storage-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmpdir");
    d
}

/// Starts the storage service on `session`, recording into `dir` as node `node`.
fn start_storage(
    session: &zenoh::Session,
    dir: &std::path::Path,
    node: &str,
) -> (
    Shutdown,
    tokio::task::JoinHandle<anyhow::Result<storage::StorageReport>>,
) {
    let stop = Shutdown::new();
    let mut cfg = StorageConfig::new(dir.to_owned());
    cfg.node = node.into();
    let (s, flag) = (session.clone(), stop.clone());
    (
        stop,
        tokio::spawn(async move { storage::run(cfg, &s, flag).await }),
    )
}

/// The node's index once it answers. Storage declares its subscribers before its queryable, so
/// once `s` gets an answer its session has seen those subscribers too: a start-up condition, not
/// a sleep.
async fn wait_for_index(s: &zenoh::Session, node: &str) -> Vec<TrialEntry> {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    loop {
        let replies = s
            .get(format!("wakeline/storage/{node}/trials/index"))
            .timeout(Duration::from_secs(2))
            .await
            .expect("get");
        if let Ok(reply) = replies.recv_async().await {
            if let Ok(sample) = reply.result() {
                return serde_json::from_slice(&sample.payload().to_bytes()).expect("index json");
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "storage node {node} never answered"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn query_index(s: &zenoh::Session, node: &str) -> Vec<TrialEntry> {
    let replies = s
        .get(format!("wakeline/storage/{node}/trials/index"))
        .timeout(Duration::from_secs(5))
        .await
        .expect("get");
    let reply = replies.recv_async().await.expect("a reply");
    let sample = reply.result().expect("index ok");
    serde_json::from_slice(&sample.payload().to_bytes()).expect("index json")
}

async fn query_trial(
    s: &zenoh::Session,
    node: &str,
    robot: &str,
    name: &str,
) -> Result<Vec<u8>, String> {
    let replies = s
        .get(format!("wakeline/storage/{node}/trials/{robot}/{name}"))
        .timeout(Duration::from_secs(5))
        .await
        .expect("get");
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| "no reply".to_string())?;
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trial_round_trips_exactly_and_is_served_to_another_session() {
    let port = port(5);
    let dir = tmpdir("roundtrip");
    let store_session = listener(port).await;
    let edge_session = connector(port).await;
    let client = connector(port).await;
    let robot = RobotId::new("st1").expect("robot");
    let direct = Collector::<PressureSample>::new(&client, &robot.pressure()).await;
    let direct_range = Collector::<RangeSample>::new(&client, &robot.range()).await;
    let direct_trial = Collector::<TrialEvent>::new(&client, &robot.trial()).await;
    // The pressure payloads as they crossed the wire, byte for byte, with their encodings.
    let raw: Arc<std::sync::Mutex<Vec<(String, Vec<u8>)>>> = Arc::default();
    let _raw_sub = {
        let raw = raw.clone();
        client
            .declare_subscriber(robot.pressure())
            .callback(move |s| {
                raw.lock().expect("lock").push((
                    s.encoding().to_string(),
                    s.payload().to_bytes().into_owned(),
                ))
            })
            .await
            .expect("subscribe")
    };

    let (stop_storage, st) = start_storage(&store_session, &dir, "rt");
    // Asked from the edge's own session: it has then seen storage's subscribers.
    assert!(wait_for_index(&edge_session, "rt").await.is_empty());

    let mut p = TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.still_water_s = 2.0;
    p.trial.spinup_s = 1.0;
    p.trial.speed_mm_min = 800.0;
    let link = LinkSpec::Simulated {
        params: Box::new(p),
        seed: 9,
        faults: FaultPlan::default(),
        rate: 40.0,
    };
    let report = edge::run(
        EdgeConfig::new(robot.clone(), link),
        &edge_session,
        Shutdown::new(),
    )
    .await
    .expect("edge ran");
    let samples = report.acq.samples as usize;
    assert!(wait_until(Duration::from_secs(10), || direct.len() >= samples).await);

    // The trial file is finished at the Stop event; the index shows it to another session.
    let mut entry = None;
    for _ in 0..100 {
        entry = query_index(&client, "rt")
            .await
            .into_iter()
            .find(|e| e.is_trial && e.status == FileStatus::Complete);
        if entry.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let entry = entry.expect("trial listed as complete");
    assert_eq!(entry.robot, "st1");
    assert_eq!(entry.config.as_ref().map(|c| c.speed_mm_min), Some(800.0));
    assert!(entry.metadata["wakeline.trial"]["seed"] == "9");

    // A wildcard over storage nodes reaches this one too, for the index and for a trial.
    let any = query_index(&client, "*").await;
    assert!(any.iter().any(|e| e.name == entry.name), "{any:?}");
    let via_wildcard = query_trial(&client, "*", "st1", &entry.name)
        .await
        .expect("trial contents through a wildcard");
    // Pull the trial over zenoh (no file access) and compare with what was published.
    let bytes = query_trial(&client, "rt", "st1", &entry.name)
        .await
        .expect("trial contents");
    assert_eq!(via_wildcard, bytes);
    assert_eq!(
        bytes,
        std::fs::read(dir.join(&entry.file)).expect("file"),
        "served bytes are the file"
    );
    let msgs = read::messages(&bytes).expect("readable MCAP");
    let stored_p: Vec<PressureSample> = msgs
        .iter()
        .filter(|m| m.topic == robot.pressure())
        .filter_map(|m| m.typed())
        .collect();
    let stored_r: Vec<RangeSample> = msgs
        .iter()
        .filter(|m| m.topic == robot.range())
        .filter_map(|m| m.typed())
        .collect();
    let stored_t: Vec<TrialEvent> = msgs
        .iter()
        .filter(|m| m.topic == robot.trial())
        .filter_map(|m| m.typed())
        .collect();
    assert_eq!(stored_p.len(), samples, "every sample recorded");
    assert_eq!(
        stored_p,
        direct.take(),
        "same samples, same order, same values"
    );
    assert_eq!(stored_r, direct_range.take());
    assert_eq!(stored_t, direct_trial.take());
    // The wire bytes come back exactly from the JSON: every pressure payload, byte for byte,
    // with its encoding.
    let from_file: Vec<(String, Vec<u8>)> = msgs
        .iter()
        .filter(|m| m.topic == robot.pressure())
        .map(|m| {
            let (payload, enc) = m.wire().expect("converts back");
            (enc, payload)
        })
        .collect();
    let raw = raw.lock().expect("lock").clone();
    assert_eq!(raw.len(), samples, "the raw subscriber saw every sample");
    assert!(
        from_file == raw,
        "the stored JSON converts back to the wire bytes"
    );
    // Errors are answers, not silence.
    let err = query_trial(&client, "rt", "st1", "no-such-trial")
        .await
        .expect_err("unknown trial");
    assert!(err.contains("no trial st1/no-such-trial"), "{err}");

    let rep = stop_service(&stop_storage, st, "storage").await;
    assert_eq!(rep.counters.malformed, 0);
    assert_eq!(rep.counters.write_errors, 0);
    assert!(
        std::fs::read_dir(dir.join("st1")).expect("dir").all(|f| !f
            .expect("entry")
            .path()
            .to_string_lossy()
            .ends_with(".part")),
        "every file finished at shutdown"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrupt_and_truncated_files_are_reported_not_fatal() {
    let port = port(6);
    let dir = tmpdir("corrupt");
    std::fs::create_dir_all(dir.join("r1")).expect("dir");
    std::fs::write(dir.join("r1/garbage.mcap"), b"this is not an mcap file").expect("write");
    // A valid file cut in half: its summary is gone.
    let good = {
        let mut f =
            wakeline_storage::file::TrialFile::create(&dir.join("r1"), "cut", &[]).expect("create");
        for i in 0..2000u64 {
            f.write(
                "wakeline/r1/x",
                None,
                "application/octet-stream",
                &i.to_le_bytes(),
                i,
                i,
            )
            .expect("write");
        }
        f.finish().expect("finish")
    };
    let bytes = std::fs::read(&good).expect("read");
    std::fs::write(&good, &bytes[..bytes.len() / 2]).expect("truncate");
    // Robot r2's folder cannot be created (a file is in the way): its writes fail, r1's do not.
    std::fs::write(dir.join("r2"), b"in the way").expect("write");

    let s = listener(port).await;
    let client = connector(port).await;
    let (stop, st) = start_storage(&s, &dir, "cx");
    let idx = wait_for_index(&client, "cx").await;
    let corrupt: Vec<&TrialEntry> = idx
        .iter()
        .filter(|e| e.status == FileStatus::Corrupt)
        .collect();
    assert_eq!(corrupt.len(), 2, "{idx:?}");
    assert!(corrupt.iter().all(|e| e.error.is_some()));
    let err = query_trial(&client, "cx", "r1", "cut")
        .await
        .expect_err("corrupt file is not served");
    assert!(err.contains("corrupt"), "{err}");
    // And the service still records.
    let status = Collector::<ServiceStatus>::new(&client, "wakeline/storage/cx/status").await;
    let sample = PressureSample {
        seq: 1,
        epoch: 0,
        device_time_us: 0,
        host_time_ns: 1,
        sensors: vec![wakeline_schema::SensorReading {
            d1: 1,
            d2: 1,
            temp_centi_c: 2000,
            pressure_pa: 101_000,
            debiased_pa: 0.5,
            fault: 0,
        }],
        baseline_ready: true,
    };
    client
        .put("wakeline/r1/all/pressure", wakeline_schema::encode(&sample))
        .encoding(wakeline_common::encoding::<PressureSample>())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .expect("put");
    // Until storage's own status says it recorded the payload (however long that takes).
    assert!(
        wait_until(Duration::from_secs(60), || status
            .count(|st| st.counter("recorded") >= Some(1))
            > 0)
        .await,
        "storage never reported the payload recorded"
    );
    let rep = stop_service(&stop, st, "storage").await;
    assert_eq!(rep.counters.recorded, 1);
    assert_eq!(rep.counters.raw, 0);
    let _ = std::fs::remove_dir_all(&dir);
}
