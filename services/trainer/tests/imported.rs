//! A CSV recording imported by storage (`wakeline-storage import`) is the same data as the CSV
//! read directly: the trainer's `--trial` reader gives the same pressures, positions, windows
//! and labels (class, direction, x) as `csv` and `eval --csv` do, so a model judged on either
//! is judged on the same windows.

mod support;

use wakeline_schema::RobotId;
use wakeline_storage::import::{import, ImportOptions};
use wakeline_trainer::data::csv::{self, LabelFile};
use wakeline_trainer::data::dataset::InputStage;
use wakeline_trainer::{Dataset, Trial};

#[test]
fn an_imported_recording_is_the_recording() {
    let dir = std::env::temp_dir().join(format!("wakeline-imported-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let lf: LabelFile =
        serde_json::from_str(include_str!("../../../examples/leg-kick-labels.json")).expect("spec");
    let file = support::recording(&dir, "E030", 5, 1.0, 2);
    let store = dir.join("store");
    let opts = ImportOptions {
        robot: RobotId::new("lab1").expect("robot"),
        y_mm: 30.0,
        start_ns: 1_700_000_000_000_000_000,
    };
    let (entries, done) = import(&store, std::slice::from_ref(&file), &lf, &opts).expect("import");
    assert_eq!(entries.len(), 1, "{entries:?}");
    assert_eq!(done[0].class, "E");
    assert_eq!(done[0].passes, 4, "{:?}", done[0]);
    let e = &entries[0];
    assert!(
        e.is_trial && e.robot == "lab1" && e.name == "import-E030",
        "{e:?}"
    );
    let meta = &e.metadata[wakeline_storage::index::META_TRIAL];
    assert_eq!(meta["recording"], "E030.csv", "{meta:?}");

    let trial = Trial::from_mcap_file(&store.join(&e.file)).expect("the trainer reads it");
    assert!(trial.skipped.is_empty(), "{:?}", trial.skipped);
    let from_trial = Dataset::with_input(&[trial], lf.spec(), 64, InputStage::Debiased)
        .expect("dataset of the trial");
    let from_csv = csv::dataset(std::slice::from_ref(&file), &lf, 64).expect("dataset of the csv");
    let (a, b) = (&from_trial.series[0], &from_csv.series[0]);
    assert_eq!(a.len(), b.len());
    assert_eq!(a.p, b.p, "pressures");
    assert_eq!(a.x_mm, b.x_mm, "positions");
    assert_eq!(from_trial.windows(1), from_csv.windows(1), "windows");
    let labelled = b.labels.iter().flatten().count();
    assert!(labelled > 1500, "{labelled}");
    for (i, (la, lb)) in a.labels.iter().zip(&b.labels).enumerate() {
        let same = match (la, lb) {
            (Some(x), Some(y)) => (x.x_norm, x.speed, x.dir) == (y.x_norm, y.speed, y.dir),
            (None, None) => true,
            _ => false,
        };
        assert!(same, "row {i}: trial {la:?}, csv {lb:?}");
    }
    // A file of two classes is not one trial, and nothing is written for it.
    let two = dir.join("two.csv");
    let text = std::fs::read_to_string(&file).expect("read");
    std::fs::write(&two, text.replace(",5\n1300,", ",2\n1300,")).expect("write");
    assert_ne!(
        text,
        std::fs::read_to_string(&two).expect("read"),
        "the second class is in"
    );
    let store2 = dir.join("store2");
    let err = import(&store2, &[two], &lf, &opts).expect_err("two classes");
    assert!(err.to_string().contains("holds classes"), "{err}");
    assert!(wakeline_storage::index::scan(&store2).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}
