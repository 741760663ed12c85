//! A trial recorded by the storage service and read back from its MCAP file gives the same
//! labelled series as the same trial straight from the simulator: one code path.

use wakeline_schema::RobotId;
use wakeline_storage::record::Recorder;
use wakeline_testbed::TestbedParams;
use wakeline_trainer::data::dataset::{paper_labels, Series};
use wakeline_trainer::Trial;

#[test]
fn a_recorded_trial_gives_the_simulated_series() {
    let mut p = TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.speed_mm_min = 700.0;
    let sim = Trial::simulate(&p, 21).expect("simulates");

    let dir = std::env::temp_dir().join(format!("wakeline-recorded-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let robot = RobotId::new("rec").expect("id");
    // Everything in publish order, as the storage service receives it.
    let msgs = sim.wire_messages(&robot);
    let mut rec = Recorder::new(&dir);
    for (t, key, enc, payload) in &msgs {
        rec.record(key, enc, payload, *t);
    }
    rec.finish_all();
    let file = rec
        .take_finished()
        .into_iter()
        .find(|e| e.is_trial)
        .map(|e| dir.join(e.file))
        .expect("a trial file");
    let recorded = Trial::from_mcap_file(&file).expect("reads back");
    assert_eq!(recorded.config, sim.config);
    let a = Series::from_trial(&sim, &paper_labels()).expect("labels");
    let b = Series::from_trial(&recorded, &paper_labels()).expect("labels");
    assert_eq!(a.p, b.p);
    assert_eq!(a.labels, b.labels);
    assert!(b.labels.iter().flatten().count() > 1000);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A trial that storage was killed in and resumed is read back as one trial: the two parts joined
/// give every message both parts hold, and the labelled series of the whole simulated trial
/// except the windows that span the messages storage never saw.
#[test]
fn a_trial_recorded_in_two_parts_reads_back_as_one() {
    let mut p = TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.speed_mm_min = 700.0;
    let sim = Trial::simulate(&p, 22).expect("simulates");
    let dir = std::env::temp_dir().join(format!("wakeline-parts-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let robot = RobotId::new("prt").expect("id");
    let msgs = sim.wire_messages(&robot);
    // Storage dies at the middle message and comes back 40 messages later.
    let (cut, back) = (msgs.len() / 2, msgs.len() / 2 + 40);
    let mut rec = Recorder::new(&dir);
    for (t, key, enc, payload) in &msgs[..cut] {
        rec.record(key, enc, payload, *t);
    }
    rec.flush();
    std::mem::forget(rec);
    let interrupted: Vec<_> = wakeline_storage::recover::recover_all(&dir)
        .into_iter()
        .filter_map(|r| r.interrupted)
        .collect();
    let mut rec = Recorder::new(&dir);
    rec.resume(interrupted);
    for (t, key, enc, payload) in &msgs[back..] {
        rec.record(key, enc, payload, *t);
    }
    rec.finish_all();
    assert_eq!(rec.counters.trials_resumed, 1);
    let mut entries = wakeline_storage::index::scan(&dir);
    entries.sort_by_key(|e| e.continues.is_some());
    assert_eq!(entries.len(), 2);
    assert_eq!(
        entries[1].continues.as_deref(),
        Some(entries[0].file.as_str())
    );
    let parts: Vec<Vec<u8>> = entries
        .iter()
        .map(|e| std::fs::read(dir.join(&e.file)).expect("part"))
        .collect();
    let refs: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
    let joined = Trial::from_mcap_parts("two parts", &refs).expect("joins");
    let missing = msgs[cut..back]
        .iter()
        .filter(|m| m.1 == robot.pressure())
        .count();
    assert_eq!(joined.pressure.len(), sim.pressure.len() - missing);
    assert_eq!(joined.events.len(), sim.events.len());
    let series = Series::from_trial(&joined, &paper_labels()).expect("labels");
    assert!(series.labels.iter().flatten().count() > 1000);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--column-trials DIR`: every trial file under a directory of storage directories is read, in
/// path order; a session file (what a robot sent outside a trial) is left out and named; a file
/// that is not MCAP at all is an error that names it, never skipped in silence.
#[test]
fn trials_under_a_directory_are_read_and_session_files_left_out() {
    let mut p = TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.speed_mm_min = 800.0;
    let sim = Trial::simulate(&p, 23).expect("simulates");
    let root = std::env::temp_dir().join(format!("wakeline-under-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    for (run, name) in [("run-a", "ca"), ("run-b", "cb")] {
        let dir = root.join(run);
        std::fs::create_dir_all(&dir).expect("dir");
        let robot = RobotId::new(name).expect("id");
        let mut rec = Recorder::new(&dir);
        let msgs = sim.wire_messages(&robot);
        // One sample before the trial begins: the robot's session file.
        let (t, key, enc, payload) = msgs
            .iter()
            .find(|m| m.1 == robot.pressure())
            .expect("a sample");
        rec.record(key, enc, payload, t - 1_000_000_000);
        for (t, key, enc, payload) in &msgs {
            rec.record(key, enc, payload, *t);
        }
        rec.finish_all();
    }
    let (trials, left_out) =
        wakeline_trainer::data::trial::trials_under(&root).expect("reads the trials");
    assert_eq!(trials.len(), 2);
    assert!(trials[0].origin.contains("run-a") && trials[1].origin.contains("run-b"));
    assert_eq!(left_out.len(), 2, "{left_out:?}");
    assert!(left_out.iter().all(|f| f
        .file_name()
        .is_some_and(|n| n.to_string_lossy().starts_with("session-"))));
    std::fs::write(root.join("run-b").join("broken.mcap"), b"not an mcap file").expect("write");
    let e = wakeline_trainer::data::trial::trials_under(&root).expect_err("a broken file");
    assert!(e.to_string().contains("broken.mcap"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}
