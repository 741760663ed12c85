//! `eval`: a model on freshly simulated trials, every labelled window, single and fused; or on
//! CSV recordings (`--labels SPEC --csv FILES`): single, fused and the running estimates.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_model::metrics::mean_ci95;
use wakeline_trainer::data::csv;
use wakeline_trainer::data::dataset::InputStage;
use wakeline_trainer::fit::train::cpu;
use wakeline_trainer::score::recordings::judge;
use wakeline_trainer::score::windows::{
    column_scores, evaluate_model, gain_and_noise, ColumnScore,
};
use wakeline_trainer::Dataset;

use super::args::DataArgs;
use super::common::{column_settle_s, load_column_trials, load_model, PASS_HOP};
use super::csv::print_judged;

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
    /// Judge on these CSV recordings instead (with --labels: the label specification the
    /// model was trained with).
    #[arg(long = "csv", num_args = 1.., requires = "labels", conflicts_with_all = ["trials", "fusion"])]
    csv: Vec<PathBuf>,
    /// The recordings' label specification (JSON, see examples/).
    #[arg(long, requires = "csv")]
    labels: Option<PathBuf>,
    /// Score x̂ on closed-loop column trials instead (every trial file under DIR,
    /// `tools/column-trials`): per trial, single-window and fused RMSE, the fused bias and gain
    /// (the slope of x̂ on x), then the means over the trials with 95 % intervals and the gain
    /// over every trial's windows.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["trials", "csv"])]
    column_trials: Option<PathBuf>,
}

impl Eval {
    pub fn run(self) -> Result<()> {
        let fcfg: FusionConfig = match &self.fusion {
            Some(j) => serde_json::from_str(j).context("--fusion")?,
            None => FusionConfig::default(),
        };
        let dev = cpu();
        let m = load_model(self.model.as_deref(), &dev)?;
        if let Some(labels) = &self.labels {
            return on_recordings(&m, labels, &self.csv);
        }
        if let Some(dir) = &self.column_trials {
            return on_columns(&m, dir, &fcfg);
        }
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

/// The model's x̂ on closed-loop column trials, trial by trial, and over the trials.
fn on_columns(
    m: &wakeline_model::modelfile::LoadedModel,
    dir: &std::path::Path,
    fcfg: &FusionConfig,
) -> Result<()> {
    let trials = load_column_trials(dir)?;
    let ds = Dataset::columns_for_model(&trials, m, column_settle_s())?;
    let scores = column_scores(&m.net, &ds, &m.norm, m.cfg(), fcfg);
    println!(
        "model {} on {} column trials under {}",
        m.id(),
        scores.len(),
        dir.display()
    );
    println!("| trial | windows | single RMSE mm | fused RMSE mm | fused bias mm | fused gain |");
    println!("|---|---|---|---|---|---|");
    for c in &scores {
        let (gain, _) = gain_and_noise(std::slice::from_ref(c));
        println!(
            "| {} | {} | {:.2} | {:.2} | {:+.2} | {gain:.3} |",
            c.origin, c.windows, c.single_rmse_mm, c.fused_rmse_mm, c.fused_bias_mm
        );
    }
    let over = |f: fn(&ColumnScore) -> f64| {
        let v: Vec<f64> = scores.iter().map(f).collect();
        mean_ci95(&v)
    };
    for (what, (mean, half)) in [
        ("single RMSE", over(|c| c.single_rmse_mm)),
        ("fused RMSE", over(|c| c.fused_rmse_mm)),
        ("|fused bias|", over(|c| c.fused_bias_mm.abs())),
    ] {
        println!("mean over trials, {what}: {mean:.2} ± {half:.2} mm (95 %)");
    }
    let (gain, noise) = gain_and_noise(&scores);
    println!(
        "over every trial's windows (about its means): fused gain (slope of x̂ on x) {gain:.3}, noise referred to x {noise:.2} mm"
    );
    Ok(())
}

/// The model on CSV recordings: every labelled window of each, single-window, fused and the
/// running estimates, each recording replayed whole.
fn on_recordings(
    m: &wakeline_model::modelfile::LoadedModel,
    labels: &std::path::Path,
    files: &[PathBuf],
) -> Result<()> {
    let lf = csv::LabelFile::read(labels)?;
    let spec = lf.spec();
    if m.header.labels.speed_classes_mm_min.len() != spec.speed_classes_mm_min.len()
        || m.header.labels.x_clip_mm != spec.x_clip_mm
        || m.header.labels.direction_classes != spec.direction_classes
    {
        bail!(
            "model {} was trained for other labels ({} classes, x clip {} mm) than {} gives ({} classes, x clip {} mm)",
            m.id(),
            m.header.labels.speed_classes_mm_min.len(),
            m.header.labels.x_clip_mm,
            labels.display(),
            spec.speed_classes_mm_min.len(),
            spec.x_clip_mm
        );
    }
    if m.meta.input != InputStage::Debiased {
        bail!(
            "model {} prepares its pressures as {}; CSV recordings are debiased only",
            m.id(),
            m.meta.input.describe()
        );
    }
    let ds = csv::dataset(files, &lf, m.cfg().sl)?;
    let ws = ds.windows(1);
    let j = judge(
        &m.net,
        &ds,
        &m.norm,
        m.cfg(),
        &ws,
        false,
        &m.meta.pass,
        PASS_HOP,
    );
    println!(
        "model {} on {} recordings ({} sweeps), every labelled window:",
        m.id(),
        j.recordings,
        j.sweeps
    );
    print_judged(&j, &lf);
    Ok(())
}
