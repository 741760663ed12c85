//! `lag` (a research probe, `studies::lag`): the side-sensor lag as per-pass evidence.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use wakeline_trainer::fit::train::cpu;

use super::args::{CalibArgs, FreshArgs};
use super::common::{distinct_seeds, evidence_cases, load_model, positive};

/// The side-sensor lag: K calibrated on calibration trials, then scored on fresh trials, alone
/// and multiplied into the per-pass stage's speed probabilities.
#[derive(Args, Debug)]
pub struct Lag {
    #[command(flatten)]
    fresh: FreshArgs,
    #[command(flatten)]
    calib: CalibArgs,
    /// Moving average of the side channels, s.
    #[arg(long, default_value_t = 1.0)]
    smooth_s: f64,
    /// Also write the report (Markdown) and its figures (JSON beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Lag {
    pub fn run(self) -> Result<()> {
        use wakeline_trainer::studies::lag;
        distinct_seeds(&[
            ("--calib-seed", self.calib.calib_seed),
            ("--seed", self.fresh.seed),
        ])?;
        positive("--smooth-s", self.smooth_s)?;
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let pcfg = m.meta.pass.clone();
        let cfg = lag::LagConfig {
            smooth_s: self.smooth_s,
            ..lag::LagConfig::default()
        };
        let (cgrid, cds, creps) = self.fresh.replay(
            &m,
            &self.fresh.y,
            self.calib.calib_per_config,
            self.calib.calib_seed,
        )?;
        let k = lag::calibrate(&creps, &cds, &pcfg, &cfg);
        let head = format!(
            "model {}; lag {}; calibrated on {}\n\n",
            m.id(),
            serde_json::to_string(&cfg)?,
            cgrid.describe()
        );
        evidence_cases(
            &m,
            &self.fresh,
            head,
            &lag::header(k),
            |ds, reps| lag::score(reps, ds, &pcfg, &cfg, k),
            self.out.as_deref(),
            serde_json::json!({ "k_mm": k.0, "rel_sigma": k.1 }),
        )
    }
}
