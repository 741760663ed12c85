//! The trainer's `train` refuses bad flags with one clear line and exit status 1 (these checks
//! moved here with the command from the estimator).

use std::process::Command;
use std::time::{Duration, Instant};

fn trainer(args: &[&str]) -> (i32, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_wakeline-trainer"))
        .args(args)
        .env("RUST_LOG", "error")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn wakeline-trainer");
    let deadline = Instant::now() + Duration::from_secs(60);
    while child.try_wait().expect("wait").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("wakeline-trainer {args:?} did not exit");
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
fn bad_training_flags_are_refused() {
    let (code, err) = trainer(&["train", "--lambda", "1,2", "--repetitions", "1"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("--lambda takes 3 weights"), "{err}");
    let (code, err) = trainer(&[
        "train",
        "--speeds",
        "650",
        "--repetitions",
        "1",
        "--y",
        "250",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("650 mm/min is none of the label classes"),
        "{err}"
    );
}

#[test]
fn one_source_at_a_time() {
    let (code, err) = trainer(&["train", "--storage", "lab", "--live", "r1"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cannot be used with"), "{err}");
    let (code, err) = trainer(&["train", "--storage", "lab", "--trial", "a.mcap"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("cannot be used with"), "{err}");
}

/// Trains a tiny model with `threads` rayon threads; its file's bytes.
fn train_with_threads(threads: &str, out: &std::path::Path) -> Vec<u8> {
    let o = Command::new(env!("CARGO_BIN_EXE_wakeline-trainer"))
        .args([
            "train",
            "--y",
            "250",
            "--speeds",
            "400,800",
            "--repetitions",
            "3",
        ])
        .args([
            "--epochs",
            "2",
            "--stride",
            "16",
            "--eval-stride",
            "16",
            "--max-windows",
            "384",
        ])
        .args(["--seed", "3", "--data-seed", "5", "--out"])
        .arg(out)
        .env("RUST_LOG", "error")
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .expect("run wakeline-trainer train");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::read(out).expect("model file")
}

/// The validation metrics a model file records (its header's JSON).
fn val_g(rec: &wakeline_schema::ModelRecord) -> f64 {
    let v: serde_json::Value = serde_json::from_str(&rec.header.config_json).expect("config JSON");
    v["val"]["fitness"]
        .as_f64()
        .unwrap_or_else(|| panic!("no val.fitness in {v}"))
}

#[test]
fn training_is_deterministic_and_nearly_the_same_on_one_thread_or_two() {
    let dir = std::env::temp_dir().join(format!("wakeline-det-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("mkdir");
    let model = |threads: &str, name: &str| -> wakeline_schema::ModelRecord {
        wakeline_schema::decode(&train_with_threads(threads, &dir.join(name))).expect("a model")
    };
    let (a, b, one) = (
        model("2", "a.wlm"),
        model("2", "b.wlm"),
        model("1", "one.wlm"),
    );
    // The record's bytes carry burn's random parameter ids, so the models are compared by what
    // they compute on the same inputs, in this process.
    let outputs = |rec: &wakeline_schema::ModelRecord| -> Vec<f32> {
        let dev = wakeline_model::cpu();
        let m = wakeline_model::modelfile::load(rec.clone(), &dev).expect("loads");
        let n = 16 * m.cfg().sl * m.cfg().channels;
        let input: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin() * 2.0).collect();
        wakeline_model::model::predict(&m.net, &input, m.cfg(), &dev)
            .iter()
            .flat_map(|p| {
                std::iter::once(p.x_norm)
                    .chain(p.speed_probs.iter().copied())
                    .chain(p.direction_probs.iter().copied())
            })
            .collect()
    };
    let (oa, ob, o1) = (outputs(&a), outputs(&b), outputs(&one));
    // Same seed, same threads: the same model, bit for bit.
    assert!(oa == ob, "two runs with 2 threads differ");
    // Another thread count sums in another order (rayon's reductions): not bit-identical, but
    // the same training to well within its own noise.
    assert_eq!(a.header.norm_mean, one.header.norm_mean);
    let (g2, g1) = (val_g(&a), val_g(&one));
    let max_diff = oa
        .iter()
        .zip(&o1)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    eprintln!(
        "validation g: 2 threads {g2:.6}, 1 thread {g1:.6}; outputs differ by at most {max_diff:e}"
    );
    assert!(
        max_diff < 1e-3,
        "outputs differ by {max_diff} between 1 and 2 threads"
    );
    assert!(
        (g2 - g1).abs() < 1e-3,
        "validation g {g2} (2 threads) vs {g1} (1 thread)"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_search_of_no_agents_or_no_iterations_is_refused() {
    // Before the check, `weights --iterations 0` evaluated nothing and reported λ = (0, 0, 0).
    for flag in ["--agents", "--iterations"] {
        let (code, err) = trainer(&["weights", flag, "0", "--search-only"]);
        assert_eq!(code, 2, "{err}");
        assert!(err.contains(flag) && err.contains("0"), "{err}");
    }
}
