//! The training host: population optimisers (WOA, GA, PSO) for task weights, trials pulled from a
//! storage node over zenoh, and trained models published to `wakeline/models/<name>`.

pub mod csvimport;
pub mod optim;
pub mod remote;
pub mod report;
pub mod svg;
pub mod weights;
