//! wakeline-trainer: the training side. Trains the estimator's model on simulated trials,
//! recorded files, CSV recordings or trials pulled from storage over zenoh (and publishes it to
//! `wakeline/models/<name>`); scores models through the live estimator's chain; runs Table I,
//! the task-weight search, the baselines, the sequence-length study, the research probes and
//! the report of a profile. Each subcommand is a file of `cmd/`.

mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-trainer",
    version,
    about = "The training side: trials (simulated, recorded, CSV, from storage over zenoh) → model → file and wakeline/models/<name>; Table I, task weights, baselines, reports"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Train a model on simulated, recorded, stored or live trials; save and publish it.
    Train(cmd::train::Train),
    /// Score a model on fresh trials (every labelled window), single-window and fused.
    Eval(cmd::eval::Eval),
    /// Score a model's running per-pass estimates on fresh trials (the headline figures).
    Passes(cmd::passes::Passes),
    /// Calibrate a model's per-pass stage on simulated calibration trials and write it.
    Calibrate(cmd::calibrate::Calibrate),
    /// The paper's Table I on simulated data: both cases, both splits, several seeds.
    Table1(cmd::table1::Table1),
    /// One fitness evaluation of the task-weight search (one process per candidate).
    Fitness(cmd::fitness::Fitness),
    /// Task weights by WOA, GA and PSO, then full trainings against random weights.
    Weights(cmd::weights::Weights),
    /// A training farm's worker: runs the jobs a coordinator (`--pool`) sends.
    Worker(cmd::worker::Worker),
    /// One full training of a farm job (a worker runs it in a child process).
    #[command(hide = true)]
    TrainJob(cmd::train_job::TrainJob),
    /// The paper profile's trainings, their measured cost here, and the wall time on a farm.
    Plan(cmd::plan::Plan),
    /// Baselines beside the CNN-BiLSTM: a plain 1-D CNN and an STFT + 2-D CNN.
    Baselines(cmd::baselines::Baselines),
    /// Sequence-length study: the CNN-BiLSTM at sl ∈ {32, 48, 64, 80}.
    Seqlen(cmd::seqlen::Seqlen),
    /// Figures of a model on fresh trials: x̂ against x and the confusion matrices.
    Figures(cmd::figures::Figures),
    /// Train on external CSV recordings described by a label specification file.
    Csv(cmd::csv::Csv),
    /// Make a signing key (secret 0600, public KEY.pub for `--trust`).
    Keygen(cmd::keygen::Keygen),
    /// Sign a model file with a secret key (its id is verified first).
    Sign(cmd::sign::Sign),
    /// Publish a model file on wakeline/models/<name> (signing it first with --sign).
    Publish(cmd::publish::Publish),
    /// One markdown report of everything `run-experiments` wrote under a directory.
    Report(cmd::report::Report),
    /// The optimisers on the standard benchmark functions.
    Benchmark(cmd::benchmark::Benchmark),
    /// Research probe: does a window's speed come from the wake or from its trial?
    Fingerprint(cmd::fingerprint::Fingerprint),
    /// Research probe: the side-sensor lag as per-pass evidence of speed and direction.
    Lag(cmd::lag::Lag),
    /// Research probe: the wake's rise at a sensor as per-pass evidence of speed.
    Rise(cmd::rise::Rise),
    /// Research probe: pressure templates as per-pass evidence of speed and direction.
    Templates(cmd::templates::Templates),
}

fn main() {
    wakeline_common::run_main("wakeline-trainer", async {
        match Cli::parse().cmd {
            Cmd::Train(c) => c.run().await,
            Cmd::Publish(c) => c.run().await,
            Cmd::Eval(c) => c.run(),
            Cmd::Passes(c) => c.run(),
            Cmd::Calibrate(c) => c.run(),
            Cmd::Table1(c) => c.run(),
            Cmd::Fitness(c) => c.run(),
            Cmd::Weights(c) => c.run(),
            Cmd::Worker(c) => c.run().await,
            Cmd::TrainJob(c) => c.run(),
            Cmd::Plan(c) => c.run(),
            Cmd::Baselines(c) => c.run(),
            Cmd::Seqlen(c) => c.run(),
            Cmd::Figures(c) => c.run(),
            Cmd::Csv(c) => c.run(),
            Cmd::Keygen(c) => c.run(),
            Cmd::Sign(c) => c.run(),
            Cmd::Report(c) => c.run(),
            Cmd::Benchmark(c) => c.run(),
            Cmd::Fingerprint(c) => c.run(),
            Cmd::Lag(c) => c.run(),
            Cmd::Rise(c) => c.run(),
            Cmd::Templates(c) => c.run(),
        }
    });
}
