//! One link's controller: keep the follower behind its leader from the follower's estimates of
//! the leader's lateral offset, and, down a column, from what the links ahead share.
//!
//! The estimate `x̂` is the leader's offset from the follower (leader − follower) at the
//! estimate's sample time. The controller keeps a model of its own follower's lateral motion,
//! driven by the commands it sends through the actuator's published dynamics (lag, rate and
//! acceleration limits), and turns each `x̂` into a measurement of the leader's position in
//! that model's frame, `ℓ = x̂ + x_model(t_sample)`. The wake at the sensors left the leader's
//! propeller a transport delay earlier and the network sees it through a window, so `ℓ` is where
//! the leader was a lag `τ` before the sample (the testbed's transport delay alone is ≈ 0.3 s at
//! 250 mm); steering on it unshifted leaves every link `v·τ` behind, and down a column those
//! lags add up link by link.
//!
//! **Link mode** (every link can run it; the first follower, whose leader is the head, always
//! does): a constant-velocity Kalman filter on `ℓ` dated `t_sample − τ` gives the leader's
//! position and lateral velocity now; the command is
//!
//! `v = ff · v̂_leader + k · (ℓ̂(now) − x_model(now))`,
//!
//! feed-forward of the leader's velocity plus a proportional pull onto the predicted offset,
//! clamped to the actuator's rate and slewed at its acceleration. A follower whose leader is
//! itself commanded by this service feeds forward that leader's velocity as its model has it
//! (`predecessor_feed_forward`).
//!
//! **Column mode** (a follower whose leader is a follower of this formation, with that leader's
//! link fresh): the leader's motion is known, it is the leader's own model, so the estimates need
//! only say where that model's frame sits in this follower's: `ℓ = x_leader_model(t − τ) + c`,
//! with the offset `c` (drift, the real robots against their models, the network's bias) a slow
//! random walk and the lag `τ` a constant, both estimated by an extended Kalman filter (`τ` is
//! observable only while the leader accelerates). The command is leader-plus-predecessor
//! following, as in cooperative adaptive cruise control:
//!
//! `v = u_leader + k · ê`,
//!
//! the leader's own command of this tick fed forward (both robots run their commands through the
//! same actuator, so the follower moves as its leader does, with no actuator lag added per link;
//! the head's motion, in the first follower's command, reaches every follower in one tick) and
//! `ê = x_leader_model(now) + ĉ − x_model(now)` the offset from the leader. A term on the offset
//! from the head, `k_h · Ê` (`head_gain_per_s`), is there for experiments and off: with the
//! actuator's lag it makes the transfer from one follower's error from the head to the next's
//! `G(s) = (s + k·A·D)/(s + (k + k_h)·A·D)` exceed 1 above a few rad/s, and it cannot bring a
//! follower nearer the head than the sum of the links' estimate errors (`docs/method.md`,
//! Formations; the string-stability test pushes a follower and reads what passes down).
//!
//! Link mode's only feedback path is the `k` term pulling out the model's error: a standard
//! delayed loop `L(s) = k·e^{−sT} / (s·(1 + τ_a·s))`; at the defaults (k = 0.8 /s, τ_a = 0.3 s,
//! T ≤ 0.4 s from sample to actuator) its crossover is ≈ 0.78 rad/s and its phase margin ≈ 59°.
//!
//! The single-window x̂ is the measurement (its noise is correlated over the window, so its
//! variance is inflated by `window_correlation`); outside the model's reliable range it counts
//! for far less.

use serde::{Deserialize, Serialize};

/// Controller gains and limits (configuration: `--control FILE`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// Proportional gain on the predicted offset from the leader, 1/s.
    pub k_per_s: f64,
    /// Weight of the leader's velocity feed-forward in link mode (1: all of it, 0: pure
    /// proportional).
    pub feed_forward: f64,
    /// In link mode, when the leader is itself a follower of this formation, feed forward its
    /// velocity as this service commands it (its actuator model) instead of the filter's.
    pub predecessor_feed_forward: bool,
    /// Column mode (leader-plus-predecessor following) where the leader is a follower of this
    /// formation with a fresh link; false: every link in link mode.
    pub column: bool,
    /// Column mode's gain on the estimated offset from the head, 1/s.
    pub head_gain_per_s: f64,
    /// Date each measurement of the leader a lag `τ` before its sample (the wake's transport
    /// and the network's window); false: at its sample time.
    pub lag_compensation: bool,
    /// The lag before any is learned, s, and its prior standard deviation.
    pub lag_prior_s: f64,
    pub lag_prior_sd_s: f64,
    /// A learned lag is used (by its link in link mode) once its standard deviation is below
    /// this, s.
    pub lag_confident_sd_s: f64,
    /// Share the mean of the links' learned lags with the links that cannot learn theirs (the
    /// first follower). Off: a link in column mode moves with its leader, so the network's own
    /// window lag cancels in what it learns (≈ the wake's transport alone), while the first
    /// follower trails its leader and sees both (docs/method.md, Formations).
    pub share_learned_lag: bool,
    /// Column mode: the frame offset's random-walk spectral density, mm²/s, and the lag's, s²/s.
    pub frame_psd: f64,
    pub lag_psd: f64,
    /// Column mode needs this many estimates in its filter first.
    pub column_after: u32,
    /// The follower actuator's limits and lag (what the robot publishes; the testbed's defaults).
    pub max_speed_mm_s: f64,
    pub max_accel_mm_s2: f64,
    pub actuator_lag_s: f64,
    /// Single-window x̂ noise, mm, and the factor its variance is inflated by because successive
    /// windows share most of their samples.
    pub x_noise_mm: f64,
    pub window_correlation: f64,
    /// x̂ flagged unreliable counts this many times less (variance factor).
    pub unreliable_factor: f64,
    /// The leader's acceleration noise (white, spectral density), mm²/s³.
    pub accel_psd: f64,
    /// Commands per second, and how long each is valid.
    pub rate_hz: f64,
    pub horizon_ms: u32,
    /// No estimate for this long: the link is stale, no command is sent, the follower holds.
    pub stale_after_ms: u64,
    /// Fresh estimates needed after a stale spell before commands resume.
    pub resume_after: u32,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            k_per_s: 0.8,
            feed_forward: 0.5,
            predecessor_feed_forward: true,
            column: true,
            head_gain_per_s: 0.0,
            lag_compensation: true,
            lag_prior_s: 0.5,
            lag_prior_sd_s: 0.3,
            lag_confident_sd_s: 0.1,
            share_learned_lag: false,
            frame_psd: 0.2,
            lag_psd: 1e-5,
            column_after: 50,
            max_speed_mm_s: 20.0,
            max_accel_mm_s2: 20.0,
            actuator_lag_s: 0.3,
            x_noise_mm: 12.0,
            window_correlation: 16.0,
            unreliable_factor: 25.0,
            accel_psd: 60.0,
            rate_hz: 20.0,
            horizon_ms: 300,
            stale_after_ms: 500,
            resume_after: 10,
        }
    }
}

/// The most lag a link may learn, s.
pub const MAX_LAG_S: f64 = 3.0;

impl ControlConfig {
    /// The configuration of the controller before column mode and lag compensation: every link
    /// in link mode, each measurement dated at its sample.
    pub fn link_only() -> Self {
        Self {
            column: false,
            lag_compensation: false,
            ..Self::default()
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let checks = [
            ("k_per_s", pos(self.k_per_s) && self.k_per_s <= 10.0),
            (
                "feed_forward",
                self.feed_forward.is_finite() && (0.0..=1.5).contains(&self.feed_forward),
            ),
            (
                "head_gain_per_s",
                self.head_gain_per_s.is_finite() && (0.0..=10.0).contains(&self.head_gain_per_s),
            ),
            (
                "lag_prior_s",
                self.lag_prior_s.is_finite() && (0.0..=MAX_LAG_S).contains(&self.lag_prior_s),
            ),
            ("lag_prior_sd_s", pos(self.lag_prior_sd_s)),
            ("lag_confident_sd_s", pos(self.lag_confident_sd_s)),
            ("frame_psd", pos(self.frame_psd)),
            ("lag_psd", pos(self.lag_psd)),
            ("column_after", self.column_after <= 100_000),
            ("max_speed_mm_s", pos(self.max_speed_mm_s)),
            ("max_accel_mm_s2", pos(self.max_accel_mm_s2)),
            ("actuator_lag_s", pos(self.actuator_lag_s)),
            ("x_noise_mm", pos(self.x_noise_mm)),
            ("window_correlation", pos(self.window_correlation)),
            ("unreliable_factor", pos(self.unreliable_factor)),
            ("accel_psd", pos(self.accel_psd)),
            ("rate_hz", pos(self.rate_hz) && self.rate_hz <= 200.0),
            ("horizon_ms", (1..=5000).contains(&self.horizon_ms)),
            (
                "stale_after_ms",
                (50..=60_000).contains(&self.stale_after_ms),
            ),
        ];
        match checks.iter().find(|c| !c.1) {
            Some((name, _)) => Err(format!(
                "control configuration: {name} out of range ({self:?})"
            )),
            None => Ok(()),
        }
    }

    /// One measurement's variance, mm².
    fn measurement_variance(&self, reliable: bool) -> f64 {
        self.x_noise_mm.powi(2)
            * self.window_correlation
            * if reliable {
                1.0
            } else {
                self.unreliable_factor
            }
    }
}

/// The controller's model of its follower: the actuator driven by the commands sent. Shared
/// with the link behind, whose column mode follows it.
#[derive(Debug, Clone, Default)]
pub struct FollowerModel {
    t: f64,
    x: f64,
    v: f64,
    /// (t, x, v) history, for the position and velocity at an estimate's sample time.
    hist: std::collections::VecDeque<(f64, f64, f64)>,
}

impl FollowerModel {
    fn advance(&mut self, c: &ControlConfig, to: f64, target: f64) {
        let target = target.clamp(-c.max_speed_mm_s, c.max_speed_mm_s);
        let mut left = (to - self.t).clamp(0.0, 5.0);
        while left > 1e-9 {
            let dt = left.min(0.005);
            let a =
                ((target - self.v) / c.actuator_lag_s).clamp(-c.max_accel_mm_s2, c.max_accel_mm_s2);
            let v0 = self.v;
            self.v = (v0 + a * dt).clamp(-c.max_speed_mm_s, c.max_speed_mm_s);
            self.x += 0.5 * (v0 + self.v) * dt;
            left -= dt;
        }
        self.t = self.t.max(to);
        self.hist.push_back((self.t, self.x, self.v));
        while self.hist.front().is_some_and(|h| h.0 < self.t - 10.0) {
            self.hist.pop_front();
        }
    }

    /// Position and velocity at `t` (interpolated; before the history its oldest, after it the
    /// newest).
    pub fn at(&self, t: f64) -> (f64, f64) {
        let i = self.hist.partition_point(|h| h.0 <= t);
        match (
            i.checked_sub(1).and_then(|j| self.hist.get(j)),
            self.hist.get(i),
        ) {
            (Some(a), Some(b)) if b.0 > a.0 => {
                let u = (t - a.0) / (b.0 - a.0);
                (a.1 + (b.1 - a.1) * u, a.2 + (b.2 - a.2) * u)
            }
            (Some(a), _) => (a.1, a.2),
            (None, Some(b)) => (b.1, b.2),
            (None, None) => (self.x, self.v),
        }
    }

    pub fn x_at(&self, t: f64) -> f64 {
        self.at(t).0
    }

    /// The velocity now, mm/s.
    pub fn velocity(&self) -> f64 {
        self.v
    }
}

/// Constant-velocity Kalman filter on the leader's position in the model's frame.
#[derive(Debug, Clone)]
struct Leader {
    t: f64,
    /// The newest measurement's sample time (before any lag): an older one is refused.
    raw: f64,
    l: f64,
    v: f64,
    p: [f64; 3],
}

impl Leader {
    fn predict(&self, q: f64, t: f64) -> (f64, f64, [f64; 3]) {
        let dt = (t - self.t).max(0.0);
        let [pll, plv, pvv] = self.p;
        (
            self.l + self.v * dt,
            self.v,
            [
                pll + 2.0 * dt * plv + dt * dt * pvv + q * dt.powi(3) / 3.0,
                plv + dt * pvv + q * dt * dt / 2.0,
                pvv + q * dt,
            ],
        )
    }

    /// A measurement `z` of the leader at `t`, sampled at `raw` (`t` = `raw` − the lag).
    fn update(&mut self, q: f64, raw: f64, t: f64, z: f64, r: f64) {
        if raw < self.raw {
            return; // out of order: never rewind
        }
        self.raw = raw;
        // A lag that grew since the last measurement never dates one before it.
        let t = t.max(self.t);
        let (l, v, [pll, plv, pvv]) = self.predict(q, t);
        let s = pll + r;
        let (kl, kv) = (pll / s, plv / s);
        let y = z - l;
        self.t = t;
        self.l = l + kl * y;
        self.v = v + kv * y;
        self.p = [(1.0 - kl) * pll, (1.0 - kl) * plv, pvv - kv * plv];
    }
}

/// Column mode's filter: where the leader's model frame sits in this follower's (`c`, mm) and
/// the lag of the measurements behind their sample (`τ`, s), from `ℓ = x_leader_model(t − τ) + c`
/// (an extended Kalman filter, linearised at the current `τ`).
#[derive(Debug, Clone)]
struct Frame {
    t: f64,
    c: f64,
    tau: f64,
    /// Covariance [cc, cτ, ττ].
    p: [f64; 3],
    n: u32,
}

impl Frame {
    fn new(cfg: &ControlConfig, t: f64, ell: f64, r: f64, lead: &FollowerModel) -> Self {
        let tau = cfg.lag_prior_s;
        Self {
            t,
            c: ell - lead.x_at(t - tau),
            tau,
            p: [r, 0.0, cfg.lag_prior_sd_s.powi(2)],
            n: 1,
        }
    }

    fn update(&mut self, cfg: &ControlConfig, t: f64, ell: f64, r: f64, lead: &FollowerModel) {
        if t < self.t {
            return; // out of order
        }
        let dt = t - self.t;
        self.t = t;
        let [mut pcc, pct, mut ptt] = self.p;
        pcc += cfg.frame_psd * dt;
        ptt += cfg.lag_psd * dt;
        let (x, v) = lead.at(t - self.tau);
        // h = x(t − τ) + c; ∂h/∂c = 1, ∂h/∂τ = −v.
        let s = pcc - 2.0 * v * pct + v * v * ptt + r;
        let (kc, kt) = ((pcc - v * pct) / s, (pct - v * ptt) / s);
        let y = ell - (x + self.c);
        self.c += kc * y;
        self.tau = (self.tau + kt * y).clamp(0.0, MAX_LAG_S);
        // P ← (I − K·H)·P with H = [1, −v].
        let (hc, ht) = (1.0, -v);
        let ncc = pcc - kc * (hc * pcc + ht * pct);
        let nct = pct - kc * (hc * pct + ht * ptt);
        let ntt = ptt - kt * (hc * pct + ht * ptt);
        self.p = [ncc.max(0.0), nct, ntt.max(1e-12)];
        self.n = self.n.saturating_add(1);
    }

    fn tau_sd(&self) -> f64 {
        self.p[2].max(0.0).sqrt()
    }
}

/// What one estimate says, as the controller takes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// The estimate's sample time, s (any clock the controller's `now` shares).
    pub t: f64,
    /// Leader − follower, mm.
    pub x_mm: f64,
    pub reliable: bool,
}

/// How a link is following.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// No fresh estimate: no command, the follower holds.
    #[default]
    Stale,
    /// On its own estimates of its leader.
    Link,
    /// Leader-plus-predecessor: its leader's model and command, and the head's line.
    Column,
}

/// What the link ahead shares, for a follower whose leader is a follower of this formation.
#[derive(Debug, Clone, Copy)]
pub struct Ahead<'a> {
    /// The leader's model (its commands through its actuator).
    pub model: &'a FollowerModel,
    /// The leader's command of this tick, `None` while its link is stale.
    pub command: Option<f64>,
    /// The head's offset from the leader (head − leader), mm, `None` where a link up the chain
    /// is stale (column mode then goes on without the head term, which it needs only with
    /// `head_gain_per_s` > 0).
    pub from_head: Option<f64>,
}

/// The controller's view of the link now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Offset {
    /// Leader − follower, mm, and its standard deviation.
    pub mm: f64,
    pub sigma_mm: f64,
    /// The leader's velocity, mm/s.
    pub leader_velocity_mm_s: f64,
}

/// One link's controller.
#[derive(Debug, Clone)]
pub struct LinkController {
    cfg: ControlConfig,
    model: FollowerModel,
    leader: Option<Leader>,
    frame: Option<Frame>,
    /// The lag learned by other links of the formation, s.
    shared_lag: Option<f64>,
    /// Arrival (controller clock) of the newest estimate.
    last_arrival: Option<f64>,
    fresh: u32,
    stale: bool,
    cmd: f64,
    /// The next command starts from the model's velocity (at start and after a stale spell).
    from_rest: bool,
    mode: Mode,
    offset: Option<Offset>,
    pub estimates: u64,
    pub gaps: u64,
}

impl LinkController {
    pub fn new(cfg: ControlConfig, now: f64) -> Self {
        Self {
            model: FollowerModel {
                t: now,
                ..FollowerModel::default()
            },
            cfg,
            leader: None,
            frame: None,
            shared_lag: None,
            last_arrival: None,
            fresh: 0,
            stale: true,
            cmd: 0.0,
            from_rest: true,
            mode: Mode::Stale,
            offset: None,
            estimates: 0,
            gaps: 0,
        }
    }

    /// The lag this link learned, s, once it is confident of it.
    pub fn learned_lag(&self) -> Option<f64> {
        self.frame
            .as_ref()
            .filter(|f| f.tau_sd() < self.cfg.lag_confident_sd_s)
            .map(|f| f.tau)
    }

    /// The lag learned by the formation's other links (their mean), for a link that cannot learn
    /// its own.
    pub fn share_lag(&mut self, lag: Option<f64>) {
        self.shared_lag = lag
            .filter(|_| self.cfg.share_learned_lag)
            .filter(|l| l.is_finite() && (0.0..=MAX_LAG_S).contains(l));
    }

    /// The lag link mode dates measurements by, s: its own once learned, else the formation's
    /// (with `share_learned_lag`), else the prior (0 without lag compensation).
    pub fn lag(&self) -> f64 {
        if !self.cfg.lag_compensation {
            return 0.0;
        }
        self.learned_lag()
            .or(self.shared_lag)
            .unwrap_or(self.cfg.lag_prior_s)
    }

    /// Takes an estimate that arrived at `now`; `ahead`: the leader's model where the leader is a
    /// follower of this formation.
    pub fn observe(&mut self, m: Measurement, now: f64, ahead: Option<&FollowerModel>) {
        self.estimates += 1;
        if self.stale {
            self.fresh += 1;
        }
        self.last_arrival = Some(now);
        let r = self.cfg.measurement_variance(m.reliable);
        let ell = m.x_mm + self.model.x_at(m.t);
        let dated = m.t - self.lag();
        match &mut self.leader {
            Some(l) => l.update(self.cfg.accel_psd, m.t, dated, ell, r),
            None => {
                self.leader = Some(Leader {
                    t: dated,
                    raw: m.t,
                    l: ell,
                    v: 0.0,
                    p: [r, 0.0, 100.0],
                })
            }
        }
        match (ahead, &mut self.frame) {
            (Some(lead), Some(f)) => f.update(&self.cfg, m.t, ell, r, lead),
            (Some(lead), None) => self.frame = Some(Frame::new(&self.cfg, m.t, ell, r, lead)),
            (None, _) => self.frame = None,
        }
    }

    /// Whether the link is stale at `now` (no estimate within the limit), updating it.
    pub fn check_stale(&mut self, now: f64) -> bool {
        let limit = self.cfg.stale_after_ms as f64 * 1e-3;
        let silent = self.last_arrival.is_none_or(|t| now - t > limit);
        if silent && !self.stale {
            self.stale = true;
            self.gaps += 1;
            self.fresh = 0;
        } else if !silent && self.stale && self.fresh >= self.cfg.resume_after {
            self.stale = false;
        }
        if silent {
            // A fresh start when estimates return: no old track, no old velocity, no old frame.
            self.leader = None;
            self.frame = None;
            self.fresh = 0;
        }
        self.stale
    }

    pub fn stale(&self) -> bool {
        self.stale
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The command at `now` (mm/s), or `None` while stale: the follower then holds once the last
    /// command expires, and the model assumes so. `applied`: whether the command is sent (open
    /// loop: it is not, and the model stays where the follower stays). `ahead`: what the link
    /// ahead shares where the leader is a follower of this formation (`None`: the leader is the
    /// head).
    pub fn command(&mut self, now: f64, applied: bool, ahead: Option<Ahead<'_>>) -> Option<f64> {
        let stale = self.check_stale(now);
        let c = &self.cfg;
        let horizon = f64::from(self.cfg.horizon_ms) * 1e-3;
        if stale {
            // The robot runs the last command until its horizon, then holds.
            let hold_from = self.model.t.max(now - horizon);
            let last = self.cmd;
            self.model.advance(&self.cfg, hold_from, last);
            self.model.advance(&self.cfg, now, 0.0);
            self.cmd = 0.0;
            self.from_rest = true;
            self.mode = Mode::Stale;
            self.offset = None;
            return None;
        }
        // The model to now under the command in force (the robot runs each from when it is sent).
        let in_force = if self.from_rest { 0.0 } else { self.cmd };
        self.model.advance(&self.cfg, now, in_force);
        let Some(l) = &self.leader else {
            self.mode = Mode::Stale;
            self.offset = None;
            return None;
        };
        let me = self.model.x_at(now);
        // Column mode needs the leader's command and this link's frame filter, and the head's
        // offset only where the head term steers on it.
        let column = ahead.and_then(|a| {
            let f = self.frame.as_ref().filter(|f| f.n >= c.column_after)?;
            let from_head = match a.from_head {
                Some(h) => Some(h),
                None if c.head_gain_per_s == 0.0 => None,
                None => return None,
            };
            Some((a.command?, from_head, a.model, f))
        });
        let want = match column.filter(|_| c.column) {
            Some((u, from_head, lead, f)) => {
                let (xl, vl) = lead.at(now);
                let off = xl + f.c - me;
                self.mode = Mode::Column;
                self.offset = Some(Offset {
                    mm: off,
                    sigma_mm: f.p[0].max(0.0).sqrt(),
                    leader_velocity_mm_s: vl,
                });
                // Head − this follower: the head's offset from the leader plus the leader's.
                let from_head = from_head.map_or(0.0, |h| h + off);
                u + c.k_per_s * off + c.head_gain_per_s * from_head
            }
            None => {
                let (lp, v, p) = l.predict(c.accel_psd, now);
                let ff = match ahead {
                    Some(a) if c.predecessor_feed_forward && a.command.is_some() => {
                        a.model.velocity()
                    }
                    _ => c.feed_forward * v,
                };
                self.mode = Mode::Link;
                self.offset = Some(Offset {
                    mm: lp - me,
                    sigma_mm: p[0].max(0.0).sqrt(),
                    leader_velocity_mm_s: v,
                });
                ff + c.k_per_s * (lp - me)
            }
        }
        .clamp(-c.max_speed_mm_s, c.max_speed_mm_s);
        // Slew at the actuator's acceleration: a resumed link starts from rest, not a step.
        let dt = 1.0 / c.rate_hz;
        let step = c.max_accel_mm_s2 * dt;
        let start = if self.from_rest {
            self.model.v
        } else {
            self.cmd
        };
        self.from_rest = false;
        self.cmd = want.clamp(start - step, start + step);
        if !applied {
            // Open loop: nothing is sent, the follower stays, and so does the model.
            self.cmd = 0.0;
            self.from_rest = true;
        }
        Some(self.cmd)
    }

    /// The link as the last command saw it (`None` while stale or before any estimate).
    pub fn offset(&self) -> Option<Offset> {
        self.offset
    }

    pub fn last_arrival(&self) -> Option<f64> {
        self.last_arrival
    }

    pub fn last_command(&self) -> f64 {
        self.cmd
    }

    /// The follower's model (what it was commanded, through the actuator's lag and limits).
    pub fn model(&self) -> &FollowerModel {
        &self.model
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same actuator the testbed simulates (lag, limits).
    fn actuate(c: &ControlConfig, x: &mut f64, v: &mut f64, target: f64, dt: f64) {
        let a = ((target.clamp(-c.max_speed_mm_s, c.max_speed_mm_s) - *v) / c.actuator_lag_s)
            .clamp(-c.max_accel_mm_s2, c.max_accel_mm_s2);
        let v0 = *v;
        *v = (v0 + a * dt).clamp(-c.max_speed_mm_s, c.max_speed_mm_s);
        *x += 0.5 * (v0 + *v) * dt;
    }

    /// The testbed's sweep: ±100 mm at `speed` mm/s, turnarounds at 20 mm/s², 2 s dwells.
    struct Sweep {
        x: f64,
        v: f64,
        dir: f64,
        dwell: f64,
    }

    impl Sweep {
        fn new() -> Self {
            Self {
                x: 0.0,
                v: 0.0,
                dir: 1.0,
                dwell: 0.0,
            }
        }
        fn step(&mut self, speed: f64, dt: f64) -> f64 {
            let a = 20.0;
            if self.dwell > 0.0 {
                self.dwell -= dt;
                return self.x;
            }
            // Brake so as to stop at the end.
            let to_end = 100.0 - self.dir * self.x;
            let want = if to_end <= self.v.abs() * self.v.abs() / (2.0 * a) {
                0.0
            } else {
                self.dir * speed
            };
            self.v += (want - self.v).clamp(-a * dt, a * dt);
            self.x += self.v * dt;
            if self.v.abs() < 1e-9 && to_end < 1.0 {
                self.dir = -self.dir;
                self.dwell = 2.0;
            }
            self.x
        }
    }

    /// Estimate noise: Gaussian (Box-Muller on a xorshift), as an AR(1) process sampled at
    /// 50 Hz and correlated over one window (1.28 s), as successive windows' errors are.
    struct Noise(u64);

    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
        fn gauss(&mut self) -> f64 {
            let (a, b) = (self.uniform().max(1e-12), self.uniform());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }
        /// The next value after `prev` of an AR(1) process with standard deviation `sigma`.
        fn ar1(&mut self, prev: f64, sigma: f64) -> f64 {
            let rho = (-0.02f64 / 1.28).exp();
            rho * prev + (1.0 - rho * rho).sqrt() * sigma * self.gauss()
        }
    }

    /// How the synthetic column senses: each follower's ALL sees `x_ahead(t − wake_lag) −
    /// x_self(t)` (the testbed's physics), plus AR(1) noise of `sigma` mm; the estimate of the
    /// sample at `t` reaches the controller `latency` later. 50 estimates and 20 commands a second.
    #[derive(Clone, Copy)]
    struct Sensing {
        wake_lag: f64,
        latency: f64,
        sigma: f64,
    }

    const SENSING: Sensing = Sensing {
        wake_lag: 0.45,
        latency: 0.04,
        sigma: 10.0,
    };

    /// What a run of the synthetic column gives.
    struct Run {
        /// Per follower: RMS true offset from the robot ahead, and from the head, after 20 s.
        link_rms: Vec<f64>,
        head_rms: Vec<f64>,
        /// Per 50 ms tick: (t, the true offset of the first follower, its command, every mode).
        trace: Vec<(f64, f64, f64, Vec<Mode>)>,
        /// The lag each follower's column filter learned.
        lags: Vec<Option<f64>>,
        /// Per link, the amplitude of its error at the pushed frequency, and of each follower's
        /// error from the head.
        pushed: Vec<f64>,
        pushed_head: Vec<f64>,
    }

    /// A column of `n` followers behind the sweep at `speed`, 120 s; `silent`: link `i`'s
    /// estimates stop from `a` to `b` s.
    fn column(
        cfg: &ControlConfig,
        n: usize,
        speed: f64,
        s: Sensing,
        silent: Option<(usize, f64, f64)>,
    ) -> Run {
        column_disturbed(cfg, n, speed, s, silent, None)
    }

    /// `column`, with a lateral current pushing follower `j` at `a·sin(ω·t)` mm/s (what its
    /// model does not know).
    fn column_disturbed(
        cfg: &ControlConfig,
        n: usize,
        speed: f64,
        s: Sensing,
        silent: Option<(usize, f64, f64)>,
        push: Option<(usize, f64, f64)>,
    ) -> Run {
        let dt = 0.001;
        let mut ctl: Vec<LinkController> = (0..n)
            .map(|_| LinkController::new(cfg.clone(), 0.0))
            .collect();
        let mut x = vec![0.0; n + 1];
        let mut v = vec![0.0; n + 1];
        let mut target = vec![0.0; n];
        let mut last_cmd = vec![0.0; n];
        // Every robot's position history, and the estimates on their way.
        let mut hist: Vec<std::collections::VecDeque<(f64, f64)>> = vec![Default::default(); n + 1];
        let mut flight: std::collections::VecDeque<(f64, usize, Measurement)> = Default::default();
        let mut noise = vec![0.0; n];
        let mut src = Noise(987654321);
        let mut sweep = Sweep::new();
        let (mut s_link, mut s_head) = (vec![0.0; n], vec![0.0; n]);
        let mut count = 0usize;
        let mut trace = Vec::new();
        let horizon = f64::from(cfg.horizon_ms) * 1e-3;
        // Σ e_i(t)·e^{−iωt} over the last 60 s, per link (the pushed frequency's component).
        let mut phasor = vec![(0.0, 0.0); n];
        let mut phasor_head = vec![(0.0, 0.0); n];
        for k in 0..120_000 {
            let t = k as f64 * dt;
            x[0] = sweep.step(speed, dt);
            for (h, xi) in hist.iter_mut().zip(&x) {
                h.push_back((t, *xi));
                while h.len() > 3000 {
                    h.pop_front();
                }
            }
            if k % 20 == 0 {
                for i in 0..n {
                    noise[i] = src.ar1(noise[i], s.sigma);
                    let then = t - s.wake_lag;
                    let ahead = hist[i].iter().find(|h| h.0 >= then).map_or(x[i], |h| h.1);
                    let quiet = silent.is_some_and(|(j, a, b)| j == i && t >= a && t < b);
                    if !quiet && t > s.wake_lag {
                        let m = Measurement {
                            t,
                            x_mm: ahead - x[i + 1] + noise[i],
                            reliable: true,
                        };
                        flight.push_back((t + s.latency, i, m));
                    }
                }
            }
            while flight.front().is_some_and(|f| f.0 <= t) {
                let Some((_, i, m)) = flight.pop_front() else {
                    break;
                };
                let (before, rest) = ctl.split_at_mut(i);
                rest[0].observe(m, t, before.last().map(|c| c.model()));
            }
            if k % 50 == 0 {
                let mut from_head: Option<f64> = Some(0.0);
                let learned: Vec<f64> = ctl.iter().filter_map(|c| c.learned_lag()).collect();
                let shared = (!learned.is_empty())
                    .then(|| learned.iter().sum::<f64>() / learned.len() as f64);
                for i in 0..n {
                    let (before, rest) = ctl.split_at_mut(i);
                    let ahead = before.last().map(|p| Ahead {
                        model: p.model(),
                        command: (!p.stale()).then(|| p.last_command()),
                        from_head,
                    });
                    rest[0].share_lag(shared);
                    match rest[0].command(t, true, ahead) {
                        Some(c) => {
                            target[i] = c;
                            last_cmd[i] = t;
                        }
                        // The robot runs the last command to its horizon, then holds.
                        None if t - last_cmd[i] >= horizon => target[i] = 0.0,
                        None => {}
                    }
                    from_head = match (from_head, rest[0].offset()) {
                        (Some(h), Some(o)) => Some(h + o.mm),
                        _ => None,
                    };
                }
                trace.push((
                    t,
                    x[0] - x[1],
                    ctl[0].last_command(),
                    ctl.iter().map(|c| c.mode()).collect(),
                ));
            }
            for i in 0..n {
                let (mut xi, mut vi) = (x[i + 1], v[i + 1]);
                actuate(cfg, &mut xi, &mut vi, target[i], dt);
                if let Some((j, a, w)) = push.filter(|p| p.0 == i) {
                    let _ = j;
                    xi += a * (w * t).sin() * dt;
                }
                x[i + 1] = xi;
                v[i + 1] = vi;
            }
            if let Some((_, _, w)) = push.filter(|_| t >= 60.0) {
                for i in 0..n {
                    for (p, e) in [
                        (&mut phasor[i], x[i] - x[i + 1]),
                        (&mut phasor_head[i], x[0] - x[i + 1]),
                    ] {
                        p.0 += e * (w * t).cos();
                        p.1 -= e * (w * t).sin();
                    }
                }
            }
            if t > 20.0 {
                for i in 0..n {
                    s_link[i] += (x[i] - x[i + 1]).powi(2);
                    s_head[i] += (x[0] - x[i + 1]).powi(2);
                }
                count += 1;
            }
        }
        let rms = |s: Vec<f64>| s.iter().map(|s| (s / count as f64).sqrt()).collect();
        Run {
            link_rms: rms(s_link),
            head_rms: rms(s_head),
            trace,
            lags: ctl
                .iter()
                .map(|c| c.frame.as_ref().map(|f| f.tau))
                .collect(),
            pushed: phasor.iter().map(|p| p.0.hypot(p.1)).collect(),
            pushed_head: phasor_head.iter().map(|p| p.0.hypot(p.1)).collect(),
        }
    }

    #[test]
    fn the_loop_tracks_a_sweep_within_its_target_and_is_stable() {
        for cfg in [ControlConfig::default(), ControlConfig::link_only()] {
            for speed in [400.0 / 60.0, 800.0 / 60.0] {
                let r = column(&cfg, 1, speed, SENSING, None);
                // Standing still the offset would be the sweep itself, ≈ 60 mm RMS.
                assert!(
                    r.link_rms[0] < 20.0,
                    "speed {speed:.1} mm/s: RMS {:.1} mm",
                    r.link_rms[0]
                );
            }
            // Twice the lag and latency still converges (margin), though worse.
            let late = Sensing {
                wake_lag: 0.9,
                latency: 0.08,
                ..SENSING
            };
            let r = column(&cfg, 1, 800.0 / 60.0, late, None);
            assert!(
                r.link_rms[0] < 30.0,
                "doubled delay: RMS {:.1} mm",
                r.link_rms[0]
            );
        }
    }

    #[test]
    fn dating_the_measurements_by_the_lag_brings_the_first_follower_closer() {
        let lagged = ControlConfig {
            column: false,
            ..ControlConfig::default()
        };
        let a = column(&lagged, 1, 600.0 / 60.0, SENSING, None).link_rms[0];
        let b = column(&ControlConfig::link_only(), 1, 600.0 / 60.0, SENSING, None).link_rms[0];
        eprintln!(
            "first follower RMS: lag {} s: {a:.1} mm, none: {b:.1} mm",
            lagged.lag_prior_s
        );
        assert!(a < b, "with the prior lag {a:.1} mm, without {b:.1} mm");
    }

    #[test]
    fn a_silent_link_goes_stale_holds_and_resumes_without_a_jump() {
        let cfg = ControlConfig::default();
        let r = column(&cfg, 1, 600.0 / 60.0, SENSING, Some((0, 40.0, 50.0)));
        let trace = r.trace;
        // Within the stale limit plus the latency and one tick no command is made.
        let during: Vec<_> = trace.iter().filter(|p| p.0 > 40.7 && p.0 < 50.0).collect();
        assert!(
            !during.is_empty() && during.iter().all(|p| p.2 == 0.0 && p.3[0] == Mode::Stale),
            "commands while stale"
        );
        // After resuming, successive commands never step by more than the slew limit.
        let after: Vec<_> = trace.iter().filter(|p| p.0 >= 50.0 && p.0 < 60.0).collect();
        let step = cfg.max_accel_mm_s2 / cfg.rate_hz * 1.001;
        for w in after.windows(2) {
            assert!(
                (w[1].2 - w[0].2).abs() <= step,
                "jump {:?} -> {:?}",
                w[0],
                w[1]
            );
        }
        assert!(after.iter().any(|p| p.2 != 0.0), "never resumed");
    }

    /// The ratio of the error a push on follower 2 leaves between followers 2 and 3 to the one
    /// it leaves between 1 and 2, at the push's frequency (clean, undelayed estimates but for
    /// the wake's lag; the head still).
    fn passed_on(cfg: &ControlConfig, w: f64) -> (f64, f64) {
        let clean = Sensing {
            sigma: 0.0,
            ..SENSING
        };
        let r = column_disturbed(cfg, 4, 0.0, clean, None, Some((1, 2.0, w)));
        (
            r.pushed[2] / r.pushed[1],
            r.pushed_head[2] / r.pushed_head[1],
        )
    }

    #[test]
    fn the_column_is_string_stable_at_every_frequency() {
        let freqs = [0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0];
        let run = |cfg: &ControlConfig| -> Vec<(f64, f64)> {
            freqs.iter().map(|w| passed_on(cfg, *w)).collect()
        };
        let col = run(&ControlConfig::default());
        let link = run(&ControlConfig::link_only());
        eprintln!(
            "ω {freqs:?}\n(next link's error / pushed link's, next follower's error from the head / \
             pushed follower's):\ncolumn {col:.3?}\nlink only {link:.3?}"
        );
        for (w, g) in freqs.iter().zip(&col) {
            assert!(
                g.1 <= 1.0,
                "column mode: f3 ends {:.3} as far from the head as the pushed f2 at {w} rad/s",
                g.1
            );
        }
        let worst = |r: &[(f64, f64)]| r.iter().map(|g| g.1).fold(0.0, f64::max);
        assert!(worst(&col) < worst(&link), "{col:?} against {link:?}");
    }

    #[test]
    fn a_column_of_eight_holds_the_heads_line_where_link_following_drifts() {
        let speed = 600.0 / 60.0;
        let col = column(&ControlConfig::default(), 7, speed, SENSING, None);
        let link = column(&ControlConfig::link_only(), 7, speed, SENSING, None);
        eprintln!(
            "from the head, column: {:.1?}\nlink only: {:.1?}\nfrom the robot ahead, column: {:.1?}\nlink only: {:.1?}\nlags learned: {:.3?}",
            col.head_rms, link.head_rms, col.link_rms, link.link_rms, col.lags
        );
        let last = |r: &Run| r.head_rms[6];
        assert!(
            last(&col) < last(&link),
            "seventh follower from the head: column {:.1}, link only {:.1}",
            last(&col),
            last(&link)
        );
        // Link following adds each link's lag: the error from the head grows link by link; in
        // column mode it grows by less than half as much from the first follower to the seventh.
        let growth = |r: &Run| r.head_rms[6] - r.head_rms[0];
        assert!(
            growth(&col) < 0.5 * growth(&link),
            "growth from f1 to f7: column {:.1} mm, link only {:.1} mm",
            growth(&col),
            growth(&link)
        );
        // Every link behind the first is closer to the robot ahead than link following keeps it.
        for i in 1..7 {
            assert!(col.link_rms[i] < link.link_rms[i], "link {}", i + 1);
        }
        // Every follower but the first runs in column mode by the end.
        let modes = &col.trace.last().expect("a trace").3;
        assert_eq!(modes[0], Mode::Link);
        assert!(modes[1..].iter().all(|m| *m == Mode::Column), "{modes:?}");
    }

    /// The search the column's defaults came from (`cargo test -p wakeline-formation grid --
    /// --ignored --nocapture`): the synthetic column of eight at 600 mm/min.
    #[test]
    #[ignore]
    fn grid() {
        for ff in [0.5, 0.75, 1.0] {
            for lag in [0.3, 0.45, 0.6] {
                for k in [0.8, 1.2] {
                    let cfg = ControlConfig {
                        feed_forward: ff,
                        lag_prior_s: lag,
                        k_per_s: k,
                        ..ControlConfig::default()
                    };
                    let r = column(&cfg, 1, 600.0 / 60.0, SENSING, None);
                    eprintln!(
                        "ff {ff} lag {lag} k {k}: first follower {:.1} mm",
                        r.link_rms[0]
                    );
                }
            }
        }
    }

    #[test]
    fn the_column_learns_the_wake_lag() {
        let prior = ControlConfig::default().lag_prior_s;
        for wake_lag in [0.15, 1.0] {
            let s = Sensing {
                wake_lag,
                ..SENSING
            };
            let r = column(&ControlConfig::default(), 7, 600.0 / 60.0, s, None);
            // Each link's lag is weakly observable (only the turnarounds tell it from the frame
            // offset); the formation shares their mean.
            let lags: Vec<f64> = r.lags[1..]
                .iter()
                .map(|l| l.expect("a column filter"))
                .collect();
            let mean = lags.iter().sum::<f64>() / lags.len() as f64;
            eprintln!("wake lag {wake_lag} s: learned {lags:.3?}, mean {mean:.3}");
            // From a prior far off, the learned lag goes at least half the way to the wake's.
            assert!(
                (mean - wake_lag).abs() < 0.5 * (prior - wake_lag).abs(),
                "learned {mean:.3} s on average, the wake's {wake_lag} s, the prior {prior} s"
            );
        }
    }

    #[test]
    fn a_stale_link_ahead_drops_the_follower_behind_to_link_mode_and_back() {
        let r = column(
            &ControlConfig::default(),
            4,
            600.0 / 60.0,
            SENSING,
            Some((1, 40.0, 50.0)),
        );
        let at = |t: f64| {
            r.trace
                .iter()
                .find(|p| p.0 >= t)
                .map(|p| p.3.clone())
                .expect("traced")
        };
        use Mode::{Column, Link, Stale};
        assert_eq!(at(39.0), vec![Link, Column, Column, Column]);
        // f2's link is stale: f3 follows f2 on its own estimates meanwhile, and f4 goes on
        // following f3's commands (the head's line past a stale link is unknown, but column
        // mode without the head term does not need it).
        assert_eq!(at(45.0), vec![Link, Stale, Link, Column]);
        // Back in column mode once f2's link is fresh and its new filter has its estimates.
        assert_eq!(at(58.0), vec![Link, Column, Column, Column]);
    }
}
