//! The estimator service end to end over loopback zenoh: two simulated edges at once, the shipped
//! model, estimates per robot; a sequence gap restarts that robot's window; a malformed payload is
//! counted and dropped.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self as edge, EdgeConfig};
use wakeline_estimator::service::{self as estimator, EstimatorConfig};
use wakeline_model::cpu;
use wakeline_model::modelfile;
use wakeline_schema::{Estimate, PressureSample, RobotId, StateEstimate};
use wakeline_testbed::{FaultPlan, TestbedParams};
use wakeline_tests::{connector, listener, port, stop_service, wait_alive, wait_until, Collector};
use zenoh::Wait;

fn short_trial() -> TestbedParams {
    let mut p = TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.still_water_s = 2.0;
    p.trial.spinup_s = 1.0;
    p.trial.speed_mm_min = 800.0;
    p
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_robots_get_estimates_and_a_gap_restarts_the_window() {
    let port = port(8);
    let est_session = listener(port).await;
    let edge_a = connector(port).await;
    let edge_b = connector(port).await;
    let client = connector(port).await;
    let (a, b) = (
        RobotId::new("ea").expect("id"),
        RobotId::new("eb").expect("id"),
    );
    let est_a = Collector::<Estimate>::new(&client, &a.estimate()).await;
    let est_b = Collector::<Estimate>::new(&client, &b.estimate()).await;
    let pres_b = Collector::<PressureSample>::new(&client, &b.pressure()).await;

    let model = modelfile::shipped(&cpu()).expect("the shipped model loads");
    let (sl, model_id) = (model.cfg().sl as u64, model.id().to_owned());
    let flag = Arc::new(AtomicBool::new(false));
    let task = {
        let (s, f) = (est_session.clone(), flag.clone());
        let cfg = EstimatorConfig::new(RobotId::new("est-test").expect("id"));
        tokio::spawn(async move { estimator::run(cfg, model, cpu(), &s, f).await })
    };
    // Both edges' sessions see the estimator listening before they publish (no start-up sleep).
    for s in [&edge_a, &edge_b, &client] {
        wait_alive(
            s,
            "wakeline/est-test/alive/estimator",
            Duration::from_secs(60),
        )
        .await;
    }

    // A malformed payload on a pressure key: counted and dropped.
    client
        .put("wakeline/ec/all/pressure", vec![1u8, 2, 3])
        .encoding(wakeline_common::encoding::<PressureSample>())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .expect("put");

    // Robot b loses sample 400 on the wire (a corrupted frame): a sequence gap.
    let gap_at = 400u64;
    let link = |seed, faults: &str| LinkSpec::Simulated {
        params: Box::new(short_trial()),
        seed,
        faults: FaultPlan::parse(faults).expect("faults"),
        rate: 25.0,
    };
    let (ra, rb) = tokio::join!(
        edge::run(
            EdgeConfig::new(a.clone(), link(1, "")),
            &edge_a,
            Arc::new(AtomicBool::new(false))
        ),
        edge::run(
            EdgeConfig::new(b.clone(), link(2, &format!("{gap_at}:corrupt"))),
            &edge_b,
            Arc::new(AtomicBool::new(false))
        ),
    );
    let (ra, rb) = (ra.expect("edge a"), rb.expect("edge b"));
    assert_eq!(rb.acq.gaps, 1, "the corrupted frame is one gap");
    let expect_a = ra.acq.samples;
    assert!(
        wait_until(Duration::from_secs(20), || {
            est_a.items.lock().expect("lock").last().map(|e| e.seq) >= Some(expect_a - 1)
                && pres_b.len() as u64 == rb.acq.samples
        })
        .await,
        "estimates for robot a up to its last sample"
    );
    let last_b = pres_b
        .items
        .lock()
        .expect("lock")
        .last()
        .map(|p| p.seq)
        .expect("robot b's samples");
    assert!(
        wait_until(Duration::from_secs(20), || est_b
            .items
            .lock()
            .expect("lock")
            .last()
            .map(|e| e.seq)
            >= Some(last_b))
        .await,
        "estimates for robot b up to its last sample"
    );
    let report = stop_service(&flag, task, "estimator").await;
    let (ea, eb) = (est_a.take(), est_b.take());
    assert!(
        !ea.is_empty() && !eb.is_empty(),
        "both robots: {} and {}",
        ea.len(),
        eb.len()
    );
    assert_eq!(report.robots, 2);
    assert!(ea.iter().chain(&eb).all(|e| e.model_id == model_id));
    for e in ea.iter().chain(&eb) {
        for p in [&e.fused, &e.single] {
            assert!((p.speed_probs.iter().sum::<f32>() - 1.0).abs() < 1e-3);
            assert!((p.direction_probs.iter().sum::<f32>() - 1.0).abs() < 1e-3);
            assert!(p.x_norm.abs() <= 1.0 && (p.x_mm - p.x_norm * 120.0).abs() < 0.5);
        }
    }
    // One estimate per debiased sample once the window is full, in order, none lost.
    let pb = pres_b.take();
    let seq_of_ready: Vec<u64> = pb
        .iter()
        .filter(|p| p.baseline_ready)
        .map(|p| p.seq)
        .collect();
    assert!(
        ea.windows(2).all(|w| w[1].seq == w[0].seq + 1),
        "robot a: consecutive"
    );
    // Robot b: the window restarts after the gap, so the sl − 1 sequence numbers after it have
    // no estimate, and everything else has exactly one.
    let gap_seq = pb
        .windows(2)
        .find(|w| w[1].seq != w[0].seq + 1)
        .map(|w| w[1].seq)
        .expect("robot b's stream has a gap");
    let eb_seqs: Vec<u64> = eb.iter().map(|e| e.seq).collect();
    assert!(
        !eb_seqs
            .iter()
            .any(|&s| s >= gap_seq && s < gap_seq + sl - 1),
        "no estimate mixes samples across the gap"
    );
    assert!(
        eb_seqs.contains(&(gap_seq + sl - 1)),
        "the window refilled after the gap"
    );
    let first_ready = seq_of_ready[0];
    let expected_b = seq_of_ready
        .iter()
        .filter(|&&s| s >= first_ready + sl - 1 && !(s >= gap_seq && s < gap_seq + sl - 1))
        .count();
    assert_eq!(
        eb.len(),
        expected_b,
        "every full window of robot b estimated once"
    );
    assert!(report.counters.gaps >= 1);
    assert_eq!(report.counters.malformed, 1, "{:?}", report.counters);
    assert!(eb.iter().all(|e| e.latency_us < 5_000_000));
}

/// One synthetic sample of robot `er` (a smooth pressure pattern), `bad` replacing sensor 1.
fn synthetic(seq: u64, bad: Option<(f32, u8)>) -> Vec<u8> {
    use wakeline_schema::SensorReading;
    let mut sensors: Vec<SensorReading> = (0..3)
        .map(|k| SensorReading {
            d1: 6_000_000,
            d2: 8_000_000,
            temp_centi_c: 1900,
            pressure_pa: 104_000,
            debiased_pa: ((seq as f32) * 0.05 + k as f32).sin() * 40.0,
            fault: 0,
        })
        .collect();
    if let Some((v, f)) = bad {
        sensors[1].debiased_pa = v;
        sensors[1].fault = f;
    }
    wakeline_schema::encode(&PressureSample {
        seq,
        epoch: 0,
        device_time_us: seq * 20_000,
        host_time_ns: seq * 20_000_000,
        sensors,
        baseline_ready: true,
    })
}

/// An offline output (x̂, speed and direction probabilities) and the live one agree within 1e-4.
fn agree(what: &str, seq: u64, offline: (f32, &[f32], &[f32]), live: &StateEstimate) {
    let (x, speed, dir) = offline;
    assert!(
        (x - live.x_norm).abs() < 1e-4,
        "seq {seq}: offline {what} x̂ {x} live {}",
        live.x_norm
    );
    for (a, b) in speed
        .iter()
        .chain(dir)
        .zip(live.speed_probs.iter().chain(&live.direction_probs))
    {
        assert!((a - b).abs() < 1e-4, "seq {seq}: {what} {a} vs {b}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn poisoned_samples_and_bad_models_are_refused_and_counted() {
    use wakeline_schema::{ModelRecord, ServiceStatus};
    let port = port(12);
    let est_session = listener(port).await;
    let client = connector(port).await;
    let robot = RobotId::new("er").expect("id");
    let estimates = Collector::<Estimate>::new(&client, &robot.estimate()).await;
    let status =
        Collector::<ServiceStatus>::new(&client, "wakeline/est-bad/status/estimator").await;
    let model = modelfile::shipped(&cpu()).expect("shipped");
    let (sl, name) = (model.cfg().sl as u64, model.header.name.clone());
    let flag = Arc::new(AtomicBool::new(false));
    let task = {
        let (s, f) = (est_session.clone(), flag.clone());
        let mut cfg = EstimatorConfig::new(RobotId::new("est-bad").expect("id"));
        cfg.follow = Some(name.clone());
        cfg.status_interval = Duration::from_millis(100);
        tokio::spawn(async move { estimator::run(cfg, model, cpu(), &s, f).await })
    };
    assert!(
        wait_until(Duration::from_secs(30), || !status.is_empty()).await,
        "the estimator's status"
    );
    // 24 random or truncated model records and one that decodes but does not fit.
    let good = wakeline_schema::encode(&modelfile::decode(modelfile::SHIPPED).expect("record"));
    let key = wakeline_schema::keys::model(&name).expect("key");
    let mut seed = 7u64;
    for k in 0..24usize {
        let bytes: Vec<u8> = if k % 2 == 0 {
            good[..(k * 9_973) % good.len()].to_vec()
        } else {
            (0..200 + k * 50)
                .map(|_| {
                    seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
                    (seed >> 33) as u8
                })
                .collect()
        };
        // Block, not drop, on congestion: a loaded machine must not lose a record in transit.
        client
            .put(&key, bytes)
            .encoding(wakeline_common::encoding::<ModelRecord>())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .expect("put");
    }
    let mut misfit = modelfile::decode(modelfile::SHIPPED).expect("record");
    misfit.header.channels = 4;
    misfit.header.model_id = modelfile::content_id(&misfit);
    client
        .put(&key, wakeline_schema::encode(&misfit))
        .encoding(wakeline_common::encoding::<ModelRecord>())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .expect("put");
    // A stream with NaN, ±inf, 1e30 and a flagged reading in it.
    let bad_at = [100u64, 250, 400, 550, 700];
    let bad = [
        (f32::NAN, 0),
        (f32::INFINITY, 0),
        (f32::NEG_INFINITY, 0),
        (1e30, 0),
        (0.0, wakeline_schema::fault::RAW_RANGE),
    ];
    let publisher = client
        .declare_publisher(robot.pressure())
        .encoding(wakeline_common::encoding::<PressureSample>())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .expect("publisher");
    let n = 800u64;
    for seq in 0..n {
        let b = bad_at.iter().position(|&s| s == seq).map(|i| bad[i]);
        publisher.put(synthetic(seq, b)).wait().expect("put");
    }
    // Every window without a bad sample is estimated once: windows ending before the first bad
    // sample, and those after each bad sample once the window has refilled.
    let mut expected = 0u64;
    let mut start = 0u64;
    for &b in bad_at.iter().chain(std::iter::once(&n)) {
        expected += b.saturating_sub(start + sl - 1);
        start = b + 1;
    }
    assert!(
        wait_until(Duration::from_secs(60), || estimates.len() as u64
            >= expected)
        .await,
        "{} of {expected} estimates",
        estimates.len()
    );
    assert!(
        wait_until(Duration::from_secs(30), || {
            status.items.lock().expect("lock").last().is_some_and(|s| {
                s.counters
                    .iter()
                    .any(|c| c.name == "models_refused" && c.value == 25)
            })
        })
        .await,
        "models_refused reaches 25 on the status key"
    );
    let report = stop_service(&flag, task, "estimator").await;
    let est = estimates.take();
    assert_eq!(est.len() as u64, expected);
    assert!(est.iter().all(|e| {
        [&e.fused, &e.single].iter().all(|s| {
            s.x_norm.is_finite()
                && s.speed_probs
                    .iter()
                    .chain(&s.direction_probs)
                    .all(|p| p.is_finite())
        })
    }));
    for &b in &bad_at {
        assert!(
            !est.iter().any(|e| e.seq >= b && e.seq < b + sl),
            "no window holds sample {b}"
        );
    }
    assert_eq!(report.counters.invalid_samples, 5);
    assert_eq!(report.counters.models_refused, 25);
    assert_eq!(report.counters.models_loaded, 0);
    let last = status.take().pop().expect("status");
    assert!(last.state.contains("last_refused="), "{}", last.state);
    assert!(last.state.contains("header channels 4"), "{}", last.state);
}

/// The live engine and the trainer prepare a model's inputs the same way: a simulated trial's
/// samples fed to the engine one delivery at a time give, at every window, the network outputs
/// the trainer computes offline from its dataset (same input stage, same normalisation), and the
/// engine's per-pass stage segments the trial into the passes it has.
#[test]
fn the_live_engine_sees_the_inputs_the_trainer_trained_on() {
    use wakeline_estimator::engine::{Delivery, Engine};
    use wakeline_model::fusion::Fuser;
    use wakeline_model::fusion::FusionConfig;
    use wakeline_model::model::{ModelConfig, WakeNet};
    use wakeline_model::modelfile::{pack, ModelMeta};
    use wakeline_model::rebase::InputStage;
    use wakeline_schema::{encode, encoding_string};
    use wakeline_trainer::dataset::{Dataset, Norm, WindowRef};
    use wakeline_trainer::eval::fuse_windows;
    use wakeline_trainer::train::predict_windows;

    let dev = cpu();
    let sl = 32;
    let meta = ModelMeta::untrained(
        ModelConfig::reference(3, sl, 5, 2),
        InputStage::recommended(),
    );
    // Seeded: the per-pass stage's in-range turnaround detector reads the untrained net's x̂.
    dev.seed(31);
    let net = WakeNet::new(&meta.model, &dev);
    let norm = Norm {
        mean: vec![0.0; 3],
        std: vec![40.0; 3],
    };
    let labels = wakeline_model::paper_labels();
    let rec = pack(&net, "same-inputs", &labels, &norm, &meta).expect("packs");
    let model = modelfile::load(rec.clone(), &dev).expect("loads");
    let mut params = short_trial();
    params.trial.still_water_s = 5.0;
    let mut trial = wakeline_trainer::Trial::simulate(&params, 31).expect("simulates");
    // One faulty reading in the middle of the trial: the window restarts after it, the fuser and
    // the per-pass stage carry on, live and offline alike.
    let mid = trial.pressure.len() / 2;
    trial.pressure[mid].sensors[1].fault = wakeline_schema::fault::RAW_RANGE;
    let ds = Dataset::new(&[trial.clone()], labels, sl).expect("dataset");
    assert_eq!(ds.input, model.meta.input);
    let s = &ds.series[0];
    // Offline: every window of the series.
    let ends: Vec<usize> = (sl - 1..s.len()).filter(|&e| s.window_ok(e, sl)).collect();
    let windows: Vec<WindowRef> = ends
        .iter()
        .map(|&e| WindowRef {
            series: 0,
            end: e as u32,
        })
        .collect();
    let offline = predict_windows(&model.net, &ds, &model.norm, &windows, model.cfg());
    // And fused offline the way the trainer's evaluation fuses (`eval::fuse_windows`).
    let mut fuser = Fuser::new(FusionConfig::default(), &ds.spec, sl);
    let offline_fused = fuse_windows(s, &windows, &offline, &mut fuser);
    let by_seq: std::collections::HashMap<u64, usize> = ends
        .iter()
        .enumerate()
        .map(|(k, &e)| (s.seq[e], k))
        .collect();
    // Live: the same samples as zenoh deliveries, in batches of 25.
    let mut engine = Engine::new(
        modelfile::load(rec, &dev).expect("loads"),
        FusionConfig::default(),
        dev,
    );
    let deliveries: Vec<Delivery> = trial
        .pressure
        .iter()
        .map(|p| Delivery {
            key: "wakeline/sim/all/pressure".into(),
            encoding: encoding_string::<PressureSample>(),
            payload: encode(p),
            received: std::time::Instant::now(),
        })
        .collect();
    let (mut compared, mut passes) = (0usize, 0u32);
    for chunk in deliveries.chunks(25) {
        for (_, e) in engine.process(chunk) {
            let k = by_seq[&e.seq];
            let (p, f) = (&offline[k], &offline_fused[k]);
            agree(
                "single-window",
                e.seq,
                (p.x_norm, &p.speed_probs, &p.direction_probs),
                &e.single,
            );
            // The fused estimate too: the same fuser on the same clock (the board's).
            agree(
                "fused",
                e.seq,
                (f.x_norm, &f.speed_probs, &f.direction_probs),
                &e.fused,
            );
            passes = passes.max(e.pass.index);
            compared += 1;
        }
    }
    assert_eq!(compared, ends.len(), "one live estimate per offline window");
    // One round trip: the wake comes and goes twice, so at least two passes (the untrained
    // net's x̂ may add an in-range turnaround), and the status counts what was published.
    assert!(passes >= 2, "passes seen live: {passes}");
    assert_eq!(
        engine.counters.passes,
        u64::from(passes),
        "and counted on the status"
    );
    assert_eq!(engine.counters.invalid_samples, 1, "the faulty reading");
}
