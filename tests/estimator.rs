//! The estimator service end to end over loopback zenoh: two simulated edges at once, the shipped
//! model, estimates per robot; a sequence gap restarts that robot's window; a malformed payload is
//! counted and dropped; the edges' liveliness tokens announce their robots, a reserved id's is
//! refused.

use std::time::Duration;

use wakeline_common::Shutdown;
use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self as edge, EdgeConfig};
use wakeline_estimator::service::{self as estimator, EstimatorConfig};
use wakeline_model::cpu;
use wakeline_model::modelfile;
use wakeline_schema::{Estimate, PressureSample, RobotId, StateEstimate};
use wakeline_testbed::{FaultPlan, TestbedParams};
use wakeline_tests::{
    an_estimate, connector, listener, port, stop_service, wait_alive, wait_until, Collector,
};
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
    let flag = Shutdown::new();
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

    // Edge tokens: one of a robot that never sends (its keys declared, the robot not tracked),
    // one under a reserved id (refused and counted).
    let mut tokens = Vec::new();
    for key in ["wakeline/eghost/alive/edge", "wakeline/models/alive/edge"] {
        tokens.push(client.liveliness().declare_token(key).await.expect("token"));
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
            Shutdown::new()
        ),
        edge::run(
            EdgeConfig::new(b.clone(), link(2, &format!("{gap_at}:corrupt"))),
            &edge_b,
            Shutdown::new()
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
    drop(tokens);
    let (ea, eb) = (est_a.take(), est_b.take());
    assert!(
        !ea.is_empty() && !eb.is_empty(),
        "both robots: {} and {}",
        ea.len(),
        eb.len()
    );
    assert_eq!(report.robots, 2, "an announced robot is not tracked");
    assert_eq!(
        (report.robots_announced, report.announcements_refused),
        (3, 1),
        "the two edges and the ghost announced, the reserved id refused"
    );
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
    wakeline_tests::synthetic_pressure(seq, bad)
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
    let flag = Shutdown::new();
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

/// A trial recorded by storage, fed as its stored bytes to the live engine (one delivery at a
/// time, in batches of 25) and to the trainer's offline scorer (the MCAP file read back as a
/// trial, its dataset, `passes::replay` and the scorer's chain), gets the same estimates at
/// every window: the single-window network outputs (the same input stage and normalisation),
/// the fused estimate, x̂'s reliability and the per-pass estimate (index, seconds, span, speed,
/// class and direction probabilities, x̂ with the pass's context), which is what a user reads and
/// what the headline figures score.
#[test]
fn live_and_offline_say_the_same_of_a_recorded_trial_at_every_window() {
    use wakeline_estimate::FusionConfig;
    use wakeline_estimator::engine::{Delivery, Engine};
    use wakeline_storage::record::Recorder;
    use wakeline_trainer::data::dataset::Dataset;
    use wakeline_trainer::score::passes::{replay, scorer_track};

    let dev = cpu();
    let model = modelfile::shipped(&dev).expect("the shipped model loads");
    let sl = model.cfg().sl;
    let mut params = short_trial();
    params.trial.still_water_s = 5.0;
    params.trial.repetitions = 2;
    params.trial.speed_mm_min = 600.0;
    let mut sim = wakeline_trainer::Trial::simulate(&params, 7_310_033).expect("simulates");
    // One faulty reading in the middle of the trial: the window restarts after it, the fuser and
    // the per-pass stage carry on, live and offline alike.
    let mid = sim.pressure.len() / 2;
    sim.pressure[mid].sensors[1].fault = wakeline_schema::fault::RAW_RANGE;

    // Recorded as the storage service records what it receives.
    let dir = std::env::temp_dir().join(format!("wakeline-same-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let robot = RobotId::new("same").expect("id");
    let mut rec = Recorder::new(&dir);
    for (t, key, enc, payload) in &sim.wire_messages(&robot) {
        rec.record(key, enc, payload, *t);
    }
    rec.finish_all();
    let file = rec
        .take_finished()
        .into_iter()
        .find(|e| e.is_trial)
        .map(|e| dir.join(e.file))
        .expect("a trial file");
    let bytes = std::fs::read(&file).expect("reads the file");
    let _ = std::fs::remove_dir_all(&dir);

    // Offline: the trainer's scorer on the file.
    let trial = wakeline_trainer::Trial::from_mcap("recorded", &bytes).expect("reads back");
    let recorded = trial.pressure.len();
    let ds = Dataset::with_input(
        &[trial],
        model.header.labels.clone(),
        sl,
        model.meta.input.clone(),
    )
    .expect("dataset");
    let r = replay(&model.net, &ds, &model.norm, model.cfg(), &[0], 1)
        .pop()
        .expect("one replay");
    let mut track = scorer_track(&ds, &FusionConfig::default(), &model.meta.pass, 1);
    let steps: Vec<_> = r.steps(&mut track).collect();
    let s = &ds.series[0];
    let by_seq: std::collections::HashMap<u64, usize> = r
        .end
        .iter()
        .enumerate()
        .map(|(k, &e)| (s.seq[e], k))
        .collect();

    // Live: the file's pressure messages as zenoh deliveries.
    let deliveries: Vec<Delivery> = wakeline_storage::read::messages(&bytes)
        .expect("messages")
        .into_iter()
        .filter(|m| m.topic == robot.pressure())
        .map(|m| {
            let (payload, encoding) = m.wire().expect("the stored wire bytes");
            Delivery {
                key: m.topic,
                encoding,
                payload,
                received: std::time::Instant::now(),
            }
        })
        .collect();
    // Both sides read the same samples: the trial file's (the simulated trial's, but for any
    // sample storage put outside the trial's Start–Stop span).
    assert_eq!(deliveries.len(), recorded);
    assert!(deliveries.len() + 2 >= sim.pressure.len());
    let mut engine = Engine::new(
        modelfile::shipped(&dev).expect("loads"),
        FusionConfig::default(),
        dev,
    );
    let (mut compared, mut passes, mut reliable) = (0usize, 0u32, 0usize);
    for chunk in deliveries.chunks(25) {
        for (_, e) in engine.process(chunk) {
            let k = by_seq[&e.seq];
            let (p, st) = (&r.pred[k], &steps[k]);
            agree(
                "single-window",
                e.seq,
                (p.x_norm, &p.speed_probs, &p.direction_probs),
                &e.single,
            );
            assert_eq!(e.fused, st.fused, "seq {}: the fused estimate", e.seq);
            assert_eq!(e.pass, st.pass, "seq {}: the per-pass estimate", e.seq);
            assert_eq!(e.x_reliable, st.x_reliable, "seq {}: x̂ reliable", e.seq);
            passes = passes.max(e.pass.index);
            reliable += usize::from(e.x_reliable);
            compared += 1;
        }
    }
    assert_eq!(
        compared,
        r.end.len(),
        "one live estimate per offline window"
    );
    // Two round trips: four passes, each with a speed.
    assert!(passes >= 4, "passes seen live: {passes}");
    assert!(reliable > 0);
    assert_eq!(
        engine.counters.passes,
        u64::from(passes),
        "and counted on the status"
    );
    assert_eq!(engine.counters.invalid_samples, 1, "the faulty reading");
}

/// What the estimates of one robot's trial said, against the simulator's truth (the labels the
/// trainer derives from the laser and the trial's events, which the estimator never sees).
#[derive(Debug, Default, Clone, Copy)]
struct Truthful {
    /// Labelled windows estimated, and of them: fused direction right, fused speed right.
    windows: usize,
    fused_dir: usize,
    fused_speed: usize,
    /// Sum of squared errors of the single-window x̂ (normalised).
    x_se: f64,
    /// True passes, and at the last labelled window of each: the per-pass speed class right,
    /// the per-pass direction right.
    passes: usize,
    pass_speed: usize,
    pass_dir: usize,
}

impl Truthful {
    fn add(&mut self, o: Truthful) {
        self.windows += o.windows;
        self.fused_dir += o.fused_dir;
        self.fused_speed += o.fused_speed;
        self.x_se += o.x_se;
        self.passes += o.passes;
        self.pass_speed += o.pass_speed;
        self.pass_dir += o.pass_dir;
    }

    /// The floors a model that carries the wake's information meets: every one is far above
    /// what a model blind to it gets (direction 0.5, speed 0.2 by chance). `Err` names the
    /// floors missed.
    fn meets_floors(&self) -> Result<(), String> {
        let frac = |k: usize, n: usize| k as f64 / n.max(1) as f64;
        let rmse = (self.x_se / self.windows.max(1) as f64).sqrt();
        let checks = [
            (
                "fused direction",
                frac(self.fused_dir, self.windows),
                0.8,
                true,
            ),
            (
                "fused speed",
                frac(self.fused_speed, self.windows),
                0.5,
                true,
            ),
            (
                "per-pass speed at the pass's end",
                frac(self.pass_speed, self.passes),
                0.6,
                true,
            ),
            (
                "per-pass direction at the pass's end",
                frac(self.pass_dir, self.passes),
                0.8,
                true,
            ),
            ("single-window x̂ RMSE", rmse, 0.35, false),
        ];
        let missed: Vec<String> = checks
            .iter()
            .filter(|(_, v, floor, above)| if *above { v < floor } else { v > floor })
            .map(|(what, v, floor, _)| format!("{what} {v:.3} (floor {floor})"))
            .collect();
        if missed.is_empty() {
            Ok(())
        } else {
            Err(missed.join(", "))
        }
    }
}

/// Scores the estimates of one series' windows (by the sequence number of their last sample:
/// single-window x̂, fused, per-pass) against its labels.
fn score_against_truth(
    s: &wakeline_trainer::data::dataset::Series,
    est: &std::collections::HashMap<u64, (f32, StateEstimate, wakeline_schema::PassEstimate)>,
) -> Truthful {
    use wakeline_schema::argmax;
    let mut t = Truthful::default();
    let mut last_of_pass: std::collections::BTreeMap<u32, (u8, u8, u64)> = Default::default();
    for (i, l) in s.labels.iter().enumerate() {
        let Some(l) = l else { continue };
        let Some((x, fused, _)) = est.get(&s.seq[i]) else {
            continue;
        };
        t.windows += 1;
        t.fused_dir += usize::from(argmax(&fused.direction_probs) == usize::from(l.dir));
        t.fused_speed += usize::from(argmax(&fused.speed_probs) == usize::from(l.speed));
        t.x_se += f64::from(x - l.x_norm).powi(2);
        last_of_pass.insert(l.pass, (l.speed, l.dir, s.seq[i]));
    }
    for (speed, dir, seq) in last_of_pass.into_values() {
        let pass = &est[&seq].2;
        t.passes += 1;
        t.pass_speed += usize::from(pass.speed_class() == Some(usize::from(speed)));
        t.pass_dir += usize::from(argmax(&pass.direction_probs) == usize::from(dir));
    }
    t
}

/// The live estimator over zenoh, scored against the simulator's truth on two fixed-seed trials
/// (two robots, 400 and 800 mm/min, two round trips each): it meets floors on the fused
/// direction and speed, the per-pass speed and direction at the end of each pass and x̂. Two
/// controls, the same estimates with the network's outputs replaced and run through the same
/// chain, fail them: a constant model (the mean output over both trials) and a shuffled one (each
/// robot's outputs in a seeded random order): the floors need what the wake carries.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_estimator_meets_floors_against_the_simulators_truth() {
    use std::collections::HashMap;
    use wakeline_estimate::{FusionConfig, Prediction, Track};
    use wakeline_schema::{PassEstimate, RangeSample, TrialEvent};
    use wakeline_trainer::data::dataset::Dataset;

    let port = port(16);
    let est_session = listener(port).await;
    let edge_session = connector(port).await;
    let client = connector(port).await;
    let model = modelfile::shipped(&cpu()).expect("the shipped model loads");
    let (sl, labels) = (model.cfg().sl, model.header.labels.clone());
    let (input, pass_cfg) = (model.meta.input.clone(), model.meta.pass.clone());
    let robots = [
        (RobotId::new("slow").expect("id"), 400.0, 7_310_035u64),
        (RobotId::new("fast").expect("id"), 800.0, 7_310_036u64),
    ];
    let mut collect = Vec::new();
    for (r, _, _) in &robots {
        collect.push((
            Collector::<Estimate>::new(&client, &r.estimate()).await,
            Collector::<PressureSample>::new(&client, &r.pressure()).await,
            Collector::<RangeSample>::new(&client, &r.range()).await,
            Collector::<TrialEvent>::new(&client, &r.trial()).await,
        ));
    }
    let flag = Shutdown::new();
    let task = {
        let (s, f) = (est_session.clone(), flag.clone());
        let cfg = EstimatorConfig::new(RobotId::new("est-truth").expect("id"));
        tokio::spawn(async move { estimator::run(cfg, model, cpu(), &s, f).await })
    };
    for s in [&edge_session, &client] {
        wait_alive(
            s,
            "wakeline/est-truth/alive/estimator",
            Duration::from_secs(60),
        )
        .await;
    }
    let link = |speed: f64, seed: u64| {
        let mut p = short_trial();
        p.trial.repetitions = 2;
        p.trial.speed_mm_min = speed;
        LinkSpec::Simulated {
            params: Box::new(p),
            seed,
            faults: FaultPlan::default(),
            rate: 25.0,
        }
    };
    let run = |i: usize| {
        let (r, speed, seed) = &robots[i];
        edge::run(
            EdgeConfig::new(r.clone(), link(*speed, *seed)),
            &edge_session,
            Shutdown::new(),
        )
    };
    let (ra, rb) = tokio::join!(run(0), run(1));
    let reports = [ra.expect("edge slow"), rb.expect("edge fast")];
    for ((est, pres, _, _), rep) in collect.iter().zip(&reports) {
        assert!(
            wait_until(Duration::from_secs(30), || {
                let last = pres.items.lock().expect("lock").last().map(|p| p.seq);
                pres.len() as u64 == rep.acq.samples
                    && est.items.lock().expect("lock").last().map(|e| e.seq) >= last
            })
            .await,
            "every sample and the estimate of the last"
        );
    }
    stop_service(&flag, task, "estimator").await;

    // The truth: each robot's trial as the trainer labels it, with the model's input stage.
    let mut trials = Vec::new();
    let mut live = Vec::new();
    for (i, (est, pres, range, events)) in collect.iter().enumerate() {
        trials.push(
            wakeline_trainer::Trial::from_messages(
                robots[i].0.as_str().to_owned(),
                pres.take(),
                range.take(),
                events.take(),
            )
            .expect("a trial"),
        );
        live.push(est.take());
    }
    let ds = Dataset::with_input(&trials, labels.clone(), sl, input).expect("dataset");
    type Said = HashMap<u64, (f32, StateEstimate, PassEstimate)>;
    let mut total = Truthful::default();
    for (k, es) in live.iter().enumerate() {
        let said: Said = es
            .iter()
            .map(|e| (e.seq, (e.single.x_norm, e.fused.clone(), e.pass.clone())))
            .collect();
        let t = score_against_truth(&ds.series[k], &said);
        eprintln!("{}: {t:?}", robots[k].0.as_str());
        assert!(t.passes >= 4, "two round trips: {t:?}");
        total.add(t);
    }
    eprintln!("live: {total:?}");
    total
        .meets_floors()
        .unwrap_or_else(|e| panic!("the live estimator misses floors: {e}"));

    // The controls: other outputs through the same chain (a track per robot, as the estimator).
    let control = |preds: &dyn Fn(usize, &[Estimate]) -> Vec<Prediction>| {
        let mut total = Truthful::default();
        for (k, es) in live.iter().enumerate() {
            let s = &ds.series[k];
            let at: HashMap<u64, usize> = s.seq.iter().enumerate().map(|(i, &q)| (q, i)).collect();
            let mut track = Track::new(
                FusionConfig::default(),
                pass_cfg.clone(),
                &labels,
                Track::looks(sl, 1),
            );
            let mut said = Said::new();
            let mut prev: Option<usize> = None;
            for (e, p) in es.iter().zip(preds(k, es)) {
                let i = at[&e.seq];
                if prev.is_some_and(|a| !s.continuous(a, i)) {
                    track.reset();
                }
                prev = Some(i);
                let step = track.update(s.device_s[i], &p, s.wake[i]);
                said.insert(e.seq, (p.x_norm, step.fused, step.pass));
            }
            total.add(score_against_truth(s, &said));
        }
        total
    };
    let as_pred = |e: &Estimate| Prediction {
        x_norm: e.single.x_norm,
        speed_probs: e.single.speed_probs.clone(),
        direction_probs: e.single.direction_probs.clone(),
        in_range: None,
    };
    // Replayed unchanged, the chain gives the live figures (the control's machinery is sound).
    let same = control(&|_, es| es.iter().map(as_pred).collect());
    assert_eq!(format!("{same:?}"), format!("{total:?}"));
    let all: Vec<Prediction> = live.iter().flatten().map(as_pred).collect();
    let n = all.len() as f32;
    let mean = |f: &dyn Fn(&Prediction) -> &[f32], len: usize| -> Vec<f32> {
        (0..len)
            .map(|j| all.iter().map(|p| f(p)[j]).sum::<f32>() / n)
            .collect()
    };
    let constant = Prediction {
        x_norm: all.iter().map(|p| p.x_norm).sum::<f32>() / n,
        speed_probs: mean(&|p| &p.speed_probs, labels.speed_classes_mm_min.len()),
        direction_probs: mean(&|p| &p.direction_probs, labels.direction_classes.len()),
        in_range: None,
    };
    let constant_score = control(&|_, es| vec![constant.clone(); es.len()]);
    eprintln!("constant: {constant_score:?}");
    assert!(
        constant_score.meets_floors().is_err(),
        "a constant model meets the floors"
    );
    let shuffled_score = control(&|k, es| {
        let mut p: Vec<Prediction> = es.iter().map(as_pred).collect();
        let mut rng = wakeline_rng::Rng::new(7_310_037 + k as u64);
        for i in (1..p.len()).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            p.swap(i, j);
        }
        p
    });
    eprintln!("shuffled: {shuffled_score:?}");
    assert!(
        shuffled_score.meets_floors().is_err(),
        "a shuffled model meets the floors"
    );
}

/// The first robot gets its declared estimate key; the second, past a table of one, gets none,
/// and its estimate put by name arrives all the same, each on its own robot's key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_past_the_bound_is_put_by_name_and_still_arrives() {
    use wakeline_estimator::routes::{self, RobotKeys};
    let session = listener(port(13)).await;
    let (tx, rx) = std::sync::mpsc::channel();
    let _sub = session
        .declare_subscriber("wakeline/*/estimate")
        .callback(move |s| {
            let est = wakeline_schema::decode::<Estimate>(&s.payload().to_bytes()).ok();
            let _ = tx.send((s.key_expr().as_str().to_owned(), est.map(|e| e.robot)));
        })
        .await
        .expect("subscribe");
    let mut keys = RobotKeys::new(1);
    let (a, b) = (
        RobotId::new("a").expect("id"),
        RobotId::new("b").expect("id"),
    );
    let (ka, _) = keys.declare(&session, &a, &a.pressure());
    let (kb, _) = keys.declare(&session, &b, &b.pressure());
    let ka = ka.expect("the first robot's estimate key is declared");
    assert_eq!(ka.as_str(), "wakeline/a/estimate");
    assert!(
        kb.is_none(),
        "a table of one has no room for the second robot"
    );
    let kb = routes::by_name(&b).expect("a valid key");
    let enc = wakeline_common::encoding::<Estimate>();
    routes::put(&session, &ka, &enc, &an_estimate("a")).expect("put a");
    routes::put(&session, &kb, &enc, &an_estimate("b")).expect("put b");
    let mut got: Vec<_> = (0..2)
        .map(|_| {
            rx.recv_timeout(Duration::from_secs(5))
                .expect("an estimate arrives")
        })
        .collect();
    got.sort();
    assert_eq!(
        got,
        vec![
            ("wakeline/a/estimate".to_owned(), Some("a".to_owned())),
            ("wakeline/b/estimate".to_owned(), Some("b".to_owned())),
        ]
    );
    let _ = session.close().await;
}
