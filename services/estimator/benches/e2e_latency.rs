//! End-to-end latency and capacity of the estimator service on loopback zenoh: from a pressure
//! sample's publish to the receipt of its estimate, robots sampling at 50 Hz each (shipped
//! model, CPU, the fused engine).
//!
//!     cargo bench -p wakeline-estimator --bench e2e_latency -- [--every N]... [--robots N]...
//!         [--knee-step 50] [--secs 8] [--staggered] [--tokens] [--subscriber-declares]
//!         [--isa avx2] [--timeline]
//!
//! For each `--every` (default: 1 and 5) it runs the `--robots` loads (default 1, 100, 500,
//! 1000), then searches the knee: the most robots, in steps of `--knee-step`, for which every
//! due estimate arrives (one per robot every N samples) and p99 stays within 20 ms of the sample;
//! at the knee it prints where the estimator's time went (decode and windowing, inference,
//! fusion, publishing). Each load's line also splits the p99 between each robot's first two
//! estimates (its start-up: the first samples and estimates on new keys, whose routes zenoh
//! sets up) and the rest, and names the part spent in the estimator (from the sample's arrival
//! to its estimate being ready; the rest is zenoh's two hops and the queues between the
//! threads); "keeps up" judges them all. The samples are synthetic (the model's cost
//! does not depend on the values); three sessions (publisher, estimator, subscriber) run in this
//! process, connected over TCP on 127.0.0.1, so the publisher's and subscriber's work shares the
//! cores too. By default every robot samples at the same instant of each 20 ms tick, the worst
//! case for the estimator's queue; `--staggered` spreads them over ten slots of the tick, as
//! robots on their own clocks would sample. With `--tokens` each robot also holds the liveliness
//! token its edge service declares (`wakeline/<robot>/alive/edge`), as in a lab's fleet: every
//! peer's routing tables then hold a resource per robot, which a sample on an undeclared key is
//! matched against; with `--subscriber-declares` the subscriber's session declares each robot's
//! estimate key expression before the run, as a consumer that wants cached routes would.
//! `--isa avx2` holds the fused engine to its AVX2 path on a CPU with AVX-512
//! (`kernels::cap_isa`; the same bits, narrower vectors), for both in one session.
//! `--timeline` prints each load's p50 and p99 second by second of the run (by the sample's
//! send time), which tells a start-up's transient from a steady state that falls behind.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use wakeline_common::Shutdown;
use wakeline_common::ZenohArgs;
use wakeline_estimator::service::{self, EstimatorConfig};
use wakeline_model::cpu;
use wakeline_model::modelfile;
use wakeline_schema::{encode, Estimate, PressureSample, RobotId, SensorReading};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Estimates per robot counted as its start-up (its keys' first declarations and routes).
const STARTUP: u32 = 2;

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn sample(seq: u64, k: u64) -> PressureSample {
    PressureSample {
        seq,
        epoch: 0,
        device_time_us: seq * 20_000,
        host_time_ns: wakeline_common::unix_ns(),
        sensors: (0..3)
            .map(|c| SensorReading {
                d1: 0,
                d2: 0,
                temp_centi_c: 2000,
                pressure_pa: 101_000,
                debiased_pa: ((seq + k * 7 + c) as f32 * 0.21).sin() * 80.0,
                fault: 0,
            })
            .collect(),
        baseline_ready: true,
    }
}

struct Outcome {
    /// Estimates due (one per robot every `every` samples, at its phase, once its window is
    /// full).
    due: u64,
    received: u64,
    p50_ms: f64,
    p99_ms: f64,
    /// p99 of each robot's first `STARTUP` estimates, and of the rest.
    startup_p99_ms: f64,
    steady_p99_ms: f64,
    /// Of the latency, the part from the sample's arrival at the estimator to its estimate
    /// being ready (the estimate's `latency_us`): p50 and p99.
    inside_p50_ms: f64,
    inside_p99_ms: f64,
    report: Option<service::EstimatorReport>,
    /// Per second of the run, by the sample's send time: the latency's p50 and p99, ms.
    timeline: Vec<(f64, f64)>,
    /// The estimator's lifetime in this run, s.
    wall_s: f64,
}

impl Outcome {
    /// Every due estimate arrived, 99 % of them within 20 ms of their sample.
    fn keeps_up(&self) -> bool {
        self.received == self.due && self.p99_ms <= 20.0
    }
}

/// How the bench's fleet and subscriber behave (`--staggered`, `--tokens`,
/// `--subscriber-declares`), and what it prints (`--timeline`).
#[derive(Debug, Clone, Copy, Default)]
struct Opts {
    staggered: bool,
    timeline: bool,
    tokens: bool,
    subscriber_declares: bool,
}

/// Slots of a 20 ms tick over which `--staggered` spreads the robots' samples.
const SLOTS: usize = 10;

/// Publishes `robots` streams at 50 Hz for `secs`, after a warm-up of one window: every robot's
/// sample of a tick at the same instant, or with `staggered` robot k's in slot k mod `SLOTS` of
/// the tick (2 ms apart), as robots on their own clocks would sample; with `tokens`, each robot
/// holding its edge service's liveliness token; with `subscriber_declares`, the subscriber's
/// session declaring every robot's estimate key expression first.
async fn run(robots: usize, secs: f64, port: u16, every: u64, opts: Opts) -> Outcome {
    let Opts {
        staggered,
        tokens,
        subscriber_declares,
        ..
    } = opts;
    let ep = format!("tcp/127.0.0.1:{port}");
    let est_session = ZenohArgs::loopback(vec![ep.clone()], vec![])
        .open()
        .await
        .expect("listen");
    let pub_session = ZenohArgs::loopback(vec![], vec![ep.clone()])
        .open_connected()
        .await
        .expect("connect");
    let sub_session = ZenohArgs::loopback(vec![], vec![ep])
        .open_connected()
        .await
        .expect("connect");
    let sent_at: Arc<Mutex<HashMap<(usize, u64), Instant>>> = Arc::new(Mutex::new(HashMap::new()));
    // (latency ms, whether it is among its robot's first `STARTUP` estimates, the part of it
    // spent in the estimator ms, when its sample was sent), and the estimates received per
    // robot so far.
    type Received = (Vec<(f64, bool, f64, Instant)>, HashMap<usize, u32>);
    let lat: Arc<Mutex<Received>> = Arc::new(Mutex::new((Vec::new(), HashMap::new())));
    let (s2, l2) = (sent_at.clone(), lat.clone());
    let _sub = sub_session
        .declare_subscriber("wakeline/*/estimate")
        .callback(move |s| {
            let now = Instant::now();
            let Ok(e) = wakeline_schema::decode::<Estimate>(&s.payload().to_bytes()) else {
                return;
            };
            let key = s.key_expr().as_str();
            let Some(k) = key
                .split('/')
                .nth(1)
                .and_then(|r| r.strip_prefix('r'))
                .and_then(|n| n.parse::<usize>().ok())
            else {
                return;
            };
            if let Some(t) = s2.lock().expect("lock").remove(&(k, e.seq)) {
                let mut guard = l2.lock().expect("lock");
                let (l, per_robot) = &mut *guard;
                let count = per_robot.entry(k).or_insert(0);
                *count += 1;
                l.push((
                    (now - t).as_secs_f64() * 1e3,
                    *count <= STARTUP,
                    f64::from(e.latency_us) * 1e-3,
                    t,
                ));
            }
        })
        .await
        .expect("subscribe");
    // Kept for the run: a dropped key expression is undeclared.
    let mut sub_keys = Vec::new();
    if subscriber_declares {
        for k in 0..robots {
            sub_keys.push(
                sub_session
                    .declare_keyexpr(format!("wakeline/r{k}/estimate"))
                    .await
                    .expect("key expression"),
            );
        }
    }
    let model = modelfile::shipped(&cpu()).expect("shipped model");
    let sl = model.cfg().sl as u64;
    let flag = Shutdown::new();
    let task = {
        let (s, f) = (est_session.clone(), flag.clone());
        let mut cfg = EstimatorConfig::new(RobotId::new("bench").expect("id"));
        cfg.every = every as usize;
        tokio::spawn(async move { service::run(cfg, model, cpu(), &s, f).await })
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut pubs = Vec::new();
    // Kept for the run: a dropped token is undeclared.
    let mut alive = Vec::new();
    for k in 0..robots {
        if tokens {
            alive.push(
                pub_session
                    .liveliness()
                    .declare_token(format!("wakeline/r{k}/alive/edge"))
                    .await
                    .expect("token"),
            );
        }
        pubs.push(
            pub_session
                .declare_publisher(format!("wakeline/r{k}/all/pressure"))
                .encoding(wakeline_common::encoding::<PressureSample>())
                .congestion_control(CongestionControl::Block)
                .await
                .expect("publisher"),
        );
    }
    // Each robot is estimated at its own phase among the samples (see `engine::phase_of`).
    let phases: Vec<u64> = (0..robots)
        .map(|k| wakeline_estimator::engine::phase_of(&format!("r{k}")))
        .collect();
    let t_run = Instant::now();
    let ticks = (secs * 50.0) as u64 + sl;
    let slots = if staggered { SLOTS } else { 1 };
    let mut interval = tokio::time::interval(Duration::from_micros(20_000 / slots as u64));
    let mut sent = 0u64;
    for (seq, slot) in (0..ticks).flat_map(|t| (0..slots).map(move |s| (t, s))) {
        interval.tick().await;
        for (k, p) in pubs.iter().enumerate() {
            if k % slots != slot {
                continue;
            }
            let bytes = encode(&sample(seq, k as u64));
            if seq + 1 >= sl && wakeline_estimator::engine::on_phase(phases[k], seq, every as usize)
            {
                sent_at
                    .lock()
                    .expect("lock")
                    .insert((k, seq), Instant::now());
                sent += 1;
            }
            p.put(bytes).wait().expect("put");
        }
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    flag.set();
    let report = task.await.ok().and_then(|r| r.ok());
    let wall_s = t_run.elapsed().as_secs_f64() + 0.5;
    let l = std::mem::take(&mut lat.lock().expect("lock").0);
    let received = l.len() as u64;
    let of = |startup: Option<bool>| -> Vec<f64> {
        l.iter()
            .filter(|(_, s, _, _)| startup.is_none_or(|w| *s == w))
            .map(|(ms, _, _, _)| *ms)
            .collect()
    };
    let mut all = of(None);
    let mut inside: Vec<f64> = l.iter().map(|(_, _, ms, _)| *ms).collect();
    // Each second of the run (by the sample's send time): p50 and p99 of the latency.
    let mut by_second: Vec<Vec<f64>> = Vec::new();
    for (ms, _, _, sent) in &l {
        let s = sent.saturating_duration_since(t_run).as_secs() as usize;
        if by_second.len() <= s {
            by_second.resize_with(s + 1, Vec::new);
        }
        by_second[s].push(*ms);
    }
    let timeline = by_second
        .iter_mut()
        .map(|v| (pct(v, 0.5), pct(v, 0.99)))
        .collect();
    let out = Outcome {
        due: sent,
        received,
        p50_ms: pct(&mut all, 0.5),
        p99_ms: pct(&mut all, 0.99),
        startup_p99_ms: pct(&mut of(Some(true)), 0.99),
        steady_p99_ms: pct(&mut of(Some(false)), 0.99),
        inside_p50_ms: pct(&mut inside, 0.5),
        inside_p99_ms: pct(&mut inside, 0.99),
        report,
        timeline,
        wall_s,
    };
    for s in [est_session, pub_session, sub_session] {
        let _ = s.close().await;
    }
    out
}

fn line(robots: usize, every: u64, o: &Outcome) -> String {
    format!(
        "{robots:>5} robots, every {every}: {:>7} of {:>7} due estimates, p50 {:>8.2} ms, p99 {:>8.2} ms → {} (p99 of each robot's first {STARTUP} {:.2} ms, of the rest {:.2} ms; in the estimator p50 {:.2} ms, p99 {:.2} ms)",
        o.received,
        o.due,
        o.p50_ms,
        o.p99_ms,
        if o.keeps_up() { "keeps up" } else { "falls behind" },
        o.startup_p99_ms,
        o.steady_p99_ms,
        o.inside_p50_ms,
        o.inside_p99_ms,
    )
}

/// The latency second by second: `s: p50/p99` in ms.
fn timeline(o: &Outcome) -> String {
    let secs: Vec<String> = o
        .timeline
        .iter()
        .enumerate()
        .map(|(s, (p50, p99))| match (p50.is_finite(), p99.is_finite()) {
            (true, true) => format!("{s}: {p50:.1}/{p99:.1}"),
            _ => format!("{s}: none"),
        })
        .collect();
    format!(
        "by second of the run (of the samples' sending), p50/p99 ms: {}",
        secs.join(", ")
    )
}

fn where_time_went(o: &Outcome) -> String {
    let Some(r) = &o.report else {
        return "no report from the estimator".into();
    };
    let k = &r.counters;
    let share = |us: u64| 100.0 * us as f64 * 1e-6 / o.wall_s;
    format!(
        "estimator's time (% of one core): decode + window {:.0} %, inference {:.0} %, fusion + pass {:.0} %, publishing (its own thread) {:.0} %, declaring new robots' keys (its own thread) {:.1} s; {} batches of {:.1} windows",
        share(k.prepare_us),
        share(k.infer_us),
        share(k.fuse_us),
        share(r.publish_us),
        r.declare_us as f64 * 1e-6,
        k.batches,
        k.estimates as f64 / k.batches.max(1) as f64
    )
}

/// The estimator's own path without zenoh: `robots` streams of 50 Hz samples fed to the engine
/// in batches of one tick (every robot's sample of the same instant), as fast as it takes them.
/// Returns samples per second and estimates per second.
fn engine_alone(robots: usize, every: usize, ticks: u64) -> (f64, f64) {
    use wakeline_estimator::engine::{Delivery, Engine};
    let model = modelfile::shipped(&cpu()).expect("shipped model");
    let mut engine = Engine::new(model, Default::default(), cpu()).with_every(every);
    let encoding = wakeline_common::encoding::<PressureSample>().to_string();
    let keys: Vec<String> = (0..robots)
        .map(|k| format!("wakeline/r{k}/all/pressure"))
        .collect();
    let mut spent = 0.0;
    let mut estimates = 0usize;
    for seq in 0..ticks {
        let batch: Vec<Delivery> = keys
            .iter()
            .enumerate()
            .map(|(k, key)| Delivery {
                key: key.clone(),
                encoding: encoding.clone(),
                payload: encode(&sample(seq, k as u64)),
                received: Instant::now(),
            })
            .collect();
        let t = Instant::now();
        for chunk in batch.chunks(256) {
            estimates += engine.process(chunk).len();
        }
        spent += t.elapsed().as_secs_f64();
    }
    (
        (robots as u64 * ticks) as f64 / spent,
        estimates as f64 / spent,
    )
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let mut everies: Vec<u64> = Vec::new();
    let mut loads: Vec<usize> = Vec::new();
    let mut step = 50usize;
    let mut secs = 8.0f64;
    let mut opts = Opts::default();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut num = |what: &str| -> f64 {
            args.next()
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| *v > 0.0)
                .unwrap_or_else(|| {
                    eprintln!("{what} takes a positive number");
                    std::process::exit(2)
                })
        };
        match a.as_str() {
            "--every" => everies.push(num("--every") as u64),
            "--robots" => loads.push(num("--robots") as usize),
            "--knee-step" => step = num("--knee-step") as usize,
            "--secs" => secs = num("--secs"),
            "--staggered" => opts.staggered = true,
            "--timeline" => opts.timeline = true,
            "--tokens" => opts.tokens = true,
            "--subscriber-declares" => opts.subscriber_declares = true,
            "--isa" => match args.next().as_deref() {
                Some("avx2") => {
                    wakeline_model::kernels::cap_isa(wakeline_model::kernels::Isa::Avx2)
                }
                Some("avx512") => {}
                other => {
                    eprintln!("--isa takes avx2 or avx512, not {other:?}");
                    std::process::exit(2)
                }
            },
            "--bench" => {}
            other => {
                eprintln!("unknown argument {other:?}");
                std::process::exit(2)
            }
        }
    }
    if everies.is_empty() {
        everies = vec![1, 5];
    }
    if loads.is_empty() {
        loads = vec![1, 100, 500, 1000];
    }
    let mut port = 27_400 + (std::process::id() % 400) as u16 * 50;
    let mut next_port = || {
        port += 1;
        port
    };
    println!(
        "fused engine: {} path",
        wakeline_model::kernels::isa().name()
    );
    for &every in &everies {
        let (sps, eps) = engine_alone(1000, every as usize, 400);
        println!(
            "engine alone (no zenoh), 1000 robots, every {every}: {sps:.0} samples/s and {eps:.0} estimates/s → {:.0} robots at 50 Hz",
            sps / 50.0
        );
    }
    for every in everies {
        println!(
            "— estimating every {every} sample(s) ({} estimates per robot per second), the robots sampling {}{}",
            50 / every.max(1),
            if opts.staggered {
                "staggered over each tick"
            } else {
                "all at the same instant"
            },
            match (opts.tokens, opts.subscriber_declares) {
                (false, false) => "",
                (true, false) => ", each holding a liveliness token",
                (false, true) => ", the subscriber declaring their estimate keys",
                (true, true) => {
                    ", each holding a liveliness token, the subscriber declaring their estimate keys"
                }
            }
        );
        let mut known: Vec<(usize, bool)> = Vec::new();
        let trial = |robots: usize, o: &Outcome| {
            println!("{}", line(robots, every, o));
            println!("        {}", where_time_went(o));
            if opts.timeline {
                println!("        {}", timeline(o));
            }
            o.keeps_up()
        };
        for &robots in &loads {
            let o = run(robots, secs, next_port(), every, opts).await;
            known.push((robots, trial(robots, &o)));
        }
        // The knee: the most robots that keep up, by bisection between the largest load that
        // kept up and the smallest that did not, to a multiple of the step (a tenth of it when
        // the knee lies below one step).
        let mut lo = known.iter().filter(|k| k.1).map(|k| k.0).max().unwrap_or(0);
        let mut hi = known.iter().filter(|k| !k.1 && k.0 > lo).map(|k| k.0).min();
        while let Some(h) = hi {
            let res = if h <= step { (step / 10).max(1) } else { step };
            let mid = ((lo + h) / 2 / res) * res;
            if mid <= lo || mid >= h {
                break;
            }
            let o = run(mid, secs, next_port(), every, opts).await;
            if trial(mid, &o) {
                lo = mid;
            } else {
                hi = Some(mid);
            }
        }
        match hi {
            Some(h) => println!("knee at every {every}: {lo} robots keep up, {h} do not"),
            None => println!(
                "knee at every {every}: at least {lo} robots keep up (the largest load tried)"
            ),
        }
    }
}
