//! The edge's run loop: open the link, stream it through the acquisition onto zenoh, survive
//! silence (stall → poke the board → reconnect) and loss (reconnect with backoff), publish status
//! and hold a liveliness token; stop cleanly when asked.

use std::io::ErrorKind;
use std::time::{Duration, Instant};

use anyhow::Result;
use wakeline_common::{Presence, Shutdown};
use wakeline_schema::{RobotId, ServiceStatus, TrialEvent};
use zenoh::qos::CongestionControl;

use crate::acquire::{AcqConfig, AcqCounters, Acquisition};
use crate::frame::FrameCounters;
use crate::link::LinkSpec;
use crate::publish::ZenohSink;
use crate::trial_gate::TrialGate;

#[derive(Debug, Clone)]
pub struct EdgeConfig {
    pub robot: RobotId,
    pub node: String,
    pub link: LinkSpec,
    pub laser_centre_mm: f64,
    /// Baseline length when no trial markers arrive, samples.
    pub fallback_baseline_samples: u64,
    pub status_interval: Duration,
    /// Silence after which the board is poked (PROM request) and a stall counted.
    pub stall_timeout: Duration,
    /// Silence after which the link is re-opened.
    pub reconnect_after: Duration,
    pub max_backoff: Duration,
    pub congestion: CongestionControl,
    /// Keep retrying when the port is missing at start-up (otherwise: a clear error and exit).
    pub wait_for_port: bool,
    /// Stop when the link reports end of stream (simulation, replay) instead of reconnecting.
    pub exit_at_end: bool,
    /// At start-up, wait up to this long for a subscriber of the trial events and the pressure
    /// (a storage node, an estimator) and for this session's peer links to settle: a
    /// subscription declared elsewhere reaches a new session a moment after it connects, and
    /// what is put before that, or while gossip links come up, can be lost. Zero: do not wait.
    pub subscriber_wait: Duration,
    /// Obey only remote trial events signed by one of these keys (None: every event that
    /// decodes; see `control`).
    pub trust: Option<wakeline_trust::TrustSet>,
    /// How far a signed event's host time may be from this host's clock.
    pub trial_max_skew: Duration,
    /// Where the replay guard of signed trial events is kept across restarts (None: memory).
    pub trial_state: Option<std::path::PathBuf>,
}

impl EdgeConfig {
    pub fn new(robot: RobotId, link: LinkSpec) -> Self {
        let exit_at_end = !matches!(link, LinkSpec::Serial { .. });
        Self {
            robot,
            node: hostname(),
            link,
            laser_centre_mm: 400.0,
            fallback_baseline_samples: 250,
            status_interval: Duration::from_secs(1),
            stall_timeout: Duration::from_secs(1),
            reconnect_after: Duration::from_secs(5),
            max_backoff: Duration::from_secs(5),
            congestion: CongestionControl::Block,
            wait_for_port: false,
            exit_at_end,
            subscriber_wait: Duration::from_secs(2),
            trust: None,
            trial_max_skew: Duration::from_secs(30),
            trial_state: None,
        }
    }
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .map(|s| s.trim().to_owned())
        .unwrap_or_else(|_| "edge".into())
}

/// What a finished run saw.
#[derive(Debug, Clone, Copy, Default)]
pub struct EdgeReport {
    pub frames: FrameCounters,
    pub acq: AcqCounters,
    pub publish_errors: u64,
}

fn status(
    presence: &Presence,
    state: &str,
    acq: &Acquisition,
    publish_errors: u64,
) -> ServiceStatus {
    let f = acq.frame_counters();
    let a = acq.counters;
    presence.status(
        state,
        &[
            ("bytes", f.bytes),
            ("frames", f.frames),
            ("samples", a.samples),
            ("crc_errors", f.crc_errors),
            ("cobs_errors", f.cobs_errors),
            ("length_errors", f.length_errors),
            ("unknown_frames", f.unknown_types),
            ("overflows", f.overflows),
            ("gaps", a.gaps),
            ("lost_frames", a.lost_frames),
            ("duplicates", a.duplicates),
            ("resets", a.resets),
            ("reconnects", a.reconnects),
            ("stalls", a.stalls),
            ("prom_errors", a.prom_errors),
            ("uncalibrated", a.uncalibrated),
            ("sensor_faults", a.sensor_faults),
            ("faulty_readings", a.faulty_readings),
            ("bad_hellos", a.bad_hellos),
            ("sensor_count_changes", a.sensor_count_changes),
            ("prom_changes", a.prom_changes),
            ("counter_outliers", a.counter_outliers),
            ("resyncs", a.resyncs),
            ("trial_events", a.trial_events),
            ("trial_events_refused", a.trial_events_refused),
            ("epoch", u64::from(a.epoch)),
            ("publish_errors", publish_errors),
        ],
    )
}

/// Runs the edge until `shutdown` is set (or the stream ends, for simulation and replay).
pub async fn run(
    cfg: EdgeConfig,
    session: &zenoh::Session,
    shutdown: Shutdown,
) -> Result<EdgeReport> {
    cfg.link.validate()?;
    let sink = ZenohSink::new(session, &cfg.robot, cfg.congestion).await?;
    if !cfg.subscriber_wait.is_zero()
        && !sink
            .wait_for_subscribers(session, cfg.subscriber_wait)
            .await
    {
        tracing::info!(
            waited_s = cfg.subscriber_wait.as_secs_f64(),
            "no subscriber of the trial events and pressure yet; publishing anyway"
        );
    }
    let presence = Presence::declare(
        session,
        "edge",
        &cfg.node,
        cfg.robot.status("edge")?,
        cfg.robot.alive("edge")?,
        cfg.status_interval,
    )
    .await?;
    // Trial events from the trial controller (not our own publications) drive the baseline too,
    // once the gate admits them; a refusal goes to the loop as its reason, to be counted.
    let (trial_tx, trial_rx) = std::sync::mpsc::channel::<Result<TrialEvent, String>>();
    let mut gate = TrialGate::new(cfg.trust.clone(), cfg.trial_max_skew);
    if let Some(p) = &cfg.trial_state {
        gate = gate
            .with_state(p.clone())
            .map_err(|e| anyhow::anyhow!("--trial-state: {e}"))?;
    }
    let gate = std::sync::Mutex::new(gate);
    let _trial_sub = session
        .declare_subscriber(cfg.robot.trial())
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |s| {
            let attachment = s.attachment().map(|a| a.to_bytes());
            let verdict = match gate.lock() {
                Ok(mut g) => g.admit(
                    s.key_expr().as_str(),
                    &s.encoding().to_string(),
                    &s.payload().to_bytes(),
                    attachment.as_deref(),
                    wakeline_common::unix_ns(),
                ),
                Err(_) => Err("trial gate poisoned".into()),
            };
            let _ = trial_tx.send(verdict);
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to trial events: {e}"))?;
    tracing::info!(robot = %cfg.robot, link = %cfg.link.describe(), "edge running");
    let report = tokio::task::spawn_blocking(move || {
        acquisition_loop(cfg, sink, presence, shutdown, trial_rx)
    })
    .await
    .map_err(|e| anyhow::anyhow!("acquisition thread failed: {e}"))??;
    Ok(report)
}

/// How long a board may stay silent after its port is opened before it counts as stalled.
const BOOT_SILENCE: Duration = Duration::from_secs(3);

fn acquisition_loop(
    cfg: EdgeConfig,
    mut sink: ZenohSink<'static>,
    mut presence: Presence,
    shutdown: Shutdown,
    trials: std::sync::mpsc::Receiver<Result<TrialEvent, String>>,
) -> Result<EdgeReport> {
    let mut acq = Acquisition::new(AcqConfig {
        robot: cfg.robot.clone(),
        laser_centre_mm: cfg.laser_centre_mm,
        fallback_baseline_samples: cfg.fallback_baseline_samples,
    });
    let mut first = true;
    let mut backoff = Duration::from_millis(100);
    let mut open_failures = 0u64;
    let mut buf = vec![0u8; 4096];
    'outer: while !shutdown.is_set() {
        let mut link = match cfg.link.open() {
            Ok(l) => l,
            Err(e) if e.is_permanent() || (first && !cfg.wait_for_port) => return Err(e.into()),
            Err(e) => {
                // One warning per outage; the retries after it are debug lines (the status key
                // says "reconnecting" all along).
                open_failures += 1;
                if open_failures == 1 {
                    tracing::warn!(error = %e, "cannot open link; retrying (up to every {:?})", cfg.max_backoff);
                } else {
                    tracing::debug!(error = %e, retry_in = ?backoff, attempt = open_failures, "cannot open link");
                }
                let st = status(&presence, "reconnecting", &acq, sink.publish_errors);
                presence.publish(&st);
                shutdown.sleep(backoff);
                backoff = (backoff * 2).min(cfg.max_backoff);
                continue;
            }
        };
        if !first {
            acq.counters.reconnects += 1;
            tracing::info!(
                reconnects = acq.counters.reconnects,
                failed_attempts = open_failures,
                "link re-opened"
            );
            acq.link_restarted(&mut sink);
        }
        first = false;
        open_failures = 0;
        backoff = Duration::from_millis(100);
        let mut last_data = Instant::now();
        // Opening a USB Arduino's port resets it (DTR): its bootloader keeps it silent for up to
        // about 2 s, so the first silence after an open is not yet a stall.
        let mut heard = false;
        let mut stalled = false;
        let mut state = "streaming";
        loop {
            if shutdown.is_set() {
                break 'outer;
            }
            while let Ok(verdict) = trials.try_recv() {
                match verdict {
                    Ok(e) => acq.external_trial_event(&e),
                    Err(why) => {
                        acq.counters.trial_events_refused += 1;
                        tracing::warn!(why = %why, refused = acq.counters.trial_events_refused, "ignoring a remote trial event");
                    }
                }
            }
            match link.read(&mut buf) {
                Ok(0) if cfg.exit_at_end => {
                    tracing::info!("end of stream");
                    break 'outer;
                }
                Ok(0) => {
                    tracing::warn!("link closed");
                    break;
                }
                Ok(n) => {
                    acq.push(&buf[..n], wakeline_common::unix_ns(), &mut sink);
                    last_data = Instant::now();
                    heard = true;
                    stalled = false;
                    state = "streaming";
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        ErrorKind::TimedOut | ErrorKind::WouldBlock | ErrorKind::Interrupted
                    ) =>
                {
                    let silence = last_data.elapsed();
                    let stall_after = if heard {
                        cfg.stall_timeout
                    } else {
                        cfg.stall_timeout.max(BOOT_SILENCE)
                    };
                    if silence > stall_after && !stalled {
                        stalled = true;
                        state = "stalled";
                        acq.counters.stalls += 1;
                        tracing::warn!(silence = ?silence, "no data from the board; poking it");
                        acq.request_prom(&mut sink);
                    }
                    if silence > cfg.reconnect_after {
                        tracing::warn!(silence = ?silence, "still no data; re-opening the link");
                        break;
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "link lost");
                    break;
                }
            }
            for c in sink.commands.drain(..) {
                if let Err(e) = link.write_all(&c) {
                    tracing::debug!(error = %e, "command not sent");
                }
            }
            if presence.due() {
                let st = status(&presence, state, &acq, sink.publish_errors);
                presence.publish(&st);
            }
        }
        sink.commands.clear();
        drop(link);
        let st = status(&presence, "reconnecting", &acq, sink.publish_errors);
        presence.publish(&st);
        shutdown.sleep(backoff);
    }
    let st = status(&presence, "stopped", &acq, sink.publish_errors);
    presence.publish(&st);
    Ok(EdgeReport {
        frames: acq.frame_counters(),
        acq: acq.counters,
        publish_errors: sink.publish_errors,
    })
}
