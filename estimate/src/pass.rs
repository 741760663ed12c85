//! Speed and direction per pass, as running estimates (issue 11, step 3).
//!
//! Within a pass the leader's speed and direction are constant, and the network's x̂ is good
//! inside the effective range, so the pass's x̂ track is a line whose slope is the speed. This
//! stage segments the stream into passes from what the estimator itself sees (never the laser
//! or the trial's events) and keeps, for the current pass, a robust line fit of x̂ against time:
//!
//! - a pass ends when the input stage has seen no wake on the cylinder for `absent_s` (the leader
//!   left the effective range: in the tank protocol, every turnaround); the next begins once the
//!   wake has been back for `present_s`, and counts (gets its index and replaces the previous
//!   pass's estimate) once its points span `count_span_s`: a flicker of wake at the range's edge
//!   that yields no track is no pass; a turnaround inside the range (the wake never leaves) is
//!   found on the track itself, when its latest seconds run the other way; a leader coming back
//!   from the side the last pass left begins and counts a pass at its first wake
//!   (`return_present_s`), which waits for it if that wake was a lone flicker;
//! - points (t, x̂) enter the fit every `point_dt_s` while the wake is on the cylinder and
//!   |x̂| < `fit_range_mm` (x̂ saturates and fails at the edges);
//! - the fit is least squares reweighted with Tukey's biweight (four passes) (a turnaround's
//!   last wrong windows and the odd outlier drop out); its standard error counts one independent
//!   look per `corr_s` (successive x̂ errors are correlated over about a window and the jet's
//!   meandering);
//! - the speed is |slope| × `slope_factor` (calibrated on validation trials by the trainer);
//!   class likelihoods are Gaussian around each class speed with the fit's error and a relative
//!   model error `rel_sigma`, optionally times the network's own pass-averaged class evidence
//!   (`net_weight`); the direction combines the slope's sign, Φ(slope / se), once the track
//!   spans `min_span_s`, with the network's direction evidence over the points
//!   (`net_dir_weight`), and with the side the leader entered from, where it left the range on
//!   that side shortly before (`side_memory_s`, `side_logodds`);
//! - x̂ with the pass's context ([`PassEstimator::x_tracked`], published as `pass.x_mm`): the
//!   established line at the edges of the range, where the window's x̂ fails, and the entry side
//!   before the line is established.

use serde::{Deserialize, Serialize};
use wakeline_schema::{LabelSpec, PassEstimate};

use crate::prob::{normal_cdf, softmax_f64};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PassConfig {
    /// Seconds without a wake on the cylinder that end a pass.
    pub absent_s: f64,
    /// Seconds of uninterrupted wake before a pass begins (a lone block of the detector's noise
    /// in a turnaround must not start one). The input stage's flag holds for a whole block (1 s
    /// at 50 Hz), so 1.0 means two blocks in a row, the least that refuses a lone block: the pass
    /// begins as the second ends. 1.0 was chosen over 1.5 (the same two blocks, half a second
    /// later) on tuning trials (seed 9, 16 per configuration): the direction 5 s after entering
    /// the range 0.978 / 0.997 against 0.959 / 0.984 (y = 250 / 300 mm), the speed at 5 s 0.28 /
    /// 0.29 against 0.10 / 0.15, at the end of the pass 0.934 / 0.916 against 0.931 / 0.906,
    /// passes counted 324 / 324 against 325 / 325 (320 true). A return from the side the last
    /// pass left has its own rule (`return_present_s`).
    pub present_s: f64,
    /// The same, where the leader is coming back from the side the last pass left (less than
    /// `side_memory_s` before): that wake can only be the next pass, so a single block of the
    /// detector (0: the first sample it flags) begins it, and the pass counts at once with the
    /// direction the side gives. A pass begun so whose track never gets established (a lone
    /// block of wake in a turnaround, the leader still beyond the range) does not end when the
    /// wake leaves again: it waits, with its index, for the leader's return, and its track and
    /// estimate start afresh there. 0 was chosen on tuning trials (seed 9, 16 per configuration,
    /// 320 passes per case), against the rule before it (a return, too, waited `present_s`):
    /// the direction 5 s after entering the range 0.994 / 1.000 against 0.978 / 0.997 (y = 250 /
    /// 300 mm), the speed at 5 s 0.38 / 0.38 against 0.28 / 0.29, at 20 s 0.90 / 0.89 against
    /// 0.88 / 0.86, at the end of the pass 0.953 / 0.931 against 0.934 / 0.916. It counted 337 /
    /// 328 passes against 324 / 324 (320 true); every extra one (17 / 8) is a return begun in the
    /// dwell after the trial's last pass, which ended before the leader came back. Without
    /// the waiting (a lone block's pass ends, and the next one starts with no side) it counted
    /// 424 / 396.
    pub return_present_s: f64,
    /// Only x̂ inside ±this enters the fit, mm.
    pub fit_range_mm: f64,
    /// One point of the track every this many seconds.
    pub point_dt_s: f64,
    /// A pass counts (takes its index and replaces the previous pass's estimate) once its points
    /// span this long, s. 0.2 (two points) was chosen over 1.0 on tuning trials (seed 9): the
    /// direction 5 s after entering the range 0.917 / 0.958 against 0.883 / 0.933 (y = 250 /
    /// 300 mm), no more passes counted, the speed unchanged; a shorter `present_s` (0.8) counted
    /// a quarter more passes than there were.
    pub count_span_s: f64,
    /// No speed (and no slope in the direction) before the points span this long, s.
    pub min_span_s: f64,
    /// Correlation time of successive x̂ errors, s.
    pub corr_s: f64,
    /// True speed over the fitted |slope| (x̂ is slightly compressed), from validation trials.
    pub slope_factor: f64,
    /// Relative spread of the calibrated speed around the true one, from validation trials.
    pub rel_sigma: f64,
    /// Weight of the network's mean log class probability over the pass (0: the slope alone).
    pub net_weight: f64,
    /// Weight of the network's direction evidence over the pass, beside the slope's sign (each
    /// point counts as `point_dt_s / corr_s` of an independent look; 0: the slope alone).
    pub net_dir_weight: f64,
    /// x̂ is flagged unreliable outside ±this, mm (and wherever no wake is on the cylinder).
    pub reliable_mm: f64,
    /// A turnaround inside the range (the wake never left the cylinder): once the pass's fit
    /// spans `established_s` with |slope / se| ≥ 4, the points of the last `reverse_window_s`
    /// (after their last gap) running the other way with |slope / se| ≥ `reverse_z` begin a new
    /// pass at the track's extreme.
    pub established_s: f64,
    pub reverse_window_s: f64,
    pub reverse_z: f64,
    /// Beyond ±this (mm) the established pass's line stands for x̂ (0: everywhere); see
    /// [`PassEstimator::x_tracked`].
    pub track_beyond_mm: f64,
    /// The line stands for x̂ no more than this long after its last point, s.
    pub track_extrapolate_s: f64,
    /// A pass that begins less than this long (s) after the last one left the range is taken
    /// to enter from the side that one left (see [`PassEstimator::x_tracked`]).
    pub side_memory_s: f64,
    /// Log-odds of the direction that the entry side gives (towards the centre), beside the
    /// slope's and the network's evidence (0: none).
    pub side_logodds: f64,
    /// Time scale (s) of the x̂ track's correlated error (the jet's axis meanders, and a window
    /// overlaps its neighbours), for which the slope is the generalised least-squares one: the
    /// points that the biweight keeps are fitted as a line plus an Ornstein–Uhlenbeck error, so
    /// successive points' innovations count rather than each point (0: ordinary least squares,
    /// as every model file without the field was calibrated). 1.0 was chosen on tuning trials
    /// (seed 9, 16 per configuration, each value calibrated afresh on seed 8) against 0, 0.5,
    /// 1.5, 2 and 3: the speed at the end of a pass 0.975 / 0.963 (y = 250 / 300 mm) against
    /// 0.947 / 0.928, 0.969 / 0.947, 0.969 / 0.963, 0.963 / 0.969 and 0.950 / 0.963; after 20 s
    /// 0.891 / 0.906 against 0.903 / 0.884, 0.906 / 0.903, 0.866 / 0.912, 0.841 / 0.909 and 0.831
    /// / 0.900. The calibrated relative spread falls from 0.050 to 0.043.
    #[serde(default)]
    pub ar_tau_s: f64,
    /// A window enters the speed's fit only where the network says the leader is inside the
    /// effective range with at least this probability (a model with the in-range head,
    /// `Prediction::in_range`; a model without one is never asked): beyond the range the wake
    /// lingers on the cylinder while x̂ holds near the edge, and those points bend the line.
    /// 0: every point, as before the head. 0.7 was chosen on tuning trials (seed 9, 16 per
    /// configuration; `docs/figures.md`, "The in-range head"): with the recipe's seed-1 network
    /// the speed after the pass at y = 300 mm was 0.875 / 0.912 / 0.916 / 0.928 / 0.931 at 0 /
    /// 0.3 / 0.5 / 0.7 / 0.9, the end of the pass 0.941 at each, and at y = 250 mm 0.7 cost
    /// least of the thresholds at the end of the pass (0.959 at 0, 0.947 at 0.7, 0.944 at 0.9).
    pub in_range_min: f64,
}

impl Default for PassConfig {
    fn default() -> Self {
        Self {
            absent_s: 2.0,
            present_s: 1.0,
            return_present_s: 0.0,
            fit_range_mm: 110.0,
            point_dt_s: 0.2,
            count_span_s: 0.2,
            min_span_s: 2.0,
            corr_s: 1.5,
            slope_factor: 1.0,
            rel_sigma: 0.05,
            net_weight: 0.0,
            net_dir_weight: 1.0,
            reliable_mm: 100.0,
            established_s: 5.0,
            reverse_window_s: 4.0,
            reverse_z: 3.0,
            track_beyond_mm: 100.0,
            track_extrapolate_s: 3.0,
            side_memory_s: 60.0,
            side_logodds: 2.0,
            ar_tau_s: 1.0,
            in_range_min: 0.7,
        }
    }
}

impl PassConfig {
    pub fn check(&self) -> Result<(), String> {
        let pos = [
            self.absent_s,
            self.present_s,
            self.fit_range_mm,
            self.point_dt_s,
            self.count_span_s,
            self.corr_s,
            self.slope_factor,
            self.rel_sigma,
            self.reliable_mm,
            self.established_s,
            self.reverse_window_s,
            self.reverse_z,
            self.track_extrapolate_s,
        ];
        if pos.iter().any(|v| !(v.is_finite() && *v > 0.0))
            || !(self.min_span_s.is_finite() && self.min_span_s >= 0.0)
            || !(self.net_weight.is_finite() && self.net_weight >= 0.0)
            || !(self.net_dir_weight.is_finite() && self.net_dir_weight >= 0.0)
            || !(self.track_beyond_mm.is_finite() && self.track_beyond_mm >= 0.0)
            || !(self.side_memory_s.is_finite() && self.side_memory_s >= 0.0)
            || !(self.side_logodds.is_finite() && self.side_logodds >= 0.0)
            || !(self.return_present_s.is_finite() && self.return_present_s >= 0.0)
            || !(self.ar_tau_s.is_finite() && self.ar_tau_s >= 0.0)
            || !(0.0..=1.0).contains(&self.in_range_min)
        {
            return Err(
                "pass: every parameter must be finite and positive (return_present_s, min_span_s, the weights, track_beyond_mm, side_memory_s, side_logodds and ar_tau_s may be 0; in_range_min is a probability)"
                    .into(),
            );
        }
        Ok(())
    }
}

/// A robust line fit x = a + b·(t − t0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// The line's x at `t0` (its first point's time), mm.
    pub x0: f64,
    pub t0: f64,
    pub slope: f64,
    /// Standard error of the slope (with the correlation correction).
    pub se: f64,
    /// Time spanned by the points, s.
    pub span_s: f64,
    pub points: usize,
    /// The slope that the speed comes from: the generalised least-squares one under an
    /// Ornstein–Uhlenbeck error (see [`PassConfig::ar_tau_s`]), or `slope`. The line itself
    /// (where the track stands for x̂, its direction, a turnaround) is the ordinary fit's: the GLS
    /// line's level is set by few innovations and follows a window that fails at the edges.
    pub speed_slope: f64,
}

impl LineFit {
    /// The line at time `t`, mm.
    pub fn at(&self, t: f64) -> f64 {
        self.x0 + self.slope * (t - self.t0)
    }
}

/// Least squares reweighted with Tukey's biweight (c = 4.685 robust σ); the slope's error counts
/// one independent look per `corr_s`. With `ar_tau_s` > 0, `speed_slope` is the generalised
/// least-squares slope of the points the biweight keeps (see [`PassConfig::ar_tau_s`]).
pub fn robust_line(pts: &[(f64, f64)], corr_s: f64, ar_tau_s: f64) -> Option<LineFit> {
    if pts.len() < 4 {
        return None;
    }
    let t0 = pts[0].0;
    let mut w = vec![1.0; pts.len()];
    let mut fit = None;
    for _ in 0..4 {
        let sw: f64 = w.iter().sum();
        if sw <= 0.0 {
            return None;
        }
        let tm = pts.iter().zip(&w).map(|(p, w)| w * (p.0 - t0)).sum::<f64>() / sw;
        let xm = pts.iter().zip(&w).map(|(p, w)| w * p.1).sum::<f64>() / sw;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (p, w) in pts.iter().zip(&w) {
            sxy += w * (p.0 - t0 - tm) * (p.1 - xm);
            sxx += w * (p.0 - t0 - tm).powi(2);
        }
        if sxx <= 0.0 {
            return None;
        }
        let b = sxy / sxx;
        let a = xm - b * tm;
        let res: Vec<f64> = pts.iter().map(|p| p.1 - a - b * (p.0 - t0)).collect();
        let mut abs: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let sigma = (1.4826 * abs[abs.len() / 2]).max(1e-6);
        let c = 4.685 * sigma;
        for (wi, r) in w.iter_mut().zip(&res) {
            let u = r / c;
            *wi = if u.abs() < 1.0 {
                (1.0 - u * u).powi(2)
            } else {
                0.0
            };
        }
        let span = pts[pts.len() - 1].0 - t0;
        let n = pts.len() as f64;
        let n_eff = (span / corr_s).clamp(2.0, n);
        let se = sigma / sxx.sqrt() * (n / n_eff).sqrt();
        fit = Some(LineFit {
            x0: a,
            t0,
            slope: b,
            se,
            span_s: span,
            points: pts.len(),
            speed_slope: b,
        });
    }
    if ar_tau_s > 0.0 {
        if let Some(f) = fit.as_mut() {
            let kept = pts
                .iter()
                .zip(&w)
                .filter(|(_, w)| **w > 0.0)
                .map(|(p, _)| (p.0 - t0, p.1));
            if let Some(b) = OuLine::fit(kept, ar_tau_s).slope() {
                f.speed_slope = b;
            }
        }
    }
    fit
}

/// The generalised least-squares line x = a + b·t under errors that are an Ornstein–Uhlenbeck
/// process of time scale `tau_s` (exact for irregular times: each point's innovation over the one
/// before is independent), through the Prais–Winsten transform: the normal equations of the
/// transformed rows (u·a + v·b ≈ z), every row after the first the point minus φ times the one
/// before over √(1 − φ²), φ = e^(−Δt/τ), so that every row's error has the process's variance.
#[derive(Debug, Clone, Copy, Default)]
pub struct OuLine {
    suu: f64,
    suv: f64,
    svv: f64,
    suz: f64,
    svz: f64,
    n: usize,
}

impl OuLine {
    pub fn fit(mut pts: impl Iterator<Item = (f64, f64)>, tau_s: f64) -> Self {
        let mut l = Self::default();
        let Some(mut p) = pts.next() else {
            return l;
        };
        l.add(1.0, p.0, p.1);
        for q in pts {
            let phi = (-(q.0 - p.0).max(0.0) / tau_s).exp();
            let s = (1.0 - phi * phi).max(1e-9).sqrt();
            l.add(
                (1.0 - phi) / s,
                (q.0 - phi * p.0) / s,
                (q.1 - phi * p.1) / s,
            );
            p = q;
        }
        l
    }

    fn add(&mut self, u: f64, v: f64, z: f64) {
        self.suu += u * u;
        self.suv += u * v;
        self.svv += v * v;
        self.suz += u * z;
        self.svz += v * z;
        self.n += 1;
    }

    fn det(&self) -> f64 {
        self.suu * self.svv - self.suv * self.suv
    }

    /// The slope b, from three points on.
    pub fn slope(&self) -> Option<f64> {
        let det = self.det();
        if self.n < 3 || !(det.abs() > 1e-12) {
            return None;
        }
        let b = (self.suu * self.svz - self.suv * self.suz) / det;
        b.is_finite().then_some(b)
    }

    /// The slope's variance where the process's variance is `var` (infinite without two
    /// distinct times).
    pub fn slope_var(&self, var: f64) -> f64 {
        let det = self.det();
        if self.n < 2 || !(det.abs() > 1e-12) {
            return f64::INFINITY;
        }
        var * self.suu / det
    }
}

/// The running pass estimate of one robot's leader.
#[derive(Debug, Clone)]
pub struct PassEstimator {
    cfg: PassConfig,
    /// Class speeds, mm/s.
    speeds: Vec<f64>,
    pn: bool,
    in_pass: bool,
    start_t: f64,
    last_wake_t: Option<f64>,
    /// Start of the current uninterrupted run of wake.
    wake_since: Option<f64>,
    last_point_t: f64,
    pts: Vec<Point>,
    /// The pass in progress has no fit yet: it has not counted, and the previous pass's
    /// estimate stands.
    tentative: bool,
    /// The current pass began on the leader's return and got no established track before the
    /// wake left again: it waits for the leader (see `PassConfig::return_present_s`).
    waiting: bool,
    /// Passes counted.
    pub passes: u32,
    state: PassEstimate,
    /// The current pass's line, once it is established (see [`PassEstimator::x_tracked`]).
    track: Option<LineFit>,
    /// Where the last pass left the range: the sign of its line at its last wake, and when.
    exit: Option<(f64, f64)>,
    /// The side the current pass entered from, where known.
    pass_side: Option<f64>,
    /// The labels' range, mm.
    x_clip_mm: f64,
    /// The least time a leader entering the range needs to reach its centre (the range over the
    /// fastest class's speed), s.
    centre_s: f64,
}

/// One point of the track with the network's evidence at it.
#[derive(Debug, Clone)]
struct Point {
    t: f64,
    x: f64,
    /// ln p of each speed class.
    logp: Vec<f64>,
    /// ln(p_P / p_N).
    dir: f64,
}

impl PassEstimator {
    pub fn new(cfg: PassConfig, labels: &LabelSpec) -> Self {
        let k = labels.speed_classes_mm_min.len();
        let d = labels.direction_classes.len();
        Self {
            speeds: labels
                .speed_classes_mm_min
                .iter()
                .map(|&c| f64::from(c) / 60.0)
                .collect(),
            pn: d == 2 && labels.direction_classes[0] == "P" && labels.direction_classes[1] == "N",
            in_pass: false,
            start_t: 0.0,
            last_wake_t: None,
            wake_since: None,
            last_point_t: f64::NEG_INFINITY,
            pts: Vec::new(),
            tentative: false,
            waiting: false,
            passes: 0,
            state: PassEstimate::unknown(k, d),
            track: None,
            exit: None,
            pass_side: None,
            x_clip_mm: f64::from(labels.x_clip_mm),
            centre_s: f64::from(labels.x_clip_mm)
                / labels
                    .speed_classes_mm_min
                    .iter()
                    .map(|&c| f64::from(c) / 60.0)
                    .fold(f64::MIN_POSITIVE, f64::max),
            cfg,
        }
    }

    pub fn config(&self) -> &PassConfig {
        &self.cfg
    }

    /// Forget the pass (a sequence gap: the service restarts its window too).
    pub fn reset(&mut self) {
        self.in_pass = false;
        self.last_wake_t = None;
        self.wake_since = None;
        self.pts.clear();
        self.tentative = false;
        self.waiting = false;
        self.track = None;
        self.exit = None;
        self.pass_side = None;
        self.state = PassEstimate::unknown(self.speeds.len(), self.state.direction_probs.len());
    }

    pub fn state(&self) -> &PassEstimate {
        &self.state
    }

    /// Whether x̂ is worth trusting now: a wake on the cylinder and x̂ inside the reliable range.
    pub fn x_reliable(&self, x_mm: f64, wake: bool) -> bool {
        wake && x_mm.abs() <= self.cfg.reliable_mm
    }

    /// x̂ with the pass's context, mm: once the pass's line is established (its points span
    /// `established_s` with |slope / se| ≥ 4), the line wherever it or the window's x̂ is beyond
    /// ±`track_beyond_mm` (the window's x̂ fails at the edges of the range, where the leader's
    /// track does not), else the window's x̂. Call after [`Self::update`] for the same window.
    ///
    /// Before the line is established, the side the leader entered from: a leader that left the
    /// range on one side, less than `side_memory_s` ago, comes back on that side. Until a pass
    /// begins (no wake on the cylinder) it is beyond the range there: x̂ is the range's edge on
    /// that side, where the window's x̂ would be noise. Until it could have reached the centre
    /// (the range over the fastest class's speed), an x̂ on the other side (the window's x̂ is
    /// mirrored now and then at the edge, where the wake barely reaches the cylinder) is
    /// mirrored back.
    ///
    /// The line stands no more than `track_extrapolate_s` after its last point. The result is
    /// inside the labels' range.
    pub fn x_tracked(&self, t: f64, x_mm: f64, wake: bool) -> f64 {
        let last = self.pts.last().map_or(f64::NEG_INFINITY, |p| p.t);
        let x = match self.track {
            Some(f) if self.in_pass && t - last <= self.cfg.track_extrapolate_s => {
                let line = f.at(t);
                let edge = self.cfg.track_beyond_mm;
                if line.abs() > edge || x_mm.abs() > edge {
                    line
                } else {
                    x_mm
                }
            }
            _ => match self.entry_side(t) {
                Some(side) if !wake && !self.in_pass => side * self.x_clip_mm,
                // Until the leader could have reached the centre at the fastest class's speed.
                Some(side)
                    if x_mm * side < 0.0
                        && (!self.in_pass || t - self.start_t <= self.centre_s) =>
                {
                    -x_mm
                }
                _ => x_mm,
            },
        };
        x.clamp(-self.x_clip_mm, self.x_clip_mm)
    }

    /// The side (±1) the leader is entering the range from, where the last pass left it less
    /// than `side_memory_s` before `t`.
    fn entry_side(&self, t: f64) -> Option<f64> {
        self.exit
            .filter(|&(side, at)| side != 0.0 && t - at <= self.cfg.side_memory_s)
            .map(|(side, _)| side)
    }

    /// One estimate: time (s, the board's clock), single-window x̂ (mm), whether the input stage
    /// sees a wake, the window's speed and direction probabilities, and its in-range
    /// probability where the model has that head. Non-finite input leaves the state.
    pub fn update(
        &mut self,
        t: f64,
        x_mm: f64,
        wake: bool,
        speed_probs: &[f32],
        direction_probs: &[f32],
        in_range: Option<f32>,
    ) -> &PassEstimate {
        if !(t.is_finite() && x_mm.is_finite())
            || speed_probs
                .iter()
                .chain(direction_probs)
                .chain(&in_range)
                .any(|p| !p.is_finite())
        {
            return &self.state;
        }
        let inside = in_range.is_none_or(|p| f64::from(p) >= self.cfg.in_range_min);
        self.step(t, x_mm, wake, inside, speed_probs, direction_probs);
        self.state.x_mm = self.x_tracked(t, x_mm, wake) as f32;
        &self.state
    }

    /// `inside`: the network does not say the leader is beyond the range.
    fn step(
        &mut self,
        t: f64,
        x_mm: f64,
        wake: bool,
        inside: bool,
        speed_probs: &[f32],
        direction_probs: &[f32],
    ) {
        if wake {
            let since = *self.wake_since.get_or_insert(t);
            let side = self.entry_side(since);
            if side.is_none() {
                self.waiting = false;
            }
            let need = if side.is_some() {
                self.cfg.return_present_s
            } else {
                self.cfg.present_s
            };
            if !self.in_pass && t - since >= need {
                self.in_pass = true;
                self.tentative = true;
                self.start_t = since;
                self.track = None;
                self.pass_side = side;
                self.pts.clear();
                self.last_point_t = f64::NEG_INFINITY;
                if self.waiting {
                    self.waiting = false;
                    self.tentative = false;
                    self.fresh_state(t);
                    let _ = self.refit(t);
                } else if self.pass_side.is_some() {
                    // The leader is coming back from the side it left: that is a pass, whose
                    // direction the side already tells (its speed waits for the track).
                    self.count(t);
                    let _ = self.refit(t);
                }
            }
            self.last_wake_t = Some(t);
        } else {
            self.wake_since = None;
        }
        if !wake && self.in_pass && self.last_wake_t.is_some_and(|w| t - w >= self.cfg.absent_s) {
            // The leader left the range: the pass is over; its last estimate stands until the
            // next pass counts (a tentative one that never got a fit leaves no trace).
            self.in_pass = false;
            if !self.tentative && self.pass_side.is_some() && self.track.is_none() {
                // Begun on a return and never established: the leader is still beyond the range
                // on its side (the exit stays the last pass's); the pass waits for it.
                self.waiting = true;
                return;
            }
            self.tentative = false;
            // Where it left: the line at the last wake, if that was at the range's edge (a wake
            // that fades mid-range says nothing about the side).
            self.exit = match (self.track.take(), self.last_wake_t) {
                (Some(f), Some(w)) if f.at(w).abs() >= self.cfg.reliable_mm => {
                    Some((f.at(w).signum(), w))
                }
                _ => None,
            };
        }
        if !self.in_pass {
            return;
        }
        if !self.tentative {
            self.state.since_start_s = (t - self.start_t) as f32;
        }
        // The track's point: before the line is established, mirrored to the entry side.
        let x_mm = if self.track.is_none() {
            self.x_tracked(t, x_mm, wake)
        } else {
            x_mm
        };
        if wake
            && inside
            && x_mm.abs() < self.cfg.fit_range_mm
            && t - self.last_point_t >= self.cfg.point_dt_s
        {
            self.last_point_t = t;
            let dir = match direction_probs {
                [pp, pn] => f64::from(pp.max(1e-6)).ln() - f64::from(pn.max(1e-6)).ln(),
                _ => 0.0,
            };
            self.pts.push(Point {
                t,
                x: x_mm,
                logp: speed_probs
                    .iter()
                    .map(|&p| f64::from(p.max(1e-6)).ln())
                    .collect(),
                dir,
            });
            if let Some(fit) = self.refit(t) {
                self.check_reversal(t, fit);
            }
        }
    }

    /// A turnaround inside the range: the latest points run against the established pass.
    fn check_reversal(&mut self, t: f64, fit: LineFit) {
        let c = &self.cfg;
        if self.tentative {
            return;
        }
        if fit.span_s < c.established_s || (fit.slope / fit.se.max(1e-9)).abs() < 4.0 {
            return;
        }
        // The recent points, after their last gap (a stretch outside the fit range).
        let mut from = self.pts.partition_point(|p| p.t < t - c.reverse_window_s);
        for k in from + 1..self.pts.len() {
            if self.pts[k].t - self.pts[k - 1].t > 1.5 {
                from = k;
            }
        }
        let recent: Vec<(f64, f64)> = self.pts[from..].iter().map(|p| (p.t, p.x)).collect();
        // Only the ordinary line's slope and error count here: no GLS slope.
        let Some(r) = robust_line(&recent, c.corr_s, 0.0) else {
            return;
        };
        if recent.len() < 10
            || r.span_s < 0.75 * c.reverse_window_s
            || r.slope.signum() == fit.slope.signum()
            || (r.slope / r.se.max(1e-9)).abs() < c.reverse_z
        {
            return;
        }
        // The new pass begins at the track's extreme in the old pass's direction.
        let s0 = fit.slope.signum();
        let k = (0..self.pts.len())
            .max_by(|&a, &b| (s0 * self.pts[a].x).total_cmp(&(s0 * self.pts[b].x)))
            .unwrap_or(0);
        self.pts.drain(..k);
        self.start_t = self.pts.first().map_or(t, |p| p.t);
        self.tentative = true;
        // The leader turned on the s0 side: the new pass enters from there.
        self.exit = Some((s0, self.start_t));
        self.pass_side = Some(s0);
        self.count(t);
        let _ = self.refit(t);
    }

    /// The pass in progress counts: it takes the next index, and its estimate replaces the
    /// previous pass's.
    fn count(&mut self, t: f64) {
        self.tentative = false;
        self.passes = self.passes.wrapping_add(1);
        self.fresh_state(t);
    }

    /// The current pass's estimate starts afresh (its index kept).
    fn fresh_state(&mut self, t: f64) {
        self.state = PassEstimate::unknown(self.speeds.len(), self.state.direction_probs.len());
        self.state.index = self.passes;
        self.state.since_start_s = (t - self.start_t) as f32;
    }

    /// Fits the pass's track and updates the estimate; the fit, if the track has one.
    fn refit(&mut self, t: f64) -> Option<LineFit> {
        let span = match (self.pts.first(), self.pts.last()) {
            (Some(a), Some(b)) => b.t - a.t,
            _ => 0.0,
        };
        if self.tentative {
            if span < self.cfg.count_span_s {
                return None;
            }
            // The pass has a track: it counts.
            self.count(t);
        }
        let c = &self.cfg;
        let line: Vec<(f64, f64)> = self.pts.iter().map(|p| (p.t, p.x)).collect();
        let fit = robust_line(&line, c.corr_s, c.ar_tau_s).filter(|f| f.span_s >= c.min_span_s);
        self.track =
            fit.filter(|f| f.span_s >= c.established_s && (f.slope / f.se.max(1e-9)).abs() >= 4.0);
        let n = self.pts.len() as f64;
        if self.pn {
            // Direction: the network's evidence over the points, and the slope's sign once the
            // track spans `min_span_s`.
            let slope_logodds = fit.map_or(0.0, |f| {
                let z = f.slope / f.se.max(1e-9);
                normal_cdf(z).max(1e-12).ln() - normal_cdf(-z).max(1e-12).ln()
            });
            let net: f64 = self.pts.iter().map(|p| p.dir).sum();
            let net_dir = c.net_dir_weight * net * (c.point_dt_s / c.corr_s).min(1.0);
            // A leader entering from side s runs towards −s (P is towards +x).
            let side = self.pass_side.map_or(0.0, |s| -s * c.side_logodds);
            let p = 1.0 / (1.0 + (-(slope_logodds + net_dir + side)).exp());
            self.state.direction_probs = vec![p as f32, (1.0 - p) as f32];
        }
        let fit = fit?;
        let v = fit.speed_slope.abs() * c.slope_factor;
        let se = fit.se * c.slope_factor;
        let n_eff = (fit.span_s / c.corr_s).max(1.0);
        let logl: Vec<f64> = self
            .speeds
            .iter()
            .enumerate()
            .map(|(k, &vk)| {
                let s2 = se * se + (c.rel_sigma * vk).powi(2);
                let lp: f64 = self
                    .pts
                    .iter()
                    .map(|p| p.logp.get(k).copied().unwrap_or(0.0))
                    .sum();
                let net = c.net_weight * n_eff * lp / n.max(1.0);
                -(v - vk).powi(2) / (2.0 * s2) - 0.5 * s2.ln() + net
            })
            .collect();
        self.state.speed_probs = softmax_f64(&logl);
        self.state.speed_mm_min = (v * 60.0) as f32;
        self.state.span_s = fit.span_s as f32;
        Some(fit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::paper_labels;
    use crate::prob::argmax;
    use wakeline_rng::Rng;

    #[test]
    fn a_robust_fit_ignores_outliers() {
        let mut pts: Vec<(f64, f64)> = (0..100)
            .map(|i| (i as f64 * 0.2, -90.0 + 2.0 * i as f64))
            .collect();
        for p in pts.iter_mut().step_by(10) {
            p.1 += 300.0;
        }
        let f = robust_line(&pts, 1.5, 0.0).expect("fits");
        assert!((f.slope - 10.0).abs() < 1e-6, "{f:?}");
    }

    /// Under an x̂ error that meanders (an Ornstein–Uhlenbeck process of τ = 3 s, 6 mm, beside
    /// 3 mm of white noise), the generalised least-squares slope is exact on a clean line and
    /// scatters less than the ordinary one over a pass at 800 mm/min (±110 mm in 16.5 s).
    #[test]
    fn the_gls_slope_scatters_less_under_a_meander() {
        let clean: Vec<(f64, f64)> = (0..80)
            .map(|i| (i as f64 * 0.2, 5.0 - 3.0 * i as f64 * 0.2))
            .collect();
        let f = robust_line(&clean, 1.5, 1.0).expect("fits");
        assert!(
            (f.speed_slope + 3.0).abs() < 1e-9 && (f.slope + 3.0).abs() < 1e-9,
            "{f:?}"
        );
        let v = 800.0 / 60.0;
        let mut rng = Rng::new(21);
        let (mut ols, mut gls) = (0.0, 0.0);
        let trials = 400;
        for _ in 0..trials {
            let phi: f64 = (-0.2f64 / 3.0).exp();
            let mut m = 6.0 * rng.normal();
            let pts: Vec<(f64, f64)> = (0..83)
                .map(|i| {
                    m = phi * m + 6.0 * (1.0 - phi * phi).sqrt() * rng.normal();
                    let t = i as f64 * 0.2;
                    (t, -110.0 + v * t + m + 3.0 * rng.normal())
                })
                .collect();
            let o = robust_line(&pts, 1.5, 0.0).expect("fits");
            let g = robust_line(&pts, 1.5, 1.0).expect("fits");
            assert_eq!(o.speed_slope, o.slope);
            ols += (o.slope - v).powi(2);
            gls += (g.speed_slope - v).powi(2);
        }
        let (ols, gls) = ((ols / trials as f64).sqrt(), (gls / trials as f64).sqrt());
        assert!(
            gls < 0.95 * ols,
            "RMS slope error: GLS {gls}, OLS {ols} mm/s"
        );
    }

    /// A model file written before the GLS slope reads `ar_tau_s` = 0 (ordinary least squares,
    /// as it was calibrated), while a fresh configuration has the GLS slope.
    #[test]
    fn an_old_config_keeps_the_ordinary_slope() {
        let mut json = serde_json::to_value(PassConfig::default()).expect("serialises");
        json.as_object_mut().expect("an object").remove("ar_tau_s");
        let old: PassConfig = serde_json::from_value(json).expect("reads");
        assert_eq!(old.ar_tau_s, 0.0);
        assert!(PassConfig::default().ar_tau_s > 0.0);
    }

    /// A leader at 700 mm/min (class 3) leaves the range, but the wake lingers on the cylinder
    /// for 8 s more with x̂ held near the edge: those points bend the line (a slower class),
    /// unless the in-range head says the leader is beyond the range there.
    #[test]
    fn points_the_in_range_head_puts_beyond_the_range_stay_out_of_the_fit() {
        let run = |head: bool| {
            let mut p = PassEstimator::new(PassConfig::default(), &paper_labels());
            let mut rng = Rng::new(11);
            let v = 700.0 / 60.0;
            let mut t = 0.0;
            let mut last = None;
            for k in 0..(28.0 / 0.02) as usize {
                let x = -110.0 + v * k as f64 * 0.02;
                let said = x.min(104.0) + 4.0 * rng.normal();
                let in_range = head.then_some(if x <= 120.0 { 0.9 } else { 0.1 });
                last = Some(
                    p.update(t, said, true, &[0.2; 5], &[0.5, 0.5], in_range)
                        .clone(),
                );
                t += 0.02;
            }
            last.and_then(|s| s.speed_class())
        };
        assert_eq!(run(true), Some(3), "with the head");
        assert!(
            run(false).is_some_and(|c| c < 3),
            "without: {:?}",
            run(false)
        );
    }

    /// Two passes of a leader at 700 mm/min (class 3) with noisy x̂, separated by a turnaround
    /// out of range: the first pass ends on the wake's absence, the second starts afresh, and
    /// both end with the right class and direction.
    #[test]
    fn passes_are_segmented_by_the_wake_and_their_speed_is_the_slope() {
        let labels = paper_labels();
        let mut p = PassEstimator::new(PassConfig::default(), &labels);
        let mut rng = Rng::new(5);
        let v = 700.0 / 60.0;
        let mut t = 0.0;
        for (dir, sign) in [(0, 1.0), (1, -1.0)] {
            // In range for 240 mm, then 8 s without a wake.
            let n = (240.0 / v / 0.02) as usize;
            for k in 0..n {
                let x = sign * (-120.0 + v * k as f64 * 0.02) + 10.0 * rng.normal();
                p.update(t, x, true, &[0.2; 5], &[0.5, 0.5], None);
                t += 0.02;
            }
            let s = p.state().clone();
            assert_eq!(argmax(&s.speed_probs), 3, "{s:?}");
            assert_eq!(argmax(&s.direction_probs), dir, "{s:?}");
            assert!((s.speed_mm_min - 700.0).abs() < 50.0, "{s:?}");
            assert!(s.since_start_s > 19.0 && s.span_s > 15.0, "{s:?}");
            for _ in 0..400 {
                p.update(t, 150.0 * sign, false, &[0.2; 5], &[0.5, 0.5], None);
                t += 0.02;
            }
            // The finished pass's estimate stands while out of range.
            let after = p.state();
            assert_eq!(
                (after.index, &after.speed_probs, &after.direction_probs),
                (s.index, &s.speed_probs, &s.direction_probs)
            );
        }
        assert_eq!(p.passes, 2);
        assert!(
            p.update(t, f64::NAN, true, &[0.2; 5], &[0.5, 0.5], None)
                .index
                == 2
        );
    }

    /// The pass's context for x̂: at the edge of an established pass, the line stands for a
    /// failing window; after the leader left, it is on the side it left (no wake: the range's
    /// edge; a mirrored window is mirrored back), and a pass coming back from there counts at
    /// once with the direction towards the centre, its speed waiting for the track.
    #[test]
    fn x_at_the_edges_comes_from_the_pass() {
        let labels = paper_labels();
        let mut p = PassEstimator::new(PassConfig::default(), &labels);
        let mut rng = Rng::new(11);
        let v = 600.0 / 60.0;
        let mut t = 0.0;
        // Towards +x from −120 mm to +120 mm.
        let n = (240.0 / v / 0.02) as usize;
        // Summed |error| beyond 105 mm: with the pass, of the window.
        let mut edge = (0.0, 0.0);
        for k in 0..n {
            let x = -120.0 + v * k as f64 * 0.02;
            // The window fails beyond 100 mm: it flattens towards the centre there.
            let said = if x.abs() > 100.0 {
                x.signum() * (90.0 + 0.2 * (x.abs() - 100.0)) + 6.0 * rng.normal()
            } else {
                x + 6.0 * rng.normal()
            };
            p.update(t, said, true, &[0.2; 5], &[0.5, 0.5], None);
            if x > 105.0 {
                let got = f64::from(p.state().x_mm);
                assert!((got - x).abs() < 10.0, "at x = {x:.1}: {got}");
                edge.0 += (got - x).abs();
                edge.1 += (said - x).abs();
            }
            t += 0.02;
        }
        assert!(edge.0 < 0.4 * edge.1, "{edge:?}");
        assert_eq!(p.passes, 1);
        // Beyond the range on the +x side: no wake, whatever the window says.
        for _ in 0..600 {
            p.update(t, -30.0, false, &[0.2; 5], &[0.5, 0.5], None);
            t += 0.02;
        }
        assert_eq!(p.state().x_mm, 120.0, "{:?}", p.state());
        assert_eq!(p.state().index, 1);
        // Back from +x, first a lone block of wake (1 s) in the turnaround: the first wake
        // begins the pass and counts it (`return_present_s`); it says N and no speed yet.
        for _ in 0..50 {
            p.update(t, -112.0, true, &[0.2; 5], &[0.5, 0.5], None);
            t += 0.02;
            let s = p.state();
            assert_eq!(s.x_mm, 112.0);
            assert_eq!((s.index, argmax(&s.direction_probs)), (2, 1), "{s:?}");
            assert_eq!(s.span_s, 0.0, "{s:?}");
        }
        // The wake leaves again for 6 s: the pass waits for the leader, beyond the range on +x.
        for _ in 0..300 {
            p.update(t, 40.0, false, &[0.2; 5], &[0.5, 0.5], None);
            t += 0.02;
        }
        let s = p.state();
        assert_eq!(
            (s.index, argmax(&s.direction_probs), s.x_mm),
            (2, 1, 120.0),
            "{s:?}"
        );
        // The leader comes back towards −x: the same pass, its track from the return on.
        let back = t;
        for k in 0..n {
            let x = 120.0 - v * k as f64 * 0.02;
            p.update(
                t,
                x.clamp(-100.0, 100.0) + 6.0 * rng.normal(),
                true,
                &[0.2; 5],
                &[0.5, 0.5],
                None,
            );
            t += 0.02;
        }
        let s = p.state();
        assert_eq!(
            (p.passes, s.index, argmax(&s.direction_probs)),
            (2, 2, 1),
            "{s:?}"
        );
        assert!(
            (f64::from(s.since_start_s) - (t - 0.02 - back)).abs() < 0.05,
            "{s:?}"
        );
        assert_eq!(s.speed_class(), Some(2), "{s:?}");
        // A restart forgets the side.
        p.reset();
        p.update(t, -112.0, false, &[0.2; 5], &[0.5, 0.5], None);
        assert_eq!(p.state().x_mm, -112.0);
    }

    #[test]
    fn a_lone_second_of_wake_starts_no_pass() {
        let mut p = PassEstimator::new(PassConfig::default(), &paper_labels());
        let mut t = 0.0;
        for k in 0..500 {
            // One second of wake (a detector block) in ten seconds of quiet water.
            let wake = (200..250).contains(&k);
            p.update(t, 0.0, wake, &[0.2; 5], &[0.5, 0.5], None);
            t += 0.02;
        }
        assert_eq!(p.passes, 0);
        // Then a leader crossing at 600 mm/min: the pass counts once its track has a fit, and
        // is dated from the wake's return.
        let t0 = t;
        for k in 0..250 {
            p.update(
                t,
                -80.0 + 10.0 * 0.02 * k as f64,
                true,
                &[0.2; 5],
                &[0.5, 0.5],
                None,
            );
            t += 0.02;
        }
        assert_eq!(p.passes, 1);
        let since = f64::from(p.state().since_start_s);
        assert!((since - (t - 0.02 - t0)).abs() < 0.05, "{:?}", p.state());
    }

    /// A pass begun on a lone block of a return waits for the leader only as long as the side
    /// is remembered; after that the next wake is a pass of its own.
    #[test]
    fn a_waiting_pass_ends_with_the_side_memory() {
        let cfg = PassConfig {
            side_memory_s: 10.0,
            ..PassConfig::default()
        };
        let mut p = PassEstimator::new(cfg, &paper_labels());
        let mut t = 0.0;
        let mut run = |p: &mut PassEstimator, secs: f64, x: &dyn Fn(f64) -> f64, wake: bool| {
            let t0 = t;
            while t < t0 + secs {
                p.update(t, x(t - t0), wake, &[0.2; 5], &[0.5, 0.5], None);
                t += 0.02;
            }
        };
        // A pass towards +x at 600 mm/min, out of the range on +x.
        run(
            &mut p,
            24.0,
            &|s| (-120.0 + 10.0 * s).clamp(-100.0, 100.0),
            true,
        );
        run(&mut p, 3.0, &|_| 0.0, false);
        // A lone block of wake 3 s later: pass 2 begins at once and then waits.
        run(&mut p, 1.0, &|_| -112.0, true);
        run(&mut p, 4.0, &|_| 0.0, false);
        assert_eq!((p.passes, p.state().index), (2, 2), "{:?}", p.state());
        // The wake returns within the side memory (8 s after the exit): still pass 2.
        let mut soon = p.clone();
        run(&mut soon, 3.0, &|s| 100.0 - 10.0 * s, true);
        assert_eq!(
            (soon.passes, soon.state().index),
            (2, 2),
            "{:?}",
            soon.state()
        );
        // It returns only after the side is forgotten (17 s after the exit): a pass of its own,
        // which counts once its track has points.
        run(&mut p, 6.0, &|_| 0.0, false);
        run(&mut p, 3.0, &|s| 100.0 - 10.0 * s, true);
        assert_eq!((p.passes, p.state().index), (3, 3), "{:?}", p.state());
    }

    /// A turnaround inside the range (the wake never leaves the cylinder) is found on the track.
    #[test]
    fn a_turnaround_inside_the_range_begins_a_new_pass() {
        let mut p = PassEstimator::new(PassConfig::default(), &paper_labels());
        let mut rng = Rng::new(9);
        let v = 600.0 / 60.0;
        let mut t = 0.0;
        let mut x = -90.0;
        for k in 0..2400 {
            // 18 s towards +x, then back.
            x += if k < 900 { v } else { -v } * 0.02;
            p.update(
                t,
                x + 6.0 * rng.normal(),
                true,
                &[0.2; 5],
                &[0.5, 0.5],
                None,
            );
            t += 0.02;
            if k == 899 {
                assert_eq!(p.passes, 1);
                assert_eq!(argmax(&p.state().direction_probs), 0);
            }
        }
        let s = p.state();
        assert_eq!(p.passes, 2, "{s:?}");
        assert_eq!(argmax(&s.direction_probs), 1, "{s:?}");
        assert_eq!(argmax(&s.speed_probs), 2, "{s:?}");
        assert!((f64::from(s.since_start_s) - 30.0).abs() < 4.0, "{s:?}");
    }

    #[test]
    fn configs_are_checked() {
        assert!(PassConfig::default().check().is_ok());
        assert!(PassConfig {
            slope_factor: 0.0,
            ..PassConfig::default()
        }
        .check()
        .is_err());
        assert!(PassConfig {
            corr_s: f64::NAN,
            ..PassConfig::default()
        }
        .check()
        .is_err());
    }
}
