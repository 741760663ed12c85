//! The paper's metrics: RMSE of normalised x̂, ACC₁ (speed), ACC₂ (direction), fitness
//! g = (1 − ACC₁) + (1 − ACC₂) + RMSE (docs/design.md, errata: RMSE, not MSE), confusion matrices.

use serde::{Deserialize, Serialize};

use crate::labels::Label;

/// One estimate reduced to what is scored: x̂ (normalised) and the two argmax classes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scored {
    pub x_norm: f32,
    pub speed: u8,
    pub dir: u8,
}

impl Scored {
    pub fn from_probs(x_norm: f32, speed_probs: &[f32], dir_probs: &[f32]) -> Self {
        Self {
            x_norm,
            speed: argmax(speed_probs) as u8,
            dir: argmax(dir_probs) as u8,
        }
    }
}

pub use wakeline_estimate::prob::{argmax, argmax_f64};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub n: usize,
    pub rmse: f64,
    pub acc_speed: f64,
    pub acc_dir: f64,
    /// g = (1 − ACC₁) + (1 − ACC₂) + RMSE.
    pub fitness: f64,
    /// `[true][predicted]` counts.
    pub confusion_speed: Vec<Vec<u64>>,
    pub confusion_dir: Vec<Vec<u64>>,
}

impl Metrics {
    pub fn compute(pairs: &[(Scored, Label)], n_speed: usize, n_dir: usize) -> Self {
        let mut cs = vec![vec![0u64; n_speed]; n_speed];
        let mut cd = vec![vec![0u64; n_dir]; n_dir];
        let (mut se, mut ok_s, mut ok_d) = (0f64, 0usize, 0usize);
        for (p, l) in pairs {
            let e = f64::from(p.x_norm - l.x_norm);
            se += e * e;
            ok_s += usize::from(p.speed == l.speed);
            ok_d += usize::from(p.dir == l.dir);
            if let Some(row) = cs.get_mut(usize::from(l.speed)) {
                if let Some(c) = row.get_mut(usize::from(p.speed)) {
                    *c += 1;
                }
            }
            if let Some(row) = cd.get_mut(usize::from(l.dir)) {
                if let Some(c) = row.get_mut(usize::from(p.dir)) {
                    *c += 1;
                }
            }
        }
        let n = pairs.len();
        let nf = n.max(1) as f64;
        let rmse = (se / nf).sqrt();
        let acc_speed = ok_s as f64 / nf;
        let acc_dir = ok_d as f64 / nf;
        Self {
            n,
            rmse,
            acc_speed,
            acc_dir,
            fitness: (1.0 - acc_speed) + (1.0 - acc_dir) + rmse,
            confusion_speed: cs,
            confusion_dir: cd,
        }
    }

    /// One line: `RMSE 0.0812  ACC1 0.734  ACC2 0.951  g 0.397  (n 12345)`.
    pub fn line(&self) -> String {
        format!(
            "RMSE {:.4}  ACC1 {:.3}  ACC2 {:.3}  g {:.4}  (n {})",
            self.rmse, self.acc_speed, self.acc_dir, self.fitness, self.n
        )
    }
}

/// Mean and sample standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / n;
    let s = if v.len() > 1 {
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        0.0
    };
    (m, s)
}

/// Two-sided 97.5 % quantile of Student's t with `df` degrees of freedom.
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        31..=60 => 2.042 - (df - 30) as f64 * (2.042 - 2.000) / 30.0,
        61..=120 => 2.000 - (df - 60) as f64 * (2.000 - 1.980) / 60.0,
        _ => 1.960,
    }
}

/// Mean and the half-width of its 95 % confidence interval (Student's t over the values, which
/// are independent units such as trials): mean ± half.
pub fn mean_ci95(v: &[f64]) -> (f64, f64) {
    let (m, s) = mean_std(v);
    (
        m,
        t975(v.len().saturating_sub(1)) * s / (v.len() as f64).sqrt(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_intervals_follow_students_t() {
        // 1, 2, 3: mean 2, s = 1, t(2) = 4.303 → half-width 4.303 / √3.
        let (m, h) = mean_ci95(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12);
        assert!((h - 4.303 / 3f64.sqrt()).abs() < 1e-9);
        assert!(mean_ci95(&[5.0]).1.is_nan());
        assert!((t975(1000) - 1.96).abs() < 1e-12);
    }

    fn label(x: f32, speed: u8, dir: u8) -> Label {
        Label {
            x_norm: x,
            speed,
            dir,
            pass: 0,
            in_range: true,
            motion: true,
        }
    }

    #[test]
    fn fitness_is_errors_plus_rmse() {
        let pairs = [
            (
                Scored {
                    x_norm: 0.1,
                    speed: 1,
                    dir: 0,
                },
                label(0.0, 1, 0),
            ),
            (
                Scored {
                    x_norm: -0.1,
                    speed: 2,
                    dir: 0,
                },
                label(0.0, 1, 1),
            ),
        ];
        let m = Metrics::compute(&pairs, 5, 2);
        assert!((m.rmse - 0.1).abs() < 1e-6);
        assert_eq!((m.acc_speed, m.acc_dir), (0.5, 0.5));
        assert!((m.fitness - 1.1).abs() < 1e-6);
        assert_eq!(m.confusion_speed[1], vec![0, 1, 1, 0, 0]);
        assert_eq!(m.confusion_dir, vec![vec![1, 0], vec![1, 0]]);
    }

    #[test]
    fn argmax_and_mean_std() {
        assert_eq!(argmax(&[0.1, 0.7, 0.2]), 1);
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
    }
}
