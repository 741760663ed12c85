//! The probability helpers the stages share.

pub use wakeline_schema::argmax;

/// [`argmax`] of log-likelihoods or log-odds (the first on a tie; a NaN never wins; 0 for none).
pub fn argmax_f64(v: &[f64]) -> usize {
    v.iter()
        .enumerate()
        .fold(
            (0, f64::NEG_INFINITY),
            |b, (i, &x)| if x > b.1 { (i, x) } else { b },
        )
        .0
}

/// Normalised probabilities from log-likelihoods.
pub fn softmax_f64(l: &[f64]) -> Vec<f32> {
    let m = l.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = l.iter().map(|x| (x - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.iter().map(|x| (x / s) as f32).collect()
}

/// Standard normal CDF (Abramowitz & Stegun 7.1.26 through erf).
pub fn normal_cdf(z: f64) -> f64 {
    let x = z / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    let erf = if x >= 0.0 { y } else { -y };
    0.5 * (1.0 + erf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_cdf_is_accurate() {
        assert!((normal_cdf(0.0) - 0.5).abs() < 1e-7);
        assert!((normal_cdf(1.96) - 0.975).abs() < 1e-4);
        assert!((normal_cdf(-1.0) - 0.158_655).abs() < 1e-4);
    }

    #[test]
    fn softmax_normalises_and_argmax_skips_nan() {
        let p = softmax_f64(&[0.0, 2.0_f64.ln(), f64::NEG_INFINITY]);
        assert!((p[0] - 1.0 / 3.0).abs() < 1e-6 && (p[1] - 2.0 / 3.0).abs() < 1e-6);
        assert_eq!(p[2], 0.0);
        assert_eq!(argmax_f64(&[f64::NAN, 1.0, 3.0, 3.0]), 2);
        assert_eq!(argmax_f64(&[]), 0);
    }
}
