//! A column of robots served in real time: one emulated Arduino per follower on its own pty
//! (each follower runs its own `wakeline-edge` on it, exactly as a real robot would), the
//! followers' actuators driven by lateral commands on `wakeline/<robot>/cmd/lateral`, and each
//! actuator's status on `wakeline/<robot>/status/actuator`.
//!
//! Robot 0 is the head (the leader, scripted); robot i + 1 follows robot `leaders[i]` (by default
//! robot i: a column; any earlier robot: a tree), `y_mm[i]` behind it, in that robot's wake.

use std::io::{Read, Write};

use serialport::SerialPort;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use serde::Serialize;
use wakeline_common::unix_ns;
use wakeline_schema::{RobotId, ServiceStatus};
use zenoh::Wait;

use crate::column::{
    score, Actuator, ActuatorParams, ColumnTrack, ColumnView, CommandGate, Demand, LeaderPlan,
    LeaderScript, LinkScore,
};
use crate::emulator::Chunk;
use crate::pty::{self, ServeError};
use crate::{Emulator, FaultPlan, Firmware, Simulator, TestbedParams};

/// One column run.
#[derive(Debug, Clone)]
pub struct ColumnConfig {
    /// Head first, then the followers, each after the robot it follows.
    pub robots: Vec<RobotId>,
    /// Per follower (robots − 1 of them), the index in `robots` of the robot it follows, which
    /// comes before it (empty: each follows the one before it, a column).
    pub leaders: Vec<usize>,
    /// Leader's propeller to follower's cylinder, per link (robots − 1 of them), mm.
    pub y_mm: Vec<f64>,
    /// The trial's parameters (still water, spin-up, sensors, jet); `trial.y_mm` is set per link.
    pub params: TestbedParams,
    pub seed: u64,
    pub script: LeaderScript,
    pub actuator: ActuatorParams,
    /// How long the leader moves, s (after still water and spin-up).
    pub duration_s: f64,
    /// Folder of the ptys' links: `<dir>/<robot>.tty`.
    pub dir: PathBuf,
    /// Wall-clock wait before the first byte (time for the edges to open their ports).
    pub start_delay: Duration,
}

impl ColumnConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(2..=16).contains(&self.robots.len()) {
            return Err(format!(
                "{} robots: a column has 2 to 16",
                self.robots.len()
            ));
        }
        if self.y_mm.len() != self.robots.len() - 1 {
            return Err(format!(
                "{} distances for {} links",
                self.y_mm.len(),
                self.robots.len() - 1
            ));
        }
        if !self.leaders.is_empty() {
            if self.leaders.len() != self.robots.len() - 1 {
                return Err(format!(
                    "{} leaders for {} followers",
                    self.leaders.len(),
                    self.robots.len() - 1
                ));
            }
            for (i, l) in self.leaders.iter().enumerate() {
                if *l > i {
                    return Err(format!(
                        "{} follows robot {l}: a follower's leader comes before it",
                        self.robots[i + 1]
                    ));
                }
            }
        }
        for y in &self.y_mm {
            if !(y.is_finite() && (150.0..=600.0).contains(y)) {
                return Err(format!("y = {y} mm: must be in [150, 600]"));
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for r in &self.robots {
            if !seen.insert(r.as_str()) {
                return Err(format!("robot {r} appears twice"));
            }
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 86_400.0) {
            return Err(format!(
                "duration {} s: must be in (0, 86400]",
                self.duration_s
            ));
        }
        self.script.validate()?;
        self.actuator.validate()?;
        self.params.validate().map_err(|e| e.to_string())
    }

    /// The link of the pty robot `r` reads.
    pub fn link(&self, r: &RobotId) -> PathBuf {
        link_path(&self.dir, r)
    }

    /// The index of the robot follower `i` (≥ 1) follows.
    pub fn leader_of(&self, i: usize) -> usize {
        self.leaders.get(i - 1).copied().unwrap_or(i - 1)
    }

    /// When the leader starts moving, s.
    pub fn move_start_s(&self) -> f64 {
        self.params.trial.still_water_s + self.params.trial.spinup_s
    }
}

/// `<dir>/<robot>.tty`.
pub fn link_path(dir: &Path, r: &RobotId) -> PathBuf {
    dir.join(format!("{r}.tty"))
}

/// One follower's command intake and actuation over the run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FollowerReport {
    pub robot: String,
    pub counters: Vec<(String, u64)>,
    /// Sample (the estimate's window end) to actuator, ms, per command applied.
    pub sample_to_actuator_ms: Vec<f64>,
    /// Sample to the command's arrival at the robot, ms.
    pub sample_to_arrival_ms: Vec<f64>,
    /// Each time the robot went to hold: (simulator time s, ms after the newest command's
    /// validity ended).
    pub holds: Vec<(f64, f64)>,
    /// Each time it resumed: simulator time, s.
    pub resumes: Vec<f64>,
}

/// What a column run did.
#[derive(Debug)]
pub struct ColumnReport {
    pub track: ColumnTrack,
    /// (follower, leader) by robot index, one per follower.
    pub links: Vec<(usize, usize)>,
    pub followers: Vec<FollowerReport>,
    pub move_start_s: f64,
    pub end_s: f64,
    pub samples_sent: u64,
    pub samples_dropped: u64,
}

impl ColumnReport {
    /// RMS of each follower's true offset from the robot ahead from `settle_s` after the
    /// leader starts to the end.
    pub fn scores(&self, settle_s: f64) -> Vec<LinkScore> {
        score(
            &self.track,
            &self.links,
            self.move_start_s + settle_s,
            self.end_s,
        )
    }

    /// The true positions as CSV: `t_s` then one column per robot (mm).
    pub fn truth_csv(&self, robots: &[RobotId]) -> String {
        let mut s = String::from("t_s");
        for r in robots {
            s.push_str(&format!(",{r}"));
        }
        s.push('\n');
        for k in 0..self.track.len() {
            s.push_str(&format!("{:.3}", k as f64 * self.track.dt()));
            for i in 0..self.track.robots() {
                s.push_str(&format!(",{:.3}", self.track.positions(i)[k]));
            }
            s.push('\n');
        }
        s
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ColumnError {
    #[error("invalid column: {0}")]
    Config(String),
    #[error(transparent)]
    Serve(#[from] ServeError),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

struct Follower {
    robot: RobotId,
    emu: Emulator,
    port: pty::Port,
    pending: Option<Chunk>,
    act: Actuator,
    gate: Arc<Mutex<CommandGate>>,
    last_accepted: u64,
    was_holding: bool,
    report: FollowerReport,
    _sub: zenoh::pubsub::Subscriber<()>,
}

/// Runs the column in real time until the leader's script ends or `stop` returns true.
pub fn serve_column(
    cfg: &ColumnConfig,
    session: &zenoh::Session,
    stop: &dyn Fn() -> bool,
) -> Result<ColumnReport, ColumnError> {
    cfg.validate().map_err(ColumnError::Config)?;
    let period = cfg.params.sensors.frame_period_s;
    let move_start = cfg.move_start_s();
    let end_s = move_start + cfg.duration_s;
    let plan = LeaderPlan::new(&cfg.script, move_start, end_s, cfg.actuator.max_accel_mm_s2);
    let n = cfg.robots.len();
    let track = Arc::new(RwLock::new(ColumnTrack::new(n, period)));
    let zerr = |e: zenoh::Error| ColumnError::Zenoh(e.to_string());
    let mut followers = Vec::with_capacity(n - 1);
    for i in 1..n {
        let robot = cfg.robots[i].clone();
        let mut p = cfg.params.clone();
        p.trial.y_mm = cfg.y_mm[i - 1];
        let view = ColumnView {
            track: track.clone(),
            leader: cfg.leader_of(i),
            me: i,
            end_s,
        };
        // Every follower its own realisation (offsets, drift, turbulence, PROMs).
        let sim = Simulator::in_column(p, cfg.seed.wrapping_mul(1009).wrapping_add(i as u64), view)
            .map_err(|e| ColumnError::Config(e.to_string()))?;
        let emu = Emulator::new(Firmware::new(sim), FaultPlan::default());
        let mut port = pty::plug(&link_path(&cfg.dir, &robot))?;
        // A follower whose edge died must not stall the column: a full pty drops its frames
        // (counted) instead of blocking the loop every robot shares.
        port.master
            .set_timeout(Duration::from_millis(2))
            .map_err(ServeError::Pty)?;
        let gate = Arc::new(Mutex::new(CommandGate::new(robot.as_str())));
        let g = gate.clone();
        let sub = session
            .declare_subscriber(robot.cmd_lateral())
            .callback(move |s: zenoh::sample::Sample| {
                let now = unix_ns();
                let enc = s.encoding().to_string();
                let bytes = s.payload().to_bytes();
                let mut g = g.lock().unwrap_or_else(|e| e.into_inner());
                if let Err(why) = g.offer(&enc, &bytes, now) {
                    tracing::debug!(?why, "lateral command refused");
                }
            })
            .wait()
            .map_err(zerr)?;
        followers.push(Follower {
            report: FollowerReport {
                robot: robot.to_string(),
                ..FollowerReport::default()
            },
            robot,
            emu,
            port,
            pending: None,
            act: Actuator::default(),
            gate,
            last_accepted: 0,
            was_holding: true,
            _sub: sub,
        });
    }
    let mut tokens = Vec::new();
    for f in &followers {
        let key = f
            .robot
            .alive("actuator")
            .map_err(|e| ColumnError::Config(e.to_string()))?;
        tokens.push(
            session
                .liveliness()
                .declare_token(key)
                .wait()
                .map_err(zerr)?,
        );
    }
    tracing::info!(robots = n, end_s, "column plugged in");
    std::thread::sleep(cfg.start_delay);
    let started = Instant::now();
    let wall0 = Instant::now();
    let (mut sent, mut dropped) = (0u64, 0u64);
    let mut cmd = [0u8; 64];
    let mut next_status = 0.0;
    let substeps = 20;
    let frames = (end_s / period).floor() as u64 + 1;
    let mut xs = vec![0.0; n];
    let mut vs = vec![0.0; n];
    for k in 0..frames {
        if stop() {
            break;
        }
        let t = k as f64 * period;
        if let Some(wait) = Duration::from_secs_f64(t).checked_sub(wall0.elapsed()) {
            std::thread::sleep(wait);
        }
        let now = unix_ns();
        // The world at t: the leader from its plan, each follower under its newest valid command.
        (xs[0], vs[0]) = plan.at(t);
        for (i, f) in followers.iter_mut().enumerate() {
            let mut g = f.gate.lock().unwrap_or_else(|e| e.into_inner());
            let demand = if k == 0 { Demand::Hold } else { g.demand(now) };
            if g.accepted != f.last_accepted && demand != Demand::Hold {
                f.last_accepted = g.accepted;
                if let Some((basis, arrived)) = g.active_basis {
                    f.report
                        .sample_to_actuator_ms
                        .push(now.saturating_sub(basis) as f64 * 1e-6);
                    f.report
                        .sample_to_arrival_ms
                        .push(arrived.saturating_sub(basis) as f64 * 1e-6);
                }
            }
            if g.holding && !f.was_holding {
                let late_ms = (now as f64 - g.valid_until_ns as f64) * 1e-6;
                f.report.holds.push((t, late_ms));
            } else if !g.holding && f.was_holding {
                f.report.resumes.push(t);
            }
            f.was_holding = g.holding;
            drop(g);
            if k > 0 {
                for _ in 0..substeps {
                    f.act
                        .step(&cfg.actuator, demand, period / f64::from(substeps));
                }
            }
            xs[i + 1] = f.act.x_mm;
            vs[i + 1] = f.act.v_mm_s;
        }
        track
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .push(&xs, &vs);
        // Each follower's Arduino: every frame due by t (a sample only once the world is at t).
        for f in followers.iter_mut() {
            loop {
                let chunk = match f.pending.take() {
                    Some(c) => c,
                    None => {
                        if f.emu.firmware().simulator().next_time() > t + 1e-9 {
                            break;
                        }
                        match f.emu.next_chunk() {
                            Some(c) => c,
                            None => break,
                        }
                    }
                };
                if chunk.t_s > t + 1e-9 {
                    f.pending = Some(chunk);
                    break;
                }
                let ok = f.port.master.write_all(&chunk.bytes).is_ok();
                if chunk.sample.is_some() {
                    if ok {
                        sent += 1;
                    } else {
                        dropped += 1;
                    }
                }
            }
            if let Ok(avail) = f.port.master.bytes_to_read() {
                if avail > 0 {
                    let take = (avail as usize).min(cmd.len());
                    if let Ok(got) = f.port.master.read(&mut cmd[..take]) {
                        f.emu.receive(&cmd[..got]);
                    }
                }
            }
        }
        if t >= next_status {
            next_status = t + 1.0;
            for f in &followers {
                let g = f.gate.lock().unwrap_or_else(|e| e.into_inner());
                let mut counters = g.counters();
                let holding = g.holding;
                drop(g);
                counters.push(("frames", k));
                let st = wakeline_common::service_status(
                    "actuator",
                    f.robot.as_str(),
                    started,
                    if holding { "holding" } else { "following" }.into(),
                    &counters,
                );
                if let Ok(key) = f.robot.status("actuator") {
                    let _ = session
                        .put(key, wakeline_schema::encode(&st))
                        .encoding(wakeline_common::encoding::<ServiceStatus>())
                        .wait();
                }
            }
        }
    }
    drop(tokens);
    let track = track.read().unwrap_or_else(|e| e.into_inner()).clone();
    let followers = followers
        .into_iter()
        .map(|f| {
            let g = f.gate.lock().unwrap_or_else(|e| e.into_inner());
            let mut r = f.report;
            r.counters = g
                .counters()
                .into_iter()
                .map(|(k, v)| (k.to_owned(), v))
                .collect();
            r
        })
        .collect();
    Ok(ColumnReport {
        track,
        links: (1..n).map(|i| (i, cfg.leader_of(i))).collect(),
        followers,
        move_start_s: move_start,
        end_s,
        samples_sent: sent,
        samples_dropped: dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(robots: &[&str], leaders: Vec<usize>) -> ColumnConfig {
        ColumnConfig {
            robots: robots
                .iter()
                .map(|r| RobotId::new(r).expect("id"))
                .collect(),
            leaders,
            y_mm: vec![250.0; robots.len() - 1],
            params: TestbedParams::default(),
            seed: 1,
            script: LeaderScript::Sweep {
                amplitude_mm: 100.0,
                speeds_mm_min: vec![600.0],
                dwell_s: 2.0,
            },
            actuator: ActuatorParams::default(),
            duration_s: 10.0,
            dir: std::env::temp_dir(),
            start_delay: Duration::ZERO,
        }
    }

    #[test]
    fn a_tree_follows_its_leaders_and_a_bad_one_is_refused() {
        let robots = ["lead", "left", "right", "left2", "right2"];
        let tree = config(&robots, vec![0, 0, 1, 2]);
        tree.validate().expect("a tree under one head");
        assert_eq!(
            (1..5).map(|i| tree.leader_of(i)).collect::<Vec<_>>(),
            [0, 0, 1, 2]
        );
        // The default is a column.
        let column = config(&robots, vec![]);
        column.validate().expect("a column");
        assert_eq!(
            (1..5).map(|i| column.leader_of(i)).collect::<Vec<_>>(),
            [0, 1, 2, 3]
        );
        // A leader after its follower (or itself), or one leader too few, is refused.
        assert!(config(&robots, vec![0, 3, 1, 2]).validate().is_err());
        assert!(config(&robots, vec![0, 2, 1, 2]).validate().is_err());
        assert!(config(&robots, vec![0, 0, 1]).validate().is_err());
    }
}
