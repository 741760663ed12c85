//! `calibrate`: a model's per-pass stage calibrated on simulated calibration trials.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_model::modelfile;
use wakeline_trainer::fit::train::cpu;
use wakeline_trainer::score::experiment::FRESH_SEED;
use wakeline_trainer::score::passes;

use super::common::{load_model, pass_over, read_signer, replay_grid, seal, PASS_HOP};

/// Calibrate a model's per-pass stage on simulated calibration trials (seeds kept apart from
/// training and from the fresh test trials) and write the model with it.
#[derive(Args, Debug)]
pub struct Calibrate {
    /// Model file (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    y: Vec<f64>,
    #[arg(long, default_value_t = 4)]
    per_config: u32,
    #[arg(long, default_value_t = 2)]
    repetitions: u32,
    /// Seed of the calibration trials (trials seed·1000+k; never the training or test seeds).
    #[arg(long, default_value_t = 8)]
    seed: u64,
    /// Start from the default per-pass parameters rather than the model's own.
    #[arg(long)]
    reset: bool,
    /// Per-pass parameters as JSON (fields of PassConfig over the starting ones), calibrated
    /// with them.
    #[arg(long)]
    pass: Option<String>,
    /// Sign the calibrated model with this secret key.
    #[arg(long)]
    sign: Option<PathBuf>,
}

impl Calibrate {
    pub fn run(self) -> Result<()> {
        if self.seed == FRESH_SEED {
            bail!("--seed {}: that is the fresh test trials' seed", self.seed);
        }
        let signer = read_signer(self.sign.as_deref())?;
        let dev = cpu();
        let m = load_model(self.model.as_deref(), &dev)?;
        let (grid, ds, reps) = replay_grid(
            &m,
            &self.y,
            self.per_config,
            self.repetitions,
            self.seed,
            PASS_HOP,
        )?;
        let mut meta = m.meta.clone();
        let base = if self.reset {
            wakeline_estimate::pass::PassConfig::default()
        } else {
            m.meta.pass.clone()
        };
        let base = pass_over(&base, self.pass.as_deref())?;
        meta.pass = passes::calibrate(&reps, &ds, &base, PASS_HOP);
        // A recalibrated model names only its latest calibration.
        const CALIBRATED: &str = "; per-pass stage calibrated on ";
        let trained = m.meta.data.split(CALIBRATED).next().unwrap_or_default();
        meta.data = format!("{trained}{CALIBRATED}{}", grid.describe());
        let mut rec = modelfile::pack(&m.net, &m.header.name, &m.header.labels, &m.norm, &meta)?;
        seal(&mut rec, signer.as_ref())?;
        modelfile::write(&self.out, &rec)
            .with_context(|| format!("writing {}", self.out.display()))?;
        println!(
            "model {} → {}: slope factor {:.4}, relative spread {:.4} (from {} trials)",
            rec.header.model_id,
            self.out.display(),
            meta.pass.slope_factor,
            meta.pass.rel_sigma,
            ds.series.len()
        );
        Ok(())
    }
}
