//! `passes`: the running per-pass estimates of a model on fresh trials, the headline figures.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_trainer::fit::train::cpu;
use wakeline_trainer::score::passes;

use super::args::FreshArgs;
use super::common::{load_model, write_report};

/// Score a model's running estimates per pass on fresh trials: speed and direction after 5, 10
/// and 20 s in range and at the end of each pass (single window, fused, per pass), the x̂ table
/// per 20 mm bin, and the accuracy-against-time curve.
#[derive(Args, Debug)]
pub struct Passes {
    #[command(flatten)]
    fresh: FreshArgs,
    /// Per-pass parameters as JSON (fields of PassConfig over the model's own).
    #[arg(long)]
    pass: Option<String>,
    /// Also write the report (Markdown), the curves (CSV: case, seconds, accuracy, passes) and
    /// every figure (JSON) beside it.
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Passes {
    pub fn run(self) -> Result<()> {
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let mut pcfg = m.meta.pass.clone();
        if let Some(j) = &self.pass {
            let mut v = serde_json::to_value(&pcfg)?;
            let over: serde_json::Value = serde_json::from_str(j).context("--pass")?;
            if let (Some(a), Some(b)) = (v.as_object_mut(), over.as_object()) {
                for (k, x) in b {
                    a.insert(k.clone(), x.clone());
                }
            }
            pcfg = serde_json::from_value(v).context("--pass")?;
        }
        pcfg.check().map_err(anyhow::Error::msg).context("--pass")?;
        let mut md = format!(
            "model {} ({}), input: {}; per-pass stage {}\n\n",
            m.id(),
            m.meta.data,
            m.meta.input.describe(),
            serde_json::to_string(&pcfg)?
        );
        let mut csv = String::from("y_mm,seconds,accuracy,passes\n");
        let mut reports = Vec::new();
        for &y in &self.fresh.y {
            let t0 = std::time::Instant::now();
            let (grid, ds, reps) =
                self.fresh
                    .replay(&m, &[y], self.fresh.per_config, self.fresh.seed)?;
            let rep = passes::score(&reps, &ds, &FusionConfig::default(), &pcfg, self.fresh.hop);
            tracing::info!(secs = t0.elapsed().as_secs_f64(), "replayed");
            md += &format!("## y = {y:.0} mm ({})\n\n", grid.describe());
            md += &rep.markdown(&m.header.labels.speed_classes_mm_min);
            md += "\n";
            for (s, a, n) in &rep.curve {
                csv += &format!("{y:.0},{s},{a:.4},{n}\n");
            }
            reports.push(serde_json::json!({ "y_mm": y, "report": rep }));
        }
        print!("{md}");
        if let Some(out) = &self.out {
            let body = serde_json::json!({ "model": m.id(), "cases": reports });
            write_report(out, &md, &body, &[("csv", &csv)])?;
        }
        Ok(())
    }
}
