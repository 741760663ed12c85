//! `wakeline`: run the whole pipeline locally on the simulated testbed, or watch a running one.
//!
//! `wakeline demo` starts the services as separate processes, the way they run on robots: the
//! testbed serves an emulated Arduino on a pseudo-terminal, the edge reads that port and publishes
//! on loopback zenoh, and this process subscribes and shows the live data.

mod formation;
mod monitor;
mod pool;
mod retrain;
mod topic;
mod view;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use wakeline_common::ZenohArgs;

#[derive(Parser, Debug)]
#[command(
    name = "wakeline",
    version,
    about = "wakeline: propeller-wake sensing with an artificial lateral line"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run testbed (pty) → edge → zenoh → storage locally and watch the live data.
    Demo(DemoArgs),
    /// Remote training with every service a process: storage records trials, the trainer pulls
    /// them over zenoh, trains and publishes a model, a running estimator swaps to it; counts
    /// the samples dropped across the swap.
    Retrain(retrain::RetrainArgs),
    /// A column of robots following robots in closed loop on the simulated testbed: testbed,
    /// one edge per follower, one estimator, storage and the formation service as processes.
    Formation(formation::FormationArgs),
    /// An estimator pool's failover end to end: N members share R synthetic robots, one is
    /// SIGKILLed and started again; prints each robot's longest gap between estimates, the
    /// estimates made twice and the robots per member.
    Pool(pool::PoolArgs),
    /// Publish a trial event as the trial controller (an operator, or the guide's PC): the real
    /// firmware relays no markers, so this is how a tank trial gets its structure and its
    /// still-water baseline.
    Trial(TrialCmd),
    /// Serve the live keys to Foxglove / Lichtblick (Foxglove WebSocket protocol), with derived
    /// channels to plot (x̂ against the laser, the per-pass estimate, formation offsets) and a
    /// page of its own at http://HOST:PORT/.
    View(view::ViewArgs),
    /// Keys on the network now: `list`, `echo KEY`, `hz KEY`, `info KEY` (as `ros2 topic`).
    Topic(topic::TopicArgs),
    /// Watch live wakeline data on zenoh (pressure, range, trial events, status).
    Monitor {
        /// Key expression to watch.
        #[arg(long, default_value = wakeline_schema::keys::EVERYTHING)]
        key: String,
        /// Stop after this many seconds (default: run until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum TrialAction {
    /// Still water begins (the edge collects its baseline until propeller-on).
    Start,
    PropellerOn,
    PassStart,
    PassEnd,
    Stop,
    Abort,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum Dir {
    P,
    N,
}

#[derive(clap::Args, Debug)]
struct TrialCmd {
    #[arg(value_enum)]
    action: TrialAction,
    /// Robot whose ALL records the trial.
    #[arg(long)]
    robot: String,
    /// Trial id (printed by `start`, which makes one if not given).
    #[arg(long)]
    trial_id: Option<String>,
    #[arg(long, default_value_t = 250.0)]
    y: f32,
    #[arg(long, default_value_t = 600.0)]
    speed: f32,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 175.0)]
    x_limit: f32,
    /// Pass index (pass-start, pass-end).
    #[arg(long, default_value_t = 0)]
    index: u32,
    /// Pass direction (pass-start).
    #[arg(long, value_enum, default_value = "p")]
    direction: Dir,
    /// Who runs the trial: the guide's control PC or an operator.
    #[arg(long, default_value = "operator", value_parser = ["operator", "guide"])]
    source: String,
    /// Sign the event with the controller's secret key (`wakeline-trainer keygen`): an edge
    /// started with `--trust` obeys only signed events.
    #[arg(long)]
    sign: Option<std::path::PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

async fn trial(c: TrialCmd) -> Result<()> {
    use wakeline_schema::{Direction, TrialConfig, TrialEvent, TrialEventKind, TrialSource};
    let robot = wakeline_schema::RobotId::new(&c.robot)?;
    // What storage and the edge would refuse or misread is refused here, before zenoh opens.
    for (flag, v) in [("--y", c.y), ("--speed", c.speed), ("--x-limit", c.x_limit)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{flag} {v}: must be a positive number");
        }
    }
    if c.repetitions == 0 {
        bail!("--repetitions must be at least 1");
    }
    let signer = c
        .sign
        .as_deref()
        .map(|p| wakeline_trust::Signer::read(p).context("--sign"))
        .transpose()?;
    let trial_id = match (&c.trial_id, c.action) {
        (Some(id), _) => {
            wakeline_schema::keys::validate_name("trial id", id)?;
            id.clone()
        }
        (None, TrialAction::Start) => {
            format!("{}-{}", robot, wakeline_common::unix_ns() / 1_000_000_000)
        }
        (None, _) => bail!("--trial-id is needed (the id `start` printed)"),
    };
    let kind = match c.action {
        TrialAction::Start => TrialEventKind::Start,
        TrialAction::PropellerOn => TrialEventKind::PropellerOn,
        TrialAction::PassStart => TrialEventKind::PassStart {
            index: c.index,
            direction: match c.direction {
                Dir::P => Direction::P,
                Dir::N => Direction::N,
            },
        },
        TrialAction::PassEnd => TrialEventKind::PassEnd { index: c.index },
        TrialAction::Stop => TrialEventKind::Stop {
            completed: true,
            reason: "completed".into(),
        },
        TrialAction::Abort => TrialEventKind::Stop {
            completed: false,
            reason: "aborted by the operator".into(),
        },
    };
    let source = if c.source == "guide" {
        TrialSource::Guide
    } else {
        TrialSource::Operator
    };
    let event = TrialEvent {
        trial_id: trial_id.clone(),
        kind,
        device_time_us: 0,
        host_time_ns: wakeline_common::unix_ns(),
        config: TrialConfig {
            y_mm: c.y,
            speed_mm_min: c.speed,
            repetitions: c.repetitions,
            x_limit_mm: c.x_limit,
            source,
        },
    };
    let key = robot.trial();
    let payload = wakeline_schema::encode(&event);
    let attachment = signer.as_ref().map(|k| {
        k.attachment(
            wakeline_trust::TRIAL_DOMAIN,
            &wakeline_trust::trial_message(&key, &payload),
        )
    });
    let session = c.zenoh.open_connected().await?;
    let mut put = session
        .put(&key, payload)
        .encoding(wakeline_common::encoding::<TrialEvent>())
        .congestion_control(zenoh::qos::CongestionControl::Block);
    if let Some(a) = attachment {
        put = put.attachment(a);
    }
    put.await
        .map_err(|e| anyhow::anyhow!("publishing the trial event: {e}"))?;
    println!("{trial_id}");
    wakeline_common::close(session).await
}

#[derive(clap::Args, Debug)]
struct DemoArgs {
    /// Simulated seconds per wall second.
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Propeller → cylinder distance, mm.
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    /// Carriage speed, mm/min.
    #[arg(long, default_value_t = 800.0)]
    speed: f64,
    /// Round trips.
    #[arg(long, default_value_t = 1)]
    repetitions: u32,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Loopback port the edge listens on.
    #[arg(long, default_value_t = 17447)]
    port: u16,
    /// Robot id.
    #[arg(long, default_value = "follower")]
    robot: String,
    #[command(flatten)]
    record: RecordArgs,
    /// Model file for the estimator (default: the model shipped with the repository).
    #[arg(long)]
    model: Option<PathBuf>,
}

/// Where a demo's storage service records (`--record DIR`, `--no-record`).
#[derive(clap::Args, Debug)]
struct RecordArgs {
    /// Where the storage service records the trials.
    #[arg(long = "record", default_value = "wakeline-data")]
    dir: PathBuf,
    /// Do not start the storage service.
    #[arg(long)]
    no_record: bool,
}

impl RecordArgs {
    /// Starts `wakeline-storage run` as node `node` with these zenoh flags, unless `--no-record`.
    fn spawn(&self, node: &str, zenoh: &[String]) -> Result<Option<Service>> {
        if self.no_record {
            return Ok(None);
        }
        let mut args = vec![
            "run".to_string(),
            "--dir".into(),
            self.dir.display().to_string(),
            "--node".into(),
            node.into(),
        ];
        args.extend(zenoh.iter().cloned());
        Ok(Some(Service::spawn(
            "storage",
            &sibling("wakeline-storage")?,
            &args,
        )?))
    }
}

/// The zenoh flags of a local peer listening on and connecting to these endpoints, without
/// multicast scouting (the services' `ZenohArgs`).
fn peer_flags(listen: &[&str], connect: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = vec!["--mode".into(), "peer".into()];
    for e in listen {
        v.extend(["--listen".into(), (*e).to_owned()]);
    }
    for e in connect {
        v.extend(["--connect".into(), (*e).to_owned()]);
    }
    v.push("--no-multicast-scouting".into());
    v
}

/// A sibling binary of this one (same build directory).
fn sibling(name: &str) -> Result<PathBuf> {
    let me = std::env::current_exe().context("locating this executable")?;
    let dir = me.parent().context("executable has no directory")?;
    let p = dir.join(name);
    if !p.exists() {
        bail!(
            "{} not found next to {} (build the workspace: cargo build --release --bins)",
            name,
            me.display()
        );
    }
    Ok(p)
}

struct Service {
    name: &'static str,
    child: Child,
}

/// Services started from now on log warnings and errors only (unless `RUST_LOG` says otherwise):
/// `wakeline formation --quiet`.
static QUIET_SERVICES: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

impl Service {
    fn quiet_from_now() {
        QUIET_SERVICES.store(true, std::sync::atomic::Ordering::Relaxed);
    }

    fn spawn(name: &'static str, bin: &Path, args: &[String]) -> Result<Self> {
        let mut cmd = Command::new(bin);
        if QUIET_SERVICES.load(std::sync::atomic::Ordering::Relaxed)
            && std::env::var_os("RUST_LOG").is_none()
        {
            cmd.env("RUST_LOG", "warn");
        }
        let child = cmd
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        Ok(Self { name, child })
    }

    /// SIGKILL: the service dies as a crashed process does.
    fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, so the service flushes and reports; SIGKILL if it does not stop.
    fn stop(mut self) {
        let pid = self.child.id().to_string();
        let _ = Command::new("kill").args(["-TERM", &pid]).status();
        for _ in 0..50 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        tracing::warn!(service = self.name, "did not stop on SIGTERM; killing");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn demo(a: DemoArgs) -> Result<()> {
    let testbed = sibling("wakeline-testbed")?;
    let edge = sibling("wakeline-edge")?;
    let dir = std::env::temp_dir().join(format!("wakeline-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let link = dir.join("tty");
    let endpoint = format!("tcp/127.0.0.1:{}", a.port);
    println!(
        "wakeline demo: testbed (pty {}) -> edge -> zenoh {endpoint} -> estimator, storage, this monitor",
        link.display()
    );
    println!(
        "  trial: y = {} mm, {} mm/min, {} round trip(s), seed {}, {}x real time\n",
        a.y, a.speed, a.repetitions, a.seed, a.rate
    );
    let mut tb = Service::spawn(
        "testbed",
        &testbed,
        &[
            "serve".into(),
            "--link".into(),
            link.display().to_string(),
            "--rate".into(),
            a.rate.to_string(),
            "--y".into(),
            a.y.to_string(),
            "--speed".into(),
            a.speed.to_string(),
            "--repetitions".into(),
            a.repetitions.to_string(),
            "--seed".into(),
            a.seed.to_string(),
            "--start-delay".into(),
            "1.5".into(),
            // The board stays plugged in after the trial until the demo has stopped the edge.
            "--linger".into(),
            "30".into(),
        ],
    )?;
    // Wait for the pty link before starting the edge.
    for _ in 0..100 {
        if link.exists() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let ed = Service::spawn(
        "edge",
        &edge,
        &[
            "--robot".into(),
            a.robot.clone(),
            "--port".into(),
            link.display().to_string(),
        ]
        .into_iter()
        .chain(peer_flags(&[&endpoint], &[]))
        .collect::<Vec<_>>(),
    )?;
    let storage = a.record.spawn("demo", &peer_flags(&[], &[&endpoint]))?;
    let mut est_args: Vec<String> = vec!["run".into()];
    est_args.extend(peer_flags(&[], &[&endpoint]));
    if let Some(m) = &a.model {
        est_args.extend(["--model".into(), m.display().to_string()]);
    }
    let estimator = Service::spawn("estimator", &sibling("wakeline-estimator")?, &est_args)?;
    let z = ZenohArgs::loopback(vec![], vec![endpoint]);
    let session = z.open().await?;
    let mon = monitor::Monitor::start(&session, wakeline_schema::keys::EVERYTHING).await?;
    // Until the trial stops (or the testbed ends, or Ctrl-C / SIGTERM).
    let stop = wakeline_common::shutdown_signal();
    tokio::pin!(stop);
    let mut tick = 0u32;
    let result = loop {
        tokio::select! {
            _ = &mut stop => break Ok(()),
            _ = tokio::time::sleep(Duration::from_millis(100)) => {
                tick += 1;
                if tick % 5 == 0 {
                    mon.print_line();
                }
                if mon.trial_stopped(&a.robot) {
                    break Ok(());
                }
                match tb.child.try_wait() {
                    Ok(Some(st)) if st.success() => break Ok(()),
                    Ok(Some(st)) => break Err(anyhow::anyhow!("testbed exited with {st}")),
                    Ok(None) => {}
                    Err(e) => break Err(e.into()),
                }
            }
        }
    };
    // The order that leaves nothing to complain about: the edge while its board is still
    // plugged in (the testbed lingers), then the estimator once its last estimates are out, then
    // storage, which has everything by then; the testbed last.
    ed.stop();
    tokio::time::sleep(Duration::from_millis(700)).await;
    mon.print_line();
    estimator.stop();
    if let Some(st) = storage {
        st.stop();
        println!(
            "\nrecorded in {} (wakeline-storage list --dir {}):",
            a.record.dir.display(),
            a.record.dir.display()
        );
        let _ = Command::new(sibling("wakeline-storage")?)
            .args(["list", "--dir"])
            .arg(&a.record.dir)
            .args(["--robot", &a.robot])
            .status();
    }
    let _ = tb.child.kill();
    let _ = tb.child.wait();
    let _ = std::fs::remove_dir_all(&dir);
    wakeline_common::close(session).await?;
    mon.print_summary();
    println!();
    result
}

async fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Demo(a) => demo(a).await,
        Cmd::Retrain(a) => retrain::run(a).await,
        Cmd::Formation(a) => formation::run(a).await,
        Cmd::Pool(a) => pool::run(a).await,
        Cmd::Trial(c) => trial(c).await,
        Cmd::Topic(t) => topic::run(t).await,
        Cmd::View(v) => view::run(v).await,
        Cmd::Monitor {
            key,
            duration,
            zenoh,
        } => {
            let session = zenoh.open().await?;
            let mon = monitor::Monitor::start(&session, &key).await?;
            let deadline =
                duration.map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d.max(0.0)));
            let stop = wakeline_common::shutdown_signal();
            tokio::pin!(stop);
            loop {
                tokio::select! {
                    _ = &mut stop => break,
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {
                        mon.print_line();
                        if deadline.is_some_and(|d| tokio::time::Instant::now() >= d) { break; }
                    }
                }
            }
            mon.print_summary();
            wakeline_common::close(session).await
        }
    }
}

fn main() {
    wakeline_common::run_main("wakeline", run(Cli::parse()));
}
