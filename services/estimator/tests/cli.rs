//! The estimator binary's start-up errors: a bad model file or bad flags get one clear line and
//! exit status 1, never a panic or a hang.

use std::process::Command;
use std::time::{Duration, Instant};

fn estimator(args: &[&str]) -> (i32, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wakeline-estimator"))
        .args(args)
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn wakeline-estimator");
    let deadline = Instant::now() + Duration::from_secs(30);
    while child.try_wait().expect("wait").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("wakeline-estimator {args:?} did not exit");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().expect("output");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_missing_or_foreign_model_file_is_one_clear_line() {
    let (code, err) = estimator(&[
        "run",
        "--model",
        "/nonexistent/m.wlm",
        "--no-multicast-scouting",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("/nonexistent/m.wlm"), "{err}");
    let junk = std::env::temp_dir().join(format!("wakeline-junk-{}.wlm", std::process::id()));
    std::fs::write(&junk, b"this is not a model").expect("write");
    let (code, err) = estimator(&[
        "run",
        "--model",
        junk.to_str().expect("utf8"),
        "--no-multicast-scouting",
    ]);
    let _ = std::fs::remove_file(&junk);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("not a wakeline model"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_bad_device_is_refused() {
    let (code, err) = estimator(&["run", "--device", "tpu", "--no-multicast-scouting"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("unknown device"), "{err}");
    let (code, err) = estimator(&["run", "--max-batch", "0", "--no-multicast-scouting"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--max-batch must be at least 1"), "{err}");
    let (code, err) = estimator(&["run", "--node", "Bad Node", "--connect", "tcp/127.0.0.1:9"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--node") && !err.contains("zenoh"), "{err}");
}

#[test]
fn inspect_describes_the_shipped_model_and_refuses_junk() {
    let out = Command::new(env!("CARGO_BIN_EXE_wakeline-estimator"))
        .args(["inspect"])
        .output()
        .expect("run inspect");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.starts_with("model paper-grid-"), "{text}");
    assert!(text.contains("3 channels x sl 64 samples"), "{text}");
    assert!(text.contains("validation (best epoch"), "{text}");
    let junk =
        std::env::temp_dir().join(format!("wakeline-junk-inspect-{}.wlm", std::process::id()));
    std::fs::write(&junk, b"not a model either").expect("write");
    let (code, err) = estimator(&["inspect", "--model", junk.to_str().expect("utf8")]);
    let _ = std::fs::remove_file(&junk);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("not a wakeline model"), "{err}");
}

#[test]
fn check_finds_this_cpus_engine_equal_to_the_scalar_code_and_burn_and_refuses_bad_input() {
    let out = Command::new(env!("CARGO_BIN_EXE_wakeline-estimator"))
        .args(["check", "--calls", "5"])
        .output()
        .expect("run check");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("values equal to the scalar path bit for bit"),
        "{text}"
    );
    assert!(
        text.contains("fused engine against burn on model paper-grid-"),
        "{text}"
    );
    assert!(text.contains("batch of one: p50"), "{text}");
    let (code, err) = estimator(&["check", "--calls", "0"]);
    assert_eq!(code, 2, "{err}");
    let junk = std::env::temp_dir().join(format!("wakeline-junk-check-{}.wlm", std::process::id()));
    std::fs::write(&junk, b"not a model").expect("write");
    let (code, err) = estimator(&["check", "--model", junk.to_str().expect("utf8")]);
    let _ = std::fs::remove_file(&junk);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("not a wakeline model"), "{err}");
}

/// With `--trust`, a start-up model file must carry a trusted signature and an id that matches
/// its content; `inspect` says who signed a file.
#[test]
fn a_trusting_estimator_refuses_unsigned_and_changed_model_files() {
    use wakeline_model::modelfile;
    use wakeline_trust::Signer;
    let dir = std::env::temp_dir().join(format!("wakeline-trust-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let key = Signer::generate("trainer").expect("key");
    let public = key.write(&dir.join("trainer.key")).expect("writes");
    let other = Signer::generate("other").expect("key");
    let other_pub = other.write(&dir.join("other.key")).expect("writes");
    let base = modelfile::decode(modelfile::SHIPPED).expect("record");
    let unsigned = dir.join("unsigned.wlm");
    modelfile::write(&unsigned, &base).expect("write");
    let mut rec = base.clone();
    modelfile::sign(&mut rec, &key).expect("signs");
    let signed = dir.join("signed.wlm");
    modelfile::write(&signed, &rec).expect("write");
    let mut changed = rec.clone();
    changed.header.norm_mean[0] += 5000.0;
    let tampered = dir.join("tampered.wlm");
    modelfile::write(&tampered, &changed).expect("write");
    let s = |p: &std::path::Path| p.to_str().expect("utf8").to_owned();
    let run = |model: &std::path::Path, trust: &std::path::Path| {
        estimator(&[
            "run",
            "--model",
            &s(model),
            "--trust",
            &s(trust),
            "--connect",
            "tcp/127.0.0.1:9",
        ])
    };
    let (code, err) = run(&unsigned, &public);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("refused: unsigned"), "{err}");
    let (code, err) = run(&signed, &other_pub);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("not trusted"), "{err}");
    let (code, err) = run(&tampered, &public);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("does not match its content"), "{err}");
    // A secret key is not a trust file.
    let (code, err) = run(&signed, &dir.join("trainer.key"));
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--trust") && err.contains("secret"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_wakeline-estimator"))
        .args(["inspect", "--model", &s(&signed)])
        .output()
        .expect("run inspect");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(&format!(
            "signed by key {}",
            wakeline_trust::fingerprint(&key.public_key())
        )),
        "{text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `inspect | head`: a reader that goes away before the output ends the estimator quietly
/// (status 141, as for any program whose pipe closed), not with a panic.
#[test]
fn a_closed_stdout_ends_inspect_quietly() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wakeline-estimator"))
        .arg("inspect")
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn wakeline-estimator");
    // The reader is gone before the first line (the model loads first).
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("output");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        matches!(out.status.code(), Some(141) | Some(0)),
        "{:?}: {err}",
        out.status
    );
}
