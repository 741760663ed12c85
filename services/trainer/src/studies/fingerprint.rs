//! The fingerprint probe (issue 11, step 1): does a window's speed class come from the wake or
//! from the trial it was recorded in?
//!
//! A k-nearest-neighbour classifier over the quarter-window means of every channel (the slow
//! level of the pressures, which is where a trial's drift lives) is fit on the training round
//! trips of some trials and scored twice: on held-out round trips of the same trials, and on fresh
//! trials (other seeds). If the model input carries a per-trial fingerprint, the held-out round
//! trips score far above the fresh trials; if it carries only the wake, both score alike. No
//! network is involved, so the probe is cheap and says something about the input itself.

use serde::Serialize;

use crate::data::dataset::{Dataset, SplitKind, WindowRef};
use wakeline_model::metrics::mean_ci95;

/// Neighbours that vote.
pub const K: usize = 5;

#[derive(Debug, Clone, Serialize)]
pub struct ProbeResult {
    /// Windows fit and scored.
    pub train_windows: usize,
    /// Accuracy on the held-out round trips of the training trials: mean over those trials and
    /// the half-width of its 95 % interval.
    pub same_trials: (f64, f64),
    /// Accuracy per fresh trial: mean over trials and the half-width of its 95 % interval.
    pub fresh_trials: (f64, f64),
    pub fresh_trial_count: usize,
}

fn features(ds: &Dataset, w: WindowRef, out: &mut Vec<f32>) {
    let s = &ds.series[w.series as usize];
    let (c, sl) = (ds.channels, ds.sl);
    let start = w.end as usize + 1 - sl;
    let q = sl / 4;
    for k in 0..c {
        for part in 0..4 {
            let a = start + part * q;
            let b = if part == 3 { start + sl } else { a + q };
            let m: f32 = (a..b).map(|i| s.p[i * c + k]).sum::<f32>() / (b - a) as f32;
            out.push(m);
        }
    }
}

struct Knn {
    dim: usize,
    x: Vec<f32>,
    y: Vec<u8>,
    mean: Vec<f32>,
    std: Vec<f32>,
    classes: usize,
}

impl Knn {
    fn fit(ds: &Dataset, windows: &[WindowRef]) -> Self {
        let mut x = Vec::new();
        for &w in windows {
            features(ds, w, &mut x);
        }
        let dim = 4 * ds.channels;
        let n = windows.len().max(1);
        let mut mean = vec![0.0f32; dim];
        let mut std = vec![0.0f32; dim];
        for row in x.chunks(dim) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += v / n as f32;
            }
        }
        for row in x.chunks(dim) {
            for ((s, v), m) in std.iter_mut().zip(row).zip(&mean) {
                *s += (v - m).powi(2) / n as f32;
            }
        }
        std.iter_mut().for_each(|s| *s = s.sqrt().max(1e-3));
        for row in x.chunks_mut(dim) {
            for ((v, m), s) in row.iter_mut().zip(&mean).zip(&std) {
                *v = (*v - m) / s;
            }
        }
        Self {
            dim,
            x,
            y: windows.iter().map(|&w| ds.label(w).speed).collect(),
            mean,
            std,
            classes: ds.spec.speed_classes_mm_min.len(),
        }
    }

    fn predict(&self, f: &[f32]) -> u8 {
        let q: Vec<f32> = f
            .iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((v, m), s)| (v - m) / s)
            .collect();
        let mut best: Vec<(f32, u8)> = Vec::with_capacity(K + 1);
        for (row, &y) in self.x.chunks(self.dim).zip(&self.y) {
            let d: f32 = row.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum();
            if best.len() < K || d < best[best.len() - 1].0 {
                let at = best.partition_point(|b| b.0 <= d);
                best.insert(at, (d, y));
                best.truncate(K);
            }
        }
        let mut votes = vec![0usize; self.classes];
        for (_, y) in &best {
            votes[*y as usize] += 1;
        }
        (0..self.classes).max_by_key(|&c| votes[c]).unwrap_or(0) as u8
    }

    /// Accuracy per series over these windows.
    fn score(&self, ds: &Dataset, windows: &[WindowRef]) -> Vec<f64> {
        let mut per = std::collections::BTreeMap::<u32, (usize, usize)>::new();
        let mut f = Vec::with_capacity(self.dim);
        for &w in windows {
            f.clear();
            features(ds, w, &mut f);
            let e = per.entry(w.series).or_default();
            e.0 += usize::from(self.predict(&f) == ds.label(w).speed);
            e.1 += 1;
        }
        per.values().map(|&(ok, n)| ok as f64 / n as f64).collect()
    }
}

/// Fits on the training round trips of `train` (round-trip split, `seed`) and scores the held-out
/// round trips and every window of `fresh`, both at `stride`.
pub fn probe(
    train: &Dataset,
    fresh: &Dataset,
    stride: usize,
    seed: u64,
) -> Result<ProbeResult, crate::data::dataset::DatasetError> {
    let split = train.split(SplitKind::RoundTrip, stride, stride, seed)?;
    let knn = Knn::fit(train, &split.train);
    let same = knn.score(train, &split.test);
    let fresh_acc = knn.score(fresh, &fresh.windows(stride));
    Ok(ProbeResult {
        train_windows: split.train.len(),
        same_trials: mean_ci95(&same),
        fresh_trials: mean_ci95(&fresh_acc),
        fresh_trial_count: fresh_acc.len(),
    })
}
