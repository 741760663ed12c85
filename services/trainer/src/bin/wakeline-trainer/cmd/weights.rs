//! `weights`: the task weights λ searched by WOA, GA and PSO on one evaluation budget, then full
//! trainings with each best λ and with random λ (the control); a report with tables and SVGs.

use std::path::PathBuf;

use anyhow::Context;
use wakeline_trainer::farm::FarmEval;
use wakeline_trainer::fit::optim::{minimize, Evaluate, Method, OptConfig};
use wakeline_trainer::fit::task_weights::{FitnessSpec, SubprocessEval};
use wakeline_trainer::fit::train::{human_s, TrainConfig};
use wakeline_trainer::report::svg;
use wakeline_trainer::score::experiment::{RunResult, FRESH_SEED};
use wakeline_trainer::score::full::{self, FullSpec, NetKind};
use wakeline_trainer::Dataset;

use super::args::Budget;
use super::common::{fresh_of, or_seed, over, pm};
use super::pool::{off_runtime, PoolArgs};

/// Task weights by WOA, GA and PSO (same evaluation budget), then full trainings with each
/// best weight vector and with random weights (the control); writes a markdown report with
/// the tables and an SVG of the convergence.
#[derive(clap::Args, Debug)]
pub struct Weights {
    #[arg(long, value_delimiter = ',', default_value = "woa,ga,pso")]
    methods: Vec<Method>,
    #[arg(long, default_value_t = 250.0)]
    y: f64,
    #[arg(long, default_value_t = 10)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    /// Agents per population (at least 1).
    #[arg(long, default_value_t = 6, value_parser = at_least_one())]
    agents: usize,
    /// Iterations per search (at least 1: each evaluates a population).
    #[arg(long, default_value_t = 5, value_parser = at_least_one())]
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
    /// Stop after the searches (their result files and the cache written): no full trainings,
    /// no report.
    #[arg(long)]
    search_only: bool,
    /// The fitness evaluations and the full trainings on a training farm (`--pool NAME`);
    /// fitness results are also shared with runs without the farm through the search's cache.
    #[command(flatten)]
    pool: PoolArgs,
}

fn at_least_one() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(1..)
}

/// Where the fitness evaluations run: child processes here, or a farm's workers.
enum Eval {
    Local(SubprocessEval),
    Farm(Box<FarmEval>),
}

impl Evaluate for Eval {
    fn evaluate(&mut self, population: &[Vec<f64>]) -> Vec<f64> {
        match self {
            Eval::Local(e) => e.evaluate(population),
            Eval::Farm(e) => e.evaluate(population),
        }
    }
}

impl Eval {
    fn cached(&self) -> usize {
        match self {
            Eval::Local(e) => e.cached(),
            Eval::Farm(e) => e.cached(),
        }
    }

    fn history(&self) -> &[wakeline_trainer::fit::task_weights::FitnessResult] {
        match self {
            Eval::Local(e) => &e.history,
            Eval::Farm(e) => &e.history,
        }
    }

    fn trained(&self) -> usize {
        match self {
            Eval::Local(e) => e.trained,
            Eval::Farm(e) => e.farm.trained,
        }
    }
}

#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct FinalRow {
    name: String,
    lambda: [f64; 3],
    result: RunResult,
}

impl Weights {
    pub fn run(self) -> anyhow::Result<()> {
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
        let coordinator = self.pool.coordinator()?;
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
                let mut eval = match &coordinator {
                    Some(c) => {
                        let (s, spec, dir) =
                            (c.session.clone(), spec.clone(), self.out.join("jobs"));
                        Eval::Farm(Box::new(off_runtime(|| {
                            FarmEval::new(s, &c.name, spec, dir, cache)
                        })?))
                    }
                    None => {
                        Eval::Local(SubprocessEval::new(exe.clone(), spec.clone(), jobs, cache))
                    }
                };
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
                let r = off_runtime(|| minimize(&cfg, &mut eval));
                let secs = t0.elapsed().as_secs_f64();
                // The compute a search costs, cache or not: its distinct candidates' training time.
                let distinct: std::collections::BTreeMap<String, f64> = eval
                    .history()
                    .iter()
                    .map(|h| {
                        (
                            wakeline_trainer::fit::task_weights::key(&h.lambda),
                            h.seconds,
                        )
                    })
                    .collect();
                let compute: f64 = distinct.values().sum();
                let best: [f64; 3] = [r.best[0], r.best[1], r.best[2]];
                println!(
                    "{method:?} (search seed {search_seed}): best λ = ({:.3}, {:.3}, {:.3}), validation g {:.4}; {} evaluations, {} distinct, {} trained by this run; candidates' training time {}, this run {}",
                    best[0], best[1], best[2], r.best_fitness, r.evaluations, distinct.len(), eval.trained(), human_s(compute), human_s(secs)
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
        if self.search_only {
            return Ok(());
        }
        let seeds = or_seed(&self.final_seeds, self.seed);
        finals.push(("equal (1, 1, 1)".into(), [1.0, 1.0, 1.0]));
        let mut runs: Vec<(String, [f64; 3], u64)> = finals
            .iter()
            .flat_map(|(n, l)| seeds.iter().map(|&s| (n.clone(), *l, s)))
            .collect();
        let mut rng = wakeline_rng::Rng::fork(self.seed, 0xc0de);
        for k in 0..self.controls {
            let l = [
                0.01 + 0.99 * rng.uniform(),
                0.01 + 0.99 * rng.uniform(),
                0.01 + 0.99 * rng.uniform(),
            ];
            runs.push((format!("random {}", k + 1), l, seeds[k % seeds.len()]));
        }
        // Full trainings, scored on the test round trips and on fresh trials.
        let threads = self.pool.threads();
        let spec = |name: &str, lambda: [f64; 3], seed: u64| FullSpec {
            label: name.to_owned(),
            net: NetKind::CnnBilstm,
            y_mm: self.y,
            repetitions: self.repetitions,
            data_seed: self.data_seed,
            sl: 64,
            fresh_seed: FRESH_SEED,
            fresh_repetitions: self.fresh_repetitions.max(1),
            train: TrainConfig {
                lambda,
                ..self.budget.train_config(seed)
            },
            threads,
            model_name: None,
        };
        let path = |name: &str, seed: u64| {
            self.out.join(format!(
                "final-{tag}-{}-seed{seed}.json",
                name.replace([' ', '(', ')', ','], "")
            ))
        };
        let finished = |name: &str, lambda: &[f64; 3], seed: u64| -> Option<FinalRow> {
            let r: FinalRow =
                serde_json::from_str(&std::fs::read_to_string(path(name, seed)).ok()?).ok()?;
            // JSON need not give a float back to the last bit: compare with a tolerance.
            (r.result.seed == seed
                && r.lambda
                    .iter()
                    .zip(lambda)
                    .all(|(a, b)| (a - b).abs() <= 1e-9 * b.abs().max(1.0)))
            .then_some(r)
        };
        let keep = |s: &FullSpec, result: RunResult| -> anyhow::Result<FinalRow> {
            let row = FinalRow {
                name: s.label.clone(),
                lambda: s.train.lambda,
                result,
            };
            wakeline_common::state::write(&path(&s.label, s.train.seed), &row)?;
            Ok(row)
        };
        if let Some(c) = coordinator {
            let todo: Vec<FullSpec> = runs
                .iter()
                .filter(|(n, l, s)| finished(n, l, *s).is_none())
                .map(|(n, l, s)| spec(n, *l, *s))
                .collect();
            let r = c.train(&self.out, &todo, &mut |s, o| keep(s, o.run).map(|_| ()));
            c.close();
            r?;
        }
        let mut data: Option<(Dataset, Dataset)> = None;
        let mut done: Vec<FinalRow> = Vec::new();
        for (i, (name, lambda, seed)) in runs.iter().enumerate() {
            let row = match finished(name, lambda, *seed) {
                Some(r) => r,
                None => {
                    let s = spec(name, *lambda, *seed);
                    if data.is_none() {
                        data = Some((s.dataset()?, s.fresh()?));
                    }
                    let Some((ds, fresh)) = data.as_ref() else {
                        unreachable!()
                    };
                    tracing::info!(
                        name,
                        ?lambda,
                        seed,
                        run = i + 1,
                        of = runs.len(),
                        "full training"
                    );
                    keep(&s, full::run_on(&s, ds, fresh)?.run)?
                }
            };
            done.push(row);
        }
        let table = final_table(&done);
        let table1 = table1_layout(self.y, &done);
        let svg = svg::line_chart(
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
                svg::bar_chart(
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

/// The full trainings of the weight search, one row per weight vector (mean ± std over seeds).
fn final_table(done: &[FinalRow]) -> String {
    let mut groups: Vec<(&str, [f64; 3], Vec<&RunResult>)> = Vec::new();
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
    type Pick = fn(&RunResult) -> &wakeline_model::metrics::Metrics;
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
        let mean =
            |rs: &[&RunResult]| rs.iter().map(|r| pick(r).fitness).sum::<f64>() / rs.len() as f64;
        let (o, r) = (mean(&opt), mean(&rnd));
        change.push(format!("{what} {:+.1} %", 100.0 * (o - r) / r));
    }
    t.push_str(&format!(
        "\nMean g with the optimised weights relative to random weights: {} (the paper: −57 % at 250 mm, −17 % at 300 mm).\n",
        change.join("; ")
    ));
    t
}
