//! The side-sensor lag, a second per-pass evidence of speed and direction (issue 11), scored
//! alone and combined with the x̂ track's slope.
//!
//! The two side sensors sit at ±r·sin 45° = ±28.3 mm across the cylinder. A leader running at
//! v sweeps its jet over one and then the other, so the far sensor's pressure is the near one's
//! delayed by about their separation over v (the outside analysis measured 58.4 mm / v),
//! whatever the drift or the network does. Over the samples of a pass so far (from where the
//! estimator's own pass began, never from the labels), the lag is the delay that maximises the
//! correlation of the two smoothed side channels; its sign is the direction, and v = K / |lag|
//! with K calibrated on validation trials (the median over their passes of v·|lag|, and the
//! relative spread around it).
//!
//! This is an offline probe over replays, as `passes` scores the running estimates: it reports
//! the lag's accuracy alone and multiplied into the slope's class probabilities, so that the
//! combination can be chosen (or not) on validation trials before it goes into the estimator.

use std::collections::BTreeMap;

use serde::Serialize;
use wakeline_model::fusion::FusionConfig;
use wakeline_model::metrics::argmax;
use wakeline_model::pass::PassConfig;
use wakeline_schema::PassEstimate;

use crate::dataset::{Dataset, Series};
use crate::passes::{ci_rows, walk, Replay, CHECKPOINTS};

/// How the lag is measured.
#[derive(Debug, Clone, Serialize)]
pub struct LagConfig {
    /// Channels of the two side sensors, in the order of increasing lateral position.
    pub left: usize,
    pub right: usize,
    /// Block mean (the series is decimated to one value per block), s.
    pub block_s: f64,
    /// Moving average over the blocks, s (the shedding and turbulence out, the sweep kept).
    pub smooth_s: f64,
    /// Lags searched, ±s (the slowest class crosses 57 mm in 8.5 s).
    pub max_lag_s: f64,
    /// No lag before the pass's samples span this long, s.
    pub min_span_s: f64,
    /// Nor before they span this many times the lag found (the jet has swept both sensors
    /// and beyond: an early peak is often a fluke).
    pub min_span_lags: f64,
    /// Weight of a uniform outlier term in the lag's class likelihood (a wrong peak must not
    /// overrule the slope).
    pub outlier: f64,
}

impl Default for LagConfig {
    fn default() -> Self {
        Self {
            left: 0,
            right: 2,
            block_s: 0.1,
            smooth_s: 1.0,
            max_lag_s: 14.0,
            min_span_s: 4.0,
            min_span_lags: 2.0,
            outlier: 0.1,
        }
    }
}

/// The right sensor's delay behind the left one over samples `from..=to` of a series, s
/// (positive: the jet swept towards +x), where the correlation has a clear peak.
pub fn side_lag(s: &Series, from: usize, to: usize, cfg: &LagConfig) -> Option<f64> {
    let c = s.channels;
    if cfg.left >= c || cfg.right >= c || to <= from || to >= s.len() {
        return None;
    }
    let span = s.device_s[to] - s.device_s[from];
    if !(span >= cfg.min_span_s) {
        return None;
    }
    let n = to - from + 1;
    let dt = span / (n - 1) as f64;
    let per = ((cfg.block_s / dt).round() as usize).max(1);
    let blocks = n / per;
    let block = |ch: usize| -> Vec<f64> {
        (0..blocks)
            .map(|b| {
                let a = from + b * per;
                (a..a + per)
                    .map(|i| f64::from(s.p[i * c + ch]))
                    .sum::<f64>()
                    / per as f64
            })
            .collect()
    };
    let smooth = |v: Vec<f64>| -> Vec<f64> {
        let h = ((cfg.smooth_s / (per as f64 * dt)) / 2.0).round() as usize;
        (0..v.len())
            .map(|i| {
                let (a, b) = (i.saturating_sub(h), (i + h).min(v.len() - 1));
                v[a..=b].iter().sum::<f64>() / (b - a + 1) as f64
            })
            .collect()
    };
    let (l, r) = (smooth(block(cfg.left)), smooth(block(cfg.right)));
    let bdt = per as f64 * dt;
    let max_k = ((cfg.max_lag_s / bdt).round() as usize).min(blocks / 2);
    let corr = |k: isize| -> Option<f64> {
        // corr(l[i], r[i + k]) over the overlap.
        let (a0, b0) = if k >= 0 {
            (0, k as usize)
        } else {
            ((-k) as usize, 0)
        };
        let m = blocks.checked_sub(k.unsigned_abs())?;
        if m < 8 {
            return None;
        }
        let (x, y) = (&l[a0..a0 + m], &r[b0..b0 + m]);
        let (mx, my) = (
            x.iter().sum::<f64>() / m as f64,
            y.iter().sum::<f64>() / m as f64,
        );
        let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
        for (p, q) in x.iter().zip(y) {
            sxy += (p - mx) * (q - my);
            sxx += (p - mx).powi(2);
            syy += (q - my).powi(2);
        }
        (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
    };
    let mut best: Option<(isize, f64)> = None;
    for k in -(max_k as isize)..=(max_k as isize) {
        if k == 0 {
            continue;
        }
        if let Some(v) = corr(k) {
            if best.is_none_or(|b| v > b.1) {
                best = Some((k, v));
            }
        }
    }
    let (k, v) = best?;
    let lag = k as f64 * bdt;
    // A peak at the search's edge is no peak.
    (v > 0.0 && k.unsigned_abs() < max_k && span >= cfg.min_span_lags * lag.abs()).then_some(lag)
}

/// What was said about one true pass at one checkpoint.
#[derive(Debug, Clone, Copy)]
struct At {
    /// Window index in the replay.
    i: usize,
    /// When the estimator's pass began, s (None: it has not counted this pass yet).
    begin: Option<f64>,
}

/// One true pass: its classes and what was said at each checkpoint and at its end.
#[derive(Debug, Clone)]
struct Truth {
    speed: u8,
    dir: u8,
    enter: f64,
    at: Vec<Option<At>>,
}

/// The lag's accuracy, alone and with the slope, over a set of trials.
#[derive(Debug, Clone, Serialize)]
pub struct LagReport {
    pub trials: usize,
    pub passes: usize,
    /// K = v·|lag| (mm) and the relative spread of K / |lag| around v, from validation trials.
    pub k_mm: f64,
    pub rel_sigma: f64,
    pub checkpoints: Vec<f64>,
    /// `[evidence][checkpoint]` → speed accuracy, mean and 95 % half-width over trials.
    pub speed: Vec<Vec<(f64, f64)>>,
    pub direction: Vec<Vec<(f64, f64)>>,
    /// Median of the lag's v̂ / v (v̂ = K / |lag|) at the end of each pass, and the rank
    /// correlation over passes of the lag's and the slope's relative speed errors there.
    pub ratio_median: f64,
    pub error_correlation: f64,
}

pub const EVIDENCE: [&str; 3] = [
    "side-sensor lag",
    "x̂ slope (the per-pass stage)",
    "slope × lag",
];

/// Replays the per-pass stage over a trial and notes, for each true pass, the last window at
/// each checkpoint (and at its end) with when the estimator's pass began, and the per-pass
/// estimate there.
fn checkpoints(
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

/// The lag at one checkpoint: from the estimator's pass start to the window's last sample.
fn lag_at(r: &Replay, ds: &Dataset, at: At, cfg: &LagConfig) -> Option<f64> {
    let s = &ds.series[r.series];
    let begin = at.begin?;
    let to = r.end[at.i];
    let from = s.device_s[..=to].partition_point(|&t| t < begin);
    side_lag(s, from, to, cfg)
}

/// Calibrates K and the relative spread on validation replays: the end of each pass.
pub fn calibrate(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    cfg: &LagConfig,
) -> (f64, f64) {
    let mut k = Vec::new();
    for r in replays {
        for (t, _) in checkpoints(r, ds, pcfg, &[f64::INFINITY]) {
            let v = f64::from(ds.spec.speed_classes_mm_min[t.speed as usize]) / 60.0;
            if let Some(lag) = t.at[0].and_then(|a| lag_at(r, ds, a, cfg)) {
                k.push(v * lag.abs());
            }
        }
    }
    if k.len() < 4 {
        return (58.4, 0.2);
    }
    k.sort_by(f64::total_cmp);
    let km = k[k.len() / 2];
    let mut dev: Vec<f64> = k.iter().map(|x| (x / km - 1.0).abs()).collect();
    dev.sort_by(f64::total_cmp);
    (km, (1.4826 * dev[dev.len() / 2]).max(0.02))
}

/// Scores the lag alone and with the slope on these replays, with K and its spread from
/// [`calibrate`].
pub fn score(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    cfg: &LagConfig,
    (k_mm, rel_sigma): (f64, f64),
) -> LagReport {
    let speeds: Vec<f64> = ds
        .spec
        .speed_classes_mm_min
        .iter()
        .map(|&v| f64::from(v) / 60.0)
        .collect();
    let mut cps = CHECKPOINTS.to_vec();
    cps.push(f64::INFINITY);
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
            for c in 0..cps.len() {
                let Some(at) = t.at[c] else { continue };
                let ps = &states[c];
                let stale = at.begin.is_none();
                let lag = lag_at(r, ds, at, cfg);
                // The lag's class log-likelihoods (Gaussian around each class in speed).
                let lag_ll: Option<Vec<f64>> = lag.map(|l| {
                    let v = k_mm / l.abs();
                    // Normal around each class, mixed with a uniform over 0–2 × the fastest.
                    let top = 2.0 * speeds.iter().copied().fold(0.0, f64::max);
                    speeds
                        .iter()
                        .map(|&vk| {
                            let sd = rel_sigma * vk;
                            let n = (-(v - vk).powi(2) / (2.0 * sd * sd)).exp()
                                / (sd * (2.0 * std::f64::consts::PI).sqrt());
                            ((1.0 - cfg.outlier) * n + cfg.outlier / top).ln()
                        })
                        .collect()
                });
                let lag_said = (
                    lag_ll.as_ref().map_or(u8::MAX, |ll| argmax_f64(ll) as u8),
                    lag.map_or(u8::MAX, |l| if l > 0.0 { 0 } else { 1 }),
                );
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
                            s + lag_ll.as_ref().map_or(0.0, |l| l[k])
                        })
                        .collect();
                    let any = has_speed || lag_ll.is_some();
                    (
                        if any { argmax_f64(&ll) as u8 } else { u8::MAX },
                        slope_said.1,
                    )
                };
                for (e, said) in [lag_said, slope_said, both].iter().enumerate() {
                    ok_s[e][c].0 += usize::from(said.0 == t.speed);
                    ok_s[e][c].1 += 1;
                    ok_d[e][c].0 += usize::from(said.1 == t.dir);
                    ok_d[e][c].1 += 1;
                }
                if c == cps.len() - 1 {
                    let v = speeds[t.speed as usize];
                    if let Some(l) = lag {
                        ratios.push(k_mm / l.abs() / v);
                        if has_speed && ps.speed_mm_min > 0.0 {
                            errs.push((
                                k_mm / l.abs() / v - 1.0,
                                f64::from(ps.speed_mm_min) / 60.0 / v - 1.0,
                            ));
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
    LagReport {
        trials: replays.len(),
        passes,
        k_mm,
        rel_sigma,
        checkpoints: cps,
        speed: ci_rows(&per_trial_speed),
        direction: ci_rows(&per_trial_dir),
        ratio_median: ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN),
        error_correlation: correlation(&errs),
    }
}

fn argmax_f64(v: &[f64]) -> usize {
    (0..v.len())
        .max_by(|&a, &b| v[a].total_cmp(&v[b]))
        .unwrap_or(0)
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

impl LagReport {
    pub fn markdown(&self) -> String {
        let pm = |(m, h): (f64, f64)| {
            if h.is_finite() {
                format!("{m:.3} ± {h:.3}")
            } else {
                format!("{m:.3}")
            }
        };
        let mut o = format!(
            "{} trials, {} passes; K = {:.1} mm (v·|lag|, median over the validation passes), \
             relative spread {:.3}; median of the lag's v̂/v at the end of a pass {:.3}; \
             rank correlation of the lag's and the slope's relative speed errors there {:.2}\n\n\
             | evidence | speed 5 s | 10 s | 20 s | end of pass | direction 5 s | 10 s | 20 s | end |\n\
             |---|---|---|---|---|---|---|---|---|\n",
            self.trials, self.passes, self.k_mm, self.rel_sigma, self.ratio_median, self.error_correlation
        );
        for (e, name) in EVIDENCE.iter().enumerate() {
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
    use super::*;

    /// A Gaussian pulse swept over two sensors 56.6 mm apart at 10 mm/s, with noise: the lag is
    /// 5.66 s, positive towards +x and negative the other way.
    #[test]
    fn the_lag_of_a_swept_pulse_is_the_separation_over_the_speed() {
        let mut rng = wakeline_testbed::rng::Rng::new(3);
        for sign in [1.0, -1.0] {
            let n = 1500; // 30 s at 50 Hz
            let mut p = Vec::with_capacity(n * 3);
            let mut device_s = Vec::with_capacity(n);
            for i in 0..n {
                let t = i as f64 * 0.02;
                let x = sign * (-150.0 + 10.0 * t);
                for pos in [-28.3, 0.0, 28.3] {
                    let u = (x - pos) / 30.0;
                    p.push((100.0 * (-u * u).exp() + 5.0 * rng.normal()) as f32);
                }
                device_s.push(t);
            }
            let s = Series {
                origin: "test".into(),
                channels: 3,
                p,
                x_mm: vec![0.0; n],
                seq: (0..n as u64).collect(),
                epoch: vec![0; n],
                host_ns: vec![0; n],
                device_s,
                run_start: vec![0; n],
                labels: vec![None; n],
                wake: vec![true; n],
                speed_mm_min: 600.0,
                y_mm: 250.0,
            };
            let lag = side_lag(&s, 0, n - 1, &LagConfig::default()).expect("a lag");
            assert!((lag - sign * 5.66).abs() < 0.3, "{sign}: {lag}");
            // Too short a span gives none.
            assert!(side_lag(&s, 0, 100, &LagConfig::default()).is_none());
        }
    }
}
