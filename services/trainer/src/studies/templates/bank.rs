//! Templates of mean pressure against the leader's lateral position, a per-pass evidence of
//! speed and direction that does not go through the network (issue 11).
//!
//! Within a pass the leader runs at constant speed, so the pressure each sensor sees is its
//! template, the mean pressure against x measured on calibration trials, played at that speed:
//! p_k(t) ≈ T_k(x(t)) with x(t) = ±v·(t − t0). Matching the pass's samples so far against every
//! class's speed, both directions and every crossing time t0 gives each class the best sum of
//! squared residuals it can reach; `scale` turns those into log-likelihoods (it stands for the
//! residuals' variance and correlation, and is calibrated on validation trials).
//!
//! One set of templates per distance behind the leader the templates were built for; a pass is
//! matched against every set (the distance is not an input of the estimator) and each class
//! takes its best.

use serde::{Deserialize, Serialize};

/// The templates and how a pass is matched against them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Templates {
    /// Left edge of the first bin of x, mm.
    pub x_min_mm: f64,
    pub bin_mm: f64,
    pub bins: usize,
    pub channels: usize,
    /// The pass's samples are matched as block means of this long, s.
    pub block_s: f64,
    /// Crossing times are searched in steps of this, s.
    pub t0_step_s: f64,
    /// The guide's end, mm: a hypothesis's x stays there (the leader dwells) beyond it.
    pub x_limit_mm: f64,
    /// Log-likelihood per Pa² of residual (calibrated), at one block; with `n` blocks it is
    /// `scale / n^span_power` (the residuals are correlated, by the jet's meander above all, so
    /// evidence grows slower than the blocks: calibrated too).
    pub scale: f64,
    pub span_power: f64,
    /// A block's residual has the variance noise_pa² + (rel_spread · template)²: the sensors'
    /// noise and the drift left, and the turbulence, which scales with the mean (the sum is
    /// then −log-likelihood ·2: each residual over its variance plus the log of the variance).
    /// 1 and 0 give the plain sum of squares.
    pub noise_pa: f64,
    pub rel_spread: f64,
    /// Each hypothesis takes the offset per channel that fits it best (the drift since the
    /// input stage's last baseline).
    pub offsets: bool,
    pub sets: Vec<TemplateSet>,
}

/// The templates of one distance behind the leader.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemplateSet {
    pub y_mm: f64,
    /// Mean pressure, Pa, `[direction][bin][channel]` (direction 0: towards +x, 1: towards −x;
    /// the transport delay shifts the two).
    pub mean: Vec<f32>,
}

/// The best residual of every hypothesis of one match.
#[derive(Debug, Clone, PartialEq)]
pub struct TemplateFit {
    /// `[class][direction]` → the least residual sum over crossing times and sets (see
    /// [`Templates::noise_pa`]).
    pub sse: Vec<[f64; 2]>,
    /// Blocks matched.
    pub blocks: usize,
}

impl TemplateFit {
    /// The scale per Pa² of residual for this many blocks.
    pub fn scale(&self, scale: f64, span_power: f64) -> f64 {
        scale / (self.blocks as f64).powf(span_power)
    }

    /// The class log-likelihoods, up to a constant: −scale · the class's best residual sum (the
    /// scale of [`TemplateFit::scale`]).
    pub fn speed_loglik(&self, scale: f64) -> Vec<f64> {
        let best = self.sse.iter().map(|s| s[0].min(s[1])).collect::<Vec<_>>();
        let min = best.iter().copied().fold(f64::INFINITY, f64::min);
        best.iter().map(|&s| -scale * (s - min)).collect()
    }

    /// The log-odds of direction 0 over direction 1 (each direction's best residual over the
    /// classes).
    pub fn direction_logodds(&self, scale: f64) -> f64 {
        let d = |k: usize| self.sse.iter().map(|s| s[k]).fold(f64::INFINITY, f64::min);
        scale * (d(1) - d(0))
    }
}

impl Templates {
    pub fn check(&self) -> Result<(), String> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(self.x_min_mm.is_finite()
            && pos(self.bin_mm)
            && self.bins >= 2
            && self.channels >= 1
            && pos(self.block_s)
            && pos(self.t0_step_s)
            && pos(self.x_limit_mm)
            && self.scale.is_finite()
            && self.scale >= 0.0
            && self.span_power.is_finite()
            && self.noise_pa.is_finite()
            && self.noise_pa >= 1.0
            && self.rel_spread.is_finite()
            && self.rel_spread >= 0.0)
        {
            return Err(
                "templates: a size or step is not positive and finite, or the noise is below 1 Pa"
                    .into(),
            );
        }
        if self.sets.is_empty() {
            return Err("templates: no set".into());
        }
        for s in &self.sets {
            if s.mean.len() != 2 * self.bins * self.channels
                || !s.y_mm.is_finite()
                || s.mean.iter().any(|v| !v.is_finite())
            {
                return Err(format!(
                    "templates: the set for y = {} mm is not {} finite values",
                    s.y_mm,
                    2 * self.bins * self.channels
                ));
            }
        }
        Ok(())
    }

    /// The template of one set and direction at x, linearly interpolated between bin centres
    /// (held at the outer centres), into `out` (one value per channel).
    fn at(&self, set: &TemplateSet, dir: usize, x_mm: f64, out: &mut [f64]) {
        let c = self.channels;
        let u = ((x_mm - self.x_min_mm) / self.bin_mm - 0.5).clamp(0.0, (self.bins - 1) as f64);
        let b = (u.floor() as usize).min(self.bins - 2);
        let f = u - b as f64;
        let base = dir * self.bins * c;
        for (k, o) in out.iter_mut().enumerate().take(c) {
            let a = f64::from(set.mean[base + b * c + k]);
            let z = f64::from(set.mean[base + (b + 1) * c + k]);
            *o = a + f * (z - a);
        }
    }

    /// Matches block means (`t` in s, `p` as `t.len() × channels`, Pa) against every speed in
    /// `speeds_mm_s`, both directions, every crossing time and every set. None with fewer than
    /// four blocks.
    pub fn fit(&self, t: &[f64], p: &[f32], speeds_mm_s: &[f64]) -> Option<TemplateFit> {
        let c = self.channels;
        let n = t.len();
        if n < 4 || p.len() != n * c || speeds_mm_s.iter().any(|v| !(*v > 0.0)) {
            return None;
        }
        let mut sse = vec![[f64::INFINITY; 2]; speeds_mm_s.len()];
        let mut row = vec![0.0; c];
        let lim = self.x_limit_mm;
        let (n0, a) = (self.noise_pa.powi(2), self.rel_spread);
        let weighted = a > 0.0 || n0 > 1.0;
        let (mut sw, mut swr) = (vec![0.0; c], vec![0.0; c]);
        for set in &self.sets {
            for (ci, &v) in speeds_mm_s.iter().enumerate() {
                // Crossing times from the one where x reaches the end at the first block to the
                // one where it leaves the other end at the last.
                let reach = lim / v;
                let (lo, hi) = (t[0] - reach, t[n - 1] + reach);
                let steps = ((hi - lo) / self.t0_step_s).ceil() as usize;
                for (dir, sign) in [(0usize, 1.0), (1, -1.0)] {
                    let mut best = f64::INFINITY;
                    for s in 0..=steps {
                        let t0 = lo + s as f64 * self.t0_step_s;
                        let mut e = 0.0;
                        // Per channel: Σ weight and Σ weight · residual, for the offsets.
                        sw.iter_mut().for_each(|v| *v = 0.0);
                        swr.iter_mut().for_each(|v| *v = 0.0);
                        let mut total = 0.0;
                        for j in 0..n {
                            let x = (sign * v * (t[j] - t0)).clamp(-lim, lim);
                            self.at(set, dir, x, &mut row);
                            for k in 0..c {
                                let r = f64::from(p[j * c + k]) - row[k];
                                // ≥ 1 Pa², so the log is never negative.
                                let var = if weighted {
                                    n0 + (a * row[k]).powi(2)
                                } else {
                                    1.0
                                };
                                e += r * r / var + if weighted { var.ln() } else { 0.0 };
                                sw[k] += 1.0 / var;
                                swr[k] += r / var;
                            }
                            // The best offsets so far take off Σ (Σ w r)² / Σ w; what is left
                            // only grows with the blocks, so a hypothesis past the best is done.
                            total = e;
                            if self.offsets {
                                total -= (0..c).map(|k| swr[k] * swr[k] / sw[k]).sum::<f64>();
                            }
                            if total >= best {
                                break;
                            }
                        }
                        best = best.min(total);
                    }
                    sse[ci][dir] = sse[ci][dir].min(best);
                }
            }
        }
        Some(TemplateFit { sse, blocks: n })
    }
}

/// Block means of samples `t` (s) and `p` (`t.len() × channels`), one per `block_s`; a block
/// is stamped with its mean time.
pub fn blocks(t: &[f64], p: &[f32], channels: usize, block_s: f64) -> (Vec<f64>, Vec<f32>) {
    let (mut bt, mut bp) = (Vec::new(), Vec::new());
    let mut i = 0;
    while i < t.len() {
        let mut j = i;
        while j < t.len() && t[j] - t[i] < block_s {
            j += 1;
        }
        let m = (j - i) as f64;
        bt.push(t[i..j].iter().sum::<f64>() / m);
        for k in 0..channels {
            let s: f64 = (i..j).map(|r| f64::from(p[r * channels + k])).sum();
            bp.push((s / m) as f32);
        }
        i = j;
    }
    (bt, bp)
}

/// Accumulates mean pressure per x bin and direction, one set per distance.
#[derive(Debug, Clone)]
pub struct TemplateBuilder {
    x_min_mm: f64,
    bin_mm: f64,
    bins: usize,
    channels: usize,
    sets: Vec<(f64, Vec<f64>, Vec<u32>)>,
}

impl TemplateBuilder {
    pub fn new(x_min_mm: f64, bin_mm: f64, bins: usize, channels: usize) -> Self {
        Self {
            x_min_mm,
            bin_mm,
            bins,
            channels,
            sets: Vec::new(),
        }
    }

    /// One sample at x (mm) running in `dir` (None: standing, it counts for both), distance
    /// `y_mm`. Samples outside the bins, or not finite, are left out.
    pub fn add(&mut self, y_mm: f64, dir: Option<u8>, x_mm: f64, p: &[f32]) {
        let u = (x_mm - self.x_min_mm) / self.bin_mm;
        if !(u >= 0.0 && u < self.bins as f64)
            || p.len() != self.channels
            || p.iter().any(|v| !v.is_finite())
            || !y_mm.is_finite()
        {
            return;
        }
        let b = u as usize;
        let (c, bins) = (self.channels, self.bins);
        let i = match self.sets.iter().position(|s| (s.0 - y_mm).abs() < 1.0) {
            Some(i) => i,
            None => {
                self.sets
                    .push((y_mm, vec![0.0; 2 * bins * c], vec![0; 2 * bins]));
                self.sets.len() - 1
            }
        };
        let (_, sum, n) = &mut self.sets[i];
        for d in 0..2u8 {
            if dir.is_some_and(|x| x != d) {
                continue;
            }
            let d = usize::from(d);
            n[d * bins + b] += 1;
            for k in 0..c {
                sum[(d * bins + b) * c + k] += f64::from(p[k]);
            }
        }
    }

    /// The means; a bin without samples takes its nearest filled bin's of the same direction.
    pub fn finish(
        self,
        block_s: f64,
        t0_step_s: f64,
        x_limit_mm: f64,
        scale: f64,
    ) -> Result<Templates, String> {
        let (c, bins) = (self.channels, self.bins);
        let mut sets = Vec::new();
        for (y_mm, sum, n) in self.sets {
            let mut mean = vec![0f32; 2 * bins * c];
            for d in 0..2 {
                let filled: Vec<usize> = (0..bins).filter(|&b| n[d * bins + b] > 0).collect();
                if filled.is_empty() {
                    return Err(format!(
                        "templates: no sample for y = {y_mm} mm, direction {d}"
                    ));
                }
                for b in 0..bins {
                    let src = *filled
                        .iter()
                        .min_by_key(|&&f| f.abs_diff(b))
                        .unwrap_or(&filled[0]);
                    let i = d * bins + src;
                    for k in 0..c {
                        mean[(d * bins + b) * c + k] = (sum[i * c + k] / f64::from(n[i])) as f32;
                    }
                }
            }
            sets.push(TemplateSet { y_mm, mean });
        }
        let t = Templates {
            x_min_mm: self.x_min_mm,
            bin_mm: self.bin_mm,
            bins,
            channels: c,
            block_s,
            t0_step_s,
            x_limit_mm,
            scale,
            span_power: 0.0,
            noise_pa: 1.0,
            rel_spread: 0.0,
            offsets: false,
            sets,
        };
        t.check()?;
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Gaussian bump per sensor, swept at 10 mm/s towards −x and matched among 5 speeds: the
    /// true speed and direction have the least residual, and a half pass still tells them.
    #[test]
    fn a_swept_pulse_matches_its_own_speed_and_direction() {
        let pos = [-28.3, 0.0, 28.3];
        let shape = |x: f64| -> Vec<f32> {
            pos.iter()
                .map(|q| (100.0 * (-((x - q) / 60.0f64).powi(2)).exp()) as f32)
                .collect()
        };
        let mut b = TemplateBuilder::new(-180.0, 5.0, 72, 3);
        for i in 0..720 {
            let x = -180.0 + 0.5 * i as f64;
            b.add(250.0, None, x, &shape(x));
        }
        let tm = b.finish(0.1, 0.1, 175.0, 1.0).expect("templates");
        let speeds = [400.0, 500.0, 600.0, 700.0, 800.0].map(|v: f64| v / 60.0);
        let mut rng = 12345u64;
        let mut noise = || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 10.0
        };
        for (secs, ok_dir) in [(30.0, true), (15.0, true)] {
            let n = (secs * 50.0) as usize;
            let (mut t, mut p) = (Vec::new(), Vec::new());
            for i in 0..n {
                let s = i as f64 * 0.02;
                t.push(s);
                // From +150 mm towards −x at 600 mm/min.
                for v in shape(150.0 - 10.0 * s) {
                    p.push(v + noise() as f32);
                }
            }
            let (bt, bp) = blocks(&t, &p, 3, 0.1);
            let fit = tm.fit(&bt, &bp, &speeds).expect("a fit");
            let ll = fit.speed_loglik(1.0);
            let best = (0..5).max_by(|&a, &b| ll[a].total_cmp(&ll[b])).unwrap();
            assert_eq!(best, 2, "{secs} s: {ll:?}");
            assert_eq!(fit.direction_logodds(1.0) < 0.0, ok_dir, "{secs} s");
        }
        assert!(tm.fit(&[0.0, 0.1], &[0.0; 6], &speeds).is_none());
    }

    #[test]
    fn bad_templates_are_refused() {
        let mut b = TemplateBuilder::new(-180.0, 5.0, 72, 3);
        b.add(250.0, Some(0), 0.0, &[1.0, 2.0, 3.0]);
        assert!(
            b.clone().finish(0.1, 0.1, 175.0, 1.0).is_err(),
            "direction 1 is empty"
        );
        b.add(250.0, Some(1), 10.0, &[1.0, 2.0, 3.0]);
        let mut t = b
            .finish(0.1, 0.1, 175.0, 1.0)
            .expect("filled from the nearest bin");
        assert!(t.check().is_ok());
        t.sets[0].mean[3] = f32::NAN;
        assert!(t.check().is_err());
    }
}
