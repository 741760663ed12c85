//! Scoring a model as the live estimator runs it: every scorer replays trials through the live
//! chain (`wakeline_estimate::Track`). `windows`: held-out windows, single-window and fused;
//! `passes`: the running per-pass estimates on fresh trials; `experiment`: a training scored on
//! its test split and on fresh trials (Table I); `full`: one full training as a recipe, the same
//! in a command's process and as a farm job.

pub mod experiment;
pub mod full;
pub mod passes;
pub mod recordings;
pub mod windows;
