//! One link's controller: keep the follower behind its leader from the follower's estimates of
//! the leader's lateral offset.
//!
//! The estimate `x̂` is the leader's offset from the follower (leader − follower) at the
//! estimate's sample time. The controller keeps a model of its own follower's lateral motion,
//! driven by the commands it sends through the actuator's published dynamics (lag, rate and
//! acceleration limits), and turns each `x̂` into a measurement of the leader's position in
//! that model's frame, `ℓ = x̂ + x_model(t_sample)`. A constant-velocity Kalman filter on `ℓ`
//! gives the leader's position and lateral velocity; the command is
//!
//! `v = v̂_leader + k · (ℓ̂(now) − x_model(now))`,
//!
//! feed-forward of the leader's velocity plus a proportional pull onto the predicted offset,
//! clamped to the actuator's rate and slewed at its acceleration. Error in the model (the
//! real lag, a disturbance) shows up in `ℓ` as a slowly varying offset and is pulled out by the
//! `k` term: that is the only feedback path, a standard delayed loop
//! `L(s) = k·e^{−sT} / (s·(1 + τ_a·s))`; at the defaults (k = 0.8 /s, τ_a = 0.3 s, T ≤ 0.4 s
//! from sample to actuator) its crossover is ≈ 0.78 rad/s and its phase margin ≈ 59°
//! (`docs/method.md`, Formations).
//!
//! The single-window x̂ is the measurement (its noise is correlated over the window, so its
//! variance is inflated by `window_correlation`); outside the model's reliable range it counts
//! for far less.

use serde::{Deserialize, Serialize};

/// Controller gains and limits (configuration: `--control FILE`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// Proportional gain on the predicted offset, 1/s.
    pub k_per_s: f64,
    /// Weight of the leader's velocity feed-forward (1: all of it, 0: pure proportional).
    pub feed_forward: f64,
    /// When the leader is itself a follower of this formation, feed forward its velocity as
    /// this service commands it (its actuator model) instead of the filter's: exact where the
    /// filter's is noisy, so errors do not grow down the column as fast.
    pub predecessor_feed_forward: bool,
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

impl ControlConfig {
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let checks = [
            ("k_per_s", pos(self.k_per_s) && self.k_per_s <= 10.0),
            (
                "feed_forward",
                self.feed_forward.is_finite() && (0.0..=1.5).contains(&self.feed_forward),
            ),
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
}

/// The controller's model of its follower: the actuator driven by the commands sent.
#[derive(Debug, Clone, Default)]
struct Model {
    t: f64,
    x: f64,
    v: f64,
    /// (t, x) history, for the position at an estimate's sample time.
    hist: std::collections::VecDeque<(f64, f64)>,
}

impl Model {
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
        self.hist.push_back((self.t, self.x));
        while self.hist.front().is_some_and(|h| h.0 < self.t - 10.0) {
            self.hist.pop_front();
        }
    }

    fn x_at(&self, t: f64) -> f64 {
        let i = self.hist.partition_point(|h| h.0 <= t);
        match (
            i.checked_sub(1).and_then(|j| self.hist.get(j)),
            self.hist.get(i),
        ) {
            (Some(a), Some(b)) if b.0 > a.0 => a.1 + (b.1 - a.1) * (t - a.0) / (b.0 - a.0),
            (Some(a), _) => a.1 + self.v * (t - a.0).min(0.0),
            (None, Some(b)) => b.1,
            (None, None) => self.x,
        }
    }
}

/// Constant-velocity Kalman filter on the leader's position in the model's frame.
#[derive(Debug, Clone)]
struct Leader {
    t: f64,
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

    fn update(&mut self, q: f64, t: f64, z: f64, r: f64) {
        if t < self.t {
            return; // out of order: never rewind
        }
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

/// What one estimate says, as the controller takes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// The estimate's sample time, s (any clock the controller's `now` shares).
    pub t: f64,
    /// Leader − follower, mm.
    pub x_mm: f64,
    pub reliable: bool,
}

/// One link's controller.
#[derive(Debug, Clone)]
pub struct LinkController {
    cfg: ControlConfig,
    model: Model,
    leader: Option<Leader>,
    /// Arrival (controller clock) of the newest estimate.
    last_arrival: Option<f64>,
    fresh: u32,
    stale: bool,
    cmd: f64,
    /// The next command starts from the model's velocity (at start and after a stale spell).
    from_rest: bool,
    pub estimates: u64,
    pub gaps: u64,
}

impl LinkController {
    pub fn new(cfg: ControlConfig, now: f64) -> Self {
        Self {
            model: Model {
                t: now,
                ..Model::default()
            },
            cfg,
            leader: None,
            last_arrival: None,
            fresh: 0,
            stale: true,
            cmd: 0.0,
            from_rest: true,
            estimates: 0,
            gaps: 0,
        }
    }

    /// Takes an estimate that arrived at `now`.
    pub fn observe(&mut self, m: Measurement, now: f64) {
        self.estimates += 1;
        if self.stale {
            self.fresh += 1;
        }
        self.last_arrival = Some(now);
        let r = self.cfg.x_noise_mm.powi(2)
            * self.cfg.window_correlation
            * if m.reliable {
                1.0
            } else {
                self.cfg.unreliable_factor
            };
        let z = m.x_mm + self.model.x_at(m.t);
        match &mut self.leader {
            Some(l) => l.update(self.cfg.accel_psd, m.t, z, r),
            None => {
                self.leader = Some(Leader {
                    t: m.t,
                    l: z,
                    v: 0.0,
                    p: [r, 0.0, 100.0],
                })
            }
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
            // A fresh start when estimates return: no old track, no old velocity.
            self.leader = None;
            self.fresh = 0;
        }
        self.stale
    }

    pub fn stale(&self) -> bool {
        self.stale
    }

    /// The command at `now` (mm/s), or `None` while stale: the follower then holds once the last
    /// command expires, and the model assumes so. `applied`: whether the command is sent (open
    /// loop: it is not, and the model stays where the follower stays).
    pub fn command(&mut self, now: f64, applied: bool, predecessor_v: Option<f64>) -> Option<f64> {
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
            return None;
        }
        let Some(l) = &self.leader else {
            return None;
        };
        let (lp, v, _) = l.predict(c.accel_psd, now);
        let ff = match predecessor_v {
            Some(vp) if c.predecessor_feed_forward => vp,
            _ => c.feed_forward * v,
        };
        let want = (ff + c.k_per_s * (lp - self.model.x_at(now)))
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
        if applied {
            self.model.advance(&self.cfg, now, self.cmd);
        } else {
            self.cmd = 0.0;
            self.from_rest = true;
            self.model.advance(&self.cfg, now, 0.0);
        }
        Some(self.cmd)
    }

    /// The leader's offset from the follower now (mm), its standard deviation and the
    /// leader's velocity, from the filter.
    pub fn offset(&self, now: f64) -> Option<(f64, f64, f64)> {
        let l = self.leader.as_ref()?;
        let (lp, v, p) = l.predict(self.cfg.accel_psd, now);
        Some((lp - self.model.x_at(now), p[0].max(0.0).sqrt(), v))
    }

    pub fn last_arrival(&self) -> Option<f64> {
        self.last_arrival
    }

    pub fn last_command(&self) -> f64 {
        self.cmd
    }

    /// The follower's velocity as this controller's model has it (what it was commanded, through
    /// the actuator's lag and limits), mm/s.
    pub fn model_velocity(&self) -> f64 {
        self.model.v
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
        fn new(seed: u64) -> Self {
            Self(seed)
        }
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

    /// The loop in discrete time: estimates at 50 Hz of the true offset `delay` old, with AR(1)
    /// noise of `sigma` mm correlated over a window (1.28 s); returns the RMS true offset.
    fn closed_loop(
        cfg: &ControlConfig,
        speed: f64,
        delay: f64,
        sigma: f64,
        stop_at: Option<(f64, f64)>,
    ) -> (f64, Vec<(f64, f64, f64)>) {
        let mut ctl = LinkController::new(cfg.clone(), 0.0);
        let (mut x, mut v) = (0.0, 0.0);
        let dt = 0.001;
        let mut hist: std::collections::VecDeque<(f64, f64)> = Default::default();
        let mut noise = 0.0;
        let mut src = Noise::new(12345);
        let (mut target, mut last_cmd) = (0.0, 0.0);
        let (mut s2, mut n) = (0.0, 0);
        let mut trace = Vec::new();
        let mut sweep = Sweep::new();
        for k in 0..120_000 {
            let t = k as f64 * dt;
            let xl = sweep.step(speed, dt);
            hist.push_back((t, xl - x));
            if k % 20 == 0 {
                noise = src.ar1(noise, sigma);
                let silent = stop_at.is_some_and(|(a, b)| t >= a && t < b);
                if !silent && t > delay {
                    while hist.front().is_some_and(|h| h.0 < t - delay) {
                        hist.pop_front();
                    }
                    let (ts, e) = hist.front().copied().unwrap_or((t, 0.0));
                    ctl.observe(
                        Measurement {
                            t: ts,
                            x_mm: e + noise,
                            reliable: true,
                        },
                        t,
                    );
                }
            }
            if k % 50 == 0 {
                match ctl.command(t, true, None) {
                    Some(c) => {
                        target = c;
                        last_cmd = t;
                    }
                    // The robot runs the last command to its horizon, then holds.
                    None if t - last_cmd >= f64::from(cfg.horizon_ms) * 1e-3 => target = 0.0,
                    None => {}
                }
                trace.push((t, xl - x, ctl.last_command()));
            }
            actuate(cfg, &mut x, &mut v, target, dt);
            if t > 20.0 {
                s2 += (xl - x).powi(2);
                n += 1;
            }
        }
        ((s2 / n as f64).sqrt(), trace)
    }

    /// A column of `n` followers behind the sweep, each with its own noisy, late estimates of
    /// the robot ahead: RMS offset of each follower from the head after 20 s.
    fn chain(cfg: &ControlConfig, n: usize, speed: f64, delay: f64, sigma: f64) -> Vec<f64> {
        let dt = 0.001;
        let mut ctl: Vec<LinkController> = (0..n)
            .map(|_| LinkController::new(cfg.clone(), 0.0))
            .collect();
        let mut x = vec![0.0; n + 1];
        let mut v = vec![0.0; n + 1];
        let mut target = vec![0.0; n];
        let mut hist: Vec<std::collections::VecDeque<(f64, f64)>> = vec![Default::default(); n];
        let mut noise = vec![0.0; n];
        let mut src = Noise::new(987654321);
        let mut sweep = Sweep::new();
        let mut s2 = vec![0.0; n];
        let mut count = 0usize;
        for k in 0..120_000 {
            let t = k as f64 * dt;
            x[0] = sweep.step(speed, dt);
            for i in 0..n {
                hist[i].push_back((t, x[i] - x[i + 1]));
            }
            if k % 20 == 0 {
                for i in 0..n {
                    noise[i] = src.ar1(noise[i], sigma);
                    while hist[i].front().is_some_and(|h| h.0 < t - delay) {
                        hist[i].pop_front();
                    }
                    if t > delay {
                        let (ts, e) = hist[i].front().copied().unwrap_or((t, 0.0));
                        ctl[i].observe(
                            Measurement {
                                t: ts,
                                x_mm: e + noise[i],
                                reliable: true,
                            },
                            t,
                        );
                    }
                }
            }
            if k % 50 == 0 {
                for i in 0..n {
                    let pred = (i > 0).then(|| ctl[i - 1].model_velocity());
                    if let Some(c) = ctl[i].command(t, true, pred) {
                        target[i] = c;
                    }
                }
            }
            for i in 0..n {
                let (mut xi, mut vi) = (x[i + 1], v[i + 1]);
                actuate(cfg, &mut xi, &mut vi, target[i], dt);
                x[i + 1] = xi;
                v[i + 1] = vi;
            }
            if t > 20.0 {
                for i in 0..n {
                    s2[i] += (x[0] - x[i + 1]).powi(2);
                }
                count += 1;
            }
        }
        s2.iter().map(|s| (s / count as f64).sqrt()).collect()
    }

    #[test]
    fn feeding_the_predecessors_commanded_velocity_forward_slows_the_growth_down_the_column() {
        let with = ControlConfig::default();
        let without = ControlConfig {
            predecessor_feed_forward: false,
            ..ControlConfig::default()
        };
        let a = chain(&with, 7, 600.0 / 60.0, 0.35, 10.0);
        let b = chain(&without, 7, 600.0 / 60.0, 0.35, 10.0);
        eprintln!("from the head, with: {a:.1?}\nwithout: {b:.1?}");
        assert_eq!(
            a[0], b[0],
            "the first follower's leader is the head: nothing to feed forward"
        );
        assert!(
            a[6] < b[6],
            "last follower: {:.1} with, {:.1} without",
            a[6],
            b[6]
        );
        // Errors still grow down the column (each link adds its own estimate noise).
        assert!(a[6] > a[0]);
    }

    #[test]
    #[ignore]
    fn grid() {
        for k in [0.4, 0.6, 0.8, 1.0, 1.5] {
            for ff in [0.0, 0.5, 1.0] {
                for q in [10.0, 60.0, 300.0] {
                    let cfg = ControlConfig {
                        k_per_s: k,
                        feed_forward: ff,
                        accel_psd: q,
                        ..ControlConfig::default()
                    };
                    let r: Vec<String> = [400.0, 800.0]
                        .iter()
                        .map(|s| format!("{:.1}", closed_loop(&cfg, s / 60.0, 0.35, 10.0, None).0))
                        .collect();
                    let r0: Vec<String> = [400.0, 800.0]
                        .iter()
                        .map(|s| format!("{:.1}", closed_loop(&cfg, s / 60.0, 0.35, 0.0, None).0))
                        .collect();
                    eprintln!("k {k} ff {ff} q {q}: noisy {r:?} clean {r0:?}");
                }
            }
        }
    }

    #[test]
    fn the_loop_tracks_a_sweep_within_its_target_and_is_stable() {
        let cfg = ControlConfig::default();
        for speed in [400.0 / 60.0, 800.0 / 60.0] {
            let (rms, _) = closed_loop(&cfg, speed, 0.35, 10.0, None);
            // Standing still the offset would be the sweep itself, ≈ 60 mm RMS.
            assert!(rms < 20.0, "speed {speed:.1} mm/s: RMS {rms:.1} mm");
        }
        // Twice the delay still converges (margin), though worse.
        let (rms, _) = closed_loop(&cfg, 800.0 / 60.0, 0.8, 10.0, None);
        assert!(rms < 30.0, "doubled delay: RMS {rms:.1} mm");
    }

    #[test]
    fn a_silent_link_goes_stale_holds_and_resumes_without_a_jump() {
        let cfg = ControlConfig::default();
        let (_, trace) = closed_loop(&cfg, 600.0 / 60.0, 0.35, 10.0, Some((40.0, 50.0)));
        // Within the stale limit plus one tick no command is made.
        let during: Vec<_> = trace.iter().filter(|p| p.0 > 40.6 && p.0 < 50.0).collect();
        assert!(
            !during.is_empty() && during.iter().all(|p| p.2 == 0.0),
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
}
