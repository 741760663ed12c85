//! Scoring a per-pass evidence of speed and direction other than the x̂ track's slope (the
//! side-sensor lag, the pressure templates), alone and multiplied into the per-pass stage's
//! class probabilities, at the same checkpoints as `passes`.
//!
//! This is an offline probe over replays: the evidence sees the samples of the pass so far, from
//! where the estimator's own pass began (never from the labels), so that a combination can be
//! chosen (or not) on validation trials before it goes into the estimator.

use std::collections::BTreeMap;

use serde::Serialize;
use wakeline_estimate::fusion::FusionConfig;
use wakeline_estimate::pass::PassConfig;
use wakeline_model::metrics::{argmax, argmax_f64};
use wakeline_schema::PassEstimate;

use crate::data::dataset::{Dataset, Series};
use crate::score::passes::{ci_rows, walk, Replay, CHECKPOINTS};

/// Where one true pass stood at one checkpoint.
#[derive(Debug, Clone, Copy)]
pub struct At {
    /// Window index in the replay.
    pub i: usize,
    /// When the estimator's pass began, s (None: it has not counted this pass yet).
    pub begin: Option<f64>,
}

/// The result at the last window asked for: a pass that ends before a checkpoint has the same
/// window there as at its end, so what is computed at a window is reused at the next checkpoint
/// on it.
pub(crate) struct SameWindow<T>(Option<(usize, T)>);

impl<T: Clone> SameWindow<T> {
    pub(crate) fn new() -> Self {
        Self(None)
    }

    /// The value at window `i`, computed by `f` unless the last call was for `i` too.
    pub(crate) fn get(&mut self, i: usize, f: impl FnOnce() -> T) -> T {
        match &self.0 {
            Some((j, v)) if *j == i => v.clone(),
            _ => {
                let v = f();
                self.0 = Some((i, v.clone()));
                v
            }
        }
    }
}

impl At {
    /// The samples of the estimator's pass so far: `from..=to` of the replay's series.
    pub fn samples(&self, r: &Replay, ds: &Dataset) -> Option<(usize, usize)> {
        let s = &ds.series[r.series];
        let begin = self.begin?;
        let to = r.end[self.i];
        let from = s.device_s[..=to].partition_point(|&t| t < begin);
        (from < to).then_some((from, to))
    }
}

/// One true pass: its classes and where it stood at each checkpoint.
#[derive(Debug, Clone)]
pub struct Truth {
    pub speed: u8,
    pub dir: u8,
    enter: f64,
    pub at: Vec<Option<At>>,
}

/// What one evidence says at one checkpoint.
#[derive(Debug, Clone)]
pub struct Evidence {
    /// Class log-likelihoods, up to a constant.
    pub speed_ll: Vec<f64>,
    pub dir: u8,
    /// Log-odds of direction 0, where the evidence has them (then they are added to the
    /// slope's in the combination; otherwise the combination keeps the slope's direction).
    pub dir_logodds: Option<f64>,
    /// A speed of its own, mm/s, where it has one (for the ratio and error statistics).
    pub v_mm_s: Option<f64>,
}

impl Evidence {
    /// What a speed v̂ (mm/s) of relative spread `rel_sigma` says of the dataset's classes
    /// ([`speed_log_likelihoods`]), with direction `dir` and no direction log-odds.
    pub fn of_speed(ds: &Dataset, v: f64, rel_sigma: f64, outlier: f64, dir: u8) -> Self {
        Self {
            speed_ll: speed_log_likelihoods(&class_speeds_mm_s(ds), v, rel_sigma, outlier),
            dir,
            dir_logodds: None,
            v_mm_s: Some(v),
        }
    }
}

/// The evidence's accuracy, alone and with the slope, over a set of trials.
#[derive(Debug, Clone, Serialize)]
pub struct EvidenceReport {
    pub trials: usize,
    pub passes: usize,
    /// Names of the three rows: the evidence, the slope, the two combined.
    pub rows: [String; 3],
    pub checkpoints: Vec<f64>,
    /// `[row][checkpoint]` → speed accuracy, mean and 95 % half-width over trials.
    pub speed: Vec<Vec<(f64, f64)>>,
    pub direction: Vec<Vec<(f64, f64)>>,
    /// Median of the evidence's v̂ / v at the end of each pass, and the rank correlation over
    /// passes of its and the slope's relative speed errors there (NaN where it has no v̂).
    pub ratio_median: f64,
    pub error_correlation: f64,
}

/// Replays the per-pass stage over a trial and notes, for each true pass, the last window at
/// each checkpoint (seconds after it entered the range; infinity: its end) with when the
/// estimator's pass began, and the per-pass estimate there.
pub fn checkpoints(
    r: &Replay,
    ds: &Dataset,
    pcfg: &PassConfig,
    cps: &[f64],
) -> Vec<(Truth, Vec<PassEstimate>)> {
    let mut truth: BTreeMap<u32, (Truth, Vec<PassEstimate>)> = BTreeMap::new();
    walk(r, ds, &FusionConfig::default(), pcfg, 1, |st| {
        let t = r.t[st.i];
        let begin = (!st.stale).then(|| t - f64::from(st.pass.since_start_s));
        let e = truth.entry(st.label.pass).or_insert_with(|| {
            (
                Truth {
                    speed: st.label.speed,
                    dir: st.label.dir,
                    enter: t,
                    at: vec![None; cps.len()],
                },
                vec![st.pass.clone(); cps.len()],
            )
        });
        let dt = t - e.0.enter;
        for (c, &cp) in cps.iter().enumerate() {
            if dt <= cp {
                e.0.at[c] = Some(At { i: st.i, begin });
                e.1[c] = st.pass.clone();
            }
        }
    });
    truth.into_values().collect()
}

/// The checkpoints of [`score`]: `CHECKPOINTS` and the end of the pass.
pub fn all_checkpoints() -> Vec<f64> {
    let mut cps = CHECKPOINTS.to_vec();
    cps.push(f64::INFINITY);
    cps
}

/// Samples `from..=to` of a series cut into blocks of about `block_s`.
#[derive(Debug, Clone, Copy)]
pub struct Blocks {
    /// Samples per block.
    pub per: usize,
    /// A block's duration, s.
    pub dt_s: f64,
    /// Whole blocks in the range.
    pub n: usize,
    /// The range's duration, s.
    pub span_s: f64,
}

/// [`Blocks`] over samples `from..=to`; None where the range is not inside the series or spans
/// less than `min_span_s`.
pub fn blocks(s: &Series, from: usize, to: usize, block_s: f64, min_span_s: f64) -> Option<Blocks> {
    if to <= from || to >= s.len() {
        return None;
    }
    let span_s = s.device_s[to] - s.device_s[from];
    if !(span_s >= min_span_s) {
        return None;
    }
    let n = to - from + 1;
    let dt = span_s / (n - 1) as f64;
    let per = ((block_s / dt).round() as usize).max(1);
    Some(Blocks {
        per,
        dt_s: per as f64 * dt,
        n: n / per,
        span_s,
    })
}

/// Channel `ch`'s mean over each block of `bl`, whose range begins at sample `from`.
pub fn block_means(s: &Series, ch: usize, from: usize, bl: Blocks) -> Vec<f64> {
    let (c, per) = (s.channels, bl.per);
    (0..bl.n)
        .map(|b| {
            let a = from + b * per;
            (a..a + per)
                .map(|i| f64::from(s.p[i * c + ch]))
                .sum::<f64>()
                / per as f64
        })
        .collect()
}

/// The speed of each class, mm/s.
pub fn class_speeds_mm_s(ds: &Dataset) -> Vec<f64> {
    ds.spec
        .speed_classes_mm_min
        .iter()
        .map(|&v| f64::from(v) / 60.0)
        .collect()
}

/// Class log-likelihoods of a speed v̂ (mm/s) of relative spread `rel_sigma`: normal around each
/// class, mixed with a uniform over 0–2 × the fastest of weight `outlier` (a wrong v̂ must not
/// overrule the slope).
pub fn speed_log_likelihoods(speeds: &[f64], v: f64, rel_sigma: f64, outlier: f64) -> Vec<f64> {
    let top = 2.0 * speeds.iter().copied().fold(0.0, f64::max);
    speeds
        .iter()
        .map(|&vk| {
            let sd = rel_sigma * vk;
            let n = (-(v - vk).powi(2) / (2.0 * sd * sd)).exp()
                / (sd * (2.0 * std::f64::consts::PI).sqrt());
            ((1.0 - outlier) * n + outlier / top).ln()
        })
        .collect()
}

/// A calibration constant K of an evidence, from the end of every pass of these replays:
/// `k_at(replay, at, v)` is K's value at a pass whose true speed is v mm/s (None where the
/// evidence has nothing there); the median, and the relative spread around it (1.4826 × the
/// median absolute relative deviation, at least 0.02). None with fewer than four values.
pub fn calibrate(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    k_at: &dyn Fn(&Replay, At, f64) -> Option<f64>,
) -> Option<(f64, f64)> {
    let mut k = Vec::new();
    for r in replays {
        for (t, _) in checkpoints(r, ds, pcfg, &[f64::INFINITY]) {
            let v = f64::from(ds.spec.speed_classes_mm_min[t.speed as usize]) / 60.0;
            if let Some(x) = t.at[0].and_then(|a| k_at(r, a, v)) {
                k.push(x);
            }
        }
    }
    median_and_spread(k)
}

fn median_and_spread(mut k: Vec<f64>) -> Option<(f64, f64)> {
    if k.len() < 4 {
        return None;
    }
    k.sort_by(f64::total_cmp);
    let km = k[k.len() / 2];
    let mut dev: Vec<f64> = k.iter().map(|x| (x / km - 1.0).abs()).collect();
    dev.sort_by(f64::total_cmp);
    Some((km, (1.4826 * dev[dev.len() / 2]).max(0.02)))
}

/// Scores an evidence alone, the slope alone and the two combined on these replays.
pub fn score(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    name: &str,
    evidence: &dyn Fn(&Replay, At) -> Option<Evidence>,
) -> EvidenceReport {
    let speeds = class_speeds_mm_s(ds);
    let cps = all_checkpoints();
    let mut per_trial_speed = vec![vec![Vec::new(); cps.len()]; 3];
    let mut per_trial_dir = vec![vec![Vec::new(); cps.len()]; 3];
    let (mut ratios, mut errs) = (Vec::new(), Vec::new());
    let mut passes = 0;
    for r in replays {
        let truth = checkpoints(r, ds, pcfg, &cps);
        if truth.is_empty() {
            continue;
        }
        passes += truth.len();
        let mut ok_s = vec![vec![(0usize, 0usize); cps.len()]; 3];
        let mut ok_d = vec![vec![(0usize, 0usize); cps.len()]; 3];
        for (t, states) in &truth {
            let mut same = SameWindow::new();
            for c in 0..cps.len() {
                let Some(at) = t.at[c] else { continue };
                let ps = &states[c];
                let stale = at.begin.is_none();
                let ev = same.get(at.i, || evidence(r, at));
                let ev_said = ev
                    .as_ref()
                    .map_or((u8::MAX, u8::MAX), |e| (said_class(&e.speed_ll), e.dir));
                let said_speed = ps.speed_class().filter(|_| !stale);
                let has_speed = said_speed.is_some();
                let slope_said = (
                    said_speed.map_or(u8::MAX, |k| k as u8),
                    if stale {
                        u8::MAX
                    } else {
                        argmax(&ps.direction_probs) as u8
                    },
                );
                let both = if stale {
                    (u8::MAX, u8::MAX)
                } else {
                    let ll: Vec<f64> = (0..speeds.len())
                        .map(|k| {
                            let s = if has_speed {
                                f64::from(ps.speed_probs[k].max(1e-9)).ln()
                            } else {
                                0.0
                            };
                            s + ev.as_ref().map_or(0.0, |e| e.speed_ll[k])
                        })
                        .collect();
                    let dir = match ev.as_ref().and_then(|e| e.dir_logodds) {
                        Some(lo) => {
                            let p = |k: usize| f64::from(ps.direction_probs[k].max(1e-9)).ln();
                            u8::from(p(0) - p(1) + lo < 0.0)
                        }
                        None => slope_said.1,
                    };
                    (said_class(&ll), dir)
                };
                for (e, said) in [ev_said, slope_said, both].iter().enumerate() {
                    ok_s[e][c].0 += usize::from(said.0 == t.speed);
                    ok_s[e][c].1 += 1;
                    ok_d[e][c].0 += usize::from(said.1 == t.dir);
                    ok_d[e][c].1 += 1;
                }
                if c == cps.len() - 1 {
                    let v = speeds[t.speed as usize];
                    if let Some(ve) = ev.as_ref().and_then(|e| e.v_mm_s) {
                        ratios.push(ve / v);
                        if has_speed && ps.speed_mm_min > 0.0 {
                            errs.push((ve / v - 1.0, f64::from(ps.speed_mm_min) / 60.0 / v - 1.0));
                        }
                    }
                }
            }
        }
        for e in 0..3 {
            for c in 0..cps.len() {
                if ok_s[e][c].1 > 0 {
                    per_trial_speed[e][c].push(ok_s[e][c].0 as f64 / ok_s[e][c].1 as f64);
                    per_trial_dir[e][c].push(ok_d[e][c].0 as f64 / ok_d[e][c].1 as f64);
                }
            }
        }
    }
    ratios.sort_by(f64::total_cmp);
    EvidenceReport {
        trials: replays.len(),
        passes,
        rows: [
            name.to_string(),
            "x̂ slope (the per-pass stage)".into(),
            format!("slope × {name}"),
        ],
        checkpoints: cps,
        speed: ci_rows(&per_trial_speed),
        direction: ci_rows(&per_trial_dir),
        ratio_median: ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN),
        error_correlation: correlation(&errs),
    }
}

/// The class a log-likelihood says: its largest (the first on a tie), or `u8::MAX`, none,
/// where every class is equal. A lag far from every class speed has all of them at the outlier
/// term; with no fit of the slope either, nothing says a speed, and crediting a class there (it
/// used to be the fastest, by a last-on-tie argmax) would flatter the evidence.
pub fn said_class(ll: &[f64]) -> u8 {
    let Some(&first) = ll.first() else {
        return u8::MAX;
    };
    if ll.iter().all(|&v| v == first) {
        return u8::MAX;
    }
    argmax_f64(ll) as u8
}

/// Spearman's rank correlation (a few passes where both fail far must not decide it).
fn correlation(pairs: &[(f64, f64)]) -> f64 {
    if pairs.len() < 3 {
        return f64::NAN;
    }
    let ranks = |f: &dyn Fn(&(f64, f64)) -> f64| -> Vec<f64> {
        let mut idx: Vec<usize> = (0..pairs.len()).collect();
        idx.sort_by(|&a, &b| f(&pairs[a]).total_cmp(&f(&pairs[b])));
        let mut r = vec![0.0; pairs.len()];
        for (rank, &i) in idx.iter().enumerate() {
            r[i] = rank as f64;
        }
        r
    };
    let (ra, rb) = (ranks(&|p| p.0), ranks(&|p| p.1));
    let pairs: Vec<(f64, f64)> = ra.into_iter().zip(rb).collect();
    let n = pairs.len() as f64;
    let (ma, mb) = (
        pairs.iter().map(|p| p.0).sum::<f64>() / n,
        pairs.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (a, b) in pairs {
        sab += (a - ma) * (b - mb);
        saa += (a - ma).powi(2);
        sbb += (b - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

impl EvidenceReport {
    /// The table; `header` goes before it (what was calibrated, and how).
    pub fn markdown(&self, header: &str) -> String {
        let pm = |(m, h): (f64, f64)| {
            if h.is_finite() {
                format!("{m:.3} ± {h:.3}")
            } else {
                format!("{m:.3}")
            }
        };
        let mut o = format!("{} trials, {} passes; {header}", self.trials, self.passes);
        if self.ratio_median.is_finite() {
            o += &format!(
                "; median of its v̂/v at the end of a pass {:.3}; rank correlation of its and \
                 the slope's relative speed errors there {:.2}",
                self.ratio_median, self.error_correlation
            );
        }
        o += "\n\n| evidence | speed 5 s | 10 s | 20 s | end of pass | direction 5 s | 10 s | 20 s | end |\n\
              |---|---|---|---|---|---|---|---|---|\n";
        for (e, name) in self.rows.iter().enumerate() {
            o += &format!("| {name} |");
            for c in 0..self.checkpoints.len() {
                o += &format!(" {} |", pm(self.speed[e][c]));
            }
            for c in 0..self.checkpoints.len() {
                o += &format!(" {} |", pm(self.direction[e][c]));
            }
            o += "\n";
        }
        o
    }
}

#[cfg(test)]
mod tests {
    use super::said_class;

    #[test]
    fn a_flat_likelihood_says_no_class() {
        assert_eq!(said_class(&[(0.1f64 / 26.7).ln(); 5]), u8::MAX);
        assert_eq!(said_class(&[]), u8::MAX);
        assert_eq!(said_class(&[-3.0, -1.0, -1.0, -2.0]), 1);
        assert_eq!(said_class(&[-3.0, -4.0]), 0);
    }
}
