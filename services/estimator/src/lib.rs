//! The estimator: datasets of windows from trials (simulated or recorded), the CNN-BiLSTM
//! multi-output network in burn, training and metrics, the model file, temporal fusion, and the
//! online estimation service.

pub mod baselines;
pub mod dataset;
pub mod engine;
pub mod eval;
pub mod experiment;
pub mod fusion;
pub mod metrics;
pub mod model;
pub mod modelfile;
pub mod service;
pub mod train;
pub mod trial;

pub use dataset::{paper_labels, Dataset, SplitKind};
pub use model::{ModelConfig, WakeNet};
pub use trial::Trial;
