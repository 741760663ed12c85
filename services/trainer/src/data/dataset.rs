//! Labelled windows from trials (docs/design.md, "Estimation"): sliding windows of `sl` debiased
//! pressure samples; labels at the window's last sample: x from the laser, normalised by x_clip
//! to [−1, 1], the speed class from the trial configuration, the direction of the current pass;
//! labels only on constant-velocity segments and inside the effective range |x| ≤ x_clip (the
//! guide travels ±175 mm, but beyond ±120 mm the wake misses the cylinder: a window there shows
//! no sign of x, so a label clipped to ±1 would be a coin flip). Splits: the honest one by round trip
//! (train / validation / test) and the paper's random split of windows (leaky, for comparison).

use std::collections::BTreeSet;

pub use wakeline_estimate::input::InputStage;
pub use wakeline_model::labels::{paper_labels, Label};
pub use wakeline_model::norm::{window_into, Norm, WindowNorm};
pub use wakeline_model::recipe::Augment;
pub use wakeline_model::recipe::SplitKind;
use wakeline_rng::Rng;
use wakeline_schema::{Direction, LabelSpec, TrialEventKind, TrialSource};

use crate::data::trial::Trial;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{origin}: trial speed {speed} mm/min is none of the label classes {classes:?}")]
    UnknownSpeed {
        origin: String,
        speed: f32,
        classes: Vec<f32>,
    },
    #[error("{origin}: {found} pressure channels, the dataset has {expected}")]
    Channels {
        origin: String,
        found: usize,
        expected: usize,
    },
    #[error("{0}: no labelled samples (no pass events, or never at constant speed)")]
    NoLabels(String),
    #[error(
        "split by round trip needs at least {needs} round trips per trial; {origin} has {found}"
    )]
    TooFewRoundTrips {
        origin: String,
        found: usize,
        needs: usize,
    },
    #[error("split by trial needs at least 3 trials per configuration; y = {y} mm, {speed} mm/min has {found}")]
    TooFewTrials { y: f32, speed: f32, found: usize },
    #[error("{0}: no PropellerOn event (a column trial is labelled from the propeller's spin-up)")]
    NoPropellerOn(String),
    #[error("the dataset has no trials")]
    Empty,
}

/// How far the laser-fitted speed may be from the configured one for a sample to count as
/// constant velocity (relative).
pub const CRUISE_TOLERANCE: f64 = 0.10;
/// Half-width of the centred line fit to the laser that measures the carriage speed, samples.
pub const CRUISE_FIT_HALF: usize = 50;

/// One trial as arrays, ready for windowing.
#[derive(Debug, Clone)]
pub struct Series {
    pub origin: String,
    pub channels: usize,
    /// Debiased pressure, `n × channels`, Pa.
    pub p: Vec<f32>,
    /// Laser x, mm (NaN where no range sample arrived).
    pub x_mm: Vec<f32>,
    pub seq: Vec<u64>,
    /// The edge's epoch at each sample (a board reset or reconnect starts a new one).
    pub epoch: Vec<u32>,
    pub host_ns: Vec<u64>,
    /// The board's clock at each sample, s: the time base of the fuser and the per-pass stage,
    /// live (the estimator) and offline alike.
    pub device_s: Vec<f64>,
    /// Index of the first sample of the contiguous run (same epoch, consecutive sequence numbers,
    /// baseline ready) that sample i belongs to.
    pub run_start: Vec<u32>,
    pub labels: Vec<Option<Label>>,
    /// Samples where the leader is beyond the effective range while the trial runs (from its
    /// first pass's start to its last pass's end), with the index of the pass under way or
    /// coming next: the in-range head's negatives (`Dataset::beyond_windows`).
    pub beyond: Vec<Option<u32>>,
    /// Whether the input stage saw a wake on the cylinder at sample i (its last block).
    pub wake: Vec<bool>,
    pub speed_mm_min: f32,
    pub y_mm: f32,
    /// A closed-loop column's trial (`Series::from_column_trial`): its windows train x̂ and
    /// never validate or test (`Dataset::split`).
    pub column: bool,
}

impl Series {
    pub fn len(&self) -> usize {
        self.seq.len()
    }

    /// Pressures alone (`channels` per sample, on the board clock `device_s`), one contiguous
    /// run with no labels: a synthetic signal for the probes' tests.
    #[cfg(test)]
    pub(crate) fn of_pressures(channels: usize, p: Vec<f32>, device_s: Vec<f64>) -> Self {
        let n = device_s.len();
        Self {
            origin: "test".into(),
            channels,
            p,
            x_mm: vec![0.0; n],
            seq: (0..n as u64).collect(),
            epoch: vec![0; n],
            host_ns: vec![0; n],
            device_s,
            run_start: vec![0; n],
            labels: vec![None; n],
            beyond: vec![None; n],
            wake: vec![true; n],
            speed_mm_min: 600.0,
            y_mm: 250.0,
            column: false,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.seq.is_empty()
    }

    /// Whether a window of `sl` samples ending at `end` is contiguous.
    /// Whether samples `a` < `b` are one stream, with no sequence gap and no new epoch between
    /// them: where the live estimator keeps its fuser and per-pass stage (a faulty or
    /// not-debiased sample restarts only its window).
    pub fn continuous(&self, a: usize, b: usize) -> bool {
        a <= b
            && self.epoch[a] == self.epoch[b]
            && self.seq[b].checked_sub(self.seq[a]) == Some((b - a) as u64)
    }

    pub fn window_ok(&self, end: usize, sl: usize) -> bool {
        end + 1 >= self.run_start[end] as usize + sl
    }

    /// A trial through the recommended input stage.
    pub fn from_trial(t: &Trial, spec: &LabelSpec) -> Result<Self, DatasetError> {
        Self::from_trial_with(t, spec, &InputStage::recommended())
    }

    /// A trial of passes through `input` (`Series::samples`), labelled on its passes.
    pub fn from_trial_with(
        t: &Trial,
        spec: &LabelSpec,
        input: &InputStage,
    ) -> Result<Self, DatasetError> {
        let origin = t.origin.clone();
        let speed = t.config.speed_mm_min;
        let speed_class = spec
            .speed_classes_mm_min
            .iter()
            .position(|&c| (c - speed).abs() <= 0.02 * c.abs().max(1.0))
            .ok_or_else(|| DatasetError::UnknownSpeed {
                origin: origin.clone(),
                speed,
                classes: spec.speed_classes_mm_min.clone(),
            })?;
        let mut s = Self::samples(t, input)?;

        // Passes from the trial events (host time), then constant velocity from the laser.
        let mut passes: Vec<(u64, u64, u32, Direction)> = Vec::new();
        for e in &t.events {
            match e.kind {
                TrialEventKind::PassStart { index, direction } => {
                    passes.push((e.host_time_ns, u64::MAX, index, direction))
                }
                TrialEventKind::PassEnd { index } => {
                    if let Some(p) = passes.iter_mut().rev().find(|p| p.2 == index) {
                        p.1 = p.1.min(e.host_time_ns);
                    }
                }
                _ => {}
            }
        }
        let v_nom = f64::from(speed) / 60.0;
        let h = CRUISE_FIT_HALF;
        // An imported recording's passes are the rows that move (its speed is a class, not a
        // velocity): every sample of a pass is labelled, as the recording's own labelling does.
        let imported = matches!(t.config.source, TrialSource::Recording { .. });
        let clip = spec.x_clip_mm;
        let mut pi = 0usize;
        for i in 0..s.len() {
            let t_ns = s.host_ns[i];
            while pi < passes.len() && passes[pi].1 <= t_ns {
                pi += 1;
            }
            let Some(&(t0, t1, index, dir)) = passes.get(pi) else {
                break;
            };
            let x = s.x_mm[i];
            if !imported && x.is_finite() && x.abs() > clip && (pi > 0 || t_ns >= t0) {
                s.beyond[i] = Some(index);
            }
            if t_ns < t0 || t_ns >= t1 {
                continue;
            }
            if imported {
                if s.x_mm[i].is_finite() && s.x_mm[i].abs() <= spec.x_clip_mm {
                    s.labels[i] = Some(Label {
                        x_norm: s.x_mm[i] / spec.x_clip_mm,
                        speed: speed_class as u8,
                        dir: dir.index() as u8,
                        pass: index,
                        in_range: true,
                        motion: true,
                    });
                }
                continue;
            }
            if i < h || i + h >= s.len() {
                continue;
            }
            let (a, b) = (i - h, i + h);
            if (s.run_start[b] as usize) > a {
                continue; // the fit would straddle a gap
            }
            let Some(v) = slope(&s.device_s[a..=b], &s.x_mm[a..=b]) else {
                continue;
            };
            let sign = if dir == Direction::P { 1.0 } else { -1.0 };
            if (v - sign * v_nom).abs() > CRUISE_TOLERANCE * v_nom || !s.x_mm[i].is_finite() {
                continue;
            }
            // Only inside the effective range: beyond ±x_clip the wake misses the cylinder, the
            // pressure carries no sign of x, and a clipped ±1 label could only be guessed.
            if s.x_mm[i].abs() > clip {
                continue;
            }
            s.labels[i] = Some(Label {
                x_norm: s.x_mm[i].clamp(-clip, clip) / clip,
                speed: speed_class as u8,
                dir: dir.index() as u8,
                pass: index,
                in_range: true,
                motion: true,
            });
        }
        if s.labels.iter().all(Option::is_none) {
            return Err(DatasetError::NoLabels(s.origin));
        }
        Ok(s)
    }

    /// A trial's samples through `input`, unlabelled: the pressures are the model's inputs,
    /// prepared sample by sample exactly as the live estimator prepares them (only samples it
    /// would window are fed).
    fn samples(t: &Trial, input: &InputStage) -> Result<Self, DatasetError> {
        let origin = t.origin.clone();
        let channels = t.channels();
        let n = t.pressure.len();
        let mut s = Series {
            origin,
            channels,
            p: Vec::with_capacity(n * channels),
            x_mm: Vec::with_capacity(n),
            seq: Vec::with_capacity(n),
            epoch: Vec::with_capacity(n),
            host_ns: Vec::with_capacity(n),
            device_s: Vec::with_capacity(n),
            run_start: Vec::with_capacity(n),
            labels: vec![None; n],
            beyond: vec![None; n],
            wake: Vec::with_capacity(n),
            speed_mm_min: t.config.speed_mm_min,
            y_mm: t.config.y_mm,
            column: false,
        };
        let mut r = 0usize;
        let mut prev: Option<(u64, u32)> = None;
        for ps in &t.pressure {
            if ps.sensors.len() != channels {
                return Err(DatasetError::Channels {
                    origin: s.origin.clone(),
                    found: ps.sensors.len(),
                    expected: channels,
                });
            }
            if prev.is_some_and(|(q, _)| q == ps.seq) {
                continue; // duplicate (a replayed or twice-recorded sample)
            }
            while r < t.range.len() && t.range[r].seq < ps.seq {
                r += 1;
            }
            let x = match t.range.get(r) {
                Some(rs) if rs.seq == ps.seq => rs.x_mm,
                _ => f32::NAN,
            };
            let i = s.seq.len();
            let continues = prev.is_some_and(|(q, e)| ps.seq == q + 1 && ps.epoch == e);
            // A sample that is not debiased, or has a faulty or non-finite reading, ends the
            // run: no window may contain it (the estimator does the same live).
            let start = if !ps.baseline_ready || !ps.sensors.iter().all(|r| r.is_good()) {
                i as u32 + 1
            } else if continues {
                s.run_start.last().copied().unwrap_or(0)
            } else {
                i as u32
            };
            s.run_start.push(start);
            s.p.extend(
                ps.sensors
                    .iter()
                    .map(|r| if r.is_good() { r.debiased_pa } else { 0.0 }),
            );
            s.x_mm.push(x);
            s.seq.push(ps.seq);
            s.epoch.push(ps.epoch);
            s.host_ns.push(ps.host_time_ns);
            s.device_s.push(ps.device_time_us as f64 * 1e-6);
            prev = Some((ps.seq, ps.epoch));
        }
        s.labels.truncate(s.seq.len());
        s.beyond.truncate(s.seq.len());
        let mut stage = input.start(channels);
        let mut out = vec![0.0; channels];
        for i in 0..s.len() {
            if s.run_start[i] as usize <= i {
                let row = &mut s.p[i * channels..(i + 1) * channels];
                stage.push(row, &mut out);
                row.copy_from_slice(&out);
            }
            s.wake.push(stage.wake());
        }

        Ok(s)
    }

    /// Thins the labels so that no 2 mm bin of |x| holds more of them than the bin at the 90th
    /// percentile of |x| does (each label of a fuller bin kept with the ratio's probability). A
    /// closed loop keeps its offsets near 0, and a network trained on that share with squared
    /// error learns it as a prior: it shrinks x̂ towards 0 (docs/figures.md, Formations). A flat
    /// share keeps what the offsets show without the prior.
    pub fn flatten_offsets(&mut self, rng: &mut Rng) {
        const BIN_MM: f32 = 2.0;
        let bin = |x: f32| (x.abs() / BIN_MM) as usize;
        let mut xs: Vec<f32> = (0..self.len())
            .filter(|&i| self.labels[i].is_some())
            .map(|i| self.x_mm[i].abs())
            .collect();
        if xs.is_empty() {
            return;
        }
        xs.sort_by(f32::total_cmp);
        let b90 = bin(xs[(xs.len() * 9 / 10).min(xs.len() - 1)]);
        let mut counts = vec![0usize; bin(xs[xs.len() - 1]) + 1];
        for &x in &xs {
            counts[bin(x)] += 1;
        }
        let target = counts[b90].max(1);
        for i in 0..self.len() {
            if self.labels[i].is_some() {
                let c = counts[bin(self.x_mm[i])];
                if c > target && rng.uniform() >= target as f64 / c as f64 {
                    self.labels[i] = None;
                }
            }
        }
    }

    /// A closed-loop column's trial (`wakeline formation`, recorded): the follower moves as it is
    /// commanded, so its ALL sees the wake of the robot ahead from a moving robot. The laser
    /// reads the true relative offset; every sample from `settle_s` after the propeller is
    /// commanded on (the spin-up: the wake reaches the cylinder) whose offset is inside the
    /// effective range is labelled with x alone (`Label::motion` false: a column's relative
    /// motion has no passes, so no speed class or direction).
    pub fn from_column_trial(
        t: &Trial,
        spec: &LabelSpec,
        input: &InputStage,
        settle_s: f64,
    ) -> Result<Self, DatasetError> {
        let mut s = Self::samples(t, input)?;
        s.column = true;
        let on = t
            .events
            .iter()
            .find(|e| e.kind == TrialEventKind::PropellerOn)
            .ok_or_else(|| DatasetError::NoPropellerOn(s.origin.clone()))?;
        let from = on
            .host_time_ns
            .saturating_add((settle_s.max(0.0) * 1e9) as u64);
        let clip = spec.x_clip_mm;
        for i in 0..s.len() {
            let x = s.x_mm[i];
            if s.host_ns[i] >= from && x.is_finite() && x.abs() <= clip {
                s.labels[i] = Some(Label {
                    x_norm: x / clip,
                    speed: 0,
                    dir: 0,
                    pass: 0,
                    in_range: true,
                    motion: false,
                });
            }
        }
        if s.labels.iter().all(Option::is_none) {
            return Err(DatasetError::NoLabels(s.origin));
        }
        Ok(s)
    }
}

/// A trial left out of training, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unused {
    pub origin: String,
    pub reason: String,
}

/// The trials a dataset can be built from with `spec`, and the others with their reason (no
/// labels, an unknown speed, another sensor count than the first usable trial's). A trial's
/// fault never stops the others.
pub fn screen(trials: Vec<Trial>, spec: &LabelSpec) -> (Vec<Trial>, Vec<Unused>) {
    let (mut used, mut unused) = (Vec::new(), Vec::new());
    let mut channels = None;
    for t in trials {
        let why = match Series::from_trial(&t, spec) {
            Err(e) => Some(e.to_string()),
            Ok(s) if channels.is_some_and(|c| c != s.channels) => Some(format!(
                "{} pressure channels, the first usable trial has {}",
                s.channels,
                channels.unwrap_or(0)
            )),
            Ok(s) => {
                channels = Some(s.channels);
                None
            }
        };
        match why {
            Some(reason) => unused.push(Unused {
                origin: t.origin.clone(),
                reason,
            }),
            None => used.push(t),
        }
    }
    (used, unused)
}

/// Least-squares slope of x(t); None if any x is missing.
fn slope(t: &[f64], x: &[f32]) -> Option<f64> {
    let n = t.len() as f64;
    let tm = t.iter().sum::<f64>() / n;
    let mut xm = 0.0;
    for &v in x {
        if !v.is_finite() {
            return None;
        }
        xm += f64::from(v);
    }
    xm /= n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (&ti, &xi) in t.iter().zip(x) {
        sxy += (ti - tm) * (f64::from(xi) - xm);
        sxx += (ti - tm) * (ti - tm);
    }
    (sxx > 0.0).then(|| sxy / sxx)
}

/// A window: the series and the index of its last sample.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
pub struct WindowRef {
    pub series: u32,
    pub end: u32,
}

#[derive(Debug, Clone, Default)]
pub struct Split {
    pub train: Vec<WindowRef>,
    pub val: Vec<WindowRef>,
    pub test: Vec<WindowRef>,
    /// The training trials' (or round trips') windows beyond the effective range at the
    /// training stride, for a network with the in-range head (`Dataset::beyond_windows`; none
    /// in the paper's random split).
    pub train_beyond: Vec<WindowRef>,
}

/// Trials as series, with the window length and label specification.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub series: Vec<Series>,
    pub spec: LabelSpec,
    pub sl: usize,
    pub channels: usize,
    /// The input stage every series went through.
    pub input: InputStage,
}

impl Dataset {
    /// The trials through the recommended input stage (what new models are trained on).
    pub fn new(trials: &[Trial], spec: LabelSpec, sl: usize) -> Result<Self, DatasetError> {
        Self::with_input(trials, spec, sl, InputStage::recommended())
    }

    /// The trials as `model` takes them: its labels, window length and input stage (to score it).
    pub fn for_model(
        trials: &[Trial],
        model: &wakeline_model::modelfile::LoadedModel,
    ) -> Result<Self, DatasetError> {
        Self::with_input(
            trials,
            model.header.labels.clone(),
            model.cfg().sl,
            model.meta.input.clone(),
        )
    }

    /// The trials through `input` (a model's own stage, to score it).
    pub fn with_input(
        trials: &[Trial],
        spec: LabelSpec,
        sl: usize,
        input: InputStage,
    ) -> Result<Self, DatasetError> {
        let mut d = Self::empty(trials, spec, sl, input)?;
        for t in trials {
            let s = Series::from_trial_with(t, &d.spec, &d.input)?;
            d.push(s)?;
        }
        Ok(d)
    }

    /// No series yet, with the channels of the first of `trials`.
    fn empty(
        trials: &[Trial],
        spec: LabelSpec,
        sl: usize,
        input: InputStage,
    ) -> Result<Self, DatasetError> {
        let first = trials.first().ok_or(DatasetError::Empty)?;
        Ok(Self {
            series: Vec::with_capacity(trials.len()),
            spec,
            sl,
            channels: first.channels(),
            input,
        })
    }

    /// Adds a series with this dataset's channels.
    fn push(&mut self, s: Series) -> Result<(), DatasetError> {
        if s.channels != self.channels {
            return Err(DatasetError::Channels {
                origin: s.origin,
                found: s.channels,
                expected: self.channels,
            });
        }
        self.series.push(s);
        Ok(())
    }

    /// Closed-loop column trials alone, as `model` takes them (to score its x̂ on them).
    pub fn columns_for_model(
        trials: &[Trial],
        model: &wakeline_model::modelfile::LoadedModel,
        settle_s: f64,
    ) -> Result<Self, DatasetError> {
        let mut d = Self::empty(
            trials,
            model.header.labels.clone(),
            model.cfg().sl,
            model.meta.input.clone(),
        )?;
        d.add_column_trials(trials, settle_s, false)?;
        Ok(d)
    }

    /// Adds closed-loop column trials (`Series::from_column_trial`, through this dataset's input
    /// stage): training windows for x̂ and the in-range head, never validation or test. With
    /// `flat`, each trial's labels are thinned to a flat share of offsets
    /// (`Series::flatten_offsets`, seeded by the trial's place).
    pub fn add_column_trials(
        &mut self,
        trials: &[Trial],
        settle_s: f64,
        flat: bool,
    ) -> Result<(), DatasetError> {
        for (k, t) in trials.iter().enumerate() {
            let mut s = Series::from_column_trial(t, &self.spec, &self.input, settle_s)?;
            if flat {
                s.flatten_offsets(&mut Rng::fork(0xf1a7, k as u64));
            }
            self.push(s)?;
        }
        Ok(())
    }

    /// A window's labels: inside the range, or beyond it (`in_range` false; x at the range's
    /// edge on the leader's side, speed and direction class 0, none of which any loss reads).
    pub fn label(&self, w: WindowRef) -> Label {
        let s = &self.series[w.series as usize];
        let i = w.end as usize;
        match (s.labels[i], s.beyond[i]) {
            (Some(l), _) => l,
            (None, Some(pass)) => Label {
                x_norm: s.x_mm[i].signum(),
                speed: 0,
                dir: 0,
                pass,
                in_range: false,
                motion: false,
            },
            (None, None) => panic!("windows are built from labelled samples"),
        }
    }

    /// Every contiguous window whose last sample is beyond the effective range while the
    /// trial runs, at `stride` (as [`Self::windows`] for the labelled ones).
    pub fn beyond_windows(&self, stride: usize) -> Vec<WindowRef> {
        self.windows_where(stride, |s, end| s.beyond[end].is_some())
    }

    /// Every labelled, contiguous window whose last sample index is a multiple of `stride`.
    pub fn windows(&self, stride: usize) -> Vec<WindowRef> {
        self.windows_where(stride, |s, end| s.labels[end].is_some())
    }

    /// Every contiguous window whose last sample index is a multiple of `stride` and keeps
    /// `keep(series, that index)`.
    fn windows_where(
        &self,
        stride: usize,
        keep: impl Fn(&Series, usize) -> bool,
    ) -> Vec<WindowRef> {
        let mut out = Vec::new();
        for (si, s) in self.series.iter().enumerate() {
            for end in (0..s.len()).step_by(stride.max(1)) {
                if keep(s, end) && s.window_ok(end, self.sl) {
                    out.push(WindowRef {
                        series: si as u32,
                        end: end as u32,
                    });
                }
            }
        }
        out
    }

    /// The windows of a split (training windows at `stride`, validation and test at
    /// `eval_stride`).
    pub fn split(
        &self,
        kind: SplitKind,
        stride: usize,
        eval_stride: usize,
        seed: u64,
    ) -> Result<Split, DatasetError> {
        let mut rng = Rng::fork(seed, 0x5711);
        match kind {
            SplitKind::RoundTrip | SplitKind::TrainVal => {
                // Per trial: round trips shuffled, 20 % test, 10 % validation, the rest training
                // (TrainVal: no test, 15 % validation).
                let (test_frac, val_frac) = match kind {
                    SplitKind::TrainVal => (0.0, 0.15),
                    _ => (0.2, 0.1),
                };
                let mut role = Vec::with_capacity(self.series.len());
                for s in &self.series {
                    if s.column {
                        role.push(Default::default()); // training only
                        continue;
                    }
                    let trips: BTreeSet<u32> =
                        s.labels.iter().flatten().map(Label::round_trip).collect();
                    let mut trips: Vec<u32> = trips.into_iter().collect();
                    let needs = if test_frac > 0.0 { 3 } else { 2 };
                    if trips.len() < needs {
                        return Err(DatasetError::TooFewRoundTrips {
                            origin: s.origin.clone(),
                            found: trips.len(),
                            needs,
                        });
                    }
                    shuffle(&mut trips, &mut rng);
                    let n = trips.len();
                    let n_test = if test_frac > 0.0 {
                        ((n as f64 * test_frac).round() as usize).max(1)
                    } else {
                        0
                    };
                    let n_val = ((n as f64 * val_frac).round() as usize).max(1);
                    let test: BTreeSet<u32> = trips[..n_test].iter().copied().collect();
                    let val: BTreeSet<u32> =
                        trips[n_test..n_test + n_val].iter().copied().collect();
                    role.push((test, val));
                }
                Ok(self.split_by_role(stride, eval_stride, |w| {
                    let rt = self.label(*w).round_trip();
                    let (test, val) = &role[w.series as usize];
                    if test.contains(&rt) {
                        2
                    } else if val.contains(&rt) {
                        1
                    } else {
                        0
                    }
                }))
            }
            SplitKind::Trial => {
                let mut groups: std::collections::BTreeMap<(u32, u32), Vec<u32>> =
                    Default::default();
                for (i, s) in self.series.iter().enumerate().filter(|(_, s)| !s.column) {
                    groups
                        .entry((s.y_mm.to_bits(), s.speed_mm_min.to_bits()))
                        .or_default()
                        .push(i as u32);
                }
                let mut role = vec![0u8; self.series.len()];
                for ((y, v), mut members) in groups {
                    let n = members.len();
                    if n < 3 {
                        return Err(DatasetError::TooFewTrials {
                            y: f32::from_bits(y),
                            speed: f32::from_bits(v),
                            found: n,
                        });
                    }
                    shuffle(&mut members, &mut rng);
                    let n_test = ((n as f64 * 0.25).round() as usize).max(1);
                    let n_val = ((n as f64 * 0.25).round() as usize).max(1);
                    for (k, m) in members.iter().enumerate() {
                        role[*m as usize] = if k < n_test {
                            2
                        } else if k < n_test + n_val {
                            1
                        } else {
                            0
                        };
                    }
                }
                Ok(self.split_by_role(stride, eval_stride, |w| role[w.series as usize]))
            }
            SplitKind::Random => {
                // The paper's split of windows: 10 % test, 10 % validation (a ninth of the
                // paper's training part, for early stopping), 80 % training.
                let column = |w: &WindowRef| self.series[w.series as usize].column;
                let mut all = self.windows(stride.min(eval_stride));
                all.retain(|w| !column(w));
                shuffle(&mut all, &mut rng);
                let n_test = all.len() / 10;
                let test = all[..n_test].to_vec();
                let val = all[n_test..2 * n_test].to_vec();
                let keep = |w: &&WindowRef, s: usize| (w.end as usize) % s == 0;
                Ok(Split {
                    train: all[2 * n_test..]
                        .iter()
                        .filter(|w| keep(w, stride))
                        .copied()
                        .chain(self.windows(stride).into_iter().filter(column))
                        .collect(),
                    val: val
                        .iter()
                        .filter(|w| keep(w, eval_stride))
                        .copied()
                        .collect(),
                    test: test
                        .iter()
                        .filter(|w| keep(w, eval_stride))
                        .copied()
                        .collect(),
                    // The leaky split is for comparison with the paper's three heads only.
                    train_beyond: Vec::new(),
                })
            }
        }
    }

    /// Training windows at `stride` whose role is 0; validation (1) and test (2) at `eval_stride`.
    fn split_by_role(
        &self,
        stride: usize,
        eval_stride: usize,
        role: impl Fn(&WindowRef) -> u8,
    ) -> Split {
        let mut split = Split {
            train: self
                .windows(stride)
                .into_iter()
                .filter(|w| role(w) == 0)
                .collect(),
            train_beyond: self
                .beyond_windows(stride)
                .into_iter()
                .filter(|w| role(w) == 0)
                .collect(),
            ..Split::default()
        };
        for w in self.windows(eval_stride) {
            match role(&w) {
                2 => split.test.push(w),
                1 => split.val.push(w),
                _ => {}
            }
        }
        split
    }

    /// Per-channel mean and standard deviation over the samples the training windows cover.
    pub fn fit_norm(&self, train: &[WindowRef]) -> Norm {
        let c = self.channels;
        let (mut sum, mut sq, mut n) = (vec![0f64; c], vec![0f64; c], 0f64);
        let mut covered: Vec<Vec<bool>> =
            self.series.iter().map(|s| vec![false; s.len()]).collect();
        for w in train {
            let end = w.end as usize;
            covered[w.series as usize][end + 1 - self.sl..=end]
                .iter_mut()
                .for_each(|b| *b = true);
        }
        for (s, cov) in self.series.iter().zip(&covered) {
            for (i, _) in cov.iter().enumerate().filter(|(_, b)| **b) {
                for k in 0..c {
                    let v = f64::from(s.p[i * c + k]);
                    sum[k] += v;
                    sq[k] += v * v;
                }
                n += 1.0;
            }
        }
        let n = n.max(1.0);
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sum
            .iter()
            .zip(&sq)
            .map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0).sqrt().max(1e-3)) as f32)
            .collect();
        Norm {
            mean,
            std,
            window: WindowNorm::None,
        }
    }

    /// Normalised inputs `[b, channels, sl]` (row-major) for these windows.
    pub fn inputs(&self, ws: &[WindowRef], norm: &Norm, out: &mut Vec<f32>) {
        let c = self.channels;
        self.each_window(ws, out, |w, dst| window_into(w, c, norm, dst));
    }

    /// As `inputs`, each window first changed by `aug` (a gain for the whole window, an offset
    /// per channel), drawn from `rng`.
    pub fn inputs_augmented(
        &self,
        ws: &[WindowRef],
        norm: &Norm,
        aug: &Augment,
        rng: &mut Rng,
        out: &mut Vec<f32>,
    ) {
        let c = self.channels;
        let mut raw = vec![0f32; c * self.sl];
        let log_gain = f64::from(aug.gain.max(1.0)).ln();
        self.each_window(ws, out, |w, dst| {
            raw.copy_from_slice(w);
            let g = (log_gain * (2.0 * rng.uniform() - 1.0)).exp() as f32;
            let off: Vec<f32> = (0..c)
                .map(|_| (rng.normal() * f64::from(aug.offset_pa)) as f32)
                .collect();
            for (i, v) in raw.iter_mut().enumerate() {
                *v = *v * g + off[i % c];
            }
            window_into(&raw, c, norm, dst);
        });
    }

    /// `out` sized `[b, channels, sl]`; `f` gets each window's interleaved samples and its
    /// place in `out`.
    fn each_window(
        &self,
        ws: &[WindowRef],
        out: &mut Vec<f32>,
        mut f: impl FnMut(&[f32], &mut [f32]),
    ) {
        let (c, sl) = (self.channels, self.sl);
        out.clear();
        out.resize(ws.len() * c * sl, 0.0);
        for (b, w) in ws.iter().enumerate() {
            let s = &self.series[w.series as usize];
            let start = w.end as usize + 1 - sl;
            f(
                &s.p[start * c..(start + sl) * c],
                &mut out[b * c * sl..(b + 1) * c * sl],
            );
        }
    }
}

pub fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        v.swap(i, j);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_testbed::TestbedParams;

    fn short_trial(speed: f64, reps: u32, seed: u64) -> Trial {
        let mut p = TestbedParams::default();
        p.trial.repetitions = reps;
        p.trial.speed_mm_min = speed;
        Trial::simulate(&p, seed).expect("simulates")
    }

    #[test]
    fn labels_only_at_constant_velocity_with_the_pass_direction() {
        let t = short_trial(800.0, 1, 5);
        let s = Series::from_trial(&t, &paper_labels()).expect("labels");
        let labelled: Vec<_> = s.labels.iter().flatten().collect();
        assert!(!labelled.is_empty());
        assert!(labelled
            .iter()
            .all(|l| l.speed == 4 && l.x_norm.abs() <= 1.0));
        // Pass 0 runs P (towards +x), pass 1 N.
        assert!(labelled.iter().all(|l| l.dir as u32 == l.pass % 2));
        // Inside ±120 mm at 800 mm/min (13.3 mm/s): 240 mm ≈ 18 s per pass; at 50 Hz both
        // passes give ≈ 2 × 900 labelled samples.
        assert!((1600..1900).contains(&labelled.len()), "{}", labelled.len());
        assert!(s
            .x_mm
            .iter()
            .zip(&s.labels)
            .all(|(x, l)| l.is_none() || x.abs() <= 120.0));
        // No labels while parked (before the first pass): the first labelled sample is late.
        let first = s.labels.iter().position(Option::is_some).expect("some");
        assert!(s.host_ns[first] - s.host_ns[0] > 15_000_000_000);
    }

    #[test]
    fn an_unknown_speed_is_an_error() {
        let t = short_trial(650.0, 1, 5);
        let e = Series::from_trial(&t, &paper_labels()).expect_err("650 is no class");
        assert!(e.to_string().contains("650"), "{e}");
    }

    #[test]
    fn a_sequence_gap_breaks_windows() {
        let mut t = short_trial(800.0, 1, 5);
        let mid = t.pressure.len() / 2;
        t.pressure.remove(mid);
        let s = Series::from_trial(&t, &paper_labels()).expect("labels");
        assert_eq!(
            s.run_start[mid] as usize, mid,
            "a new run starts after the gap"
        );
        assert!(!s.window_ok(mid + 10, 64));
        assert!(s.window_ok(mid + 63, 64));
    }

    #[test]
    fn round_trip_split_keeps_round_trips_apart() {
        let trials = [short_trial(800.0, 3, 5), short_trial(400.0, 3, 6)];
        let d = Dataset::new(&trials, paper_labels(), 64).expect("dataset");
        let split = d.split(SplitKind::RoundTrip, 4, 2, 1).expect("split");
        let trips = |ws: &[WindowRef]| -> BTreeSet<(u32, u32)> {
            ws.iter()
                .map(|w| (w.series, d.label(*w).round_trip()))
                .collect()
        };
        let (tr, va, te) = (trips(&split.train), trips(&split.val), trips(&split.test));
        assert!(tr.is_disjoint(&va) && tr.is_disjoint(&te) && va.is_disjoint(&te));
        assert_eq!(tr.len() + va.len() + te.len(), 6);
        assert!(split.train.iter().all(|w| w.end % 4 == 0));
        // Normalisation over the training windows: debiased pressure has a small mean.
        let norm = d.fit_norm(&split.train);
        assert_eq!(norm.mean.len(), 3);
        assert!(norm.std.iter().all(|s| *s > 1.0));
        let mut x = Vec::new();
        d.inputs(&split.train[..2], &norm, &mut x);
        assert_eq!(x.len(), 2 * 3 * 64);
        // Training and validation only: every trial trains and validates, none is tested.
        let tv = d.split(SplitKind::TrainVal, 4, 2, 1).expect("split");
        let (tr, va) = (trips(&tv.train), trips(&tv.val));
        assert!(tv.test.is_empty() && tr.is_disjoint(&va), "{va:?}");
        assert_eq!(tr.len() + va.len(), 6);
        for s in 0..2u32 {
            assert!(va.iter().any(|t| t.0 == s) && tr.iter().any(|t| t.0 == s));
        }
        // Augmented windows: the gain and offsets change each window, the layout stays.
        let aug = Augment {
            gain: 2.0,
            offset_pa: 5.0,
        };
        let mut y = Vec::new();
        d.inputs_augmented(&split.train[..2], &norm, &aug, &mut Rng::new(3), &mut y);
        assert_eq!(y.len(), x.len());
        assert!(x.iter().zip(&y).any(|(a, b)| (a - b).abs() > 1e-3));
        let none = Augment {
            gain: 1.0,
            offset_pa: 0.0,
        };
        d.inputs_augmented(&split.train[..2], &norm, &none, &mut Rng::new(3), &mut y);
        assert_eq!(x, y, "no gain and no offset leave the windows as they are");
    }

    /// The in-range head's negatives: windows ending beyond ±120 mm while the trial runs, none
    /// while parked before the first pass, none on a labelled sample, labelled out of range with
    /// x at the edge on the leader's side; only the training trials' in the trial split.
    #[test]
    fn windows_beyond_the_range_are_the_in_range_heads_negatives() {
        let trials: Vec<Trial> = (0..4).map(|k| short_trial(800.0, 1, 40 + k)).collect();
        let d = Dataset::new(&trials, paper_labels(), 64).expect("dataset");
        let beyond = d.beyond_windows(4);
        assert!(!beyond.is_empty());
        for w in &beyond {
            let s = &d.series[w.series as usize];
            let i = w.end as usize;
            assert!(s.labels[i].is_none() && s.x_mm[i].abs() > 120.0);
            // From the first pass's start: the carriage runs 55 mm from the guide's end to the
            // range, 4.1 s at 800 mm/min, before the first label.
            let first = s.labels.iter().position(Option::is_some).expect("some");
            assert!(s.host_ns[i] + 5_000_000_000 > s.host_ns[first]);
            let l = d.label(*w);
            assert!(!l.in_range && l.x_norm == s.x_mm[i].signum());
        }
        // Parked at −175 mm before the first pass (its first label comes after 15 s): the first
        // 10 s give not one of them.
        let s0 = &d.series[0];
        assert!(!s0.beyond[..50 * 10].iter().any(Option::is_some));
        assert!(d.windows(4).iter().all(|w| d.label(*w).in_range));
        let split = d.split(SplitKind::Trial, 4, 2, 1).expect("split");
        let train: BTreeSet<u32> = split.train.iter().map(|w| w.series).collect();
        assert!(!split.train_beyond.is_empty());
        assert!(split.train_beyond.iter().all(|w| train.contains(&w.series)));
        let random = d.split(SplitKind::Random, 4, 2, 1).expect("split");
        assert!(random.train_beyond.is_empty());
    }

    #[test]
    fn trial_split_holds_out_whole_trials() {
        let trials: Vec<Trial> = (0..4).map(|k| short_trial(800.0, 1, 30 + k)).collect();
        let d = Dataset::new(&trials, paper_labels(), 64).expect("dataset");
        let split = d.split(SplitKind::Trial, 4, 2, 1).expect("split");
        let series = |ws: &[WindowRef]| -> BTreeSet<u32> { ws.iter().map(|w| w.series).collect() };
        let (tr, va, te) = (
            series(&split.train),
            series(&split.val),
            series(&split.test),
        );
        assert_eq!((tr.len(), va.len(), te.len()), (2, 1, 1));
        assert!(tr.is_disjoint(&va) && tr.is_disjoint(&te) && va.is_disjoint(&te));
        let e = Dataset::new(&trials[..2], paper_labels(), 64)
            .expect("dataset")
            .split(SplitKind::Trial, 4, 2, 1)
            .expect_err("two trials per configuration are too few");
        assert!(e.to_string().contains("has 2"), "{e}");
    }

    /// A column's trial is labelled with x alone from the end of the spin-up, and its windows
    /// train in every split, never validate or test. (A sweep trial stands in for the column:
    /// what is tested is the labelling and the split, not the motion.)
    #[test]
    fn column_trials_train_x_alone_and_never_validate_or_test() {
        let spec = paper_labels();
        let column = short_trial(600.0, 1, 40);
        let s = Series::from_column_trial(&column, &spec, &InputStage::recommended(), 5.0)
            .expect("labels");
        let on = column
            .events
            .iter()
            .find(|e| e.kind == TrialEventKind::PropellerOn)
            .expect("propeller on")
            .host_time_ns;
        let from = on + 5_000_000_000;
        for i in 0..s.len() {
            let inside = s.x_mm[i].is_finite() && s.x_mm[i].abs() <= 120.0;
            let want = s.host_ns[i] >= from && inside;
            assert_eq!(s.labels[i].is_some(), want, "sample {i}");
            if let Some(l) = s.labels[i] {
                assert!(!l.motion && l.in_range && !l.trains_motion());
                assert_eq!(l.x_norm, s.x_mm[i] / 120.0);
            }
        }
        // Every sample the passes label (inside the range at constant velocity) has the same x.
        let passes = Series::from_trial(&column, &spec).expect("labels");
        for (c, p) in s.labels.iter().zip(&passes.labels) {
            if let Some(p) = p {
                assert_eq!(c.map(|c| c.x_norm), Some(p.x_norm));
            }
        }

        let mut no_on = column.clone();
        no_on
            .events
            .retain(|e| e.kind != TrialEventKind::PropellerOn);
        let e = Series::from_column_trial(&no_on, &spec, &InputStage::recommended(), 5.0)
            .expect_err("no PropellerOn");
        assert!(e.to_string().contains("PropellerOn"), "{e}");

        let trials: Vec<Trial> = (0..4).map(|k| short_trial(800.0, 1, 30 + k)).collect();
        let mut d = Dataset::new(&trials, spec, 64).expect("dataset");
        d.add_column_trials(std::slice::from_ref(&column), 5.0, false)
            .expect("column");
        assert!(d.series[4].column && !d.series[3].column);
        let of_column = |ws: &[WindowRef]| ws.iter().filter(|w| w.series == 4).count();
        let all = of_column(&d.windows(4));
        assert!(all > 100);
        for kind in [SplitKind::Trial, SplitKind::Random] {
            let split = d.split(kind, 4, 2, 1).expect("split");
            assert_eq!(of_column(&split.train), all, "{kind:?}");
            assert_eq!(
                of_column(&split.val) + of_column(&split.test),
                0,
                "{kind:?}"
            );
            assert!(!split.val.is_empty() && !split.test.is_empty());
        }
    }

    /// Offsets piled near 0 (as a closed loop keeps them) come out flat up to the 90th
    /// percentile; the tail keeps every label.
    #[test]
    fn flattening_thins_the_piled_offsets_and_keeps_the_tail() {
        let mut rng = Rng::new(4);
        let n = 20_000;
        // Normal offsets, σ 3 mm: most within ±6 mm, a tail to ±12.
        let x: Vec<f32> = (0..n).map(|_| (3.0 * rng.normal()) as f32).collect();
        let mut s =
            Series::of_pressures(1, vec![0.0; n], (0..n).map(|i| i as f64 * 0.02).collect());
        s.x_mm = x.clone();
        for (i, l) in s.labels.iter_mut().enumerate() {
            *l = Some(Label {
                x_norm: x[i] / 120.0,
                speed: 0,
                dir: 0,
                pass: 0,
                in_range: true,
                motion: false,
            });
        }
        let count = |s: &Series, lo: f32, hi: f32| {
            (0..n)
                .filter(|&i| s.labels[i].is_some() && (lo..hi).contains(&s.x_mm[i].abs()))
                .count()
        };
        let tail = count(&s, 6.0, 100.0);
        s.flatten_offsets(&mut Rng::new(5));
        // The 90th percentile of |x| is 4.9 mm: the 4–6 mm bin sets the level.
        let level = count(&s, 4.0, 6.0) as f64;
        for lo in [0.0f32, 2.0] {
            let c = count(&s, lo, lo + 2.0) as f64;
            assert!(
                (c / level - 1.0).abs() < 0.1,
                "bin {lo}: {c} against {level}"
            );
        }
        assert_eq!(count(&s, 6.0, 100.0), tail);
        assert!(count(&s, 0.0, 100.0) < n * 6 / 10);
    }

    #[test]
    fn random_split_is_a_partition() {
        let trials = [short_trial(800.0, 2, 5)];
        let d = Dataset::new(&trials, paper_labels(), 64).expect("dataset");
        let split = d.split(SplitKind::Random, 1, 1, 1).expect("split");
        let n = split.train.len() + split.val.len() + split.test.len();
        assert_eq!(n, d.windows(1).len());
        let mut all: Vec<_> = split
            .train
            .iter()
            .chain(&split.val)
            .chain(&split.test)
            .collect();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), n);
    }
}
