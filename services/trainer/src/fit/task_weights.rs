//! Task weights (λ1, λ2, λ3) by population optimisation: the fitness of a weight vector is the
//! validation g of a model trained with it on a reduced budget (never the test split). Each
//! candidate is trained in its own process (`wakeline-trainer fitness`, one thread), as many at
//! once as there are cores, and every result is appended to a cache file, so an interrupted run
//! resumes without retraining what it already knows.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::{de::DeserializeOwned, Deserialize, Serialize};
use wakeline_model::metrics::Metrics;

use crate::fit::optim::Evaluate;

/// A child process of `exe` (this binary) running `args` on `threads` threads: how the search
/// and a farm's worker run a job, and how `plan` measures one.
pub fn child(exe: &Path, args: Vec<String>, threads: u32) -> Command {
    let mut c = Command::new(exe);
    c.args(args)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .env("RUST_LOG", "warn");
    c
}

/// What a child printed as its last line, as JSON, if it succeeded.
pub fn last_json<T: DeserializeOwned>(out: &std::process::Output) -> Result<T, String> {
    if !out.status.success() {
        return Err(format!("the job's process failed: {}", out.status));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.lines().last().ok_or("the job printed nothing")?;
    serde_json::from_str(last).map_err(|e| format!("the job's output: {e}"))
}

/// What one fitness evaluation trains on and for how long.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitnessSpec {
    pub y_mm: f64,
    pub repetitions: u32,
    pub data_seed: u64,
    pub seed: u64,
    pub epochs: usize,
    pub stride: usize,
    pub lr: f64,
}

impl FitnessSpec {
    /// The cache file's name: a fitness is only reused under the very same budget and data.
    pub fn cache_name(&self) -> String {
        format!(
            "fitness-y{}-rep{}-data{}-seed{}-e{}-st{}-lr{}.jsonl",
            self.y_mm,
            self.repetitions,
            self.data_seed,
            self.seed,
            self.epochs,
            self.stride,
            self.lr
        )
    }

    pub fn args(&self, lambda: &[f64]) -> Vec<String> {
        vec![
            "fitness".into(),
            "--y".into(),
            self.y_mm.to_string(),
            "--repetitions".into(),
            self.repetitions.to_string(),
            "--data-seed".into(),
            self.data_seed.to_string(),
            "--seed".into(),
            self.seed.to_string(),
            "--epochs".into(),
            self.epochs.to_string(),
            "--stride".into(),
            self.stride.to_string(),
            "--lr".into(),
            self.lr.to_string(),
            "--lambda".into(),
            lambda
                .iter()
                .map(|l| format!("{l:.6}"))
                .collect::<Vec<_>>()
                .join(","),
        ]
    }
}

/// One evaluation's outcome (what `fitness` prints as JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FitnessResult {
    pub lambda: Vec<f64>,
    pub fitness: f64,
    pub val: Metrics,
    pub seconds: f64,
}

/// Trains candidates in child processes, `jobs` at a time, with a cache.
#[derive(Debug)]
pub struct SubprocessEval {
    pub exe: PathBuf,
    pub spec: FitnessSpec,
    pub jobs: usize,
    pub cache_path: PathBuf,
    cache: HashMap<String, FitnessResult>,
    /// Every result in evaluation order (the run's history).
    pub history: Vec<FitnessResult>,
    pub trained: usize,
}

/// A weight vector as the cache knows it (6 decimals).
pub fn key(lambda: &[f64]) -> String {
    lambda
        .iter()
        .map(|l| format!("{l:.6}"))
        .collect::<Vec<_>>()
        .join(",")
}

impl SubprocessEval {
    pub fn new(exe: PathBuf, spec: FitnessSpec, jobs: usize, cache_path: PathBuf) -> Self {
        let mut cache = HashMap::new();
        if let Ok(text) = std::fs::read_to_string(&cache_path) {
            for line in text.lines() {
                if let Ok(r) = serde_json::from_str::<FitnessResult>(line) {
                    cache.insert(key(&r.lambda), r);
                }
            }
        }
        Self {
            exe,
            spec,
            jobs: jobs.max(1),
            cache_path,
            cache,
            history: Vec::new(),
            trained: 0,
        }
    }

    pub fn cached(&self) -> usize {
        self.cache.len()
    }

    fn run_batch(&mut self, todo: &[Vec<f64>]) -> Vec<Option<FitnessResult>> {
        let children: Vec<_> = todo
            .iter()
            .map(|l| {
                child(&self.exe, self.spec.args(l), 1)
                    .stdout(Stdio::piped())
                    .stderr(Stdio::inherit())
                    .spawn()
            })
            .collect();
        children
            .into_iter()
            .map(|c| last_json(&c.ok()?.wait_with_output().ok()?).ok())
            .collect()
    }
}

impl Evaluate for SubprocessEval {
    fn evaluate(&mut self, population: &[Vec<f64>]) -> Vec<f64> {
        let mut out = vec![f64::INFINITY; population.len()];
        let missing: Vec<usize> = (0..population.len())
            .filter(|&i| !self.cache.contains_key(&key(&population[i])))
            .collect();
        for chunk in missing.chunks(self.jobs) {
            let todo: Vec<Vec<f64>> = chunk.iter().map(|&i| population[i].clone()).collect();
            for (r, l) in self.run_batch(&todo).into_iter().zip(&todo) {
                match r {
                    Some(r) => {
                        self.trained += 1;
                        if let Ok(mut f) = std::fs::OpenOptions::new()
                            .create(true)
                            .append(true)
                            .open(&self.cache_path)
                        {
                            let _ =
                                writeln!(f, "{}", serde_json::to_string(&r).unwrap_or_default());
                        }
                        tracing::info!(lambda = %key(l), g = r.fitness, secs = r.seconds, "candidate trained");
                        self.cache.insert(key(l), r);
                    }
                    None => {
                        tracing::error!(lambda = %key(l), "a fitness evaluation failed (counted as +∞)")
                    }
                }
            }
        }
        for (i, l) in population.iter().enumerate() {
            if let Some(r) = self.cache.get(&key(l)) {
                out[i] = r.fitness;
                self.history.push(r.clone());
            }
        }
        out
    }
}
