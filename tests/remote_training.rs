//! Remote training end to end over loopback zenoh: trials recorded by the storage service are
//! pulled by the trainer (no shared filesystem), a model is trained and published on
//! wakeline/models/<name>, and a running estimator swaps to it without dropping a sample; an
//! incompatible model is refused and the running one kept.

use std::time::Duration;

use wakeline_common::Shutdown;
use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self as edge, EdgeConfig};
use wakeline_estimator::service::{self as estimator, EstimatorConfig};
use wakeline_model::model::ModelConfig;
use wakeline_model::modelfile;
use wakeline_schema::{Estimate, RobotId};
use wakeline_storage::service::{self as storage, StorageConfig};
use wakeline_testbed::{FaultPlan, TestbedParams};
use wakeline_tests::{connector, listener, port, stop_service, wait_alive, wait_until, Collector};
use wakeline_trainer::data::dataset::{paper_labels, Dataset};
use wakeline_trainer::fit::train::{cpu, train, TrainConfig};
use wakeline_trainer::remote;

fn trial(speed: f64, reps: u32) -> TestbedParams {
    let mut p = TestbedParams::default();
    p.trial.repetitions = reps;
    p.trial.still_water_s = 2.0;
    p.trial.spinup_s = 1.0;
    p.trial.speed_mm_min = speed;
    p
}

/// An edge that waits (up to a minute) for its subscribers before the trial starts.
fn patient(mut cfg: EdgeConfig) -> EdgeConfig {
    cfg.subscriber_wait = Duration::from_secs(60);
    cfg
}

fn link(p: TestbedParams, seed: u64, rate: f64) -> LinkSpec {
    LinkSpec::Simulated {
        params: Box::new(p),
        seed,
        faults: FaultPlan::default(),
        rate,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_trained_from_storage_is_swapped_into_a_running_estimator() {
    let port = port(10);
    let hub = listener(port).await;
    let edge_s = connector(port).await;
    let est_s = connector(port).await;
    let trainer_s = connector(port).await;
    let dir = std::env::temp_dir().join(format!("wakeline-remote-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);

    // Storage records two trials of robot "tr".
    let mut scfg = StorageConfig::new(dir.clone());
    scfg.node = "remote".into();
    let (s_flag, s_task) = {
        let (s, f) = (hub.clone(), Shutdown::new());
        let f2 = f.clone();
        (
            f,
            tokio::spawn(async move { storage::run(scfg, &s, f2).await }),
        )
    };
    let tr = RobotId::new("tr").expect("id");
    for (speed, seed) in [(800.0, 3), (400.0, 4)] {
        edge::run(
            patient(EdgeConfig::new(
                tr.clone(),
                link(trial(speed, 3), seed, 150.0),
            )),
            &edge_s,
            Shutdown::new(),
        )
        .await
        .expect("edge ran");
    }
    // Storage's index (what the trainer is served) takes a finished file in a moment after it
    // is renamed on disk: wait on the index, not the directory.
    let t0 = std::time::Instant::now();
    loop {
        let entries = remote::list_trials(&trainer_s, "remote", Some("tr"))
            .await
            .unwrap_or_default();
        let finished = entries
            .iter()
            .filter(|e| e.is_trial && e.status == wakeline_storage::index::FileStatus::Complete)
            .count();
        if finished >= 2 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "storage's index lists {finished} finished trials of 2"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // The estimator runs the shipped model and follows wakeline/models/remote-test.
    let shipped = modelfile::shipped(&cpu()).expect("shipped");
    let shipped_id = shipped.id().to_owned();
    let e_flag = Shutdown::new();
    let e_task = {
        let (s, f) = (est_s.clone(), e_flag.clone());
        let mut cfg = EstimatorConfig::new(RobotId::new("est-remote").expect("id"));
        cfg.follow = Some("remote-test".into());
        tokio::spawn(async move { estimator::run(cfg, shipped, cpu(), &s, f).await })
    };
    let live = RobotId::new("live").expect("id");
    let estimates = Collector::<Estimate>::new(&trainer_s, &live.estimate()).await;
    // The estimator listens for pressure and models before its token appears.
    for s in [&edge_s, &trainer_s] {
        wait_alive(
            s,
            "wakeline/est-remote/alive/estimator",
            Duration::from_secs(60),
        )
        .await;
    }

    // While robot "live" streams, the trainer pulls the trials, trains and publishes. The live
    // trial is long (20 round trips) and is stopped once the new model has made 50 estimates,
    // so however slow the training, the swap happens mid-stream.
    let live_stop = Shutdown::new();
    let live_run = edge::run(
        patient(EdgeConfig::new(
            live.clone(),
            link(trial(800.0, 20), 5, 5.0),
        )),
        &edge_s,
        live_stop.clone(),
    );
    let training = async {
        let (trials, unused) = remote::fetch_trials(&trainer_s, "remote", Some("tr"))
            .await
            .expect("trials from storage");
        assert!(unused.is_empty(), "{unused:?}");
        let files: Vec<String> = std::fs::read_dir(dir.join("tr"))
            .map(|d| {
                d.filter_map(Result::ok)
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        assert_eq!(trials.len(), 2, "trials from storage; its files: {files:?}");
        let ds = Dataset::new(&trials, paper_labels(), 64).expect("dataset");
        let mut cfg = ModelConfig::reference(3, 64, 5, 2);
        (cfg.conv, cfg.hidden, cfg.trunk) = (vec![8, 16], 16, 16);
        let tc = TrainConfig {
            lr: 3e-3,
            max_epochs: 1,
            stride: 8,
            eval_stride: 8,
            max_windows_per_epoch: Some(512),
            ..TrainConfig::default()
        };
        let trained = train(&ds, &cfg, &tc, &mut |_| {}).expect("trains");
        let rec = trained
            .record("remote-test", &ds.spec, "test")
            .expect("record");
        // Publish mid-stream: only once the running model has produced estimates.
        assert!(
            wait_until(Duration::from_secs(20), || estimates.len() >= 50).await,
            "the estimator runs the shipped model first"
        );
        // First one that cannot run on this data (a 4-channel header), then the real one.
        let mut bad = rec.clone();
        bad.header.channels = 4;
        bad.header.model_id = modelfile::content_id(&bad);
        remote::publish_model(&trainer_s, &bad)
            .await
            .expect("publish");
        remote::publish_model(&trainer_s, &rec)
            .await
            .expect("publish");
        let id = rec.header.model_id;
        assert!(
            wait_until(Duration::from_secs(300), || estimates
                .count(|e| e.model_id == id)
                >= 50)
            .await,
            "the published model makes estimates"
        );
        live_stop.set();
        id
    };
    let (live_report, new_id) = tokio::join!(live_run, training);
    let live_report = live_report.expect("live edge");
    assert!(
        wait_until(Duration::from_secs(10), || estimates
            .items
            .lock()
            .expect("lock")
            .last()
            .map(|e| e.seq)
            == Some(live_report.acq.samples - 1))
        .await,
        "estimates up to the last sample"
    );
    let report = stop_service(&e_flag, e_task, "estimator").await;
    stop_service(&s_flag, s_task, "storage").await;
    let est = estimates.take();
    let before = est.iter().filter(|e| e.model_id == shipped_id).count();
    let after = est.iter().filter(|e| e.model_id == new_id).count();
    eprintln!(
        "estimates: {before} with the shipped model, {after} with the new one; report {:?}",
        report.counters
    );
    assert!(
        before > 0 && after > 0,
        "swapped mid-stream: {before} before, {after} after"
    );
    assert!(
        est.windows(2).all(|w| w[1].seq == w[0].seq + 1),
        "no sample dropped across the swap"
    );
    assert!(est
        .windows(2)
        .all(|w| !(w[0].model_id == new_id && w[1].model_id == shipped_id)));
    assert_eq!(report.counters.models_loaded, 1);
    assert_eq!(
        report.counters.models_refused, 1,
        "the 4-channel model is refused"
    );
    assert_eq!(report.counters.gaps, 0);
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trials_are_collected_live_from_a_robots_keys() {
    let port = port(11);
    let hub = listener(port).await;
    let edge_s = connector(port).await;
    let lv = RobotId::new("lv").expect("id");
    let collector = {
        let (s, r) = (hub.clone(), lv.clone());
        tokio::spawn(
            async move { remote::collect_trials(&s, &r, 2, Duration::from_secs(60)).await },
        )
    };
    let mut samples = Vec::new();
    for (speed, seed) in [(800.0, 6), (600.0, 7)] {
        // The edge starts once the collector's subscription matches (no start-up sleep).
        let r = edge::run(
            patient(EdgeConfig::new(
                lv.clone(),
                link(trial(speed, 1), seed, 150.0),
            )),
            &edge_s,
            Shutdown::new(),
        )
        .await
        .expect("edge ran");
        samples.push(r.acq.samples as usize);
    }
    let trials = collector
        .await
        .expect("task")
        .expect("two trials collected");
    assert_eq!(trials.len(), 2);
    assert_eq!(
        (trials[0].config.speed_mm_min, trials[1].config.speed_mm_min),
        (800.0, 600.0)
    );
    for (t, n) in trials.iter().zip(&samples) {
        // Everything from Start to Stop: at most the samples published after the Stop marker
        // (the emulator's tail) are outside the trial.
        assert!(
            t.pressure.len() <= *n && t.pressure.len() + 100 >= *n,
            "{} of {n}",
            t.pressure.len()
        );
        assert_eq!(t.pressure.len(), t.range.len());
        assert!(t.pressure.windows(2).all(|w| w[1].seq == w[0].seq + 1));
        assert_eq!(
            t.events
                .iter()
                .filter(|e| matches!(e.kind, wakeline_schema::TrialEventKind::PassStart { .. }))
                .count(),
            2
        );
    }
    // The collected trials make a dataset as recorded or simulated ones do.
    let ds = Dataset::new(&trials, paper_labels(), 64).expect("dataset");
    assert!(ds.windows(1).len() > 1000);
}
