//! `wakeline pool`: an estimator pool's failover measured end to end. N estimator processes join
//! one pool; this process publishes the pressure of R synthetic robots at 50 Hz, receives every
//! estimate, SIGKILLs one member at `--kill-at` and starts it again at `--rejoin-at`, and prints
//! per robot the longest gap between estimates, the estimates made twice (by two members), and
//! the robots per member before the kill, after it and after the rejoin.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use wakeline_common::ZenohArgs;
use wakeline_schema::{encode, keys, Estimate, PressureSample, SensorReading};
use zenoh::qos::CongestionControl;

use crate::{peer_flags, sibling, Service};

#[derive(clap::Args, Debug)]
pub struct PoolArgs {
    /// Estimator processes in the pool.
    #[arg(long, default_value_t = 3)]
    estimators: usize,
    /// Synthetic robots sampling at 50 Hz.
    #[arg(long, default_value_t = 600)]
    robots: usize,
    /// Each robot is estimated at every N-th sample (`wakeline-estimator run --every`).
    #[arg(long, default_value_t = 5)]
    every: usize,
    /// Seconds measured, from the moment every robot has an estimate and every member is live.
    #[arg(long, default_value_t = 30.0)]
    duration: f64,
    /// SIGKILL the last member this many seconds in.
    #[arg(long)]
    kill_at: Option<f64>,
    /// Start the killed member again (same node name) this many seconds in.
    #[arg(long, requires = "kill_at")]
    rejoin_at: Option<f64>,
    /// The pool's name.
    #[arg(long, default_value = "fleet")]
    pool: String,
    /// The port this process listens on (the members and nothing else connect to it).
    #[arg(long, default_value_t = 17_600)]
    port: u16,
    /// Write one line per robot (longest gap, duplicates, owners) to this CSV file.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Write the summary as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// One estimate as received.
#[derive(Debug, Clone)]
struct Got {
    robot: usize,
    seq: u64,
    node: String,
    at: Instant,
}

/// A member token appearing or going away, as this process saw it.
#[derive(Debug, Clone)]
struct Change {
    at: Instant,
    node: String,
    joined: bool,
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

fn robot_name(k: usize) -> String {
    format!("p{k}")
}

pub async fn run(a: PoolArgs) -> Result<()> {
    if a.estimators < 2 {
        bail!("--estimators must be at least 2 (a pool of one has nothing to fail over to)");
    }
    if a.robots == 0 || a.every == 0 {
        bail!("--robots and --every must be at least 1");
    }
    if !(a.duration.is_finite() && a.duration > 0.0) {
        bail!("--duration must be a positive number of seconds");
    }
    for (flag, v) in [("--kill-at", a.kill_at), ("--rejoin-at", a.rejoin_at)] {
        if let Some(t) = v {
            if !(t.is_finite() && t > 0.0 && t < a.duration) {
                bail!("{flag} {t}: must lie inside the run (0 to --duration)");
            }
        }
    }
    if let (Some(k), Some(r)) = (a.kill_at, a.rejoin_at) {
        if r <= k {
            bail!("--rejoin-at must come after --kill-at");
        }
    }
    keys::pool_members(&a.pool).context("--pool")?;
    let estimator = sibling("wakeline-estimator")?;
    let ep = format!("tcp/127.0.0.1:{}", a.port);
    let session = ZenohArgs::loopback(vec![ep.clone()], vec![]).open().await?;

    let changes: Arc<Mutex<Vec<Change>>> = Arc::default();
    let _members = {
        let (changes, name) = (changes.clone(), a.pool.clone());
        session
            .liveliness()
            .declare_subscriber(keys::pool_members(&a.pool)?)
            .history(true)
            .callback(move |s| {
                if let Some((node, _)) = keys::parse_pool_member(&name, s.key_expr().as_str()) {
                    let joined = s.kind() == zenoh::sample::SampleKind::Put;
                    if let Ok(mut c) = changes.lock() {
                        c.push(Change {
                            at: Instant::now(),
                            node,
                            joined,
                        });
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?
    };
    let got: Arc<Mutex<Vec<Got>>> = Arc::default();
    let refused = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let _estimates = {
        let (got, refused) = (got.clone(), refused.clone());
        session
            .declare_subscriber(keys::ALL_ESTIMATES)
            .callback(move |s| {
                let at = Instant::now();
                let key = s.key_expr().as_str();
                let robot = key
                    .split('/')
                    .nth(1)
                    .and_then(|r| r.strip_prefix('p'))
                    .and_then(|n| n.parse::<usize>().ok());
                let est = wakeline_schema::codec::decode_with_encoding::<Estimate>(
                    &wakeline_common::encoding_of(&s),
                    &s.payload().to_bytes(),
                );
                match (robot, est) {
                    (Some(robot), Ok(e)) if robot_name(robot) == e.robot => {
                        if let Ok(mut g) = got.lock() {
                            g.push(Got {
                                robot,
                                seq: e.seq,
                                node: e.node,
                                at,
                            });
                        }
                    }
                    _ => {
                        refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("estimate subscriber: {e}"))?
    };

    let member_args = |i: usize| -> Vec<String> {
        let mut v: Vec<String> = [
            "run",
            "--no-follow",
            "--pool",
            &a.pool,
            "--node",
            &format!("e{i}"),
            "--every",
            &a.every.to_string(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(peer_flags(&[], &[&ep]));
        v
    };
    let mut members: BTreeMap<usize, Service> = BTreeMap::new();
    for i in 1..=a.estimators {
        members.insert(i, Service::spawn("estimator", &estimator, &member_args(i))?);
    }

    // The robots: one publisher each, every robot's sample of a 20 ms tick put together.
    let mut pubs = Vec::with_capacity(a.robots);
    for k in 0..a.robots {
        pubs.push(
            session
                .declare_publisher(format!("wakeline/{}/all/pressure", robot_name(k)))
                .encoding(wakeline_common::encoding::<PressureSample>())
                .congestion_control(CongestionControl::Block)
                .await
                .map_err(|e| anyhow::anyhow!("publisher: {e}"))?,
        );
    }
    let stop = wakeline_common::Shutdown::new();
    let behind = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let load = {
        let (stop, behind) = (stop.clone(), behind.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(20));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut seq = 0u64;
            while !stop.is_set() {
                let due = tick.tick().await;
                if due.elapsed() > Duration::from_millis(20) {
                    behind.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                for (k, p) in pubs.iter().enumerate() {
                    let _ = p.put(encode(&sample(seq, k as u64))).await;
                }
                seq += 1;
            }
        })
    };

    // t = 0 once every member is live and every robot has been estimated.
    let t_start = Instant::now();
    let t0 = loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let live = live_members(&changes.lock().map_err(|_| anyhow::anyhow!("lock"))?);
        let seen = {
            let g = got.lock().map_err(|_| anyhow::anyhow!("lock"))?;
            let mut seen = vec![false; a.robots];
            for e in g.iter() {
                seen[e.robot] = true;
            }
            seen.iter().filter(|s| **s).count()
        };
        if live.len() == a.estimators && seen == a.robots {
            break Instant::now();
        }
        if t_start.elapsed() > Duration::from_secs(90) {
            bail!(
                "the pool never started: {} of {} members live, {seen} of {} robots estimated after 90 s",
                live.len(),
                a.estimators,
                a.robots
            );
        }
    };
    println!(
        "pool {}: {} members live, all {} robots estimated {:.1} s after start; measuring {} s",
        a.pool,
        a.estimators,
        a.robots,
        (t0 - t_start).as_secs_f64(),
        a.duration
    );
    let victim = a.estimators;
    let mut killed_at = None;
    let mut rejoined_at = None;
    let end = t0 + Duration::from_secs_f64(a.duration);
    while Instant::now() < end {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let t = (Instant::now() - t0).as_secs_f64();
        if let (Some(k), None) = (a.kill_at, killed_at) {
            if t >= k {
                if let Some(m) = members.remove(&victim) {
                    m.kill();
                }
                killed_at = Some(Instant::now());
                println!("t = {t:5.2} s: e{victim} killed (SIGKILL)");
            }
        }
        if let (Some(r), None) = (a.rejoin_at, rejoined_at) {
            if t >= r {
                members.insert(
                    victim,
                    Service::spawn("estimator", &estimator, &member_args(victim))?,
                );
                rejoined_at = Some(Instant::now());
                println!("t = {t:5.2} s: e{victim} started again");
            }
        }
    }
    stop.set();
    let _ = load.await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    for (_, m) in std::mem::take(&mut members) {
        m.stop();
    }
    let got = std::mem::take(&mut *got.lock().map_err(|_| anyhow::anyhow!("lock"))?);
    let changes = changes.lock().map_err(|_| anyhow::anyhow!("lock"))?.clone();
    let report = analyse(&a, &got, &changes, t0, end, killed_at, rejoined_at, victim);
    print!("{}", report.text);
    println!(
        "load: {} ticks late; {} estimates refused (bad key or payload)",
        behind.load(std::sync::atomic::Ordering::Relaxed),
        refused.load(std::sync::atomic::Ordering::Relaxed)
    );
    if let Some(p) = &a.csv {
        std::fs::write(p, &report.csv).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&report.json)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let _ = session.close().await;
    Ok(())
}

/// The members whose token is up after these changes.
fn live_members(changes: &[Change]) -> Vec<String> {
    let mut live: BTreeMap<&str, bool> = BTreeMap::new();
    for c in changes {
        live.insert(&c.node, c.joined);
    }
    live.into_iter()
        .filter(|(_, up)| *up)
        .map(|(n, _)| n.to_owned())
        .collect()
}

struct Report {
    text: String,
    csv: String,
    json: serde_json::Value,
}

/// Robots per member among the estimates received in `[from, to)`.
fn split(got: &[Got], from: Instant, to: Instant) -> BTreeMap<String, usize> {
    let mut owner: HashMap<usize, &str> = HashMap::new();
    for e in got.iter().filter(|e| e.at >= from && e.at < to) {
        owner.insert(e.robot, &e.node);
    }
    let mut n = BTreeMap::new();
    for node in owner.values() {
        *n.entry((*node).to_owned()).or_insert(0) += 1;
    }
    n
}

fn balance(n: &BTreeMap<String, usize>) -> f64 {
    let (max, min) = (
        n.values().max().copied().unwrap_or(0),
        n.values().min().copied().unwrap_or(0),
    );
    max as f64 / min.max(1) as f64
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[allow(clippy::too_many_arguments)]
fn analyse(
    a: &PoolArgs,
    got: &[Got],
    changes: &[Change],
    t0: Instant,
    end: Instant,
    killed_at: Option<Instant>,
    rejoined_at: Option<Instant>,
    victim: usize,
) -> Report {
    let secs = |t: Instant| t.saturating_duration_since(t0).as_secs_f64();
    // Membership changes inside the run, as seen here (tokens going and coming).
    let inside: Vec<&Change> = changes
        .iter()
        .filter(|c| c.at >= t0 && c.at <= end)
        .collect();
    let near_change = |t: Instant| {
        inside
            .iter()
            .any(|c| t >= c.at && t < c.at + Duration::from_secs(1))
    };
    let mut per_robot: Vec<Vec<&Got>> = vec![Vec::new(); a.robots];
    for e in got.iter().filter(|e| e.at >= t0 && e.at <= end) {
        per_robot[e.robot].push(e);
    }
    let victim_node = format!("e{victim}");
    let before_kill = killed_at.map(|k| (k - Duration::from_secs(2), k));
    let mut gaps = Vec::with_capacity(a.robots);
    let mut victims_gaps = Vec::new();
    let mut kill_gaps = Vec::new();
    let (mut dup_near, mut dup_far) = (0u64, 0u64);
    let mut csv = String::from("robot,longest_gap_s,gap_ends_s,estimates,duplicates,owners\n");
    for (k, es) in per_robot.iter_mut().enumerate() {
        es.sort_by_key(|e| e.at);
        let mut seen: HashMap<u64, &str> = HashMap::new();
        let mut dups = 0u64;
        let mut first: Vec<Instant> = Vec::new();
        for e in es.iter() {
            match seen.get(&e.seq) {
                Some(n) if *n != e.node => {
                    dups += 1;
                    if near_change(e.at) {
                        dup_near += 1;
                    } else {
                        dup_far += 1;
                    }
                }
                Some(_) => {}
                None => {
                    seen.insert(e.seq, &e.node);
                    first.push(e.at);
                }
            }
        }
        // From t = 0 to the first estimate, between estimates, and from the last to the end.
        let mut longest = (0.0f64, t0);
        let mut prev = t0;
        for &t in first.iter().chain([end].iter()) {
            let g = (t - prev).as_secs_f64();
            if g > longest.0 {
                longest = (g, t);
            }
            prev = t;
        }
        gaps.push(longest.0);
        let owned_by_victim = before_kill.is_some_and(|(from, to)| {
            es.iter()
                .rev()
                .find(|e| e.at >= from && e.at < to)
                .is_some_and(|e| e.node == victim_node)
        });
        if owned_by_victim {
            victims_gaps.push(longest.0);
            // Its gap across the kill: the last estimate before it to the first after it.
            if let Some(k) = killed_at {
                let before = first.iter().rev().find(|t| **t < k).copied().unwrap_or(t0);
                let after = first.iter().find(|t| **t >= k).copied().unwrap_or(end);
                kill_gaps.push((after - before).as_secs_f64());
            }
        }
        let mut owners: Vec<&str> = es.iter().map(|e| e.node.as_str()).collect();
        owners.dedup();
        csv.push_str(&format!(
            "{},{:.3},{:.3},{},{dups},{}\n",
            robot_name(k),
            longest.0,
            secs(longest.1),
            first.len(),
            owners.join(" ")
        ));
    }
    let expected = a.every as f64 * 0.02;
    let mut text = String::new();
    let mut g = gaps.clone();
    text.push_str(&format!(
        "longest gap between a robot's estimates (expected every {:.2} s): max {:.3} s, p99 {:.3} s, p50 {:.3} s over {} robots\n",
        expected,
        pct(&mut g, 1.0),
        pct(&mut g, 0.99),
        pct(&mut g, 0.5),
        a.robots
    ));
    let mut vg = victims_gaps.clone();
    if killed_at.is_some() {
        text.push_str(&format!(
            "  the {} robots e{victim} held at the kill: longest gap max {:.3} s, p50 {:.3} s; across the kill max {:.3} s, p50 {:.3} s\n",
            vg.len(),
            pct(&mut vg, 1.0),
            pct(&mut vg, 0.5),
            pct(&mut kill_gaps.clone(), 1.0),
            pct(&mut kill_gaps.clone(), 0.5)
        ));
    }
    text.push_str(&format!(
        "estimates made twice (same robot and sample by two members): {} within 1 s of a membership change, {} outside\n",
        dup_near, dup_far
    ));
    let mut phases = Vec::new();
    let last2 = |to: Instant| (to - Duration::from_secs(2), to);
    match (killed_at, rejoined_at) {
        (Some(k), r) => {
            phases.push(("before the kill", last2(k)));
            let after_to = r.unwrap_or(end);
            phases.push(("after the kill", last2(after_to)));
            if r.is_some() {
                phases.push(("after the rejoin", last2(end)));
            }
        }
        (None, _) => phases.push(("at the end", last2(end))),
    }
    let mut json_phases = serde_json::Map::new();
    for (name, (from, to)) in &phases {
        let n = split(got, *from, *to);
        text.push_str(&format!(
            "robots per member {name} ({:.1}–{:.1} s): {} (max/min {:.2})\n",
            secs(*from),
            secs(*to),
            n.iter()
                .map(|(m, c)| format!("{m} {c}"))
                .collect::<Vec<_>>()
                .join(", "),
            balance(&n)
        ));
        json_phases.insert(
            (*name).to_owned(),
            serde_json::json!({ "members": n, "max_over_min": balance(&n) }),
        );
    }
    for c in &inside {
        text.push_str(&format!(
            "  t = {:5.2} s: {} {}\n",
            secs(c.at),
            c.node,
            if c.joined { "live" } else { "gone" }
        ));
    }
    let json = serde_json::json!({
        "robots": a.robots,
        "estimators": a.estimators,
        "every": a.every,
        "duration_s": a.duration,
        "kill_at_s": killed_at.map(secs),
        "rejoin_at_s": rejoined_at.map(secs),
        "longest_gap_max_s": pct(&mut gaps.clone(), 1.0),
        "longest_gap_p50_s": pct(&mut gaps.clone(), 0.5),
        "victim_robots": victims_gaps.len(),
        "victim_longest_gap_max_s": pct(&mut victims_gaps.clone(), 1.0),
        "victim_gap_across_kill_max_s": pct(&mut kill_gaps.clone(), 1.0),
        "victim_gap_across_kill_p50_s": pct(&mut kill_gaps.clone(), 0.5),
        "duplicates_near_change": dup_near,
        "duplicates_outside": dup_far,
        "split": json_phases,
    });
    Report { text, csv, json }
}
