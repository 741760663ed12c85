//! The training side: trials and datasets (`data`), training and the task-weight search (`fit`),
//! scoring through the live estimator's chain (`score`), reports and figures (`report`), trials
//! pulled from storage or collected live over zenoh and models published (`remote`), and the
//! research probes (`studies`).
//!
//! The network and its file are `wakeline-model`'s, the chain after it `wakeline-estimate`'s;
//! the live estimator never links this crate.

pub mod data;
pub mod farm;
pub mod fit;
pub mod remote;
pub mod report;
pub mod score;
pub mod studies;

pub use data::dataset::{Dataset, SplitKind};
pub use data::trial::Trial;
