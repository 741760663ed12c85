//! The LSTM's element-wise step (σ of three gates, tanh of the candidate, the cell update) compiled
//! twice: for the baseline target and, picked at run time, for AVX2 + FMA, where the same loops
//! vectorise 8 lanes wide. No arithmetic differs between the two (Rust never contracts a·b + c
//! into an FMA by itself), so results are identical on every x86-64 CPU.

#![allow(unsafe_code)]

use super::{sigmoid, tanh};

/// One time step for `b` rows: `g` `[b, 4h]` holds the gate pre-activations and receives the
/// activations (σ(i), σ(f), σ(o), tanh(g)); `c` `[b, h]` the cell (updated in place), `tc` its
/// tanh and `hout` the hidden state.
pub fn lstm_step(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above: the only requirement of a
        // `target_feature` function.
        unsafe { lstm_step_avx2(g, h, c, tc, hout) };
        return;
    }
    lstm_step_body(g, h, c, tc, hout);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn lstm_step_avx2(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
    lstm_step_body(g, h, c, tc, hout);
}

#[inline(always)]
fn lstm_step_body(g: &mut [f32], h: usize, c: &mut [f32], tc: &mut [f32], hout: &mut [f32]) {
    let g4 = 4 * h;
    for (((gr, cc), tr), hr) in g
        .chunks_exact_mut(g4)
        .zip(c.chunks_exact_mut(h))
        .zip(tc.chunks_exact_mut(h))
        .zip(hout.chunks_exact_mut(h))
    {
        let (sig, cand) = gr.split_at_mut(3 * h);
        for v in sig.iter_mut() {
            *v = sigmoid(*v);
        }
        for v in cand.iter_mut() {
            *v = tanh(*v);
        }
        let (i, rest) = sig.split_at(h);
        let (f, o) = rest.split_at(h);
        for j in 0..h {
            let cv = f[j] * cc[j] + i[j] * cand[j];
            let t = tanh(cv);
            cc[j] = cv;
            tr[j] = t;
            hr[j] = o[j] * t;
        }
    }
}
