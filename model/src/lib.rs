//! The network and its file: the CNN-BiLSTM multi-output model in burn (and the baselines behind
//! the same [`model::Net`] trait), the model record, input normalisation, the labels it is trained
//! on, the temporal fusion a live estimator runs over its outputs, and the paper's metrics.
//!
//! Shared by the live estimator (which runs a model) and the trainer (which makes one); depends
//! on the schema and burn only.

pub mod baselines;
pub mod fused;
pub mod fusion;
pub mod labels;
pub mod metrics;
pub mod model;
pub mod modelfile;
pub mod norm;
pub mod pass;
pub mod rebase;
pub mod recipe;

pub use labels::{paper_labels, Label};
pub use model::{ModelConfig, Net, Prediction, WakeNet};
pub use norm::Norm;

/// The CPU device (burn's flex backend).
pub fn cpu() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}
