//! What the studies of a model family share (`baselines`, `seqlen`): their data and budget, a
//! training reused when its JSON exists (or trained on a farm with `--pool`), and their tables.

use std::path::PathBuf;

use wakeline_trainer::fit::train::human_s;
use wakeline_trainer::score::experiment::{RunResult, FRESH_SEED};
use wakeline_trainer::score::full::{self, FullSpec, NetKind};
use wakeline_trainer::Dataset;

use super::args::Budget;
use super::common::{fresh_of, pm, Metric};
use super::pool::PoolArgs;

/// Budget and data of a study (the Table I budget by default).
#[derive(clap::Args, Debug, Clone)]
pub struct StudyArgs {
    #[arg(long, default_value_t = 250.0)]
    pub y: f64,
    #[arg(long, default_value_t = 10)]
    pub repetitions: u32,
    #[arg(long, default_value_t = 7)]
    pub data_seed: u64,
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub seeds: Vec<u64>,
    #[command(flatten)]
    pub budget: Budget,
    #[arg(long, default_value = "results/studies")]
    pub out: PathBuf,
    #[command(flatten)]
    pub pool: PoolArgs,
}

pub type Row = (String, Vec<RunResult>);

/// A study's datasets of one window length (the case and its fresh trials), built when first
/// needed.
pub type Data = Option<(Dataset, Dataset)>;

impl StudyArgs {
    /// The training of model `name` (a `net` on windows of `sl`) with `seed`.
    pub fn spec(&self, name: &str, net: NetKind, sl: usize, seed: u64) -> FullSpec {
        FullSpec {
            label: name.to_owned(),
            net,
            y_mm: self.y,
            repetitions: self.repetitions,
            data_seed: self.data_seed,
            sl,
            fresh_seed: FRESH_SEED,
            fresh_repetitions: 2,
            train: self.budget.train_config(seed),
            threads: self.pool.threads(),
            model_name: None,
        }
    }

    fn path(&self, spec: &FullSpec) -> PathBuf {
        self.out.join(format!(
            "{}-y{}-seed{}.json",
            spec.label, self.y, spec.train.seed
        ))
    }

    fn finished(&self, spec: &FullSpec) -> Option<RunResult> {
        std::fs::read_to_string(self.path(spec))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
    }

    fn keep(&self, spec: &FullSpec, r: &RunResult) -> anyhow::Result<()> {
        Ok(wakeline_common::state::write(&self.path(spec), r)?)
    }

    /// With --pool, trains every one of `specs` not finished on the farm first.
    pub fn farm(&self, specs: &[FullSpec]) -> anyhow::Result<()> {
        std::fs::create_dir_all(&self.out)?;
        let todo: Vec<FullSpec> = specs
            .iter()
            .filter(|s| self.finished(s).is_none())
            .cloned()
            .collect();
        self.pool
            .train(&self.out, &todo, &mut |s, o| self.keep(s, &o.run))
    }

    /// Trains (or reuses a finished run's JSON) and scores on the test split and fresh trials;
    /// `data` holds the datasets of the spec's window length once built.
    pub fn run(&self, spec: &FullSpec, data: &mut Data) -> anyhow::Result<RunResult> {
        std::fs::create_dir_all(&self.out)?;
        if let Some(r) = self.finished(spec) {
            tracing::info!(file = %self.path(spec).display(), "reusing a finished run");
            return Ok(r);
        }
        if data.is_none() {
            *data = Some((spec.dataset()?, spec.fresh()?));
        }
        let Some((ds, fresh)) = data.as_ref() else {
            unreachable!()
        };
        tracing::info!(name = %spec.label, seed = spec.train.seed, sl = spec.sl, "training");
        let r = full::run_on(spec, ds, fresh)?.run;
        self.keep(spec, &r)?;
        Ok(r)
    }

    pub fn table(rows: &[Row]) -> String {
        let ms = |rs: &[RunResult], f: &Metric<'_>| pm(&rs.iter().map(f).collect::<Vec<_>>());
        let mut t = String::from("| model | test single RMSE | ACC₁ | ACC₂ | g | test fused g | fresh single RMSE | ACC₁ | ACC₂ | fresh fused ACC₂ | g | train time |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
        for (name, rs) in rows {
            t.push_str(&format!(
                "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                ms(rs, &|r| r.test.single.rmse),
                ms(rs, &|r| r.test.single.acc_speed),
                ms(rs, &|r| r.test.single.acc_dir),
                ms(rs, &|r| r.test.single.fitness),
                ms(rs, &|r| r.test.fused.fitness),
                ms(rs, &|r| fresh_of(r).single.rmse),
                ms(rs, &|r| fresh_of(r).single.acc_speed),
                ms(rs, &|r| fresh_of(r).single.acc_dir),
                ms(rs, &|r| fresh_of(r).fused.acc_dir),
                ms(rs, &|r| fresh_of(r).fused.fitness),
                human_s(rs.iter().map(|r| r.train_s).sum::<f64>() / rs.len().max(1) as f64),
            ));
        }
        t
    }

    pub fn header(&self, what: &str) -> String {
        format!(
            "# {what}, y = {} mm\n\nSimulated paper grid (5 speeds × {} round trips, data seed {}), split by round trip; up to {} epochs (patience {}, every {}th window, lr {}), seeds {:?}; every model also scored on fresh trials (2 round trips per speed, seeds 991 000+).\n\n",
            self.y, self.repetitions, self.data_seed, self.budget.epochs, self.budget.patience, self.budget.stride, self.budget.lr, self.seeds
        )
    }
}
