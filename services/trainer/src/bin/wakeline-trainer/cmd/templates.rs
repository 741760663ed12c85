//! `templates` (a research probe, `studies::templates`): pressure templates as per-pass
//! evidence.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use wakeline_trainer::fit::train::cpu;

use super::args::{CalibArgs, FreshArgs};
use super::common::{distinct_seeds, evidence_cases, load_model, positive};

/// The pressure templates: built from calibration trials, their scale calibrated on tuning
/// trials, then scored on fresh trials, alone and multiplied into the per-pass stage's speed
/// probabilities.
#[derive(Args, Debug)]
pub struct Templates {
    #[command(flatten)]
    fresh: FreshArgs,
    // The templates are built from the calibration trials.
    #[command(flatten)]
    calib: CalibArgs,
    /// Trials per configuration their scale is calibrated on (seed `--tune-seed`).
    #[arg(long, default_value_t = 4)]
    tune_per_config: u32,
    #[arg(long, default_value_t = 9)]
    tune_seed: u64,
    /// Block means matched, s.
    #[arg(long, default_value_t = 0.2)]
    block_s: f64,
    /// A block's residual variance is noise-pa² + (rel-spread · template)² (1 and 0: the
    /// plain sum of squares).
    #[arg(long, default_value_t = 1.0)]
    noise_pa: f64,
    #[arg(long, default_value_t = 0.0)]
    rel_spread: f64,
    /// Fit an offset per channel for each hypothesis (the drift left).
    #[arg(long)]
    offsets: bool,
    /// Also write the report (Markdown) and its figures (JSON beside it).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Templates {
    pub fn run(self) -> Result<()> {
        use wakeline_trainer::studies::templates;
        distinct_seeds(&[
            ("--calib-seed", self.calib.calib_seed),
            ("--tune-seed", self.tune_seed),
            ("--seed", self.fresh.seed),
        ])?;
        positive("--block-s", self.block_s)?;
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let pcfg = m.meta.pass.clone();
        let cfg = templates::TemplateConfig {
            block_s: self.block_s,
            t0_step_s: self.block_s,
            ..templates::TemplateConfig::default()
        };
        let t0 = std::time::Instant::now();
        let (cgrid, cds, _) = self.fresh.replay(
            &m,
            &self.fresh.y,
            self.calib.calib_per_config,
            self.calib.calib_seed,
        )?;
        let mut tm = templates::build(&cds, &cfg).map_err(anyhow::Error::msg)?;
        tm.noise_pa = self.noise_pa;
        tm.rel_spread = self.rel_spread;
        tm.offsets = self.offsets;
        tm.check()
            .map_err(anyhow::Error::msg)
            .context("--noise-pa, --rel-spread")?;
        let (tgrid, tds, treps) =
            self.fresh
                .replay(&m, &self.fresh.y, self.tune_per_config, self.tune_seed)?;
        let (scale, power, n) = templates::calibrate_scale(&treps, &tds, &pcfg, &tm);
        tm.scale = scale;
        tm.span_power = power;
        tracing::info!(
            scale,
            power,
            checkpoints = n,
            secs = t0.elapsed().as_secs_f64(),
            "calibrated"
        );
        let header = format!(
            "templates of {} mm bins from {}; matched as {} s block means, residual variance \
             {}² + ({} · template)² Pa², offsets fitted: {}; scale {scale:.3e} per Pa² \
             / blocks^{power} (least cross-entropy over {n} checkpoints of {})",
            cfg.bin_mm,
            cgrid.describe(),
            cfg.block_s,
            self.noise_pa,
            self.rel_spread,
            self.offsets,
            tgrid.describe()
        );
        evidence_cases(
            &m,
            &self.fresh,
            format!("model {}; {header}\n\n", m.id()),
            "evidence of the pass's samples so far",
            |ds, reps| templates::score(reps, ds, &pcfg, &tm),
            self.out.as_deref(),
            serde_json::json!({ "scale": scale, "templates": tm }),
        )
    }
}
