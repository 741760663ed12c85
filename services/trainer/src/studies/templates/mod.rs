//! Pressure templates (issue 11's third per-pass evidence): built from calibration trials, their
//! scale calibrated on tuning trials, scored by [`crate::studies::evidence`] on fresh trials, alone and
//! multiplied into the slope's class probabilities. The matching itself is
//! [`bank`].
//!
//! A template is the mean of the input stage's pressure (re-baselined, as the network sees it)
//! per 5 mm bin of the laser's x, per direction of motion (from the laser: x over ±0.5 s), over
//! the span of each trial from its first to its last labelled sample (the propeller running).

pub mod bank;

use bank::{blocks, TemplateBuilder, TemplateFit, Templates};

use crate::data::dataset::Dataset;
use crate::score::passes::Replay;
use crate::studies::evidence::{
    self, all_checkpoints, checkpoints, At, Evidence, EvidenceReport, SameWindow,
};
use wakeline_estimate::pass::PassConfig;

/// How the templates are binned and matched.
#[derive(Debug, Clone)]
pub struct TemplateConfig {
    pub bin_mm: f64,
    pub block_s: f64,
    pub t0_step_s: f64,
}

impl Default for TemplateConfig {
    fn default() -> Self {
        Self {
            bin_mm: 5.0,
            block_s: 0.2,
            t0_step_s: 0.2,
        }
    }
}

/// Builds the templates from every series of `ds` (scale 1: see [`calibrate_scale`]).
pub fn build(ds: &Dataset, cfg: &TemplateConfig) -> Result<Templates, String> {
    let lim = f64::from(ds.spec.x_clip_mm).max(175.0);
    // The guide's ends: the farthest laser x of the data, whole bins either side.
    let far = ds
        .series
        .iter()
        .flat_map(|s| s.x_mm.iter())
        .filter(|x| x.is_finite())
        .fold(lim as f32, |a, &x| a.max(x.abs()));
    let bins = (2.0 * f64::from(far) / cfg.bin_mm).ceil() as usize + 2;
    let x_min = -(bins as f64) * cfg.bin_mm / 2.0;
    let mut b = TemplateBuilder::new(
        x_min,
        cfg.bin_mm,
        bins,
        ds.series.first().map_or(3, |s| s.channels),
    );
    for s in &ds.series {
        let labelled: Vec<usize> = (0..s.len()).filter(|&i| s.labels[i].is_some()).collect();
        let (Some(&first), Some(&last)) = (labelled.first(), labelled.last()) else {
            continue;
        };
        let c = s.channels;
        for i in first..=last {
            let x = f64::from(s.x_mm[i]);
            // Direction from the laser over ±0.5 s (standing: both).
            let near = |dt: f64| {
                let t = s.device_s[i] + dt;
                let j = s.device_s.partition_point(|&u| u < t).min(s.len() - 1);
                f64::from(s.x_mm[j])
            };
            let dx = near(0.5) - near(-0.5);
            let dir = if !dx.is_finite() {
                continue;
            } else if dx > 2.0 {
                Some(0)
            } else if dx < -2.0 {
                Some(1)
            } else {
                None
            };
            b.add(f64::from(s.y_mm), dir, x, &s.p[i * c..(i + 1) * c]);
        }
    }
    b.finish(cfg.block_s, cfg.t0_step_s, f64::from(far), 1.0)
}

/// The match at one checkpoint: the estimator's pass so far, as block means.
pub fn fit_at(r: &Replay, ds: &Dataset, at: At, tm: &Templates) -> Option<TemplateFit> {
    let (from, to) = at.samples(r, ds)?;
    let s = &ds.series[r.series];
    let c = s.channels;
    let (bt, bp) = blocks(
        &s.device_s[from..=to],
        &s.p[from * c..(to + 1) * c],
        c,
        tm.block_s,
    );
    tm.fit(&bt, &bp, &evidence::class_speeds_mm_s(ds))
}

/// The scale (log-likelihood per Pa² of residual at one block) and its span power that
/// minimise the mean cross-entropy of the true class over every checkpoint of these replays,
/// searched over 10⁻⁶…10 in tenths of a decade and powers 0…1 in quarters; with the number of
/// checkpoints it saw.
pub fn calibrate_scale(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    tm: &Templates,
) -> (f64, f64, usize) {
    let mut fits: Vec<(TemplateFit, u8)> = Vec::new();
    for r in replays {
        for (t, _) in checkpoints(r, ds, pcfg, &all_checkpoints()) {
            // Checkpoints past a pass's end share its last window: one match, counted at each.
            let mut same = SameWindow::new();
            for at in t.at.iter().flatten() {
                if let Some(f) = same.get(at.i, || fit_at(r, ds, *at, tm)) {
                    fits.push((f, t.speed));
                }
            }
        }
    }
    let ce = |(scale, power): (f64, f64)| -> f64 {
        fits.iter()
            .map(|(f, k)| {
                let ll = f.speed_loglik(f.scale(scale, power));
                let m = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let z = ll.iter().map(|v| (v - m).exp()).sum::<f64>().ln() + m;
                z - ll[*k as usize]
            })
            .sum::<f64>()
            / fits.len().max(1) as f64
    };
    // Each candidate's cross-entropy once (the first of equal ones wins, as `min_by` keeps it).
    let best = (0..=4)
        .flat_map(|p| {
            (-60..=40).map(move |e| (10f64.powf(f64::from(e) / 10.0), f64::from(p) / 4.0))
        })
        .map(|cand| (ce(cand), cand))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map_or((1e-4, 0.0), |(_, cand)| cand);
    (best.0, best.1, fits.len())
}

/// What the templates say at one checkpoint.
pub fn evidence(r: &Replay, ds: &Dataset, at: At, tm: &Templates) -> Option<Evidence> {
    let f = fit_at(r, ds, at, tm)?;
    let scale = f.scale(tm.scale, tm.span_power);
    let lo = f.direction_logodds(scale);
    Some(Evidence {
        speed_ll: f.speed_loglik(scale),
        dir: u8::from(lo < 0.0),
        dir_logodds: Some(lo),
        v_mm_s: None,
    })
}

/// Scores the templates alone and with the slope on these replays.
pub fn score(
    replays: &[Replay],
    ds: &Dataset,
    pcfg: &PassConfig,
    tm: &Templates,
) -> EvidenceReport {
    evidence::score(replays, ds, pcfg, "pressure templates", &|r, at| {
        evidence(r, ds, at, tm)
    })
}
