//! `benchmark`: the optimisers on the standard benchmark functions.

use anyhow::Result;
use clap::Args;
use wakeline_trainer::fit::optim::{bench, Method};

/// The optimisers on the standard benchmark functions (30-D, 30 agents, 500 iterations).
#[derive(Args, Debug)]
pub struct Benchmark {
    #[arg(long, default_value = "woa")]
    method: Method,
    #[arg(long, default_value_t = 5)]
    runs: u64,
}

impl Benchmark {
    pub fn run(self) -> Result<()> {
        let (method, runs) = (self.method, self.runs);
        for (fname, f, bound) in bench::FUNCTIONS {
            let rs = bench::runs(method, f, bound, runs);
            let mean = rs.iter().map(|r| r.best_fitness).sum::<f64>() / rs.len() as f64;
            println!(
                "{method:?} {fname}: mean best {mean:.3e} over {} runs",
                rs.len()
            );
        }
        Ok(())
    }
}
