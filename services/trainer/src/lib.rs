//! The training side, in one place: trial sources (simulated through the testbed's emulator and
//! the edge's own acquisition, recorded MCAP files from storage, CSV recordings, trials pulled
//! from a storage node or collected live over zenoh), labelled datasets and splits, training,
//! evaluation, Table I, the task-weight search (WOA, GA, PSO), baselines, the sequence-length
//! study, reports and figures, and model publishing.
//!
//! The network and its file are `wakeline-model`'s; the live estimator never links this crate.

pub mod csvimport;
pub mod dataset;
pub mod eval;
pub mod evidence;
pub mod experiment;
pub mod fingerprint;
pub mod lag;
pub mod optim;
pub mod passes;
pub mod remote;
pub mod report;
pub mod svg;
pub mod templates;
pub mod train;
pub mod trial;
pub mod weights;

pub use dataset::{Dataset, SplitKind};
pub use trial::Trial;
