//! Scoring a model on held-out windows, single-window and fused side by side. The fused figures
//! replay the held-out stretches of each trial window by window (every sample, as the live
//! service sees them), with the fuser starting cold at the beginning of each stretch.

use std::collections::{BTreeMap, HashSet};

use serde::{Deserialize, Serialize};

use crate::data::dataset::{Dataset, Label, Norm, SplitKind, WindowRef};
use crate::fit::train::predict_windows;
use crate::score::passes::{scorer_track, Replay};
use wakeline_estimate::{FusionConfig, PassConfig};
use wakeline_model::metrics::{Metrics, Scored};
use wakeline_model::model::{ModelConfig, Net};

/// Samples replayed before the first scored window of a stretch (the fuser warms up on them).
pub const LEAD_IN: usize = 150;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Evaluation {
    pub single: Metrics,
    pub fused: Metrics,
    pub restarts: u64,
    /// Every 10th scored window: (x, single-window x̂, fused x̂), normalised (for x̂-vs-x plots).
    #[serde(default)]
    pub samples: Vec<[f32; 3]>,
}

pub fn evaluate_fused<N: Net>(
    model: &N,
    ds: &Dataset,
    norm: &Norm,
    cfg: &ModelConfig,
    kind: SplitKind,
    scored: &[WindowRef],
    fcfg: &FusionConfig,
) -> Evaluation {
    // Stretches to replay: each held-out round trip (honest split) or each trial (random split).
    let mut stretches: BTreeMap<(u32, u32), (usize, usize)> = BTreeMap::new();
    for w in scored {
        let key = match kind {
            SplitKind::RoundTrip | SplitKind::TrainVal => (w.series, ds.label(*w).round_trip()),
            SplitKind::Random | SplitKind::Trial => (w.series, 0),
        };
        let e = w.end as usize;
        let r = stretches.entry(key).or_insert((e, e));
        r.0 = r.0.min(e);
        r.1 = r.1.max(e);
    }
    let wanted: HashSet<WindowRef> = scored.iter().copied().collect();
    let (mut single, mut fused) = (Vec::new(), Vec::new());
    let mut restarts = 0;
    let mut samples = Vec::new();
    for (&(si, _), &(a, b)) in &stretches {
        let s = &ds.series[si as usize];
        let start = a.saturating_sub(LEAD_IN).max(ds.sl - 1);
        let windows: Vec<WindowRef> = (start..=b)
            .map(|end| WindowRef {
                series: si,
                end: end as u32,
            })
            .collect();
        let ok: Vec<WindowRef> = windows
            .iter()
            .copied()
            .filter(|w| s.window_ok(w.end as usize, ds.sl))
            .collect();
        let replay = Replay::of_windows(
            ds,
            si as usize,
            &ok,
            predict_windows(model, ds, norm, &ok, cfg),
        );
        // Every window of the stretch, through the live chain. Only the fused estimate is scored
        // here (the per-pass figures are `passes`'), so the pass stage's settings do not matter.
        let mut track = scorer_track(ds, fcfg, &PassConfig::default(), 1);
        let steps: Vec<_> = replay.steps(&mut track).collect();
        for ((w, p), step) in ok.iter().zip(&replay.pred).zip(&steps) {
            let f = &step.fused;
            if wanted.contains(w) {
                let label: Label = ds.label(*w);
                single.push((
                    Scored::from_probs(p.x_norm, &p.speed_probs, &p.direction_probs),
                    label,
                ));
                fused.push((
                    Scored::from_probs(f.x_norm, &f.speed_probs, &f.direction_probs),
                    label,
                ));
                if single.len() % 10 == 1 {
                    samples.push([label.x_norm, p.x_norm, f.x_norm]);
                }
            }
        }
        restarts += track.fuser().restarts;
    }
    let (ns, nd) = (cfg.speed_classes, cfg.direction_classes);
    Evaluation {
        single: Metrics::compute(&single, ns, nd),
        fused: Metrics::compute(&fused, ns, nd),
        restarts,
        samples,
    }
}

/// A model file's network scored on every `stride`-th labelled window of `ds`, single-window and
/// fused, each trial one stretch (what `eval` and `figures` print).
pub fn evaluate_model(
    m: &wakeline_model::modelfile::LoadedModel,
    ds: &Dataset,
    stride: usize,
    fcfg: &FusionConfig,
) -> Evaluation {
    let windows = ds.windows(stride);
    evaluate_fused(
        &m.net,
        ds,
        &m.norm,
        m.cfg(),
        SplitKind::Random,
        &windows,
        fcfg,
    )
}

/// x̂ on one closed-loop column trial: every labelled window, the trial one stretch.
#[derive(Debug, Clone)]
pub struct ColumnScore {
    pub origin: String,
    pub windows: usize,
    pub single_rmse_mm: f64,
    pub fused_rmse_mm: f64,
    /// Mean of fused x̂ − x over every 10th window, mm: the part of the error a link keeps.
    pub fused_bias_mm: f64,
    /// (x, fused x̂) of those windows about their trial's means, mm (for a fit over trials:
    /// [`gain_and_noise`]).
    pub centred_mm: Vec<(f64, f64)>,
}

/// The least-squares slope of fused x̂ on x over every trial's windows about its own means, and
/// the scatter about that line referred to x (the residual RMS over the slope), mm. A slope
/// below 1 is x̂ shrinking the offset towards 0: a lower RMSE where the offsets are small (a
/// column's), and less signal for the loop; the scatter is the noise a controller that knew
/// the slope would still see.
pub fn gain_and_noise(scores: &[ColumnScore]) -> (f64, f64) {
    let pairs = scores.iter().flat_map(|c| c.centred_mm.iter());
    let (mut sxy, mut sxx, mut n) = (0.0, 0.0, 0usize);
    for &(x, y) in pairs.clone() {
        sxy += x * y;
        sxx += x * x;
        n += 1;
    }
    let gain = sxy / sxx;
    let resid: f64 = pairs.map(|&(x, y)| (y - gain * x).powi(2)).sum();
    (gain, (resid / n.max(1) as f64).sqrt() / gain)
}

/// Each column series of `ds` (`Dataset::columns_for_model`) scored on x̂ alone (a column's
/// windows have no speed or direction label), single-window and through the live chain.
pub fn column_scores<N: Net>(
    model: &N,
    ds: &Dataset,
    norm: &Norm,
    cfg: &ModelConfig,
    fcfg: &FusionConfig,
) -> Vec<ColumnScore> {
    let clip = f64::from(ds.spec.x_clip_mm);
    let mut by_series: BTreeMap<usize, Vec<WindowRef>> = BTreeMap::new();
    for w in ds.windows(1) {
        if ds.series[w.series as usize].column {
            by_series.entry(w.series as usize).or_default().push(w);
        }
    }
    (0..ds.series.len())
        .filter(|&si| ds.series[si].column)
        .map(|si| {
            let ws = by_series.remove(&si).unwrap_or_default();
            let e = evaluate_fused(model, ds, norm, cfg, SplitKind::Trial, &ws, fcfg);
            let n = e.samples.len().max(1) as f64;
            let mean = |k: usize| e.samples.iter().map(|s| f64::from(s[k])).sum::<f64>() / n;
            let (mx, my) = (mean(0), mean(2));
            let centred_mm = e
                .samples
                .iter()
                .map(|s| ((f64::from(s[0]) - mx) * clip, (f64::from(s[2]) - my) * clip))
                .collect();
            ColumnScore {
                origin: ds.series[si].origin.clone(),
                windows: ws.len(),
                single_rmse_mm: e.single.rmse * clip,
                fused_rmse_mm: e.fused.rmse * clip,
                fused_bias_mm: (my - mx) * clip,
                centred_mm,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(pairs: Vec<(f64, f64)>) -> ColumnScore {
        ColumnScore {
            origin: "t".into(),
            windows: pairs.len(),
            single_rmse_mm: 0.0,
            fused_rmse_mm: 0.0,
            fused_bias_mm: 0.0,
            centred_mm: pairs,
        }
    }

    /// x̂ = 0.5·x ± 1 mm over two trials: the slope is 0.5 and the scatter referred to x 2 mm;
    /// an x̂ that copies x has gain 1 and no noise.
    #[test]
    fn the_gain_is_the_slope_and_the_noise_is_referred_to_x() {
        let pairs = |sign: f64| -> Vec<(f64, f64)> {
            (-10..=10)
                .map(|i| {
                    let x = f64::from(i);
                    (x, 0.5 * x + sign * if i % 2 == 0 { 1.0 } else { -1.0 })
                })
                .collect()
        };
        let (g, n) = gain_and_noise(&[score(pairs(1.0)), score(pairs(-1.0))]);
        assert!((g - 0.5).abs() < 1e-9, "{g}");
        assert!((n - 2.0).abs() < 1e-9, "{n}");
        let exact: Vec<(f64, f64)> = (-5..=5).map(|i| (f64::from(i), f64::from(i))).collect();
        assert_eq!(gain_and_noise(&[score(exact)]), (1.0, 0.0));
    }
}
