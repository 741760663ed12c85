//! Formations over loopback zenoh: a three-robot column in closed loop (testbed column on ptys,
//! one edge per follower, the estimator with the shipped model, the formation service) keeps
//! each follower behind the robot ahead, judged on the simulator's truth; a link whose
//! estimates stop goes stale, its commands stop and resume without a jump; bad estimates and
//! bad commands are refused and counted.

use std::time::Duration;

use wakeline_common::Shutdown;
use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self as edge, EdgeConfig};
use wakeline_estimator::service::{self as estimator, EstimatorConfig};
use wakeline_formation::{ControlConfig, Formation, FormationConfig};
use wakeline_model::{cpu, modelfile};
use wakeline_schema::{
    encode, Estimate, FormationState, LateralCommand, LateralTarget, PassEstimate, RobotId,
    ServiceStatus, StateEstimate,
};
use wakeline_testbed::column::LeaderScript;
use wakeline_testbed::column_serve::{serve_column, ColumnConfig};
use wakeline_testbed::TestbedParams;
use wakeline_tests::{connector, listener, port, wait_alive, wait_until, Collector};
use zenoh::Wait;

fn ids(names: &[&str]) -> Vec<RobotId> {
    names.iter().map(|n| RobotId::new(n).expect("id")).collect()
}

/// The formation service for a column of `robots` on `session`, closed loop with the default
/// control; it stops when the returned signal is set.
fn spawn_formation(
    session: &zenoh::Session,
    name: &str,
    robots: &[RobotId],
) -> (
    Shutdown,
    tokio::task::JoinHandle<anyhow::Result<wakeline_formation::FormationReport>>,
) {
    let stop = Shutdown::new();
    let (s, shutdown) = (session.clone(), stop.clone());
    let formation = Formation::column(name, robots, 250.0).expect("column");
    let task = tokio::spawn(async move {
        wakeline_formation::run(
            FormationConfig {
                formation,
                control: ControlConfig::default(),
                closed_loop: true,
                follow_spec_key: false,
                delay_estimates: Default::default(),
            },
            &s,
            shutdown,
        )
        .await
    });
    (stop, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_three_robot_column_converges_in_closed_loop() {
    let port = port(14);
    let _hub = listener(port).await;
    let robots = ids(&["c3-lead", "c3-f1", "c3-f2"]);
    let dir = std::env::temp_dir().join(format!("wakeline-test-column-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("mkdir");
    let mut params = TestbedParams::default();
    params.trial.still_water_s = 3.0;
    params.trial.spinup_s = 2.0;
    let cfg = ColumnConfig {
        robots: robots.clone(),
        leaders: vec![],
        y_mm: vec![250.0, 250.0],
        params,
        seed: 3,
        script: LeaderScript::Sweep {
            amplitude_mm: 80.0,
            speeds_mm_min: vec![600.0],
            dwell_s: 1.0,
        },
        actuator: Default::default(),
        duration_s: 30.0,
        dir: dir.clone(),
        start_delay: Duration::from_millis(1500),
    };
    // The services, each on its own session, as separate processes would be.
    let est_session = connector(port).await;
    let model = modelfile::shipped(&cpu()).expect("the shipped model loads");
    let est_stop = Shutdown::new();
    let est_task = {
        let (s, f) = (est_session.clone(), est_stop.clone());
        tokio::spawn(async move {
            estimator::run(
                EstimatorConfig::new(RobotId::new("c3-est").expect("id")),
                model,
                cpu(),
                &s,
                f,
            )
            .await
        })
    };
    let fm_session = connector(port).await;
    let (fm_tx, fm_task) = spawn_formation(&fm_session, "c3", &robots);
    let watch = connector(port).await;
    let states = Collector::<FormationState>::new(&watch, "wakeline/formation/c3/state").await;
    let status = Collector::<ServiceStatus>::new(&watch, "wakeline/c3-f1/status/actuator").await;
    wait_alive(
        &watch,
        "wakeline/c3-est/alive/estimator",
        Duration::from_secs(60),
    )
    .await;

    let tb_session = connector(port).await;
    let stop_tb = Shutdown::new();
    let tb = {
        let (cfg, s, stop) = (cfg.clone(), tb_session.clone(), stop_tb.clone());
        std::thread::spawn(move || serve_column(&cfg, &s, &|| stop.is_set()))
    };
    // One edge per follower, on its pty.
    for r in &robots[1..] {
        let link = cfg.link(r);
        assert!(
            wait_until(Duration::from_secs(10), || link.exists()).await,
            "pty of {r}"
        );
    }
    let mut edges = Vec::new();
    for r in &robots[1..] {
        let s = connector(port).await;
        let mut ec = EdgeConfig::new(
            r.clone(),
            LinkSpec::Serial {
                path: cfg.link(r),
                baud: 115_200,
            },
        );
        ec.exit_at_end = true;
        let flag = Shutdown::new();
        let f2 = flag.clone();
        edges.push((
            flag,
            tokio::spawn(async move { edge::run(ec, &s, f2).await }),
        ));
    }

    // Bad commands on f1's key while the column runs: refused and counted, never obeyed. Sent
    // once f1 has accepted a command of the formation service (so a replayed sequence number is
    // out of order), whenever that is on this machine.
    assert!(
        wait_until(Duration::from_secs(60), || {
            status.count(|s| s.counter("cmd_accepted").is_some_and(|n| n > 0)) > 0
        })
        .await,
        "f1 accepted no command of the formation service"
    );
    let key = robots[1].cmd_lateral();
    let enc = wakeline_common::encoding::<LateralCommand>();
    let now = wakeline_common::unix_ns();
    let cmd = |robot: &str, seq: u64, t: u64, mm_s: f32| LateralCommand {
        robot: robot.into(),
        source: "c3".into(),
        seq,
        host_time_ns: t,
        based_on_ns: 0,
        horizon_ms: 300,
        target: LateralTarget::Velocity { mm_s },
    };
    for (payload, what) in [
        (vec![1u8, 2, 3], "junk"),
        (
            encode(&cmd("c3-f1", u64::MAX - 1, now - 2_000_000_000, 20.0)),
            "out of date",
        ),
        (
            encode(&cmd("c3-f2", u64::MAX - 1, now, 20.0)),
            "another robot's",
        ),
        (
            encode(&cmd("c3-f1", u64::MAX - 1, now, f32::INFINITY)),
            "infinite",
        ),
        (encode(&cmd("c3-f1", 0, now, 20.0)), "replayed (seq 0)"),
    ] {
        tb_session
            .put(&key, payload)
            .encoding(enc.clone())
            .wait()
            .unwrap_or_else(|e| panic!("put {what}: {e}"));
    }

    let report = tokio::task::spawn_blocking(move || tb.join())
        .await
        .expect("join")
        .expect("testbed thread")
        .expect("column ran");
    for (flag, task) in edges {
        flag.set();
        let _ = tokio::time::timeout(Duration::from_secs(10), task).await;
    }
    fm_tx.set();
    let fm = fm_task.await.expect("join").expect("formation service");
    est_stop.set();
    let _ = tokio::time::timeout(Duration::from_secs(10), est_task).await;

    // Judged on the simulator's truth, from 8 s after the leader starts (the estimator's
    // window and the loop's settling), against what standing still would have given.
    let settle = 8.0;
    let scores = report.scores(settle);
    let track = &report.track;
    let (i0, i1) = (
        ((report.move_start_s + settle) / track.dt()) as usize,
        (report.end_s / track.dt()) as usize,
    );
    let sweep: Vec<f64> = track.positions(0)[i0..i1.min(track.len())].to_vec();
    let still_rms = (sweep.iter().map(|x| x * x).sum::<f64>() / sweep.len() as f64).sqrt();
    eprintln!(
        "scores {scores:?}, leader RMS {still_rms:.1} mm, formation {:?}",
        fm.counters
    );
    assert!(still_rms > 35.0, "the leader swept ({still_rms:.1} mm RMS)");
    assert!(
        scores[0].rms_mm < 0.5 * still_rms,
        "f1 follows the leader: RMS {:.1} mm against {still_rms:.1} mm standing still",
        scores[0].rms_mm
    );
    assert!(
        scores[1].from_head_rms_mm < 0.6 * still_rms,
        "f2 follows the column: {:.1} mm from the head against {still_rms:.1} mm",
        scores[1].from_head_rms_mm
    );
    assert!(fm.counters["commands_sent"] > 500, "{:?}", fm.counters);
    // The state carried both links, fresh at the end.
    let last = states.take().pop().expect("states");
    assert_eq!(last.links.len(), 2);
    assert!(last.closed_loop);
    // The bad commands: each refused and counted on f1's actuator status and its report.
    let f1 = &report.followers[0];
    let counter = |name: &str| {
        f1.counters
            .iter()
            .find(|c| c.0 == name)
            .map(|c| c.1)
            .unwrap_or_else(|| panic!("counter {name}"))
    };
    assert_eq!(counter("cmd_refused_malformed"), 1);
    assert_eq!(counter("cmd_refused_stale"), 1);
    assert_eq!(counter("cmd_refused_wrong_robot"), 1);
    assert_eq!(counter("cmd_refused_invalid"), 1);
    assert_eq!(counter("cmd_refused_out_of_order"), 1);
    assert!(status.count(|s| s.counter("cmd_refused_malformed") == Some(1)) > 0);
    // The commands f1 applied were measured from the samples they rest on (the latency itself
    // is the formation run's figure, not a test's: this machine is shared).
    assert!(
        f1.sample_to_actuator_ms.len() > 100,
        "{} commands applied and measured",
        f1.sample_to_actuator_ms.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn estimate(robot: &str, seq: u64, x_mm: f32) -> Estimate {
    let st = StateEstimate {
        x_norm: x_mm / 120.0,
        x_mm,
        speed_probs: vec![0.2; 5],
        direction_probs: vec![0.5; 2],
    };
    Estimate {
        robot: robot.into(),
        epoch: 1,
        seq,
        host_time_ns: wakeline_common::unix_ns(),
        fused: st.clone(),
        single: st,
        pass: PassEstimate::unknown(5, 2),
        x_reliable: true,
        speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
        model_id: "test".into(),
        latency_us: 1000,
        node: "estimator".into(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_link_goes_stale_holds_and_resumes_and_bad_estimates_are_counted() {
    let port = port(15);
    let hub = listener(port).await;
    let robots = ids(&["sl-lead", "sl-f1"]);
    let (tx, task) = spawn_formation(&hub, "sl", &robots);
    let client = connector(port).await;
    let cmds = Collector::<LateralCommand>::new(&client, &robots[1].cmd_lateral()).await;
    let states = Collector::<FormationState>::new(&client, "wakeline/formation/sl/state").await;
    let status = Collector::<ServiceStatus>::new(&client, "wakeline/formation/sl/status").await;
    wait_alive(
        &client,
        "wakeline/formation/sl/alive",
        Duration::from_secs(20),
    )
    .await;
    let key = robots[1].estimate();
    let enc = wakeline_common::encoding::<Estimate>();
    let put = |e: &Estimate| {
        client
            .put(&key, encode(e))
            .encoding(enc.clone())
            .wait()
            .expect("put");
    };
    // Bad estimates first: junk, another robot's in this key, a non-finite x̂.
    client
        .put(&key, vec![9u8; 7])
        .encoding(enc.clone())
        .wait()
        .expect("put");
    put(&estimate("sl-other", 1, 5.0));
    put(&estimate("sl-f1", 1, f32::NAN));
    // The leader 30 mm to +x: 2 s of estimates at 50 Hz.
    let mut seq = 10;
    for _ in 0..100 {
        seq += 1;
        put(&estimate("sl-f1", seq, 30.0));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let before = cmds.take();
    assert!(before.len() > 10, "{} commands", before.len());
    let last = before.last().expect("a command");
    let LateralTarget::Velocity { mm_s } = last.target else {
        panic!("velocity")
    };
    assert!(mm_s > 5.0, "moves towards the leader: {mm_s}");
    assert!(before
        .iter()
        .all(|c| c.robot == "sl-f1" && c.horizon_ms == 300));
    assert!(before.windows(2).all(|w| w[1].seq > w[0].seq));
    // Silence: stale within a second, and no command after it went stale. Long enough for the
    // held robot to come to rest (20 mm/s at 20 mm/s² and the lag), so control resumes from rest.
    let silent_from = wakeline_common::unix_ns();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let stale_at = states
        .take()
        .into_iter()
        .find(|s| s.links[0].stale && s.host_time_ns > silent_from)
        .map(|s| s.host_time_ns)
        .expect("the link went stale");
    assert!(
        stale_at - silent_from < 1_000_000_000,
        "stale after {} ms",
        (stale_at - silent_from) / 1_000_000
    );
    let late: Vec<_> = cmds
        .take()
        .into_iter()
        .filter(|c| c.host_time_ns > stale_at)
        .collect();
    assert!(late.is_empty(), "{} commands while stale", late.len());
    // Estimates return: commands resume from rest, slewed, never a jump.
    for _ in 0..100 {
        seq += 1;
        put(&estimate("sl-f1", seq, 30.0));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let after = cmds.take();
    assert!(!after.is_empty(), "control resumed");
    let v: Vec<f32> = after
        .iter()
        .map(|c| match c.target {
            LateralTarget::Velocity { mm_s } => mm_s,
            LateralTarget::Position { .. } => f32::NAN,
        })
        .collect();
    let slew = ControlConfig::default().max_accel_mm_s2 / ControlConfig::default().rate_hz;
    // From rest: one slew step from the held robot's velocity (what remains of it is the lag's
    // tail, a few hundredths of a mm/s after 2 s).
    assert!(
        v[0].abs() <= slew as f32 * 1.1,
        "first command after resuming {}",
        v[0]
    );
    for w in v.windows(2) {
        assert!(
            (w[1] - w[0]).abs() <= slew as f32 * 1.01,
            "jump {} -> {}",
            w[0],
            w[1]
        );
    }
    tx.set();
    let report = task.await.expect("join").expect("formation service");
    let c = &report.counters;
    assert_eq!(c["estimates_refused_malformed"], 1, "{c:?}");
    assert_eq!(c["estimates_refused_mismatch"], 1, "{c:?}");
    assert_eq!(c["estimates_refused_invalid"], 1, "{c:?}");
    assert_eq!(c["estimates_used"], 200, "{c:?}");
    assert!(c["stale_events"] >= 1, "{c:?}");
    assert!(status.count(|s| s.counter("estimates_refused_malformed") == Some(1)) > 0);
}
