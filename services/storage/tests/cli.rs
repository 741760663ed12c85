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

/// Pressure samples a subscriber on `key` received: (epoch, seq).
type Seqs = Arc<Mutex<Vec<(u32, u64)>>>;

async fn count_on(s: &zenoh::Session, key: &str) -> (Seqs, zenoh::pubsub::Subscriber<()>) {
    let got: Seqs = Arc::default();
    let g = got.clone();
    let sub = s
        .declare_subscriber(key.to_owned())
        .callback(move |x| {
            let p: PressureSample =
                wakeline_schema::decode(&x.payload().to_bytes()).expect("a pressure sample");
            g.lock().expect("lock").push((p.epoch, p.seq));
        })
        .await
        .expect("subscribe");
    (got, sub)
}

/// `replay FILE ARGS` connected to `ep`, running: stdout piped, stderr dropped, stdin as given.
fn replay_child(
    file: &std::path::Path,
    ep: &str,
    args: &[&str],
    stdin: std::process::Stdio,
) -> std::process::Child {
    Command::new(bin())
        .arg("replay")
        .arg(file)
        .args(args)
        .args(["--connect", ep, "--mode", "peer", "--no-multicast-scouting"])
        .env("RUST_LOG", "error")
        .stdin(stdin)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start replay")
}

async fn wait_for(got: &Seqs, n: usize) {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    while got.lock().expect("lock").len() < n && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// The player's window, key filter, loop and steps, against a subscriber.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_plays_a_window_of_some_keys_loops_and_steps() {
    let dir = std::env::temp_dir().join(format!("wakeline-play-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (file, _) = trial(&dir);
    let port = 29_100 + (std::process::id() % 400) as u16;
    let ep = format!("tcp/127.0.0.1:{port}");
    let s = ZenohArgs::loopback(vec![ep.clone()], vec![])
        .open()
        .await
        .expect("session");

    // 0.1 s to 0.2 s of the trial, pressure only: samples 100…199, nothing else.
    let (got, _sub) = count_on(&s, "wakeline/w1/**").await;
    let out = replay(
        &file,
        &[
            "--rate",
            "0",
            "--robot",
            "w1",
            "--start",
            "0.1",
            "--end",
            "0.2",
            "--keys",
            "wakeline/*/all/pressure",
            "--connect",
            &ep,
        ],
    )
    .await;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("replayed 100 messages"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    wait_for(&got, 100).await;
    let seqs: Vec<u64> = got.lock().expect("lock").iter().map(|x| x.1).collect();
    assert_eq!(seqs, (100..200).collect::<Vec<_>>());

    // A window with nothing in it is an error, not a silent zero.
    let out = replay(&file, &["--rate", "0", "--start", "5", "--connect", &ep]).await;
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to play"));

    // --loop: the window again and again, each repeat a new epoch, until SIGTERM.
    let (looped, _sub2) = count_on(&s, "wakeline/w2/all/pressure").await;
    let mut child = replay_child(
        &file,
        &ep,
        &[
            "--rate",
            "0",
            "--robot",
            "w2",
            "--start",
            "0.15",
            "--keys",
            "wakeline/*/all/pressure",
            "--loop",
        ],
        std::process::Stdio::null(),
    );
    wait_for(&looped, 150).await;
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let status = tokio::task::spawn_blocking(move || child.wait())
        .await
        .expect("join")
        .expect("wait");
    assert!(status.success(), "{status}");
    let l = looped.lock().expect("lock").clone();
    assert!(l.len() >= 150, "{}", l.len());
    // Each repeat is samples 150…199 of epoch 0, 1, 2, …
    for (i, (epoch, seq)) in l.iter().take(150).enumerate() {
        assert_eq!(
            (*epoch, *seq),
            ((i / 50) as u32, 150 + (i % 50) as u64),
            "message {i}"
        );
    }

    // --start-paused, then three steps (n, the right arrow, n) and q: three messages.
    let (stepped, _sub3) = count_on(&s, "wakeline/w3/all/pressure").await;
    let mut child = replay_child(
        &file,
        &ep,
        &[
            "--robot",
            "w3",
            "--keys",
            "wakeline/*/all/pressure",
            "--start-paused",
        ],
        std::process::Stdio::piped(),
    );
    let mut stdin = child.stdin.take().expect("stdin");
    // Paused: nothing goes out until a step.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(
        stepped.lock().expect("lock").is_empty(),
        "paused, yet it published"
    );
    use std::io::Write as _;
    stdin.write_all(b"n\x1b[Cn").expect("keys");
    stdin.flush().expect("flush");
    wait_for(&stepped, 3).await;
    stdin.write_all(b"q").expect("q");
    let out = tokio::task::spawn_blocking(move || child.wait_with_output())
        .await
        .expect("join")
        .expect("wait");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("replayed 3 messages"),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let seqs: Vec<u64> = stepped.lock().expect("lock").iter().map(|x| x.1).collect();
    assert_eq!(seqs, [0, 1, 2]);
    let _ = s.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}

fn range(seq: u64) -> Vec<u8> {
    encode(&RangeSample {
        seq,
        epoch: 0,
        device_time_us: seq * 20_000,
        host_time_ns: 1_765_000_000_000_000_000 + seq * 20_000_000,
        adc: 512,
        range_mm: 400.0,
        x_mm: 1.0,
    })
}

/// `run --snapshot 2` holds the last 2 s and writes nothing until `snapshot` asks; then the
/// directory it names holds those seconds and only those.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn snapshot_mode_writes_the_last_seconds_when_asked() {
    let dir = std::env::temp_dir().join(format!("wakeline-snapshot-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let port = 28_700 + (std::process::id() % 400) as u16;
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut store = Command::new(bin())
        .args(["run", "--node", "snap", "--snapshot", "2", "--dir"])
        .arg(&dir)
        .args(["--listen", &ep, "--mode", "peer", "--no-multicast-scouting"])
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("storage --snapshot");
    let s = ZenohArgs::loopback(vec![], vec![ep.clone()])
        .open()
        .await
        .expect("session");
    // Storage's liveliness says it is subscribed.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        let replies = s
            .liveliness()
            .get("wakeline/storage/snap/alive")
            .await
            .expect("get");
        if replies.recv_async().await.is_ok() {
            break;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "storage never came up"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let put = |seq| {
        let s = &s;
        async move {
            s.put("wakeline/s1/all/range", range(seq))
                .encoding(zenoh::bytes::Encoding::from(
                    encoding_string::<RangeSample>(),
                ))
                .await
                .expect("put");
        }
    };
    for seq in 0..10 {
        put(seq).await;
    }
    // More than the 2 s window later, ten more: only these are held.
    tokio::time::sleep(Duration::from_millis(3000)).await;
    for seq in 10..20 {
        put(seq).await;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(
        !dir.join("s1").exists(),
        "snapshot mode wrote before it was asked"
    );
    let ask = |node: &'static str| {
        let ep = ep.clone();
        tokio::task::spawn_blocking(move || {
            Command::new(bin())
                .args([
                    "snapshot",
                    "--node",
                    node,
                    "--connect",
                    &ep,
                    "--mode",
                    "peer",
                    "--no-multicast-scouting",
                ])
                .env("RUST_LOG", "error")
                .output()
                .expect("snapshot")
        })
    };
    let out = ask("snap").await.expect("join");
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let written = std::path::PathBuf::from(
        text.trim()
            .strip_prefix("snapshot written: ")
            .expect("the directory"),
    );
    assert!(
        written.starts_with(dir.join("snapshots")),
        "{}",
        written.display()
    );
    let files = wakeline_storage::index::scan(&written);
    assert_eq!(files.len(), 1, "{files:?}");
    let bytes = std::fs::read(written.join(&files[0].file)).expect("read");
    let msgs = wakeline_storage::read::messages(&bytes).expect("mcap");
    let seqs: Vec<u64> = msgs
        .iter()
        .map(|m| m.typed::<RangeSample>().expect("range").seq)
        .collect();
    assert_eq!(seqs, (10..20).collect::<Vec<_>>());
    // Nobody answers for a node that is not there.
    let out = ask("nobody").await.expect("join");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no storage node nobody"));
    let _ = Command::new("kill")
        .args(["-TERM", &store.id().to_string()])
        .status();
    let status = tokio::task::spawn_blocking(move || store.wait())
        .await
        .expect("join")
        .expect("wait");
    assert!(status.success());
    let _ = s.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--split-duration` and `--split-size`: a robot's session traffic is closed into a new file at
/// the bound; a trial stays one file whatever its length.
#[test]
fn session_files_split_at_the_bound_and_trials_do_not() {
    let dir = std::env::temp_dir().join(format!("wakeline-split-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let enc = encoding_string::<RangeSample>();
    // Duration: a file spans at most 9 ns here, so 35 messages 1 ns apart make 10 + 10 + 10 + 5.
    let mut rec = Recorder::new(&dir.join("d"));
    rec.split.max_ns = Some(9);
    for seq in 0..35 {
        rec.record("wakeline/s2/all/range", &enc, &range(seq), 1_000 + seq);
    }
    rec.finish_all();
    assert_eq!(rec.counters.session_splits, 3);
    let mut counts: Vec<u64> = wakeline_storage::index::scan(&dir.join("d"))
        .iter()
        .map(|f| f.messages)
        .collect();
    counts.sort();
    assert_eq!(counts, [5, 10, 10, 10]);
    // Size: a bound of one byte closes the file after every message.
    let mut rec = Recorder::new(&dir.join("s"));
    rec.split.max_bytes = Some(1);
    for seq in 0..5 {
        rec.record("wakeline/s2/all/range", &enc, &range(seq), 1_000 + seq);
    }
    // A trial under the same bound: one file, start to stop.
    let ev = |kind| {
        encode(&TrialEvent {
            trial_id: "s2-0001".into(),
            kind,
            device_time_us: 0,
            host_time_ns: 1,
            config: TrialConfig {
                y_mm: 300.0,
                speed_mm_min: 500.0,
                repetitions: 1,
                x_limit_mm: 175.0,
                source: TrialSource::Guide,
            },
        })
    };
    let tenc = encoding_string::<TrialEvent>();
    rec.record(
        "wakeline/s2/trial",
        &tenc,
        &ev(TrialEventKind::Start),
        2_000,
    );
    for seq in 5..40 {
        rec.record("wakeline/s2/all/range", &enc, &range(seq), 2_000 + seq);
    }
    let stop = TrialEventKind::Stop {
        completed: true,
        reason: "done".into(),
    };
    rec.record("wakeline/s2/trial", &tenc, &ev(stop), 3_000);
    rec.finish_all();
    let files = wakeline_storage::index::scan(&dir.join("s"));
    let trials: Vec<_> = files
        .iter()
        .filter(|f| f.name.starts_with("s2-0001"))
        .collect();
    assert_eq!(trials.len(), 1, "{files:?}");
    assert_eq!(trials[0].messages, 37);
    assert_eq!(
        files.len(),
        6,
        "five one-message session files and the trial"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
