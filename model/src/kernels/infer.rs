//! The forward pass for inference alone: the same network as [`FusedNet::forward`] with the
//! running statistics, without the record a backward pass needs. BatchNorm is folded into its
//! convolution (`W' = W·γ/σ`, `b' = (b − μ)·γ/σ + β`), ReLU into the max-pool (`max(relu a,
//! relu b) = relu max(a, b)`), and the LSTM keeps only its current state instead of every
//! step's gates, cells and states. `tests::inference_matches_burn` holds it to burn's forward.

#![allow(unsafe_code)]

use super::mm::{Kernel, Mm, M};
use super::{channel_last, im2col, pooled_at, simd, sized, FusedNet};

/// The buffers of one inference pass, kept between calls for their capacity.
#[derive(Debug, Default)]
pub(super) struct InferBufs {
    input: Vec<f32>,
    /// Per block: the im2col of its input (its padding taps stay zero between calls of one
    /// batch size), its folded weights (transposed) and bias.
    cols: Vec<Vec<f32>>,
    ws: Vec<Vec<f32>>,
    biases: Vec<Vec<f32>>,
    y: Vec<f32>,
    /// Each block's pooled output (the last one time-major, the LSTM's input).
    pooled: Vec<Vec<f32>>,
    /// The LSTM's, per direction (the two run on two threads for a single window).
    dirs: [DirBufs; 2],
    z: Vec<f32>,
    a: Vec<f32>,
}

/// One LSTM direction's buffers: every step's gates, and the current tanh(cell), hidden state
/// and cell.
#[derive(Debug, Default)]
struct DirBufs {
    gates: Vec<f32>,
    tc: Vec<f32>,
    h: Vec<f32>,
    c: Vec<f32>,
}

/// The three heads' raw outputs of `b` windows: x̂ (after tanh), speed and direction logits.
pub(super) struct Heads {
    pub x: Vec<f32>,
    pub speed: Vec<f32>,
    pub dir: Vec<f32>,
    /// The in-range logit (empty without the head).
    pub in_range: Vec<f32>,
}

impl FusedNet {
    /// Compiled three times, like `simd::lstm_step`: for the baseline target and, picked at run
    /// time, for AVX2 + FMA and AVX-512, where the element-wise loops (layout changes, the
    /// folded bias, ReLU and pool) vectorise 8 and 16 lanes wide. No arithmetic differs
    /// between them.
    pub(super) fn infer(
        &self,
        input: &[f32],
        b: usize,
        bufs: &mut InferBufs,
        threads: usize,
    ) -> Heads {
        match super::simd::isa() {
            // SAFETY: `isa()` found these features on this CPU: the only requirement of a
            // `target_feature` function.
            #[cfg(target_arch = "x86_64")]
            super::simd::Isa::Avx512 => unsafe { self.infer_avx512(input, b, bufs, threads) },
            #[cfg(target_arch = "x86_64")]
            super::simd::Isa::Avx2 => unsafe { self.infer_avx2(input, b, bufs, threads) },
            _ => self.infer_body(input, b, bufs, threads),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn infer_avx512(&self, input: &[f32], b: usize, bufs: &mut InferBufs, threads: usize) -> Heads {
        self.infer_body(input, b, bufs, threads)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn infer_avx2(&self, input: &[f32], b: usize, bufs: &mut InferBufs, threads: usize) -> Heads {
        self.infer_body(input, b, bufs, threads)
    }

    #[inline(always)]
    fn infer_body(&self, input: &[f32], b: usize, bufs: &mut InferBufs, threads: usize) -> Heads {
        let cfg = &self.cfg;
        let (c0, l0, k) = (cfg.channels, cfg.sl, cfg.kernel);
        assert_eq!(input.len(), b * c0 * l0, "input size");
        let nb = cfg.conv.len();
        let mut first = sized(&mut bufs.input, b * l0 * c0);
        channel_last(input, c0, l0, &mut first);
        let mut pooled = std::mem::take(&mut bufs.pooled);
        pooled.resize_with(nb, Vec::new);
        bufs.cols.resize_with(nb, Vec::new);
        bufs.ws.resize_with(nb, Vec::new);
        bufs.biases.resize_with(nb, Vec::new);
        let (mut c_in, mut l) = (c0, l0);
        for (j, &c_out) in cfg.conv.iter().enumerate() {
            let n = b * l;
            let ck = c_in * k;
            let a: &[f32] = if j == 0 { &first } else { &pooled[j - 1] };
            // Zeros where it is new, else as the last call of this size left it: the padding taps
            // (never written, the same for the same size) are still zero.
            let mut col = sized(&mut bufs.cols[j], n * ck);
            im2col(a, b, l, c_in, k, &mut col);
            // BatchNorm folded into the convolution.
            let (mean, var) = &self.running[j];
            let (gamma, beta) = (self.p(self.lay.bn_g[j]), self.p(self.lay.bn_b[j]));
            let (w, cb) = (self.p(self.lay.conv_w[j]), self.p(self.lay.conv_b[j]));
            // Transposed, `[c_in·k, c_out]`, for the rows kernel's row-major operand.
            let mut wf = sized(&mut bufs.ws[j], ck * c_out);
            let mut bf = sized(&mut bufs.biases[j], c_out);
            for c in 0..c_out {
                let s = gamma[c] / (var[c] + self.bn_eps).sqrt();
                for (q, v) in w[c * ck..(c + 1) * ck].iter().enumerate() {
                    wf[q * c_out + c] = v * s;
                }
                bf[c] = (cb[c] - mean[c]) * s + beta[c];
            }
            let mut y = sized(&mut bufs.y, n * c_out);
            Kernel::Rows.mm(
                Mm::new(&mut y, n, c_out),
                M::new(&col, n, ck),
                M::new(&wf, ck, c_out),
                false,
            );
            bufs.cols[j] = col;
            bufs.ws[j] = wf;
            // Bias, ReLU and max-pool by pairs in one pass; the last block writes the LSTM's
            // time-major layout.
            let lh = l / 2;
            let last = j + 1 == nb;
            let mut out = sized(&mut pooled[j], b * lh * c_out);
            for bi in 0..b {
                for t2 in 0..lh {
                    let r0 = &y[(bi * l + 2 * t2) * c_out..(bi * l + 2 * t2 + 1) * c_out];
                    let r1 = &y[(bi * l + 2 * t2 + 1) * c_out..(bi * l + 2 * t2 + 2) * c_out];
                    let o = pooled_at(last, b, lh, bi, t2) * c_out;
                    for (((d, y0), y1), bb) in out[o..o + c_out].iter_mut().zip(r0).zip(r1).zip(&bf)
                    {
                        *d = ((y0 + bb).max(y1 + bb)).max(0.0);
                    }
                }
            }
            bufs.y = y;
            bufs.biases[j] = bf;
            pooled[j] = out;
            c_in = c_out;
            l = lh;
        }
        bufs.input = first;
        // The BiLSTM: final states [b, 2h], forward then backward. A batch of two or more is
        // already split in two halves, one per core, by `predict`; a single window runs its
        // two directions on two threads, except on AVX-512, where both on one thread cost
        // less than handing one to the other core (`batch_sweep --sizes 1`, three interleaved
        // pairs: 34–37 µs on one thread, 40–49 on two; on AVX2 54–61 against 47–56).
        let (t_steps, d, h) = (l, c_in, cfg.hidden);
        let seq = &pooled[nb - 1];
        let [mut d0, mut d1] = std::mem::take(&mut bufs.dirs);
        if threads > 1 && b == 1 && simd::isa() != simd::Isa::Avx512 {
            rayon::join(
                || self.lstm_infer(seq, b, t_steps, d, 0, &mut d0),
                || self.lstm_infer(seq, b, t_steps, d, 1, &mut d1),
            );
        } else {
            self.lstm_infer(seq, b, t_steps, d, 0, &mut d0);
            self.lstm_infer(seq, b, t_steps, d, 1, &mut d1);
        }
        let mut z = sized(&mut bufs.z, b * 2 * h);
        for (dir, db) in [&d0, &d1].into_iter().enumerate() {
            for bi in 0..b {
                z[bi * 2 * h + dir * h..bi * 2 * h + (dir + 1) * h]
                    .copy_from_slice(&db.h[bi * h..(bi + 1) * h]);
            }
        }
        bufs.dirs = [d0, d1];
        // Dropout is the identity here; the trunk, then the heads.
        let mut ua = sized(&mut bufs.a, b * cfg.trunk);
        let heads = self.trunk_and_heads(&z, b, &mut ua, Kernel::Rows);
        bufs.z = z;
        bufs.a = ua;
        bufs.pooled = pooled;
        heads
    }

    /// One LSTM direction over the time-major sequence `[t·b, d]`, on one thread: its final
    /// hidden state is left in `db.h` `[b, h]`.
    fn lstm_infer(
        &self,
        seq: &[f32],
        b: usize,
        t_steps: usize,
        d: usize,
        dir: usize,
        db: &mut DirBufs,
    ) {
        let h = self.cfg.hidden;
        let g4 = 4 * h;
        let rows = t_steps * b;
        let mut gates = sized(&mut db.gates, rows * g4);
        let mut tc = sized(&mut db.tc, b * h);
        let mut hcur = sized(&mut db.h, b * h);
        let mut ccur = sized(&mut db.c, b * h);
        self.lstm_project(seq, rows, d, dir, &mut gates, Kernel::Rows);
        hcur.fill(0.0);
        ccur.fill(0.0);
        for s in 0..t_steps {
            let t = if dir == 0 { s } else { t_steps - 1 - s };
            let g = &mut gates[t * b * g4..(t + 1) * b * g4];
            self.lstm_recur(dir, &hcur, b, g, Kernel::Rows);
            simd::lstm_step(g, h, &mut ccur, &mut tc, &mut hcur);
        }
        *db = DirBufs {
            gates,
            tc,
            h: hcur,
            c: ccur,
        };
    }
}
