//! The wake's rise at a sensor, a per-pass evidence of speed that needs neither x̂ nor the far
//! sensor (issue 37, step 2).
//!
//! The jet's profile across its axis is close to a Gaussian (`wakeline_testbed::jet`; a
//! self-similar jet), so a sensor the axis sweeps over at speed v sees a pressure pulse
//! `A·exp(−v²(t − t₀)²/(2σ²))`, σ the profile's width at that distance. Its logarithm is a
//! parabola in time whose curvature `c = −v²/(2σ²)` does not depend on the pulse's height: not
//! on the sensor's gain, the drift's scale or the propeller's thrust, which bend an x̂ track's
//! slope. So `v = K·√(−c)` with K (σ·√2) calibrated per distance y on validation passes.
//!
//! Over the samples of the pass so far (from where the estimator's own pass began), each
//! channel is block-averaged and smoothed; its top (the contiguous blocks around its highest
//! point that stay above `floor` of it) is fitted with a parabola in log pressure, and the
//! channel whose top spans longest gives v̂. The rising half of a pulse is enough: a parabola's
//! curvature shows on either side of its vertex.
//!
//! Scored as an offline probe by [`crate::studies::evidence`], as the side-sensor lag is.

use serde::Serialize;
use wakeline_estimate::pass::PassConfig;

use crate::data::dataset::{Dataset, Series};
use crate::score::passes::Replay;
use crate::studies::evidence::{self, At, Evidence, EvidenceReport};

/// How the rise is measured.
#[derive(Debug, Clone, Serialize)]
pub struct RiseConfig {
    /// Block mean (one value per block), s.
    pub block_s: f64,
    /// Moving average over the blocks, s (shedding and turbulence out, the pulse kept).
    pub smooth_s: f64,
    /// The top of a pulse: the blocks above this fraction of its highest point.
    pub floor: f64,
    /// No curvature before the top spans this long, s.
    pub min_span_s: f64,
    /// Weight of a uniform outlier term in the class likelihood.
    pub outlier: f64,
}

impl Default for RiseConfig {
    fn default() -> Self {
        Self {
            block_s: 0.1,
            smooth_s: 1.0,
            floor: 0.3,
            min_span_s: 2.0,
            outlier: 0.1,
        }
    }
}

/// The curvature of log pressure over the top of channel `ch`'s pulse in samples `from..=to`,
/// 1/s² (negative), and how long that top spans, s; None where there is no clear top.
pub fn log_curvature(
    s: &Series,
    ch: usize,
    from: usize,
    to: usize,
    cfg: &RiseConfig,
) -> Option<(f64, f64)> {
    if ch >= s.channels {
        return None;
    }
    let bl = evidence::blocks(s, from, to, cfg.block_s, cfg.min_span_s)?;
    let bdt = bl.dt_s;
    let raw = evidence::block_means(s, ch, from, bl);
    let w = ((cfg.smooth_s / bdt).round() as usize).max(1);
    if raw.len() < w + 3 {
        return None;
    }
    let sm: Vec<f64> = raw
        .windows(w)
        .map(|x| x.iter().sum::<f64>() / w as f64)
        .collect();
    let (peak_i, peak) = sm
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    if !(peak > 0.0) {
        return None;
    }
    let low = cfg.floor * peak;
    let mut a = peak_i;
    while a > 0 && sm[a - 1] > low {
        a -= 1;
    }
    let mut b = peak_i;
    while b + 1 < sm.len() && sm[b + 1] > low {
        b += 1;
    }
    let top_span = (b - a) as f64 * bdt;
    if top_span < cfg.min_span_s {
        return None;
    }
    // Least squares of ln p = α + β·u + γ·u², u centred, over the top.
    let m = (b - a + 1) as f64;
    let u: Vec<f64> = (a..=b)
        .map(|k| (k as f64 - (a + b) as f64 / 2.0) * bdt)
        .collect();
    let y: Vec<f64> = (a..=b).map(|k| sm[k].ln()).collect();
    let mean = |v: &dyn Fn(usize) -> f64| (0..u.len()).map(v).sum::<f64>() / m;
    let (u2, u3, u4) = (
        mean(&|k| u[k].powi(2)),
        mean(&|k| u[k].powi(3)),
        mean(&|k| u[k].powi(4)),
    );
    let (ym, uy, u2y) = (
        mean(&|k| y[k]),
        mean(&|k| u[k] * y[k]),
        mean(&|k| u[k] * u[k] * y[k]),
    );
    // Normal equations in (α, β, γ) with Σu = 0 (u is centred).
    let det = u2 * (u4 - u2 * u2) - u3 * u3;
    if !(det.abs() > 1e-12) {
        return None;
    }
    let gamma = (u2 * (u2y - u2 * ym) - u3 * uy) / det;
    (gamma < 0.0).then_some((gamma, top_span))
}

/// The pass's rise so far: the curvature of the channel whose top spans longest.
fn rise_at(r: &Replay, ds: &Dataset, at: At, cfg: &RiseConfig) -> Option<f64> {
    let (from, to) = at.samples(r, ds)?;
    let s = &ds.series[r.series];
    (0..s.channels)
        .filter_map(|ch| log_curvature(s, ch, from, to, cfg))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(c, _)| c)
}

/// Calibrates K = v / √(−c) and its relative spread on validation replays of one distance y:
/// the end of each pass.
pub fn calibrate(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    cfg: &RiseConfig,
) -> Option<(f64, f64)> {
    evidence::calibrate(replays, ds, pcfg, &|r, at, v| {
        rise_at(r, ds, at, cfg).map(|c| v / (-c).sqrt())
    })
}

/// What the rise says at one checkpoint, with K and its spread from [`calibrate`].
pub fn evidence(
    r: &Replay,
    ds: &Dataset,
    at: At,
    cfg: &RiseConfig,
    (k, rel_sigma): (f64, f64),
) -> Option<Evidence> {
    let c = rise_at(r, ds, at, cfg)?;
    // The rise has no direction: the combination keeps the slope's, and alone it says class 0
    // (its direction row is not a figure of the rise).
    Some(Evidence::of_speed(
        ds,
        k * (-c).sqrt(),
        rel_sigma,
        cfg.outlier,
        0,
    ))
}

/// Scores the rise alone and with the slope on these replays.
pub fn score(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    cfg: &RiseConfig,
    k: (f64, f64),
) -> EvidenceReport {
    evidence::score(replays, ds, pcfg, "the wake's rise", &|r, at| {
        evidence(r, ds, at, cfg, k)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Gaussian pulse (σ 30 mm) swept over a sensor at 6.67 and 13.3 mm/s, with noise and two
    /// different heights: √(−c) is v / (σ√2) whatever the height, from the whole pulse and from
    /// its rising half alone.
    #[test]
    fn the_log_curvature_of_a_swept_pulse_gives_the_speed_whatever_its_height() {
        let mut rng = wakeline_rng::Rng::new(5);
        let sigma = 30.0;
        for (v, height) in [(6.67, 100.0), (13.3, 100.0), (13.3, 400.0)] {
            let n = 2000; // 40 s at 50 Hz
            let mut p = Vec::with_capacity(n);
            let mut device_s = Vec::with_capacity(n);
            for i in 0..n {
                let t = i as f64 * 0.02;
                let x = -150.0 + v * t;
                let u = x / sigma;
                p.push((height * (-u * u / 2.0).exp() + 0.5 * rng.normal()) as f32);
                device_s.push(t);
            }
            let s = Series::of_pressures(1, p, device_s);
            let want = v / (sigma * 2f64.sqrt());
            let whole = log_curvature(&s, 0, 0, n - 1, &RiseConfig::default()).expect("a top");
            assert!(
                ((-whole.0).sqrt() / want - 1.0).abs() < 0.06,
                "{v}: {whole:?}"
            );
            // Up to the peak only (x = 0 at t = 150 / v).
            let peak = (150.0 / v / 0.02) as usize;
            let half = log_curvature(&s, 0, 0, peak, &RiseConfig::default()).expect("a half");
            assert!(
                ((-half.0).sqrt() / want - 1.0).abs() < 0.15,
                "{v}: {half:?}"
            );
            // A flat signal has no top.
            let flat = Series {
                p: vec![1.0; n],
                ..s.clone()
            };
            assert!(log_curvature(&flat, 0, 0, n - 1, &RiseConfig::default()).is_none());
        }
    }
}
