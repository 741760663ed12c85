//! What the studies of a model family share (`baselines`, `seqlen`): their data and budget, a
//! training reused when its JSON exists, and their tables.

use std::path::PathBuf;

use wakeline_estimate::FusionConfig;
use wakeline_model::model::ModelConfig;
use wakeline_trainer::fit::train::human_s;
use wakeline_trainer::score::experiment::{
    paper_case, score_fresh, train_and_score, RunResult, FRESH_SEED,
};
use wakeline_trainer::Dataset;

use super::args::Budget;
use super::common::{fresh_of, pm, Metric};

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
}

pub type Row = (String, Vec<RunResult>);

impl StudyArgs {
    pub fn fresh(&self, sl: usize) -> anyhow::Result<Dataset> {
        Ok(paper_case(self.y, FRESH_SEED, 2, sl)?)
    }

    /// Trains (or reuses a finished run's JSON) and scores on the test split and fresh trials.
    pub fn run<N: wakeline_model::model::Net>(
        &self,
        name: &str,
        ds: &Dataset,
        fresh: &Dataset,
        seed: u64,
    ) -> anyhow::Result<RunResult> {
        std::fs::create_dir_all(&self.out)?;
        let path = self.out.join(format!("{name}-y{}-seed{seed}.json", self.y));
        if let Some(r) = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
        {
            tracing::info!(file = %path.display(), "reusing a finished run");
            return Ok(r);
        }
        let cfg = ModelConfig::reference(ds.channels, ds.sl, 5, 2);
        tracing::info!(name, seed, sl = ds.sl, "training");
        let (trained, mut r) = train_and_score::<N>(
            name,
            ds,
            &cfg,
            &self.budget.train_config(seed),
            &FusionConfig::default(),
            None,
            &mut |l| tracing::info!("{}", l.line()),
        )?;
        r.fresh = Some(score_fresh(&trained, fresh, &FusionConfig::default()));
        std::fs::write(&path, serde_json::to_string_pretty(&r)?)?;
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
