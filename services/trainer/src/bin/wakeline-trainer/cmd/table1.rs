//! `table1`: the paper's Table I on simulated data, both cases, both splits, several seeds;
//! resumable (finished runs are reused); `--pool NAME` trains the cells on a training farm.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use wakeline_model::metrics::mean_std;
use wakeline_model::modelfile;
use wakeline_trainer::fit::train::human_s;
use wakeline_trainer::score::experiment::{RunResult, FRESH_SEED};
use wakeline_trainer::score::full::{self, FullOutcome, FullSpec, NetKind};
use wakeline_trainer::{Dataset, SplitKind};

use super::args::TrainArgs;
use super::common::print_run;
use super::pool::PoolArgs;

/// The paper's Table I on simulated data: both cases, both splits, several seeds.
#[derive(Args, Debug)]
pub struct Table1 {
    #[command(flatten)]
    train: TrainArgs,
    /// Training seeds (the dataset is simulated once per case with --data-seed).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    seeds: Vec<u64>,
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    cases: Vec<f64>,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    /// Seed of the fresh trials every model is also scored on (2 round trips per speed).
    #[arg(long, default_value_t = FRESH_SEED)]
    fresh_seed: u64,
    /// Directory for per-run results (finished runs are reused: resumable).
    #[arg(long, default_value = "results/table1")]
    out: PathBuf,
    #[command(flatten)]
    pool: PoolArgs,
}

/// Where a cell's result is kept (its model beside it, `.wlm`).
fn cell_path(out: &Path, y: f64, split: SplitKind, seed: u64) -> PathBuf {
    out.join(format!("y{y}-{split:?}-seed{seed}.json").to_lowercase())
}

fn finished(path: &Path) -> Option<RunResult> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str::<RunResult>(&text).ok()
}

/// Writes a cell's model, then its result (the result is what marks it finished).
fn keep_cell(path: &Path, o: &FullOutcome) -> Result<()> {
    if let Some(rec) = &o.model {
        modelfile::write(&path.with_extension("wlm"), rec)?;
    }
    Ok(wakeline_common::state::write(path, &o.run)?)
}

impl Table1 {
    pub fn run(self) -> Result<()> {
        let Self {
            train,
            seeds,
            cases,
            repetitions,
            data_seed,
            fresh_seed,
            out,
            pool,
        } = &self;
        let (repetitions, data_seed, fresh_seed, out) =
            (*repetitions, *data_seed, *fresh_seed, out.as_path());
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let threads = pool.threads();
        let spec = |y: f64, split: SplitKind, seed: u64| -> Result<FullSpec> {
            let mut tc = train.config()?;
            tc.seed = seed;
            tc.split = split;
            Ok(FullSpec {
                label: format!("y={y}"),
                net: NetKind::CnnBilstm,
                y_mm: y,
                repetitions,
                data_seed,
                sl: 64,
                fresh_seed,
                fresh_repetitions: 2,
                train: tc,
                threads,
                model_name: Some("table1".into()),
            })
        };
        let splits = [SplitKind::RoundTrip, SplitKind::Random];
        // With --pool, every cell not finished goes to the farm first.
        let mut todo = Vec::new();
        for &y in cases {
            for split in splits {
                for &seed in seeds {
                    if finished(&cell_path(out, y, split, seed)).is_none() {
                        todo.push(spec(y, split, seed)?);
                    }
                }
            }
        }
        pool.train(out, &todo, &mut |s, o| {
            keep_cell(&cell_path(out, s.y_mm, s.train.split, s.train.seed), &o)
        })?;
        let mut rows = Vec::new();
        for &y in cases {
            let mut data: Option<(Dataset, Dataset)> = None;
            for split in splits {
                let mut results = Vec::new();
                for &seed in seeds {
                    let path = cell_path(out, y, split, seed);
                    if let Some(r) = finished(&path) {
                        tracing::info!(file = %path.display(), "reusing a finished run");
                        results.push(r);
                        continue;
                    }
                    let s = spec(y, split, seed)?;
                    if data.is_none() {
                        data = Some((s.dataset()?, s.fresh()?));
                    }
                    let Some((d, fd)) = data.as_ref() else {
                        unreachable!()
                    };
                    tracing::info!(case = y, ?split, seed, "training");
                    let o = full::run_on(&s, d, fd)?;
                    print_run(&o.run);
                    keep_cell(&path, &o)?;
                    results.push(o.run);
                }
                rows.push((y, split, results));
            }
        }
        let mut table = String::from(
        "| case | split | estimate | RMSE x̂ | ACC₁ (speed) | ACC₂ (direction) | g |\n|---|---|---|---|---|---|---|\n",
    );
        for (y, split, rs) in &rows {
            for (name, pick) in [
                ("single window", 0),
                ("fused", 1),
                ("single, fresh trials", 2),
                ("fused, fresh trials", 3),
            ] {
                let m = |f: &dyn Fn(&RunResult) -> f64| {
                    let v: Vec<f64> = rs.iter().map(f).collect();
                    let (m, s) = mean_std(&v);
                    if v.len() > 1 {
                        format!("{m:.4} ± {s:.4}")
                    } else {
                        format!("{m:.4}")
                    }
                };
                let get = move |r: &RunResult| match (pick, &r.fresh) {
                    (0, _) => r.test.single.clone(),
                    (1, _) => r.test.fused.clone(),
                    (2, Some(f)) => f.single.clone(),
                    (3, Some(f)) => f.fused.clone(),
                    _ => wakeline_model::metrics::Metrics::compute(&[], 5, 2),
                };
                table.push_str(&format!(
                    "| y = {y} mm | {} | {name} | {} | {} | {} | {} |\n",
                    match split {
                        SplitKind::RoundTrip => "by round trip",
                        SplitKind::Trial => "by trial",
                        SplitKind::Random => "random 9:1 (paper)",
                        SplitKind::TrainVal => "training and validation only",
                    },
                    m(&|r| get(r).rmse),
                    m(&|r| get(r).acc_speed),
                    m(&|r| get(r).acc_dir),
                    m(&|r| get(r).fitness),
                ));
            }
        }
        let total: f64 = rows
            .iter()
            .flat_map(|r| r.2.iter())
            .map(|r| r.train_s)
            .sum();
        let epochs: Vec<String> = rows
            .iter()
            .flat_map(|r| r.2.iter())
            .map(|r| r.epochs.to_string())
            .collect();
        table.push_str(&format!(
        "\n{} trainings, {} of training in all; epochs run: {}; seeds {:?}; λ = {:?}; budget: lr {}, up to {} epochs (patience {}), a training window every {} samples\n",
        rows.iter().map(|r| r.2.len()).sum::<usize>(),
        human_s(total),
        epochs.join(" "),
        seeds,
        train.lambda,
        train.lr,
        train.epochs,
        train.patience,
        train.stride
    ));
        let path = out.with_extension("md");
        std::fs::write(&path, &table).with_context(|| format!("writing {}", path.display()))?;
        println!("\n{table}\ntable: {}", path.display());
        Ok(())
    }
}
