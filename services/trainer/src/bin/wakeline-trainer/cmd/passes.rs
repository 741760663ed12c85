//! `passes`: the running per-pass estimates of a model on fresh trials, the headline figures.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_trainer::fit::train::cpu;
use wakeline_trainer::score::passes;

use super::args::FreshArgs;
use super::common::{load_model, pass_over, write_report};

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
    /// Replace the network's x̂ by a bound: `laser` (the guide's x itself) or `axis` (the wake's
    /// axis at the cylinder: the x one transport delay earlier plus the jet's meandering, the
    /// testbed's constants); the other outputs stay the network's. What an estimator that saw
    /// the wake's axis exactly would score, so what no estimator of the axis can beat.
    #[arg(long, value_enum)]
    x_oracle: Option<XOracle>,
    /// Also write the report (Markdown), the curves (CSV: case, seconds, accuracy, passes) and
    /// every figure (JSON) beside it.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum XOracle {
    Laser,
    Axis,
}

impl Passes {
    pub fn run(self) -> Result<()> {
        let dev = cpu();
        let m = load_model(self.fresh.model.as_deref(), &dev)?;
        let pcfg = pass_over(&m.meta.pass, self.pass.as_deref())?;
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
            let (grid, ds, mut reps) =
                self.fresh
                    .replay(&m, &[y], self.fresh.per_config, self.fresh.seed)?;
            if let Some(o) = self.x_oracle {
                let (delay_s, meander_mm, tau_s) = axis_noise(y, o);
                md += &format!(
                    "y = {y:.0} mm: x̂ replaced by the {o:?} bound: the laser {delay_s:.3} s \
                     earlier plus a meander of {meander_mm:.2} mm RMS over {tau_s} s\n\n"
                );
                if o == XOracle::Axis {
                    md += &gls_bound(&m.header.labels.speed_classes_mm_min, meander_mm, tau_s);
                }
                let clip = ds.spec.x_clip_mm;
                reps = reps
                    .into_iter()
                    .enumerate()
                    .map(|(i, r)| {
                        let mut rng =
                            wakeline_rng::Rng::fork(self.fresh.seed, 0x0a15_0000 + i as u64);
                        r.with_axis_oracle(clip, delay_s, meander_mm, tau_s, &mut rng)
                    })
                    .collect();
            }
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

/// The wake's axis at a cylinder `y_mm` behind the propeller, from the testbed's constants:
/// the transport delay to the cylinder's front (s), the meander's RMS (mm) and time scale (s);
/// all zero for the laser bound.
fn axis_noise(y_mm: f64, o: XOracle) -> (f64, f64, f64) {
    if o == XOracle::Laser {
        return (0.0, 0.0, 0.0);
    }
    let p = wakeline_testbed::TestbedParams::default();
    let jet = wakeline_testbed::jet::Jet::new(&p.propeller, &p.jet);
    let y = y_mm * 1e-3;
    (
        jet.transport_delay(y - p.cylinder.radius_m),
        p.jet.meander_frac * jet.half_width(y) * 1e3,
        p.jet.meander_tau_s,
    )
}

/// The slope's GLS bound on the axis for windows every 0.2 s from the range's edge on
/// (`studies::bound`), at the report's checkpoints.
fn gls_bound(classes: &[f32], meander_mm: f64, tau_s: f64) -> String {
    use wakeline_trainer::studies::bound;
    let speeds: Vec<f64> = classes.iter().map(|&c| f64::from(c)).collect();
    let mut s = String::from(
        "The axis's GLS bound (every point from the range's edge on, one each 0.2 s; the nearest \
         class):\n\n| after | slope s.e. [mm/s] | speed accuracy |\n|---|---|---|\n",
    );
    for span in passes::CHECKPOINTS {
        let se = bound::gls_slope_se(meander_mm, tau_s, 0.2, span);
        let acc = bound::nearest_class_accuracy(&speeds, se);
        s += &format!("| {span} s | {se:.3} | {acc:.3} |\n");
    }
    s + "\n"
}
