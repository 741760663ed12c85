//! One robot's chain after the network: the fuser, the per-pass stage and the reliability of x̂,
//! fed one prediction at a time on the board's clock. The live estimator keeps one per robot; the
//! trainer's scorers replay every trial through one, restarting it where the live estimator
//! would (a sequence gap or a new epoch), so both say the same of the same windows.

use wakeline_schema::{LabelSpec, PassEstimate, StateEstimate};

use crate::fusion::{Fuser, FusionConfig};
use crate::pass::{PassConfig, PassEstimator};
use crate::prediction::Prediction;

/// What the chain says after one window.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The fused speed and direction, and the tracked x̂.
    pub fused: StateEstimate,
    /// The running estimate over the current pass.
    pub pass: PassEstimate,
    /// Whether the window's x̂ is worth trusting (a wake on the cylinder, inside the reliable
    /// range).
    pub x_reliable: bool,
    /// Turnarounds the fuser found at this window (0 or 1).
    pub turnarounds: u64,
    /// Passes the per-pass stage counted at this window.
    pub passes: u32,
}

#[derive(Debug, Clone)]
pub struct Track {
    fuser: Fuser,
    pass: PassEstimator,
    clip_mm: f32,
}

impl Track {
    /// `looks`: windows between two independent looks at the wake (see [`Track::looks`]).
    pub fn new(fusion: FusionConfig, pass: PassConfig, labels: &LabelSpec, looks: usize) -> Self {
        Self {
            fuser: Fuser::new(fusion, labels, looks),
            pass: PassEstimator::new(pass, labels),
            clip_mm: labels.x_clip_mm,
        }
    }

    /// The windows between two independent looks when a window of `sl` samples is estimated at
    /// every `every`-th sample: a window overlapping its neighbours carries `every / sl` of a
    /// look, so the fuser's memory in seconds does not depend on `every`.
    pub fn looks(sl: usize, every: usize) -> usize {
        (sl / every.max(1)).max(1)
    }

    /// One window: its last sample's time on the board's clock (s), the network's prediction and
    /// whether the input stage sees a wake on the cylinder at that sample. A non-finite
    /// prediction or time leaves both stages as they were (the fuser counts it refused).
    pub fn update(&mut self, t_s: f64, p: &Prediction, wake: bool) -> Step {
        let restarts = self.fuser.restarts;
        let passes = self.pass.passes;
        let fused = self.fuser.update(t_s, p);
        let x_mm = f64::from(p.x_norm * self.clip_mm);
        let pass = self
            .pass
            .update(
                t_s,
                x_mm,
                wake,
                &p.speed_probs,
                &p.direction_probs,
                p.in_range,
            )
            .clone();
        Step {
            fused,
            pass,
            x_reliable: self.pass.x_reliable(x_mm, wake),
            turnarounds: self.fuser.restarts - restarts,
            passes: self.pass.passes.wrapping_sub(passes),
        }
    }

    /// Forgets the stream (a sequence gap or a new epoch): both stages start again; the pass
    /// count goes on, so pass indices are never reused.
    pub fn reset(&mut self) {
        self.fuser.reset();
        self.pass.reset();
    }

    /// The same track with a fuser for another window spacing (its evidence starts afresh).
    pub fn set_looks(&mut self, fusion: FusionConfig, labels: &LabelSpec, looks: usize) {
        self.fuser = Fuser::new(fusion, labels, looks);
    }

    pub fn fuser(&self) -> &Fuser {
        &self.fuser
    }

    pub fn pass(&self) -> &PassEstimator {
        &self.pass
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper_labels;

    fn pred(x_norm: f32, speed: usize, dir: usize) -> Prediction {
        let mut speed_probs = vec![0.1; 5];
        speed_probs[speed] = 0.6;
        let mut direction_probs = vec![0.2; 2];
        direction_probs[dir] = 0.8;
        Prediction {
            x_norm,
            speed_probs,
            direction_probs,
            in_range: None,
        }
    }

    /// A leader crossing the range at a constant 600 mm/min, P: x̂ is a line.
    fn crossing(track: &mut Track, t0: f64, n: usize) -> Vec<Step> {
        (0..n)
            .map(|k| {
                let t = t0 + k as f64 * 0.02;
                let x_mm = -110.0 + 10.0 * (t - t0);
                track.update(t, &pred((x_mm / 120.0) as f32, 2, 0), true)
            })
            .collect()
    }

    #[test]
    fn a_track_is_its_fuser_and_pass_stage_run_side_by_side() {
        let labels = paper_labels();
        let (fc, pc) = (FusionConfig::default(), PassConfig::default());
        let mut track = Track::new(fc.clone(), pc.clone(), &labels, 64);
        let mut fuser = Fuser::new(fc, &labels, 64);
        let mut pass = PassEstimator::new(pc, &labels);
        let steps = crossing(&mut track, 0.0, 1000);
        for (k, s) in steps.iter().enumerate() {
            let t = k as f64 * 0.02;
            let x_mm = -110.0 + 10.0 * t;
            let p = pred((x_mm / 120.0) as f32, 2, 0);
            assert_eq!(s.fused, fuser.update(t, &p), "window {k}");
            let x = f64::from(p.x_norm * 120.0);
            assert_eq!(
                &s.pass,
                pass.update(t, x, true, &p.speed_probs, &p.direction_probs, None)
            );
            assert_eq!(s.x_reliable, pass.x_reliable(x, true));
        }
        let counted: u32 = steps.iter().map(|s| s.passes).sum();
        assert_eq!(counted, track.pass().passes);
        assert!(counted >= 1, "a crossing of 20 s is a pass");
        assert!(steps.last().is_some_and(|s| s.pass.index >= 1));
    }

    #[test]
    fn a_reset_forgets_the_pass_but_keeps_counting() {
        let labels = paper_labels();
        let mut track = Track::new(FusionConfig::default(), PassConfig::default(), &labels, 64);
        let first = crossing(&mut track, 0.0, 1000);
        let before = first.last().map_or(0, |s| s.pass.index);
        track.reset();
        let fresh = Track::new(FusionConfig::default(), PassConfig::default(), &labels, 64).update(
            100.0,
            &pred(0.0, 2, 0),
            true,
        );
        let after = track.update(100.0, &pred(0.0, 2, 0), true);
        assert_eq!(after.fused, fresh.fused, "the fuser starts afresh");
        assert_eq!(after.pass.speed_probs, fresh.pass.speed_probs);
        let again = crossing(&mut track, 101.0, 1000);
        assert!(
            again.last().is_some_and(|s| s.pass.index > before),
            "indices are not reused after a reset"
        );
    }

    #[test]
    fn a_non_finite_prediction_changes_nothing() {
        let labels = paper_labels();
        let mut track = Track::new(FusionConfig::default(), PassConfig::default(), &labels, 64);
        let good = crossing(&mut track, 0.0, 300);
        let mut bad = pred(0.1, 2, 0);
        bad.speed_probs[1] = f32::NAN;
        let s = track.update(6.0, &bad, true);
        let last = good.last().expect("steps");
        assert_eq!(s.fused, track.fuser().state());
        assert_eq!(s.pass, last.pass);
        assert_eq!(track.fuser().rejected, 1);
    }

    #[test]
    fn looks_scale_with_every() {
        assert_eq!(Track::looks(64, 1), 64);
        assert_eq!(Track::looks(64, 5), 12);
        assert_eq!(Track::looks(64, 0), 64);
        assert_eq!(Track::looks(4, 10), 1);
    }
}
