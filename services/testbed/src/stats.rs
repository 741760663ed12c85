//! Signal statistics used to compare simulated and real recordings the same way.

/// White-noise RMS estimated from first differences: std(Δp)/√2 (insensitive to slow drift).
pub fn noise_rms(v: &[f64]) -> f64 {
    if v.len() < 3 {
        return f64::NAN;
    }
    let d: Vec<f64> = v.windows(2).map(|w| w[1] - w[0]).collect();
    std(&d) / std::f64::consts::SQRT_2
}

pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

pub fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt()
}

/// Means of consecutive blocks of `n` samples.
pub fn block_means(v: &[f64], n: usize) -> Vec<f64> {
    v.chunks_exact(n.max(1)).map(mean).collect()
}

/// Slow drift: the std of 1-second block means, and the change from the first to the last block.
pub fn drift(v: &[f64], block: usize) -> (f64, f64) {
    let b = block_means(v, block);
    match (b.first(), b.last()) {
        (Some(f), Some(l)) if b.len() >= 2 => (std(&b), l - f),
        _ => (f64::NAN, f64::NAN),
    }
}

/// Centred moving average of width `w` (shorter at the ends).
pub fn moving_average(v: &[f64], w: usize) -> Vec<f64> {
    let h = w / 2;
    let mut prefix = Vec::with_capacity(v.len() + 1);
    prefix.push(0.0);
    for x in v {
        prefix.push(prefix.last().copied().unwrap_or(0.0) + x);
    }
    (0..v.len())
        .map(|i| {
            let a = i.saturating_sub(h);
            let b = (i + h + 1).min(v.len());
            (prefix[b] - prefix[a]) / (b - a) as f64
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn noise_estimate_ignores_a_trend() {
        let mut r = Rng::new(4);
        let v: Vec<f64> = (0..20_000)
            .map(|i| 3.0 * r.normal() + 0.01 * i as f64)
            .collect();
        let n = noise_rms(&v);
        assert!((n - 3.0).abs() < 0.1, "{n}");
        let (_, change) = drift(&v, 50);
        assert!((change - 199.0).abs() < 2.0, "{change}");
    }
}

/// Percentiles (0–100) of `v` by the nearest-rank method; NaN for an empty `v`.
pub fn percentiles(v: &[f64], ps: &[f64]) -> Vec<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(f64::total_cmp);
    ps.iter()
        .map(|p| {
            if s.is_empty() {
                return f64::NAN;
            }
            let rank = ((p / 100.0) * s.len() as f64).ceil() as usize;
            s[rank.clamp(1, s.len()) - 1]
        })
        .collect()
}
