//! Temporal fusion of per-window outputs (docs/design.md, "Estimation": beyond the paper). Within a pass the speed
//! class and direction are constant and successive windows overlap, so:
//!
//! - speed and direction: a recursive Bayes filter over the classes with tempered likelihoods
//!   (a window overlapping its neighbours carries 1/sl of an independent look per sample step)
//!   and exponential forgetting with time constant τ, so the posterior follows a change;
//! - x: a constant-velocity Kalman tracker of x̂ whose velocity is itself evidence for the
//!   direction (its sign) and the speed (its magnitude against the class speeds), used while
//!   x̂ is inside the unsaturated range;
//! - a turnaround is detected when confident single-window directions disagree with the fused
//!   one for a run of windows: the class evidence and the tracker's velocity restart cleanly.
//!   A sequence gap restarts everything (the service calls `reset`).

use serde::{Deserialize, Serialize};
use wakeline_schema::{LabelSpec, StateEstimate};

use crate::prediction::Prediction;
use crate::prob::{argmax, argmax_f64, normal_cdf, softmax_f64};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FusionConfig {
    /// Memory of the class evidence, s.
    pub tau_s: f64,
    /// Consecutive confident disagreeing windows that signal a turnaround (0: sl / 2).
    pub switch_windows: usize,
    /// Single-window direction probability that counts as confident.
    pub switch_confidence: f32,
    /// Measurement noise of the single-window x̂ for the tracker, mm.
    pub x_noise_mm: f64,
    /// Process noise of the tracker (white acceleration spectral density), mm²/s³.
    pub accel_psd: f64,
    /// Spread of the velocity evidence around a class speed, mm/s.
    pub speed_sigma_mm_s: f64,
    /// Use the tracker's velocity as evidence (only within this fraction of the clip range).
    pub velocity_evidence: bool,
    pub velocity_range: f64,
}

impl Default for FusionConfig {
    fn default() -> Self {
        Self {
            tau_s: 6.0,
            switch_windows: 0,
            switch_confidence: 0.7,
            x_noise_mm: 12.0,
            accel_psd: 4.0,
            speed_sigma_mm_s: 1.5,
            velocity_evidence: true,
            velocity_range: 0.85,
        }
    }
}

/// Constant-velocity Kalman filter on x (mm).
#[derive(Debug, Clone)]
struct Tracker {
    x: f64,
    v: f64,
    /// Covariance [[pxx, pxv], [pxv, pvv]].
    p: [f64; 3],
    updates: u64,
}

impl Tracker {
    fn new(x: f64, r: f64) -> Self {
        Self {
            x,
            v: 0.0,
            p: [r, 0.0, 400.0],
            updates: 0,
        }
    }

    fn restart_velocity(&mut self) {
        self.v = 0.0;
        self.p[1] = 0.0;
        self.p[2] = 400.0;
        self.updates = 0;
    }

    fn step(&mut self, dt: f64, z: f64, r: f64, q: f64) {
        // Predict.
        self.x += self.v * dt;
        let [pxx, pxv, pvv] = self.p;
        let pxx = pxx + 2.0 * dt * pxv + dt * dt * pvv + q * dt.powi(3) / 3.0;
        let pxv = pxv + dt * pvv + q * dt * dt / 2.0;
        let pvv = pvv + q * dt;
        // Update with z.
        let s = pxx + r;
        let (kx, kv) = (pxx / s, pxv / s);
        let y = z - self.x;
        self.x += kx * y;
        self.v += kv * y;
        self.p = [(1.0 - kx) * pxx, (1.0 - kx) * pxv, pvv - kv * pxv];
        self.updates += 1;
    }
}

/// The fused state of one robot's leader.
#[derive(Debug, Clone)]
pub struct Fuser {
    cfg: FusionConfig,
    clip: f64,
    /// Class speeds, mm/s.
    speeds: Vec<f64>,
    /// Whether the direction classes are P (towards +x) and N.
    pn: bool,
    w: f64,
    switch_windows: usize,
    l_speed: Vec<f64>,
    l_dir: Vec<f64>,
    tracker: Option<Tracker>,
    last_t: Option<f64>,
    disagree: usize,
    /// Turnarounds detected.
    pub restarts: u64,
    /// Updates refused (a non-finite prediction or time).
    pub rejected: u64,
}

impl Fuser {
    pub fn new(cfg: FusionConfig, labels: &LabelSpec, sl: usize) -> Self {
        let switch_windows = if cfg.switch_windows == 0 {
            (sl / 2).max(1)
        } else {
            cfg.switch_windows
        };
        Self {
            clip: f64::from(labels.x_clip_mm),
            speeds: labels
                .speed_classes_mm_min
                .iter()
                .map(|&c| f64::from(c) / 60.0)
                .collect(),
            pn: labels.direction_classes.len() == 2
                && labels.direction_classes[0] == "P"
                && labels.direction_classes[1] == "N",
            w: 1.0 / sl.max(1) as f64,
            switch_windows,
            l_speed: vec![0.0; labels.speed_classes_mm_min.len()],
            l_dir: vec![0.0; labels.direction_classes.len()],
            tracker: None,
            last_t: None,
            disagree: 0,
            restarts: 0,
            rejected: 0,
            cfg,
        }
    }

    /// Forget everything (after a sequence gap).
    pub fn reset(&mut self) {
        self.l_speed.iter_mut().for_each(|l| *l = 0.0);
        self.l_dir.iter_mut().for_each(|l| *l = 0.0);
        self.tracker = None;
        self.last_t = None;
        self.disagree = 0;
    }

    fn restart_classes(&mut self) {
        self.l_speed.iter_mut().for_each(|l| *l = 0.0);
        self.l_dir.iter_mut().for_each(|l| *l = 0.0);
        if let Some(t) = &mut self.tracker {
            t.restart_velocity();
        }
        self.disagree = 0;
        self.restarts += 1;
    }

    /// Takes one window's prediction at time `t_s` (s, any origin) and returns the fused estimate.
    /// A prediction or time that is not finite leaves the state as it was (the fuser never holds
    /// a non-finite value) and returns the current estimate.
    pub fn update(&mut self, t_s: f64, p: &Prediction) -> StateEstimate {
        if !(t_s.is_finite() && p.is_finite()) {
            self.rejected += 1;
            return self.state();
        }
        let dt = match self.last_t {
            Some(t0) if t_s > t0 => (t_s - t0).min(5.0),
            Some(_) => 0.0,
            None => 0.0,
        };
        self.last_t = Some(t_s);

        // Turnaround: confident single windows that disagree with the fused direction.
        let fused_dir = argmax_f64(&self.l_dir);
        let single_dir = argmax(&p.direction_probs);
        let confident =
            p.direction_probs.get(single_dir).copied().unwrap_or(0.0) >= self.cfg.switch_confidence;
        let informed = self.l_dir.iter().any(|l| *l != 0.0);
        if informed && confident && single_dir != fused_dir {
            self.disagree += 1;
            if self.disagree >= self.switch_windows {
                self.restart_classes();
            }
        } else {
            self.disagree = 0;
        }

        // Forgetting, then this window's tempered likelihood.
        let a = (-dt / self.cfg.tau_s).exp();
        for (l, &q) in self.l_speed.iter_mut().zip(&p.speed_probs) {
            *l = a * *l + self.w * f64::from(q.max(1e-6)).ln();
        }
        for (l, &q) in self.l_dir.iter_mut().zip(&p.direction_probs) {
            *l = a * *l + self.w * f64::from(q.max(1e-6)).ln();
        }

        // Tracker of x̂ (mm).
        let z = f64::from(p.x_norm) * self.clip;
        let r = self.cfg.x_noise_mm.powi(2);
        let tr = self.tracker.get_or_insert_with(|| Tracker::new(z, r));
        if dt > 0.0 {
            tr.step(dt, z, r, self.cfg.accel_psd);
        }
        let (v, sv) = (tr.v, tr.p[2].max(0.0).sqrt());
        let settled = tr.updates as f64 * self.w >= 1.0;
        if self.cfg.velocity_evidence && settled && z.abs() < self.cfg.velocity_range * self.clip {
            if self.pn {
                let p_pos = normal_cdf(v / sv.max(1e-3));
                self.l_dir[0] += self.w * p_pos.max(1e-6).ln();
                self.l_dir[1] += self.w * (1.0 - p_pos).max(1e-6).ln();
            }
            let s2 = sv * sv + self.cfg.speed_sigma_mm_s.powi(2);
            for (l, &vk) in self.l_speed.iter_mut().zip(&self.speeds) {
                *l += self.w * (-(v.abs() - vk).powi(2) / (2.0 * s2));
            }
        }
        self.state()
    }

    /// The current fused estimate (x̂ 0 before the first update).
    pub fn state(&self) -> StateEstimate {
        let x_mm = self
            .tracker
            .as_ref()
            .map_or(0.0, |t| t.x)
            .clamp(-self.clip, self.clip);
        StateEstimate {
            x_norm: (x_mm / self.clip) as f32,
            x_mm: x_mm as f32,
            speed_probs: softmax_f64(&self.l_speed),
            direction_probs: softmax_f64(&self.l_dir),
        }
    }

    /// The tracker's velocity, mm/s (positive towards +x).
    pub fn velocity_mm_s(&self) -> Option<f64> {
        self.tracker.as_ref().map(|t| t.v)
    }
}

/// The single-window prediction as a wire state.
pub fn single_state(p: &Prediction, clip_mm: f32) -> StateEstimate {
    StateEstimate {
        x_norm: p.x_norm,
        x_mm: p.x_norm * clip_mm,
        speed_probs: p.speed_probs.clone(),
        direction_probs: p.direction_probs.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper_labels;

    fn pred(x: f32, speed: &[f32], dir: &[f32]) -> Prediction {
        Prediction {
            x_norm: x,
            speed_probs: speed.to_vec(),
            direction_probs: dir.to_vec(),
            in_range: None,
        }
    }

    #[test]
    fn noisy_windows_fuse_to_the_majority_and_a_turnaround_restarts() {
        let mut f = Fuser::new(FusionConfig::default(), &paper_labels(), 64);
        let mut rng = wakeline_rng::Rng::new(3);
        // 10 mm/s towards +x (600 mm/min, class 2); windows right 60 % of the time.
        let mut x = -100.0f64;
        let mut last = None;
        for k in 0..1000 {
            let t = k as f64 * 0.02;
            x += 10.0 * 0.02;
            let right = rng.uniform() < 0.6;
            let mut sp = [0.1f32; 5];
            sp[if right { 2 } else { (k % 5) as usize }] = 0.6;
            let d = if right { [0.65, 0.35] } else { [0.4, 0.6] };
            let xn = ((x + 8.0 * rng.normal()) / 120.0).clamp(-1.0, 1.0) as f32;
            last = Some(f.update(t, &pred(xn, &sp, &d)));
        }
        let s = last.clone().expect("estimates");
        assert_eq!(argmax(&s.speed_probs), 2, "{:?}", s.speed_probs);
        assert_eq!(argmax(&s.direction_probs), 0, "{:?}", s.direction_probs);
        let v = f.velocity_mm_s().expect("tracking");
        assert!((v - 10.0).abs() < 3.0, "tracker velocity {v}");
        assert_eq!(f.restarts, 0);
        // Now the windows say N, confidently: the fused direction follows after a restart.
        for k in 1000..1100 {
            let s = f.update(k as f64 * 0.02, &pred(0.5, &[0.2; 5], &[0.1, 0.9]));
            last = Some(s);
        }
        assert!(f.restarts >= 1);
        assert_eq!(argmax(&last.expect("estimates").direction_probs), 1);
        // A reset forgets the classes.
        f.reset();
        let s = f.update(0.0, &pred(0.0, &[0.2; 5], &[0.5, 0.5]));
        assert!((s.direction_probs[0] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn a_non_finite_prediction_leaves_the_state_as_it_was() {
        let mut f = Fuser::new(FusionConfig::default(), &paper_labels(), 64);
        for k in 0..200 {
            f.update(
                k as f64 * 0.02,
                &pred(0.2, &[0.1, 0.1, 0.6, 0.1, 0.1], &[0.7, 0.3]),
            );
        }
        let before = f.state();
        for bad in [
            pred(f32::NAN, &[0.2; 5], &[0.5, 0.5]),
            pred(0.1, &[f32::NAN, 0.2, 0.2, 0.2, 0.2], &[0.5, 0.5]),
            pred(0.1, &[0.2; 5], &[f32::INFINITY, 0.5]),
        ] {
            assert_eq!(f.update(4.0, &bad), before);
        }
        assert_eq!(
            f.update(f64::NAN, &pred(0.2, &[0.2; 5], &[0.5, 0.5])),
            before
        );
        assert_eq!(f.rejected, 4);
        let next = f.update(4.02, &pred(0.2, &[0.1, 0.1, 0.6, 0.1, 0.1], &[0.7, 0.3]));
        assert!(next.x_norm.is_finite() && next.speed_probs.iter().all(|p| p.is_finite()));
    }
}
