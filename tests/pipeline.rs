//! testbed → pty → edge → zenoh → subscriber, over loopback with explicit endpoints and no
//! scouting, clean and with faults.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use wakeline_common::Shutdown;
use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self, EdgeConfig, EdgeReport};
use wakeline_schema::{
    PressureSample, RangeSample, RobotId, ServiceStatus, TrialConfig, TrialEvent, TrialEventKind,
    TrialSource,
};
use wakeline_testbed::pty::{self, ServeOptions, ServeReport};
use wakeline_testbed::{emulator, FaultPlan, TestbedParams};
use wakeline_tests::*;

fn short_trial() -> TestbedParams {
    let mut p = TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.still_water_s = 2.0;
    p.trial.spinup_s = 1.0;
    p.trial.speed_mm_min = 800.0;
    // Exercise both wrap-arounds within the trial.
    p.sensors.counter_at_boot = 65_000;
    p.sensors.micros_at_boot = u32::MAX - 20_000_000;
    p
}

fn link_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("wakeline-test-{name}-{}", std::process::id()))
}

struct Run {
    serve: ServeReport,
    edge: EdgeReport,
    pressure: Vec<PressureSample>,
    range: Vec<RangeSample>,
    trial: Vec<TrialEvent>,
    status: Vec<ServiceStatus>,
    /// Liveliness of the edge's token: (appeared, withdrawn).
    alive: (u32, u32),
}

async fn run_pipeline(
    name: &str,
    port: u16,
    faults: &str,
    opts: impl FnOnce(&mut ServeOptions),
) -> Run {
    let link = link_path(name);
    let robot = RobotId::new(name).expect("robot id");
    let edge_session = listener(port).await;
    let sub_session = connector(port).await;
    let pressure = Collector::<PressureSample>::new(&sub_session, &robot.pressure()).await;
    let range = Collector::<RangeSample>::new(&sub_session, &robot.range()).await;
    let trial = Collector::<TrialEvent>::new(&sub_session, &robot.trial()).await;
    let status =
        Collector::<ServiceStatus>::new(&sub_session, &robot.status("edge").expect("key")).await;
    let alive = Arc::new(std::sync::Mutex::new((0u32, 0u32)));
    let alive_c = alive.clone();
    let _alive_sub = sub_session
        .liveliness()
        .declare_subscriber(robot.alive("edge").expect("key"))
        .history(true)
        .callback(move |s| {
            let mut a = alive_c.lock().expect("lock");
            match s.kind() {
                zenoh::sample::SampleKind::Put => a.0 += 1,
                zenoh::sample::SampleKind::Delete => a.1 += 1,
            }
        })
        .await
        .expect("liveliness subscriber");

    let emu =
        emulator(short_trial(), 42, FaultPlan::parse(faults).expect("plan")).expect("emulator");
    let mut so = ServeOptions {
        link: link.clone(),
        speed: 10.0,
        start_delay: Duration::from_millis(400),
        unplug: None,
        reset_at: None,
        record: true,
        linger: Duration::ZERO,
    };
    opts(&mut so);
    let server = std::thread::spawn(move || pty::serve(emu, &so, &|| false).expect("serve"));
    // The edge opens the pty link once the emulator created it.
    assert!(
        wait_until(Duration::from_secs(5), || link.exists()).await,
        "pty link appeared"
    );
    let mut cfg = EdgeConfig::new(
        robot,
        LinkSpec::Serial {
            path: link.clone(),
            baud: 115_200,
        },
    );
    cfg.wait_for_port = true;
    cfg.status_interval = Duration::from_millis(200);
    let shutdown = Shutdown::new();
    let edge = {
        let shutdown = shutdown.clone();
        let s = edge_session.clone();
        tokio::spawn(async move { service::run(cfg, &s, shutdown).await })
    };
    let serve = tokio::time::timeout(
        Duration::from_secs(60),
        tokio::task::spawn_blocking(move || server.join()),
    )
    .await
    .expect("trial finished in time")
    .expect("join")
    .expect("server thread");
    // Let the edge drain the pty and zenoh deliver.
    let expected = serve.samples_sent as usize;
    wait_until(Duration::from_secs(30), || {
        pressure.len() >= expected && range.len() >= expected
    })
    .await;
    let edge = stop_service(&shutdown, edge, "edge").await;
    wait_until(Duration::from_secs(5), || alive.lock().expect("lock").1 > 0).await;
    // The final status and the token's withdrawal travel apart: wait for the status too.
    wait_until(Duration::from_secs(5), || {
        status.count(|s| s.state == "stopped") > 0
    })
    .await;
    let alive = *alive.lock().expect("lock");
    let run = Run {
        serve,
        edge,
        pressure: pressure.take(),
        range: range.take(),
        trial: trial.take(),
        status: status.take(),
        alive,
    };
    assert_eq!(*pressure.malformed.lock().expect("lock"), 0);
    let _ = sub_session.close().await;
    let _ = edge_session.close().await;
    run
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_frame_arrives_in_order_with_the_simulated_values() {
    let r = run_pipeline("clean", port(0), "", |_| {}).await;
    let sent: Vec<_> = r
        .serve
        .samples
        .iter()
        .zip(&r.serve.on_wire)
        .filter(|(_, w)| **w)
        .map(|(s, _)| s)
        .collect();
    assert!(sent.len() > 2500, "a whole trial: {} samples", sent.len());
    assert_eq!(r.serve.samples_dropped, 0);
    assert_eq!(r.pressure.len(), sent.len(), "every frame delivered");
    assert_eq!(r.range.len(), sent.len());
    for (k, (s, p)) in sent.iter().zip(&r.pressure).enumerate() {
        assert_eq!(p.seq, r.pressure[0].seq + k as u64, "in order, no gaps");
        for (i, reading) in p.sensors.iter().enumerate() {
            let err = (f64::from(reading.pressure_pa) - s.truth.pressure_pa[i]).abs();
            assert!(
                err <= 1.0,
                "sample {k} sensor {i}: {} Pa vs true {:.2} Pa",
                reading.pressure_pa,
                s.truth.pressure_pa[i]
            );
        }
    }
    for (s, x) in sent.iter().zip(&r.range) {
        // One 10-bit ADC step is 0.39 mm; rounding is within half of it.
        assert!(
            (f64::from(x.range_mm) - s.truth.range_mm).abs() <= 0.2 + 1e-3,
            "{} vs {}",
            x.range_mm,
            s.truth.range_mm
        );
    }
    // micros wrapped (started 20 s before 2^32) and the counter wrapped (65000 + >536): device time
    // stays monotonic.
    assert!(r.pressure.last().expect("samples").device_time_us > u64::from(u32::MAX));
    assert!(r
        .pressure
        .windows(2)
        .all(|w| w[1].device_time_us > w[0].device_time_us));
    assert!(r
        .pressure
        .windows(2)
        .all(|w| w[1].host_time_ns >= w[0].host_time_ns));
    // Trial events: start, propeller on, 2 passes (start+end), stop, all of one trial.
    assert_eq!(r.trial.len(), 7, "{:?}", r.trial);
    assert!(matches!(r.trial[0].kind, TrialEventKind::Start));
    assert!(matches!(
        r.trial[6].kind,
        TrialEventKind::Stop {
            completed: true,
            ..
        }
    ));
    assert!(r
        .trial
        .iter()
        .all(|e| e.trial_id == r.trial[0].trial_id && e.config.speed_mm_min == 800.0));
    // Debiased still water is near zero; the wake is there during the passes.
    let still = &r.pressure[10..90];
    let mean_abs = still
        .iter()
        .map(|p| p.sensors[1].debiased_pa.abs())
        .sum::<f32>()
        / still.len() as f32;
    assert!(mean_abs < 6.0, "still water debiased mean |p| = {mean_abs}");
    let peak = r
        .pressure
        .iter()
        .map(|p| p.sensors[1].debiased_pa)
        .fold(f32::MIN, f32::max);
    assert!(peak > 100.0, "wake peak {peak} Pa");
    assert_eq!(r.edge.frames.corrupt(), 0);
    assert_eq!(r.edge.acq.lost_frames, 0);
    let last = r.status.last().expect("status published");
    assert_eq!(last.counter("samples"), Some(sent.len() as u64));
    assert_eq!(last.state, "stopped");
    assert_eq!(
        r.alive,
        (1, 1),
        "liveliness token declared while running, withdrawn at stop"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrupt_bytes_reset_and_unplug_are_survived_and_counted() {
    let faults = "300:corrupt,600:truncate,900:noise,1200:corrupt";
    let r = run_pipeline("faults", port(1), faults, |o| {
        o.reset_at = Some(30.0);
        o.unplug = Some((45.0, 5.0));
    })
    .await;
    let e = &r.edge;
    // What the wire carried intact, in order.
    let intact: Vec<_> = r
        .serve
        .samples
        .iter()
        .zip(&r.serve.on_wire)
        .filter(|(s, w)| **w && s.intact)
        .map(|(s, _)| s)
        .collect();
    let destroyed = r.serve.samples.iter().filter(|s| !s.intact).count();
    assert_eq!(
        destroyed, 4,
        "corrupt + truncated (with the frame it swallowed) + corrupt"
    );
    assert!(
        r.serve.samples_dropped > 0,
        "frames were generated while unplugged"
    );
    // Every delivered sample is one of the intact ones, in order, with its true values.
    let mut j = 0;
    let mut missing_at = Vec::new();
    for p in &r.pressure {
        while j < intact.len()
            && (f64::from(p.sensors[0].pressure_pa) - intact[j].truth.pressure_pa[0]).abs() > 1.0
        {
            missing_at.push(intact[j].truth.t_s);
            j += 1;
        }
        assert!(
            j < intact.len(),
            "delivered a sample that was never sent intact"
        );
        for (i, reading) in p.sensors.iter().enumerate() {
            assert!((f64::from(reading.pressure_pa) - intact[j].truth.pressure_pa[i]).abs() <= 1.0);
        }
        j += 1;
    }
    missing_at.extend(intact[j..].iter().map(|s| s.truth.t_s));
    // Only bytes in flight when the cable was pulled may be lost beyond the injected faults: the
    // intact samples just before the unplug (at 45 s), a contiguous run ending there. How many
    // depends on how far the edge's reads lagged (the machine's load), bounded by what a pty
    // holds (Linux caps a tty's buffer at 64 KiB; a sample frame is at least 29 bytes), not by
    // the wall clock.
    let before_unplug: Vec<f64> = intact
        .iter()
        .map(|s| s.truth.t_s)
        .filter(|t| *t < 45.0)
        .collect();
    assert!(
        missing_at.len() <= before_unplug.len()
            && missing_at[..] == before_unplug[before_unplug.len() - missing_at.len()..],
        "lost intact samples other than the last ones before the unplug: {missing_at:?}"
    );
    assert!(
        missing_at.len() <= 65_536 / 29,
        "{} intact samples lost at the unplug",
        missing_at.len()
    );
    // Counted: corrupt chunks (≥ 3 CRC/COBS/length failures + the noise), the reset and the replug
    // reset (a USB re-plug resets the board), the reconnect, and loss as counter gaps.
    assert!(e.frames.corrupt() >= 4, "{:?}", e.frames);
    assert_eq!(e.acq.resets, 2, "{:?}", e.acq);
    assert_eq!(e.acq.reconnects, 1, "{:?}", e.acq);
    assert!(e.acq.lost_frames >= 4, "{:?}", e.acq);
    assert!(e.acq.epoch >= 2);
    // The still-water baseline survives the reset and the reconnect (both happen with the wake
    // running): every delivered sample is debiased against the same still-water mean.
    let still: Vec<&PressureSample> = r
        .pressure
        .iter()
        .zip(&intact)
        .filter(|(_, s)| s.truth.t_s < 2.0)
        .map(|(p, _)| p)
        .collect();
    for i in 0..3 {
        let base = still
            .iter()
            .map(|p| f64::from(p.sensors[i].pressure_pa))
            .sum::<f64>()
            / still.len() as f64;
        for p in r.pressure.iter().filter(|p| p.baseline_ready) {
            let want = f64::from(p.sensors[i].pressure_pa) - base;
            assert!(
                (f64::from(p.sensors[i].debiased_pa) - want).abs() < 0.01,
                "epoch {} seq {}: debiased {} vs {want}",
                p.epoch,
                p.seq,
                p.sensors[i].debiased_pa
            );
        }
    }
    // seq never goes backwards and epochs mark the discontinuities.
    assert!(r
        .pressure
        .windows(2)
        .all(|w| w[1].seq > w[0].seq && w[1].epoch >= w[0].epoch));
    assert_eq!(r.pressure.last().map(|p| p.epoch), Some(e.acq.epoch));
    // The trial still completed.
    assert!(r.trial.iter().any(|t| matches!(
        t.kind,
        TrialEventKind::Stop {
            completed: true,
            ..
        }
    )));
    let last = r.status.last().expect("status");
    assert_eq!(last.counter("reconnects"), Some(1));
    assert_eq!(last.counter("resets"), Some(2));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn trial_events_from_the_controller_drive_the_baseline() {
    // The real firmware relays no trial markers: the trial controller publishes them instead.
    let port = port(2);
    let edge_session = listener(port).await;
    let controller = connector(port).await;
    let robot = RobotId::new("ctl").expect("robot");
    let pressure = Collector::<PressureSample>::new(&controller, &robot.pressure()).await;
    let events = Collector::<TrialEvent>::new(&controller, &robot.trial()).await;
    let mut p = short_trial();
    p.firmware.relay_trial_markers = false;
    p.trial.still_water_s = 60.0; // still water for the whole test
    let link = LinkSpec::Simulated {
        params: Box::new(p),
        seed: 4,
        faults: FaultPlan::default(),
        rate: 20.0,
    };
    let mut cfg = EdgeConfig::new(robot.clone(), link);
    cfg.fallback_baseline_samples = 1_000_000; // only the controller's events may complete it
    let shutdown = Shutdown::new();
    let edge = {
        let (s, stop) = (edge_session.clone(), shutdown.clone());
        tokio::spawn(async move { service::run(cfg, &s, stop).await })
    };
    assert!(wait_until(Duration::from_secs(10), || pressure.len() >= 50).await);
    let config = TrialConfig {
        y_mm: 250.0,
        speed_mm_min: 600.0,
        repetitions: 1,
        x_limit_mm: 175.0,
        source: TrialSource::Operator,
    };
    let put = |kind| {
        let e = TrialEvent {
            trial_id: "ctl-1".into(),
            kind,
            device_time_us: 0,
            host_time_ns: 0,
            config: config.clone(),
        };
        controller
            .put(robot.trial(), wakeline_schema::encode(&e))
            .encoding(wakeline_common::encoding::<TrialEvent>())
            .congestion_control(zenoh::qos::CongestionControl::Block)
    };
    put(TrialEventKind::Start).await.expect("put start");
    let n_start = pressure.len();
    // Waits are on what happened (samples counted), never on the clock: a slow machine only
    // makes them longer.
    assert!(
        wait_until(Duration::from_secs(30), || pressure.len() >= n_start + 25).await,
        "still-water samples after the start"
    );
    put(TrialEventKind::PropellerOn)
        .await
        .expect("put propeller on");
    let n_on = pressure.len();
    assert!(
        wait_until(Duration::from_secs(30), || pressure
            .count(|s| s.baseline_ready)
            >= 50)
        .await,
        "samples debiased after propeller on"
    );
    let report = stop_service(&shutdown, edge, "edge").await;
    let samples = pressure.take();
    assert!(
        samples[..n_start].iter().all(|s| !s.baseline_ready),
        "no baseline before the trial starts"
    );
    // The baseline completes once and stays complete, and never before the PropellerOn: the
    // first n_on samples had arrived here before it was put, so the edge published them earlier.
    let first = samples
        .iter()
        .position(|s| s.baseline_ready)
        .expect("a ready sample");
    assert!(
        first >= n_on,
        "ready at sample {first}, before propeller on ({n_on})"
    );
    let ready: Vec<&PressureSample> = samples[first..].iter().collect();
    assert!(
        ready.len() >= 50 && ready.iter().all(|s| s.baseline_ready),
        "baseline frozen at propeller on"
    );
    // Still water debiased against still water: the mean is near zero.
    let mean = ready
        .iter()
        .map(|s| f64::from(s.sensors[1].debiased_pa))
        .sum::<f64>()
        / ready.len() as f64;
    assert!(mean.abs() < 5.0, "mean debiased still water {mean} Pa");
    // The edge used the events but did not echo them back.
    assert_eq!(events.take().len(), 2);
    assert_eq!(report.acq.trial_events, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trusting_edge_obeys_signed_trial_control_and_ignores_forgeries() {
    // Issue 14: one forged Start made the edge re-collect its baseline in the wake. With
    // --trust it obeys only fresh events signed by the controller's key, on this robot's key.
    use wakeline_trust::{trial_message, Signer, TrustSet, TRIAL_DOMAIN};
    let port = port(3);
    let edge_session = listener(port).await;
    let controller = connector(port).await;
    let robot = RobotId::new("trusting").expect("robot");
    let pressure = Collector::<PressureSample>::new(&controller, &robot.pressure()).await;
    let key = Signer::generate("controller").expect("key");
    let intruder = Signer::generate("intruder").expect("key");
    let mut p = short_trial();
    p.firmware.relay_trial_markers = false;
    p.trial.still_water_s = 60.0;
    let link = LinkSpec::Simulated {
        params: Box::new(p),
        seed: 5,
        faults: FaultPlan::default(),
        rate: 20.0,
    };
    let mut cfg = EdgeConfig::new(robot.clone(), link);
    cfg.fallback_baseline_samples = 1_000_000;
    cfg.trust = Some(TrustSet::of(&[&key]));
    let shutdown = Shutdown::new();
    let edge = {
        let (s, stop) = (edge_session.clone(), shutdown.clone());
        tokio::spawn(async move { service::run(cfg, &s, stop).await })
    };
    assert!(wait_until(Duration::from_secs(10), || pressure.len() >= 50).await);
    let event = |kind| {
        wakeline_schema::encode(&TrialEvent {
            trial_id: "trusting-1".into(),
            kind,
            device_time_us: 0,
            host_time_ns: wakeline_common::unix_ns(),
            config: TrialConfig {
                y_mm: 250.0,
                speed_mm_min: 600.0,
                repetitions: 1,
                x_limit_mm: 175.0,
                source: TrialSource::Operator,
            },
        })
    };
    let trial_key = robot.trial();
    let put = |payload: &[u8], attachment: Option<Vec<u8>>| {
        let mut b = controller
            .put(&trial_key, payload.to_vec())
            .encoding(wakeline_common::encoding::<TrialEvent>())
            .congestion_control(zenoh::qos::CongestionControl::Block);
        if let Some(a) = attachment {
            b = b.attachment(a);
        }
        b
    };
    let signed =
        |payload: &[u8]| Some(key.attachment(TRIAL_DOMAIN, &trial_message(&trial_key, payload)));
    let start = event(TrialEventKind::Start);
    put(&start, signed(&start)).await.expect("put");
    let n_start = pressure.len();
    assert!(
        wait_until(Duration::from_secs(30), || pressure.len() >= n_start + 25).await,
        "still-water samples after the start"
    );
    let on = event(TrialEventKind::PropellerOn);
    put(&on, signed(&on)).await.expect("put");
    assert!(
        wait_until(Duration::from_secs(30), || pressure
            .count(|s| s.baseline_ready)
            >= 50)
        .await,
        "the signed Start and PropellerOn were obeyed"
    );
    // Four forged Starts: unsigned, by an unknown key, the signed Start replayed, and a Start
    // signed for another robot's key.
    let forged = event(TrialEventKind::Start);
    put(&forged, None).await.expect("put");
    put(
        &forged,
        Some(intruder.attachment(TRIAL_DOMAIN, &trial_message(&trial_key, &forged))),
    )
    .await
    .expect("put");
    put(&start, signed(&start)).await.expect("put");
    put(
        &forged,
        Some(key.attachment(
            TRIAL_DOMAIN,
            &trial_message("wakeline/other/trial", &forged),
        )),
    )
    .await
    .expect("put");
    // A signed PassEnd after them (harmless): once later samples arrive, all were seen.
    let end = event(TrialEventKind::PassEnd { index: 0 });
    put(&end, signed(&end)).await.expect("put");
    let n = pressure.len();
    assert!(wait_until(Duration::from_secs(30), || pressure.len() >= n + 50).await);
    let report = stop_service(&shutdown, edge, "edge").await;
    let samples = pressure.take();
    let first = samples
        .iter()
        .position(|s| s.baseline_ready)
        .expect("a ready sample");
    assert!(
        samples[first..].iter().all(|s| s.baseline_ready),
        "a forged Start reset the baseline"
    );
    assert_eq!(
        report.acq.trial_events, 3,
        "Start, PropellerOn, PassEnd obeyed"
    );
    assert_eq!(report.acq.trial_events_refused, 4, "four forgeries refused");
    eprintln!(
        "trusting edge: {} events obeyed, {} refused, {} samples after the baseline all debiased",
        report.acq.trial_events,
        report.acq.trial_events_refused,
        samples.len() - first
    );
}
