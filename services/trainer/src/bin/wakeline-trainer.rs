//! wakeline-trainer: the remote training host. Pulls trials from a storage node over zenoh,
//! trains the estimator's model and publishes it to `wakeline/models/<name>`; runs the task-weight
//! optimisers' benchmark.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use wakeline_common::ZenohArgs;
use wakeline_estimator::dataset::{paper_labels, Dataset, SplitKind};
use wakeline_estimator::experiment::train_and_score;
use wakeline_estimator::fusion::FusionConfig;
use wakeline_estimator::model::ModelConfig;
use wakeline_estimator::modelfile;
use wakeline_estimator::train::TrainConfig;
use wakeline_trainer::optim::{bench, minimize, Method, OptConfig};
use wakeline_trainer::remote;

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-trainer",
    version,
    about = "Remote training host: trials from storage over zenoh → model → wakeline/models/<name>"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Pull every finished trial from a storage node, train, publish the model (and save it).
    Train {
        /// Storage node to pull from (wakeline/storage/<node>/trials/**).
        #[arg(long)]
        storage: String,
        /// Only this robot's trials.
        #[arg(long)]
        robot: Option<String>,
        /// Model name: published on wakeline/models/<name>.
        #[arg(long, default_value = "paper-grid")]
        name: String,
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, default_value_t = 20)]
        epochs: usize,
        #[arg(long, default_value_t = 5)]
        patience: usize,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value_t = 4)]
        stride: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "round-trip")]
        split: SplitKind,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// The optimisers on the standard benchmark functions (30-D, 30 agents, 500 iterations).
    Benchmark {
        #[arg(long, default_value = "woa")]
        method: Method,
        #[arg(long, default_value_t = 5)]
        runs: u64,
    },
}

fn main() {
    wakeline_common::run_main("wakeline-trainer", async {
        match Cli::parse().cmd {
            Cmd::Train {
                storage,
                robot,
                name,
                out,
                epochs,
                patience,
                lr,
                stride,
                seed,
                split,
                zenoh,
            } => {
                let session = zenoh.open_connected().await?;
                let trials = remote::fetch_trials(&session, &storage, robot.as_deref()).await?;
                let ds = Dataset::new(&trials, paper_labels(), 64)?;
                let cfg = ModelConfig::reference(ds.channels, 64, 5, 2);
                let tc = TrainConfig {
                    lr,
                    max_epochs: epochs.max(1),
                    patience: patience.max(1),
                    stride: stride.max(1),
                    seed,
                    split,
                    ..TrainConfig::default()
                };
                let what = format!("{} trials pulled from storage node {storage}", trials.len());
                let (trained, r) =
                    train_and_score(&name, &ds, &cfg, &tc, &FusionConfig::default(), &mut |l| {
                        tracing::info!("{}", l.line())
                    })?;
                let rec = modelfile::record(&trained, &name, &ds.spec, &what)?;
                if let Some(p) = &out {
                    modelfile::write(p, &rec)
                        .with_context(|| format!("writing {}", p.display()))?;
                }
                println!(
                    "{what}: model {} (best epoch {}), test {}",
                    rec.header.model_id,
                    r.best_epoch,
                    r.test.single.line()
                );
                remote::publish_model(&session, &rec).await?;
                println!("published on wakeline/models/{name}");
                wakeline_common::close(session).await
            }
            Cmd::Benchmark { method, runs } => {
                let fns: [(&str, fn(&[f64]) -> f64, f64); 4] = [
                    ("sphere", bench::sphere, 100.0),
                    ("rastrigin", bench::rastrigin, 5.12),
                    ("ackley", bench::ackley, 32.0),
                    ("rosenbrock", bench::rosenbrock, 30.0),
                ];
                for (fname, f, bound) in fns {
                    let mut sum = 0.0;
                    for seed in 1..=runs.max(1) {
                        let cfg = OptConfig {
                            method,
                            agents: 30,
                            iterations: 500,
                            lower: vec![-bound; 30],
                            upper: vec![bound; 30],
                            seed,
                        };
                        let mut eval = |x: &[f64]| f(x);
                        sum += minimize(&cfg, &mut eval).best_fitness;
                    }
                    println!(
                        "{method:?} {fname}: mean best {:.3e} over {} runs",
                        sum / runs.max(1) as f64,
                        runs.max(1)
                    );
                }
                Ok(())
            }
        }
    });
}
