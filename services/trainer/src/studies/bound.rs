//! How well any estimate of the wake's axis could know the leader's speed a given time after it
//! entered the range (issue 37): the jet's axis meanders (an Ornstein–Uhlenbeck process, the
//! testbed's `jet.meander_frac` of the half-width, time scale `jet.meander_tau_s`), so even
//! x̂ equal to the axis at every window is a line plus correlated noise. Its best linear unbiased
//! slope is the generalised least-squares one, ordinary least squares on the prewhitened series
//! (Prais–Winsten, as the live per-pass stage fits it), and its standard error is exact. The
//! speed's class is then the nearest class to a normal slope of that spread, the most any speed
//! estimate from the axis can be right.
//!
//! `wakeline-trainer passes --x-oracle axis` gives the same bound through the live per-pass
//! stage; this one assumes every window from the range's edge on is used, which the stage's
//! fit range and pass detection do not allow, so it is the looser of the two.

use wakeline_estimate::pass::OuLine;

/// Standard error (mm/s) of the GLS slope of a line observed every `dt_s` for `span_s`, with
/// an Ornstein–Uhlenbeck error of `sigma_mm` RMS and time scale `tau_s` (intercept unknown):
/// the live stage's own prewhitening ([`OuLine`]), whose slope's variance does not depend on
/// the values.
pub fn gls_slope_se(sigma_mm: f64, tau_s: f64, dt_s: f64, span_s: f64) -> f64 {
    let n = (span_s / dt_s).floor() as usize + 1;
    let times = (0..n).map(|k| (k as f64 * dt_s, 0.0));
    OuLine::fit(times, tau_s.max(1e-9))
        .slope_var(sigma_mm * sigma_mm)
        .sqrt()
}

/// Accuracy of the nearest class (`speeds_mm_min`, ascending) to a normal estimate of the true
/// speed with standard error `se_mm_s`, averaged over the classes (each equally often).
pub fn nearest_class_accuracy(speeds_mm_min: &[f64], se_mm_s: f64) -> f64 {
    use wakeline_estimate::prob::normal_cdf;
    let v: Vec<f64> = speeds_mm_min.iter().map(|s| s / 60.0).collect();
    let mut acc = 0.0;
    for (k, &vk) in v.iter().enumerate() {
        let lo = k
            .checked_sub(1)
            .map_or(f64::NEG_INFINITY, |j| 0.5 * (v[j] + vk));
        let hi = v.get(k + 1).map_or(f64::INFINITY, |&w| 0.5 * (vk + w));
        acc += normal_cdf((hi - vk) / se_mm_s) - normal_cdf((lo - vk) / se_mm_s);
    }
    acc / v.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The GLS slope's standard error the long way: from (Xᵀ Σ⁻¹ X)⁻¹ with Σ the OU
    /// covariance, by Gauss–Jordan elimination.
    fn brute(sigma: f64, tau: f64, dt: f64, span: f64) -> f64 {
        let n = (span / dt).floor() as usize + 1;
        let t: Vec<f64> = (0..n).map(|k| k as f64 * dt).collect();
        // Augmented [Σ | X].
        let mut m: Vec<Vec<f64>> = (0..n)
            .map(|i| {
                let mut row: Vec<f64> = (0..n)
                    .map(|j| sigma * sigma * (-(t[i] - t[j]).abs() / tau).exp())
                    .collect();
                row.extend([1.0, t[i]]);
                row
            })
            .collect();
        for c in 0..n {
            let p = m[c][c];
            for x in m[c].iter_mut() {
                *x /= p;
            }
            for r in 0..n {
                if r != c {
                    let f = m[r][c];
                    let (src, dst) = if r < c {
                        let (a, b) = m.split_at_mut(c);
                        (&b[0], &mut a[r])
                    } else {
                        let (a, b) = m.split_at_mut(r);
                        (&a[c], &mut b[0])
                    };
                    for (d, s) in dst.iter_mut().zip(src.iter()) {
                        *d -= f * s;
                    }
                }
            }
        }
        // Σ⁻¹X is in the last two columns; XᵀΣ⁻¹X is 2 × 2.
        let (mut a11, mut a12, mut a22) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let (u, w) = (m[i][n], m[i][n + 1]);
            a11 += u;
            a12 += w;
            a22 += t[i] * w;
        }
        (a11 / (a11 * a22 - a12 * a12)).sqrt()
    }

    #[test]
    fn the_prewhitened_slope_error_is_the_gls_one_and_white_noise_gives_least_squares() {
        for (sigma, tau, span) in [(5.15, 3.0, 10.0), (5.75, 3.0, 7.0), (2.0, 0.5, 4.0)] {
            let a = gls_slope_se(sigma, tau, 0.2, span);
            let b = brute(sigma, tau, 0.2, span);
            assert!((a / b - 1.0).abs() < 1e-9, "{a} against {b}");
        }
        // τ → 0: independent errors, the ordinary least-squares error σ / √Σ(t − t̄)².
        let t: Vec<f64> = (0..51).map(|k| k as f64 * 0.2).collect();
        let mean = t.iter().sum::<f64>() / 51.0;
        let sxx: f64 = t.iter().map(|x| (x - mean).powi(2)).sum();
        let ols = 3.0 / sxx.sqrt();
        assert!((gls_slope_se(3.0, 1e-6, 0.2, 10.0) / ols - 1.0).abs() < 1e-6);
        // A longer look knows the slope better.
        assert!(gls_slope_se(5.0, 3.0, 0.2, 20.0) < gls_slope_se(5.0, 3.0, 0.2, 10.0));
    }

    #[test]
    fn the_nearest_class_is_always_right_without_error_and_at_chance_with_a_huge_one() {
        let s = [400.0, 500.0, 600.0, 700.0, 800.0];
        assert!((nearest_class_accuracy(&s, 1e-6) - 1.0).abs() < 1e-9);
        // An error of half a class (0.83 mm/s): inner classes right 2Φ(1) − 1 = 0.683, the
        // outer two Φ(1) = 0.841.
        let half = 100.0 / 60.0 / 2.0;
        let want = (3.0 * 0.682_689 + 2.0 * 0.841_345) / 5.0;
        assert!((nearest_class_accuracy(&s, half) - want).abs() < 1e-5);
        // Far beyond the classes' spacing only the outer classes keep half their chance.
        assert!((nearest_class_accuracy(&s, 1e4) - 0.2).abs() < 1e-3);
    }
}
