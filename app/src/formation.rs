//! `wakeline formation`: a column of robots in closed loop on the simulated testbed, every
//! service a process: the testbed's column (one emulated Arduino per follower, each on its own
//! pty), one edge per follower, one estimator for all of them, storage, and the formation
//! service. Prints each follower's true and estimated offset from the robot ahead twice a
//! second; writes an SVG of every robot's lateral position and of each link's true against
//! estimated offset, and the run's report.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use wakeline_common::ZenohArgs;
use wakeline_schema::keys::{self, parse_robot_key, RobotTopic};
use wakeline_schema::{decode_with_encoding, FormationState, RangeSample, RobotId};
use wakeline_testbed::plot::{self, Panel, Series};

use crate::{peer_flags, sibling, RecordArgs, Service};

#[derive(clap::Args, Debug)]
pub struct FormationArgs {
    /// Robots in the column (the head and N − 1 followers).
    #[arg(long, default_value_t = 3)]
    robots: usize,
    /// Distance per link, mm (the shipped model knows 250 and 300).
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    /// Take this follower's estimates late in the formation service (a slow link)...
    #[arg(long)]
    delay_link: Option<String>,
    /// ...by this many ms.
    #[arg(long, default_value_t = 300)]
    delay_ms: u64,
    /// A formation spec (JSON or JSON5, `wakeline-formation check FILE`) in place of the column
    /// of --robots: any tree under one head, each follower in its own leader's wake.
    #[arg(long)]
    spec: Option<std::path::PathBuf>,
    /// How long the leader moves, s.
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// The leader's script: sweep (the paper's ±x passes), stop (the sweep holding 10 s
    /// mid-pass) or random.
    #[arg(long, default_value = "sweep", value_parser = ["sweep", "stop", "random"])]
    script: String,
    /// Sweep amplitude, mm.
    #[arg(long, default_value_t = 100.0)]
    amplitude: f64,
    /// Leader speeds, mm/min (a sweep cycles through them).
    #[arg(long, default_value = "400,500,600,700,800")]
    speeds: String,
    /// Seed of the sensors, drift and turbulence (and of the random script).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Open loop: the formation service watches but commands nothing.
    #[arg(long)]
    open_loop: bool,
    /// The formation service's control configuration (JSON; `wakeline-formation defaults`).
    #[arg(long)]
    control: Option<PathBuf>,
    /// The testbed's parameters for every robot's simulator (JSON over the defaults; see
    /// `wakeline-testbed params`): another tank, turbulence, drift.
    #[arg(long)]
    testbed_params: Option<PathBuf>,
    /// Estimators: 1, or a pool of N (`wakeline-estimator run --pool column`) sharing the
    /// followers, so that a killed member's links are taken over by another.
    #[arg(long, default_value_t = 1)]
    estimators: usize,
    /// Kill the estimator (in a pool: the member estimating f1) this many seconds after the
    /// leader starts (the fault run).
    #[arg(long)]
    kill_estimator_at: Option<f64>,
    /// Restart it this many seconds later.
    #[arg(long, default_value_t = 10.0)]
    kill_for: f64,
    /// Kill this follower's edge (SIGKILL, never restarted: a robot leaving the column)...
    #[arg(long)]
    kill_edge: Option<String>,
    /// ...this many seconds after the leader starts.
    #[arg(long, default_value_t = 25.0)]
    kill_edge_at: f64,
    /// Loopback port this process listens on (every service connects to it).
    #[arg(long, default_value_t = 17547)]
    port: u16,
    #[command(flatten)]
    record: RecordArgs,
    /// Model file for the estimator (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The SVG to write.
    #[arg(long, default_value = "formation.svg")]
    svg: PathBuf,
    /// The run's report (JSON: the testbed's scores and latencies, the formation's states), and
    /// the simulator's truth beside it (REPORT.truth.csv: t_s, then each robot's x, mm).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Print nothing live (the summary only), and the services' warnings and errors only
    /// (unless RUST_LOG is set).
    #[arg(long)]
    quiet: bool,
}

/// What the watcher saw: per follower, the laser's true offset and the formation's estimate,
/// over wall time since the start.
#[derive(Default)]
struct Seen {
    truth: BTreeMap<String, (f64, f32)>,
    states: Vec<(f64, FormationState)>,
}

pub async fn run(a: FormationArgs) -> Result<()> {
    if !(2..=16).contains(&a.robots) {
        bail!("--robots {}: a column has 2 to 16", a.robots);
    }
    if !(1..=8).contains(&a.estimators) {
        bail!("--estimators {}: 1 to 8", a.estimators);
    }
    if a.quiet {
        Service::quiet_from_now();
    }
    // The robots head first, each follower after its leader, and each follower's leader and y.
    let spec = a
        .spec
        .as_ref()
        .map(|p| wakeline_formation::spec::Formation::read(p))
        .transpose()?;
    let (names, leaders, ys): (Vec<String>, Vec<String>, Vec<f32>) = match &spec {
        Some(f) => {
            let names = f.robots();
            let heads = names
                .iter()
                .filter(|r| f.chain(r).is_ok_and(|c| c.is_empty()))
                .count();
            if heads != 1 {
                bail!("--spec: the testbed scripts one head; this spec has {heads}");
            }
            if !(2..=16).contains(&names.len()) {
                bail!("--spec: {} robots; the testbed runs 2 to 16", names.len());
            }
            let link = |r: &str| f.links().iter().find(|l| l.follower == r);
            let (leaders, ys) = names[1..]
                .iter()
                .filter_map(|r| link(r).map(|l| (l.leader.clone(), l.y_mm)))
                .unzip();
            (names, leaders, ys)
        }
        None => {
            let names: Vec<String> = std::iter::once("lead".to_string())
                .chain((1..a.robots).map(|i| format!("f{i}")))
                .collect();
            let leaders = names[..names.len() - 1].to_vec();
            let ys = vec![a.y as f32; names.len() - 1];
            (names, leaders, ys)
        }
    };
    let formation_name = spec
        .as_ref()
        .map_or_else(|| "column".to_string(), |f| f.spec.name.clone());
    let robots: Vec<RobotId> = names
        .iter()
        .map(|n| RobotId::new(n))
        .collect::<Result<_, _>>()?;
    let dir = std::env::temp_dir().join(format!("wakeline-formation-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let endpoint = format!("tcp/127.0.0.1:{}", a.port);
    let z = ZenohArgs::loopback(vec![endpoint.clone()], vec![]);
    let session = z.open().await?;
    let connect = peer_flags(&[], &[&endpoint]);
    let (still, spinup) = (5.0, 3.0);
    println!(
        "wakeline formation: {} robots ({}), y = {} mm, leader {} ±{} mm at {} mm/min for {} s, seed {}, {}",
        names.len(),
        names[1..]
            .iter()
            .zip(&leaders)
            .map(|(f, l)| format!("{l} <- {f}"))
            .collect::<Vec<_>>()
            .join(", "),
        ys.iter().map(|y| y.to_string()).collect::<Vec<_>>().join(","),
        a.script,
        a.amplitude,
        a.speeds,
        a.duration,
        a.seed,
        if a.open_loop { "open loop" } else { "closed loop" }
    );
    let truth_csv = dir.join("truth.csv");
    let column_json = dir.join("column.json");
    let mut tb_args: Vec<String> = vec![
        "column".into(),
        "--robots".into(),
        names.join(","),
        "--leaders".into(),
        leaders.join(","),
        "--y".into(),
        ys.iter()
            .map(|y| y.to_string())
            .collect::<Vec<_>>()
            .join(","),
        "--script".into(),
        a.script.clone(),
        "--amplitude".into(),
        a.amplitude.to_string(),
        "--speeds".into(),
        a.speeds.clone(),
        "--duration".into(),
        a.duration.to_string(),
        "--seed".into(),
        a.seed.to_string(),
        "--script-seed".into(),
        a.seed.to_string(),
        "--still-water".into(),
        still.to_string(),
        "--spinup".into(),
        spinup.to_string(),
        "--dir".into(),
        dir.display().to_string(),
        "--start-delay".into(),
        "3".into(),
        "--truth".into(),
        truth_csv.display().to_string(),
        "--report".into(),
        column_json.display().to_string(),
    ];
    if let Some(p) = &a.testbed_params {
        tb_args.extend(["--params".into(), p.display().to_string()]);
    }
    tb_args.extend(connect.iter().cloned());
    let mut tb = Service::spawn("testbed", &sibling("wakeline-testbed")?, &tb_args)?;
    let t0 = Instant::now();
    // The ptys, then one edge per follower.
    for r in &robots[1..] {
        let link = dir.join(format!("{r}.tty"));
        for _ in 0..200 {
            if link.exists() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    if let Some(k) = &a.kill_edge {
        if !names[1..].contains(k) {
            bail!(
                "--kill-edge {k}: not a follower of this column ({})",
                names[1..].join(", ")
            );
        }
    }
    let mut services = Vec::new();
    let mut edges = BTreeMap::new();
    for r in &robots[1..] {
        let mut args = vec![
            "--robot".to_string(),
            r.to_string(),
            "--port".into(),
            dir.join(format!("{r}.tty")).display().to_string(),
        ];
        args.extend(connect.iter().cloned());
        edges.insert(
            r.to_string(),
            Service::spawn("edge", &sibling("wakeline-edge")?, &args)?,
        );
    }
    let mut est_args: Vec<String> = vec!["run".into()];
    est_args.extend(connect.iter().cloned());
    if let Some(m) = &a.model {
        est_args.extend(["--model".into(), m.display().to_string()]);
    }
    let estimator_bin = sibling("wakeline-estimator")?;
    // One estimator, or the members of pool `column`, est1 … estN.
    let member_args = |i: usize| -> Vec<String> {
        let mut v = est_args.clone();
        if a.estimators > 1 {
            v.extend([
                "--pool".into(),
                "column".into(),
                "--node".into(),
                format!("est{i}"),
            ]);
        }
        v
    };
    let mut estimators: BTreeMap<usize, Service> = BTreeMap::new();
    for i in 1..=a.estimators {
        estimators.insert(
            i,
            Service::spawn("estimator", &estimator_bin, &member_args(i))?,
        );
    }
    // Which member estimates each follower (from the estimates' `node`).
    let owners: Arc<Mutex<BTreeMap<String, String>>> = Arc::default();
    let _owners = {
        let owners = owners.clone();
        session
            .declare_subscriber(keys::ALL_ESTIMATES)
            .callback(move |s| {
                if let Ok(e) = decode_with_encoding::<wakeline_schema::Estimate>(
                    &s.encoding().to_string(),
                    &s.payload().to_bytes(),
                ) {
                    if let Ok(mut o) = owners.lock() {
                        o.insert(e.robot, e.node);
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to the estimates: {e}"))?
    };
    let mut victim: Option<usize> = None;
    services.extend(a.record.spawn("formation", &connect)?);
    let mut fm_args = vec!["run".to_string()];
    match &a.spec {
        Some(p) => fm_args.extend(["--spec".into(), p.display().to_string()]),
        None => fm_args.extend([
            "--column".into(),
            names.join(","),
            "--y".into(),
            a.y.to_string(),
        ]),
    }
    if a.open_loop {
        fm_args.push("--observe".into());
    }
    if let Some(c) = &a.control {
        fm_args.extend(["--control".into(), c.display().to_string()]);
    }
    if let Some(r) = &a.delay_link {
        if !names[1..].contains(r) {
            bail!(
                "--delay-link {r}: not a follower ({})",
                names[1..].join(", ")
            );
        }
        fm_args.extend(["--delay-estimates".into(), format!("{r}={}", a.delay_ms)]);
    }
    let formation_json = dir.join("formation.json");
    fm_args.extend(["--report".into(), formation_json.display().to_string()]);
    fm_args.extend(connect.iter().cloned());
    services.push(Service::spawn(
        "formation",
        &sibling("wakeline-formation")?,
        &fm_args,
    )?);

    let seen = Arc::new(Mutex::new(Seen::default()));
    let s1 = seen.clone();
    let _range = session
        .declare_subscriber(keys::ALL_RANGES)
        .callback(move |s| {
            let Ok((r, RobotTopic::Range)) = parse_robot_key(s.key_expr().as_str()) else {
                return;
            };
            if let Ok(m) = decode_with_encoding::<RangeSample>(
                &s.encoding().to_string(),
                &s.payload().to_bytes(),
            ) {
                if m.x_mm.is_finite() {
                    let t = t0.elapsed().as_secs_f64();
                    s1.lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .truth
                        .insert(r.to_string(), (t, m.x_mm));
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to range: {e}"))?;
    let s2 = seen.clone();
    let _state = session
        .declare_subscriber(keys::formation_state(&formation_name)?)
        .callback(move |s| {
            if let Ok(m) = decode_with_encoding::<FormationState>(
                &s.encoding().to_string(),
                &s.payload().to_bytes(),
            ) {
                let t = t0.elapsed().as_secs_f64();
                s2.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .states
                    .push((t, m));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to the formation's state: {e}"))?;

    // The leader starts moving at still + spin-up after the testbed's start delay.
    let move_start = 3.0 + still + spinup;
    let kill_at = a.kill_estimator_at.map(|k| move_start + k);
    let mut killed_at: Option<f64> = None;
    let mut restarted_at: Option<f64> = None;
    let stop = wakeline_common::shutdown_signal();
    tokio::pin!(stop);
    let result = loop {
        tokio::select! {
            _ = &mut stop => break Ok(()),
            _ = tokio::time::sleep(Duration::from_millis(500)) => {}
        }
        let t = t0.elapsed().as_secs_f64();
        if let (Some(k), None) = (kill_at, killed_at) {
            if t >= k {
                // In a pool, the member that estimates f1 now.
                let owner = owners.lock().ok().and_then(|o| o.get("f1").cloned());
                let i = owner
                    .as_deref()
                    .and_then(|n| n.strip_prefix("est"))
                    .and_then(|n| n.parse::<usize>().ok())
                    .filter(|i| estimators.contains_key(i))
                    .unwrap_or(1);
                if let Some(e) = estimators.remove(&i) {
                    let who = if a.estimators > 1 {
                        format!("estimator est{i} (f1's)")
                    } else {
                        "estimator".into()
                    };
                    println!("t = {:5.1} s: {who} killed (SIGKILL)", t - move_start);
                    e.kill();
                }
                victim = Some(i);
                killed_at = Some(t);
            }
        }
        if let Some(r) = &a.kill_edge {
            if t >= move_start + a.kill_edge_at {
                if let Some(e) = edges.remove(r) {
                    println!(
                        "t = {:5.1} s: {r}'s edge killed (SIGKILL; the robot has left)",
                        t - move_start
                    );
                    e.kill();
                    killed_at.get_or_insert(t);
                }
            }
        }
        if let Some(k) = killed_at.filter(|_| a.kill_estimator_at.is_some()) {
            if let Some(i) = victim.filter(|i| !estimators.contains_key(i)) {
                if t >= k + a.kill_for {
                    println!("t = {:5.1} s: estimator restarted", t - move_start);
                    estimators.insert(
                        i,
                        Service::spawn("estimator", &estimator_bin, &member_args(i))?,
                    );
                    restarted_at = Some(t);
                }
            }
        }
        if !a.quiet {
            let g = seen.lock().unwrap_or_else(|e| e.into_inner());
            let mut line = format!("t = {:5.1} s |", t - move_start);
            if let Some((_, st)) = g.states.last() {
                for l in &st.links {
                    let truth = g.truth.get(&l.follower).map(|x| f64::from(x.1));
                    let tr = truth.map_or("   -  ".into(), |x| format!("{x:+6.1}"));
                    let flag = if l.stale { " STALE" } else { "" };
                    line.push_str(&format!(
                        " {}: true {tr} est {:+6.1} err {} cmd {:+5.1}{flag} |",
                        l.follower,
                        l.offset_mm,
                        truth.map_or("  -  ".into(), |x| format!(
                            "{:5.1}",
                            (x - f64::from(l.offset_mm)).abs()
                        )),
                        l.command_mm_s
                    ));
                }
            } else {
                line.push_str(" waiting for the formation's state");
            }
            println!("{line}");
        }
        match tb.child.try_wait() {
            Ok(Some(st)) if st.success() => break Ok(()),
            Ok(Some(st)) => break Err(anyhow::anyhow!("testbed exited with {st}")),
            Ok(None) => {}
            Err(e) => break Err(e.into()),
        }
    };
    for s in edges.into_values().chain(services) {
        s.stop();
    }
    for e in estimators.into_values() {
        e.stop();
    }
    let _ = tb.child.kill();
    let _ = tb.child.wait();
    result?;
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&column_json)
            .with_context(|| format!("reading the testbed's report {}", column_json.display()))?,
    )?;
    let truth = std::fs::read_to_string(&truth_csv)
        .with_context(|| format!("reading {}", truth_csv.display()))?;
    let states = std::mem::take(&mut seen.lock().unwrap_or_else(|e| e.into_inner()).states);
    // The formation service writes its report when it stops (it did, above).
    let fm: serde_json::Value = std::fs::read_to_string(&formation_json)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    summary(&report, &names, &states, move_start, a.open_loop);
    if let Some(k) = killed_at {
        let what = a
            .kill_edge
            .as_ref()
            .map_or("the estimator".to_string(), |r| format!("{r}'s edge"));
        fault(&report, &states, move_start, k, restarted_at, &what);
    }
    budget(&report, &fm);
    // Testbed time runs from the end of its start delay (3 s).
    let svg = render(&truth, &names, &states, 3.0, a.open_loop)?;
    std::fs::write(&a.svg, svg).with_context(|| format!("writing {}", a.svg.display()))?;
    println!("wrote {}", a.svg.display());
    if !a.record.no_record {
        println!(
            "recorded every follower's trial in {} (wakeline-storage list --dir {})",
            a.record.dir.display(),
            a.record.dir.display()
        );
    }
    if let Some(p) = &a.report {
        let st: Vec<_> = states
            .iter()
            .map(|(t, s)| {
                serde_json::json!({
                    "t_s": t - move_start,
                    "links": s.links.iter().map(|l| serde_json::json!({
                        "follower": l.follower, "offset_mm": l.offset_mm, "stale": l.stale,
                        "age_ms": l.estimate_age_ms, "command_mm_s": l.command_mm_s,
                        "mode": l.mode, "lag_ms": l.lag_ms, "clock_offset_ms": l.clock_offset_ms,
                    })).collect::<Vec<_>>(),
                })
            })
            .collect();
        let out = serde_json::json!({ "column": report, "formation": fm, "states": st, "killed_at_s": killed_at.map(|k| k - move_start) });
        std::fs::write(p, serde_json::to_string_pretty(&out)?)
            .with_context(|| format!("writing {}", p.display()))?;
        println!("wrote {}", p.display());
        // The simulator's truth beside it (t_s, then every robot's lateral position, mm).
        let mut csv = p.as_os_str().to_owned();
        csv.push(".truth.csv");
        std::fs::write(&csv, &truth)
            .with_context(|| format!("writing {}", std::path::Path::new(&csv).display()))?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    wakeline_common::close(session).await
}

fn summary(
    report: &serde_json::Value,
    names: &[String],
    states: &[(f64, FormationState)],
    move_start: f64,
    open: bool,
) {
    println!(
        "\n{} loop: true offset of each follower from the robot ahead, from {} s after the leader starts:",
        if open { "open" } else { "closed" },
        report["settle_s"]
    );
    let empty = vec![];
    let scores = report["scores"].as_array().unwrap_or(&empty);
    let followers = report["followers"].as_array().unwrap_or(&empty);
    for (s, f) in scores.iter().zip(followers) {
        let name = |k: &str| {
            s[k].as_u64()
                .and_then(|i| names.get(i as usize))
                .cloned()
                .unwrap_or_default()
        };
        let lat: Vec<f64> = f["sample_to_actuator_ms"]
            .as_array()
            .map(|v| v.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        let pc = wakeline_testbed::stats::percentiles(&lat, &[50.0, 99.0]);
        println!(
            "  {} behind {}: RMS {:.1} mm, max {:.1} mm, from the head RMS {:.1} mm; sample -> actuator p50 {:.0} ms, p99 {:.0} ms ({} commands)",
            name("follower"),
            name("leader"),
            s["rms_mm"].as_f64().unwrap_or(f64::NAN),
            s["max_mm"].as_f64().unwrap_or(f64::NAN),
            s["from_head_rms_mm"].as_f64().unwrap_or(f64::NAN),
            pc[0],
            pc[1],
            lat.len()
        );
        let holds: Vec<(f64, f64)> = f["holds"]
            .as_array()
            .map(|h| {
                h.iter()
                    .filter_map(|x| Some((x[0].as_f64()?, x[1].as_f64()?)))
                    .collect()
            })
            .unwrap_or_default();
        for (t, late) in &holds {
            println!(
                "    held at t = {:.1} s, {late:.0} ms after its newest command's horizon",
                t + 3.0 - move_start
            );
        }
    }
    // How each link followed once the leader moved, as the formation's state showed it.
    let mut modes: BTreeMap<&str, ([usize; 3], f32, bool, f32)> = BTreeMap::new();
    for (_, s) in states.iter().filter(|(t, _)| *t > move_start) {
        for l in &s.links {
            let m = modes
                .entry(l.follower.as_str())
                .or_insert(([0; 3], 0.0, false, f32::INFINITY));
            m.0[match l.mode {
                wakeline_schema::FollowMode::Stale => 0,
                wakeline_schema::FollowMode::Link => 1,
                wakeline_schema::FollowMode::Column => 2,
            }] += 1;
            (m.1, m.2) = (l.lag_ms, l.lag_learned);
            m.3 = m.3.min(l.clock_offset_ms);
        }
    }
    for (f, (n, lag, learned, clock)) in &modes {
        let total = n.iter().sum::<usize>().max(1) as f64;
        let pct = |i: usize| 100.0 * n[i] as f64 / total;
        println!(
            "  {f}: column mode {:.0}% of the states, link {:.0}%, stale {:.0}%; lag {lag:.0} ms ({}); least sample -> formation {clock:.1} ms",
            pct(2),
            pct(1),
            pct(0),
            if *learned { "learned" } else { "shared or prior" }
        );
    }
    // Stale spells as the formation's state showed them.
    let mut stale_from: BTreeMap<&str, f64> = BTreeMap::new();
    for (t, s) in states {
        for l in &s.links {
            match (l.stale, stale_from.get(l.follower.as_str())) {
                (true, None) if *t > move_start => {
                    stale_from.insert(&l.follower, *t);
                }
                (false, Some(&from)) => {
                    println!(
                        "  {}: stale for {:.1} s from t = {:.1} s",
                        l.follower,
                        t - from,
                        from - move_start
                    );
                    stale_from.remove(l.follower.as_str());
                }
                _ => {}
            }
        }
    }
}

/// The fault run: when each link went stale and each robot held after the estimator died, and
/// when control resumed after its restart. Wall time here is testbed time plus its 3 s start
/// delay.
fn fault(
    column: &serde_json::Value,
    states: &[(f64, FormationState)],
    move_start: f64,
    killed: f64,
    restarted: Option<f64>,
    what: &str,
) {
    println!(
        "fault: {what} killed {:.1} s after the leader started, restarted {}",
        killed - move_start,
        restarted.map_or("never".into(), |r| format!("{:.1} s later", r - killed))
    );
    let links: Vec<String> = states
        .last()
        .map(|s| s.1.links.iter().map(|l| l.follower.clone()).collect())
        .unwrap_or_default();
    // The leader's end (testbed time plus its 3 s start delay): the links go stale after it.
    let end = column["end_s"].as_f64().map_or(f64::INFINITY, |e| e + 3.0);
    for f in &links {
        let stale = states
            .iter()
            .filter(|(t, _)| *t < end)
            .find(|(t, s)| *t >= killed && s.links.iter().any(|l| &l.follower == f && l.stale))
            .map(|x| x.0);
        let fresh = restarted.and_then(|r| {
            states
                .iter()
                .find(|(t, s)| *t >= r && s.links.iter().any(|l| &l.follower == f && !l.stale))
                .map(|x| x.0)
        });
        let rep = column["followers"]
            .as_array()
            .and_then(|v| v.iter().find(|x| x["robot"] == f.as_str()));
        let hold = rep.and_then(|r| r["holds"].as_array()).and_then(|h| {
            h.iter()
                .filter_map(|x| Some((x[0].as_f64()? + 3.0, x[1].as_f64()?)))
                .find(|x| x.0 >= killed)
        });
        let resume = rep.and_then(|r| r["resumes"].as_array()).and_then(|h| {
            h.iter()
                .filter_map(|x| x.as_f64().map(|t| t + 3.0))
                .find(|t| restarted.is_some_and(|r| *t >= r))
        });
        let after = match restarted {
            Some(r) => format!(
                "; fresh again {} and moving {} after the restart",
                fresh.map_or("never".into(), |t| format!("{:.2} s", t - r)),
                resume.map_or("never".into(), |t| format!("{:.2} s", t - r)),
            ),
            None => String::new(),
        };
        match (stale, hold) {
            (None, None) => println!("  {f}: never stale, never held: carried on"),
            _ => println!(
                "  {f}: stale {} after the kill; held {} after the kill ({} after its newest command's horizon){after}",
                stale.map_or("never".into(), |t| format!("{:.2} s", t - killed)),
                hold.map_or("never".into(), |h| format!("{:.2} s", h.0 - killed)),
                hold.map_or("-".into(), |h| format!("{:.0} ms", h.1)),
            ),
        }
    }
}

/// The latency budget over every follower: sample → estimate at the formation service →
/// command sent → command at the robot → applied by its actuator.
fn budget(column: &serde_json::Value, fm: &serde_json::Value) {
    let all = |v: &serde_json::Value| -> Vec<f64> {
        v.as_object()
            .map(|m| {
                m.values()
                    .flat_map(|a| a.as_array().cloned().unwrap_or_default())
                    .filter_map(|x| x.as_f64())
                    .collect()
            })
            .unwrap_or_default()
    };
    let followers = |k: &str| -> Vec<f64> {
        column["followers"]
            .as_array()
            .map(|fs| {
                fs.iter()
                    .flat_map(|f| f[k].as_array().cloned().unwrap_or_default())
                    .filter_map(|x| x.as_f64())
                    .collect()
            })
            .unwrap_or_default()
    };
    println!(
        "latency from the pressure sample an estimate ends at, every follower (p50 / p99 ms):"
    );
    for (what, v) in [
        (
            "estimate at the formation service",
            all(&fm["sample_to_estimate_ms"]),
        ),
        ("command sent", all(&fm["sample_to_command_ms"])),
        ("command at the robot", followers("sample_to_arrival_ms")),
        (
            "applied by the actuator",
            followers("sample_to_actuator_ms"),
        ),
    ] {
        let p = wakeline_testbed::stats::percentiles(&v, &[50.0, 99.0]);
        println!(
            "  {what:<36} {:6.1} / {:6.1}  ({} values)",
            p[0],
            p[1],
            v.len()
        );
    }
}

/// Every robot's lateral position; each link's true offset against the formation's estimate.
fn render(
    truth: &str,
    names: &[String],
    states: &[(f64, FormationState)],
    t_offset: f64,
    open: bool,
) -> Result<String> {
    let colours = [
        "#000", "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2",
        "#17becf",
    ];
    let mut t = Vec::new();
    let mut x: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for line in truth.lines().skip(1) {
        let v: Vec<f64> = line.split(',').filter_map(|f| f.parse().ok()).collect();
        if v.len() != names.len() + 1 {
            bail!(
                "truth CSV: a row of {} fields for {} robots",
                v.len(),
                names.len()
            );
        }
        t.push(v[0]);
        for (i, xi) in v[1..].iter().enumerate() {
            x[i].push(*xi);
        }
    }
    let mut panels = vec![Panel {
        title: "every robot's lateral position (truth)".into(),
        unit: "mm".into(),
        series: names
            .iter()
            .enumerate()
            .map(|(i, n)| Series {
                label: n.clone(),
                colour: colours[i % colours.len()],
                y: x[i].clone(),
            })
            .collect(),
    }];
    for i in 1..names.len() {
        // The estimate held between states, on the truth's time grid (testbed time).
        let mut est = Vec::with_capacity(t.len());
        let mut j = 0;
        let mut cur = f64::NAN;
        for &ti in &t {
            while j < states.len() && states[j].0 - t_offset <= ti {
                if let Some(l) = states[j].1.links.iter().find(|l| l.follower == names[i]) {
                    cur = if l.stale {
                        f64::NAN
                    } else {
                        f64::from(l.offset_mm)
                    };
                }
                j += 1;
            }
            est.push(cur);
        }
        let tru: Vec<f64> = x[i - 1].iter().zip(&x[i]).map(|(l, f)| l - f).collect();
        panels.push(Panel {
            title: format!(
                "{} behind {}: offset of the robot ahead",
                names[i],
                names[i - 1]
            ),
            unit: "mm".into(),
            series: vec![
                Series {
                    label: "true".into(),
                    colour: "#000",
                    y: tru,
                },
                Series {
                    label: "estimated".into(),
                    colour: "#d62728",
                    y: est
                        .iter()
                        .map(|v| if v.is_finite() { *v } else { 0.0 })
                        .collect(),
                },
            ],
        });
    }
    Ok(plot::render(
        &format!(
            "wakeline formation: {} robots, {}",
            names.len(),
            if open { "open loop" } else { "closed loop" }
        ),
        &t,
        &panels,
    ))
}
