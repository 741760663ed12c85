//! Scoring a model on recordings (CSV files described by a label file): every labelled window,
//! single-window and fused (each recording, or each held-out sweep, replayed through the live
//! chain), and the running per-pass estimates over the same stretches. Used by `csv` (on the
//! held-out part of a split) and by `eval --csv` (a model file on recordings it never saw).

use std::collections::BTreeSet;

use wakeline_estimate::{FusionConfig, PassConfig};
use wakeline_model::metrics::Metrics;
use wakeline_model::model::{ModelConfig, Net};

use crate::data::dataset::{Dataset, Norm, SplitKind, WindowRef};
use crate::score::passes::{self, PassReport};
use crate::score::windows::evaluate_fused;

/// What one model did on a set of recordings.
#[derive(Debug, Clone)]
pub struct Judged {
    pub single: Metrics,
    pub fused: Metrics,
    /// The running estimates over the same sweeps (a sweep is a pass; "speed" is the class).
    pub passes: PassReport,
    /// Recordings and sweeps scored.
    pub recordings: usize,
    pub sweeps: usize,
}

/// The model on `windows` of `ds`. `by_sweep`: the windows are held-out sweeps of recordings
/// that also trained (the fuser starts cold at each sweep); otherwise whole recordings.
pub fn judge<N: Net>(
    model: &N,
    ds: &Dataset,
    norm: &Norm,
    cfg: &ModelConfig,
    windows: &[WindowRef],
    by_sweep: bool,
    pass: &PassConfig,
    hop: usize,
) -> Judged {
    let kind = if by_sweep {
        SplitKind::RoundTrip
    } else {
        SplitKind::Random
    };
    let fcfg = FusionConfig::default();
    let e = evaluate_fused(model, ds, norm, cfg, kind, windows, &fcfg);
    let keep: BTreeSet<(u32, u32)> = windows
        .iter()
        .map(|w| (w.series, ds.label(*w).round_trip()))
        .collect();
    let series: BTreeSet<usize> = windows.iter().map(|w| w.series as usize).collect();
    let series: Vec<usize> = series.into_iter().collect();
    // Each recording replayed whole through the fuser and the per-pass stage; only the chosen
    // sweeps are scored.
    let mut reps = passes::replay(model, ds, norm, cfg, &series, hop);
    for r in &mut reps {
        for l in &mut r.label {
            if l.is_some_and(|l| !keep.contains(&(r.series as u32, l.round_trip()))) {
                *l = None;
            }
        }
    }
    Judged {
        single: e.single,
        fused: e.fused,
        passes: passes::score(&reps, ds, &fcfg, pass, hop),
        recordings: series.len(),
        sweeps: keep.len(),
    }
}

/// The per-pass stage for recordings whose classes are not speeds: no entry side (the time a
/// source needs to reach the centre is unknown).
pub fn recording_pass_config(base: &PassConfig) -> PassConfig {
    PassConfig {
        side_memory_s: 0.0,
        side_logodds: 0.0,
        ..base.clone()
    }
}
