//! `train-job`: one full training of a farm job (`FullSpec` as JSON), run by a worker in a child
//! process of its own; prints the result (and the model, when the job keeps it) as one JSON line.

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_trainer::score::full::{self, FullSpec};

/// One full training as a farm's worker runs it (`--spec` JSON); prints its result as JSON.
#[derive(Args, Debug)]
pub struct TrainJob {
    /// The training, as the job carries it (JSON).
    #[arg(long)]
    spec: String,
}

impl TrainJob {
    pub fn run(self) -> Result<()> {
        let spec: FullSpec = serde_json::from_str(&self.spec).context("--spec")?;
        spec.validate()
            .map_err(|e| anyhow::anyhow!("--spec: impossible training: {e}"))?;
        let threads = rayon::current_num_threads();
        if threads != spec.threads as usize {
            bail!(
                "the job trains on {} threads and this process has {threads} (set RAYON_NUM_THREADS)",
                spec.threads
            );
        }
        let (ds, fresh) = (spec.dataset()?, spec.fresh()?);
        let out = full::run_on(&spec, &ds, &fresh)?;
        println!("{}", serde_json::to_string(&out.to_wire())?);
        Ok(())
    }
}
