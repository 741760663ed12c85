//! The `wakeline` binary as a user runs it: the demo end to end, and `wakeline trial` publishing
//! what the trial controller publishes (and refusing what it must not).

use std::process::Command;
use std::time::Duration;

use wakeline_common::ZenohArgs;
use wakeline_schema::{decode_with_encoding, Direction, TrialEvent, TrialEventKind, TrialSource};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn wakeline(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wakeline"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run wakeline")
}

#[test]
fn the_demo_runs_a_trial_end_to_end_and_scores_it() {
    let port = free_port().to_string();
    let out = wakeline(&[
        "demo",
        "--rate",
        "40",
        "--no-record",
        "--port",
        &port,
        "--seed",
        "2",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The summary: every sample seen, none lost, estimates scored against their own samples.
    let line = stdout
        .lines()
        .find(|l| l.starts_with("follower: received "))
        .unwrap_or_else(|| panic!("no summary in {stdout}"));
    let received: u64 = line
        .trim_start_matches("follower: received ")
        .split_whitespace()
        .next()
        .and_then(|n| n.parse().ok())
        .expect("a count");
    assert!(received > 3000, "{line}");
    assert!(line.contains("sequence jumps seen here 0"), "{line}");
    assert!(line.contains("lost 0, corrupt 0"), "{line}");
    let est = stdout
        .lines()
        .find(|l| l.starts_with("follower: ") && l.contains(" estimates ("))
        .unwrap_or_else(|| panic!("no estimate summary in {stdout}"));
    assert!(
        est.contains("fused v") && est.contains("per pass v"),
        "{est}"
    );
    assert!(
        stdout.contains("at the end of each pass, the per-pass estimate"),
        "{stdout}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trial_publishes_the_controllers_event() {
    // A probed port can be taken before zenoh binds it (the demo test beside this one opens
    // connections from ephemeral ports): try a few.
    let mut opened = None;
    for _ in 0..5 {
        let ep = format!("tcp/127.0.0.1:{}", free_port());
        match ZenohArgs::loopback(vec![ep.clone()], vec![]).open().await {
            Ok(s) => {
                opened = Some((ep, s));
                break;
            }
            Err(e) => eprintln!("{ep}: {e:#}; another port"),
        }
    }
    let (ep, session) = opened.expect("a session on one of five free ports");
    let sub = session
        .declare_subscriber("wakeline/tc/trial")
        .await
        .expect("subscribe");
    let bin = env!("CARGO_BIN_EXE_wakeline");
    let out = tokio::process::Command::new(bin)
        .args(["trial", "pass-start", "--robot", "tc", "--trial-id", "tc-7"])
        .args([
            "--index",
            "3",
            "--direction",
            "n",
            "--speed",
            "500",
            "--source",
            "guide",
        ])
        .args([
            "--mode",
            "peer",
            "--connect",
            &ep,
            "--no-multicast-scouting",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .await
        .expect("run wakeline trial");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), "tc-7");
    let s = tokio::time::timeout(Duration::from_secs(30), sub.recv_async())
        .await
        .expect("the event arrived")
        .expect("a sample");
    let e: TrialEvent =
        decode_with_encoding(&s.encoding().to_string(), &s.payload().to_bytes()).expect("decodes");
    assert_eq!(e.trial_id, "tc-7");
    assert_eq!(
        e.kind,
        TrialEventKind::PassStart {
            index: 3,
            direction: Direction::N
        }
    );
    assert_eq!(e.config.speed_mm_min, 500.0);
    assert_eq!(e.config.source, TrialSource::Guide);
    let _ = session.close().await;
}

#[test]
fn trial_refuses_what_the_edge_and_storage_must_not_receive() {
    for args in [
        vec!["trial", "start", "--robot", "Bad/Robot"],
        vec!["trial", "stop", "--robot", "r1"],
        vec!["trial", "start", "--robot", "r1", "--speed", "nan"],
        vec!["trial", "start", "--robot", "r1", "--y=-250"],
        vec!["trial", "start", "--robot", "r1", "--repetitions", "0"],
        vec!["trial", "start", "--robot", "r1", "--trial-id", "../../etc"],
        vec![
            "trial",
            "start",
            "--robot",
            "r1",
            "--connect",
            "127.0.0.1:7447",
        ],
    ] {
        let out = wakeline(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.trim_end().lines().count() == 1, "{args:?}: {err:?}");
    }
}
