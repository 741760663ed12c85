//! `report`: one markdown report of everything `run-experiments` wrote under a directory.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

/// One markdown report (`<dir>/report.md`) of everything `run-experiments` wrote under a
/// directory, with the paper's result figures drawn from its runs (`<dir>/figures/`).
#[derive(Args, Debug)]
pub struct Report {
    #[arg(long, default_value = "results")]
    dir: PathBuf,
    /// Runs per optimiser and function of the benchmark table (0: leave it out).
    #[arg(long, default_value_t = 5)]
    benchmark_runs: u64,
}

impl Report {
    pub fn run(self) -> Result<()> {
        let p = wakeline_trainer::report::write(&self.dir, self.benchmark_runs)?;
        println!("report: {}", p.display());
        Ok(())
    }
}
