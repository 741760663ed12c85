//! The input stage before the network: drift-proof pressures (docs/design.md, "Estimation").
//!
//! The edge debiases once per trial, against still water before the propeller starts. What the
//! sensors drift afterwards (5–40 Pa over a real recording, 10 Pa RMS in the simulated tank) is a
//! per-trial fingerprint a network memorises instead of the wake. This stage re-baselines every
//! sensor wherever the pattern says no wake is on the cylinder, causally and sample by sample, so
//! training (the trainer replays every trial through it) and live (the estimator feeds it every
//! sample it windows) see the same numbers.
//!
//! The wake is detected by its turbulence, not by its mean (which is what drifts): in blocks of
//! `block` samples, the variance of first differences of each channel is compared with that
//! channel's noise floor (a low quantile of the block variances over the last `floor_blocks`
//! blocks, capped at `max_floor_pa2`, the sensor's noise specification, so a stream that never
//! leaves the wake cannot raise it). A block is quiet when every channel stays below
//! `quiet_ratio` × its floor. After `settle_blocks` quiet blocks in a row, the mean of every
//! further quiet block of that run is averaged into a new baseline, which replaces the old one
//! from the next sample on. In the tank protocol the quiet runs are the turnarounds beyond the
//! effective range; a follower that never loses the wake keeps the edge's baseline.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RebaseConfig {
    /// Samples per block (50: 1 s at 50 Hz).
    pub block: usize,
    /// A block is quiet when every channel's first-difference variance is at most this many
    /// times its noise floor.
    pub quiet_ratio: f32,
    /// Quantile of the recent block variances taken as the noise floor.
    pub floor_quantile: f32,
    /// Blocks of history for the noise floor.
    pub floor_blocks: usize,
    /// Cap of the noise floor, Pa² (first-difference variance; 2 × the square of the sensor's
    /// noise RMS: 2 × 5² for a sensor specified at ≤ 5 Pa RMS).
    pub max_floor_pa2: f32,
    /// Quiet blocks in a row before the following ones enter the baseline (the wake's weak edge
    /// passes as quiet now and then; a run must outlast it).
    pub settle_blocks: usize,
    /// Until this many blocks are in the history, the floor is their median (a low quantile of a
    /// handful of noisy variances sits well below the noise and calls still water a wake). A
    /// file that does not name it was made before it existed: 0, the quantile from the start.
    #[serde(default)]
    pub warmup_blocks: usize,
}

impl Default for RebaseConfig {
    fn default() -> Self {
        Self {
            block: 50,
            quiet_ratio: 1.8,
            floor_quantile: 0.2,
            floor_blocks: 600,
            max_floor_pa2: 50.0,
            settle_blocks: 2,
            warmup_blocks: 10,
        }
    }
}

impl RebaseConfig {
    /// Why this configuration cannot run, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        if self.block < 4 || self.floor_blocks == 0 {
            return Err("rebase: block must be ≥ 4 samples and floor_blocks ≥ 1".into());
        }
        let finite_pos = |v: f32| v.is_finite() && v > 0.0;
        if !finite_pos(self.quiet_ratio) || !finite_pos(self.max_floor_pa2) {
            return Err("rebase: quiet_ratio and max_floor_pa2 must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.floor_quantile) {
            return Err("rebase: floor_quantile must be in [0, 1]".into());
        }
        Ok(())
    }
}

/// What the model takes as input: how its pressures were prepared in training, and so must be
/// live. A model file written before the input stage existed says nothing and means `Debiased`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InputStage {
    /// The edge's debiased pressures as they are.
    #[default]
    Debiased,
    /// Re-baselined wherever no wake is on the cylinder.
    Rebased(RebaseConfig),
}

impl InputStage {
    /// The stage new models are trained with.
    pub fn recommended() -> Self {
        Self::Rebased(RebaseConfig::default())
    }

    pub fn describe(&self) -> String {
        match self {
            Self::Debiased => "debiased at trial start only".into(),
            Self::Rebased(c) => format!(
                "re-baselined where no wake is on the cylinder (blocks of {}, quiet ≤ {}× noise floor)",
                c.block, c.quiet_ratio
            ),
        }
    }

    pub fn start(&self, channels: usize) -> Rebaser {
        Rebaser::new(self.clone(), channels)
    }
}

/// The running input stage of one robot's sensors.
#[derive(Debug, Clone)]
pub struct Rebaser {
    stage: InputStage,
    /// The wake detector of the `Debiased` stage.
    detector: RebaseConfig,
    baseline: Vec<f32>,
    prev: Vec<f32>,
    have_prev: bool,
    // The block in progress.
    n: usize,
    /// First differences in the block in progress.
    nd: usize,
    sum: Vec<f64>,
    sq_diff: Vec<f64>,
    // Block variances of each channel, oldest first (a ring of floor_blocks).
    history: Vec<Vec<f32>>,
    floor: Vec<f32>,
    quiet_run: usize,
    run_sum: Vec<f64>,
    run_blocks: usize,
    wake: bool,
    /// Blocks completed, quiet blocks, and baseline renewals.
    pub blocks: u64,
    pub quiet_blocks: u64,
    pub renewals: u64,
}

impl Rebaser {
    pub fn new(stage: InputStage, channels: usize) -> Self {
        Self {
            stage,
            detector: RebaseConfig::default(),
            baseline: vec![0.0; channels],
            prev: vec![0.0; channels],
            have_prev: false,
            n: 0,
            nd: 0,
            sum: vec![0.0; channels],
            sq_diff: vec![0.0; channels],
            history: vec![Vec::new(); channels],
            floor: vec![f32::INFINITY; channels],
            quiet_run: 0,
            run_sum: vec![0.0; channels],
            run_blocks: 0,
            wake: false,
            blocks: 0,
            quiet_blocks: 0,
            renewals: 0,
        }
    }

    pub fn stage(&self) -> &InputStage {
        &self.stage
    }

    /// The same sensors' state (baseline, noise floor, the block in progress) under another
    /// stage: what a model swap does, so the baseline learnt so far is kept (it describes the
    /// sensors) and no sample waits for a new history.
    pub fn with_stage(&self, stage: InputStage) -> Self {
        Self {
            stage,
            ..self.clone()
        }
    }

    /// Whether the last completed block showed a wake on the cylinder (false until the first
    /// block is complete: nothing is claimed before there is evidence).
    pub fn wake(&self) -> bool {
        self.wake
    }

    /// The baseline now subtracted from each channel, Pa (the `Debiased` stage tracks it too
    /// but does not subtract it).
    pub fn baseline(&self) -> &[f32] {
        &self.baseline
    }

    /// Takes one sample (debiased pressures, Pa, all finite) and writes the model's input.
    /// Samples that are not finite must not be fed (the caller's validation refuses them).
    pub fn push(&mut self, sample: &[f32], out: &mut [f32]) {
        // The `Debiased` stage subtracts nothing but still watches for the wake (the per-pass
        // stage segments passes on it), with the default detector.
        let (cfg, subtract) = match &self.stage {
            InputStage::Debiased => (self.detector.clone(), false),
            InputStage::Rebased(c) => (c.clone(), true),
        };
        for (k, (&p, o)) in sample.iter().zip(out.iter_mut()).enumerate() {
            *o = if subtract { p - self.baseline[k] } else { p };
            self.sum[k] += f64::from(p);
            if self.have_prev {
                let d = f64::from(p - self.prev[k]);
                self.sq_diff[k] += d * d;
            }
            self.prev[k] = p;
        }
        if self.have_prev {
            self.nd += 1;
        }
        self.have_prev = true;
        self.n += 1;
        if self.n < cfg.block {
            return;
        }
        // A block is complete.
        let (block, ratio, keep, cap, settle) = (
            cfg.block,
            cfg.quiet_ratio,
            cfg.floor_blocks,
            cfg.max_floor_pa2,
            cfg.settle_blocks,
        );
        let diffs = self.nd.max(1) as f64;
        let mut quiet = true;
        for k in 0..self.baseline.len() {
            let var = (self.sq_diff[k] / diffs) as f32;
            let h = &mut self.history[k];
            if h.len() == keep {
                h.remove(0);
            }
            h.push(var);
            let q = if h.len() < cfg.warmup_blocks {
                0.5
            } else {
                cfg.floor_quantile
            };
            let i = ((h.len() - 1) as f32 * q).round() as usize;
            let mut scratch = h.clone();
            let (_, floor, _) = scratch.select_nth_unstable_by(i, f32::total_cmp);
            self.floor[k] = floor.min(cap);
            if var > ratio * self.floor[k] {
                quiet = false;
            }
        }
        self.blocks += 1;
        self.wake = !quiet;
        if quiet {
            self.quiet_blocks += 1;
            self.quiet_run += 1;
            if self.quiet_run > settle {
                for k in 0..self.baseline.len() {
                    self.run_sum[k] += self.sum[k] / block as f64;
                }
                self.run_blocks += 1;
                for k in 0..self.baseline.len() {
                    self.baseline[k] = (self.run_sum[k] / self.run_blocks as f64) as f32;
                }
                self.renewals += 1;
            }
        } else {
            self.quiet_run = 0;
            self.run_blocks = 0;
            self.run_sum.iter_mut().for_each(|s| *s = 0.0);
        }
        self.n = 0;
        self.nd = 0;
        self.sum.iter_mut().for_each(|s| *s = 0.0);
        self.sq_diff.iter_mut().for_each(|s| *s = 0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_rng::Rng;

    /// White noise of `rms` Pa around `level`, plus a turbulent burst of `burst` Pa RMS.
    fn feed(
        r: &mut Rebaser,
        rng: &mut Rng,
        n: usize,
        level: f32,
        rms: f32,
        burst: f32,
    ) -> Vec<f32> {
        let mut out = vec![0.0; 3];
        let mut last = Vec::new();
        for _ in 0..n {
            let s: Vec<f32> = (0..3)
                .map(|_| level + rms * rng.normal() as f32 + burst * rng.normal() as f32)
                .collect();
            r.push(&s, &mut out);
            last = out.clone();
        }
        last
    }

    #[test]
    fn a_drift_is_removed_in_quiet_water_and_kept_through_the_wake() {
        let mut r = InputStage::recommended().start(3);
        let mut rng = Rng::new(7);
        // Quiet at 0, then the wake (turbulent, mean +40 Pa), then quiet again after a drift of
        // +15 Pa: the output returns to ≈ 0 only after the quiet run has settled.
        feed(&mut r, &mut rng, 1000, 0.0, 3.0, 0.0);
        assert!(!r.wake());
        let in_wake = feed(&mut r, &mut rng, 1000, 40.0, 3.0, 15.0);
        assert!(r.wake());
        assert!(in_wake.iter().all(|v| (v - 40.0).abs() < 60.0));
        let renewals = r.renewals;
        feed(&mut r, &mut rng, 500, 15.0, 3.0, 0.0);
        assert!(!r.wake());
        assert!(r.renewals > renewals);
        for b in r.baseline() {
            assert!((b - 15.0).abs() < 1.0, "baseline {b}");
        }
        // The baseline never follows the wake's mean.
        let before = r.baseline().to_vec();
        feed(&mut r, &mut rng, 2000, 60.0, 3.0, 15.0);
        assert_eq!(r.baseline(), &before[..]);
    }

    #[test]
    fn a_new_stage_keeps_the_sensors_baseline() {
        // The debiased stage tracks the baseline without subtracting it; switched to the
        // rebased stage, it subtracts what it has learnt at once.
        let mut r = InputStage::Debiased.start(3);
        let mut rng = Rng::new(5);
        feed(&mut r, &mut rng, 500, 12.0, 3.0, 0.0);
        let mut r = r.with_stage(InputStage::recommended());
        let out = feed(&mut r, &mut rng, 1, 12.0, 3.0, 0.0);
        assert!(out.iter().all(|v| v.abs() < 15.0), "{out:?}");
        assert!(
            r.baseline().iter().all(|b| (b - 12.0).abs() < 1.0),
            "{:?}",
            r.baseline()
        );
    }

    #[test]
    fn the_floor_cap_keeps_a_wake_from_counting_as_quiet() {
        // A stream that starts in the wake and never leaves it: the floor is capped at the
        // sensor's noise specification, so the baseline is never renewed.
        let mut r = InputStage::recommended().start(3);
        let mut rng = Rng::new(11);
        feed(&mut r, &mut rng, 5000, 50.0, 3.0, 20.0);
        assert_eq!(r.renewals, 0);
        assert!(r.baseline().iter().all(|&b| b == 0.0));
    }

    #[test]
    fn debiased_passes_through_but_still_sees_the_wake() {
        let mut r = InputStage::Debiased.start(3);
        let mut out = [0.0; 3];
        r.push(&[3.5, -1.0, 2.0], &mut out);
        assert_eq!(out, [3.5, -1.0, 2.0]);
        let mut rng = Rng::new(3);
        feed(&mut r, &mut rng, 1000, 20.0, 3.0, 0.0);
        assert!(!r.wake());
        let last = feed(&mut r, &mut rng, 1000, 20.0, 3.0, 15.0);
        assert!(r.wake());
        // Nothing subtracted: the output keeps the 20 Pa level.
        assert!(last.iter().sum::<f32>() / 3.0 > 0.0);
    }

    #[test]
    fn an_old_model_file_means_debiased_and_configs_are_checked() {
        assert_eq!(InputStage::default(), InputStage::Debiased);
        let s: InputStage =
            serde_json::from_str(r#"{"rebased":{"block":25}}"#).expect("partial config");
        assert!(matches!(s, InputStage::Rebased(ref c) if c.block == 25 && c.settle_blocks == 2));
        // A config written before the warm-up existed keeps the behaviour it was trained with.
        assert!(matches!(s, InputStage::Rebased(ref c) if c.warmup_blocks == 0));
        assert_eq!(RebaseConfig::default().warmup_blocks, 10);
        assert!(RebaseConfig {
            block: 1,
            ..RebaseConfig::default()
        }
        .check()
        .is_err());
        assert!(RebaseConfig {
            quiet_ratio: f32::NAN,
            ..RebaseConfig::default()
        }
        .check()
        .is_err());
        assert!(RebaseConfig::default().check().is_ok());
    }
}
