//! The formation service: per link, the follower's estimates in, lateral commands out; the
//! column's state and each link's health on `wakeline/formation/<name>/state`.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Result;
use wakeline_common::unix_ns;
use wakeline_schema::keys::{self, parse_robot_key, RobotTopic};
use wakeline_schema::{
    Estimate, FollowMode, FormationSpec, FormationState, LateralCommand, LateralTarget, LinkState,
    RobotId, RobotPlace,
};

use crate::control::{Ahead, ControlConfig, LinkController, Measurement, Mode};
use crate::spec::Formation;

/// How the service runs.
/// The largest jump of an estimate's sequence number a link takes at once (a minute of samples
/// at 50 Hz); a larger one waits for the next estimate to confirm it.
pub const MAX_SEQ_JUMP: u64 = 3_000;

#[derive(Debug, Clone)]
pub struct FormationConfig {
    pub formation: Formation,
    pub control: ControlConfig,
    /// false: watch and publish the state, but send no command (open loop).
    pub closed_loop: bool,
    /// Accept a new spec published on `wakeline/formation/<name>/spec` by others.
    pub follow_spec_key: bool,
    /// Fault injection for testbed runs: hold each estimate of these robots this long before
    /// taking it, as a slow link would (its sample time unchanged).
    pub delay_estimates: BTreeMap<String, Duration>,
}

/// What the service did.
#[derive(Debug, Clone, Default)]
pub struct FormationReport {
    pub counters: BTreeMap<&'static str, u64>,
    /// Per follower: the estimate's sample to its arrival here, ms.
    pub sample_to_estimate_ms: BTreeMap<String, Vec<f64>>,
    /// Per follower: the estimate's sample to the command sent, ms.
    pub sample_to_command_ms: BTreeMap<String, Vec<f64>>,
}

/// How long the lower envelope of (arrival − sample time) looks back, s.
const CLOCK_WINDOW_S: f64 = 10.0;

struct Link {
    robot: RobotId,
    /// The robot it follows.
    leader: String,
    ctl: LinkController,
    /// (arrival, arrival − sample time) of the last `CLOCK_WINDOW_S`, s.
    sample_ages: std::collections::VecDeque<(f64, f64)>,
    /// Host time of the newest estimate's sample, ns.
    last_sample_ns: u64,
    last_seq: wakeline_common::SeqGuard,
    seq: u64,
}

struct Inner {
    formation: Formation,
    /// (follower, leader) per link, heads first: the order a tick runs them in.
    order: Vec<(String, String)>,
    links: BTreeMap<String, Link>,
    alive: BTreeSet<String>,
    counters: BTreeMap<&'static str, u64>,
    lat: BTreeMap<String, Vec<f64>>,
    est_lat: BTreeMap<String, Vec<f64>>,
}

const COUNTERS: [&str; 9] = [
    "estimates_received",
    "estimates_used",
    "estimates_refused_malformed",
    "estimates_refused_mismatch",
    "estimates_refused_invalid",
    "estimates_other_robot",
    "commands_sent",
    "stale_events",
    "specs_refused",
];

fn secs(ns: u64) -> f64 {
    ns as f64 * 1e-9
}

impl Inner {
    fn new(formation: Formation, control: &ControlConfig) -> Result<Self> {
        let mut s = Self {
            formation: formation.clone(),
            order: Vec::new(),
            links: BTreeMap::new(),
            alive: BTreeSet::new(),
            counters: COUNTERS.iter().map(|c| (*c, 0)).collect(),
            lat: BTreeMap::new(),
            est_lat: BTreeMap::new(),
        };
        s.set_formation(formation, control)?;
        Ok(s)
    }

    /// A new spec: links that stay keep their controller, new ones start stale.
    fn set_formation(&mut self, f: Formation, control: &ControlConfig) -> Result<()> {
        let now = secs(unix_ns());
        let mut links = BTreeMap::new();
        for l in f.links() {
            let link = match self.links.remove(&l.follower) {
                Some(old) => Link {
                    leader: l.leader.clone(),
                    ..old
                },
                None => Link {
                    robot: RobotId::new(&l.follower)?,
                    leader: l.leader.clone(),
                    ctl: LinkController::new(control.clone(), now),
                    sample_ages: Default::default(),
                    last_sample_ns: 0,
                    last_seq: wakeline_common::SeqGuard::new(MAX_SEQ_JUMP),
                    seq: 0,
                },
            };
            links.insert(l.follower.clone(), link);
        }
        self.links = links;
        self.order = f
            .robots()
            .into_iter()
            .filter_map(|r| {
                let leader = f.chain(&r).ok()?.first()?.leader.clone();
                Some((r, leader))
            })
            .collect();
        self.formation = f;
        Ok(())
    }

    fn bump(&mut self, c: &'static str) {
        *self.counters.entry(c).or_insert(0) += 1;
    }

    /// One estimate payload from `key`.
    fn estimate(&mut self, key: &str, encoding: &str, bytes: &[u8], now_ns: u64) {
        self.bump("estimates_received");
        let Ok((robot, RobotTopic::Estimate)) = parse_robot_key(key) else {
            self.bump("estimates_refused_mismatch");
            return;
        };
        let e: Estimate = match wakeline_schema::decode_with_encoding(encoding, bytes) {
            Ok(e) => e,
            Err(err) => {
                tracing::debug!(key, error = %err, "estimate refused");
                self.bump("estimates_refused_malformed");
                return;
            }
        };
        if e.robot != robot.as_str() {
            self.bump("estimates_refused_mismatch");
            return;
        }
        let x = e.single.x_mm;
        let plausible_time = e.host_time_ns <= now_ns.saturating_add(1_000_000_000)
            && e.host_time_ns.saturating_add(10_000_000_000) >= now_ns;
        if !(x.is_finite() && x.abs() <= 1000.0 && plausible_time) {
            self.bump("estimates_refused_invalid");
            return;
        }
        let Some((name, mut link)) = self.links.remove_entry(robot.as_str()) else {
            self.bump("estimates_other_robot");
            return;
        };
        self.take(&mut link, &e, now_ns);
        self.links.insert(name, link);
    }

    /// A valid estimate for `link` (out of the map, so that its leader's link can be read).
    fn take(&mut self, link: &mut Link, e: &Estimate, now_ns: u64) {
        // Never go back in time; an older estimate (reordered, replayed) is refused, and so is one
        // whose number jumps far until the next confirms it (a forged number never wedges a link).
        match link.last_seq.check(e.epoch, e.seq) {
            wakeline_common::SeqStep::Duplicate => {
                self.bump("estimates_refused_invalid");
                return;
            }
            wakeline_common::SeqStep::Outlier => {
                self.bump("estimates_refused_seq_outlier");
                return;
            }
            _ => {}
        }
        link.last_sample_ns = e.host_time_ns;
        let (arrival, sample) = (secs(now_ns), secs(e.host_time_ns));
        link.sample_ages.push_back((arrival, arrival - sample));
        while link
            .sample_ages
            .front()
            .is_some_and(|d| d.0 < arrival - CLOCK_WINDOW_S)
        {
            link.sample_ages.pop_front();
        }
        self.est_lat
            .entry(e.robot.clone())
            .or_default()
            .push(now_ns.saturating_sub(e.host_time_ns) as f64 * 1e-6);
        let ahead = self.links.get(&link.leader).map(|l| l.ctl.model());
        link.ctl.observe(
            Measurement {
                t: sample,
                x_mm: f64::from(e.single.x_mm),
                reliable: e.x_reliable,
            },
            arrival,
            ahead,
        );
        self.bump("estimates_used");
    }

    /// One control tick: the commands to send. Links run head first, so a link whose leader is
    /// itself a follower sees that leader's command of this tick and its offset from the head.
    fn tick(
        &mut self,
        now_ns: u64,
        closed_loop: bool,
        horizon_ms: u32,
        name: &str,
    ) -> Vec<(String, LateralCommand)> {
        let now = secs(now_ns);
        let mut out = Vec::new();
        let mut stale_events = 0;
        // The lag the column's links learned, for those that cannot learn their own.
        let learned: Vec<f64> = self
            .links
            .values()
            .filter_map(|l| l.ctl.learned_lag())
            .collect();
        let shared =
            (!learned.is_empty()).then(|| learned.iter().sum::<f64>() / learned.len() as f64);
        // Head − robot, as the links say this tick (a head: 0; `None` past a stale link).
        let mut from_head: BTreeMap<&str, Option<f64>> = BTreeMap::new();
        let order = std::mem::take(&mut self.order);
        for (follower, leader) in &order {
            let Some((key, mut link)) = self.links.remove_entry(follower.as_str()) else {
                continue;
            };
            let leader_from_head = match self.links.get(leader.as_str()) {
                Some(_) => from_head.get(leader.as_str()).copied().flatten(),
                None => Some(0.0),
            };
            let ahead = self.links.get(leader.as_str()).map(|l| Ahead {
                model: l.ctl.model(),
                command: (!l.ctl.stale()).then(|| l.ctl.last_command()),
                from_head: leader_from_head,
            });
            link.ctl.share_lag(shared);
            let was = link.ctl.stale();
            let cmd = link.ctl.command(now, closed_loop, ahead);
            from_head.insert(
                follower.as_str(),
                leader_from_head
                    .zip(link.ctl.offset())
                    .map(|(h, o)| h + o.mm),
            );
            if link.ctl.stale() && !was {
                stale_events += 1;
                tracing::warn!(
                    follower,
                    "link stale: no estimate; commands stop, the follower holds"
                );
            } else if !link.ctl.stale() && was {
                tracing::info!(follower, "link fresh: control resumes");
            }
            if let Some(v) = cmd.filter(|_| closed_loop) {
                link.seq += 1;
                out.push((
                    link.robot.cmd_lateral(),
                    LateralCommand {
                        robot: follower.clone(),
                        source: name.to_owned(),
                        seq: link.seq,
                        host_time_ns: now_ns,
                        based_on_ns: link.last_sample_ns,
                        horizon_ms,
                        target: LateralTarget::Velocity { mm_s: v as f32 },
                    },
                ));
                self.lat
                    .entry(follower.clone())
                    .or_default()
                    .push(now_ns.saturating_sub(link.last_sample_ns) as f64 * 1e-6);
            }
            self.links.insert(key, link);
        }
        self.order = order;
        for _ in 0..stale_events {
            self.bump("stale_events");
        }
        out
    }

    fn state(&self, now_ns: u64, closed_loop: bool) -> FormationState {
        let now = secs(now_ns);
        let estimator_alive = self.alive.iter().any(|k| k.ends_with("/alive/estimator"));
        let mut links = Vec::new();
        let mut per: BTreeMap<&str, (f64, f64, bool)> = BTreeMap::new();
        for l in self.formation.links() {
            let Some(link) = self.links.get(&l.follower) else {
                continue;
            };
            let stale = link.ctl.stale();
            let (off, sd, vel) = link.ctl.offset().map_or((0.0, f64::INFINITY, 0.0), |o| {
                (o.mm, o.sigma_mm, o.leader_velocity_mm_s)
            });
            per.insert(l.follower.as_str(), (off, sd, stale));
            let age = link.ctl.last_arrival().map_or(u32::MAX, |t| {
                ((now - t).max(0.0) * 1e3).min(f64::from(u32::MAX - 1)) as u32
            });
            links.push(LinkState {
                follower: l.follower.clone(),
                leader: l.leader.clone(),
                offset_mm: off as f32,
                offset_sigma_mm: if stale { f32::INFINITY } else { sd as f32 },
                leader_velocity_mm_s: vel as f32,
                estimate_age_ms: age,
                estimates: link.ctl.estimates,
                gaps: link.ctl.gaps,
                edge_alive: RobotId::new(&l.follower)
                    .and_then(|r| r.alive("edge"))
                    .is_ok_and(|k| self.alive.contains(&k)),
                estimator_alive,
                stale,
                command_mm_s: link.ctl.last_command() as f32,
                mode: match link.ctl.mode() {
                    Mode::Stale => FollowMode::Stale,
                    Mode::Link => FollowMode::Link,
                    Mode::Column => FollowMode::Column,
                },
                lag_ms: (link.ctl.lag() * 1e3) as f32,
                lag_learned: link.ctl.learned_lag().is_some(),
                clock_offset_ms: link
                    .sample_ages
                    .iter()
                    .map(|d| d.1)
                    .reduce(f64::min)
                    .map_or(f32::INFINITY, |d| (d * 1e3) as f32),
            });
        }
        let robots = self
            .formation
            .robots()
            .into_iter()
            .map(|r| {
                // Offset from the head: minus the sum of the links' (leader − follower).
                let (mut off, mut var, mut broken) = (0.0, 0.0, false);
                for l in self.formation.chain(&r).unwrap_or_default() {
                    match per.get(l.follower.as_str()) {
                        Some((o, sd, stale)) => {
                            off -= o;
                            var += sd * sd;
                            broken |= *stale;
                        }
                        None => broken = true,
                    }
                }
                RobotPlace {
                    robot: r,
                    offset_from_head_mm: off as f32,
                    sigma_mm: if broken {
                        f32::INFINITY
                    } else {
                        var.sqrt() as f32
                    },
                }
            })
            .collect();
        FormationState {
            name: self.formation.spec.name.clone(),
            host_time_ns: now_ns,
            closed_loop,
            links,
            robots,
        }
    }
}

fn lock(m: &Mutex<Inner>) -> std::sync::MutexGuard<'_, Inner> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs the service until `shutdown` is set.
pub async fn run(
    cfg: FormationConfig,
    session: &zenoh::Session,
    shutdown: wakeline_common::Shutdown,
) -> Result<FormationReport> {
    cfg.control.validate().map_err(anyhow::Error::msg)?;
    let name = cfg.formation.spec.name.clone();
    let inner = Arc::new(Mutex::new(Inner::new(cfg.formation.clone(), &cfg.control)?));
    let spec_key = keys::formation_spec(&name)?;
    let state_key = keys::formation_state(&name)?;

    let i2 = inner.clone();
    let delays = cfg.delay_estimates.clone();
    for (r, d) in &delays {
        tracing::warn!(
            robot = r,
            delay_ms = d.as_millis() as u64,
            "fault injection: estimates held"
        );
    }
    let runtime = tokio::runtime::Handle::current();
    let _est = session
        .declare_subscriber(keys::ALL_ESTIMATES)
        .callback(move |s| {
            let key = s.key_expr().as_str().to_owned();
            let enc = s.encoding().to_string();
            let bytes = s.payload().to_bytes().into_owned();
            let held = parse_robot_key(&key)
                .ok()
                .and_then(|(r, _)| delays.get(r.as_str()).copied());
            match held {
                Some(d) => {
                    let i = i2.clone();
                    runtime.spawn(async move {
                        tokio::time::sleep(d).await;
                        lock(&i).estimate(&key, &enc, &bytes, unix_ns());
                    });
                }
                None => lock(&i2).estimate(&key, &enc, &bytes, unix_ns()),
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to estimates: {e}"))?;
    let i3 = inner.clone();
    let _alive = session
        .liveliness()
        .declare_subscriber(keys::ALL_ALIVE)
        .history(true)
        .callback(move |s| {
            let key = s.key_expr().as_str().to_owned();
            let mut g = lock(&i3);
            match s.kind() {
                zenoh::sample::SampleKind::Put => g.alive.insert(key),
                zenoh::sample::SampleKind::Delete => g.alive.remove(&key),
            };
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to liveliness: {e}"))?;
    let _spec_sub = if cfg.follow_spec_key {
        let i4 = inner.clone();
        let control = cfg.control.clone();
        let want = name.clone();
        Some(
            session
                .declare_subscriber(&spec_key)
                .callback(move |s| {
                    let enc = s.encoding().to_string();
                    let bytes = s.payload().to_bytes();
                    let f = wakeline_schema::decode_with_encoding::<FormationSpec>(&enc, &bytes)
                        .map_err(|e| e.to_string())
                        .and_then(|spec| {
                            if spec.name != want {
                                return Err(format!("spec for {}", spec.name));
                            }
                            Formation::new(spec).map_err(|e| e.to_string())
                        });
                    let mut g = lock(&i4);
                    match f {
                        Ok(f) if f != g.formation => {
                            tracing::info!(links = f.links().len(), "new formation spec");
                            if g.set_formation(f, &control).is_err() {
                                g.bump("specs_refused");
                            }
                        }
                        Ok(_) => {}
                        Err(why) => {
                            tracing::warn!(why, "formation spec refused");
                            g.bump("specs_refused");
                        }
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribing to {spec_key}: {e}"))?,
        )
    } else {
        None
    };
    // Others learn the spec from its key.
    session
        .put(&spec_key, wakeline_schema::encode(&cfg.formation.spec))
        .encoding(wakeline_common::encoding::<FormationSpec>())
        .await
        .map_err(|e| anyhow::anyhow!("publishing the spec: {e}"))?;
    let mut presence = wakeline_common::Presence::declare(
        session,
        "formation",
        &name,
        keys::formation_status(&name)?,
        keys::formation_alive(&name)?,
        Duration::from_secs(1),
    )
    .await?;
    tracing::info!(
        formation = %name,
        links = cfg.formation.links().len(),
        closed_loop = cfg.closed_loop,
        "formation service running"
    );
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / cfg.control.rate_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut ticks = 0u64;
    let state_every = ((cfg.control.rate_hz / 10.0).round() as u64).max(1);
    let status_every = (cfg.control.rate_hz.round() as u64).max(1);
    loop {
        tokio::select! {
            _ = shutdown.wait() => break,
            _ = tick.tick() => {}
        }
        ticks += 1;
        let now = unix_ns();
        let (cmds, state) = {
            let mut g = lock(&inner);
            let cmds = g.tick(now, cfg.closed_loop, cfg.control.horizon_ms, &name);
            let state = (ticks % state_every == 0).then(|| g.state(now, cfg.closed_loop));
            (cmds, state)
        };
        let n = cmds.len() as u64;
        for (key, c) in cmds {
            session
                .put(&key, wakeline_schema::encode(&c))
                .encoding(wakeline_common::encoding::<LateralCommand>())
                .congestion_control(zenoh::qos::CongestionControl::Drop)
                .express(true)
                .await
                .map_err(|e| anyhow::anyhow!("publishing on {key}: {e}"))?;
        }
        lock(&inner)
            .counters
            .entry("commands_sent")
            .and_modify(|c| *c += n);
        if let Some(st) = state {
            session
                .put(&state_key, wakeline_schema::encode(&st))
                .encoding(wakeline_common::encoding::<FormationState>())
                .await
                .map_err(|e| anyhow::anyhow!("publishing on {state_key}: {e}"))?;
        }
        if ticks % status_every == 0 {
            let counters: Vec<(&str, u64)> = lock(&inner)
                .counters
                .iter()
                .map(|(k, v)| (*k, *v))
                .collect();
            let state = if cfg.closed_loop {
                "closed-loop"
            } else {
                "open-loop"
            };
            let st = presence.status(state, &counters);
            presence.publish_async(&st).await;
        }
    }
    let g = lock(&inner);
    Ok(FormationReport {
        counters: g.counters.clone(),
        sample_to_estimate_ms: g.est_lat.clone(),
        sample_to_command_ms: g.lat.clone(),
    })
}
