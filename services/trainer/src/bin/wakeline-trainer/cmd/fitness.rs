//! `fitness`: one fitness evaluation of the task-weight search (`weights` runs one process per
//! candidate): a reduced training with these task weights, the validation g printed as JSON.

use anyhow::Result;
use clap::Args;
use wakeline_model::model::{ModelConfig, WakeNet};
use wakeline_trainer::fit::task_weights::FitnessResult;
use wakeline_trainer::fit::train::{train, TrainConfig};
use wakeline_trainer::score::experiment::paper_case;

/// One fitness evaluation (used by `weights`, one process per candidate): train with these task
/// weights on a reduced budget and print the validation g as JSON.
#[derive(Args, Debug)]
pub struct Fitness {
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 3)]
    epochs: usize,
    #[arg(long, default_value_t = 8)]
    stride: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, value_delimiter = ',')]
    lambda: Vec<f64>,
}

impl Fitness {
    pub fn run(self) -> Result<()> {
        let lambda: [f64; 3] =
            self.lambda.clone().try_into().map_err(|v: Vec<f64>| {
                anyhow::anyhow!("--lambda takes 3 weights, got {}", v.len())
            })?;
        let t0 = std::time::Instant::now();
        let ds = paper_case(self.y, self.data_seed, self.repetitions, 64)?;
        let cfg = ModelConfig::reference(ds.channels, 64, 5, 2);
        let tc = TrainConfig {
            lr: self.lr,
            max_epochs: self.epochs.max(1),
            patience: self.epochs.max(1),
            stride: self.stride.max(1),
            seed: self.seed,
            lambda,
            ..TrainConfig::default()
        };
        let t = train::<WakeNet>(&ds, &cfg, &tc, &mut |_| {})?;
        let r = FitnessResult {
            lambda: lambda.to_vec(),
            fitness: t.val.fitness,
            val: t.val.clone(),
            seconds: t0.elapsed().as_secs_f64(),
        };
        println!("{}", serde_json::to_string(&r)?);
        Ok(())
    }
}
