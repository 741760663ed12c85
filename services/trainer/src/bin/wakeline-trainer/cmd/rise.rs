//! `rise` (a research probe, `studies::rise`): the wake's rise at a sensor as per-pass evidence.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use wakeline_trainer::fit::train::cpu;

use super::args::{CalibArgs, FreshArgs};
use super::common::{distinct_seeds, evidence_cases, load_model, positive};

/// The wake's rise: K calibrated per distance y on calibration trials, then scored on fresh
/// trials, alone and multiplied into the per-pass stage's speed probabilities.
#[derive(Args, Debug)]
pub struct Rise {
    #[command(flatten)]
    fresh: FreshArgs,
    #[command(flatten)]
    calib: CalibArgs,
    /// Moving average of each channel, s.
    #[arg(long, default_value_t = 1.0)]
    smooth_s: f64,
    /// The top of a pulse: the blocks above this fraction of its highest point (0–1).
    #[arg(long, default_value_t = 0.3)]
    floor: f64,
    /// Also write the report (Markdown) and its figures (JSON beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Rise {
    pub fn run(self) -> Result<()> {
        use wakeline_trainer::studies::rise;
        distinct_seeds(&[
            ("--calib-seed", self.calib.calib_seed),
            ("--seed", self.fresh.seed),
        ])?;
        positive("--smooth-s", self.smooth_s)?;
        if !(self.floor > 0.0 && self.floor < 1.0) {
            anyhow::bail!("--floor must be between 0 and 1");
        }
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let pcfg = m.meta.pass.clone();
        let cfg = rise::RiseConfig {
            smooth_s: self.smooth_s,
            floor: self.floor,
            ..rise::RiseConfig::default()
        };
        // K depends on the jet's width, so on y: one calibration per case.
        let mut ks = Vec::new();
        for &y in &self.fresh.y {
            let (_, cds, creps) =
                self.fresh
                    .replay(&m, &[y], self.calib.calib_per_config, self.calib.calib_seed)?;
            let k = rise::calibrate(&creps, &cds, &pcfg, &cfg)
                .with_context(|| format!("y = {y} mm: too few calibration passes with a rise"))?;
            ks.push((y, k));
        }
        let k_of = |y: f32| {
            ks.iter()
                .find(|(ky, _)| (*ky as f32 - y).abs() < 0.5)
                .map(|(_, k)| *k)
        };
        let header = ks
            .iter()
            .map(|(y, (k, sp))| {
                format!("y = {y:.0} mm: K = {k:.2} mm/s·s (v/√−c, median), relative spread {sp:.3}")
            })
            .collect::<Vec<_>>()
            .join("; ");
        let head = format!(
            "model {}; rise {}; calibrated per y on {} trials per configuration, seed {}\n\n",
            m.id(),
            serde_json::to_string(&cfg)?,
            self.calib.calib_per_config,
            self.calib.calib_seed
        );
        evidence_cases(
            &m,
            &self.fresh,
            head,
            &header,
            |ds, reps| {
                let y = ds.series.first().map_or(f32::NAN, |s| s.y_mm);
                // The cases scored are the cases calibrated above (both from --y).
                let k = k_of(y).expect("every case scored was calibrated");
                rise::score(reps, ds, &pcfg, &cfg, k)
            },
            self.out.as_deref(),
            serde_json::json!({ "k": ks }),
        )
    }
}
