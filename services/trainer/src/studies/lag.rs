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
//! Scored as an offline probe by [`crate::studies::evidence`]: alone and multiplied into the slope's
//! class probabilities.

use serde::Serialize;
use wakeline_estimate::pass::PassConfig;

use crate::data::dataset::{Dataset, Series};
use crate::score::passes::Replay;
use crate::studies::evidence::{self, At, Evidence, EvidenceReport};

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
    if cfg.left >= s.channels || cfg.right >= s.channels {
        return None;
    }
    let bl = evidence::blocks(s, from, to, cfg.block_s, cfg.min_span_s)?;
    let (bdt, blocks, span) = (bl.dt_s, bl.n, bl.span_s);
    let smooth = |v: Vec<f64>| -> Vec<f64> {
        let h = ((cfg.smooth_s / bdt) / 2.0).round() as usize;
        (0..v.len())
            .map(|i| {
                let (a, b) = (i.saturating_sub(h), (i + h).min(v.len() - 1));
                v[a..=b].iter().sum::<f64>() / (b - a + 1) as f64
            })
            .collect()
    };
    let (l, r) = (
        smooth(evidence::block_means(s, cfg.left, from, bl)),
        smooth(evidence::block_means(s, cfg.right, from, bl)),
    );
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

/// The lag at one checkpoint: from the estimator's pass start to the window's last sample.
fn lag_at(r: &Replay, ds: &Dataset, at: At, cfg: &LagConfig) -> Option<f64> {
    let (from, to) = at.samples(r, ds)?;
    side_lag(&ds.series[r.series], from, to, cfg)
}

/// Calibrates K and the relative spread on validation replays: the end of each pass.
pub fn calibrate(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    cfg: &LagConfig,
) -> (f64, f64) {
    evidence::calibrate(replays, ds, pcfg, &|r, at, v| {
        lag_at(r, ds, at, cfg).map(|lag| v * lag.abs())
    })
    .unwrap_or((58.4, 0.2))
}

/// What the lag says at one checkpoint, with K and its spread from [`calibrate`]: a Gaussian
/// class likelihood around v̂ = K / |lag|, mixed with a uniform outlier term.
pub fn evidence(
    r: &Replay,
    ds: &Dataset,
    at: At,
    cfg: &LagConfig,
    (k_mm, rel_sigma): (f64, f64),
) -> Option<Evidence> {
    let l = lag_at(r, ds, at, cfg)?;
    let dir = if l > 0.0 { 0 } else { 1 };
    Some(Evidence::of_speed(
        ds,
        k_mm / l.abs(),
        rel_sigma,
        cfg.outlier,
        dir,
    ))
}

/// Scores the lag alone and with the slope on these replays.
pub fn score(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    cfg: &LagConfig,
    k: (f64, f64),
) -> EvidenceReport {
    evidence::score(replays, ds, pcfg, "side-sensor lag", &|r, at| {
        evidence(r, ds, at, cfg, k)
    })
}

/// The report's header: K and its spread.
pub fn header((k_mm, rel_sigma): (f64, f64)) -> String {
    format!(
        "K = {k_mm:.1} mm (v·|lag|, median over the validation passes), relative spread \
         {rel_sigma:.3}"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Gaussian pulse swept over two sensors 56.6 mm apart at 10 mm/s, with noise: the lag is
    /// 5.66 s, positive towards +x and negative the other way.
    #[test]
    fn the_lag_of_a_swept_pulse_is_the_separation_over_the_speed() {
        let mut rng = wakeline_rng::Rng::new(3);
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
            let s = Series::of_pressures(3, p, device_s);
            let lag = side_lag(&s, 0, n - 1, &LagConfig::default()).expect("a lag");
            assert!((lag - sign * 5.66).abs() < 0.3, "{sign}: {lag}");
            // Too short a span gives none.
            assert!(side_lag(&s, 0, 100, &LagConfig::default()).is_none());
        }
    }
}
