//! Baselines with the same heads, splits and training (docs/design.md, "Estimation"): a plain 1-D CNN (the conv
//! blocks of the main model, flattened into the trunk, no recurrence) and an STFT + 2-D CNN (a
//! fixed short-time Fourier transform of each channel — frames of 8 samples, Hann window, 5
//! frequency bins, log magnitude — then two Conv2d + BatchNorm + ReLU blocks over time ×
//! frequency, flattened into the trunk).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, Dropout, DropoutConfig, Linear, LinearConfig, PaddingConfig2d,
};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

use crate::model::{heads, in_range_head, ConvBlock, ModelConfig, Net, Output};

#[derive(Module, Debug)]
pub struct Cnn1dNet {
    blocks: Vec<ConvBlock>,
    dropout: Dropout,
    trunk: Linear,
    head_x: Linear,
    head_speed: Linear,
    head_dir: Linear,
    head_in: Option<Linear>,
}

impl Net for Cnn1dNet {
    fn build(cfg: &ModelConfig, device: &Device) -> Self {
        let mut blocks = Vec::new();
        let mut c_in = cfg.channels;
        for &c_out in &cfg.conv {
            blocks.push(ConvBlock::new(c_in, c_out, cfg.kernel, device));
            c_in = c_out;
        }
        Self {
            blocks,
            dropout: DropoutConfig::new(cfg.dropout).init(),
            trunk: LinearConfig::new(c_in * cfg.steps(), cfg.trunk).init(device),
            head_x: LinearConfig::new(cfg.trunk, 1).init(device),
            head_speed: LinearConfig::new(cfg.trunk, cfg.speed_classes).init(device),
            head_dir: LinearConfig::new(cfg.trunk, cfg.direction_classes).init(device),
            head_in: in_range_head(cfg, device),
        }
    }

    fn forward(&self, x: Tensor<3>) -> Output {
        let mut x = x;
        for b in &self.blocks {
            x = b.forward(x);
        }
        let [b, c, l] = x.dims();
        let z = relu(
            self.trunk
                .forward(self.dropout.forward(x.reshape([b, c * l]))),
        );
        heads(
            z,
            &self.head_x,
            &self.head_speed,
            &self.head_dir,
            self.head_in.as_ref(),
        )
    }
}

/// STFT frame length (samples) and frequency bins (0 … Nyquist).
pub const FRAME: usize = 8;
pub const BINS: usize = FRAME / 2 + 1;

#[derive(Module, Debug)]
pub struct ConvBlock2d {
    conv: Conv2d,
    bn: BatchNorm,
}

#[derive(Module, Debug)]
pub struct StftNet {
    blocks: Vec<ConvBlock2d>,
    dropout: Dropout,
    trunk: Linear,
    head_x: Linear,
    head_speed: Linear,
    head_dir: Linear,
    head_in: Option<Linear>,
    frames: usize,
}

/// Hann-windowed DFT basis `[FRAME, 2·BINS]` (cosines, then sines).
fn dft_basis(device: &Device) -> Tensor<2> {
    let mut v = vec![0f32; FRAME * 2 * BINS];
    for n in 0..FRAME {
        let w = 0.5 - 0.5 * (2.0 * std::f64::consts::PI * n as f64 / FRAME as f64).cos();
        for k in 0..BINS {
            let a = 2.0 * std::f64::consts::PI * (k * n) as f64 / FRAME as f64;
            v[n * 2 * BINS + k] = (w * a.cos()) as f32;
            v[n * 2 * BINS + BINS + k] = (w * a.sin()) as f32;
        }
    }
    Tensor::from_data(TensorData::new(v, [FRAME, 2 * BINS]), device)
}

impl Net for StftNet {
    fn build(cfg: &ModelConfig, device: &Device) -> Self {
        let frames = cfg.sl / FRAME;
        let mut blocks = Vec::new();
        let mut c_in = cfg.channels;
        let widths = [16usize, 32];
        for &c_out in &widths {
            blocks.push(ConvBlock2d {
                conv: Conv2dConfig::new([c_in, c_out], [3, 3])
                    .with_padding(PaddingConfig2d::Same)
                    .init(device),
                bn: BatchNormConfig::new(c_out).init(device),
            });
            c_in = c_out;
        }
        Self {
            blocks,
            dropout: DropoutConfig::new(cfg.dropout).init(),
            trunk: LinearConfig::new(c_in * frames * BINS, cfg.trunk).init(device),
            head_x: LinearConfig::new(cfg.trunk, 1).init(device),
            head_speed: LinearConfig::new(cfg.trunk, cfg.speed_classes).init(device),
            head_dir: LinearConfig::new(cfg.trunk, cfg.direction_classes).init(device),
            head_in: in_range_head(cfg, device),
            frames,
        }
    }

    fn forward(&self, x: Tensor<3>) -> Output {
        let [b, c, _] = x.dims();
        let f = self.frames;
        let basis = dft_basis(&x.device());
        // [b, c, f, FRAME] × [FRAME, 2·BINS] → real and imaginary parts.
        let spec = x
            .narrow(2, 0, f * FRAME)
            .reshape([b * c * f, FRAME])
            .matmul(basis);
        let re = spec.clone().narrow(1, 0, BINS);
        let im = spec.narrow(1, BINS, BINS);
        let mag = (re.clone() * re + im.clone() * im + 1e-6).sqrt();
        let mut z: Tensor<4> = (mag + 1.0).log().reshape([b, c, f, BINS]);
        for blk in &self.blocks {
            z = relu(blk.bn.forward(blk.conv.forward(z)));
        }
        let [_, c2, h, w] = z.dims();
        let z = relu(
            self.trunk
                .forward(self.dropout.forward(z.reshape([b, c2 * h * w]))),
        );
        heads(
            z,
            &self.head_x,
            &self.head_speed,
            &self.head_dir,
            self.head_in.as_ref(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_baselines_have_the_three_heads() {
        let dev = Device::flex();
        let cfg = ModelConfig::reference(3, 64, 5, 2);
        // burn's one generator, under its lock like every draw in this crate.
        let outs = crate::with_burn_rng(|| {
            let x: Tensor<3> =
                Tensor::random([4, 3, 64], burn::tensor::Distribution::Default, &dev);
            [
                Cnn1dNet::build(&cfg, &dev).forward(x.clone()),
                StftNet::build(&cfg, &dev).forward(x),
            ]
        });
        for out in outs {
            assert_eq!(out.x.dims(), [4]);
            assert_eq!(out.speed.dims(), [4, 5]);
            assert_eq!(out.direction.dims(), [4, 2]);
        }
    }

    #[test]
    fn the_stft_of_a_pure_tone_peaks_in_its_bin() {
        // A cosine at bin 2 of an 8-sample frame: the windowed DFT's magnitude peaks at bin 2.
        let dev = Device::flex();
        let x: Vec<f32> = (0..FRAME)
            .map(|n| (2.0 * std::f32::consts::PI * 2.0 * n as f32 / FRAME as f32).cos())
            .collect();
        let t: Tensor<2> = Tensor::from_data(TensorData::new(x, [1, FRAME]), &dev);
        let spec = crate::model::to_vec(t.matmul(dft_basis(&dev)));
        let mag: Vec<f32> = (0..BINS)
            .map(|k| (spec[k].powi(2) + spec[BINS + k].powi(2)).sqrt())
            .collect();
        assert_eq!(crate::metrics::argmax(&mag), 2, "{mag:?}");
    }
}
