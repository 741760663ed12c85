//! The fused engine: [`WakeNet`]'s forward pass, its backward pass and the Adam step written out
//! by hand over flat `f32` buffers, with the matrix products on the `gemm` kernels burn's flex
//! backend uses for training, and on a kernel of its own for inference (`mm::rows`: a window's
//! result the same bits in any batch). It is the same network, not an approximation: the same
//! weights (read from and written back to the burn module, so the model file is unchanged), the
//! same layer arithmetic (conv "same" padding, BatchNorm with batch statistics and burn's
//! running-statistic update, ReLU, max-pool by pairs, the BiLSTM with gate order i, f, o, g,
//! dropout, the trunk and the three heads), the same loss and burn's Adam. `tests::*_match_burn`
//! compare its outputs, loss, gradients and Adam update with burn's autodiff to 1e-5.
//!
//! Why: burn 0.22 runs this network as ≈ 400 small tensor ops per training step (the LSTM alone
//! is ≈ 20 per time step and direction, each allocating, most on one core). Here a step is a
//! few dozen products plus fused element-wise loops (one pass per LSTM step for all four gates
//! and the cell), the two LSTM directions run on two threads, and large products are split over
//! the rayon pool. Deterministic: no reduction depends on thread timing (each output element of
//! a product is computed by one thread in a fixed order), and dropout draws from a seeded
//! generator.
//!
//! Layouts: activations are channel-last `[batch, length, channels]` inside the conv blocks and
//! time-major `[time, batch, features]` inside the LSTM; the input is burn's `[batch, channels,
//! length]`.

mod infer;
mod mm;
mod simd;
mod step;

pub use simd::{cap as cap_isa, isa, Isa};

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::labels::Label;
use crate::model::{to_vec, ModelConfig, Prediction, WakeNet};
use mm::{mm, Kernel, Mm, M};

/// Where one parameter tensor lies in the flat parameter vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct Span {
    at: usize,
    len: usize,
}

impl Span {
    fn range(self) -> std::ops::Range<usize> {
        self.at..self.at + self.len
    }
}

/// The parameter layout (burn's shapes, row-major).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Layout {
    /// Per conv block: weight `[c_out, c_in, k]`, bias `[c_out]`, BN gamma, beta `[c_out]`.
    conv_w: Vec<Span>,
    conv_b: Vec<Span>,
    bn_g: Vec<Span>,
    bn_b: Vec<Span>,
    /// LSTM input `[2, d, 4h]`, bias `[2, 1, 4h]`, recurrent `[2, h, 4h]`.
    wi: Span,
    lb: Span,
    wr: Span,
    /// Trunk `[2h, trunk]` + `[trunk]`; heads `[trunk, n]` + `[n]` for x (n = 1), speed, direction.
    tw: Span,
    tb: Span,
    xw: Span,
    xb: Span,
    sw: Span,
    sb: Span,
    dw: Span,
    db: Span,
    /// The in-range head `[trunk, 1]` + `[1]`, empty without one (so the layout of a network
    /// without it is the one before the head).
    iw: Span,
    ib: Span,
    total: usize,
}

impl Layout {
    fn new(cfg: &ModelConfig) -> Self {
        let mut at = 0;
        let mut take = |len: usize| {
            let s = Span { at, len };
            at += len;
            s
        };
        let (mut conv_w, mut conv_b, mut bn_g, mut bn_b) = (vec![], vec![], vec![], vec![]);
        let mut c_in = cfg.channels;
        for &c_out in &cfg.conv {
            conv_w.push(take(c_out * c_in * cfg.kernel));
            conv_b.push(take(c_out));
            bn_g.push(take(c_out));
            bn_b.push(take(c_out));
            c_in = c_out;
        }
        let h = cfg.hidden;
        let wi = take(2 * c_in * 4 * h);
        let lb = take(2 * 4 * h);
        let wr = take(2 * h * 4 * h);
        let tw = take(2 * h * cfg.trunk);
        let tb = take(cfg.trunk);
        let xw = take(cfg.trunk);
        let xb = take(1);
        let sw = take(cfg.trunk * cfg.speed_classes);
        let sb = take(cfg.speed_classes);
        let dw = take(cfg.trunk * cfg.direction_classes);
        let db = take(cfg.direction_classes);
        let ni = usize::from(cfg.in_range_head);
        let iw = take(cfg.trunk * ni);
        let ib = take(ni);
        Self {
            conv_w,
            conv_b,
            bn_g,
            bn_b,
            wi,
            lb,
            wr,
            tw,
            tb,
            xw,
            xb,
            sw,
            sb,
            dw,
            db,
            iw,
            ib,
            total: at,
        }
    }
}

/// A small seeded generator for the dropout masks (splitmix64), and for the engine's checks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DropoutRng(u64);

impl DropoutRng {
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0xd1b5_4a32_d192_ed03)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// The per-task losses of one step (x̂, speed and direction: means over the batch's windows
/// inside the range; the in-range head's: over the batch, 0 without it) and their weighted sum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLoss {
    pub total: f32,
    pub mse: f32,
    pub ce_speed: f32,
    pub ce_dir: f32,
    pub bce_in: f32,
}

/// burn's Adam (β1 0.9, β2 0.999, no weight decay) over the flat parameter vector.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    epsilon: f32,
}

impl Adam {
    const B1: f32 = 0.9;
    const B2: f32 = 0.999;

    pub fn new(n: usize, epsilon: f32) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            epsilon,
        }
    }

    /// The number of steps taken.
    pub fn steps(&self) -> i32 {
        self.t
    }

    /// Whether this state fits an engine of `n` parameters and holds possible values.
    pub fn fits(&self, n: usize) -> bool {
        self.m.len() == n
            && self.v.len() == n
            && self.t >= 0
            && self.epsilon > 0.0
            && self.m.iter().all(|x| x.is_finite())
            && self.v.iter().all(|x| x.is_finite() && *x >= 0.0)
    }

    /// One update, in burn's arithmetic: θ −= lr · m·√(1−β2ᵗ)/(1−β1ᵗ) / (√v + ε·√(1−β2ᵗ)).
    #[inline(always)]
    fn step(&mut self, lr: f32, w: &mut [f32], g: &[f32]) {
        self.t += 1;
        let bc2 = (1.0 - Self::B2.powi(self.t)).sqrt();
        let cf = bc2 / (1.0 - Self::B1.powi(self.t));
        let eps = self.epsilon * bc2;
        for (((w, &g), m), v) in w.iter_mut().zip(g).zip(&mut self.m).zip(&mut self.v) {
            *m = *m * Self::B1 + g * (1.0 - Self::B1);
            *v = *v * Self::B2 + g * g * (1.0 - Self::B2);
            *w -= lr * (*m * cf / (v.sqrt() + eps));
        }
    }
}

/// What one conv block's forward pass keeps for its backward.
#[derive(Debug, Default)]
struct BlockTape {
    /// Input length.
    l: usize,
    /// im2col of the input `[b·l, c_in·k]`.
    col: Vec<f32>,
    /// Normalised pre-activation `[b·l, c_out]`.
    xhat: Vec<f32>,
    inv_std: Vec<f32>,
    /// Post-ReLU activation `[b·l, c_out]`.
    r: Vec<f32>,
    /// Which of each pooled pair won (0 or 1) `[b·l/2, c_out]`.
    arg: Vec<u8>,
    /// The batch mean and (biased) variance per channel.
    mean: Vec<f32>,
    var: Vec<f32>,
}

/// One LSTM direction's forward record, indexed by time (not by step).
#[derive(Debug, Default)]
struct DirTape {
    /// Gate activations `[t·b, 4h]`: σ(i), σ(f), σ(o), tanh(g).
    gates: Vec<f32>,
    /// tanh of the cell after the step `[t·b, h]`.
    tc: Vec<f32>,
    /// Cell and hidden state before the step `[t·b, h]`.
    cprev: Vec<f32>,
    hprev: Vec<f32>,
}

/// Everything a forward pass in training mode keeps for the backward pass.
#[derive(Debug, Default)]
struct Tape {
    blocks: Vec<BlockTape>,
    /// The LSTM input, time-major `[t·b, d]`.
    seq: Vec<f32>,
    dirs: [DirTape; 2],
    /// `[b, 2h]`: the final states, the dropout mask (scale included), the dropped-out input.
    mask: Vec<f32>,
    z1: Vec<f32>,
    /// Trunk output after ReLU `[b, trunk]`.
    a: Vec<f32>,
    /// Outputs: x̂ `[b]`, speed and direction logits, the in-range logit `[b]` (empty without
    /// the head).
    x: Vec<f32>,
    speed: Vec<f32>,
    dir: Vec<f32>,
    in_range: Vec<f32>,
    /// Working buffers kept only for their capacity: the channel-last input and each block's
    /// pooled output, the final states `[b, 2h]`.
    input: Vec<f32>,
    pooled: Vec<Vec<f32>>,
    z0: Vec<f32>,
}

/// One LSTM direction's backward buffers (kept for their capacity).
#[derive(Debug, Default)]
struct DirBack {
    /// Gate gradients `[t·b, 4h]`, by time.
    dg: Vec<f32>,
    /// The input sequence's gradient `[t·b, d]`.
    dseq: Vec<f32>,
    /// `[dWi | db | dWr]`.
    grads: Vec<f32>,
}

/// What a step allocates, kept between steps: allocating these afresh each time (megabytes at
/// batch 256) cost a third of the time in page faults and zeroing.
#[derive(Debug, Default)]
struct Scratch {
    tape: Tape,
    infer: infer::InferBufs,
    g: Vec<f32>,
    back: [DirBack; 2],
    dy: Vec<f32>,
    /// A conv block's weights in tap-major order, and the gradient of its im2col matrix in it.
    wt: Vec<f32>,
    dcol: Vec<f32>,
    da: Vec<f32>,
    dnext: Vec<f32>,
}

/// The engine's scratch memory: a cache, not state, so it neither compares, clones nor saves.
#[derive(Default)]
struct Arena(std::sync::Mutex<Scratch>);

impl Arena {
    fn take(&self) -> Scratch {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(|e| e.into_inner()))
    }

    fn keep(&self, s: Scratch) {
        *self.0.lock().unwrap_or_else(|e| e.into_inner()) = s;
    }
}

impl Clone for Arena {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for Arena {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for Arena {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Arena")
    }
}

/// `slot`'s vector holding `n` values for the caller to overwrite every one of: kept as it is
/// when it already holds `n` (zeroing a buffer the next product overwrites cost 5 % of a pass).
fn sized<T: Copy + Default>(slot: &mut Vec<T>, n: usize) -> Vec<T> {
    let mut v = std::mem::take(slot);
    if v.len() != n {
        v.clear();
        v.resize(n, T::default());
    }
    v
}

/// `slot`'s vector (its capacity) holding `n` zeros.
fn reuse<T: Copy + Default>(slot: &mut Vec<T>, n: usize) -> Vec<T> {
    let mut v = std::mem::take(slot);
    v.clear();
    v.resize(n, T::default());
    v
}

/// e^x to within 2 ulp for |x| < 87 (Cephes' `expf`: x = n·ln 2 + r, a degree-6 polynomial
/// in r, 2ⁿ through the exponent bits), without branches or libm calls so that the loops over
/// gates vectorise; libm's scalar `expm1f` behind `tanhf` was the largest cost of a step.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³: adding and subtracting it rounds to an integer
    let x = x.clamp(-87.0, 87.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_2e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1;
    let e = p * r * r + r + 1.0;
    // n ∈ [−126, 126] after the clamp, so the biased exponent is a normal one. n is read from
    // t's bits (t = 1.5·2²³ + n exactly, its ulp being 1), not by `n as i32`: Rust's saturating
    // float-to-int conversion does not vectorise, and was a scalar conversion, compare and
    // insert per lane in every gate loop. The integer is the same, so is the result.
    e * f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 2σ(2x) − 1 (absolute error ≈ 1e-7).
#[inline(always)]
fn tanh(x: f32) -> f32 {
    2.0 / (1.0 + exp(-2.0 * x)) - 1.0
}

/// The input position a "same"-padded kernel's tap `kk` reads for output `t` (None: padding).
fn tap(t: usize, kk: usize, pad: usize, l: usize) -> Option<usize> {
    (t + kk).checked_sub(pad).filter(|&s| s < l)
}

/// `[b, c, l]` windows (burn's layout) into channel-last `[b, l, c]`.
#[inline(always)]
fn channel_last(input: &[f32], c: usize, l: usize, out: &mut [f32]) {
    for (bi, win) in input.chunks_exact(c * l).enumerate() {
        for (ci, chan) in win.chunks_exact(l).enumerate() {
            for (t, v) in chan.iter().enumerate() {
                out[(bi * l + t) * c + ci] = *v;
            }
        }
    }
}

/// The im2col of channel-last `a` `[b, l, c_in]` for a "same"-padded kernel of `k` taps:
/// row `(bi, t)` of `col` `[b·l, c_in·k]` holds tap `kk` of channel `i` at `i·k + kk`. Padding
/// taps are not written (the caller's zeros).
#[inline(always)]
fn im2col(a: &[f32], b: usize, l: usize, c_in: usize, k: usize, col: &mut [f32]) {
    let ck = c_in * k;
    for bi in 0..b {
        for t in 0..l {
            let row = &mut col[(bi * l + t) * ck..(bi * l + t + 1) * ck];
            for kk in 0..k {
                let Some(src) = tap(t, kk, k / 2, l) else {
                    continue;
                };
                let from = &a[(bi * l + src) * c_in..(bi * l + src + 1) * c_in];
                for (i, v) in from.iter().enumerate() {
                    row[i * k + kk] = *v;
                }
            }
        }
    }
}

/// The row of pooled element (`bi`, `t2`) in a block's output: time-major `[t, b]` for the last
/// block (the LSTM's layout), batch-major `[b, t]` otherwise.
fn pooled_at(last: bool, b: usize, lh: usize, bi: usize, t2: usize) -> usize {
    if last {
        t2 * b + bi
    } else {
        bi * lh + t2
    }
}

/// Adds `bias[j]` to every row of `y` (`[rows, bias.len()]`).
fn add_bias(y: &mut [f32], bias: &[f32]) {
    for row in y.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
}

/// Column sums of `g` (`[rows, out.len()]`) added to `out`.
fn add_col_sums(out: &mut [f32], g: &[f32]) {
    for row in g.chunks_exact(out.len()) {
        for (o, v) in out.iter_mut().zip(row) {
            *o += v;
        }
    }
}

/// The hand-written WakeNet: weights, BatchNorm running statistics and the thread budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusedNet {
    cfg: ModelConfig,
    lay: Layout,
    w: Vec<f32>,
    /// Per block: running mean and variance.
    running: Vec<(Vec<f32>, Vec<f32>)>,
    bn_eps: f32,
    bn_momentum: f32,
    /// Not saved: the rayon pool's size where it is loaded.
    #[serde(skip, default = "pool_threads")]
    threads: usize,
    #[serde(skip)]
    arena: Arena,
    /// The second half of a large inference batch.
    #[serde(skip)]
    arena2: Arena,
}

/// What [`check_this_cpu`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct CpuCheck {
    /// The LSTM step's path on this CPU: `avx512f+fma`, `avx2+fma`, `neon` or `scalar`.
    pub path: &'static str,
    /// Values of the LSTM step compared bit for bit with the scalar path.
    pub lstm_values: usize,
    /// Values of the rows kernel's products on the AVX-512 path compared bit for bit with the
    /// AVX2 path's (0 where the CPU has only one fused path).
    pub product_values: usize,
    /// The rows kernel's largest error against the definition (in f64), relative to
    /// the sum of the terms' magnitudes.
    pub product_rel_err: f64,
}

/// Checks that this CPU's vector paths compute what the scalar code does: the LSTM step bit for
/// bit, the rows kernel's AVX-512 path bit for bit its AVX2 path (where the CPU has both), the
/// rows kernel (rows 1–17 and 64, the recurrent shape `[r × 64]·[64 × 256]`, column
/// tails) to 1e-6 of the terms' magnitudes (it fuses multiply and add where the CPU can,
/// so it is not bitwise the scalar order). For a target the tests do not run on (the Pi's
/// aarch64, under qemu or on the robot): `wakeline-estimator check`.
pub fn check_this_cpu() -> Result<CpuCheck, String> {
    let lstm_values = simd::check(97, 64, 0x5eed)?;
    let (mut worst, mut product_values) = (0.0f64, 0);
    for (r, c) in (1..=17)
        .map(|r| (r, 256))
        .chain([(5, 80), (3, 5), (64, 32)])
    {
        let k = 64;
        let a: Vec<f32> = (0..r * k)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
            .collect();
        let b: Vec<f32> = (0..k * c)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) * 0.021)
            .collect();
        let mut got = vec![0.0; r * c];
        Kernel::Rows.mm(
            Mm::new(&mut got, r, c),
            M::new(&a, r, k),
            M::new(&b, k, c),
            false,
        );
        if isa() == Isa::Avx512 {
            let mut narrow = vec![0.0; r * c];
            mm::rows::product_on(
                Isa::Avx2,
                Mm::new(&mut narrow, r, c),
                M::new(&a, r, k),
                M::new(&b, k, c),
                false,
            );
            if let Some(at) = (0..r * c).find(|&i| got[i].to_bits() != narrow[i].to_bits()) {
                return Err(format!(
                    "the rows kernel's product [{r} × {k}]·[{k} × {c}] at {at} is {:e} on the avx512 path, {:e} on the avx2 path",
                    got[at], narrow[at]
                ));
            }
            product_values += r * c;
        }
        for i in 0..r {
            for j in 0..c {
                let (mut want, mut mag) = (0.0f64, 0.0f64);
                for q in 0..k {
                    let t = f64::from(a[i * k + q]) * f64::from(b[q * c + j]);
                    want += t;
                    mag += t.abs();
                }
                let err = (f64::from(got[i * c + j]) - want).abs() / mag.max(f64::MIN_POSITIVE);
                if err.is_nan() || err > 1e-6 {
                    return Err(format!(
                        "the rows kernel's product [{r} × {k}]·[{k} × {c}] at ({i}, {j}) is {} against {want} (relative error {err:e})",
                        got[i * c + j]
                    ));
                }
                worst = worst.max(err);
            }
        }
    }
    Ok(CpuCheck {
        path: isa().name(),
        lstm_values,
        product_values,
        product_rel_err: worst,
    })
}

fn pool_threads() -> usize {
    rayon::current_num_threads().max(1)
}

impl FusedNet {
    /// The engine of a burn module (its current weights and running statistics).
    pub fn from_net(net: &WakeNet, cfg: &ModelConfig) -> Self {
        let lay = Layout::new(cfg);
        let mut w = vec![0.0; lay.total];
        let mut put = |s: Span, v: Vec<f32>| {
            assert_eq!(v.len(), s.len, "parameter size");
            w[s.range()].copy_from_slice(&v);
        };
        let mut running = Vec::new();
        let (mut bn_eps, mut bn_momentum) = (1e-5, 0.1);
        for (j, blk) in net.blocks.iter().enumerate() {
            put(lay.conv_w[j], to_vec(blk.conv.weight.val()));
            put(lay.conv_b[j], bias_vec(&blk.conv.bias, lay.conv_b[j].len));
            put(lay.bn_g[j], to_vec(blk.bn.gamma.val()));
            put(lay.bn_b[j], to_vec(blk.bn.beta.val()));
            running.push((
                to_vec(blk.bn.running_mean.value()),
                to_vec(blk.bn.running_var.value()),
            ));
            bn_eps = blk.bn.epsilon as f32;
            bn_momentum = blk.bn.momentum as f32;
        }
        put(lay.wi, to_vec(net.lstm.input.val()));
        put(lay.lb, to_vec(net.lstm.bias.val()));
        put(lay.wr, to_vec(net.lstm.recurrent.val()));
        put(lay.tw, to_vec(net.trunk.weight.val()));
        put(lay.tb, bias_vec(&net.trunk.bias, lay.tb.len));
        put(lay.xw, to_vec(net.head_x.weight.val()));
        put(lay.xb, bias_vec(&net.head_x.bias, lay.xb.len));
        put(lay.sw, to_vec(net.head_speed.weight.val()));
        put(lay.sb, bias_vec(&net.head_speed.bias, lay.sb.len));
        put(lay.dw, to_vec(net.head_dir.weight.val()));
        put(lay.db, bias_vec(&net.head_dir.bias, lay.db.len));
        if let Some(hi) = &net.head_in {
            put(lay.iw, to_vec(hi.weight.val()));
            put(lay.ib, bias_vec(&hi.bias, lay.ib.len));
        }
        Self {
            cfg: cfg.clone(),
            lay,
            w,
            running,
            bn_eps,
            bn_momentum,
            threads: pool_threads(),
            arena: Arena::default(),
            arena2: Arena::default(),
        }
    }

    /// A burn module (inference mode) holding this engine's weights and running statistics.
    pub fn to_net(&self, device: &Device) -> WakeNet {
        // Replacing a lazily initialised parameter draws its initial values first, from burn's
        // one generator (see `crate::with_burn_rng`).
        crate::with_burn_rng(|| self.to_net_unlocked(device))
    }

    fn to_net_unlocked(&self, device: &Device) -> WakeNet {
        let net = WakeNet::new(&self.cfg, device);
        let w = &self.w;
        let t = |s: Span, shape: &[usize]| -> TensorData {
            TensorData::new(w[s.range()].to_vec(), shape.to_vec())
        };
        fn set<const D: usize>(
            p: Param<Tensor<D>>,
            d: TensorData,
            dev: &Device,
        ) -> Param<Tensor<D>> {
            p.map(|_| Tensor::from_data(d, dev))
        }
        let mut net = net;
        let mut c_in = self.cfg.channels;
        for (j, blk) in net.blocks.iter_mut().enumerate() {
            let c_out = self.cfg.conv[j];
            blk.conv.weight = set(
                blk.conv.weight.clone(),
                t(self.lay.conv_w[j], &[c_out, c_in, self.cfg.kernel]),
                device,
            );
            if let Some(b) = blk.conv.bias.take() {
                blk.conv.bias = Some(set(b, t(self.lay.conv_b[j], &[c_out]), device));
            }
            blk.bn.gamma = set(blk.bn.gamma.clone(), t(self.lay.bn_g[j], &[c_out]), device);
            blk.bn.beta = set(blk.bn.beta.clone(), t(self.lay.bn_b[j], &[c_out]), device);
            let (mean, var) = &self.running[j];
            blk.bn.running_mean = burn::module::RunningState::new(Tensor::from_data(
                TensorData::new(mean.clone(), [c_out]),
                device,
            ));
            blk.bn.running_var = burn::module::RunningState::new(Tensor::from_data(
                TensorData::new(var.clone(), [c_out]),
                device,
            ));
            c_in = c_out;
        }
        let (h, tr) = (self.cfg.hidden, self.cfg.trunk);
        let l = &mut net.lstm;
        l.input = set(l.input.clone(), t(self.lay.wi, &[2, c_in, 4 * h]), device);
        l.bias = set(l.bias.clone(), t(self.lay.lb, &[2, 1, 4 * h]), device);
        l.recurrent = set(l.recurrent.clone(), t(self.lay.wr, &[2, h, 4 * h]), device);
        let heads = [
            (&mut net.trunk, self.lay.tw, self.lay.tb, 2 * h, tr),
            (&mut net.head_x, self.lay.xw, self.lay.xb, tr, 1),
            (
                &mut net.head_speed,
                self.lay.sw,
                self.lay.sb,
                tr,
                self.cfg.speed_classes,
            ),
            (
                &mut net.head_dir,
                self.lay.dw,
                self.lay.db,
                tr,
                self.cfg.direction_classes,
            ),
        ];
        let head_in = net
            .head_in
            .as_mut()
            .map(|lin| (lin, self.lay.iw, self.lay.ib, tr, 1));
        for (lin, ws, bs, d_in, d_out) in heads.into_iter().chain(head_in) {
            lin.weight = set(lin.weight.clone(), t(ws, &[d_in, d_out]), device);
            if let Some(b) = lin.bias.take() {
                lin.bias = Some(set(b, t(bs, &[d_out]), device));
            }
        }
        net.valid()
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Why this engine (e.g. one read back from a checkpoint file) is not a well-formed
    /// network of its configuration, if it is not.
    pub fn check(&self) -> Result<(), String> {
        self.cfg.check()?;
        if self.lay != Layout::new(&self.cfg) || self.w.len() != self.lay.total {
            return Err("the parameters do not fit the configuration".into());
        }
        if self.running.len() != self.cfg.conv.len()
            || self
                .running
                .iter()
                .zip(&self.cfg.conv)
                .any(|((m, v), &c)| m.len() != c || v.len() != c)
        {
            return Err("the BatchNorm statistics do not fit the configuration".into());
        }
        let finite = self.w.iter().all(|v| v.is_finite())
            && self.running.iter().all(|(m, v)| {
                m.iter().all(|x| x.is_finite()) && v.iter().all(|x| x.is_finite() && *x >= 0.0)
            });
        if !finite || !(self.bn_eps > 0.0) || !(0.0..=1.0).contains(&self.bn_momentum) {
            return Err("non-finite or impossible values".into());
        }
        Ok(())
    }

    /// The number of trainable scalars.
    pub fn num_params(&self) -> usize {
        self.lay.total
    }

    /// Moves this network (an average of weights) toward `now` by one step of an exponential
    /// moving average: every weight and BatchNorm statistic becomes `decay·self + (1 − decay)·now`.
    /// Both must be networks of one configuration; `decay` lies in [0, 1].
    pub fn average_toward(&mut self, now: &FusedNet, decay: f32) -> Result<(), String> {
        if self.cfg != now.cfg || self.w.len() != now.w.len() {
            return Err("an average of weights needs two networks of one configuration".into());
        }
        if !(0.0..=1.0).contains(&decay) {
            return Err(format!("the average's decay {decay} is not in [0, 1]"));
        }
        let mix = |a: &mut [f32], b: &[f32]| {
            for (a, b) in a.iter_mut().zip(b) {
                *a = decay * *a + (1.0 - decay) * b;
            }
        };
        mix(&mut self.w, &now.w);
        for ((m, v), (nm, nv)) in self.running.iter_mut().zip(&now.running) {
            mix(m, nm);
            mix(v, nv);
        }
        Ok(())
    }

    /// Caps the threads products are split over (default: the rayon pool's size).
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// A fresh optimiser for this engine's parameters.
    pub fn adam(&self, epsilon: f32) -> Adam {
        Adam::new(self.lay.total, epsilon)
    }

    fn p(&self, s: Span) -> &[f32] {
        &self.w[s.range()]
    }

    /// The training forward pass over `[b, channels, sl]` inputs (row-major): BatchNorm on the
    /// batch's statistics, dropout when `dropout` is given, and the record the backward pass
    /// reads. Inference has its own pass (`infer`), on the running statistics.
    #[inline(always)]
    fn forward(
        &self,
        input: &[f32],
        b: usize,
        dropout: Option<&mut DropoutRng>,
        mut old: Tape,
        threads: usize,
    ) -> Tape {
        let cfg = &self.cfg;
        let (c0, l0, k) = (cfg.channels, cfg.sl, cfg.kernel);
        assert_eq!(input.len(), b * c0 * l0, "input size");
        let nb = cfg.conv.len();
        let mut first = sized(&mut old.input, b * l0 * c0);
        channel_last(input, c0, l0, &mut first);
        let mut pooled = std::mem::take(&mut old.pooled);
        pooled.resize_with(nb, Vec::new);
        let mut tape = Tape::default();
        let (mut c_in, mut l) = (c0, l0);
        for (j, &c_out) in cfg.conv.iter().enumerate() {
            let n = b * l;
            let ck = c_in * k;
            let mut ob = old
                .blocks
                .get_mut(j)
                .map(std::mem::take)
                .unwrap_or_default();
            let mut out_slot = if j + 1 == nb {
                std::mem::take(&mut old.seq)
            } else {
                std::mem::take(&mut pooled[j])
            };
            let a: &[f32] = if j == 0 { &first } else { &pooled[j - 1] };
            // Zeros where it is new, else as the last step of this size left it: the padding
            // taps (never written, the same for the same size) are still zero.
            let mut col = sized(&mut ob.col, n * ck);
            im2col(a, b, l, c_in, k, &mut col);
            // y = col · Wᵀ, W `[c_out, c_in·k]`.
            let mut y = sized(&mut ob.r, n * c_out);
            mm(
                Mm::new(&mut y, n, c_out),
                M::new(&col, n, ck),
                M::new(self.p(self.lay.conv_w[j]), c_out, ck).t(),
                false,
                threads,
            );
            add_bias(&mut y, self.p(self.lay.conv_b[j]));
            let (mean, var) = {
                let mut mean = vec![0.0f64; c_out];
                for row in y.chunks_exact(c_out) {
                    for (m, v) in mean.iter_mut().zip(row) {
                        *m += f64::from(*v);
                    }
                }
                let mean: Vec<f32> = mean.iter().map(|m| (m / n as f64) as f32).collect();
                let mut var = vec![0.0f64; c_out];
                for row in y.chunks_exact(c_out) {
                    for ((s, v), m) in var.iter_mut().zip(row).zip(&mean) {
                        let d = f64::from(v - m);
                        *s += d * d;
                    }
                }
                let var: Vec<f32> = var.iter().map(|s| (s / n as f64) as f32).collect();
                (mean, var)
            };
            let inv_std: Vec<f32> = var.iter().map(|v| 1.0 / (v + self.bn_eps).sqrt()).collect();
            let (gamma, beta) = (self.p(self.lay.bn_g[j]), self.p(self.lay.bn_b[j]));
            let mut r = y; // reused: xhat is written to `xhat`, the activation in place
            let mut xhat = sized(&mut ob.xhat, n * c_out);
            for (row, xr) in r.chunks_exact_mut(c_out).zip(xhat.chunks_exact_mut(c_out)) {
                let per_channel = mean.iter().zip(&inv_std).zip(gamma.iter().zip(beta));
                for ((v, x), ((m, is), (g, be))) in row.iter_mut().zip(xr).zip(per_channel) {
                    let xh = (*v - m) * is;
                    *x = xh;
                    *v = (g * xh + be).max(0.0);
                }
            }
            // Max-pool by pairs; the last block writes the LSTM's time-major layout.
            let lh = l / 2;
            let mut out = sized(&mut out_slot, b * lh * c_out);
            let mut arg = sized(&mut ob.arg, b * lh * c_out);
            for bi in 0..b {
                for t2 in 0..lh {
                    let r0 = &r[(bi * l + 2 * t2) * c_out..(bi * l + 2 * t2 + 1) * c_out];
                    let r1 = &r[(bi * l + 2 * t2 + 1) * c_out..(bi * l + 2 * t2 + 2) * c_out];
                    let o = pooled_at(j + 1 == nb, b, lh, bi, t2) * c_out;
                    let ai = (bi * lh + t2) * c_out;
                    let (out, arg) = (&mut out[o..o + c_out], &mut arg[ai..ai + c_out]);
                    for (((o, a), x0), x1) in out.iter_mut().zip(arg).zip(r0).zip(r1) {
                        let second = x1 > x0;
                        *o = if second { *x1 } else { *x0 };
                        *a = u8::from(second);
                    }
                }
            }
            tape.blocks.push(BlockTape {
                l,
                col,
                xhat,
                inv_std,
                r,
                arg,
                mean,
                var,
            });
            if j + 1 == nb {
                tape.seq = out;
            } else {
                pooled[j] = out;
            }
            c_in = c_out;
            l = lh;
        }
        tape.input = first;
        tape.pooled = pooled;
        // The BiLSTM: both directions at once on two threads when the batch is worth it.
        let (t_steps, d, h) = (l, c_in, cfg.hidden);
        let [old0, old1] = std::mem::take(&mut old.dirs);
        let seq = &tape.seq;
        let run = |dir: usize, threads: usize, old: DirTape| {
            self.lstm_forward(seq, b, t_steps, d, dir, threads, old)
        };
        let (f, r) = if threads > 1 && b >= 8 {
            rayon::join(
                || run(0, threads / 2, old0),
                || run(1, threads - threads / 2, old1),
            )
        } else {
            (run(0, threads, old0), run(1, threads, old1))
        };
        // Final states: forward then backward, [b, 2h].
        let mut z0 = reuse(&mut old.z0, b * 2 * h);
        for (dir, hfinal) in [&f.1, &r.1].into_iter().enumerate() {
            for bi in 0..b {
                z0[bi * 2 * h + dir * h..bi * 2 * h + (dir + 1) * h]
                    .copy_from_slice(&hfinal[bi * h..(bi + 1) * h]);
            }
        }
        tape.dirs = [f.0, r.0];
        let p = cfg.dropout as f32;
        let mut mask = reuse(&mut old.mask, b * 2 * h);
        mask.fill(1.0);
        if let Some(rng) = dropout.filter(|_| p > 0.0) {
            let keep = 1.0 / (1.0 - p);
            for m in &mut mask {
                *m = if rng.uniform() < p { 0.0 } else { keep };
            }
        }
        let mut z1 = reuse(&mut old.z1, b * 2 * h);
        for ((o, z), m) in z1.iter_mut().zip(&z0).zip(&mask) {
            *o = z * m;
        }
        let mut ua = reuse(&mut old.a, b * cfg.trunk);
        let heads = self.trunk_and_heads(&z1, b, &mut ua, Kernel::Packed(threads));
        tape.x = heads.x;
        tape.speed = heads.speed;
        tape.dir = heads.dir;
        tape.in_range = heads.in_range;
        tape.mask = mask;
        tape.z1 = z1;
        tape.a = ua;
        tape.z0 = z0;
        tape
    }

    /// The trunk (ReLU, into `ua` `[b, trunk]`) and the three heads on the LSTM's final states
    /// `z` `[b, 2h]` (after dropout, in training).
    fn trunk_and_heads(&self, z: &[f32], b: usize, ua: &mut [f32], kernel: Kernel) -> infer::Heads {
        let (h2, tr) = (2 * self.cfg.hidden, self.cfg.trunk);
        kernel.mm(
            Mm::new(ua, b, tr),
            M::new(z, b, h2),
            M::new(self.p(self.lay.tw), h2, tr),
            false,
        );
        add_bias(ua, self.p(self.lay.tb));
        for v in ua.iter_mut() {
            *v = v.max(0.0);
        }
        let head = |ws: Span, bs: Span, n: usize| {
            let mut o = vec![0.0; b * n];
            kernel.single().mm(
                Mm::new(&mut o, b, n),
                M::new(ua, b, tr),
                M::new(self.p(ws), tr, n),
                false,
            );
            add_bias(&mut o, self.p(bs));
            o
        };
        let mut x = head(self.lay.xw, self.lay.xb, 1);
        for v in &mut x {
            *v = tanh(*v);
        }
        infer::Heads {
            x,
            speed: head(self.lay.sw, self.lay.sb, self.cfg.speed_classes),
            dir: head(self.lay.dw, self.lay.db, self.cfg.direction_classes),
            in_range: if self.cfg.in_range_head {
                head(self.lay.iw, self.lay.ib, 1)
            } else {
                Vec::new()
            },
        }
    }

    /// One LSTM direction's input projection of every step in one product: `gates` `[rows, 4h]`
    /// = `seq` `[rows, d]` · W_i + b.
    fn lstm_project(
        &self,
        seq: &[f32],
        rows: usize,
        d: usize,
        dir: usize,
        gates: &mut [f32],
        kernel: Kernel,
    ) {
        let g4 = 4 * self.cfg.hidden;
        let wi = &self.p(self.lay.wi)[dir * d * g4..(dir + 1) * d * g4];
        kernel.mm(
            Mm::new(gates, rows, g4),
            M::new(seq, rows, d),
            M::new(wi, d, g4),
            false,
        );
        add_bias(gates, &self.p(self.lay.lb)[dir * g4..(dir + 1) * g4]);
    }

    /// One step's recurrent product: `g` `[b, 4h]` += `hcur` `[b, h]` · W_r.
    fn lstm_recur(&self, dir: usize, hcur: &[f32], b: usize, g: &mut [f32], kernel: Kernel) {
        let h = self.cfg.hidden;
        let g4 = 4 * h;
        let wr = &self.p(self.lay.wr)[dir * h * g4..(dir + 1) * h * g4];
        kernel.mm(
            Mm::new(g, b, g4),
            M::new(hcur, b, h),
            M::new(wr, h, g4),
            true,
        );
    }

    /// One LSTM direction over the time-major sequence: its record and its final state `[b, h]`.
    #[inline(always)]
    fn lstm_forward(
        &self,
        seq: &[f32],
        b: usize,
        t_steps: usize,
        d: usize,
        dir: usize,
        threads: usize,
        mut old: DirTape,
    ) -> (DirTape, Vec<f32>) {
        let h = self.cfg.hidden;
        let g4 = 4 * h;
        let rows = t_steps * b;
        let mut gates = sized(&mut old.gates, rows * g4);
        self.lstm_project(seq, rows, d, dir, &mut gates, Kernel::Packed(threads));
        let mut tc = sized(&mut old.tc, rows * h);
        let mut cprev = sized(&mut old.cprev, rows * h);
        let mut hprev = sized(&mut old.hprev, rows * h);
        let mut hcur = vec![0.0; b * h];
        let mut ccur = vec![0.0; b * h];
        for s in 0..t_steps {
            let t = if dir == 0 { s } else { t_steps - 1 - s };
            let g = &mut gates[t * b * g4..(t + 1) * b * g4];
            self.lstm_recur(dir, &hcur, b, g, Kernel::Packed(threads));
            hprev[t * b * h..(t + 1) * b * h].copy_from_slice(&hcur);
            cprev[t * b * h..(t + 1) * b * h].copy_from_slice(&ccur);
            let tct = &mut tc[t * b * h..(t + 1) * b * h];
            simd::lstm_step(g, h, &mut ccur, tct, &mut hcur);
        }
        (
            DirTape {
                gates,
                tc,
                cprev,
                hprev,
            },
            hcur,
        )
    }

    /// One LSTM direction's backward: gradients of its input weights, bias and recurrent
    /// weights (in that order, concatenated) and of its input sequence `[t·b, d]`.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn lstm_backward(
        &self,
        tape: &DirTape,
        seq: &[f32],
        dh_final: Vec<f32>,
        b: usize,
        t_steps: usize,
        d: usize,
        dir: usize,
        threads: usize,
        mut bufs: DirBack,
    ) -> DirBack {
        let h = self.cfg.hidden;
        let g4 = 4 * h;
        let wi = &self.p(self.lay.wi)[dir * d * g4..(dir + 1) * d * g4];
        let wr = &self.p(self.lay.wr)[dir * h * g4..(dir + 1) * h * g4];
        let rows = t_steps * b;
        let mut dg = sized(&mut bufs.dg, rows * g4);
        let mut dh = dh_final;
        let mut dc = vec![0.0; b * h];
        for s in (0..t_steps).rev() {
            let t = if dir == 0 { s } else { t_steps - 1 - s };
            let gates = &tape.gates[t * b * g4..(t + 1) * b * g4];
            let tct = &tape.tc[t * b * h..(t + 1) * b * h];
            let cp = &tape.cprev[t * b * h..(t + 1) * b * h];
            let dgt = &mut dg[t * b * g4..(t + 1) * b * g4];
            let per_row = gates
                .chunks_exact(g4)
                .zip(dgt.chunks_exact_mut(g4))
                .zip(tct.chunks_exact(h).zip(cp.chunks_exact(h)))
                .zip(dh.chunks_exact(h).zip(dc.chunks_exact_mut(h)));
            for (((gr, dr), (tcr, cpr)), (dhr, dcr)) in per_row {
                let (gi, rest) = gr.split_at(h);
                let (gf, rest) = rest.split_at(h);
                let (go, gc) = rest.split_at(h);
                let (di, rest) = dr.split_at_mut(h);
                let (df, rest) = rest.split_at_mut(h);
                let (dout, dcand) = rest.split_at_mut(h);
                let gate = gi.iter().zip(gf).zip(go.iter().zip(gc));
                let grad = di
                    .iter_mut()
                    .zip(df.iter_mut())
                    .zip(dout.iter_mut().zip(dcand));
                let state = tcr.iter().zip(cpr).zip(dhr.iter().zip(dcr.iter_mut()));
                for ((((i, f), (o, cand)), ((d_i, d_f), (d_o, d_c))), ((tcv, cpv), (dhv, dcq))) in
                    gate.zip(grad).zip(state)
                {
                    let dcv = *dcq + dhv * o * (1.0 - tcv * tcv);
                    *d_i = dcv * cand * i * (1.0 - i);
                    *d_f = dcv * cpv * f * (1.0 - f);
                    *d_o = dhv * tcv * o * (1.0 - o);
                    *d_c = dcv * i * (1.0 - cand * cand);
                    *dcq = dcv * f;
                }
            }
            if s > 0 {
                // dh_{prev} = dG · Wrᵀ
                mm(
                    Mm::new(&mut dh, b, h),
                    M::new(dgt, b, g4),
                    M::new(wr, h, g4).t(),
                    false,
                    threads,
                );
            }
        }
        // [dWi (d·4h) | db (4h) | dWr (h·4h)]
        let mut grads = reuse(&mut bufs.grads, d * g4 + g4 + h * g4);
        let (gwi, rest) = grads.split_at_mut(d * g4);
        let (gb, gwr) = rest.split_at_mut(g4);
        mm(
            Mm::new(gwi, d, g4),
            M::new(seq, rows, d).t(),
            M::new(&dg, rows, g4),
            false,
            threads,
        );
        add_col_sums(gb, &dg);
        mm(
            Mm::new(gwr, h, g4),
            M::new(&tape.hprev, rows, h).t(),
            M::new(&dg, rows, g4),
            false,
            threads,
        );
        let mut dseq = sized(&mut bufs.dseq, rows * d);
        mm(
            Mm::new(&mut dseq, rows, d),
            M::new(&dg, rows, g4),
            M::new(wi, d, g4).t(),
            false,
            threads,
        );
        DirBack { dg, dseq, grads }
    }

    /// Losses and the gradient of the weighted loss for one batch (training mode), and the
    /// batch statistics the step would fold into the running ones. Inlined into
    /// `train_step_body`, so each of `train_step`'s builds has its own copy.
    #[inline(always)]
    fn loss_and_grad(
        &self,
        input: &[f32],
        labels: &[Label],
        lambda: [f64; 3],
        dropout: Option<&mut DropoutRng>,
        mut s: Scratch,
    ) -> (StepLoss, Scratch) {
        let cfg = &self.cfg;
        let b = labels.len();
        let tape = self.forward(input, b, dropout, std::mem::take(&mut s.tape), self.threads);
        let (ns, nd, tr, h) = (
            cfg.speed_classes,
            cfg.direction_classes,
            cfg.trunk,
            cfg.hidden,
        );
        let lay = &self.lay;
        let mut g = reuse(&mut s.g, lay.total);
        // x̂ learns from the windows inside the range, speed and direction from those of them
        // with a known motion (`Label::trains_motion`; each mean's divisor is its own count:
        // all of them when every window qualifies, the arithmetic before the in-range head);
        // the in-range head from every window.
        let bf = labels.iter().filter(|l| l.in_range).count().max(1) as f32;
        let bm = labels.iter().filter(|l| l.trains_motion()).count().max(1) as f32;
        let (l0, l1, l2) = (lambda[0] as f32, lambda[1] as f32, lambda[2] as f32);
        // Losses and the heads' output gradients.
        let mut mse = 0.0f32;
        let mut dhx = vec![0.0; b];
        for (i, lab) in labels.iter().enumerate() {
            if !lab.in_range {
                continue;
            }
            let x = tape.x[i];
            let e = x - lab.x_norm;
            mse += e * e;
            dhx[i] = l0 * 2.0 * e / bf * (1.0 - x * x);
        }
        mse /= bf;
        let ce = |logits: &[f32], n: usize, pick: &dyn Fn(&Label) -> u8, w: f32| {
            let mut loss = 0.0f32;
            let mut d = vec![0.0; b * n];
            for (i, lab) in labels.iter().enumerate() {
                if !lab.trains_motion() {
                    continue;
                }
                let row = &logits[i * n..(i + 1) * n];
                let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let se: f32 = row.iter().map(|v| exp(v - mx)).sum();
                let lse = mx + se.ln();
                let y = usize::from(pick(lab));
                loss -= row[y] - lse;
                for c in 0..n {
                    let p = exp(row[c] - lse);
                    d[i * n + c] = w * (p - if c == y { 1.0 } else { 0.0 }) / bm;
                }
            }
            (loss / bm, d)
        };
        let (ce_s, dls) = ce(&tape.speed, ns, &|l| l.speed, l1);
        let (ce_d, dld) = ce(&tape.dir, nd, &|l| l.dir, l2);
        // The in-range head: binary cross-entropy with logits, softplus(z) − y·z, mean over the
        // batch; its gradient σ(z) − y.
        let mut bce = 0.0f32;
        let mut dli = vec![0.0; tape.in_range.len()];
        for ((z, lab), d) in tape.in_range.iter().zip(labels).zip(&mut dli) {
            let y = f32::from(u8::from(lab.in_range));
            bce += z.max(0.0) - z * y + (-z.abs()).exp().ln_1p();
            *d = (sigmoid(*z) - y) / b as f32;
        }
        bce /= b as f32;
        let loss = StepLoss {
            total: l0 * mse + l1 * ce_s + l2 * ce_d + bce,
            mse,
            ce_speed: ce_s,
            ce_dir: ce_d,
            bce_in: bce,
        };
        // Heads.
        let mut da = vec![0.0; b * tr];
        let head_in = (!dli.is_empty()).then_some((lay.iw, lay.ib, 1, &dli));
        for (ws, bs, n, dout) in [
            (lay.xw, lay.xb, 1, &dhx),
            (lay.sw, lay.sb, ns, &dls),
            (lay.dw, lay.db, nd, &dld),
        ]
        .into_iter()
        .chain(head_in)
        {
            mm(
                Mm::new(&mut g[ws.range()], tr, n),
                M::new(&tape.a, b, tr).t(),
                M::new(dout, b, n),
                false,
                1,
            );
            add_col_sums(&mut g[bs.range()], dout);
            mm(
                Mm::new(&mut da, b, tr),
                M::new(dout, b, n),
                M::new(self.p(ws), tr, n).t(),
                true,
                1,
            );
        }
        // Trunk (ReLU).
        for (d, a) in da.iter_mut().zip(&tape.a) {
            if *a <= 0.0 {
                *d = 0.0;
            }
        }
        mm(
            Mm::new(&mut g[lay.tw.range()], 2 * h, tr),
            M::new(&tape.z1, b, 2 * h).t(),
            M::new(&da, b, tr),
            false,
            self.threads,
        );
        add_col_sums(&mut g[lay.tb.range()], &da);
        let mut dz = vec![0.0; b * 2 * h];
        mm(
            Mm::new(&mut dz, b, 2 * h),
            M::new(&da, b, tr),
            M::new(self.p(lay.tw), 2 * h, tr).t(),
            false,
            self.threads,
        );
        for (d, m) in dz.iter_mut().zip(&tape.mask) {
            *d *= m;
        }
        // The BiLSTM.
        let nbk = cfg.conv.len();
        let d = *cfg.conv.last().expect("checked: at least one conv block");
        let t_steps = cfg.sl >> nbk;
        let dh_of = |dir: usize| -> Vec<f32> {
            let mut v = vec![0.0; b * h];
            for bi in 0..b {
                v[bi * h..(bi + 1) * h]
                    .copy_from_slice(&dz[bi * 2 * h + dir * h..bi * 2 * h + (dir + 1) * h]);
            }
            v
        };
        let threads = self.threads;
        let back = |dir: usize, th: usize, bufs: DirBack| {
            self.lstm_backward(
                &tape.dirs[dir],
                &tape.seq,
                dh_of(dir),
                b,
                t_steps,
                d,
                dir,
                th,
                bufs,
            )
        };
        let [b0, b1] = std::mem::take(&mut s.back);
        let (bf_, br) = if threads > 1 && b >= 8 {
            rayon::join(
                || back(0, threads / 2, b0),
                || back(1, threads - threads / 2, b1),
            )
        } else {
            (back(0, threads, b0), back(1, threads, b1))
        };
        let g4 = 4 * h;
        for (dir, gd) in [&bf_.grads, &br.grads].into_iter().enumerate() {
            let (gwi, rest) = gd.split_at(d * g4);
            let (gb, gwr) = rest.split_at(g4);
            g[lay.wi.at + dir * d * g4..lay.wi.at + (dir + 1) * d * g4].copy_from_slice(gwi);
            g[lay.lb.at + dir * g4..lay.lb.at + (dir + 1) * g4].copy_from_slice(gb);
            g[lay.wr.at + dir * h * g4..lay.wr.at + (dir + 1) * h * g4].copy_from_slice(gwr);
        }
        let mut dnext = sized(&mut s.dnext, bf_.dseq.len());
        for ((o, a), b) in dnext.iter_mut().zip(&bf_.dseq).zip(&br.dseq) {
            *o = a + b;
        }
        s.back = [bf_, br];
        // Conv blocks, last first. `dnext` is the gradient of the block's pooled output.
        let k = cfg.kernel;
        let pad = k / 2;
        for j in (0..nbk).rev() {
            let bt = &tape.blocks[j];
            let c_out = cfg.conv[j];
            let c_in = if j == 0 {
                cfg.channels
            } else {
                cfg.conv[j - 1]
            };
            let l = bt.l;
            let lh = l / 2;
            let n = b * l;
            // Un-pool and ReLU: each pair's gradient to the position that won the max, where its
            // activation is positive; zero elsewhere. Every position is written: the length is
            // even (`ModelConfig::check`: sl is a multiple of 2 per block).
            assert_eq!(l % 2, 0, "a block's length is even");
            let mut dy = sized(&mut s.dy, n * c_out);
            for bi in 0..b {
                for t2 in 0..lh {
                    let src = pooled_at(j + 1 == nbk, b, lh, bi, t2) * c_out;
                    let (dn, arg) = (
                        &dnext[src..src + c_out],
                        &bt.arg[(bi * lh + t2) * c_out..(bi * lh + t2 + 1) * c_out],
                    );
                    for second in 0..2u8 {
                        let q = (bi * l + 2 * t2 + usize::from(second)) * c_out;
                        let (dyr, rr) = (&mut dy[q..q + c_out], &bt.r[q..q + c_out]);
                        for (((d, r), a), g) in dyr.iter_mut().zip(rr).zip(arg).zip(dn) {
                            *d = if *a == second && *r > 0.0 { *g } else { 0.0 };
                        }
                    }
                }
            }
            // BatchNorm (batch statistics): dy holds dL/dz; turn it into dL/d(conv output).
            let gamma = self.p(lay.bn_g[j]);
            let mut sum_dz = vec![0.0f32; c_out];
            let mut sum_dzx = vec![0.0f32; c_out];
            for (row, xr) in dy.chunks_exact(c_out).zip(bt.xhat.chunks_exact(c_out)) {
                for (((sz, szx), v), x) in sum_dz.iter_mut().zip(&mut sum_dzx).zip(row).zip(xr) {
                    *sz += v;
                    *szx += v * x;
                }
            }
            g[lay.bn_g[j].range()].copy_from_slice(&sum_dzx);
            g[lay.bn_b[j].range()].copy_from_slice(&sum_dz);
            let nf = n as f32;
            // γ·σ⁻¹/n per channel, computed as the per-element expression did: the same bits.
            let scale: Vec<f32> = gamma
                .iter()
                .zip(&bt.inv_std)
                .map(|(g, is)| g * is / nf)
                .collect();
            for (row, xr) in dy.chunks_exact_mut(c_out).zip(bt.xhat.chunks_exact(c_out)) {
                let per_channel = scale.iter().zip(&sum_dz).zip(&sum_dzx);
                for ((v, x), ((sc, sz), szx)) in row.iter_mut().zip(xr).zip(per_channel) {
                    *v = sc * (nf * *v - sz - x * szx);
                }
            }
            // Conv: dW = dyᵀ · col, db = Σ dy, dcol = dy · W.
            let ck = c_in * k;
            mm(
                Mm::new(&mut g[lay.conv_w[j].range()], c_out, ck),
                M::new(&dy, n, c_out).t(),
                M::new(&bt.col, n, ck),
                false,
                self.threads,
            );
            add_col_sums(&mut g[lay.conv_b[j].range()], &dy);
            if j == 0 {
                s.dy = dy;
                break;
            }
            // dcol = dy · W with W's columns in tap-major order (`[c_out, k, c_in]`, not burn's
            // `[c_out, c_in, k]`), so that each tap's gradient is a contiguous row of c_in.
            let w = self.p(lay.conv_w[j]);
            let mut wt = sized(&mut s.wt, c_out * ck);
            for (to, from) in wt.chunks_exact_mut(ck).zip(w.chunks_exact(ck)) {
                for (i, taps) in from.chunks_exact(k).enumerate() {
                    for (kk, v) in taps.iter().enumerate() {
                        to[kk * c_in + i] = *v;
                    }
                }
            }
            let mut dcol = sized(&mut s.dcol, n * ck);
            mm(
                Mm::new(&mut dcol, n, ck),
                M::new(&dy, n, c_out),
                M::new(&wt, c_out, ck),
                false,
                self.threads,
            );
            s.wt = wt;
            // col2im into the previous block's pooled output, channel-last [b, l, c_in].
            let mut da = reuse(&mut s.da, n * c_in);
            for bi in 0..b {
                for t in 0..l {
                    let row = &dcol[(bi * l + t) * ck..(bi * l + t + 1) * ck];
                    for (kk, from) in row.chunks_exact(c_in).enumerate() {
                        let Some(src) = tap(t, kk, pad, l) else {
                            continue;
                        };
                        let to = &mut da[(bi * l + src) * c_in..(bi * l + src + 1) * c_in];
                        for (v, d) in to.iter_mut().zip(from) {
                            *v += d;
                        }
                    }
                }
            }
            s.dy = dy;
            s.dcol = dcol;
            s.da = std::mem::replace(&mut dnext, da);
        }
        s.dnext = dnext;
        s.g = g;
        s.tape = tape;
        (loss, s)
    }

    /// The step `train_step` runs (`step.rs` picks the build for this CPU).
    #[inline(always)]
    fn train_step_body(
        &mut self,
        input: &[f32],
        labels: &[Label],
        lambda: [f64; 3],
        lr: f64,
        adam: &mut Adam,
        dropout: &mut DropoutRng,
    ) -> StepLoss {
        let scratch = self.arena.take();
        let (loss, scratch) = self.loss_and_grad(input, labels, lambda, Some(dropout), scratch);
        let m = self.bn_momentum;
        for (run, bt) in self.running.iter_mut().zip(&scratch.tape.blocks) {
            for (r, v) in run.0.iter_mut().zip(&bt.mean) {
                *r = *r * (1.0 - m) + v * m;
            }
            for (r, v) in run.1.iter_mut().zip(&bt.var) {
                *r = *r * (1.0 - m) + v * m;
            }
        }
        adam.step(lr as f32, &mut self.w, &scratch.g);
        self.arena.keep(scratch);
        loss
    }

    /// Inference (running statistics, no dropout) on `[b, channels, sl]` inputs: decoded
    /// predictions, as [`crate::model::predict`] gives them.
    pub fn predict(&self, inputs: &[f32]) -> Vec<Prediction> {
        let per = self.cfg.channels * self.cfg.sl;
        let b = inputs.len() / per;
        if b == 0 {
            return Vec::new();
        }
        let run = |x: &[f32], n: usize, arena: &Arena, threads: usize| {
            let mut scratch = arena.take();
            let heads = self.infer(x, n, &mut scratch.infer, threads);
            arena.keep(scratch);
            decode(
                &heads,
                n,
                self.cfg.speed_classes,
                self.cfg.direction_classes,
            )
        };
        // Any batch of two or more in two halves, one per thread (inference has no batch
        // statistics, so the halves are independent): every stage runs on both cores, not only
        // the products, and each half's products run on one thread (splitting a product of a
        // small batch over rayon cost more than it saved: `benches/batch_sweep.rs`).
        if self.threads > 1 && b >= 2 {
            let half = b / 2;
            let (xa, xb) = inputs[..b * per].split_at(half * per);
            let t = self.threads;
            let (mut a, bb) = rayon::join(
                || run(xa, half, &self.arena, t / 2),
                || run(xb, b - half, &self.arena2, t - t / 2),
            );
            a.extend(bb);
            a
        } else {
            run(&inputs[..b * per], b, &self.arena, self.threads)
        }
    }
}

/// The decoded predictions of a forward pass over `b` windows.
fn decode(tape: &infer::Heads, b: usize, ns: usize, nd: usize) -> Vec<Prediction> {
    let softmax = |row: &[f32]| -> Vec<f32> {
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = row.iter().map(|v| exp(v - mx)).collect();
        let s: f32 = e.iter().sum();
        e.iter().map(|v| v / s).collect()
    };
    (0..b)
        .map(|i| Prediction {
            x_norm: tape.x[i],
            speed_probs: softmax(&tape.speed[i * ns..(i + 1) * ns]),
            direction_probs: softmax(&tape.dir[i * nd..(i + 1) * nd]),
            in_range: tape.in_range.get(i).map(|&z| sigmoid(z)),
        })
        .collect()
}

fn bias_vec(b: &Option<Param<Tensor<1>>>, len: usize) -> Vec<f32> {
    b.as_ref()
        .map_or_else(|| vec![0.0; len], |p| to_vec(p.val()))
}

#[cfg(test)]
mod tests;
