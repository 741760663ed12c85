//! `plan`: the paper profile's trainings (`./run-experiments paper`), what one costs here, and the
//! wall time on 1, 4 and 16 farm workers. The cost of an epoch is measured, not assumed: two
//! fitness evaluations at the paper's budget (one and two epochs, the way a worker runs them: a
//! child process, one thread) give the fixed cost (simulating the trials, building the windows,
//! validating) and the cost of one more epoch.

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_trainer::farm::Job;
use wakeline_trainer::fit::task_weights::{last_json, FitnessResult, FitnessSpec};
use wakeline_trainer::fit::train::human_s;

/// The paper profile's trainings, their cost measured here, and the wall time on a farm.
#[derive(Args, Debug)]
pub struct Plan {
    /// Workers to plan for (one job each at a time).
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    workers: Vec<usize>,
    /// Use this cost instead of measuring it: fixed seconds and seconds per epoch of one
    /// fitness job at the paper's budget (`FIXED,PER_EPOCH`).
    #[arg(long, value_delimiter = ',')]
    cost: Vec<f64>,
}

/// One line of the plan: a step of the profile. Every step's jobs go to the farm, `batch` at a
/// time (a population of the search, or every training one command asks for), and a batch waits
/// for its last job.
struct Step {
    name: &'static str,
    jobs: f64,
    /// Epochs per job (an upper bound where early stopping may end it sooner).
    epochs: f64,
    /// Jobs sent at once.
    batch: f64,
}

/// A fitness evaluation at the paper's budget (lr 1e-4, every window, 10 round trips per speed).
fn paper_spec(epochs: usize) -> FitnessSpec {
    FitnessSpec {
        y_mm: 250.0,
        repetitions: 10,
        data_seed: 7,
        seed: 1,
        epochs,
        stride: 1,
        lr: 1e-4,
    }
}

fn measure(epochs: usize) -> Result<f64> {
    let exe = std::env::current_exe().context("locating wakeline-trainer")?;
    let job = Job::Fitness {
        spec: paper_spec(epochs),
        lambda: vec![1.0, 1.0, 1.0],
    };
    let out = job
        .process(&exe)
        .output()
        .context("running a fitness evaluation")?;
    let r: FitnessResult = last_json(&out)
        .map_err(|e| anyhow::anyhow!("the fitness evaluation at the paper's budget: {e}"))?;
    Ok(r.seconds)
}

impl Plan {
    pub fn run(self) -> Result<()> {
        if self.workers.is_empty() || self.workers.contains(&0) {
            bail!("--workers: one or more counts of at least 1");
        }
        let (fixed, per_epoch) = match self.cost.as_slice() {
            [f, e] if f.is_finite() && e.is_finite() && *f >= 0.0 && *e > 0.0 => (*f, *e),
            [] => {
                eprintln!("measuring one fitness job at the paper's budget, 1 and 2 epochs …");
                let one = measure(1)?;
                let two = measure(2)?;
                let e = (two - one).max(1e-3);
                ((one - e).max(0.0), e)
            }
            _ => bail!("--cost FIXED,PER_EPOCH: two finite seconds, the second positive"),
        };
        // `./run-experiments paper`, per case (y = 250 and 300) unless said: 3 methods × 5
        // search seeds × 30 agents × 10 iterations fitness evaluations of 20 epochs (an upper
        // bound: candidates met again come from the cache), the full trainings of up to 200
        // epochs (patience 10).
        let cases = 2.0;
        let steps = [
            Step {
                name: "weight search: fitness evaluations (20 epochs)",
                jobs: cases * 3.0 * 5.0 * 30.0 * 10.0,
                epochs: 20.0,
                batch: 30.0,
            },
            Step {
                name: "weight search: full trainings (4 × 10 seeds + 10 controls)",
                jobs: cases * 50.0,
                epochs: 200.0,
                batch: 50.0,
            },
            Step {
                name: "Table I (2 cases × 2 splits × 3 seeds)",
                jobs: 12.0,
                epochs: 200.0,
                batch: 12.0,
            },
            Step {
                name: "baselines (3 models × 3 seeds)",
                jobs: cases * 9.0,
                epochs: 200.0,
                batch: 9.0,
            },
            Step {
                name: "sequence length (3 more lengths × 3 seeds; sl 64 is the baselines')",
                jobs: cases * 9.0,
                epochs: 200.0,
                batch: 9.0,
            },
        ];
        println!(
            "one job at the paper's budget, measured here (one thread): {} fixed + {} per epoch\n",
            human_s(fixed),
            human_s(per_epoch)
        );
        println!("| step | jobs | epochs each (at most) | sent at once | one job | all of them, one core |");
        println!("|---|---|---|---|---|---|");
        for s in &steps {
            let one = fixed + s.epochs * per_epoch;
            println!(
                "| {} | {} | {} | {} | {} | {} |",
                s.name,
                s.jobs,
                s.epochs,
                s.batch,
                human_s(one),
                human_s(s.jobs * one)
            );
        }
        println!(
            "\nEvery step runs on the farm (`--pool`), one job per worker slot, counted here at one \
             core per job; the commands run one after another, and each batch (a population of \
             the search, or every training one command asks for) waits for its last job: \
             ceil(batch / workers) rounds per batch."
        );
        println!("\n| workers | weight search: fitness | full trainings | wall time |");
        println!("|---|---|---|---|");
        for &w in &self.workers {
            let wall = |s: &Step| {
                (s.jobs / s.batch) * (s.batch / w as f64).ceil() * (fixed + s.epochs * per_epoch)
            };
            let fitness = wall(&steps[0]);
            let full: f64 = steps[1..].iter().map(wall).sum();
            println!(
                "| {w} | {} | {} | {} |",
                human_s(fitness),
                human_s(full),
                human_s(fitness + full)
            );
        }
        Ok(())
    }
}
