//! The storage CLI on a recorded trial: replay delivers every message with its original payload,
//! export writes one row per sample, inspect reports a corrupt file with a non-zero exit.

use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use wakeline_common::ZenohArgs;
use wakeline_schema::{
    encode, encoding_string, PressureSample, RangeSample, SensorReading, TrialConfig, TrialEvent,
    TrialEventKind, TrialSource,
};
use wakeline_storage::record::Recorder;

/// (encoding, payload) of every received sample.
type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_wakeline-storage")
}

/// A small trial written by the recorder: start, 200 pressure + range samples, stop.
fn trial(dir: &std::path::Path) -> (std::path::PathBuf, Vec<Vec<u8>>) {
    let cfg = TrialConfig {
        y_mm: 300.0,
        speed_mm_min: 500.0,
        repetitions: 1,
        x_limit_mm: 175.0,
        source: TrialSource::Guide,
    };
    let ev = |kind| TrialEvent {
        trial_id: "c1-0001".into(),
        kind,
        device_time_us: 0,
        host_time_ns: 1,
        config: cfg.clone(),
    };
    let mut rec = Recorder::new(dir);
    let t0 = 1_765_000_000_000_000_000u64;
    rec.record(
        "wakeline/c1/trial",
        &encoding_string::<TrialEvent>(),
        &encode(&ev(TrialEventKind::Start)),
        t0,
    );
    let mut pressure = Vec::new();
    for k in 0..200u64 {
        let p = PressureSample {
            seq: k,
            epoch: 0,
            device_time_us: k * 20_000,
            host_time_ns: t0 + k * 1_000_000,
            sensors: (0..3)
                .map(|i| SensorReading {
                    d1: 6_000_000 + k as u32,
                    d2: 8_000_000 + i,
                    temp_centi_c: 1800,
                    pressure_pa: 104_000 + k as i32,
                    debiased_pa: k as f32 / 4.0,
                    fault: 0,
                })
                .collect(),
            baseline_ready: k > 10,
        };
        let r = RangeSample {
            seq: k,
            epoch: 0,
            device_time_us: k * 20_000,
            host_time_ns: t0 + k * 1_000_000,
            adc: 512,
            range_mm: 400.0,
            x_mm: k as f32 * 0.5,
        };
        pressure.push(encode(&p));
        rec.record(
            "wakeline/c1/all/pressure",
            &encoding_string::<PressureSample>(),
            &encode(&p),
            t0 + k * 1_000_000,
        );
        rec.record(
            "wakeline/c1/all/range",
            &encoding_string::<RangeSample>(),
            &encode(&r),
            t0 + k * 1_000_000,
        );
    }
    let stop = ev(TrialEventKind::Stop {
        completed: true,
        reason: "done".into(),
    });
    rec.record(
        "wakeline/c1/trial",
        &encoding_string::<TrialEvent>(),
        &encode(&stop),
        t0 + 300_000_000,
    );
    assert_eq!(rec.counters.recorded, 402);
    (dir.join("c1/c1-0001.mcap"), pressure)
}

/// `wakeline-storage replay FILE ARGS` as a peer without scouting; its output.
async fn replay(file: &std::path::Path, args: &[&str]) -> std::process::Output {
    let mut cmd = Command::new(bin());
    cmd.arg("replay")
        .arg(file)
        .args(args)
        .args(["--mode", "peer", "--no-multicast-scouting"])
        .env("RUST_LOG", "error");
    tokio::task::spawn_blocking(move || cmd.output().expect("run replay"))
        .await
        .expect("join")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_export_and_inspect() {
    let dir = std::env::temp_dir().join(format!("wakeline-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (file, pressure) = trial(&dir);
    assert!(file.exists(), "trial finished at its stop event");

    // replay → a subscriber gets the original payloads, in order, under the new robot id.
    let port = 29_500 + (std::process::id() % 400) as u16;
    let s = ZenohArgs::loopback(vec![format!("tcp/127.0.0.1:{port}")], vec![])
        .open()
        .await
        .expect("session");
    let got: Received = Arc::default();
    let g = got.clone();
    let _sub = s
        .declare_subscriber("wakeline/again/all/pressure")
        .callback(move |x| {
            g.lock().expect("lock").push((
                x.encoding().to_string(),
                x.payload().to_bytes().into_owned(),
            ))
        })
        .await
        .expect("subscribe");
    let out = replay(
        &file,
        &[
            "--rate",
            "0",
            "--robot",
            "again",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
        ],
    )
    .await;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("replayed 402 messages"));
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while got.lock().expect("lock").len() < 200 && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let got = got.lock().expect("lock").clone();
    assert_eq!(got.len(), 200);
    assert!(got
        .iter()
        .all(|(e, _)| e == &encoding_string::<PressureSample>()));
    assert_eq!(
        got.iter().map(|(_, b)| b.clone()).collect::<Vec<_>>(),
        pressure,
        "byte-identical payloads"
    );
    let _ = s.close().await;

    // Paced replay keeps the recording's timing: the trial spans 0.3 s of publish time, so at
    // --rate 0.25 it takes at least 1.2 s (a lower bound only: a slow machine takes longer).
    let t = std::time::Instant::now();
    let out = replay(
        &file,
        &[
            "--rate",
            "0.25",
            "--robot",
            "paced",
            "--listen",
            "tcp/127.0.0.1:0",
        ],
    )
    .await;
    let took = t.elapsed();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        took >= Duration::from_millis(1200),
        "a paced replay of a 0.3 s trial at rate 0.25 took {took:?}"
    );

    // export → one CSV row per sample, joined with its range sample.
    let csv = dir.join("t.csv");
    let out = Command::new(bin())
        .arg("export")
        .arg(&file)
        .arg("--out")
        .arg(&csv)
        .output()
        .expect("export");
    assert!(out.status.success());
    let text = std::fs::read_to_string(&csv).expect("csv");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 201);
    assert!(lines[0].starts_with("robot_key,epoch,seq,device_time_us,host_time_ns,d1_0"));
    assert!(lines[200].contains(",512,400,99.5,true"), "{}", lines[200]);

    // inspect → channels and metadata; a corrupt file is an error.
    let out = Command::new(bin())
        .arg("inspect")
        .arg(&file)
        .output()
        .expect("inspect");
    let o = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success()
            && o.contains("wakeline.PressureSample")
            && o.contains("wakeline.trial"),
        "{o}"
    );
    std::fs::write(dir.join("c1/bad.mcap"), b"nope").expect("write");
    let out = Command::new(bin())
        .arg("inspect")
        .arg(dir.join("c1/bad.mcap"))
        .env("RUST_LOG", "error")
        .output()
        .expect("inspect");
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is corrupt"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// `import` writes a CSV recording as a trial `list` shows, and refuses a bad cell with the
/// file, line and column, writing nothing.
#[test]
fn import_makes_a_trial_of_a_recording_and_refuses_bad_cells() {
    let dir = std::env::temp_dir().join(format!("wakeline-import-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let labels = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../examples/leg-kick-labels.json"
    );
    let mut csv = String::from(",0,1,2,3,4\n");
    for i in 0..60 {
        csv.push_str(&format!("{i},1000.00,1000.50,1001.00,250.0,0\n"));
    }
    for k in 0..800 {
        let pos = 250.0 + 0.4 * f64::from(k);
        let w = (f64::from(k) * 0.3).sin() * 0.05;
        csv.push_str(&format!(
            "{},{:.2},1000.50,1001.00,{pos},3\n",
            60 + k,
            1000.0 + w
        ));
    }
    let good = dir.join("C010.csv");
    std::fs::write(&good, &csv).expect("write");
    let store = dir.join("data");
    let out = Command::new(bin())
        .args([
            "import",
            "--labels",
            labels,
            "--robot",
            "lab1",
            "--start-unix-s",
            "1700000000",
        ])
        .arg("--dir")
        .arg(&store)
        .arg("--csv")
        .arg(&good)
        .output()
        .expect("run import");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("trial import-C010 (860 rows, 1 passes, class C)"),
        "{text}"
    );
    assert!(
        text.contains("complete") && text.contains("recording C010.csv, class index 2"),
        "{text}"
    );

    let bad = dir.join("bad.csv");
    std::fs::write(&bad, csv.replace("\n70,", "\n70,nan,")).expect("write");
    let store2 = dir.join("data2");
    let out = Command::new(bin())
        .args(["import", "--labels", labels, "--robot", "lab1"])
        .arg("--dir")
        .arg(&store2)
        .arg("--csv")
        .arg(&bad)
        .output()
        .expect("run import");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("bad.csv:72: column \"0\": \"nan\" is not a finite number"),
        "{err}"
    );
    assert!(!store2.exists() || wakeline_storage::index::scan(&store2).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}
