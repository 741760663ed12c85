//! The estimation chain around the network, written once: the live estimator runs it on what
//! zenoh delivers and every trainer scorer replays recorded or simulated trials through it, so
//! an offline figure is a figure of the live chain.
//!
//! ```text
//!  debiased pressures ──> input (drift-proof re-baselining, wake detection)
//!                           ──> [the network: wakeline-model] ──> Prediction
//!                                  ──> Track: fusion (Bayes filter, x̂ tracker)
//!                                             pass (speed and direction per pass)
//!                                             x̂ reliability
//! ```
//!
//! Depends on the schema alone: no network, no zenoh, no simulator.

pub mod fusion;
pub mod input;
pub mod pass;
pub mod prediction;
pub mod prob;
pub mod track;

pub use fusion::{single_state, Fuser, FusionConfig};
pub use input::{InputStage, RebaseConfig, Rebaser};
pub use pass::{PassConfig, PassEstimator};
pub use prediction::Prediction;
pub use track::{Step, Track};

use wakeline_schema::LabelSpec;

/// The paper's label specification: ±120 mm, 400–800 mm/min in steps of 100, directions P / N.
pub fn paper_labels() -> LabelSpec {
    LabelSpec {
        x_clip_mm: 120.0,
        speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
        direction_classes: vec!["P".into(), "N".into()],
    }
}
