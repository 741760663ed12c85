//! The task-weight search end to end at a tiny budget (the quick profile): candidates trained in
//! child processes, a report written, and a second run resumes from the cache without training.

use std::process::Command;

fn trainer(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_wakeline-trainer"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run wakeline-trainer");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
    )
}

#[test]
fn a_quick_weight_search_writes_a_report_and_resumes() {
    let dir = std::env::temp_dir().join(format!("wakeline-weights-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().expect("utf8");
    let args = [
        "weights",
        "--methods",
        "woa",
        "--y",
        "250",
        "--repetitions",
        "3",
        "--agents",
        "2",
        "--iterations",
        "2",
        "--jobs",
        "2",
        "--fitness-epochs",
        "1",
        "--epochs",
        "1",
        "--patience",
        "1",
        "--stride",
        "16",
        "--controls",
        "1",
        "--fresh-repetitions",
        "1",
        "--out",
        d,
    ];
    let (ok, out) = trainer(&args);
    assert!(ok, "{out}");
    assert!(out.contains("Woa (search seed 1): best λ = ("), "{out}");
    let report = std::fs::read_to_string(dir.join("report-y250.md")).expect("report");
    assert!(
        report.contains("| Woa |")
            && report.contains("random 1")
            && report.contains("equal (1, 1, 1)"),
        "{report}"
    );
    assert!(std::fs::read_to_string(dir.join("convergence-y250.svg"))
        .expect("svg")
        .contains("<polyline"));
    let cache = std::fs::read_dir(&dir)
        .expect("dir")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("fitness-y250-") && n.ends_with(".jsonl"))
        })
        .expect("a cache file named after its budget");
    let cached = std::fs::read_to_string(&cache)
        .expect("cache")
        .lines()
        .count();
    assert!((1..=4).contains(&cached), "{cached} candidates cached");
    // Again: everything comes from the cache and the saved finals.
    let (ok, out) = trainer(&args);
    assert!(ok, "{out}");
    assert!(out.contains("0 trained by this run"), "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_benchmark_command_prints_the_four_functions() {
    let (ok, out) = trainer(&["benchmark", "--method", "woa", "--runs", "1"]);
    assert!(ok, "{out}");
    for f in ["sphere", "rastrigin", "ackley", "rosenbrock"] {
        assert!(out.contains(&format!("Woa {f}: mean best")), "{out}");
    }
}
