//! The network and its file: the CNN-BiLSTM multi-output model in burn (and the baselines behind
//! the same [`model::Net`] trait), its hand-written CPU kernels (`kernels`: forward, backward and Adam of the fused engine), the model record and
//! its admission, input normalisation, the labels it is trained on, and the paper's metrics.
//!
//! Shared by the live estimator (which runs a model) and the trainer (which makes one); depends
//! on the schema, the estimation chain (`wakeline-estimate`: what the model's file configures of
//! it), the trust crate and burn only.

pub mod baselines;
pub mod kernels;
pub mod labels;
pub mod metrics;
pub mod model;
pub mod modelfile;
pub mod norm;
pub mod recipe;

pub use labels::{paper_labels, Label};
pub use model::{ModelConfig, Net, Prediction, WakeNet};
pub use norm::Norm;

/// The CPU device (burn's flex backend).
pub fn cpu() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}

/// burn draws every random number (initial weights, its dropout masks) from one generator per
/// process, which `Device::seed` replaces. Two threads that each seed it and then draw from it
/// (two trainings of one experiment, or two tests) interleave their draws, and neither gets the
/// weights its seed names. Every use of that generator here (a seeded one from the seeding
/// through the last draw, and every network built, which draws its initial weights) runs `f`
/// under this lock. Re-entrant: a thread holding it runs `f` at once.
pub fn with_burn_rng<T>(f: impl FnOnce() -> T) -> T {
    use std::cell::Cell;
    static BURN_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    thread_local!(static HELD: Cell<bool> = const { Cell::new(false) });
    if HELD.with(Cell::get) {
        return f();
    }
    let _held = BURN_RNG.lock().unwrap_or_else(|e| e.into_inner());
    HELD.with(|h| h.set(true));
    struct Release;
    impl Drop for Release {
        fn drop(&mut self) {
            HELD.with(|h| h.set(false));
        }
    }
    let _release = Release;
    f()
}

/// A network built from burn's generator seeded with `seed`, the same in every thread. burn
/// initialises a parameter lazily, where it is first read, so every parameter is read here, under
/// the lock, in the module's order.
pub fn seeded<N: Net>(cfg: &ModelConfig, device: &burn::tensor::Device, seed: u64) -> N {
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Tensor;
    struct Touch;
    impl ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    with_burn_rng(|| {
        device.seed(seed);
        let net = N::build(cfg, device);
        net.visit(&mut Touch);
        net
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::FusedNet;

    fn small() -> ModelConfig {
        let mut m = ModelConfig::reference(3, 32, 5, 2);
        m.conv = vec![8, 16];
        m.hidden = 16;
        m.trunk = 16;
        m
    }

    /// Two trainings in one process (an experiment's, or two tests) seed and draw from burn's one
    /// generator at the same time: each must still get the weights its own seed names.
    #[test]
    fn a_seeded_network_is_the_same_while_another_thread_builds_networks() {
        let cfg = small();
        let dev = cpu();
        let weights = |n: &WakeNet| FusedNet::from_net(n, &cfg);
        let alone = weights(&seeded::<WakeNet>(&cfg, &dev, 3));
        assert_ne!(alone, weights(&seeded::<WakeNet>(&cfg, &dev, 4)));
        let stop = std::sync::atomic::AtomicBool::new(false);
        std::thread::scope(|s| {
            s.spawn(|| {
                let mut k = 100;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let n = seeded::<WakeNet>(&cfg, &dev, k);
                    FusedNet::from_net(&n, &cfg).to_net(&dev);
                    k += 1;
                }
            });
            let differ = (0..200)
                .filter(|_| weights(&seeded::<WakeNet>(&cfg, &dev, 3)) != alone)
                .count();
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            assert_eq!(differ, 0, "of 200 builds under seed 3");
        });
    }
}
