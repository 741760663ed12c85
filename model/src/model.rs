//! The CNN-BiLSTM multi-output network of the paper in burn 0.22: Conv1d + BatchNorm + ReLU +
//! max-pool blocks, a bidirectional LSTM, dropout, a shared dense trunk and three heads (x̂ by
//! tanh regression, speed and direction logits).
//!
//! Two known slow spots of burn 0.22's flex backend are avoided with identical arithmetic:
//! max-pooling is a reshape and a max over the last axis, and the LSTM projects the inputs of
//! all time steps (both directions) in one matmul and runs one batched recurrent matmul per
//! step for both directions together.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{
    BatchNorm, BatchNormConfig, Dropout, DropoutConfig, Initializer, Linear, LinearConfig,
    PaddingConfig1d,
};
use burn::tensor::activation::{log_softmax, relu, sigmoid, softmax};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::kernels::FusedNet;
use crate::labels::Label;

/// Architecture. `ModelConfig::reference` is the design's reference size (docs/design.md) (≈ 82k parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub channels: usize,
    pub sl: usize,
    /// Output channels of each conv block (each block halves the length).
    pub conv: Vec<usize>,
    pub kernel: usize,
    /// BiLSTM hidden size per direction.
    pub hidden: usize,
    /// Width of the shared dense trunk.
    pub trunk: usize,
    pub dropout: f64,
    pub speed_classes: usize,
    pub direction_classes: usize,
    /// A fourth head: the probability that the leader is inside the effective range, trained
    /// with the windows beyond it (`Label::in_range`). Absent in files made before it: no head.
    #[serde(default)]
    pub in_range_head: bool,
}

impl ModelConfig {
    pub fn reference(
        channels: usize,
        sl: usize,
        speed_classes: usize,
        direction_classes: usize,
    ) -> Self {
        Self {
            channels,
            sl,
            conv: vec![32, 64],
            kernel: 3,
            hidden: 64,
            trunk: 64,
            dropout: 0.2,
            speed_classes,
            direction_classes,
            in_range_head: false,
        }
    }

    /// The same network with the in-range head.
    pub fn with_in_range_head(mut self) -> Self {
        self.in_range_head = true;
        self
    }

    /// Why this configuration cannot be built, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        let pool = 1usize << self.conv.len();
        if self.channels == 0 || self.conv.is_empty() || self.hidden == 0 || self.trunk == 0 {
            return Err("channels, conv blocks, hidden and trunk must be non-zero".into());
        }
        if self.sl < pool || self.sl % pool != 0 {
            return Err(format!(
                "sl = {} must be a multiple of {pool} ({} pooling blocks halve it)",
                self.sl,
                self.conv.len()
            ));
        }
        if self.kernel % 2 == 0 {
            return Err(format!("kernel {} must be odd", self.kernel));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} must lie in [0, 1)", self.dropout));
        }
        if self.speed_classes < 2 || self.direction_classes < 2 {
            return Err("need at least 2 speed and 2 direction classes".into());
        }
        Ok(())
    }

    /// Length of the sequence the LSTM sees.
    pub fn steps(&self) -> usize {
        self.sl >> self.conv.len()
    }
}

#[derive(Module, Debug)]
pub struct ConvBlock {
    pub(crate) conv: Conv1d,
    pub(crate) bn: BatchNorm,
}

impl ConvBlock {
    pub fn new(c_in: usize, c_out: usize, kernel: usize, device: &Device) -> Self {
        Self {
            conv: Conv1dConfig::new(c_in, c_out, kernel)
                .with_padding(PaddingConfig1d::Same)
                .init(device),
            bn: BatchNormConfig::new(c_out).init(device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let x = relu(self.bn.forward(self.conv.forward(x)));
        let [b, c, l] = x.dims();
        // MaxPool1d(2) as reshape + max: same values, ≈ 10× faster on flex.
        x.reshape([b, c, l / 2, 2])
            .max_dim(3)
            .reshape([b, c, l / 2])
    }
}

/// Bidirectional LSTM returning the final hidden state of both directions `[b, 2·hidden]`.
/// Gate order in the weights: input, forget, output (sigmoid), then the cell candidate (tanh).
///
/// Both directions run together as a batch of two (`[2, b, ·]` tensors with batched matmuls),
/// time-major: the input is transposed once and stacked with its time reversal, then each step
/// takes one slice of that small tensor. (burn's autodiff turns a slice's gradient into a zero
/// tensor of the full sliced shape, so slicing a projection of all steps, 4× wider, made
/// training 2× slower; flex copies transposed tensors element by element, so layout matters.)
#[derive(Module, Debug)]
pub struct BiLstm {
    /// Input weights `[2, d_in, 4·hidden]` and gate biases `[2, 1, 4·hidden]` (forward, backward).
    pub(crate) input: Param<Tensor<3>>,
    pub(crate) bias: Param<Tensor<3>>,
    /// Recurrent weights `[2, hidden, 4·hidden]`.
    pub(crate) recurrent: Param<Tensor<3>>,
    hidden: usize,
}

/// Logistic sigmoid. Outside autodiff as 1 / (1 + e^−x) (one exp pass, ≈ 1.8× faster than
/// flex's `sigmoid`); under autodiff burn's op with its fused backward.
fn sigm<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if x.device().is_autodiff() {
        sigmoid(x)
    } else {
        (x.neg().exp() + 1.0).recip()
    }
}

/// tanh. Outside autodiff as 2·σ(2x) − 1 (flex's tanh is ≈ 3× slower, and far slower on a
/// strided slice); under autodiff burn's op.
fn tanh2<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if x.device().is_autodiff() {
        x.tanh()
    } else {
        (x.mul_scalar(-2.0).exp() + 1.0).recip().mul_scalar(2.0) - 1.0
    }
}

impl BiLstm {
    fn new(d_in: usize, hidden: usize, device: &Device) -> Self {
        // PyTorch's LSTM initialisation: U(−1/√h, 1/√h) for every weight and bias.
        let k = 1.0 / (hidden as f64).sqrt();
        let init = Initializer::Uniform { min: -k, max: k };
        Self {
            input: init.init([2, d_in, 4 * hidden], device),
            bias: init.init([2, 1, 4 * hidden], device),
            recurrent: init.init([2, hidden, 4 * hidden], device),
            hidden,
        }
    }

    fn cell(&self, g: Tensor<3>, c: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let hs = self.hidden;
        let s = sigm(g.clone().narrow(2, 0, 3 * hs));
        let i = s.clone().narrow(2, 0, hs);
        let f = s.clone().narrow(2, hs, hs);
        let o = s.narrow(2, 2 * hs, hs);
        let cand = tanh2(g.narrow(2, 3 * hs, hs));
        let c = f * c + i * cand;
        (o * tanh2(c.clone()), c)
    }

    /// `x`: `[b, features, t]` (the conv blocks' layout).
    fn forward(&self, x: Tensor<3>) -> Tensor<2> {
        let [b, d, t] = x.dims();
        let hs = self.hidden;
        let xt = x.permute([2, 0, 1]); // [t, b, d]
        let both: Tensor<4> = Tensor::stack(vec![xt.clone(), xt.flip([0])], 1); // [t, 2, b, d]
        let (wi, bias, wr) = (self.input.val(), self.bias.val(), self.recurrent.val());
        let device = wr.device();
        let mut h = Tensor::<3>::zeros([2, b, hs], &device);
        let mut c = Tensor::<3>::zeros([2, b, hs], &device);
        for step in 0..t {
            let xs = both.clone().narrow(0, step, 1).reshape([2, b, d]);
            let g = xs.matmul(wi.clone()) + bias.clone() + h.matmul(wr.clone());
            (h, c) = self.cell(g, c);
        }
        // [2, b, h] → [b, 2h]: forward then backward final state.
        Tensor::cat(
            vec![
                h.clone().narrow(0, 0, 1).reshape([b, hs]),
                h.narrow(0, 1, 1).reshape([b, hs]),
            ],
            1,
        )
    }
}

/// The network's raw outputs: x̂ ∈ [−1, 1] `[b]`, speed and direction logits, and the
/// in-range logit `[b]` where the network has that head.
#[derive(Debug, Clone)]
pub struct Output {
    pub x: Tensor<1>,
    pub speed: Tensor<2>,
    pub direction: Tensor<2>,
    pub in_range: Option<Tensor<1>>,
}

#[derive(Module, Debug)]
pub struct WakeNet {
    pub(crate) blocks: Vec<ConvBlock>,
    pub(crate) lstm: BiLstm,
    pub(crate) dropout: Dropout,
    pub(crate) trunk: Linear,
    pub(crate) head_x: Linear,
    pub(crate) head_speed: Linear,
    pub(crate) head_dir: Linear,
    /// The in-range head (`ModelConfig::in_range_head`).
    pub(crate) head_in: Option<Linear>,
}

/// A network with the three heads: the paper's CNN-BiLSTM (`WakeNet`) and the baselines
/// (`crate::baselines`) train and score through the same code.
pub trait Net: Module + std::fmt::Debug + Sized {
    fn build(cfg: &ModelConfig, device: &Device) -> Self;
    /// `x`: normalised pressure `[b, channels, sl]`.
    fn forward(&self, x: Tensor<3>) -> Output;
    /// The hand-written engine holding this network's weights, where there is one
    /// ([`WakeNet`]; the baselines run on burn alone).
    fn engine(&self, _cfg: &ModelConfig) -> Option<FusedNet> {
        None
    }
    /// This network with an engine's weights (inference mode), where there is an engine.
    fn from_engine(_engine: &FusedNet, _device: &Device) -> Option<Self> {
        None
    }
}

impl Net for WakeNet {
    fn build(cfg: &ModelConfig, device: &Device) -> Self {
        Self::new(cfg, device)
    }
    fn forward(&self, x: Tensor<3>) -> Output {
        WakeNet::forward(self, x)
    }
    fn engine(&self, cfg: &ModelConfig) -> Option<FusedNet> {
        Some(FusedNet::from_net(self, cfg))
    }
    fn from_engine(engine: &FusedNet, device: &Device) -> Option<Self> {
        Some(engine.to_net(device))
    }
}

/// The in-range head `trunk → 1` where the configuration has it (`ModelConfig::in_range_head`).
pub fn in_range_head(cfg: &ModelConfig, device: &Device) -> Option<Linear> {
    cfg.in_range_head
        .then(|| LinearConfig::new(cfg.trunk, 1).init(device))
}

/// The heads on a trunk output `[b, trunk]` (the in-range one where there is one).
pub fn heads(
    z: Tensor<2>,
    head_x: &Linear,
    head_speed: &Linear,
    head_dir: &Linear,
    head_in: Option<&Linear>,
) -> Output {
    let [b, _] = z.dims();
    Output {
        x: head_x.forward(z.clone()).tanh().reshape([b]),
        speed: head_speed.forward(z.clone()),
        in_range: head_in.map(|h| h.forward(z.clone()).reshape([b])),
        direction: head_dir.forward(z),
    }
}

impl WakeNet {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Self {
        let mut blocks = Vec::with_capacity(cfg.conv.len());
        let mut c_in = cfg.channels;
        for &c_out in &cfg.conv {
            blocks.push(ConvBlock {
                conv: Conv1dConfig::new(c_in, c_out, cfg.kernel)
                    .with_padding(PaddingConfig1d::Same)
                    .init(device),
                bn: BatchNormConfig::new(c_out).init(device),
            });
            c_in = c_out;
        }
        Self {
            blocks,
            lstm: BiLstm::new(c_in, cfg.hidden, device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            trunk: LinearConfig::new(2 * cfg.hidden, cfg.trunk).init(device),
            head_x: LinearConfig::new(cfg.trunk, 1).init(device),
            head_speed: LinearConfig::new(cfg.trunk, cfg.speed_classes).init(device),
            head_dir: LinearConfig::new(cfg.trunk, cfg.direction_classes).init(device),
            head_in: in_range_head(cfg, device),
        }
    }

    /// `x`: normalised pressure `[b, channels, sl]`.
    pub fn forward(&self, x: Tensor<3>) -> Output {
        let mut x = x;
        for block in &self.blocks {
            x = block.forward(x);
        }
        let z = self.lstm.forward(x);
        let z = relu(self.trunk.forward(self.dropout.forward(z)));
        heads(
            z,
            &self.head_x,
            &self.head_speed,
            &self.head_dir,
            self.head_in.as_ref(),
        )
    }
}

/// Per-task losses and their weighted sum λ1·MSE(x̂) + λ2·CE(speed) + λ3·CE(direction)
/// (means over the windows inside the effective range) + BCE(in range) (the mean over every
/// window, weight 1; zero for a network without the head).
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor<1>,
    pub mse: Tensor<1>,
    pub ce_speed: Tensor<1>,
    pub ce_dir: Tensor<1>,
    pub bce_in: Tensor<1>,
}

/// Batch targets on a device: x (normalised), one-hot speed and direction, and whether each
/// window is inside the effective range (1) or beyond it (0: only the in-range head learns
/// from it).
#[derive(Debug, Clone)]
pub struct Targets {
    pub x: Tensor<1>,
    pub speed: Tensor<2>,
    pub direction: Tensor<2>,
    pub in_range: Tensor<1>,
    /// The number of windows inside the range (at least 1), x̂'s mean's divisor.
    pub n_in: f32,
    /// 1 where the speed and direction heads learn (inside the range, with a known motion:
    /// `Label::trains_motion`), 0 elsewhere.
    pub motion: Tensor<1>,
    /// The number of those windows (at least 1), the two cross-entropies' divisor.
    pub n_motion: f32,
}

impl Targets {
    /// The targets of a batch from its windows' labels.
    pub fn new(labels: &[Label], n_speed: usize, n_dir: usize, device: &Device) -> Self {
        let b = labels.len();
        let x: Vec<f32> = labels.iter().map(|l| l.x_norm).collect();
        let speed: Vec<u8> = labels.iter().map(|l| l.speed).collect();
        let dir: Vec<u8> = labels.iter().map(|l| l.dir).collect();
        let mask = |keep: fn(&Label) -> bool| -> Vec<f32> {
            labels
                .iter()
                .map(|l| f32::from(u8::from(keep(l))))
                .collect()
        };
        let (m, mm) = (mask(|l| l.in_range), mask(Label::trains_motion));
        Self {
            x: Tensor::from_data(TensorData::new(x, [b]), device),
            speed: Tensor::from_data(
                TensorData::new(one_hot(&speed, n_speed), [b, n_speed]),
                device,
            ),
            direction: Tensor::from_data(TensorData::new(one_hot(&dir, n_dir), [b, n_dir]), device),
            n_in: m.iter().sum::<f32>().max(1.0),
            in_range: Tensor::from_data(TensorData::new(m, [b]), device),
            n_motion: mm.iter().sum::<f32>().max(1.0),
            motion: Tensor::from_data(TensorData::new(mm, [b]), device),
        }
    }
}

fn one_hot(labels: &[u8], n: usize) -> Vec<f32> {
    let mut v = vec![0.0; labels.len() * n];
    for (i, &l) in labels.iter().enumerate() {
        v[i * n + usize::from(l)] = 1.0;
    }
    v
}

/// Cross-entropy of raw logits against one-hot targets: the sum over the windows `mask` keeps,
/// over `n`.
fn cross_entropy(logits: Tensor<2>, one_hot: Tensor<2>, mask: Tensor<1>, n: f32) -> Tensor<1> {
    let [b, _] = logits.dims();
    ((log_softmax(logits, 1) * one_hot).sum_dim(1).reshape([b]) * mask)
        .sum()
        .div_scalar(n)
        .neg()
}

pub fn losses(out: &Output, t: &Targets, lambda: [f64; 3]) -> Losses {
    let d = out.x.clone() - t.x.clone();
    let mse = (d.clone() * d * t.in_range.clone())
        .sum()
        .div_scalar(t.n_in);
    let ce_speed = cross_entropy(
        out.speed.clone(),
        t.speed.clone(),
        t.motion.clone(),
        t.n_motion,
    );
    let ce_dir = cross_entropy(
        out.direction.clone(),
        t.direction.clone(),
        t.motion.clone(),
        t.n_motion,
    );
    // Binary cross-entropy with logits: softplus(z) − y·z = max(z, 0) − y·z + ln(1 + e^−|z|).
    let bce_in = match &out.in_range {
        Some(z) => {
            let z = z.clone();
            (relu(z.clone()) - z.clone() * t.in_range.clone() + z.abs().neg().exp().log1p()).mean()
        }
        None => mse.clone().mul_scalar(0.0),
    };
    let total = mse.clone().mul_scalar(lambda[0])
        + ce_speed.clone().mul_scalar(lambda[1])
        + ce_dir.clone().mul_scalar(lambda[2])
        + bce_in.clone();
    Losses {
        total,
        mse,
        ce_speed,
        ce_dir,
        bce_in,
    }
}

pub use wakeline_estimate::Prediction;

/// Runs the network on `[b, channels, sl]` inputs (row-major) and decodes probabilities: on the
/// CPU with the fused engine where the network has one (see [`crate::kernels`]), otherwise with
/// burn on `device`. A caller that predicts often keeps the engine (as
/// [`crate::modelfile::LoadedModel`] does) instead of converting the weights on every call.
pub fn predict<N: Net>(
    model: &N,
    inputs: &[f32],
    cfg: &ModelConfig,
    device: &Device,
) -> Vec<Prediction> {
    if *device == Device::flex() {
        if let Some(engine) = model.engine(cfg) {
            return engine.predict(inputs);
        }
    }
    predict_burn(model, inputs, cfg, device)
}

/// [`predict`] through burn's tensor ops on `device`, whatever the network.
pub fn predict_burn<N: Net>(
    model: &N,
    inputs: &[f32],
    cfg: &ModelConfig,
    device: &Device,
) -> Vec<Prediction> {
    let b = inputs.len() / (cfg.channels * cfg.sl);
    if b == 0 {
        return Vec::new();
    }
    let x = Tensor::from_data(
        TensorData::new(
            inputs[..b * cfg.channels * cfg.sl].to_vec(),
            [b, cfg.channels, cfg.sl],
        ),
        device,
    );
    let out = model.forward(x);
    let xs = to_vec(out.x);
    let sp = to_vec(softmax(out.speed, 1));
    let dp = to_vec(softmax(out.direction, 1));
    let ip = out.in_range.map(|z| to_vec(sigmoid(z)));
    let (ns, nd) = (cfg.speed_classes, cfg.direction_classes);
    (0..b)
        .map(|i| Prediction {
            x_norm: xs[i],
            speed_probs: sp[i * ns..(i + 1) * ns].to_vec(),
            direction_probs: dp[i * nd..(i + 1) * nd].to_vec(),
            in_range: ip.as_ref().map(|p| p[i]),
        })
        .collect()
}

pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("a float tensor converts to f32")
}

/// Number of trainable scalars.
pub fn parameter_count(model: &WakeNet) -> usize {
    model.num_params()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ModelConfig {
        ModelConfig::reference(3, 64, 5, 2)
    }

    #[test]
    fn reference_size_is_about_82k_parameters() {
        let m = crate::seeded::<WakeNet>(&cfg(), &Device::flex(), 1);
        let n = parameter_count(&m);
        assert!((80_000..84_000).contains(&n), "{n} parameters");
    }

    #[test]
    fn shapes_of_the_heads() {
        let dev = Device::flex();
        let m = crate::seeded::<WakeNet>(&cfg(), &dev, 2);
        let out = m.forward(Tensor::zeros([4, 3, 64], &dev));
        assert_eq!(out.x.dims(), [4]);
        assert_eq!(out.speed.dims(), [4, 5]);
        assert_eq!(out.direction.dims(), [4, 2]);
        let p = predict(&m, &vec![0.1; 2 * 3 * 64], &cfg(), &dev);
        assert_eq!(p.len(), 2);
        for q in &p {
            assert!(q.x_norm.abs() <= 1.0);
            assert!((q.speed_probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert!((q.direction_probs.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn loss_is_the_weighted_sum_of_mse_and_cross_entropies() {
        let dev = Device::flex();
        let out = Output {
            x: Tensor::from_data(TensorData::new(vec![0.5f32, -0.5], [2]), &dev),
            speed: Tensor::zeros([2, 5], &dev),
            direction: Tensor::from_data(
                TensorData::new(vec![2.0f32, 0.0, 0.0, 2.0], [2, 2]),
                &dev,
            ),
            in_range: None,
        };
        let label = |speed, dir| Label {
            x_norm: 0.0,
            speed,
            dir,
            pass: 0,
            in_range: true,
            motion: true,
        };
        let t = Targets::new(&[label(1, 0), label(3, 0)], 5, 2, &dev);
        let l = losses(&out, &t, [2.0, 1.0, 0.5]);
        let mse = to_vec(l.mse)[0];
        let ce_s = to_vec(l.ce_speed)[0];
        let ce_d = to_vec(l.ce_dir)[0];
        assert!((mse - 0.25).abs() < 1e-6);
        assert!((ce_s - 5f32.ln()).abs() < 1e-5, "uniform logits: ln 5");
        // Row 0: correct with margin 2, row 1: wrong with margin 2.
        let expect_d = 0.5 * ((1.0 + (-2f32).exp()).ln() + (1.0 + 2f32.exp()).ln());
        assert!((ce_d - expect_d).abs() < 1e-5, "{ce_d} vs {expect_d}");
        let total = to_vec(l.total)[0];
        assert!((total - (2.0 * mse + ce_s + 0.5 * ce_d)).abs() < 1e-5);
    }

    #[test]
    fn pooling_matches_max_pool_1d() {
        use burn::nn::pool::MaxPool1dConfig;
        let dev = Device::flex();
        let x: Tensor<3> = Tensor::random([2, 4, 16], burn::tensor::Distribution::Default, &dev);
        let ours = {
            let [b, c, l] = x.dims();
            x.clone()
                .reshape([b, c, l / 2, 2])
                .max_dim(3)
                .reshape([b, c, l / 2])
        };
        let theirs = MaxPool1dConfig::new(2).init().forward(x);
        assert_eq!(to_vec(ours), to_vec(theirs));
    }

    #[test]
    fn bad_configurations_are_explained() {
        let mut c = cfg();
        c.sl = 62;
        assert!(c
            .check()
            .expect_err("62 is not a multiple of 4")
            .contains("multiple of 4"));
        assert!(cfg().check().is_ok());
    }
}
