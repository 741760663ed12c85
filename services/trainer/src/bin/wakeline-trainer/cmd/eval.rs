//! `eval`: a model on freshly simulated trials, every labelled window, single and fused.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_trainer::fit::train::cpu;
use wakeline_trainer::score::windows::evaluate_model;
use wakeline_trainer::Dataset;

use super::args::DataArgs;
use super::common::load_model;

/// Score a model on freshly simulated trials (every labelled window), single and fused.
#[derive(Args, Debug)]
pub struct Eval {
    /// Model file (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[command(flatten)]
    data: DataArgs,
    /// Fusion parameters as JSON (fields of FusionConfig; missing fields keep their defaults).
    #[arg(long)]
    fusion: Option<String>,
}

impl Eval {
    pub fn run(self) -> Result<()> {
        let fcfg: FusionConfig = match &self.fusion {
            Some(j) => serde_json::from_str(j).context("--fusion")?,
            None => FusionConfig::default(),
        };
        let dev = cpu();
        let m = load_model(self.model.as_deref(), &dev)?;
        let (trials, what) = self.data.load()?;
        let ds = Dataset::for_model(&trials, &m)?;
        let e = evaluate_model(&m, &ds, 1, &fcfg);
        println!("model {} on {what}", m.id());
        println!("  single-window: {}", e.single.line());
        println!(
            "  fused:         {}  ({} turnarounds detected)",
            e.fused.line(),
            e.restarts
        );
        Ok(())
    }
}
