//! Input normalisation: per-channel mean and standard deviation, fit on the training split and
//! stored with the model, applied identically in training and live.

use serde::{Deserialize, Serialize};

/// Per-channel normalisation (fit on the training split, stored with the model).
#[derive(Debug, Clone, PartialEq)]
pub struct Norm {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    /// What each window gets after the per-channel normalisation (stored in the model's
    /// configuration; absent in older files: nothing).
    pub window: WindowNorm,
}

/// A per-window step after the per-channel normalisation: the same in training and live, so a
/// model trained with it runs with it everywhere `window_into` is called.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WindowNorm {
    /// Nothing: the per-channel mean and standard deviation of the training split only.
    #[default]
    None,
    /// Each channel's mean over the window removed: an offset or a slow drift of a sensor
    /// does not reach the network, with no still water needed to measure it.
    Centre,
    /// Centred, then the whole window divided by its RMS over every channel and sample (at
    /// least `SCALE_FLOOR`): a source nearer or farther changes the scale of the wake on the
    /// sensors, not its shape.
    Scale,
}

impl WindowNorm {
    pub fn is_none(&self) -> bool {
        *self == Self::None
    }
}

impl std::str::FromStr for WindowNorm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Self::None),
            "centre" | "center" => Ok(Self::Centre),
            "scale" => Ok(Self::Scale),
            _ => Err(format!(
                "unknown window normalisation {s:?} (none, centre or scale)"
            )),
        }
    }
}

/// The smallest RMS `WindowNorm::Scale` divides by, in units of the training split's standard
/// deviation: still water is not blown up to the scale of a wake.
pub const SCALE_FLOOR: f32 = 0.05;

/// One window of interleaved samples (`sl × c`) into the model's channel-major layout
/// (`c × sl`), normalised.
pub fn window_into(samples: &[f32], c: usize, norm: &Norm, out: &mut [f32]) {
    let sl = samples.len() / c;
    for t in 0..sl {
        for k in 0..c {
            out[k * sl + t] = (samples[t * c + k] - norm.mean[k]) / norm.std[k];
        }
    }
    if norm.window.is_none() || sl == 0 {
        return;
    }
    let mut sq = 0.0f64;
    for row in out[..c * sl].chunks_mut(sl) {
        let m = row.iter().map(|&v| f64::from(v)).sum::<f64>() / sl as f64;
        for v in row.iter_mut() {
            *v = (f64::from(*v) - m) as f32;
            sq += f64::from(*v) * f64::from(*v);
        }
    }
    if norm.window == WindowNorm::Scale {
        let rms = ((sq / (c * sl) as f64).sqrt() as f32).max(SCALE_FLOOR);
        out[..c * sl].iter_mut().for_each(|v| *v /= rms);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_steps_remove_offset_and_scale() {
        let norm = |window| Norm {
            mean: vec![1.0, -1.0],
            std: vec![2.0, 4.0],
            window,
        };
        // Two channels, four samples, interleaved.
        let w = [1.0, -1.0, 3.0, 3.0, 5.0, 7.0, 3.0, 3.0];
        let mut out = [0.0; 8];
        window_into(&w, 2, &norm(WindowNorm::None), &mut out);
        assert_eq!(out, [0.0, 1.0, 2.0, 1.0, 0.0, 1.0, 2.0, 1.0]);
        window_into(&w, 2, &norm(WindowNorm::Centre), &mut out);
        assert_eq!(out, [-1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 1.0, 0.0]);
        // Twice the wake and an offset give the same scaled window.
        let twice: Vec<f32> = w
            .iter()
            .enumerate()
            .map(|(i, v)| 2.0 * v + if i % 2 == 0 { 10.0 } else { -3.0 })
            .collect();
        let (mut a, mut b) = ([0.0; 8], [0.0; 8]);
        window_into(&w, 2, &norm(WindowNorm::Scale), &mut a);
        window_into(&twice, 2, &norm(WindowNorm::Scale), &mut b);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{a:?} {b:?}");
        }
        let rms = (a.iter().map(|v| v * v).sum::<f32>() / 8.0).sqrt();
        assert!((rms - 1.0).abs() < 1e-6, "{rms}");
        // Still water stays small.
        window_into(&[1.0; 8], 2, &norm(WindowNorm::Scale), &mut a);
        assert!(a.iter().all(|v| v.abs() < 1e-6), "{a:?}");
    }
}
