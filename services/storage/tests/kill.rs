//! SIGKILL mid-trial: the restarted service recovers the unfinished file by a streaming read and
//! loses nothing it had reported flushed (files are flushed at least once a second).

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

mod common;

use common::connect;
use wakeline_schema::{
    encode, PressureSample, SensorReading, ServiceStatus, TrialConfig, TrialEvent, TrialEventKind,
    TrialSource,
};
use wakeline_storage::index::{self, FileStatus};
use wakeline_storage::read;
use zenoh::Wait;

fn storage(dir: &std::path::Path, port: u16) -> Child {
    Command::new(env!("CARGO_BIN_EXE_wakeline-storage"))
        .args(["run", "--dir"])
        .arg(dir)
        .args([
            "--node",
            "kill",
            "--flush",
            "0.5",
            "--mode",
            "peer",
            "--no-multicast-scouting",
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start wakeline-storage")
}

fn sample(seq: u64) -> PressureSample {
    PressureSample {
        seq,
        epoch: 0,
        device_time_us: seq * 20_000,
        host_time_ns: 1_700_000_000_000_000_000 + seq * 20_000_000,
        sensors: (0..3)
            .map(|i| SensorReading {
                d1: 6_000_000 + seq as u32,
                d2: 8_000_000 + i,
                temp_centi_c: 1800,
                pressure_pa: 104_000 + (seq % 100) as i32,
                debiased_pa: (seq % 7) as f32,
                fault: 0,
            })
            .collect(),
        baseline_ready: true,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_loses_nothing_reported_flushed_and_the_restart_serves_and_records() {
    let port = 26_000 + (std::process::id() % 1000) as u16;
    let dir = std::env::temp_dir().join(format!("wakeline-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut child = storage(&dir, port);
    let session = connect(port).await;
    // Storage's own status, to know what it has flushed before it is killed.
    let flushed = Arc::new(AtomicU64::new(0));
    let _status = {
        let f = flushed.clone();
        session
            .declare_subscriber("wakeline/storage/kill/status")
            .callback(move |s| {
                if let Ok(st) = wakeline_schema::decode_with_encoding::<ServiceStatus>(
                    &s.encoding().to_string(),
                    &s.payload().to_bytes(),
                ) {
                    f.fetch_max(st.counter("flushed").unwrap_or(0), Ordering::SeqCst);
                }
            })
            .await
            .expect("subscribe to storage's status")
    };
    let config = TrialConfig {
        y_mm: 250.0,
        speed_mm_min: 600.0,
        repetitions: 1,
        x_limit_mm: 175.0,
        source: TrialSource::Operator,
    };
    let start = TrialEvent {
        trial_id: "k1-0001".into(),
        kind: TrialEventKind::Start,
        device_time_us: 0,
        host_time_ns: 0,
        config,
    };
    // Storage's subscription reaches this session a moment after it connects: the Start is put
    // once storage is known to hear it (otherwise the trial is never opened).
    let trial_pub = session
        .declare_publisher("wakeline/k1/trial")
        .encoding(wakeline_common::encoding::<TrialEvent>())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .expect("publisher");
    let deadline = Instant::now() + Duration::from_secs(30);
    while !trial_pub
        .matching_status()
        .await
        .is_ok_and(|m| m.matching())
    {
        assert!(
            Instant::now() < deadline,
            "storage never subscribed to trial events"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    trial_pub.put(encode(&start)).wait().expect("put");
    // A sample, then a 2 ms sleep, for 3 s; then SIGKILL as soon as storage has said it flushed
    // something (no sleep: the kill lands while the last samples may still be unflushed).
    let t0 = Instant::now();
    let mut published = Vec::new();
    let mut seq = 0u64;
    while t0.elapsed() < Duration::from_secs(3) {
        let p = sample(seq);
        session
            .put("wakeline/k1/all/pressure", encode(&p))
            .encoding(wakeline_common::encoding::<PressureSample>())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .expect("put");
        published.push(p);
        seq += 1;
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    while flushed.load(Ordering::SeqCst) == 0 {
        assert!(Instant::now() < deadline, "storage never reported a flush");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let flushed_before_kill = flushed.load(Ordering::SeqCst);
    child.kill().expect("SIGKILL");
    let _ = child.wait();
    let _ = session.close().await;
    assert!(
        index::files(&dir, ".mcap.part").len() == 1,
        "an unfinished file is left behind"
    );

    // Restart: it recovers the part file before recording anything new.
    let mut again = storage(&dir, port + 1);
    let deadline = Instant::now() + Duration::from_secs(20);
    while !index::files(&dir, ".mcap.part").is_empty() || index::scan(&dir).is_empty() {
        assert!(Instant::now() < deadline, "no recovery");
        std::thread::sleep(Duration::from_millis(100));
    }
    // The restarted storage serves what it recovered, and goes on recording.
    let s2 = connect(port + 1).await;
    let index_of = |s2: &zenoh::Session| {
        let s2 = s2.clone();
        async move {
            let replies = s2
                .get("wakeline/storage/kill/trials/index")
                .timeout(Duration::from_secs(2))
                .await
                .expect("get");
            match replies.recv_async().await.map(|r| r.into_result()) {
                Ok(Ok(sample)) => {
                    serde_json::from_slice::<Vec<index::TrialEntry>>(&sample.payload().to_bytes())
                        .ok()
                }
                _ => None,
            }
        }
    };
    let deadline = Instant::now() + Duration::from_secs(60);
    let served = loop {
        if let Some(e) = index_of(&s2)
            .await
            .and_then(|v| v.into_iter().find(|e| e.name == "k1-0001"))
        {
            break e;
        }
        assert!(
            Instant::now() < deadline,
            "the restarted storage never served its index"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(served.status, FileStatus::Recovered);
    let bytes = {
        let replies = s2
            .get("wakeline/storage/kill/trials/k1/k1-0001")
            .timeout(Duration::from_secs(10))
            .await
            .expect("get");
        let r = replies.recv_async().await.expect("a reply");
        r.into_result()
            .expect("served")
            .payload()
            .to_bytes()
            .into_owned()
    };
    assert_eq!(bytes, std::fs::read(dir.join(&served.file)).expect("file"));
    let k2 = TrialEvent {
        trial_id: "k2-0001".into(),
        ..start.clone()
    };
    let put = |key: &'static str, payload: Vec<u8>, enc: zenoh::bytes::Encoding| {
        let s2 = s2.clone();
        async move {
            s2.put(key, payload)
                .encoding(enc)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .expect("put")
        }
    };
    put(
        "wakeline/k2/trial",
        encode(&k2),
        wakeline_common::encoding::<TrialEvent>(),
    )
    .await;
    for k in 0..10 {
        put(
            "wakeline/k2/all/pressure",
            encode(&sample(k)),
            wakeline_common::encoding::<PressureSample>(),
        )
        .await;
    }
    let stop = TrialEvent {
        kind: TrialEventKind::Stop {
            completed: true,
            reason: "done".into(),
        },
        ..k2.clone()
    };
    put(
        "wakeline/k2/trial",
        encode(&stop),
        wakeline_common::encoding::<TrialEvent>(),
    )
    .await;
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let done = index_of(&s2).await.and_then(|v| {
            v.into_iter()
                .find(|e| e.name == "k2-0001" && e.status == FileStatus::Complete)
        });
        if let Some(e) = done {
            assert_eq!(e.messages, 12, "{e:?}");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the restarted storage did not record a new trial"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let _ = s2.close().await;
    // SIGTERM finishes it cleanly.
    let st = Command::new("kill")
        .args(["-TERM", &again.id().to_string()])
        .status()
        .expect("kill");
    assert!(st.success());
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(st) = again.try_wait().expect("wait") {
            break st;
        }
        assert!(Instant::now() < deadline, "storage did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(0), "storage exits 0 on SIGTERM");
    let entries = index::scan(&dir);
    let e = entries
        .iter()
        .find(|e| e.name == "k1-0001")
        .expect("recovered trial");
    assert_eq!(e.status, FileStatus::Recovered);
    let msgs = read::messages(&std::fs::read(dir.join(&e.file)).expect("file")).expect("readable");
    let got: Vec<PressureSample> = msgs
        .iter()
        .filter(|m| m.topic == "wakeline/k1/all/pressure")
        .filter_map(|m| m.typed())
        .collect();
    // What was recovered is exactly a prefix of what was published.
    assert!(
        got.iter().zip(&published).all(|(g, p)| g == p),
        "recovered samples are the published ones, in order"
    );
    // Everything storage said it had flushed before the kill is recovered: the Start event and
    // the first `flushed - 1` samples at least. The bound is in messages, not in wall time.
    println!(
        "SIGKILL figures: published {}, storage had reported {} messages flushed, recovered {} samples ({} lost)",
        published.len(),
        flushed_before_kill,
        got.len(),
        published.len() - got.len()
    );
    assert!(
        got.len() as u64 + 1 >= flushed_before_kill,
        "recovered {} samples + the start, but storage had flushed {flushed_before_kill}",
        got.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
