//! Scoring the running estimates per pass (issue 11): every trial is replayed window by window
//! through the network, the fuser and the per-pass stage, as the live estimator runs them, and
//! the estimates are read at fixed times after the leader entered the effective range, at the end
//! of each pass, and on every labelled window.
//!
//! The truth of a pass comes from the labels (the laser and the trial's pass events): it enters
//! the range at its first labelled sample and leaves at its last. The estimator never sees them.
//! Figures are means over trials with 95 % intervals (passes of one trial share its drift and
//! turbulence, so the trial is the independent unit).

use std::collections::BTreeMap;

use serde::Serialize;
use wakeline_estimate::pass::PassConfig;
use wakeline_estimate::{FusionConfig, Step as TrackStep, Track};
use wakeline_model::metrics::{argmax, mean_ci95, Metrics, Scored};
use wakeline_model::model::{ModelConfig, Net, Prediction};
use wakeline_schema::{PassEstimate, StateEstimate};

use crate::data::dataset::{Dataset, Label, Norm, WindowRef};
use crate::fit::train::predict_windows;

/// One trial's network outputs, window by window (every `hop` samples).
#[derive(Debug, Clone)]
pub struct Replay {
    pub series: usize,
    pub t: Vec<f64>,
    pub pred: Vec<Prediction>,
    pub wake: Vec<bool>,
    pub label: Vec<Option<Label>>,
    /// The window follows a gap or a new epoch (the live service restarts there).
    pub restart: Vec<bool>,
    /// Laser x, mm.
    pub x_mm: Vec<f32>,
    /// Index of each window's last sample in its series.
    pub end: Vec<usize>,
}

impl Replay {
    /// Windows `ws` of series `si` (in order, each `window_ok`) with the network's predictions
    /// of them.
    pub fn of_windows(ds: &Dataset, si: usize, ws: &[WindowRef], pred: Vec<Prediction>) -> Self {
        debug_assert!(ws.iter().all(|w| w.series as usize == si));
        let s = &ds.series[si];
        // The live service restarts its fuser and per-pass stage at a gap or a new epoch.
        let mut restart = Vec::with_capacity(ws.len());
        let mut prev: Option<usize> = None;
        for w in ws {
            let e = w.end as usize;
            restart.push(prev.is_none_or(|a| !s.continuous(a, e)));
            prev = Some(e);
        }
        Replay {
            series: si,
            t: ws.iter().map(|w| s.device_s[w.end as usize]).collect(),
            wake: ws.iter().map(|w| s.wake[w.end as usize]).collect(),
            label: ws.iter().map(|w| s.labels[w.end as usize]).collect(),
            x_mm: ws.iter().map(|w| s.x_mm[w.end as usize]).collect(),
            end: ws.iter().map(|w| w.end as usize).collect(),
            pred,
            restart,
        }
    }

    /// This replay with the network's x̂ replaced by what an estimator that saw the wake's axis
    /// exactly would say (the other outputs kept): the laser's x `delay_s` earlier (the wake at
    /// the cylinder left the propeller one transport delay before), plus the jet axis's
    /// meandering, a fresh Ornstein–Uhlenbeck realisation of `meander_mm` RMS and time scale
    /// `meander_tau_s` (the testbed's process, independent of everything else, so equal in
    /// distribution to the one the trial had), clipped to ±`clip_mm` as the labels are. With
    /// `meander_mm` 0 and `delay_s` 0 it is the laser itself. A bound, not an estimator: no
    /// estimator of the wake's axis can do better than the axis.
    pub fn with_axis_oracle(
        mut self,
        clip_mm: f32,
        delay_s: f64,
        meander_mm: f64,
        meander_tau_s: f64,
        rng: &mut wakeline_rng::Rng,
    ) -> Self {
        let mut meander = wakeline_rng::Ou::new(rng, meander_tau_s.max(1e-6));
        let mut prev_t: Option<f64> = None;
        for i in 0..self.t.len() {
            let t = self.t[i];
            let m = match prev_t {
                Some(p) if t > p => meander.step(rng, t - p),
                _ => meander.value,
            };
            prev_t = Some(t);
            let x = self.x_at(t - delay_s) + meander_mm * m;
            self.pred[i].x_norm = (x as f32).clamp(-clip_mm, clip_mm) / clip_mm;
        }
        self
    }

    /// The laser's x at `t` (linear between windows; the first or last outside them), mm.
    fn x_at(&self, t: f64) -> f64 {
        let i = self.t.partition_point(|&u| u <= t);
        match (i.checked_sub(1), self.t.get(i)) {
            (Some(a), Some(&tb)) if tb > self.t[a] => {
                let u = (t - self.t[a]) / (tb - self.t[a]);
                f64::from(self.x_mm[a]) + u * f64::from(self.x_mm[i] - self.x_mm[a])
            }
            (Some(a), _) => f64::from(self.x_mm[a]),
            (None, _) => self.x_mm.first().map_or(0.0, |&x| f64::from(x)),
        }
    }

    /// What the live estimator's chain says at each window: `track` (see [`scorer_track`]) fed
    /// every prediction in order, restarted where the live estimator restarts.
    pub fn steps<'a>(&'a self, track: &'a mut Track) -> impl Iterator<Item = TrackStep> + 'a {
        (0..self.t.len()).map(move |i| {
            if self.restart[i] {
                track.reset();
            }
            track.update(self.t[i], &self.pred[i], self.wake[i])
        })
    }
}

/// The chain a scorer replays a trial through: the live estimator's, for windows every `hop`
/// samples (the fuser weighs a window as hop/sl of a look, as the live estimator's `--every`).
pub fn scorer_track(ds: &Dataset, fcfg: &FusionConfig, pcfg: &PassConfig, hop: usize) -> Track {
    Track::new(
        fcfg.clone(),
        pcfg.clone(),
        &ds.spec,
        Track::looks(ds.sl, hop),
    )
}

/// Runs the network over every window of these series, every `hop` samples.
pub fn replay<N: Net>(
    model: &N,
    ds: &Dataset,
    norm: &Norm,
    cfg: &ModelConfig,
    series: &[usize],
    hop: usize,
) -> Vec<Replay> {
    let hop = hop.max(1);
    let mut out = Vec::with_capacity(series.len());
    for &si in series {
        let s = &ds.series[si];
        let ws: Vec<WindowRef> = (ds.sl.saturating_sub(1)..s.len())
            .step_by(hop)
            .filter(|&e| s.window_ok(e, ds.sl))
            .map(|e| WindowRef {
                series: si as u32,
                end: e as u32,
            })
            .collect();
        let pred = predict_windows(model, ds, norm, &ws, cfg);
        out.push(Replay::of_windows(ds, si, &ws, pred));
    }
    out
}

/// Which estimate a figure is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub enum Source {
    Single,
    Fused,
    Pass,
}

pub const SOURCES: [Source; 3] = [Source::Single, Source::Fused, Source::Pass];

/// What one estimate said at one moment: speed class, direction class, speed (pass only).
#[derive(Debug, Clone, Copy)]
struct Said {
    speed: [u8; 3],
    dir: [u8; 3],
    pass_speed_mm_min: f32,
}

/// One true pass of one trial, with what was said at each checkpoint and at its end.
#[derive(Debug, Clone)]
struct PassTruth {
    speed: u8,
    dir: u8,
    enter: f64,
    exit: f64,
    /// (seconds after entering, what was said), in time order.
    said: Vec<(f64, Said)>,
    /// The estimator's pass index at the pass's end (none: not counted by then).
    end_index: Option<u32>,
    /// The per-pass speed class that stood last under that index, after the pass (none: no pass
    /// or no speed).
    after: Option<u8>,
}

/// The per-pass report over a set of trials.
#[derive(Debug, Clone, Serialize)]
pub struct PassReport {
    pub trials: usize,
    pub passes: usize,
    /// Passes the estimator counted (its own segmentation) over the same trials.
    pub estimator_passes: usize,
    /// True passes with no pass or no speed of their own by their end (merged with the one
    /// before, or never given a fit).
    pub uncounted: usize,
    /// Checkpoints, seconds after the leader entered the effective range (the end of the pass
    /// where it is sooner), then the end of the pass (`f64::INFINITY`).
    pub checkpoints: Vec<f64>,
    /// `[source][checkpoint]` → speed accuracy (mean, 95 % half-width over trials).
    pub speed: Vec<Vec<(f64, f64)>>,
    pub direction: Vec<Vec<(f64, f64)>>,
    /// Direction accuracy over every window from 5 s after entering the range to the end.
    pub direction_after_5s: Vec<(f64, f64)>,
    /// Per-pass speed accuracy after the pass: the estimate that stood last under the pass's
    /// index at its end (until the next pass counted or the trial ended; the leader is beyond
    /// the range meanwhile), per trial (mean, 95 % half-width over trials).
    pub speed_after_pass: (f64, f64),
    /// Speed confusion of the pass estimate at the end of the pass, `[true][said]`.
    pub confusion_end: Vec<Vec<u64>>,
    /// Accuracy of the pass estimate against time after entering (passes still in range).
    pub curve: Vec<(f64, f64, usize)>,
    /// On every labelled window: single, fused, and the pass estimate with the tracked x̂.
    pub windows: Vec<Metrics>,
    /// The single window's x̂ on every labelled window.
    pub x_single: XTable,
    /// x̂ with the pass's context ([`PassEstimator::x_tracked`]) on the same windows.
    pub x_tracked: XTable,
    /// Relative error of the pass speed at the end of each pass: median of v̂ / v.
    pub speed_ratio_median: f64,
}

/// One labelled window's x: the truth and what was said, mm.
#[derive(Debug, Clone, Copy)]
struct XPoint {
    truth: f32,
    single: f32,
    tracked: f32,
    /// The single x̂ was flagged reliable.
    reliable: bool,
}

/// One x̂ against the truth, per 20 mm bin and overall.
#[derive(Debug, Clone, Serialize)]
pub struct XTable {
    /// Per 20 mm bin of true x over ±120 mm: (bin start, n, bias mm, spread mm, share flagged
    /// reliable).
    pub bins: Vec<(f32, usize, f64, f64, f64)>,
    /// RMSE of the normalised x̂ inside ±100 mm and over ±120 mm.
    pub rmse_100: f64,
    pub rmse_120: f64,
}

impl XTable {
    fn of(xs: &[XPoint], said: impl Fn(&XPoint) -> f32, clip: f64) -> Self {
        let mut bins = Vec::new();
        for b in 0..12 {
            let lo = -120.0 + 20.0 * b as f32;
            let e: Vec<(f64, bool)> = xs
                .iter()
                .filter(|p| p.truth >= lo && (p.truth < lo + 20.0 || (b == 11 && p.truth <= 120.0)))
                .map(|p| (f64::from(said(p) - p.truth), p.reliable))
                .collect();
            let errs: Vec<f64> = e.iter().map(|v| v.0).collect();
            let (m, s) = wakeline_model::metrics::mean_std(&errs);
            let rel = e.iter().filter(|v| v.1).count() as f64 / e.len().max(1) as f64;
            bins.push((lo, e.len(), m, s, rel));
        }
        let (mut se100, mut n100, mut se120, mut n120) = (0f64, 0usize, 0f64, 0usize);
        for p in xs {
            let e = (f64::from(said(p) - p.truth) / clip).powi(2);
            se120 += e;
            n120 += 1;
            if p.truth.abs() < 100.0 {
                se100 += e;
                n100 += 1;
            }
        }
        Self {
            bins,
            rmse_100: (se100 / n100.max(1) as f64).sqrt(),
            rmse_120: (se120 / n120.max(1) as f64).sqrt(),
        }
    }
}

pub const CHECKPOINTS: [f64; 3] = [5.0, 10.0, 20.0];

fn said(
    f_speed: &[f32],
    f_dir: &[f32],
    p: &Prediction,
    pass: &wakeline_schema::PassEstimate,
) -> Said {
    Said {
        speed: [
            argmax(&p.speed_probs) as u8,
            argmax(f_speed) as u8,
            argmax(&pass.speed_probs) as u8,
        ],
        dir: [
            argmax(&p.direction_probs) as u8,
            argmax(f_dir) as u8,
            argmax(&pass.direction_probs) as u8,
        ],
        pass_speed_mm_min: pass.speed_mm_min,
    }
}

/// One labelled window of a replay, with what the live estimator would have said there.
#[derive(Debug)]
pub struct Step<'a> {
    /// Window index in the replay.
    pub i: usize,
    pub label: Label,
    pub pred: &'a Prediction,
    pub fused: &'a StateEstimate,
    pub pass: &'a PassEstimate,
    /// The estimator has counted no pass since the previous true pass left the range: what it
    /// says is the previous pass's estimate, which is not credited to this one (every pass of a
    /// simulated trial has the trial's speed, so that would flatter the first seconds).
    pub stale: bool,
    /// The window's x̂ was flagged reliable.
    pub reliable: bool,
}

/// What a walk over a replay leaves.
#[derive(Debug, Clone, Default)]
pub struct Walked {
    /// Passes the estimator counted.
    pub passes: u32,
    /// The last per-pass estimate said under each pass index (over every window, labelled or
    /// not): what stood for that pass until the next one counted or the trial ended (the count
    /// goes on across a restart of the stage, so indices are not reused).
    pub last: BTreeMap<u32, PassEstimate>,
}

/// Runs the live estimator's chain ([`Track`]: the fuser and the per-pass stage) over a replay,
/// restarting it where the live estimator would, and shows `visit` every labelled window.
pub fn walk(
    r: &Replay,
    ds: &Dataset,
    fcfg: &FusionConfig,
    pcfg: &PassConfig,
    hop: usize,
    mut visit: impl FnMut(Step<'_>),
) -> Walked {
    let mut last = BTreeMap::new();
    // The latest estimate, moved into `last` once its index is done (indices only grow, so
    // each one's estimates come in one run).
    let mut held: Option<PassEstimate> = None;
    let mut track = scorer_track(ds, fcfg, pcfg, hop);
    // For each true pass, the estimator's pass index when the true pass before it left the range
    // (its last labelled window; 0 for the first): a pass the estimator counted after that is
    // this one's, even where it counted it before the leader entered the range (the wake reaches
    // the cylinder a little beyond ±120 mm, the more so the farther behind).
    let mut index_before: BTreeMap<u32, u32> = BTreeMap::new();
    let mut last_labelled_index = 0u32;
    for (i, step) in r.steps(&mut track).enumerate() {
        let p = &r.pred[i];
        let (f, ps) = (step.fused, step.pass);
        if let Some(l) = r.label[i] {
            let before = *index_before.entry(l.pass).or_insert(last_labelled_index);
            last_labelled_index = ps.index;
            visit(Step {
                i,
                label: l,
                pred: p,
                fused: &f,
                pass: &ps,
                stale: ps.index == 0 || ps.index <= before,
                reliable: step.x_reliable,
            });
        }
        if let Some(h) = held.take_if(|h| h.index != ps.index) {
            if h.index > 0 {
                last.insert(h.index, h);
            }
        }
        held = Some(ps);
    }
    if let Some(h) = held.filter(|h| h.index > 0) {
        last.insert(h.index, h);
    }
    Walked {
        passes: track.pass().passes,
        last,
    }
}

/// Runs the fuser and the pass stage over a replay and collects each true pass.
fn run_trial(
    r: &Replay,
    ds: &Dataset,
    fcfg: &FusionConfig,
    pcfg: &PassConfig,
    hop: usize,
    windows: &mut [Vec<(Scored, Label)>; 3],
    xs: &mut Vec<XPoint>,
    counted: &mut usize,
) -> Vec<PassTruth> {
    let clip = ds.spec.x_clip_mm;
    let mut truth: BTreeMap<u32, PassTruth> = BTreeMap::new();
    let walked = walk(r, ds, fcfg, pcfg, hop, |st| {
        let (l, p, f, ps) = (st.label, st.pred, st.fused, st.pass);
        let t = r.t[st.i];
        let mut s = said(&f.speed_probs, &f.direction_probs, p, ps);
        // A counted pass without a fit has no speed yet (its probabilities are uniform, and
        // their argmax, the first class, would be credited by chance).
        let no_speed = st.stale || ps.speed_class().is_none();
        if no_speed {
            s.speed[2] = u8::MAX;
            s.pass_speed_mm_min = 0.0;
        }
        if st.stale {
            s.dir[2] = u8::MAX;
        }
        let e = truth.entry(l.pass).or_insert(PassTruth {
            speed: l.speed,
            dir: l.dir,
            enter: t,
            exit: t,
            said: Vec::new(),
            end_index: None,
            after: None,
        });
        e.exit = t;
        e.end_index = (!st.stale).then_some(ps.index);
        e.said.push((t - e.enter, s));
        windows[0].push((
            Scored::from_probs(p.x_norm, &p.speed_probs, &p.direction_probs),
            l,
        ));
        windows[1].push((
            Scored::from_probs(f.x_norm, &f.speed_probs, &f.direction_probs),
            l,
        ));
        let mut per_pass = Scored::from_probs(ps.x_mm / clip, &ps.speed_probs, &ps.direction_probs);
        if no_speed {
            per_pass.speed = u8::MAX;
        }
        if st.stale {
            per_pass.dir = u8::MAX;
        }
        windows[2].push((per_pass, l));
        xs.push(XPoint {
            truth: l.x_norm * clip,
            single: p.x_norm * clip,
            tracked: ps.x_mm,
            reliable: st.reliable,
        });
    });
    *counted += walked.passes as usize;
    let mut truth: Vec<PassTruth> = truth.into_values().collect();
    for pt in &mut truth {
        pt.after = pt
            .end_index
            .and_then(|k| walked.last.get(&k))
            .and_then(PassEstimate::speed_class)
            .map(|c| c as u8);
    }
    truth
}

/// `[estimate][checkpoint]` → per-trial accuracies as (mean, 95 % half-width over trials).
pub(crate) fn ci_rows(per_trial: &[Vec<Vec<f64>>]) -> Vec<Vec<(f64, f64)>> {
    per_trial
        .iter()
        .map(|v| v.iter().map(|t| mean_ci95(t)).collect())
        .collect()
}

/// Scores replays with these fusion and pass parameters.
pub fn score(
    replays: &[Replay],
    ds: &Dataset,
    fcfg: &FusionConfig,
    pcfg: &PassConfig,
    hop: usize,
) -> PassReport {
    let ns = ds.spec.speed_classes_mm_min.len();
    let nd = ds.spec.direction_classes.len();
    let mut cps: Vec<f64> = CHECKPOINTS.to_vec();
    cps.push(f64::INFINITY);
    let mut per_trial_speed = vec![vec![Vec::new(); cps.len()]; 3];
    let mut per_trial_dir = vec![vec![Vec::new(); cps.len()]; 3];
    let mut per_trial_dir5 = vec![Vec::new(); 3];
    let mut per_trial_after = Vec::new();
    let mut confusion = vec![vec![0u64; ns]; ns];
    let mut curve_ok: BTreeMap<u32, (usize, usize)> = BTreeMap::new();
    let mut windows: [Vec<(Scored, Label)>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut xs = Vec::new();
    let mut ratios = Vec::new();
    let mut passes = 0;
    let (mut counted, mut uncounted) = (0usize, 0usize);
    for r in replays {
        let truth = run_trial(r, ds, fcfg, pcfg, hop, &mut windows, &mut xs, &mut counted);
        uncounted += truth
            .iter()
            .filter(|pt| pt.said.last().is_none_or(|(_, s)| s.speed[2] == u8::MAX))
            .count();
        if truth.is_empty() {
            continue;
        }
        passes += truth.len();
        let mut sp = vec![vec![(0usize, 0usize); cps.len()]; 3];
        let mut dp = vec![vec![(0usize, 0usize); cps.len()]; 3];
        let mut d5 = [(0usize, 0usize); 3];
        let after_ok = truth.iter().filter(|pt| pt.after == Some(pt.speed)).count();
        per_trial_after.push(after_ok as f64 / truth.len() as f64);
        for pt in &truth {
            for (c, &cp) in cps.iter().enumerate() {
                let at = pt.said.iter().rev().find(|(dt, _)| *dt <= cp).map(|s| s.1);
                let Some(s) = at else { continue };
                for k in 0..3 {
                    sp[k][c].0 += usize::from(s.speed[k] == pt.speed);
                    sp[k][c].1 += 1;
                    dp[k][c].0 += usize::from(s.dir[k] == pt.dir);
                    dp[k][c].1 += 1;
                }
            }
            if let Some((_, end)) = pt.said.last() {
                // A pass the estimator never counted (stale to its end) has no column.
                if let Some(c) = confusion[pt.speed as usize].get_mut(end.speed[2] as usize) {
                    *c += 1;
                }
                let v = ds.spec.speed_classes_mm_min[pt.speed as usize];
                if end.pass_speed_mm_min > 0.0 {
                    ratios.push(f64::from(end.pass_speed_mm_min / v));
                }
            }
            for (dt, s) in &pt.said {
                if *dt >= 5.0 {
                    for k in 0..3 {
                        d5[k].0 += usize::from(s.dir[k] == pt.dir);
                        d5[k].1 += 1;
                    }
                }
            }
            // The curve: each second after entering, while the pass is still in range.
            let len = pt.exit - pt.enter;
            let mut sec = 1u32;
            while f64::from(sec) <= len {
                if let Some((_, s)) = pt.said.iter().rev().find(|(dt, _)| *dt <= f64::from(sec)) {
                    let e = curve_ok.entry(sec).or_default();
                    e.0 += usize::from(s.speed[2] == pt.speed);
                    e.1 += 1;
                }
                sec += 1;
            }
        }
        for k in 0..3 {
            for c in 0..cps.len() {
                if sp[k][c].1 > 0 {
                    per_trial_speed[k][c].push(sp[k][c].0 as f64 / sp[k][c].1 as f64);
                    per_trial_dir[k][c].push(dp[k][c].0 as f64 / dp[k][c].1 as f64);
                }
            }
            if d5[k].1 > 0 {
                per_trial_dir5[k].push(d5[k].0 as f64 / d5[k].1 as f64);
            }
        }
    }
    let clip = f64::from(ds.spec.x_clip_mm);
    let single = XTable::of(&xs, |p| p.single, clip);
    let tracked = XTable::of(&xs, |p| p.tracked, clip);
    ratios.sort_by(f64::total_cmp);
    PassReport {
        trials: replays.len(),
        passes,
        estimator_passes: counted,
        uncounted,
        checkpoints: cps.clone(),
        speed: ci_rows(&per_trial_speed),
        direction: ci_rows(&per_trial_dir),
        direction_after_5s: per_trial_dir5.iter().map(|t| mean_ci95(t)).collect(),
        speed_after_pass: mean_ci95(&per_trial_after),
        confusion_end: confusion,
        curve: curve_ok
            .into_iter()
            .map(|(s, (ok, n))| (f64::from(s), ok as f64 / n as f64, n))
            .collect(),
        windows: windows
            .iter()
            .map(|w| Metrics::compute(w, ns, nd))
            .collect(),
        x_single: single,
        x_tracked: tracked,
        speed_ratio_median: ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN),
    }
}

/// Calibrates the pass stage on validation replays: the slope factor that makes the median
/// end-of-pass speed right, and the relative spread around it (1.4826 × MAD, at least 2 %).
pub fn calibrate(replays: &[Replay], ds: &Dataset, base: &PassConfig, hop: usize) -> PassConfig {
    let raw = PassConfig {
        slope_factor: 1.0,
        ..base.clone()
    };
    // Per pass: true speed over the raw fitted speed at the pass end.
    let mut ratios = Vec::new();
    let mut sink: [Vec<(Scored, Label)>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut xs = Vec::new();
    for r in replays {
        let mut counted = 0;
        for pt in run_trial(
            r,
            ds,
            &FusionConfig::default(),
            &raw,
            hop,
            &mut sink,
            &mut xs,
            &mut counted,
        ) {
            let v = f64::from(ds.spec.speed_classes_mm_min[pt.speed as usize]);
            if let Some((_, end)) = pt.said.last() {
                if end.pass_speed_mm_min > 0.0 {
                    ratios.push(v / f64::from(end.pass_speed_mm_min));
                }
            }
        }
    }
    if ratios.len() < 4 {
        return base.clone();
    }
    ratios.sort_by(f64::total_cmp);
    let factor = ratios[ratios.len() / 2];
    let mut dev: Vec<f64> = ratios.iter().map(|r| (r / factor - 1.0).abs()).collect();
    dev.sort_by(f64::total_cmp);
    PassConfig {
        slope_factor: factor,
        rel_sigma: (1.4826 * dev[dev.len() / 2]).max(0.02),
        ..base.clone()
    }
}

fn pm((m, h): (f64, f64)) -> String {
    if h.is_finite() {
        format!("{m:.3} ± {h:.3}")
    } else {
        format!("{m:.3}")
    }
}

impl PassReport {
    /// The report as Markdown tables.
    pub fn markdown(&self, classes: &[f32]) -> String {
        let mut o = String::new();
        let names = ["single window", "fused", "per pass"];
        o += &format!(
            "{} trials, {} passes (the estimator counted {}; {} true passes got no pass or no \
             speed of their own and score as wrong); accuracy per trial, mean ± 95 % interval over trials; times \
             after the leader entered the effective range (or the end of the pass, if sooner)\n\n",
            self.trials, self.passes, self.estimator_passes, self.uncounted
        );
        o += "| estimate | speed 5 s | 10 s | 20 s | end of pass | direction 5 s | 10 s | 20 s | end | direction, every window ≥ 5 s |\n";
        o += "|---|---|---|---|---|---|---|---|---|---|\n";
        for (k, n) in names.iter().enumerate() {
            o += &format!("| {n} |");
            for c in 0..self.checkpoints.len() {
                o += &format!(" {} |", pm(self.speed[k][c]));
            }
            for c in 0..self.checkpoints.len() {
                o += &format!(" {} |", pm(self.direction[k][c]));
            }
            o += &format!(" {} |\n", pm(self.direction_after_5s[k]));
        }
        o += &format!(
            "\nPer-pass speed after the pass (the estimate that stood last for it, until the next pass counted or the trial ended): {}\n",
            pm(self.speed_after_pass)
        );
        o += "\nOn every labelled window (x̂ with the pass's context for the per-pass row):\n\n";
        o += "| estimate | RMSE | ACC1 | ACC2 | g |\n|---|---|---|---|---|\n";
        for (k, n) in names.iter().enumerate() {
            let m = &self.windows[k];
            o += &format!(
                "| {n} | {:.4} | {:.3} | {:.3} | {:.4} |\n",
                m.rmse, m.acc_speed, m.acc_dir, m.fitness
            );
        }
        o += &format!(
            "\nSpeed confusion of the per-pass estimate at the end of the pass (rows: true, \
             columns: said; {:?} mm/min); median v̂/v {:.3}\n\n",
            classes, self.speed_ratio_median
        );
        for row in &self.confusion_end {
            o += &format!(
                "| {} |\n",
                row.iter()
                    .map(u64::to_string)
                    .collect::<Vec<_>>()
                    .join(" | ")
            );
        }
        for (name, x) in [
            ("the single window's", &self.x_single),
            (
                "with the pass's context (the per-pass row's)",
                &self.x_tracked,
            ),
        ] {
            o += &format!(
                "\nx̂ {name} per 20 mm bin of true x; RMSE (normalised) {:.4} inside ±100 mm, \
                 {:.4} over ±120 mm\n\n| bin [mm] | n | bias [mm] | spread [mm] | single x̂ flagged reliable |\n|---|---|---|---|---|\n",
                x.rmse_100, x.rmse_120
            );
            for (lo, n, b, s, rel) in &x.bins {
                o += &format!(
                    "| {lo:.0}…{:.0} | {n} | {b:+.1} | {s:.1} | {:.2} |\n",
                    lo + 20.0,
                    rel
                );
            }
        }
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::InputStage;

    /// Two passes of a leader at 10 mm/s from −175 to +175 mm and back, the network's x̂ exact
    /// within ±`flat_mm` and held there beyond, the wake on the cylinder within ±140 mm on the
    /// way out and ±`wake_back_mm` on the way back.
    fn two_passes(wake_back_mm: f64, flat_mm: f64) -> (Dataset, Replay) {
        let ds = Dataset {
            series: Vec::new(),
            spec: wakeline_model::paper_labels(),
            sl: 64,
            channels: 3,
            input: InputStage::recommended(),
        };
        let (mut t, mut x) = (Vec::new(), Vec::new());
        for k in 0..=350 {
            t.push(f64::from(k) * 0.1);
            x.push(-175.0 + f64::from(k));
        }
        let t_out = t.len();
        for k in 0..40 {
            t.push(35.0 + f64::from(k) * 0.1);
            x.push(175.0);
        }
        for k in 0..=350 {
            t.push(39.0 + f64::from(k) * 0.1);
            x.push(175.0 - f64::from(k));
        }
        let n = t.len();
        let mut r = Replay {
            series: 0,
            t,
            pred: Vec::new(),
            wake: Vec::new(),
            label: Vec::new(),
            restart: vec![false; n],
            x_mm: x.iter().map(|&v| v as f32).collect(),
            end: (0..n).collect(),
        };
        // 1 mm per 0.1 s: 10 mm/s, 600 mm/min (class 2).
        for (i, &xi) in x.iter().enumerate() {
            let back = i > t_out;
            let dir = u8::from(back);
            r.pred.push(Prediction {
                x_norm: (xi.clamp(-flat_mm, flat_mm) / 120.0).clamp(-1.0, 1.0) as f32,
                speed_probs: vec![0.2; 5],
                direction_probs: if back { vec![0.2, 0.8] } else { vec![0.8, 0.2] },
                in_range: None,
            });
            r.wake
                .push(xi.abs() < if back { wake_back_mm } else { 140.0 });
            r.label.push((xi.abs() <= 120.0).then_some(Label {
                x_norm: (xi / 120.0) as f32,
                speed: 2,
                dir,
                pass: u32::from(back),
                in_range: true,
                motion: true,
            }));
        }
        r.restart[0] = true;
        (ds, r)
    }

    /// Whether the second pass's first labelled window is stale, and the index said there.
    fn second_pass_at_entry(wake_back_mm: f64) -> (bool, u32) {
        let (ds, r) = two_passes(wake_back_mm, 175.0);
        let mut first: Option<(bool, u32)> = None;
        walk(
            &r,
            &ds,
            &FusionConfig::default(),
            &PassConfig::default(),
            1,
            |st| {
                if st.label.pass == 1 && first.is_none() {
                    first = Some((st.stale, st.pass.index));
                }
            },
        );
        first.expect("the second pass is labelled")
    }

    /// A pass the estimator counted after the previous one left the range is this pass's, even
    /// where it counted it before the leader entered the range; one it has not counted yet is
    /// the previous pass's estimate, which is not credited.
    #[test]
    fn a_pass_counted_before_entering_the_range_is_its_own() {
        assert_eq!(second_pass_at_entry(140.0), (false, 2));
        assert_eq!(second_pass_at_entry(60.0), (true, 1));
    }

    /// The estimate after a pass is the last one said under its index, which the points after
    /// the pass's end still move: here the window's x̂ holds at 105 mm while the leader runs on
    /// from the range's edge to the guide's end, and the first pass's speed falls after its end.
    #[test]
    fn the_estimate_after_a_pass_is_the_last_under_its_index() {
        let (ds, r) = two_passes(140.0, 105.0);
        let mut at_end = None;
        let walked = walk(
            &r,
            &ds,
            &FusionConfig::default(),
            &PassConfig::default(),
            1,
            |st| {
                if st.label.pass == 0 {
                    at_end = Some(st.pass.clone());
                }
            },
        );
        let at_end = at_end.expect("the first pass is labelled");
        // The same stage run by hand: the last state under index 1, before index 2 counts.
        let mut pass = wakeline_estimate::PassEstimator::new(PassConfig::default(), &ds.spec);
        let mut last_of_1 = None;
        for (i, p) in r.pred.iter().enumerate() {
            let x_mm = f64::from(p.x_norm * ds.spec.x_clip_mm);
            let ps = pass.update(
                r.t[i],
                x_mm,
                r.wake[i],
                &p.speed_probs,
                &p.direction_probs,
                p.in_range,
            );
            if ps.index == 1 {
                last_of_1 = Some(ps.clone());
            }
        }
        assert_eq!(walked.last.get(&1), last_of_1.as_ref());
        let after = walked.last[&1].speed_mm_min;
        assert!(
            after < at_end.speed_mm_min - 5.0,
            "after {after} against {} at the end",
            at_end.speed_mm_min
        );
        // The report's figure after the pass reads those estimates (one trial, two passes).
        let rep = score(
            &[r],
            &ds,
            &FusionConfig::default(),
            &PassConfig::default(),
            1,
        );
        let right = |k: u32| u8::from(walked.last[&k].speed_class() == Some(2));
        let want = f64::from(right(1) + right(2)) / 2.0;
        assert!((rep.speed_after_pass.0 - want).abs() < 1e-12, "{rep:?}");
    }

    #[test]
    fn the_axis_bound_is_the_laser_delayed_plus_a_meander_of_its_size_and_time_scale() {
        let (_, r) = two_passes(140.0, 175.0);
        let clip = 120.0;
        let mut rng = wakeline_rng::Rng::new(5);
        // The laser bound: x̂ is the laser, clipped as the labels are; the rest untouched.
        let laser = r.clone().with_axis_oracle(clip, 0.0, 0.0, 3.0, &mut rng);
        for (p, x) in laser.pred.iter().zip(&r.x_mm) {
            assert!((p.x_norm * clip - x.clamp(-clip, clip)).abs() < 1e-4);
        }
        assert_eq!(laser.pred[3].direction_probs, r.pred[3].direction_probs);
        // Delayed: on the ramp (10 mm/s) x̂ is the laser 0.3 s earlier, 3 mm behind.
        let late = r.clone().with_axis_oracle(clip, 0.3, 0.0, 3.0, &mut rng);
        for i in 20..300 {
            let want = r.x_mm[i] - 3.0;
            if want.abs() < clip {
                assert!((late.pred[i].x_norm * clip - want).abs() < 1e-3, "{i}");
            }
        }
        // The meander alone (the leader held at 0): its RMS and its correlation one step on.
        let n = 200_000;
        let still = Replay {
            t: (0..n).map(|k| f64::from(k) * 0.1).collect(),
            pred: vec![r.pred[0].clone(); n as usize],
            x_mm: vec![0.0; n as usize],
            ..r.clone()
        };
        let m = still.with_axis_oracle(clip, 0.0, 5.0, 3.0, &mut rng);
        let x: Vec<f64> = m.pred.iter().map(|p| f64::from(p.x_norm * clip)).collect();
        let var = x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64;
        let lag1 = x.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / (x.len() - 1) as f64 / var;
        assert!((var.sqrt() - 5.0).abs() < 0.25, "RMS {}", var.sqrt());
        assert!(
            (lag1 - (-0.1f64 / 3.0).exp()).abs() < 0.01,
            "lag-1 correlation {lag1}"
        );
    }
}
