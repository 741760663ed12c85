//! A column of robots in the simulated tank (a formation): a leader whose lateral motion is
//! scripted and followers that move only when commanded, each follower's ALL in the wake of the
//! robot ahead of it.
//!
//! Everything here is physics and bookkeeping without I/O: the leader's script, the followers'
//! actuators, the shared track of every robot's lateral position (which each follower's
//! [`crate::Simulator`] reads through a [`ColumnView`]), the gate that validates lateral
//! commands, and the scoring of a run. `column_serve` puts it on ptys and zenoh.
//!
//! Frame: every robot's lateral position `x` is in the tank's frame, mm, all robots starting at 0.
//! The offset a follower's ALL sees is `x_leader(t − τ) − x_follower(t)` (the wake at the sensors
//! was emitted τ earlier, where the leader was then): the existing jet model, seen from the
//! follower's frame. The follower's own lateral motion (≤ 20 mm/s) against a jet of ≈ 1 m/s is
//! neglected, as is the follower's own propeller (behind its body, downstream of its ALL).

use std::sync::{Arc, RwLock};

use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// A follower's lateral actuator: velocity tracking through a first-order lag, with rate and
/// acceleration limits.
///
/// Sources: the rate limit is the top of the sliding guide's range (0.2–1.2 m/min in the seed
/// paper, so 20 mm/s), the acceleration limit the guide's own ramp (`GuideParams::accel_mm_s2`);
/// the lag (0.3 s) is an assumption for a small robot's lateral thrusters (thrust spin-up and
/// added mass), an overridable parameter, like the position gain of a position command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActuatorParams {
    pub max_speed_mm_s: f64,
    pub max_accel_mm_s2: f64,
    pub lag_s: f64,
    /// A position command becomes a velocity `gain · (target − x)`, 1/s.
    pub position_gain_per_s: f64,
}

impl Default for ActuatorParams {
    fn default() -> Self {
        Self {
            max_speed_mm_s: 20.0,
            max_accel_mm_s2: 20.0,
            lag_s: 0.3,
            position_gain_per_s: 1.0,
        }
    }
}

impl ActuatorParams {
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !(ok(self.max_speed_mm_s)
            && ok(self.max_accel_mm_s2)
            && ok(self.lag_s)
            && ok(self.position_gain_per_s))
        {
            return Err(format!(
                "actuator parameters must be positive and finite: {self:?}"
            ));
        }
        Ok(())
    }
}

/// What the actuator is asked to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Demand {
    Velocity(f64),
    Position(f64),
    /// No valid command: stop lateral motion.
    Hold,
}

/// One follower's lateral state.
#[derive(Debug, Clone, Default)]
pub struct Actuator {
    pub x_mm: f64,
    pub v_mm_s: f64,
}

impl Actuator {
    /// Advances by `dt` under `demand`.
    pub fn step(&mut self, p: &ActuatorParams, demand: Demand, dt: f64) {
        let target = match demand {
            Demand::Velocity(v) => v,
            Demand::Position(x) => p.position_gain_per_s * (x - self.x_mm),
            Demand::Hold => 0.0,
        }
        .clamp(-p.max_speed_mm_s, p.max_speed_mm_s);
        let a = ((target - self.v_mm_s) / p.lag_s).clamp(-p.max_accel_mm_s2, p.max_accel_mm_s2);
        let v0 = self.v_mm_s;
        self.v_mm_s = (v0 + a * dt).clamp(-p.max_speed_mm_s, p.max_speed_mm_s);
        self.x_mm += 0.5 * (v0 + self.v_mm_s) * dt;
    }
}

/// One constant-speed move of the leader: from `x0` to `x1` at cruise speed `v` with
/// acceleration `a` (a trapezoid, or a triangle when the move is too short to reach `v`),
/// starting at `t0`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Move {
    t0: f64,
    x0: f64,
    x1: f64,
    v: f64,
    a: f64,
}

impl Move {
    fn peak(&self) -> f64 {
        self.v.min((self.a * (self.x1 - self.x0).abs()).sqrt())
    }
    fn duration(&self) -> f64 {
        let d = (self.x1 - self.x0).abs();
        let v = self.peak();
        if v <= 0.0 {
            return 0.0;
        }
        2.0 * v / self.a + (d - v * v / self.a) / v
    }
    /// Position and velocity at `t` (clamped to the move).
    fn at(&self, t: f64) -> (f64, f64) {
        let s = (self.x1 - self.x0).signum();
        let v = self.peak();
        let (ta, total) = (v / self.a, self.duration());
        let u = (t - self.t0).clamp(0.0, total);
        let (d, vel) = if u < ta {
            (0.5 * self.a * u * u, self.a * u)
        } else if u < total - ta {
            (0.5 * v * ta + v * (u - ta), v)
        } else {
            let r = total - u;
            ((self.x1 - self.x0).abs() - 0.5 * self.a * r * r, self.a * r)
        };
        (self.x0 + s * d, s * vel)
    }
}

/// How the leader moves.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum LeaderScript {
    /// The paper's sweeps: ±amplitude and back, each pass at the next of `speeds_mm_min`
    /// (cycling), with a dwell at each end.
    Sweep {
        amplitude_mm: f64,
        speeds_mm_min: Vec<f64>,
        dwell_s: f64,
    },
    /// The sweep, but every pass after the first stops at the middle (x = 0) and holds there
    /// for `hold_s` before going on: a leader that stops mid-pass.
    Stop {
        amplitude_mm: f64,
        speeds_mm_min: Vec<f64>,
        dwell_s: f64,
        hold_s: f64,
    },
    /// A seeded random sequence of constant-speed moves to targets within ±amplitude, at
    /// speeds drawn from `speeds_mm_min`, with dwells of 0–`max_dwell_s`.
    Random {
        seed: u64,
        amplitude_mm: f64,
        speeds_mm_min: Vec<f64>,
        max_dwell_s: f64,
    },
}

impl LeaderScript {
    pub fn validate(&self) -> Result<(), String> {
        let (a, speeds, dwell) = match self {
            Self::Sweep {
                amplitude_mm,
                speeds_mm_min,
                dwell_s,
            } => (*amplitude_mm, speeds_mm_min, *dwell_s),
            Self::Stop {
                amplitude_mm,
                speeds_mm_min,
                dwell_s,
                hold_s,
            } => {
                if !(hold_s.is_finite() && *hold_s >= 0.0 && *hold_s <= 600.0) {
                    return Err(format!("hold {hold_s} s: must be in [0, 600]"));
                }
                (*amplitude_mm, speeds_mm_min, *dwell_s)
            }
            Self::Random {
                amplitude_mm,
                speeds_mm_min,
                max_dwell_s,
                ..
            } => (*amplitude_mm, speeds_mm_min, *max_dwell_s),
        };
        if !(a.is_finite() && a > 0.0 && a <= 175.0) {
            return Err(format!(
                "amplitude {a} mm: must be in (0, 175] (the guide's travel)"
            ));
        }
        if speeds.is_empty()
            || speeds
                .iter()
                .any(|v| !(v.is_finite() && *v > 0.0 && *v <= 1200.0))
        {
            return Err(format!(
                "speeds {speeds:?} mm/min: need at least one, each in (0, 1200]"
            ));
        }
        if !(dwell.is_finite() && dwell >= 0.0) {
            return Err(format!("dwell {dwell} s: must be ≥ 0"));
        }
        Ok(())
    }
}

/// The leader's planned trajectory: its moves from `start_s` on (at 0 before).
#[derive(Debug, Clone)]
pub struct LeaderPlan {
    moves: Vec<Move>,
}

impl LeaderPlan {
    /// Plans moves from `start_s` until `end_s`, with acceleration `accel_mm_s2`.
    pub fn new(script: &LeaderScript, start_s: f64, end_s: f64, accel_mm_s2: f64) -> Self {
        let mut moves = Vec::new();
        let (mut t, mut x) = (start_s, 0.0_f64);
        let mut k = 0usize;
        let mut rng = match script {
            LeaderScript::Random { seed, .. } => Some(Rng::fork(*seed, 77)),
            LeaderScript::Sweep { .. } | LeaderScript::Stop { .. } => None,
        };
        while t < end_s && k < 100_000 {
            let (x1, v, dwell) = match script {
                LeaderScript::Sweep {
                    amplitude_mm,
                    speeds_mm_min,
                    dwell_s,
                } => {
                    // First from 0 to +A, then between the ends.
                    let x1 = if k % 2 == 0 {
                        *amplitude_mm
                    } else {
                        -*amplitude_mm
                    };
                    (x1, speeds_mm_min[k % speeds_mm_min.len()] / 60.0, *dwell_s)
                }
                LeaderScript::Stop {
                    amplitude_mm,
                    speeds_mm_min,
                    dwell_s,
                    hold_s,
                } => {
                    // Move 0: from 0 to +A. Then pass p = (k + 1) / 2 in two halves: to the
                    // middle and a hold (k odd), on to its end and the dwell (k even).
                    let p = k.div_ceil(2);
                    let v = speeds_mm_min[p % speeds_mm_min.len()] / 60.0;
                    let end = if p % 2 == 0 {
                        *amplitude_mm
                    } else {
                        -*amplitude_mm
                    };
                    if k == 0 {
                        (*amplitude_mm, v, *dwell_s)
                    } else if k % 2 == 1 {
                        (0.0, v, *hold_s)
                    } else {
                        (end, v, *dwell_s)
                    }
                }
                LeaderScript::Random {
                    amplitude_mm,
                    speeds_mm_min,
                    max_dwell_s,
                    ..
                } => {
                    let r = rng.get_or_insert_with(|| Rng::new(0));
                    // A move of at least a fifth of the amplitude, so every segment is one.
                    let mut x1 = x;
                    while (x1 - x).abs() < 0.2 * amplitude_mm {
                        x1 = amplitude_mm * (2.0 * r.uniform() - 1.0);
                    }
                    let i = ((r.uniform() * speeds_mm_min.len() as f64) as usize)
                        .min(speeds_mm_min.len() - 1);
                    (x1, speeds_mm_min[i] / 60.0, max_dwell_s * r.uniform())
                }
            };
            let m = Move {
                t0: t,
                x0: x,
                x1,
                v,
                a: accel_mm_s2,
            };
            t += m.duration() + dwell;
            x = x1;
            moves.push(m);
            k += 1;
        }
        Self { moves }
    }

    /// Position and velocity at `t`.
    pub fn at(&self, t: f64) -> (f64, f64) {
        let Some(first) = self.moves.first() else {
            return (0.0, 0.0);
        };
        if t < first.t0 {
            return (first.x0, 0.0);
        }
        // The last move that has begun.
        let i = self.moves.partition_point(|m| m.t0 <= t).saturating_sub(1);
        self.moves[i].at(t)
    }
}

/// Every robot's lateral position over the run, sampled at a fixed step from t = 0.
#[derive(Debug, Clone)]
pub struct ColumnTrack {
    dt: f64,
    x: Vec<Vec<f64>>,
    v: Vec<Vec<f64>>,
}

impl ColumnTrack {
    pub fn new(robots: usize, dt: f64) -> Self {
        Self {
            dt,
            x: vec![Vec::new(); robots],
            v: vec![Vec::new(); robots],
        }
    }

    /// Appends the next sample of every robot (positions and velocities in robot order).
    pub fn push(&mut self, x: &[f64], v: &[f64]) {
        for (i, (xi, vi)) in x.iter().zip(v).enumerate() {
            self.x[i].push(*xi);
            self.v[i].push(*vi);
        }
    }

    pub fn len(&self) -> usize {
        self.x.first().map_or(0, Vec::len)
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn dt(&self) -> f64 {
        self.dt
    }
    pub fn robots(&self) -> usize {
        self.x.len()
    }

    fn interp(series: &[f64], dt: f64, t: f64) -> f64 {
        match series.len() {
            0 => 0.0,
            1 => series[0],
            n => {
                let u = (t / dt).clamp(0.0, (n - 1) as f64);
                let i = (u.floor() as usize).min(n - 2);
                let f = u - i as f64;
                series[i] * (1.0 - f) + series[i + 1] * f
            }
        }
    }

    /// Robot `i`'s position at `t`, mm (linear between samples, held beyond the ends).
    pub fn x_at(&self, i: usize, t: f64) -> f64 {
        Self::interp(&self.x[i], self.dt, t)
    }
    pub fn v_at(&self, i: usize, t: f64) -> f64 {
        Self::interp(&self.v[i], self.dt, t)
    }
    /// Robot `i`'s samples.
    pub fn positions(&self, i: usize) -> &[f64] {
        &self.x[i]
    }
}

/// What one follower's simulator sees of the column.
#[derive(Debug, Clone)]
pub struct ColumnView {
    pub track: Arc<RwLock<ColumnTrack>>,
    pub leader: usize,
    pub me: usize,
    pub end_s: f64,
}

impl ColumnView {
    fn read<T>(&self, f: impl FnOnce(&ColumnTrack) -> T) -> T {
        // A poisoned lock only means a writer panicked mid-push; the samples are still valid.
        let g = self.track.read().unwrap_or_else(|e| e.into_inner());
        f(&g)
    }

    /// The leader's position when the wake left it (`t_emit`) minus this robot's now, mm.
    pub fn offset_mm(&self, t_emit: f64, t_now: f64) -> f64 {
        self.read(|c| c.x_at(self.leader, t_emit) - c.x_at(self.me, t_now))
    }

    pub fn relative_velocity_mm_s(&self, t: f64) -> f64 {
        self.read(|c| c.v_at(self.leader, t) - c.v_at(self.me, t))
    }
}

/// Why a lateral command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Not a `LateralCommand` of a version this build reads.
    Malformed,
    /// For another robot than its key names.
    WrongRobot,
    /// Non-finite, out of the plausible range, or a horizon outside 1..=5000 ms.
    Invalid,
    /// Older than its horizon when it arrived, or made in the future.
    Stale,
    /// Not newer than the last command of its source.
    OutOfOrder,
}

impl Refusal {
    pub const ALL: [Refusal; 5] = [
        Self::Malformed,
        Self::WrongRobot,
        Self::Invalid,
        Self::Stale,
        Self::OutOfOrder,
    ];
    pub fn counter(self) -> &'static str {
        match self {
            Self::Malformed => "cmd_refused_malformed",
            Self::WrongRobot => "cmd_refused_wrong_robot",
            Self::Invalid => "cmd_refused_invalid",
            Self::Stale => "cmd_refused_stale",
            Self::OutOfOrder => "cmd_refused_out_of_order",
        }
    }
}

/// Commands beyond these are impossible for a robot in this tank, not merely fast: refused.
const MAX_PLAUSIBLE_SPEED_MM_S: f32 = 1000.0;
const MAX_PLAUSIBLE_POSITION_MM: f32 = 1000.0;
/// How far in the future a command's time may be (clock offset between hosts), ns.
const MAX_FUTURE_NS: u64 = 500_000_000;

/// One follower's command intake: validates each command and keeps the newest valid one.
#[derive(Debug, Default)]
pub struct CommandGate {
    robot: String,
    last_seq: std::collections::BTreeMap<String, u64>,
    active: Option<(Demand, u64)>,
    /// Host time (ns) of the sample the active command rests on, and when it arrived.
    pub active_basis: Option<(u64, u64)>,
    pub received: u64,
    pub accepted: u64,
    pub refused: [u64; 5],
    /// Times the newest command expired and the robot went to hold.
    pub expired: u64,
    /// Whether the robot is holding (no valid command).
    pub holding: bool,
    /// When the newest command's validity ends, ns (0: none yet).
    pub valid_until_ns: u64,
}

impl CommandGate {
    pub fn new(robot: &str) -> Self {
        Self {
            robot: robot.to_owned(),
            holding: true,
            ..Self::default()
        }
    }

    /// Takes a command's payload that arrived at `now_ns`.
    pub fn offer(&mut self, encoding: &str, bytes: &[u8], now_ns: u64) -> Result<(), Refusal> {
        self.received += 1;
        let r = self.check(encoding, bytes, now_ns);
        match r {
            Ok(()) => self.accepted += 1,
            Err(why) => {
                let i = Refusal::ALL.iter().position(|x| *x == why).unwrap_or(0);
                self.refused[i] += 1;
            }
        }
        r
    }

    fn check(&mut self, encoding: &str, bytes: &[u8], now_ns: u64) -> Result<(), Refusal> {
        use wakeline_schema::{LateralCommand, LateralTarget};
        let c: LateralCommand = wakeline_schema::decode_with_encoding(encoding, bytes)
            .map_err(|_| Refusal::Malformed)?;
        if c.robot != self.robot {
            return Err(Refusal::WrongRobot);
        }
        let demand = match c.target {
            LateralTarget::Velocity { mm_s }
                if mm_s.is_finite() && mm_s.abs() <= MAX_PLAUSIBLE_SPEED_MM_S =>
            {
                Demand::Velocity(f64::from(mm_s))
            }
            LateralTarget::Position { mm }
                if mm.is_finite() && mm.abs() <= MAX_PLAUSIBLE_POSITION_MM =>
            {
                Demand::Position(f64::from(mm))
            }
            _ => return Err(Refusal::Invalid),
        };
        if !(1..=5000).contains(&c.horizon_ms) {
            return Err(Refusal::Invalid);
        }
        let until = c
            .host_time_ns
            .saturating_add(u64::from(c.horizon_ms) * 1_000_000);
        if now_ns >= until || c.host_time_ns > now_ns.saturating_add(MAX_FUTURE_NS) {
            return Err(Refusal::Stale);
        }
        if self
            .last_seq
            .get(&c.source)
            .is_some_and(|&last| c.seq <= last)
        {
            return Err(Refusal::OutOfOrder);
        }
        self.last_seq.insert(c.source.clone(), c.seq);
        self.active = Some((demand, until));
        self.valid_until_ns = until;
        self.active_basis = (c.based_on_ns > 0).then_some((c.based_on_ns, now_ns));
        Ok(())
    }

    /// What the actuator does at `now_ns`: the newest valid command, or hold once it expired.
    pub fn demand(&mut self, now_ns: u64) -> Demand {
        match self.active {
            Some((d, until)) if now_ns < until => {
                self.holding = false;
                d
            }
            Some(_) => {
                // Expired: hold from now on, and never apply it again.
                self.active = None;
                self.active_basis = None;
                self.expired += 1;
                self.holding = true;
                Demand::Hold
            }
            None => {
                self.holding = true;
                Demand::Hold
            }
        }
    }

    /// The counters for the robot's status message.
    pub fn counters(&self) -> Vec<(&'static str, u64)> {
        let mut v = vec![
            ("cmd_received", self.received),
            ("cmd_accepted", self.accepted),
            ("cmd_expired", self.expired),
            ("holding", u64::from(self.holding)),
        ];
        for (r, n) in Refusal::ALL.iter().zip(self.refused) {
            v.push((r.counter(), n));
        }
        v
    }
}

/// RMS and max of each follower's true offset from the robot ahead, over `[from_s, to_s]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinkScore {
    pub follower: usize,
    pub leader: usize,
    pub rms_mm: f64,
    pub max_mm: f64,
    /// RMS of the follower's offset from the head of the column, mm.
    pub from_head_rms_mm: f64,
}

/// Scores a run from the track: link `(follower, leader)` pairs by robot index, head = 0.
pub fn score(
    track: &ColumnTrack,
    links: &[(usize, usize)],
    from_s: f64,
    to_s: f64,
) -> Vec<LinkScore> {
    let dt = track.dt();
    let n = track.len();
    let i0 = ((from_s / dt).ceil().max(0.0) as usize).min(n);
    let i1 = (((to_s / dt).floor().max(0.0) as usize) + 1).min(n);
    links
        .iter()
        .map(|&(f, l)| {
            let (mut s2, mut h2, mut mx, mut k) = (0.0, 0.0, 0.0f64, 0usize);
            for i in i0..i1 {
                let e = track.x[l][i] - track.x[f][i];
                let h = track.x[0][i] - track.x[f][i];
                s2 += e * e;
                h2 += h * h;
                mx = mx.max(e.abs());
                k += 1;
            }
            let k = k.max(1) as f64;
            LinkScore {
                follower: f,
                leader: l,
                rms_mm: (s2 / k).sqrt(),
                max_mm: mx,
                from_head_rms_mm: (h2 / k).sqrt(),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_schema::{encode, encoding_string, LateralCommand, LateralTarget};

    #[test]
    fn the_actuator_respects_its_limits_and_lag() {
        let p = ActuatorParams::default();
        let mut a = Actuator::default();
        let dt = 0.001;
        let mut max_acc = 0.0f64;
        let mut v_prev = 0.0;
        for _ in 0..5000 {
            a.step(&p, Demand::Velocity(100.0), dt);
            max_acc = max_acc.max((a.v_mm_s - v_prev).abs() / dt);
            v_prev = a.v_mm_s;
        }
        assert!(
            (a.v_mm_s - 20.0).abs() < 1e-3 && a.v_mm_s <= 20.0,
            "rate limit: {}",
            a.v_mm_s
        );
        assert!(max_acc <= 20.0 + 1e-6, "acceleration limit: {max_acc}");
        // A small step is lag-limited: after one time constant about 63 % of the way.
        let mut b = Actuator::default();
        for _ in 0..300 {
            b.step(&p, Demand::Velocity(1.0), dt);
        }
        assert!((b.v_mm_s - 0.632).abs() < 0.01, "lag: {}", b.v_mm_s);
        // Hold brings it to rest without overshoot.
        for _ in 0..5000 {
            a.step(&p, Demand::Hold, dt);
            assert!(a.v_mm_s >= -1e-9);
        }
        assert!(a.v_mm_s.abs() < 1e-3);
        // A position command converges on its target.
        let mut c = Actuator::default();
        for _ in 0..20_000 {
            c.step(&p, Demand::Position(30.0), dt);
        }
        assert!((c.x_mm - 30.0).abs() < 0.1, "{}", c.x_mm);
    }

    #[test]
    fn a_sweep_runs_between_the_ends_at_its_speeds() {
        let s = LeaderScript::Sweep {
            amplitude_mm: 100.0,
            speeds_mm_min: vec![600.0],
            dwell_s: 1.0,
        };
        let plan = LeaderPlan::new(&s, 5.0, 200.0, 20.0);
        assert_eq!(plan.at(2.0), (0.0, 0.0));
        let (mut lo, mut hi, mut vmax) = (0.0f64, 0.0f64, 0.0f64);
        let mut prev = plan.at(5.0).0;
        for k in 0..195_000 {
            let t = 5.0 + k as f64 * 0.001;
            let (x, v) = plan.at(t);
            lo = lo.min(x);
            hi = hi.max(x);
            vmax = vmax.max(v.abs());
            // Continuous: never a jump.
            assert!((x - prev).abs() < 0.05, "jump at {t}: {prev} -> {x}");
            prev = x;
        }
        assert!((hi - 100.0).abs() < 1e-6 && (lo + 100.0).abs() < 1e-6);
        assert!((vmax - 10.0).abs() < 1e-6, "{vmax}");
    }

    #[test]
    fn the_stop_script_holds_mid_pass_and_goes_on() {
        let s = LeaderScript::Stop {
            amplitude_mm: 100.0,
            speeds_mm_min: vec![600.0],
            dwell_s: 2.0,
            hold_s: 10.0,
        };
        s.validate().expect("valid");
        let plan = LeaderPlan::new(&s, 0.0, 200.0, 20.0);
        // 0 → 100 (10.5 s at 10 mm/s and 20 mm/s² ramps), dwell 2 s, 100 → 0 (5.5 s), hold.
        let first = 100.0 / 10.0 + 10.0 / 20.0;
        let to_middle = first + 2.0 + 100.0 / 10.0 + 10.0 / 20.0;
        for t in [to_middle + 0.1, to_middle + 5.0, to_middle + 9.9] {
            let (x, v) = plan.at(t);
            assert!(x.abs() < 1e-9 && v == 0.0, "t = {t}: x {x}, v {v}");
        }
        let (x, v) = plan.at(to_middle + 10.0 + 3.0);
        assert!(x < -1.0 && v < 0.0, "on to −A after the hold: x {x}, v {v}");
        let bad = LeaderScript::Stop {
            amplitude_mm: 100.0,
            speeds_mm_min: vec![600.0],
            dwell_s: 2.0,
            hold_s: f64::NAN,
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn a_random_script_is_seeded_and_in_range() {
        let s = |seed| LeaderScript::Random {
            seed,
            amplitude_mm: 100.0,
            speeds_mm_min: vec![400.0, 800.0],
            max_dwell_s: 2.0,
        };
        let a = LeaderPlan::new(&s(1), 0.0, 120.0, 20.0);
        let b = LeaderPlan::new(&s(1), 0.0, 120.0, 20.0);
        let c = LeaderPlan::new(&s(2), 0.0, 120.0, 20.0);
        let xs = |p: &LeaderPlan| {
            (0..1200)
                .map(|k| p.at(k as f64 * 0.1).0)
                .collect::<Vec<_>>()
        };
        assert_eq!(xs(&a), xs(&b));
        assert_ne!(xs(&a), xs(&c));
        assert!(xs(&a).iter().all(|x| x.abs() <= 100.0 + 1e-9));
    }

    fn cmd(robot: &str, seq: u64, t: u64, horizon_ms: u32, target: LateralTarget) -> Vec<u8> {
        encode(&LateralCommand {
            robot: robot.into(),
            source: "column".into(),
            seq,
            host_time_ns: t,
            based_on_ns: t.saturating_sub(30_000_000),
            horizon_ms,
            target,
        })
    }

    #[test]
    fn the_gate_refuses_bad_commands_and_holds_after_the_horizon() {
        let enc = encoding_string::<LateralCommand>();
        let v = |mm_s| LateralTarget::Velocity { mm_s };
        let t0 = 1_000_000_000_000u64;
        let ms = 1_000_000u64;
        let mut g = CommandGate::new("f1");
        assert_eq!(g.demand(t0), Demand::Hold);
        assert_eq!(g.offer(&enc, b"junk", t0), Err(Refusal::Malformed));
        assert_eq!(
            g.offer(
                "application/octet-stream;wakeline.Estimate.v3",
                &cmd("f1", 1, t0, 300, v(5.0)),
                t0
            ),
            Err(Refusal::Malformed)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f2", 1, t0, 300, v(5.0)), t0),
            Err(Refusal::WrongRobot)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 1, t0, 300, v(f32::NAN)), t0),
            Err(Refusal::Invalid)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 1, t0, 300, v(5e6)), t0),
            Err(Refusal::Invalid)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 1, t0, 0, v(5.0)), t0),
            Err(Refusal::Invalid)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 1, t0, 9000, v(5.0)), t0),
            Err(Refusal::Invalid)
        );
        // Older than its horizon on arrival, or from the future.
        assert_eq!(
            g.offer(&enc, &cmd("f1", 1, t0, 300, v(5.0)), t0 + 300 * ms),
            Err(Refusal::Stale)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 1, t0 + 2000 * ms, 300, v(5.0)), t0),
            Err(Refusal::Stale)
        );
        assert_eq!(g.demand(t0), Demand::Hold, "nothing refused is applied");
        assert_eq!(
            g.offer(&enc, &cmd("f1", 7, t0, 300, v(5.0)), t0 + ms),
            Ok(())
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 7, t0, 300, v(9.0)), t0 + ms),
            Err(Refusal::OutOfOrder)
        );
        assert_eq!(
            g.offer(&enc, &cmd("f1", 3, t0, 300, v(9.0)), t0 + ms),
            Err(Refusal::OutOfOrder)
        );
        assert_eq!(g.demand(t0 + 299 * ms), Demand::Velocity(5.0));
        assert!(!g.holding);
        // At its horizon the robot holds, and the command is never applied again.
        assert_eq!(g.demand(t0 + 300 * ms), Demand::Hold);
        assert_eq!(g.demand(t0 + 301 * ms), Demand::Hold);
        assert!(g.holding);
        assert_eq!(g.expired, 1);
        assert_eq!(g.received, 12);
        assert_eq!(g.accepted, 1);
        assert_eq!(g.refused, [2, 1, 4, 2, 2]);
        assert_eq!(
            g.offer(
                &enc,
                &cmd(
                    "f1",
                    8,
                    t0 + 400 * ms,
                    300,
                    LateralTarget::Position { mm: 3.0 }
                ),
                t0 + 400 * ms
            ),
            Ok(())
        );
        assert_eq!(g.demand(t0 + 500 * ms), Demand::Position(3.0));
    }

    #[test]
    fn the_view_sees_the_leader_one_delay_ago_from_where_it_is_now() {
        let track = Arc::new(RwLock::new(ColumnTrack::new(2, 0.02)));
        {
            let mut t = track.write().expect("lock");
            for k in 0..100 {
                let tk = k as f64 * 0.02;
                t.push(&[10.0 * tk, 2.0], &[10.0, 0.0]);
            }
        }
        let v = ColumnView {
            track,
            leader: 0,
            me: 1,
            end_s: 2.0,
        };
        assert!((v.offset_mm(1.0 - 0.3, 1.0) - (7.0 - 2.0)).abs() < 1e-9);
        assert!((v.relative_velocity_mm_s(1.0) - 10.0).abs() < 1e-9);
    }
}
