//! The training farm end to end at a tiny budget: a worker (in this process, running jobs in
//! child processes of the built `wakeline-trainer`) answers a coordinator's fitness jobs with
//! the results a run without the farm gives; a restarted coordinator resumes from the results
//! kept by hash without asking anyone; a forged job is refused and counted. `table1 --pool`
//! writes the files `table1` writes, and finds them again by hash.

use std::path::PathBuf;
use std::time::Duration;

use wakeline_common::{Shutdown, ZenohArgs};
use wakeline_trainer::farm::{self, Envelope, FarmEval, Job, WorkerConfig};
use wakeline_trainer::fit::optim::Evaluate;
use wakeline_trainer::fit::task_weights::{FitnessSpec, SubprocessEval};

fn spec() -> FitnessSpec {
    FitnessSpec {
        y_mm: 250.0,
        repetitions: 3,
        data_seed: 7,
        seed: 1,
        epochs: 1,
        stride: 16,
        lr: 1e-3,
    }
}

/// Worker w1 of `farm` (two jobs at once, each a child process of the built binary) on
/// `session`, until the returned signal is set.
fn spawn_worker(
    session: &zenoh::Session,
    farm: &str,
) -> (
    Shutdown,
    tokio::task::JoinHandle<anyhow::Result<farm::WorkerCounters>>,
) {
    let stop = Shutdown::new();
    let cfg = WorkerConfig {
        farm: farm.into(),
        node: "w1".into(),
        slots: 2,
        exe: PathBuf::from(env!("CARGO_BIN_EXE_wakeline-trainer")),
    };
    let (s, f) = (session.clone(), stop.clone());
    (
        stop,
        tokio::spawn(async move { farm::serve(cfg, &s, f).await }),
    )
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wakeline-farm-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_farm_gives_the_one_process_results_and_a_restart_resumes_from_them() {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_wakeline-trainer"));
    let population = vec![vec![0.5, 0.25, 1.0], vec![1.0, 0.1, 0.3]];
    // Without the farm: child processes here.
    let local_dir = temp("local");
    let local = {
        let (exe, pop, cache) = (
            exe.clone(),
            population.clone(),
            local_dir.join("cache.jsonl"),
        );
        tokio::task::spawn_blocking(move || {
            SubprocessEval::new(exe, spec(), 2, cache).evaluate(&pop)
        })
        .await
        .expect("joins")
    };
    assert!(local.iter().all(|g| g.is_finite()), "{local:?}");

    let ep = "tcp/127.0.0.1:17791".to_string();
    let worker_session = ZenohArgs::loopback(vec![ep.clone()], vec![])
        .open()
        .await
        .expect("listen");
    let coordinator = ZenohArgs::loopback(vec![], vec![ep])
        .open_connected()
        .await
        .expect("connect");
    let (stop, worker) = spawn_worker(&worker_session, "test");
    let farm_dir = temp("farm");
    let (c, pop, dir) = (coordinator.clone(), population.clone(), farm_dir.clone());
    let (on_farm, trained) = tokio::task::spawn_blocking(move || {
        let mut e = FarmEval::new(c, "test", spec(), dir.join("jobs"), dir.join("cache.jsonl"))
            .expect("coordinator");
        (e.evaluate(&pop), e.farm.trained)
    })
    .await
    .expect("joins");
    assert_eq!(trained, 2);
    // The same fitness to the last bit: the same job, the same binary, one thread.
    assert_eq!(on_farm, local);
    let kept = std::fs::read_dir(farm_dir.join("jobs"))
        .expect("jobs dir")
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "json"))
        })
        .count();
    assert_eq!(kept, 2, "one file per job, named by its hash");

    // A forged job (named by another hash) is refused, with the reason, and counted.
    let good = Envelope::new(Job::Fitness {
        spec: spec(),
        lambda: vec![0.5, 0.25, 1.0],
    });
    let mut forged = serde_json::to_value(&good).expect("value");
    forged["job"]["spec"]["epochs"] = serde_json::json!(9999);
    let replies = coordinator
        .get("wakeline/farm/test/job/w1")
        .payload(serde_json::to_vec(&forged).expect("bytes"))
        .timeout(Duration::from_secs(5))
        .await
        .expect("get");
    let reply = replies.recv_async().await.expect("a reply");
    let err = reply.result().expect_err("refused");
    let why = String::from_utf8_lossy(&err.payload().to_bytes()).into_owned();
    assert!(why.contains("hashes to"), "{why}");

    // The coordinator restarts with no worker alive and no cache file: every result is found
    // by its job's hash, and nothing is sent.
    stop.set();
    let counters = worker.await.expect("joins").expect("worker ran");
    assert_eq!((counters.done, counters.refused), (2, 1), "{counters:?}");
    std::fs::remove_file(farm_dir.join("cache.jsonl")).expect("cache file");
    let (c, pop, dir) = (coordinator.clone(), population.clone(), farm_dir.clone());
    let (resumed, trained) = tokio::task::spawn_blocking(move || {
        let mut e = FarmEval::new(c, "test", spec(), dir.join("jobs"), dir.join("cache.jsonl"))
            .expect("coordinator");
        (e.evaluate(&pop), e.farm.trained)
    })
    .await
    .expect("joins");
    assert_eq!((resumed, trained), (local, 0));
    for s in [worker_session, coordinator] {
        let _ = s.close().await;
    }
    let _ = std::fs::remove_dir_all(&local_dir);
    let _ = std::fs::remove_dir_all(&farm_dir);
}

/// Runs `wakeline-trainer ARGS` to its end; its stdout.
fn trainer(args: &[&str]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_wakeline-trainer"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("runs wakeline-trainer");
    assert!(
        out.status.success(),
        "wakeline-trainer {args:?}: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A cell's result without its training time (the one thing a run measures).
fn cell(dir: &std::path::Path, name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join(name)).expect("a cell's result");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    v.as_object_mut().expect("an object").remove("train_s");
    v
}

/// What a model file says of its model: normalisation, configuration, and its predictions on
/// a fixed batch of windows.
fn model(path: &std::path::Path) -> (Vec<f32>, Vec<f32>, String, Vec<wakeline_model::Prediction>) {
    let rec = wakeline_model::modelfile::decode(&std::fs::read(path).expect("a model file"))
        .expect("a model record");
    let h = rec.header.clone();
    let dev = wakeline_model::cpu();
    let m = wakeline_model::modelfile::load(rec, &dev).expect("loads");
    let n = (h.channels * h.sl) as usize;
    let inputs: Vec<f32> = (0..8 * n).map(|i| (i as f32 * 0.37).sin()).collect();
    (
        h.norm_mean,
        h.norm_std,
        h.config_json,
        m.predict(&inputs, &dev),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn table1_on_a_farm_writes_the_files_a_run_without_it_writes_and_resumes_by_hash() {
    let (local, on_farm) = (temp("table1-local"), temp("table1-farm"));
    let budget = [
        "table1",
        "--cases",
        "250",
        "--seeds",
        "1",
        "--repetitions",
        "3",
        "--epochs",
        "1",
        "--patience",
        "1",
        "--stride",
        "64",
        "--eval-stride",
        "8",
        "--lr",
        "1e-3",
    ];
    let with = |out: &std::path::Path, extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = budget.iter().map(|s| s.to_string()).collect();
        a.extend(["--out".to_string(), out.display().to_string()]);
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let run = |args: Vec<String>| {
        tokio::task::spawn_blocking(move || {
            trainer(&args.iter().map(String::as_str).collect::<Vec<_>>())
        })
    };
    run(with(&local, &[])).await.expect("joins");

    let ep = "tcp/127.0.0.1:17792";
    let worker_session = ZenohArgs::loopback(vec![ep.into()], vec![])
        .open()
        .await
        .expect("listen");
    let (stop, worker) = spawn_worker(&worker_session, "cells");
    let zenoh = [
        "--pool",
        "cells",
        "--mode",
        "peer",
        "--connect",
        ep,
        "--no-multicast-scouting",
    ];
    let printed = run(with(&on_farm, &zenoh)).await.expect("joins");
    assert!(
        printed.contains("2 full trainings, 2 run by workers"),
        "{printed}"
    );
    // Both cells: the same result, and the same model (its normalisation, configuration and
    // the predictions of its weights; the file's creation time, burn's parameter ids and so the
    // content id differ from one process to another).
    for name in ["y250-roundtrip-seed1", "y250-random-seed1"] {
        assert_eq!(
            cell(&local, &format!("{name}.json")),
            cell(&on_farm, &format!("{name}.json")),
            "{name}"
        );
        assert!(
            model(&local.join(format!("{name}.wlm")))
                == model(&on_farm.join(format!("{name}.wlm"))),
            "{name}: the models differ"
        );
    }

    // The worker gone and the cells' files removed: the coordinator finds both results by
    // their jobs' hashes and trains nothing.
    stop.set();
    let counters = worker.await.expect("joins").expect("worker ran");
    assert_eq!((counters.done, counters.refused), (2, 0), "{counters:?}");
    let _ = worker_session.close().await;
    for name in ["y250-roundtrip-seed1", "y250-random-seed1"] {
        for ext in ["json", "wlm"] {
            std::fs::remove_file(on_farm.join(format!("{name}.{ext}"))).expect("a cell's file");
        }
    }
    let printed = run(with(&on_farm, &zenoh)).await.expect("joins");
    assert!(
        printed.contains("2 full trainings, 0 run by workers"),
        "{printed}"
    );
    assert_eq!(
        cell(&local, "y250-random-seed1.json"),
        cell(&on_farm, "y250-random-seed1.json")
    );
    for d in [local, on_farm] {
        let _ = std::fs::remove_file(d.with_extension("md"));
        let _ = std::fs::remove_dir_all(&d);
    }
}
