//! `csv`'s splits and `eval --csv` on synthetic recordings of three levels: leave-one-level-out
//! trains a model per level with the mean ± 95 % interval over folds, `--test-csv` judges files
//! never trained on, a model file is judged again by `eval --csv` on the same windows, and bad
//! combinations of flags are refused with one clear line.

mod support;

use std::process::Command;

fn trainer(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_wakeline-trainer"))
        .args(args)
        .env("RUST_LOG", "error")
        .output()
        .expect("run wakeline-trainer");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

const LABELS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../examples/leg-kick-labels.json"
);

#[test]
fn splits_by_recording_and_group_and_eval_on_recordings() {
    let dir = std::env::temp_dir().join(format!("wakeline-rec-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let mut files = Vec::new();
    for (level, gain) in [("020", 4.0), ("060", 2.0), ("100", 1.0)] {
        for (pattern, class) in [("A", 1), ("C", 3)] {
            let f = support::recording(&dir, &format!("{pattern}{level}"), class, gain, 2);
            files.push(f.display().to_string());
        }
    }
    let small = ["--epochs", "1", "--stride", "16", "--labels", LABELS];
    let mut args: Vec<&str> = vec!["csv"];
    args.extend(small);
    args.extend([
        "--split",
        "group",
        "--group-by",
        r"^[A-F](\d{3})",
        "--folds",
        "group",
    ]);
    args.push("--csv");
    args.extend(files.iter().map(String::as_str));
    let (code, out, err) = trainer(&args);
    assert_eq!(code, 0, "{err}");
    for level in ["020", "060", "100"] {
        assert!(
            out.contains(&format!("== fold {level}: 4 recordings train, 2 judged")),
            "{out}"
        );
        assert!(out.contains(&format!("\n| {level} | 0.")), "{out}");
    }
    assert!(out.contains("| mean ± 95 % (t over 3 folds) |"), "{out}");
    assert!(
        out.contains("held-out groups by \"^[A-F](\\\\d{3})\"")
            && out.contains("never used for training, validation or normalisation"),
        "{out}"
    );

    // Train on level 020 and 060, judge on 100 only; write the model and judge it again.
    let model = dir.join("m.wlm");
    let model_s = model.display().to_string();
    let mut args: Vec<&str> = vec!["csv"];
    args.extend(small);
    args.extend(["--out", &model_s, "--csv"]);
    args.extend(files[..4].iter().map(String::as_str));
    args.push("--test-csv");
    args.extend(files[4..].iter().map(String::as_str));
    let (code, out, err) = trainer(&args);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("--test-csv: 2 recordings judged"), "{out}");
    let single = |text: &str| {
        text.lines()
            .find(|l| l.trim_start().starts_with("single-window:"))
            .map(str::trim)
            .map(str::to_owned)
            .unwrap_or_else(|| panic!("no single-window line in {text}"))
    };
    let trained = single(&out);
    let mut args = vec!["eval", "--model", &model_s, "--labels", LABELS, "--csv"];
    args.extend(files[4..].iter().map(String::as_str));
    let (code, out, err) = trainer(&args);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("on 2 recordings"), "{out}");
    assert_eq!(
        single(&out),
        trained,
        "eval --csv judges the windows csv judged"
    );

    // Refusals: a file both trained and judged, a group split without its pattern, folds of
    // sweeps, a pattern that matches no file name.
    for (extra, expect) in [
        (
            vec!["--test-csv", files[0].as_str()],
            "is both a training (--csv) and a test",
        ),
        (
            vec!["--split", "group"],
            "--split group needs --group-by REGEX",
        ),
        (
            vec!["--folds", "group"],
            "--folds group needs --split group",
        ),
        (
            vec!["--split", "group", "--group-by", "^Z(\\d+)"],
            "does not match the group pattern",
        ),
    ] {
        let mut args: Vec<&str> = vec!["csv"];
        args.extend(small);
        args.extend(extra.iter().copied());
        args.push("--csv");
        args.extend(files[..4].iter().map(String::as_str));
        let (code, _, err) = trainer(&args);
        assert_ne!(code, 0, "{extra:?}");
        assert!(err.contains(expect), "{extra:?}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
