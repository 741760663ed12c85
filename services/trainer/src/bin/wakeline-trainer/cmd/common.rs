//! What several commands do alike: load a model, sign one, check seeds and flags, replay fresh
//! trials, write a report, and format mean ± std.

use std::path::Path;

use anyhow::{bail, Context, Result};
use wakeline_model::modelfile::{self, LoadedModel};
use wakeline_testbed::TestbedParams;
use wakeline_trainer::fit::train::human_s;
use wakeline_trainer::score::experiment::{Grid, RunResult};
use wakeline_trainer::score::passes;
use wakeline_trainer::Dataset;

use super::args::FreshArgs;

/// Windows every this many samples when replaying trials for the per-pass stage (the stage works
/// on time, the fuser's weights follow the hop).
pub const PASS_HOP: usize = 2;

/// The key of `--sign`, read before any work so a wrong path fails at once.
pub fn read_signer(path: Option<&Path>) -> Result<Option<wakeline_trust::Signer>> {
    path.map(|p| wakeline_trust::Signer::read(p).context("--sign"))
        .transpose()
}

/// Signs a record when there is a key.
pub fn seal(
    rec: &mut wakeline_schema::ModelRecord,
    signer: Option<&wakeline_trust::Signer>,
) -> Result<()> {
    if let Some(k) = signer {
        // A signature binds a release: the name (in the header), a version that grows (the
        // signing time) and an expiry.
        modelfile::verify_id(rec)?;
        let now_ms = wakeline_common::unix_ns() / 1_000_000;
        let release = modelfile::Release {
            version: now_ms,
            not_after_unix_ms: now_ms + modelfile::DEFAULT_RELEASE_DAYS * 86_400_000,
        };
        modelfile::stamp_release(rec, release)?;
        modelfile::sign(rec, k)?;
        println!(
            "signed {} with key {} ({}): release version {}, valid until {} ms",
            rec.header.model_id,
            k.name(),
            wakeline_trust::fingerprint(&k.public_key()),
            release.version,
            release.not_after_unix_ms
        );
    }
    Ok(())
}

pub fn load_model(path: Option<&Path>, device: &burn::tensor::Device) -> Result<LoadedModel> {
    let which = || {
        path.map_or("the shipped model".into(), |p| {
            format!("model {}", p.display())
        })
    };
    let rec = modelfile::record_at(path).with_context(which)?;
    let m = modelfile::load(rec, device).with_context(which)?;
    tracing::info!(model = %m.id(), sl = m.cfg().sl, data = %m.meta.data, "model loaded");
    Ok(m)
}

pub fn print_run(r: &RunResult) {
    println!(
        "{} split {:?} seed {}: {} epochs (best {}), {} training windows, {} in {}",
        r.label,
        r.split,
        r.seed,
        r.epochs,
        r.best_epoch,
        r.train_windows,
        r.test_windows,
        human_s(r.train_s)
    );
    println!("  validation:         {}", r.val.line());
    println!("  test single-window: {}", r.test.single.line());
    println!("  test fused:         {}", r.test.fused.line());
    if let Some(f) = &r.fresh {
        println!("  fresh trials single: {}", f.single.line());
        println!("  fresh trials fused:  {}", f.fused.line());
    }
}

/// `base` with the fields of `json` (an object of `PassConfig` fields, `--pass`) over it,
/// checked.
pub fn pass_over(
    base: &wakeline_estimate::pass::PassConfig,
    json: Option<&str>,
) -> Result<wakeline_estimate::pass::PassConfig> {
    let mut pcfg = base.clone();
    if let Some(j) = json {
        let mut v = serde_json::to_value(&pcfg)?;
        let over: serde_json::Value = serde_json::from_str(j).context("--pass")?;
        let Some(over) = over.as_object() else {
            anyhow::bail!("--pass: a JSON object of per-pass fields, not {j}");
        };
        if let Some(a) = v.as_object_mut() {
            for (k, x) in over {
                a.insert(k.clone(), x.clone());
            }
        }
        pcfg = serde_json::from_value(v).context("--pass")?;
    }
    pcfg.check().map_err(anyhow::Error::msg).context("--pass")?;
    Ok(pcfg)
}

/// A flag that must be a positive, finite number.
pub fn positive(flag: &str, v: f64) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        bail!("{flag} must be positive");
    }
    Ok(())
}

/// Seed flags that must name different trials (calibration, tuning and test sets never share
/// one).
pub fn distinct_seeds(seeds: &[(&str, u64)]) -> Result<()> {
    for (i, a) in seeds.iter().enumerate() {
        if let Some(b) = seeds[i + 1..].iter().find(|b| b.1 == a.1) {
            bail!("{} and {} must differ", a.0, b.0);
        }
    }
    Ok(())
}

/// Simulates the model's speed classes at `ys` (`per_config` trials of `repetitions` round trips,
/// trials seed·1000+k), prepares them through the model's input stage and replays them.
pub fn replay_grid(
    m: &LoadedModel,
    ys: &[f64],
    per_config: u32,
    repetitions: u32,
    seed: u64,
    hop: usize,
) -> Result<(Grid, Dataset, Vec<passes::Replay>)> {
    let grid = Grid {
        ys: ys.to_vec(),
        speeds: m
            .header
            .labels
            .speed_classes_mm_min
            .iter()
            .map(|&v| f64::from(v))
            .collect(),
        repetitions,
        per_config,
        seed,
    };
    let trials = grid.simulate(&TestbedParams::default())?;
    let ds = Dataset::for_model(&trials, m)?;
    let all: Vec<usize> = (0..ds.series.len()).collect();
    let reps = passes::replay(&m.net, &ds, &m.norm, m.cfg(), &all, hop);
    Ok((grid, ds, reps))
}

/// Scores one per-pass evidence on the fresh trials of each case (`score`), prints the report
/// (`head`, then a table per case after `table_head`) and writes it to `out` with its figures as
/// JSON beside it (the model's id, `extra` and the cases).
pub fn evidence_cases(
    m: &LoadedModel,
    fresh: &FreshArgs,
    head: String,
    table_head: &str,
    score: impl Fn(&Dataset, &[passes::Replay]) -> wakeline_trainer::studies::evidence::EvidenceReport,
    out: Option<&Path>,
    extra: serde_json::Value,
) -> Result<()> {
    let t0 = std::time::Instant::now();
    let mut md = head;
    let mut reports = Vec::new();
    for &y in &fresh.y {
        let (grid, ds, reps) = fresh.replay(m, &[y], fresh.per_config, fresh.seed)?;
        let rep = score(&ds, &reps);
        md += &format!(
            "## y = {y:.0} mm ({})\n\n{}\n",
            grid.describe(),
            rep.markdown(table_head)
        );
        reports.push(serde_json::json!({ "y_mm": y, "report": rep }));
        tracing::info!(y, secs = t0.elapsed().as_secs_f64(), "scored");
    }
    print!("{md}");
    if let Some(out) = out {
        let mut body = serde_json::json!({ "model": m.id(), "cases": reports });
        if let (Some(b), Some(e)) = (body.as_object_mut(), extra.as_object()) {
            b.extend(e.clone());
        }
        write_report(out, &md, &body, &[])?;
    }
    Ok(())
}

/// Writes a report: the Markdown to `out`, then each `(extension, text)` of `beside` and the
/// figures (`body`) as JSON beside it.
pub fn write_report(
    out: &Path,
    md: &str,
    body: &serde_json::Value,
    beside: &[(&str, &str)],
) -> Result<()> {
    let json = serde_json::to_string_pretty(body)?;
    let files = std::iter::once((out.to_path_buf(), md))
        .chain(
            beside
                .iter()
                .map(|(ext, text)| (out.with_extension(ext), *text)),
        )
        .chain(std::iter::once((out.with_extension("json"), json.as_str())));
    for (path, text) in files {
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The seeds given, or the one default seed when none were.
pub fn or_seed(seeds: &[u64], seed: u64) -> Vec<u64> {
    if seeds.is_empty() {
        vec![seed]
    } else {
        seeds.to_vec()
    }
}

/// Mean ± std of a metric over runs (just the value for one run).
pub fn pm(v: &[f64]) -> String {
    let (m, sd) = wakeline_model::metrics::mean_std(v);
    if v.len() > 1 {
        format!("{m:.4} ± {sd:.4}")
    } else {
        format!("{m:.4}")
    }
}

pub type Metric<'a> = dyn Fn(&RunResult) -> f64 + 'a;

pub fn over(rows: &[&RunResult], f: &Metric<'_>) -> String {
    pm(&rows.iter().map(|r| f(r)).collect::<Vec<_>>())
}

pub fn fresh_of(r: &RunResult) -> &wakeline_trainer::score::windows::Evaluation {
    r.fresh.as_ref().unwrap_or(&r.test)
}

/// The closed-loop column trials under `dir` (`tools/column-trials`), the storage's session
/// files beside them left out (said once).
pub fn load_column_trials(dir: &Path) -> Result<Vec<wakeline_trainer::Trial>> {
    let (trials, not_trials) = wakeline_trainer::data::trial::trials_under(dir)?;
    if let Some(f) = not_trials.first() {
        println!(
            "{}: {} files hold no trial (session files, as {}), left out",
            dir.display(),
            not_trials.len(),
            f.display()
        );
    }
    if trials.is_empty() {
        bail!("{}: no trial file under it", dir.display());
    }
    Ok(trials)
}

/// A column trial is labelled from this long after the propeller is commanded on: the
/// testbed's spin-up, after which the wake is on the cylinder.
pub fn column_settle_s() -> f64 {
    TestbedParams::default().trial.spinup_s
}

#[cfg(test)]
mod tests {
    use super::pass_over;
    use wakeline_estimate::pass::PassConfig;

    #[test]
    fn a_pass_override_sets_its_fields_and_refuses_what_is_not_a_valid_stage() {
        let base = PassConfig::default();
        let p = pass_over(&base, Some(r#"{"ar_tau_s": 2.0}"#)).expect("a field");
        assert_eq!(p.ar_tau_s, 2.0);
        assert_eq!(p.fit_range_mm, base.fit_range_mm);
        assert_eq!(pass_over(&base, None).expect("none"), base);
        for bad in ["[1]", r#"{"no_such_field": 1}"#, r#"{"ar_tau_s": -1}"#, "{"] {
            assert!(pass_over(&base, Some(bad)).is_err(), "{bad}");
        }
    }
}
