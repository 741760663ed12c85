//! The training step's entry point: [`FusedNet::train_step`] compiled three times, like
//! `simd::lstm_step` and inference, for the baseline target and, picked at run time, for
//! AVX2 + FMA and AVX-512. There the element-wise loops of the forward and backward passes and
//! Adam's update vectorise 8 and 16 lanes wide; no arithmetic differs between the builds (Rust
//! never contracts a·b + c by itself). The products are `gemm`'s, which picks its own kernel.

#![allow(unsafe_code)]

use super::simd;
use super::{Adam, DropoutRng, FusedNet, StepLoss};
use crate::labels::Label;

impl FusedNet {
    /// One training step: forward and backward on the batch, burn's running-statistic update,
    /// and an Adam update at `lr`. Returns the batch's losses (before the update).
    pub fn train_step(
        &mut self,
        input: &[f32],
        labels: &[Label],
        lambda: [f64; 3],
        lr: f64,
        adam: &mut Adam,
        dropout: &mut DropoutRng,
    ) -> StepLoss {
        match simd::isa() {
            // SAFETY: `isa()` found these features on this CPU: the only requirement of a
            // `target_feature` function.
            #[cfg(target_arch = "x86_64")]
            simd::Isa::Avx512 => unsafe {
                self.train_step_avx512(input, labels, lambda, lr, adam, dropout)
            },
            #[cfg(target_arch = "x86_64")]
            simd::Isa::Avx2 => unsafe {
                self.train_step_avx2(input, labels, lambda, lr, adam, dropout)
            },
            _ => self.train_step_body(input, labels, lambda, lr, adam, dropout),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    fn train_step_avx512(
        &mut self,
        input: &[f32],
        labels: &[Label],
        lambda: [f64; 3],
        lr: f64,
        adam: &mut Adam,
        dropout: &mut DropoutRng,
    ) -> StepLoss {
        self.train_step_body(input, labels, lambda, lr, adam, dropout)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn train_step_avx2(
        &mut self,
        input: &[f32],
        labels: &[Label],
        lambda: [f64; 3],
        lr: f64,
        adam: &mut Adam,
        dropout: &mut DropoutRng,
    ) -> StepLoss {
        self.train_step_body(input, labels, lambda, lr, adam, dropout)
    }
}
