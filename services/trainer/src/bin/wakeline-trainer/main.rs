//! wakeline-trainer: the training side. Trains the estimator's model on simulated trials,
//! recorded files, CSV recordings or trials pulled from storage over zenoh (and publishes it to
//! `wakeline/models/<name>`); scores models; runs Table I, the task-weight search, the baselines,
//! the sequence-length study and the report of a profile.

mod paper;

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use wakeline_model::fusion::FusionConfig;
use wakeline_model::model::ModelConfig;
use wakeline_model::modelfile;
use wakeline_trainer::dataset::{Dataset, SplitKind};
use wakeline_trainer::experiment::{
    paper_case, paper_case_with, score_fresh, train_and_score, FRESH_SEED,
};
use wakeline_trainer::optim::{bench, minimize, Method, OptConfig};
use wakeline_trainer::train::{human_s, train, TrainConfig};
use wakeline_trainer::weights::{FitnessResult, FitnessSpec, SubprocessEval};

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
    /// Train a model on simulated trials of the paper grid (default), recorded trial files
    /// (--trial), a storage node's trials (--storage) or trials collected live (--live); save it,
    /// and publish it on wakeline/models/<name> when the trials came over zenoh.
    Train(paper::TrainCmd),
    /// Score a model on freshly simulated trials (every labelled window), single and fused.
    Eval(paper::EvalCmd),
    /// The paper's Table I on simulated data: both cases, both splits, several seeds.
    Table1(paper::Table1Cmd),
    /// Does a window's speed come from the wake or from its trial? A nearest-neighbour probe on
    /// held-out round trips and fresh trials, with and without the input stage.
    Fingerprint(paper::FingerprintCmd),
    /// Score a model's running estimates per pass on fresh trials (speed and direction after
    /// 5, 10, 20 s and at the end of each pass; x̂ per 20 mm bin; accuracy against time).
    Passes(paper::PassesCmd),
    /// The side-sensor lag as per-pass evidence of speed and direction: calibrated on
    /// calibration trials, scored on fresh trials alone and with the x̂ track's slope.
    Lag(paper::LagCmd),
    /// Pressure templates as per-pass evidence of speed and direction: built from calibration
    /// trials, scaled on tuning trials, scored on fresh trials alone and with the slope.
    Templates(paper::TemplatesCmd),
    /// Calibrate a model's per-pass stage on simulated calibration trials and write it.
    Calibrate(paper::CalibrateCmd),
    /// One fitness evaluation (used by `weights`, one process per candidate): train with these
    /// task weights on a reduced budget and print the validation g as JSON.
    Fitness {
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
    },
    /// Task weights by WOA, GA and PSO (same evaluation budget), then full trainings with each
    /// best weight vector and with random weights (the control); writes a markdown report with
    /// the tables and an SVG of the convergence.
    Weights(WeightsRun),
    /// Baselines beside the CNN-BiLSTM (same splits, heads and budget): a plain 1-D CNN and an
    /// STFT + 2-D CNN; markdown report.
    Baselines {
        #[command(flatten)]
        study: StudyArgs,
    },
    /// Sequence-length study: the CNN-BiLSTM at sl ∈ {32, 48, 64, 80}; markdown report + SVG.
    Seqlen {
        #[arg(long, value_delimiter = ',', default_value = "32,48,64,80")]
        sls: Vec<usize>,
        #[command(flatten)]
        study: StudyArgs,
    },
    /// Figures of a model on fresh trials: x̂ against x (SVG) and the confusion matrices of speed
    /// and direction, single-window and fused (markdown).
    Figures {
        /// Model file (default: the shipped model).
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value_t = 250.0)]
        y: f64,
        #[arg(long, default_value_t = 1)]
        repetitions: u32,
        #[arg(long, default_value_t = 991)]
        data_seed: u64,
        #[arg(long, default_value = "docs/figures")]
        out: PathBuf,
    },
    /// Train on external CSV recordings described by a label specification file (e.g. the
    /// leg-kick recordings with examples/leg-kick-labels.json); scores held-out sweeps.
    Csv {
        /// Label specification (JSON: columns, scale, classes; see examples/).
        #[arg(long)]
        labels: PathBuf,
        /// CSV files.
        #[arg(long = "csv", required = true, num_args = 1..)]
        files: Vec<PathBuf>,
        #[arg(long, default_value_t = 64)]
        sl: usize,
        #[arg(long, default_value_t = 20)]
        epochs: usize,
        #[arg(long, default_value_t = 5)]
        patience: usize,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value_t = 2)]
        stride: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value = "leg-kick")]
        name: String,
        #[arg(long)]
        out: Option<PathBuf>,
        /// Sign the model with this secret key.
        #[arg(long, requires = "out")]
        sign: Option<PathBuf>,
        #[command(flatten)]
        checkpoint: paper::CheckpointArgs,
        /// fused (default) or burn (the engine before, for comparison).
        #[arg(long, default_value = "fused")]
        engine: wakeline_trainer::train::TrainEngine,
    },
    /// Make a signing key: the secret at OUT (mode 0600, never overwritten; keep it out of git)
    /// and the public key at OUT.pub, for estimators' `--trust`.
    Keygen {
        #[arg(long)]
        out: PathBuf,
        /// The key's name in its public file (default: the file's stem).
        #[arg(long)]
        name: Option<String>,
    },
    /// Sign a model file with a secret key (its id is verified first).
    Sign {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        key: PathBuf,
        /// Where to write the signed model (default: over the input).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Publish a model file on wakeline/models/<name> (signing it first with --sign).
    Publish {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        sign: Option<PathBuf>,
        #[command(flatten)]
        zenoh: wakeline_common::ZenohArgs,
    },
    /// One markdown report (`<dir>/report.md`) of everything `run-experiments` wrote under a
    /// directory, with the paper's result figures drawn from its runs (`<dir>/figures/`).
    Report {
        #[arg(long, default_value = "results")]
        dir: PathBuf,
        /// Runs per optimiser and function of the benchmark table (0: leave it out).
        #[arg(long, default_value_t = 5)]
        benchmark_runs: u64,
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
            Cmd::Train(c) => c.run().await,
            Cmd::Eval(c) => c.run(),
            Cmd::Table1(c) => c.run(),
            Cmd::Fingerprint(c) => c.run(),
            Cmd::Passes(c) => c.run(),
            Cmd::Lag(c) => c.run(),
            Cmd::Templates(c) => c.run(),
            Cmd::Calibrate(c) => c.run(),
            Cmd::Fitness {
                y,
                repetitions,
                data_seed,
                seed,
                epochs,
                stride,
                lr,
                lambda,
            } => {
                let lambda: [f64; 3] = lambda.try_into().map_err(|v: Vec<f64>| {
                    anyhow::anyhow!("--lambda takes 3 weights, got {}", v.len())
                })?;
                let t0 = std::time::Instant::now();
                let ds = paper_case(y, data_seed, repetitions, 64)?;
                let cfg = ModelConfig::reference(ds.channels, 64, 5, 2);
                let tc = TrainConfig {
                    lr,
                    max_epochs: epochs.max(1),
                    patience: epochs.max(1),
                    stride: stride.max(1),
                    seed,
                    lambda,
                    ..TrainConfig::default()
                };
                let t = train::<wakeline_model::model::WakeNet>(&ds, &cfg, &tc, &mut |_| {})?;
                let r = FitnessResult {
                    lambda: lambda.to_vec(),
                    fitness: t.val.fitness,
                    val: t.val.clone(),
                    seconds: t0.elapsed().as_secs_f64(),
                };
                println!("{}", serde_json::to_string(&r)?);
                Ok(())
            }
            Cmd::Weights(w) => w.run(),
            Cmd::Figures {
                model,
                y,
                repetitions,
                data_seed,
                out,
            } => figures(model, y, repetitions, data_seed, &out),
            Cmd::Csv {
                labels,
                files,
                sl,
                epochs,
                patience,
                lr,
                stride,
                seed,
                name,
                out,
                sign,
                checkpoint,
                engine,
            } => {
                checkpoint.check(engine)?;
                let signer = paper::read_signer(sign.as_deref())?;
                let lf = wakeline_trainer::csvimport::LabelFile::read(&labels)?;
                let ds = wakeline_trainer::csvimport::dataset(&files, &lf, sl)?;
                let names = lf.class_names();
                let cfg = ModelConfig::reference(ds.channels, sl, names.len(), 2);
                let tc = TrainConfig {
                    lr,
                    max_epochs: epochs.max(1),
                    patience: patience.max(1),
                    stride: stride.max(1),
                    eval_stride: 1,
                    seed,
                    engine,
                    ..TrainConfig::default()
                };
                let mut t =
                    wakeline_trainer::train::train_resumable::<wakeline_model::model::WakeNet>(
                        &ds,
                        &cfg,
                        &tc,
                        checkpoint.get().as_ref(),
                        &mut |l| tracing::info!("{}", l.line()),
                    )?;
                let (_, m) =
                    wakeline_trainer::train::evaluate(&t.model, &ds, &t.norm, &t.split.test, &cfg);
                let sweeps = |ws: &[wakeline_trainer::dataset::WindowRef]| {
                    ws.iter()
                        .map(|w| (w.series, ds.label(*w).round_trip()))
                        .collect::<std::collections::BTreeSet<_>>()
                        .len()
                };
                println!(
                    "{} recordings, {} / {} / {} sweeps for training / validation / test; best epoch {} of {}",
                    files.len(),
                    sweeps(&t.split.train),
                    sweeps(&t.split.val),
                    sweeps(&t.split.test),
                    t.best_epoch,
                    t.history.len()
                );
                println!(
                    "held-out sweeps: x̂ RMSE {:.4} (normalised; {:.1} mm), class ({}) accuracy {:.3}, direction accuracy {:.3}, n {}",
                    m.rmse,
                    m.rmse * f64::from(lf.x_clip_mm),
                    lf.class_column,
                    m.acc_speed,
                    m.acc_dir,
                    m.n
                );
                println!("class confusion (rows true, columns estimated; classes {names:?}):");
                for (i, row) in m.confusion_speed.iter().enumerate() {
                    if row.iter().any(|&v| v > 0) {
                        println!("  {:>3}: {:?}", names[i], row);
                    }
                }
                // The running estimates over each held-out sweep: the recordings replayed whole
                // through the fuser and the per-pass stage, scored on the test sweeps only. Its
                // default parameters (no calibration trials here), without the entry side: the
                // classes are not speeds, so the time a leader needs to reach the centre is
                // unknown.
                let all: Vec<usize> = (0..ds.series.len()).collect();
                let mut reps = wakeline_trainer::passes::replay(
                    &t.model,
                    &ds,
                    &t.norm,
                    &cfg,
                    &all,
                    paper::PASS_HOP,
                );
                let test: std::collections::BTreeSet<(u32, u32)> = t
                    .split
                    .test
                    .iter()
                    .map(|w| (w.series, ds.label(*w).round_trip()))
                    .collect();
                for r in &mut reps {
                    for l in &mut r.label {
                        if l.is_some_and(|l| !test.contains(&(r.series as u32, l.round_trip()))) {
                            *l = None;
                        }
                    }
                }
                // The model file carries the same stage, so an estimator runs it as scored here.
                t.pass = wakeline_model::pass::PassConfig {
                    side_memory_s: 0.0,
                    side_logodds: 0.0,
                    ..t.pass.clone()
                };
                let rep = wakeline_trainer::passes::score(
                    &reps,
                    &ds,
                    &FusionConfig::default(),
                    &t.pass,
                    paper::PASS_HOP,
                );
                println!(
                    "running estimates over the held-out sweeps (a sweep is a pass; \"speed\" is the class; the per-pass speed is the x̂ slope's, meaningless here):\n{}",
                    rep.markdown(&ds.spec.speed_classes_mm_min)
                );
                if let Some(p) = &out {
                    let what = format!(
                        "{} CSV recordings ({}), classes {names:?}",
                        files.len(),
                        lf.description
                    );
                    let mut rec = t.record(&name, &ds.spec, &what)?;
                    paper::seal(&mut rec, signer.as_ref())?;
                    modelfile::write(p, &rec)?;
                    println!("model {} → {}", rec.header.model_id, p.display());
                }
                Ok(())
            }
            Cmd::Keygen { out, name } => {
                let name = match name {
                    Some(n) => n,
                    None => out
                        .file_stem()
                        .map(|s| s.to_string_lossy().into_owned())
                        .context("--out names no file")?,
                };
                let key = wakeline_trust::Signer::generate(&name)?;
                let public = key.write(&out)?;
                println!(
                    "key {name} ({}): secret {}, public {}",
                    wakeline_trust::fingerprint(&key.public_key()),
                    out.display(),
                    public.display()
                );
                Ok(())
            }
            Cmd::Sign { model, key, out } => {
                let signer = wakeline_trust::Signer::read(&key).context("--key")?;
                let mut rec = modelfile::record_at(Some(&model))
                    .with_context(|| format!("model {}", model.display()))?;
                paper::seal(&mut rec, Some(&signer))?;
                let out = out.unwrap_or(model);
                modelfile::write(&out, &rec)?;
                println!("→ {}", out.display());
                Ok(())
            }
            Cmd::Publish { model, sign, zenoh } => {
                let signer = paper::read_signer(sign.as_deref())?;
                let mut rec = modelfile::record_at(Some(&model))
                    .with_context(|| format!("model {}", model.display()))?;
                // Signing checks the id first; an unsigned record is checked here.
                match &signer {
                    Some(_) => paper::seal(&mut rec, signer.as_ref())?,
                    None => modelfile::verify_id(&rec)
                        .with_context(|| format!("model {}", model.display()))?,
                }
                let session = zenoh.open_connected().await?;
                wakeline_trainer::remote::publish_model(&session, &rec).await?;
                println!(
                    "published {} on wakeline/models/{}",
                    rec.header.model_id, rec.header.name
                );
                wakeline_common::close(session).await
            }
            Cmd::Baselines { study } => study.baselines(),
            Cmd::Seqlen { sls, study } => study.seqlen(&sls),
            Cmd::Report {
                dir,
                benchmark_runs,
            } => {
                let p = wakeline_trainer::report::write(&dir, benchmark_runs)?;
                println!("report: {}", p.display());
                Ok(())
            }
            Cmd::Benchmark { method, runs } => {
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
    });
}

#[derive(clap::Args, Debug)]
struct WeightsRun {
    #[arg(long, value_delimiter = ',', default_value = "woa,ga,pso")]
    methods: Vec<Method>,
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    #[arg(long, default_value_t = 6)]
    agents: usize,
    #[arg(long, default_value_t = 5)]
    iterations: usize,
    /// Candidates trained at once (one process each; default: the cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Reduced budget per fitness evaluation, epochs.
    #[arg(long, default_value_t = 3)]
    fitness_epochs: usize,
    /// Full trainings (the stride and lr also apply to the fitness evaluations).
    #[command(flatten)]
    budget: Budget,
    /// Random weight vectors trained as the control.
    #[arg(long, default_value_t = 3)]
    controls: usize,
    /// Round trips per speed of the fresh trials every final model is scored on.
    #[arg(long, default_value_t = 2)]
    fresh_repetitions: u32,
    /// Seed of the search (initial population, the fitness trainings, the random controls).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Initial populations of repeated searches per method (the paper repeats each optimiser
    /// five times varying only its initial weights; the fitness trainings keep `--seed`, so
    /// repeats share the cache). Default: one search with `--seed`. The full trainings use the
    /// first search's best λ.
    #[arg(long, value_delimiter = ',')]
    search_seeds: Vec<u64>,
    /// Seeds of the full trainings: every optimised weight vector and the equal weights are
    /// trained once per seed; random control k is trained with the k-th seed (cycling).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    final_seeds: Vec<u64>,
    #[arg(long, default_value = "results/weights")]
    out: PathBuf,
}

#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct FinalRow {
    name: String,
    lambda: [f64; 3],
    result: wakeline_trainer::experiment::RunResult,
}

impl WeightsRun {
    fn run(&self) -> anyhow::Result<()> {
        let jobs = self
            .jobs
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        std::fs::create_dir_all(&self.out)
            .with_context(|| format!("creating {}", self.out.display()))?;
        let exe = std::env::current_exe().context("locating wakeline-trainer")?;
        let spec = FitnessSpec {
            y_mm: self.y,
            repetitions: self.repetitions,
            data_seed: self.data_seed,
            seed: self.seed,
            epochs: self.fitness_epochs,
            stride: self.budget.stride,
            lr: self.budget.lr,
        };
        let tag = format!("y{}", self.y);
        let mut rows = Vec::new();
        // (method, best validation g, its candidates' training time in minutes): the paper's
        // figure comparing the optimisers.
        let mut compare: Vec<(String, f64, f64)> = Vec::new();
        let mut curves = Vec::new();
        let mut finals: Vec<(String, [f64; 3])> = Vec::new();
        let search_seeds = or_seed(&self.search_seeds, self.seed);
        for &method in &self.methods {
            // (best g, compute in s) of every search of this method.
            let mut searches: Vec<(f64, f64)> = Vec::new();
            for (k, &search_seed) in search_seeds.iter().enumerate() {
                let cache = self.out.join(spec.cache_name());
                let mut eval = SubprocessEval::new(exe.clone(), spec.clone(), jobs, cache);
                let cached = eval.cached();
                let cfg = OptConfig {
                    method,
                    agents: self.agents,
                    iterations: self.iterations,
                    lower: vec![0.01; 3],
                    upper: vec![1.0; 3],
                    seed: search_seed,
                };
                let t0 = std::time::Instant::now();
                tracing::info!(
                    ?method,
                    search_seed,
                    agents = self.agents,
                    iterations = self.iterations,
                    cached,
                    "optimising task weights"
                );
                let r = minimize(&cfg, &mut eval);
                let secs = t0.elapsed().as_secs_f64();
                // The compute a search costs, cache or not: its distinct candidates' training time.
                let distinct: std::collections::BTreeMap<String, f64> = eval
                    .history
                    .iter()
                    .map(|h| (wakeline_trainer::weights::key(&h.lambda), h.seconds))
                    .collect();
                let compute: f64 = distinct.values().sum();
                let best: [f64; 3] = [r.best[0], r.best[1], r.best[2]];
                println!(
                    "{method:?} (search seed {search_seed}): best λ = ({:.3}, {:.3}, {:.3}), validation g {:.4}; {} evaluations, {} distinct, {} trained by this run; candidates' training time {}, this run {}",
                    best[0], best[1], best[2], r.best_fitness, r.evaluations, distinct.len(), eval.trained, human_s(compute), human_s(secs)
                );
                searches.push((r.best_fitness, compute));
                rows.push(format!(
                    "| {method:?} | {search_seed} | ({:.3}, {:.3}, {:.3}) | {:.4} | {} | {} | {} |",
                    best[0],
                    best[1],
                    best[2],
                    r.best_fitness,
                    r.evaluations,
                    distinct.len(),
                    human_s(compute)
                ));
                let json = if k == 0 {
                    format!("{method:?}-{tag}.json")
                } else {
                    format!("{method:?}-{tag}-search{search_seed}.json")
                };
                std::fs::write(
                    self.out.join(json.to_lowercase()),
                    serde_json::to_string_pretty(&r)?,
                )?;
                if k == 0 {
                    curves.push((
                        format!("{method:?}"),
                        r.curve
                            .iter()
                            .enumerate()
                            .map(|(i, g)| ((i + 1) as f64, *g))
                            .collect(),
                    ));
                    finals.push((format!("{method:?}-optimised"), best));
                }
            }
            let g: Vec<f64> = searches.iter().map(|x| x.0).collect();
            let t: Vec<f64> = searches.iter().map(|x| x.1 / 60.0).collect();
            if searches.len() > 1 {
                rows.push(format!(
                    "| **{method:?}, mean ± std of {} searches** | | | {} | | | {} min |",
                    searches.len(),
                    pm(&g),
                    pm(&t)
                ));
            }
            compare.push((
                format!("{method:?}"),
                wakeline_model::metrics::mean_std(&g).0,
                wakeline_model::metrics::mean_std(&t).0,
            ));
        }
        let seeds = or_seed(&self.final_seeds, self.seed);
        finals.push(("equal (1, 1, 1)".into(), [1.0, 1.0, 1.0]));
        let mut runs: Vec<(String, [f64; 3], u64)> = finals
            .iter()
            .flat_map(|(n, l)| seeds.iter().map(|&s| (n.clone(), *l, s)))
            .collect();
        let mut rng = wakeline_testbed::rng::Rng::fork(self.seed, 0xc0de);
        for k in 0..self.controls {
            let l = [
                0.01 + 0.99 * rng.uniform(),
                0.01 + 0.99 * rng.uniform(),
                0.01 + 0.99 * rng.uniform(),
            ];
            runs.push((format!("random {}", k + 1), l, seeds[k % seeds.len()]));
        }
        // Full trainings, scored on the test round trips and on fresh trials.
        let ds = paper_case(self.y, self.data_seed, self.repetitions, 64)?;
        let fresh = paper_case(self.y, FRESH_SEED, self.fresh_repetitions.max(1), 64)?;
        let cfg = ModelConfig::reference(ds.channels, 64, 5, 2);
        let mut done: Vec<FinalRow> = Vec::new();
        for (i, (name, lambda, seed)) in runs.iter().enumerate() {
            let path = self.out.join(format!(
                "final-{tag}-{}-seed{seed}.json",
                name.replace([' ', '(', ')', ','], "")
            ));
            let cached: Option<FinalRow> = std::fs::read_to_string(&path)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok());
            let row = match cached {
                // JSON need not give a float back to the last bit: compare with a tolerance.
                Some(r)
                    if r.result.seed == *seed
                        && r.lambda
                            .iter()
                            .zip(lambda)
                            .all(|(a, b)| (a - b).abs() <= 1e-9 * b.abs().max(1.0)) =>
                {
                    r
                }
                _ => {
                    let tc = TrainConfig {
                        lambda: *lambda,
                        ..self.budget.train_config(*seed)
                    };
                    tracing::info!(
                        name,
                        ?lambda,
                        seed,
                        run = i + 1,
                        of = runs.len(),
                        "full training"
                    );
                    let (trained, mut result) = train_and_score::<wakeline_model::model::WakeNet>(
                        name,
                        &ds,
                        &cfg,
                        &tc,
                        &FusionConfig::default(),
                        None,
                        &mut |l| tracing::info!("{}", l.line()),
                    )?;
                    result.fresh = Some(score_fresh(&trained, &fresh, &FusionConfig::default()));
                    let row = FinalRow {
                        name: name.clone(),
                        lambda: *lambda,
                        result,
                    };
                    std::fs::write(&path, serde_json::to_string_pretty(&row)?)?;
                    row
                }
            };
            done.push(row);
        }
        let table = final_table(&done);
        let table1 = table1_layout(self.y, &done);
        let svg = wakeline_trainer::svg::line_chart(
            &format!("Task-weight search, y = {} mm: best validation g", self.y),
            "iteration",
            "best g so far",
            &curves,
        );
        let svg_name = format!("convergence-{tag}.svg");
        std::fs::write(self.out.join(&svg_name), svg)?;
        // The paper's figure comparing the optimisers: best fitness and compute, one chart each.
        let mut methods_svg = String::new();
        for (key, title, pick) in [
            ("fitness", "best validation g", 1usize),
            ("compute", "compute of the candidates (min)", 2),
        ] {
            let name = format!("methods-{key}-{tag}.svg");
            std::fs::write(
                self.out.join(&name),
                wakeline_trainer::svg::bar_chart(
                    &format!(
                        "WOA, GA and PSO, y = {} mm: {title}, mean of {} search(es)",
                        self.y,
                        search_seeds.len()
                    ),
                    title,
                    &[title.to_owned()],
                    &compare
                        .iter()
                        .map(|c| (c.0.clone(), vec![if pick == 1 { c.1 } else { c.2 }]))
                        .collect::<Vec<_>>(),
                ),
            )?;
            methods_svg.push_str(&format!(" ![{title}]({name})"));
        }
        let report = format!(
            "# Task weights, y = {y} mm\n\nFitness: validation g after {fe} epochs (stride {st}, lr {lr}) per candidate, {a} agents × {it} iterations per method, λ ∈ [0.01, 1]³, up to {j} candidates trained at once (by this run).\n\n| method | search seed | best λ | validation g | evaluations | distinct candidates | their training time (Σ, one core each) |\n|---|---|---|---|---|---|---|\n{rows}\n\n![convergence]({svg_name}){methods_svg}\n\nFull trainings ({ep} epochs, patience {pa}, seeds {seeds:?}; random control k with the k-th seed), test round trips single-window and fused, and fresh trials fused; mean ± std over seeds:\n\n{table}\n{table1}",
            y = self.y,
            fe = self.fitness_epochs,
            st = self.budget.stride,
            lr = self.budget.lr,
            a = self.agents,
            it = self.iterations,
            j = jobs,
            rows = rows.join("\n"),
            ep = self.budget.epochs,
            pa = self.budget.patience,
            seeds = seeds,
        );
        let report_path = self.out.join(format!("report-{tag}.md"));
        std::fs::write(&report_path, &report)?;
        println!("{report}");
        println!("report: {}", report_path.display());
        Ok(())
    }
}

/// The seeds given, or the one default seed when none were.
fn or_seed(seeds: &[u64], seed: u64) -> Vec<u64> {
    if seeds.is_empty() {
        vec![seed]
    } else {
        seeds.to_vec()
    }
}

/// Mean ± std of a metric over runs (just the value for one run).
fn pm(v: &[f64]) -> String {
    let (m, sd) = wakeline_model::metrics::mean_std(v);
    if v.len() > 1 {
        format!("{m:.4} ± {sd:.4}")
    } else {
        format!("{m:.4}")
    }
}

type Metric<'a> = dyn Fn(&wakeline_trainer::experiment::RunResult) -> f64 + 'a;

fn over(rows: &[&wakeline_trainer::experiment::RunResult], f: &Metric<'_>) -> String {
    pm(&rows.iter().map(|r| f(r)).collect::<Vec<_>>())
}

fn fresh_of(r: &wakeline_trainer::experiment::RunResult) -> &wakeline_trainer::eval::Evaluation {
    r.fresh.as_ref().unwrap_or(&r.test)
}

/// The full trainings of the weight search, one row per weight vector (mean ± std over seeds).
fn final_table(done: &[FinalRow]) -> String {
    let mut groups: Vec<(
        &str,
        [f64; 3],
        Vec<&wakeline_trainer::experiment::RunResult>,
    )> = Vec::new();
    for r in done {
        match groups.iter_mut().find(|g| g.0 == r.name && g.1 == r.lambda) {
            Some(g) => g.2.push(&r.result),
            None => groups.push((&r.name, r.lambda, vec![&r.result])),
        }
    }
    let mut t = String::from("| weights | λ | seeds | test single RMSE | ACC₁ | ACC₂ | g | test fused ACC₁ | ACC₂ | g | fresh fused RMSE | ACC₁ | ACC₂ | g |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for (name, l, rs) in &groups {
        t.push_str(&format!(
            "| {name} | ({:.3}, {:.3}, {:.3}) | {:?} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            l[0],
            l[1],
            l[2],
            rs.iter().map(|r| r.seed).collect::<Vec<_>>(),
            over(rs, &|r| r.test.single.rmse),
            over(rs, &|r| r.test.single.acc_speed),
            over(rs, &|r| r.test.single.acc_dir),
            over(rs, &|r| r.test.single.fitness),
            over(rs, &|r| r.test.fused.acc_speed),
            over(rs, &|r| r.test.fused.acc_dir),
            over(rs, &|r| r.test.fused.fitness),
            over(rs, &|r| fresh_of(r).fused.rmse),
            over(rs, &|r| fresh_of(r).fused.acc_speed),
            over(rs, &|r| fresh_of(r).fused.acc_dir),
            over(rs, &|r| fresh_of(r).fused.fitness),
        ));
    }
    t
}

/// Table I of the paper in its own layout: the WOA-optimised weights against random weights.
fn table1_layout(y: f64, done: &[FinalRow]) -> String {
    let opt: Vec<_> = done
        .iter()
        .filter(|r| r.name == "Woa-optimised")
        .map(|r| &r.result)
        .collect();
    let rnd: Vec<_> = done
        .iter()
        .filter(|r| r.name.starts_with("random"))
        .map(|r| &r.result)
        .collect();
    if opt.is_empty() || rnd.is_empty() {
        return String::new();
    }
    type Pick = fn(&wakeline_trainer::experiment::RunResult) -> &wakeline_model::metrics::Metrics;
    let evals: [(&str, Pick); 3] = [
        ("test round trips, single window", |r| &r.test.single),
        ("test round trips, fused", |r| &r.test.fused),
        ("fresh trials, fused", |r| &fresh_of(r).fused),
    ];
    let mut t = format!(
        "\n## Table I layout, y = {y} mm: optimised (WOA, {} seeds) against random weights ({} draws)\n\n| case | estimate | RMSE of x̂ | ACC₁ of v̂ | ACC₂ of d̂ | fitness g |\n|---|---|---|---|---|---|\n",
        opt.len(),
        rnd.len()
    );
    let mut change = Vec::new();
    for (what, pick) in evals {
        for (tag, rs) in [("w. OPT params", &opt), ("w. RND params", &rnd)] {
            t.push_str(&format!(
                "| y = {y} ({tag}) | {what} | {} | {} | {} | {} |\n",
                over(rs, &|r| pick(r).rmse),
                over(rs, &|r| pick(r).acc_speed),
                over(rs, &|r| pick(r).acc_dir),
                over(rs, &|r| pick(r).fitness),
            ));
        }
        let mean = |rs: &[&wakeline_trainer::experiment::RunResult]| {
            rs.iter().map(|r| pick(r).fitness).sum::<f64>() / rs.len() as f64
        };
        let (o, r) = (mean(&opt), mean(&rnd));
        change.push(format!("{what} {:+.1} %", 100.0 * (o - r) / r));
    }
    t.push_str(&format!(
        "\nMean g with the optimised weights relative to random weights: {} (the paper: −57 % at 250 mm, −17 % at 300 mm).\n",
        change.join("; ")
    ));
    t
}

/// Budget and data of a study (the Table I budget by default).
#[derive(clap::Args, Debug, Clone)]
struct StudyArgs {
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    #[arg(long, value_delimiter = ',', default_value = "1")]
    seeds: Vec<u64>,
    #[command(flatten)]
    budget: Budget,
    #[arg(long, default_value = "results/studies")]
    out: PathBuf,
}

type Row = (String, Vec<wakeline_trainer::experiment::RunResult>);

impl StudyArgs {
    fn fresh(&self, sl: usize) -> anyhow::Result<Dataset> {
        Ok(paper_case(self.y, FRESH_SEED, 2, sl)?)
    }

    /// Trains (or reuses a finished run's JSON) and scores on the test split and fresh trials.
    fn run<N: wakeline_model::model::Net>(
        &self,
        name: &str,
        ds: &Dataset,
        fresh: &Dataset,
        seed: u64,
    ) -> anyhow::Result<wakeline_trainer::experiment::RunResult> {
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

    fn table(rows: &[Row]) -> String {
        let ms = |rs: &[wakeline_trainer::experiment::RunResult], f: &Metric<'_>| {
            pm(&rs.iter().map(f).collect::<Vec<_>>())
        };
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

    fn header(&self, what: &str) -> String {
        format!(
            "# {what}, y = {} mm\n\nSimulated paper grid (5 speeds × {} round trips, data seed {}), split by round trip; up to {} epochs (patience {}, every {}th window, lr {}), seeds {:?}; every model also scored on fresh trials (2 round trips per speed, seeds 991 000+).\n\n",
            self.y, self.repetitions, self.data_seed, self.budget.epochs, self.budget.patience, self.budget.stride, self.budget.lr, self.seeds
        )
    }

    fn baselines(&self) -> anyhow::Result<()> {
        use wakeline_model::baselines::{Cnn1dNet, StftNet};
        use wakeline_model::model::WakeNet;
        let ds = paper_case(self.y, self.data_seed, self.repetitions, 64)?;
        let fresh = self.fresh(64)?;
        let mut rows: Vec<Row> = vec![
            ("CNN-BiLSTM".into(), vec![]),
            ("1-D CNN".into(), vec![]),
            ("STFT + 2-D CNN".into(), vec![]),
        ];
        for &seed in &self.seeds {
            rows[0]
                .1
                .push(self.run::<WakeNet>("cnn-bilstm-sl64", &ds, &fresh, seed)?);
            rows[1]
                .1
                .push(self.run::<Cnn1dNet>("cnn1d", &ds, &fresh, seed)?);
            rows[2]
                .1
                .push(self.run::<StftNet>("stft2d", &ds, &fresh, seed)?);
        }
        let mean = |rs: &[wakeline_trainer::experiment::RunResult], f: &Metric<'_>| {
            rs.iter().map(f).sum::<f64>() / rs.len().max(1) as f64
        };
        let bars: Vec<(String, Vec<f64>)> = rows
            .iter()
            .map(|(name, rs)| {
                (
                    name.clone(),
                    vec![
                        mean(rs, &|r| r.test.single.rmse),
                        mean(rs, &|r| r.test.single.acc_speed),
                        mean(rs, &|r| r.test.single.acc_dir),
                        mean(rs, &|r| fresh_of(r).single.acc_speed),
                        mean(rs, &|r| fresh_of(r).single.acc_dir),
                    ],
                )
            })
            .collect();
        let groups: Vec<String> = ["RMSE x̂", "ACC₁ v̂", "ACC₂ d̂", "ACC₁ fresh", "ACC₂ fresh"]
            .map(String::from)
            .to_vec();
        let svg_name = format!("baselines-y{}.svg", self.y);
        std::fs::write(
            self.out.join(&svg_name),
            wakeline_trainer::svg::bar_chart(
                &format!(
                    "Baselines, y = {} mm, single window (mean over seeds {:?})",
                    self.y, self.seeds
                ),
                "metric",
                &groups,
                &bars,
            ),
        )?;
        let report = format!(
            "{}{}\n![baselines]({svg_name})\n",
            self.header("Baselines"),
            Self::table(&rows)
        );
        let path = self.out.join(format!("baselines-y{}.md", self.y));
        std::fs::write(&path, &report)?;
        println!("{report}\nreport: {}", path.display());
        Ok(())
    }

    fn seqlen(&self, sls: &[usize]) -> anyhow::Result<()> {
        use wakeline_model::model::WakeNet;
        let mut rows: Vec<Row> = Vec::new();
        for &sl in sls {
            let ds = paper_case(self.y, self.data_seed, self.repetitions, sl)?;
            let fresh = self.fresh(sl)?;
            let mut rs = Vec::new();
            for &seed in &self.seeds {
                // The same name as the baselines' CNN-BiLSTM: sl 64 is trained once for both.
                rs.push(self.run::<WakeNet>(&format!("cnn-bilstm-sl{sl}"), &ds, &fresh, seed)?);
            }
            rows.push((format!("sl = {sl}"), rs));
        }
        let mean =
            |rs: &[wakeline_trainer::experiment::RunResult],
             f: &dyn Fn(&wakeline_trainer::experiment::RunResult) -> f64| {
                rs.iter().map(f).sum::<f64>() / rs.len().max(1) as f64
            };
        let series = |name: &str,
                      f: &dyn Fn(&wakeline_trainer::experiment::RunResult) -> f64|
         -> wakeline_trainer::svg::Series {
            (
                name.to_owned(),
                sls.iter()
                    .zip(&rows)
                    .map(|(&sl, (_, rs))| (sl as f64, mean(rs, f)))
                    .collect(),
            )
        };
        let svg = wakeline_trainer::svg::line_chart(
            &format!(
                "Sequence length, y = {} mm (test round trips, single window)",
                self.y
            ),
            "sl (samples)",
            "metric",
            &[
                series("RMSE x̂", &|r| r.test.single.rmse),
                series("ACC₁ speed", &|r| r.test.single.acc_speed),
                series("ACC₂ direction", &|r| r.test.single.acc_dir),
                series("ACC₂ fresh trials", &|r| {
                    r.fresh.as_ref().map_or(f64::NAN, |f| f.single.acc_dir)
                }),
            ],
        );
        std::fs::create_dir_all(&self.out)?;
        let svg_name = format!("seqlen-y{}.svg", self.y);
        std::fs::write(self.out.join(&svg_name), svg)?;
        let report = format!(
            "{}{}\n![sequence length]({svg_name})\n",
            self.header("Sequence length"),
            Self::table(&rows)
        );
        let path = self.out.join(format!("seqlen-y{}.md", self.y));
        std::fs::write(&path, &report)?;
        println!("{report}\nreport: {}", path.display());
        Ok(())
    }
}

fn figures(
    model: Option<PathBuf>,
    y: f64,
    repetitions: u32,
    data_seed: u64,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let dev = wakeline_model::cpu();
    let m = paper::load_model(model.as_deref(), &dev)?;
    let ds = paper_case_with(y, data_seed, repetitions, m.cfg().sl, m.meta.input.clone())?;
    let e = wakeline_trainer::eval::evaluate_fused(
        &m.net,
        &ds,
        &m.norm,
        m.cfg(),
        SplitKind::Random,
        &ds.windows(1),
        &FusionConfig::default(),
    );
    std::fs::create_dir_all(out)?;
    let svg = wakeline_trainer::report::xhat_svg(
        &format!("x̂ against x, y = {y} mm, fresh trials (model {})", m.id()),
        &e.samples,
        f64::from(m.header.labels.x_clip_mm),
    );
    let svg_name = format!("xhat-vs-x-y{y}.svg");
    std::fs::write(out.join(&svg_name), svg)?;
    let classes: Vec<String> = m
        .header
        .labels
        .speed_classes_mm_min
        .iter()
        .map(|c| format!("{c:.0}"))
        .collect();
    let matrix = |title: &str, c: &[Vec<u64>], names: &[String]| {
        let mut t = format!(
            "**{title}** (rows: true, columns: estimated)\n\n| | {} |\n|---|{}\n",
            names.join(" | "),
            "---|".repeat(names.len())
        );
        for (i, row) in c.iter().enumerate() {
            t.push_str(&format!(
                "| {} | {} |\n",
                names[i],
                row.iter()
                    .map(|v| v.to_string())
                    .collect::<Vec<_>>()
                    .join(" | ")
            ));
        }
        t
    };
    let dirs = m.header.labels.direction_classes.clone();
    let images = wakeline_trainer::report::write_confusions(
        out,
        "",
        y,
        "fresh trials",
        wakeline_trainer::report::Confusions {
            speed: [&e.single.confusion_speed, &e.fused.confusion_speed],
            direction: [&e.single.confusion_dir, &e.fused.confusion_dir],
        },
        &classes,
        &dirs,
    )?;
    let report = format!(
        "# Model {} on fresh trials, y = {y} mm ({repetitions} round trip(s) per speed, seed {data_seed})\n\nsingle window: {}\n\nfused: {}\n\n![x̂ against x]({svg_name})\n\n{images}\n\n{}\n{}\n{}\n{}",
        m.id(),
        e.single.line(),
        e.fused.line(),
        matrix("Speed (mm/min), single window", &e.single.confusion_speed, &classes),
        matrix("Speed (mm/min), fused", &e.fused.confusion_speed, &classes),
        matrix("Direction, single window", &e.single.confusion_dir, &dirs),
        matrix("Direction, fused", &e.fused.confusion_dir, &dirs),
    );
    let path = out.join(format!("figures-y{y}.md"));
    std::fs::write(&path, &report)?;
    println!("{report}\nwritten: {}", path.display());
    Ok(())
}

/// The budget of a full training (the Table I budget by default).
#[derive(clap::Args, Debug, Clone)]
struct Budget {
    #[arg(long, default_value_t = 15)]
    epochs: usize,
    #[arg(long, default_value_t = 4)]
    patience: usize,
    /// Training windows every N samples.
    #[arg(long, default_value_t = 8)]
    stride: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
}

impl Budget {
    fn train_config(&self, seed: u64) -> TrainConfig {
        TrainConfig {
            lr: self.lr,
            max_epochs: self.epochs.max(1),
            patience: self.patience.max(1),
            stride: self.stride.max(1),
            seed,
            ..TrainConfig::default()
        }
    }
}
