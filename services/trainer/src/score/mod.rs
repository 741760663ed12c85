//! Scoring a model as the live estimator runs it: every scorer replays trials through the live
//! chain (`wakeline_estimate::Track`). `windows`: held-out windows, single-window and fused;
//! `passes`: the running per-pass estimates on fresh trials; `experiment`: a training scored on
//! its test split and on fresh trials (Table I).

pub mod experiment;
pub mod passes;
pub mod recordings;
pub mod windows;
