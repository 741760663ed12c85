//! wakeline-edge: reads the ALL Arduino over serial (or a recorded byte stream) and publishes
//! pressure, range, trial events and status on zenoh. Built with the `sim` feature (development
//! and tests), it can also read the simulated testbed in process (`--simulate`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, ValueEnum};
use wakeline_common::ZenohArgs;
use wakeline_edge::link::LinkSpec;
use wakeline_edge::service::{self, EdgeConfig};
use wakeline_schema::RobotId;
use zenoh::qos::CongestionControl;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Congestion {
    /// Never drop a sample; a stuck network back-pressures the edge.
    Block,
    /// Drop when the network is congested.
    Drop,
}

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-edge",
    version,
    about = "Edge acquisition service: ALL Arduino (serial) -> MS5837 compensation -> debiasing -> zenoh"
)]
struct Cli {
    /// Robot that carries the ALL ([a-z0-9_-]).
    #[arg(long, default_value = "follower")]
    robot: String,
    /// Serial port of the Arduino (or the emulator's pty link).
    #[arg(long, conflicts_with = "replay")]
    port: Option<PathBuf>,
    /// Baud rate.
    #[arg(long, default_value_t = 115_200)]
    baud: u32,
    /// Replay a byte stream recorded with `wakeline-testbed dump`, at full speed.
    #[arg(long)]
    replay: Option<PathBuf>,
    #[command(flatten)]
    sim: SimArgs,
    /// Laser range at x = 0, mm.
    #[arg(long, default_value_t = 400.0)]
    laser_centre: f64,
    /// Baseline length when the stream carries no trial markers, s (at 50 Hz).
    #[arg(long, default_value_t = 5.0)]
    baseline_s: f64,
    /// Status period, s.
    #[arg(long, default_value_t = 1.0)]
    status_interval: f64,
    /// Silence before the board is poked, s.
    #[arg(long, default_value_t = 1.0)]
    stall_timeout: f64,
    /// Silence before the port is re-opened, s.
    #[arg(long, default_value_t = 5.0)]
    reconnect_after: f64,
    /// Keep retrying if the port is missing at start-up.
    #[arg(long)]
    wait_for_port: bool,
    /// At start-up, wait up to this long for a subscriber of the trial events and pressure
    /// (what is published before a subscription reaches this session is lost), s; 0: no wait.
    #[arg(long, default_value_t = 2.0)]
    wait_subscribers: f64,
    /// What zenoh does under congestion.
    #[arg(long, value_enum, default_value = "block")]
    congestion: Congestion,
    /// Public key file(s) of trial controllers: obey only remote trial events signed by one of
    /// them (`wakeline trial --sign`), recent and not replayed. The board's own markers need no
    /// signature. Repeatable.
    #[arg(long = "trust")]
    trust: Vec<PathBuf>,
    /// With --trust: how far a signed event's time may be from this host's clock, s.
    #[arg(long, default_value_t = 30.0)]
    trial_max_skew: f64,
    /// With --trust: the file keeping the newest signed trial event obeyed, so a captured event
    /// replayed after a restart is refused (default: `$STATE_DIRECTORY`, else
    /// ~/.local/state/wakeline/edge-<robot>-trial-gate.json).
    #[arg(long)]
    trial_state: Option<PathBuf>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// The in-process simulated testbed (the `sim` feature).
#[cfg(feature = "sim")]
#[derive(clap::Args, Debug)]
struct SimArgs {
    /// Use the in-process simulated testbed instead of a serial port.
    #[arg(long, conflicts_with_all = ["port", "replay"])]
    simulate: bool,
    /// Simulation: simulated seconds per wall second (0 = as fast as possible).
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Simulation: the trial (used with --simulate).
    #[command(flatten)]
    trial: wakeline_testbed::cli::TrialArgs,
}

#[cfg(feature = "sim")]
impl SimArgs {
    fn link(&self) -> Result<Option<LinkSpec>> {
        if !self.simulate {
            return Ok(None);
        }
        if !(self.rate >= 0.0 && self.rate.is_finite()) {
            bail!("--rate must be a non-negative number");
        }
        Ok(Some(LinkSpec::Simulated {
            params: Box::new(self.trial.params()?),
            seed: self.trial.seed,
            faults: self.trial.faults()?,
            rate: self.rate,
        }))
    }
}

/// This build reads serial ports and recordings only.
#[cfg(not(feature = "sim"))]
#[derive(clap::Args, Debug)]
struct SimArgs {}

#[cfg(not(feature = "sim"))]
impl SimArgs {
    fn link(&self) -> Result<Option<LinkSpec>> {
        Ok(None)
    }
}

/// What to say when no source is given.
const NO_SOURCE: &str = if cfg!(feature = "sim") {
    "say where the data comes from: --port PATH, --simulate or --replay FILE"
} else {
    "say where the data comes from: --port PATH or --replay FILE"
};

fn secs(name: &str, v: f64) -> Result<Duration> {
    if !(v.is_finite() && v > 0.0) {
        bail!("--{name} must be a positive number of seconds, got {v}");
    }
    Ok(Duration::from_secs_f64(v))
}

fn config(cli: &Cli) -> Result<EdgeConfig> {
    let robot = RobotId::new(&cli.robot)?;
    let link = if let Some(sim) = cli.sim.link()? {
        sim
    } else if let Some(path) = &cli.replay {
        LinkSpec::Replay { path: path.clone() }
    } else if let Some(path) = &cli.port {
        LinkSpec::Serial {
            path: path.clone(),
            baud: cli.baud,
        }
    } else {
        bail!("{NO_SOURCE}");
    };
    link.validate()?;
    // Local arguments before the network: a missing recording or port is named as such, not
    // hidden behind a zenoh connection error.
    match &link {
        LinkSpec::Replay { path } => {
            std::fs::File::open(path)
                .map_err(|e| anyhow::anyhow!("recording {}: {e}", path.display()))?;
        }
        LinkSpec::Serial { path, .. } if !cli.wait_for_port && !path.exists() => {
            bail!(
                "serial port {}: no such device (--wait-for-port waits for it)",
                path.display()
            );
        }
        _ => {}
    }
    let mut cfg = EdgeConfig::new(robot, link);
    cfg.laser_centre_mm = cli.laser_centre;
    cfg.fallback_baseline_samples =
        (secs("baseline-s", cli.baseline_s)?.as_secs_f64() * 50.0).round() as u64;
    cfg.status_interval = secs("status-interval", cli.status_interval)?;
    cfg.stall_timeout = secs("stall-timeout", cli.stall_timeout)?;
    cfg.reconnect_after = secs("reconnect-after", cli.reconnect_after)?;
    cfg.wait_for_port = cli.wait_for_port;
    if !(cli.wait_subscribers.is_finite() && cli.wait_subscribers >= 0.0) {
        bail!("--wait-subscribers must be a non-negative number of seconds");
    }
    cfg.subscriber_wait = Duration::from_secs_f64(cli.wait_subscribers);
    cfg.congestion = match cli.congestion {
        Congestion::Block => CongestionControl::Block,
        Congestion::Drop => CongestionControl::Drop,
    };
    if !cli.trust.is_empty() {
        let t = wakeline_trust::TrustSet::read(&cli.trust).context("--trust")?;
        tracing::info!(keys = ?t.names(), "obeying only remote trial events signed by these keys");
        cfg.trust = Some(t);
        cfg.trial_state = cli.trial_state.clone().or_else(|| {
            wakeline_common::state::default_path(&format!("edge-{}-trial-gate.json", cfg.robot))
        });
    }
    cfg.trial_max_skew = secs("trial-max-skew", cli.trial_max_skew)?;
    Ok(cfg)
}

async fn run(cli: Cli) -> Result<()> {
    let cfg = config(&cli)?;
    let session = cli.zenoh.open_connected().await?;
    let shutdown = wakeline_common::Shutdown::on_signal();
    let report = service::run(cfg, &session, shutdown).await?;
    tracing::info!(
        frames = report.frames.frames,
        samples = report.acq.samples,
        corrupt = report.frames.corrupt(),
        lost = report.acq.lost_frames,
        resets = report.acq.resets,
        reconnects = report.acq.reconnects,
        "edge stopped"
    );
    wakeline_common::close(session).await
}

fn main() {
    wakeline_common::run_main("wakeline-edge", run(Cli::parse()));
}
