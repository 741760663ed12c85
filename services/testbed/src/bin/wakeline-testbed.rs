//! The simulated tank: serve the emulated Arduino on a pty, draw a trial, compare with real data.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use wakeline_schema::serial::DeviceFrame;
use wakeline_sensors::ms5837::Prom;
use wakeline_testbed::cli::TrialArgs;
use wakeline_testbed::guide::Phase;
use wakeline_testbed::plot::{self, Panel, Series};
use wakeline_testbed::pty::{self, ServeOptions};
use wakeline_testbed::{realdata, stats, TestbedParams};

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-testbed",
    version,
    about = "Simulated tank of the wakeline testbed: propeller wake, ALL sensors, sliding guide and an Arduino emulator"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Serve the emulated Arduino on a pseudo-terminal (the edge opens --link like a USB port).
    Serve(ServeArgs),
    /// Write a trial's raw serial byte stream to a file (for replay and benchmarks).
    Dump {
        #[command(flatten)]
        trial: TrialArgs,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Draw a trial's pressure traces and carriage position as SVG (cf. the paper's Fig. 5).
    Plot {
        #[command(flatten)]
        trial: TrialArgs,
        #[arg(long, default_value = "trial.svg")]
        out: PathBuf,
    },
    /// Compare simulated still water and wake with the real recordings; check wake measurability.
    Compare {
        /// Folder of leg-kick CSV recordings.
        #[arg(long, default_value = "../shared/data/leg-kick")]
        data: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Print the default parameters as JSON (edit and pass back with --params).
    Params,
    /// A column of robots (a formation) in real time: a scripted leader and followers that move
    /// on `wakeline/<robot>/cmd/lateral`, each follower's emulated Arduino on its own pty.
    Column(ColumnArgs),
}

#[derive(Args, Debug)]
struct ColumnArgs {
    /// Robots, head first, comma-separated (default: lead, f1, f2... for --count).
    #[arg(long, value_delimiter = ',')]
    robots: Vec<String>,
    /// Robots in the column when --robots is not given.
    #[arg(long, default_value_t = 3)]
    count: usize,
    /// The robot each follower follows, in --robots order after the head (default: the one
    /// before it, a column; any robot before it: a tree), comma-separated.
    #[arg(long, value_delimiter = ',')]
    leaders: Vec<String>,
    /// Leader's propeller to follower's cylinder, mm: one value for every link, or one per link.
    #[arg(long, value_delimiter = ',', default_value = "250")]
    y: Vec<f64>,
    /// The leader's lateral motion.
    #[arg(long, value_enum, default_value = "sweep")]
    script: ScriptKind,
    /// Sweep amplitude (or the random script's range), mm.
    #[arg(long, default_value_t = 100.0)]
    amplitude: f64,
    /// Leader speeds, mm/min (a sweep cycles through them per pass).
    #[arg(long, value_delimiter = ',', default_value = "400,500,600,700,800")]
    speeds: Vec<f64>,
    /// Dwell at each end of a sweep (the random script's longest), s.
    #[arg(long, default_value_t = 2.0)]
    dwell: f64,
    /// Seed of the random script.
    #[arg(long, default_value_t = 1)]
    script_seed: u64,
    /// The stop script's hold mid-pass, s.
    #[arg(long, default_value_t = 10.0)]
    hold: f64,
    /// How long the leader moves, s (after still water and spin-up).
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    /// Seed of the followers' sensors, offsets, drift and turbulence.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Still water before the propellers start (the edges' baseline), s.
    #[arg(long, default_value_t = 5.0)]
    still_water: f64,
    /// Propeller on to the leader's first move, s.
    #[arg(long, default_value_t = 3.0)]
    spinup: f64,
    /// JSON file of testbed parameters (see `wakeline-testbed params`).
    #[arg(long)]
    params: Option<PathBuf>,
    /// JSON file of actuator parameters (defaults: 20 mm/s, 20 mm/s², lag 0.3 s).
    #[arg(long)]
    actuator: Option<PathBuf>,
    /// Folder of the ptys' links (`<dir>/<robot>.tty`).
    #[arg(long, default_value = "/tmp/wakeline-column")]
    dir: PathBuf,
    /// Wait before streaming, s (time to start the edges).
    #[arg(long, default_value_t = 1.5)]
    start_delay: f64,
    /// Write every robot's true lateral position here (CSV: t_s, one column per robot).
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Write the run's report here (JSON: scores, latencies, holds, command counters).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Seconds after the leader starts before scoring.
    #[arg(long, default_value_t = 5.0)]
    settle: f64,
    #[command(flatten)]
    zenoh: wakeline_common::ZenohArgs,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum ScriptKind {
    Sweep,
    /// The sweep, holding --hold s at the middle of every pass after the first.
    Stop,
    Random,
}

#[derive(Args, Debug)]
struct ServeArgs {
    #[command(flatten)]
    trial: TrialArgs,
    /// Stable path of the serial port (a symlink to the current pty).
    #[arg(long, default_value = "/tmp/wakeline-tty")]
    link: PathBuf,
    /// Simulated seconds per wall second; 0 streams as fast as the reader takes it.
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Wait before streaming, s (time to start the edge).
    #[arg(long, default_value_t = 0.5)]
    start_delay: f64,
    /// Unplug the cable at this simulator time, s.
    #[arg(long)]
    unplug_at: Option<f64>,
    /// How long the cable stays unplugged, s.
    #[arg(long, default_value_t = 2.0)]
    unplug_for: f64,
    /// Reset the board at this simulator time, s.
    #[arg(long)]
    reset_at: Option<f64>,
    /// Keep the port open (silent) this many seconds after the trial before unplugging.
    #[arg(long, default_value_t = 0.0)]
    linger: f64,
}

fn main() {
    if let Err(e) = run() {
        // One line, each cause once (never a backtrace, whatever RUST_BACKTRACE says).
        let mut line = e.to_string();
        for c in e.chain().skip(1).map(|c| c.to_string()) {
            if !line.contains(&c) {
                line = format!("{line}: {c}");
            }
        }
        eprintln!("wakeline-testbed: {line}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Serve(a) => serve(a),
        Cmd::Dump { trial, out } => dump(&trial, &out),
        Cmd::Plot { trial, out } => plot_trial(&trial, &out),
        Cmd::Compare { data, seed } => compare(&data, seed),
        Cmd::Column(a) => column(a),
        Cmd::Params => {
            println!(
                "{}",
                serde_json::to_string_pretty(&TestbedParams::default())?
            );
            Ok(())
        }
    }
}

fn serve(a: ServeArgs) -> Result<()> {
    if !(a.rate >= 0.0 && a.rate.is_finite()) {
        bail!("--rate must be a non-negative number");
    }
    if !(a.linger >= 0.0 && a.linger.is_finite()) {
        bail!("--linger must be a non-negative number of seconds");
    }
    let emu = a.trial.emulator()?;
    let opts = ServeOptions {
        link: a.link.clone(),
        speed: a.rate,
        start_delay: Duration::from_secs_f64(a.start_delay.max(0.0)),
        unplug: a.unplug_at.map(|t| (t, a.unplug_for)),
        reset_at: a.reset_at,
        record: false,
        linger: Duration::from_secs_f64(a.linger.clamp(0.0, 86_400.0)),
    };
    // Ctrl-C ends the process; a stale link is replaced at the next start.
    let report = pty::serve(emu, &opts, &|| false)?;
    println!(
        "served {} frames ({} bytes): {} samples on the wire, {} dropped (unplugged or no reader)",
        report.chunks, report.bytes, report.samples_sent, report.samples_dropped
    );
    Ok(())
}

fn dump(t: &TrialArgs, out: &PathBuf) -> Result<()> {
    let mut emu = t.emulator()?;
    let mut bytes = Vec::new();
    let (mut frames, mut samples) = (0u64, 0u64);
    while let Some(c) = emu.next_chunk() {
        frames += 1;
        samples += u64::from(c.sample.is_some());
        bytes.extend_from_slice(&c.bytes);
    }
    std::fs::write(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({} bytes, {frames} frames, {samples} samples)",
        out.display(),
        bytes.len()
    );
    Ok(())
}

/// Runs a trial through the firmware and the datasheet compensation (what the edge computes),
/// returning time, carriage x, debiased pressures and truth phases.
struct Trace {
    t: Vec<f64>,
    x: Vec<f64>,
    p: Vec<Vec<f64>>,
    still: Vec<Vec<f64>>,
    mean_dyn: Vec<Vec<f64>>,
    phase: Vec<Phase>,
}

fn trace(t: &TrialArgs) -> Result<Trace> {
    let p = t.params()?;
    let still_end = p.trial.still_water_s;
    let mut emu = t.emulator()?;
    let n = p.cylinder.sensor_angles_deg.len();
    let mut proms: Vec<Option<Prom>> = vec![None; n];
    let mut tr = Trace {
        t: vec![],
        x: vec![],
        p: vec![vec![]; n],
        still: vec![vec![]; n],
        mean_dyn: vec![vec![]; n],
        phase: vec![],
    };
    while let Some(c) = emu.next_chunk() {
        match (&c.frame, c.sample) {
            (DeviceFrame::Prom(pf), _) => {
                if let Some(slot) = proms.get_mut(pf.sensor as usize) {
                    *slot = Some(Prom::new(pf.words)?);
                }
            }
            (DeviceFrame::Sample(raw), Some(s)) => {
                tr.t.push(s.truth.t_s);
                tr.x.push(s.truth.x_mm);
                tr.phase.push(s.truth.phase);
                for (i, &(d1, d2)) in raw.d.iter().enumerate() {
                    let prom = proms[i].context("sample before PROM")?;
                    let (_, pa) = prom.compensate(d1, d2);
                    tr.p[i].push(f64::from(pa));
                    tr.mean_dyn[i].push(s.truth.mean_dynamic_pa[i]);
                    if s.truth.t_s < still_end {
                        tr.still[i].push(f64::from(pa));
                    }
                }
            }
            _ => {}
        }
    }
    // Debias as the paper does: subtract the still-water mean.
    for i in 0..n {
        let base = stats::mean(&tr.still[i]);
        for v in tr.p[i].iter_mut() {
            *v -= base;
        }
    }
    Ok(tr)
}

fn plot_trial(t: &TrialArgs, out: &PathBuf) -> Result<()> {
    let p = t.params()?;
    let tr = trace(t)?;
    let colours = [
        "#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf",
    ];
    let series = |v: &Vec<Vec<f64>>, what: &str| {
        v.iter()
            .enumerate()
            .map(|(i, y)| Series {
                label: format!("{what} {:+.0}°", p.cylinder.sensor_angles_deg[i]),
                colour: colours[i % colours.len()],
                y: y.clone(),
            })
            .collect::<Vec<_>>()
    };
    let panels = [
        Panel {
            title: "carriage (propeller) lateral position x".into(),
            unit: "mm".into(),
            series: vec![Series {
                label: "x".into(),
                colour: "#000",
                y: tr.x.clone(),
            }],
        },
        Panel {
            title: "debiased pressure, as the edge computes it (raw, 50 Hz)".into(),
            unit: "Pa".into(),
            series: series(&tr.p, "sensor"),
        },
        Panel {
            title: "debiased pressure, 1 s moving average".into(),
            unit: "Pa".into(),
            series: series(
                &tr.p.iter().map(|v| stats::moving_average(v, 50)).collect(),
                "sensor",
            ),
        },
    ];
    let title = format!(
        "simulated trial: y = {} mm, {} mm/min, {} round trips, seed {}",
        p.trial.y_mm, p.trial.speed_mm_min, p.trial.repetitions, t.seed
    );
    std::fs::write(out, plot::render(&title, &tr.t, &panels))
        .with_context(|| format!("writing {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}

fn compare(data: &PathBuf, seed: u64) -> Result<()> {
    let p = TestbedParams::default();
    println!("# wakeline testbed vs real MS5837 recordings\n");
    println!("Still water. noise = std(Δp)/√2 per sample; drift = std of 1 s (50-sample) block means and");
    println!("the change from first to last block, over the leading still-water period.\n");
    println!("| source | sensor | samples | noise RMS [Pa] | drift std [Pa] | drift change [Pa] |");
    println!("|---|---|---|---|---|---|");
    let mut files: Vec<PathBuf> = std::fs::read_dir(data)
        .with_context(|| format!("reading {}", data.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no CSV recordings in {}", data.display());
    }
    for f in &files {
        let rec = realdata::read_leg_kick(f)?;
        let k = rec.leading_idle();
        for (s, v) in rec.pressure_pa.iter().enumerate() {
            let v = &v[..k];
            let (ds, dc) = stats::drift(v, 50);
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            println!(
                "| real {name} | {} | {} | {:.2} | {:.1} | {:+.1} |",
                s + 1,
                v.len(),
                stats::noise_rms(v),
                ds,
                dc
            );
        }
    }
    for sd in [seed, seed + 1] {
        let t = TrialArgs::with(sd, None, Some(1));
        let tr = trace(&t)?;
        for (s, v) in tr.still.iter().enumerate() {
            let (ds, dc) = stats::drift(v, 50);
            println!(
                "| simulated seed {sd} | {} | {} | {:.2} | {:.1} | {:+.1} |",
                s + 1,
                v.len(),
                stats::noise_rms(v),
                ds,
                dc
            );
        }
    }

    println!("\nWake. Peak of the 1 s moving average of debiased pressure over a trial (600 mm/min, 1 round");
    println!("trip), and the peak mean dynamic pressure ½ρU²·Cp at each sensor (no turbulence, no noise).\n");
    println!("| y [mm] | sensor | peak debiased (1 s avg) [Pa] | min debiased (1 s avg) [Pa] | peak mean ½ρU²Cp [Pa] |");
    println!("|---|---|---|---|---|");
    for y in [250.0, 300.0] {
        let t = TrialArgs::with(seed, Some(y), Some(1));
        let tr = trace(&t)?;
        for i in 0..tr.p.len() {
            let avg = stats::moving_average(&tr.p[i], 50);
            let mask: Vec<f64> = avg
                .iter()
                .zip(&tr.phase)
                .filter(|(_, ph)| **ph != Phase::Parked)
                .map(|(v, _)| *v)
                .collect();
            let hi = mask.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let lo = mask.iter().cloned().fold(f64::INFINITY, f64::min);
            let md =
                tr.mean_dyn[i]
                    .iter()
                    .cloned()
                    .fold(0.0, |a: f64, b: f64| if b.abs() > a.abs() { b } else { a });
            println!(
                "| {y} | {:+.0}° | {hi:.1} | {lo:.1} | {md:.1} |",
                p.cylinder.sensor_angles_deg[i]
            );
        }
    }

    println!("\nMeasurability at the edge of the effective range (|x| = 120 mm), mean jet only:\n");
    println!("| y [mm] | x [mm] | nearest sensor | ½ρU² there [Pa] | |½ρU²·Cp| [Pa] | noise [Pa/sample] | ratio per sample | ratio over a 64-sample window |");
    println!("|---|---|---|---|---|---|---|---|");
    let jet = wakeline_testbed::jet::Jet::new(&p.propeller, &p.jet);
    for y in [250.0, 300.0] {
        for x in [-120.0f64, 120.0] {
            let (mut best, mut bi) = (f64::INFINITY, 0);
            for (i, a) in p.cylinder.sensor_angles_deg.iter().enumerate() {
                let sx = p.cylinder.radius_m * 1e3 * a.to_radians().sin();
                if (sx - x).abs() < best {
                    best = (sx - x).abs();
                    bi = i;
                }
            }
            let th = p.cylinder.sensor_angles_deg[bi].to_radians();
            let ys = y * 1e-3 - p.cylinder.radius_m * th.cos();
            let sx = p.cylinder.radius_m * th.sin();
            let u = jet.velocity(ys, sx - x * 1e-3);
            let q = 0.5 * p.tank.rho * u * u;
            let qc = q * wakeline_testbed::jet::cp_subcritical(th).abs();
            println!(
                "| {y} | {x:+.0} | {:+.0}° | {q:.1} | {qc:.1} | {:.1} | {:.1}× | {:.0}× |",
                p.cylinder.sensor_angles_deg[bi],
                p.sensors.noise_pa,
                qc / p.sensors.noise_pa,
                qc / (p.sensors.noise_pa / 8.0)
            );
        }
    }
    println!(
        "\nJet: u_w = {:.3} m/s, D0 = {:.1} mm, b½(250) = {:.1} mm, U_c(250) = {:.3} m/s, τ(250) = {:.3} s, τ(300) = {:.3} s",
        jet.u_w,
        jet.d0 * 1e3,
        jet.half_width(0.25) * 1e3,
        jet.centreline(0.25),
        jet.transport_delay(0.25),
        jet.transport_delay(0.30)
    );
    Ok(())
}

fn column(a: ColumnArgs) -> Result<()> {
    use wakeline_schema::RobotId;
    use wakeline_testbed::column::{ActuatorParams, LeaderScript};
    use wakeline_testbed::column_serve::{serve_column, ColumnConfig};
    use zenoh::Wait;
    let names: Vec<String> = if a.robots.is_empty() {
        if a.count < 2 {
            bail!("--count {}: a column has at least 2 robots", a.count);
        }
        std::iter::once("lead".to_string())
            .chain((1..a.count).map(|i| format!("f{i}")))
            .collect()
    } else {
        a.robots.clone()
    };
    let robots = names
        .iter()
        .map(|r| RobotId::new(r))
        .collect::<Result<Vec<_>, _>>()?;
    let links = robots.len().saturating_sub(1);
    let y_mm = match a.y.len() {
        1 => vec![a.y[0]; links],
        n if n == links => a.y.clone(),
        n => bail!("--y: {n} values for {links} links (give one, or one per link)"),
    };
    let mut params: TestbedParams = match &a.params {
        Some(p) => wakeline_testbed::cli::read_json(p)?,
        None => TestbedParams::default(),
    };
    params.trial.still_water_s = a.still_water;
    params.trial.spinup_s = a.spinup;
    let actuator: ActuatorParams = match &a.actuator {
        Some(p) => wakeline_testbed::cli::read_json(p)?,
        None => ActuatorParams::default(),
    };
    let script = match a.script {
        ScriptKind::Sweep => LeaderScript::Sweep {
            amplitude_mm: a.amplitude,
            speeds_mm_min: a.speeds.clone(),
            dwell_s: a.dwell,
        },
        ScriptKind::Stop => LeaderScript::Stop {
            amplitude_mm: a.amplitude,
            speeds_mm_min: a.speeds.clone(),
            dwell_s: a.dwell,
            hold_s: a.hold,
        },
        ScriptKind::Random => LeaderScript::Random {
            seed: a.script_seed,
            amplitude_mm: a.amplitude,
            speeds_mm_min: a.speeds.clone(),
            max_dwell_s: a.dwell,
        },
    };
    std::fs::create_dir_all(&a.dir).with_context(|| format!("creating {}", a.dir.display()))?;
    let leaders = a
        .leaders
        .iter()
        .map(|l| {
            robots
                .iter()
                .position(|r| r.as_str() == l)
                .ok_or_else(|| anyhow::anyhow!("--leaders: {l} is not one of --robots"))
        })
        .collect::<Result<Vec<usize>>>()?;
    let cfg = ColumnConfig {
        robots: robots.clone(),
        leaders,
        y_mm,
        params,
        seed: a.seed,
        script,
        actuator,
        duration_s: a.duration,
        dir: a.dir.clone(),
        start_delay: Duration::from_secs_f64(a.start_delay.max(0.0)),
    };
    cfg.validate().map_err(anyhow::Error::msg)?;
    let session = zenoh::open(a.zenoh.config()?)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening zenoh session: {e}"))?;
    let stop = wakeline_common::Shutdown::new();
    let s2 = stop.clone();
    std::thread::spawn(move || {
        if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            rt.block_on(wakeline_common::shutdown_signal());
            s2.set();
        }
    });
    let report = serve_column(&cfg, &session, &|| stop.is_set())?;
    let _ = session.close().wait();
    if let Some(p) = &a.truth {
        std::fs::write(p, report.truth_csv(&robots))
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let scores = report.scores(a.settle);
    println!(
        "column of {}: {} samples sent, {} dropped; true offset from the robot ahead, from {:.0} s after the leader starts:",
        robots.len(),
        report.samples_sent,
        report.samples_dropped,
        a.settle
    );
    for (s, f) in scores.iter().zip(&report.followers) {
        let lat = wakeline_testbed::stats::percentiles(&f.sample_to_actuator_ms, &[50.0, 99.0]);
        println!(
            "  {} behind {}: RMS {:.1} mm, max {:.1} mm, from the head RMS {:.1} mm; sample->actuator p50 {:.0} ms p99 {:.0} ms ({} commands); holds {}, resumes {}",
            robots[s.follower],
            robots[s.leader],
            s.rms_mm,
            s.max_mm,
            s.from_head_rms_mm,
            lat[0],
            lat[1],
            f.sample_to_actuator_ms.len(),
            f.holds.len(),
            f.resumes.len()
        );
    }
    if let Some(p) = &a.report {
        let json = serde_json::json!({
            "robots": names,
            "move_start_s": report.move_start_s,
            "end_s": report.end_s,
            "settle_s": a.settle,
            "scores": scores,
            "followers": report.followers,
        });
        std::fs::write(p, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
