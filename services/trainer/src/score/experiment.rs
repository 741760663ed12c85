//! Simulated datasets of the paper's grid and one train-and-score run, shared by the command
//! line (train, eval, table1), the tests and the benchmarks.

use serde::{Deserialize, Serialize};
use wakeline_testbed::TestbedParams;

use crate::data::dataset::{paper_labels, Dataset, InputStage, SplitKind};
use crate::data::trial::{grid_params, Trial, TrialError};
use crate::fit::train::{
    train_resumable, Checkpointing, EpochLog, TrainConfig, TrainError, Trained,
};
use crate::score::windows::{evaluate_fused, Evaluation};
use wakeline_estimate::fusion::FusionConfig;
use wakeline_model::metrics::Metrics;
use wakeline_model::model::{ModelConfig, Net};

/// A grid of simulated trials: every (y, speed) with `repetitions` round trips.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Grid {
    pub ys: Vec<f64>,
    pub speeds: Vec<f64>,
    pub repetitions: u32,
    /// Independent trials (seeds) per configuration.
    #[serde(default = "one")]
    pub per_config: u32,
    /// Trial k of the grid uses seed `seed · 1000 + k`.
    pub seed: u64,
}

fn one() -> u32 {
    1
}

impl Grid {
    /// The paper's grid for one case: 5 speeds × 10 round trips at y.
    pub fn paper(y: f64, seed: u64) -> Self {
        Self {
            ys: vec![y],
            speeds: vec![400.0, 500.0, 600.0, 700.0, 800.0],
            repetitions: 10,
            per_config: 1,
            seed,
        }
    }

    pub fn describe(&self) -> String {
        format!(
            "simulated grid y {:?} mm × speeds {:?} mm/min × {} trial(s) × {} round trips, seed {}",
            self.ys, self.speeds, self.per_config, self.repetitions, self.seed
        )
    }

    /// Simulates every trial (on all cores).
    pub fn simulate(&self, base: &TestbedParams) -> Result<Vec<Trial>, TrialError> {
        let mut jobs = Vec::new();
        for &y in &self.ys {
            for &v in &self.speeds {
                for _ in 0..self.per_config.max(1) {
                    let k = jobs.len() as u64;
                    jobs.push((
                        grid_params(base, y, v, self.repetitions),
                        self.seed * 1000 + k,
                    ));
                }
            }
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(jobs.len().max(1));
        let chunks: Vec<Vec<(usize, (TestbedParams, u64))>> = (0..threads)
            .map(|t| {
                jobs.iter()
                    .cloned()
                    .enumerate()
                    .filter(|(i, _)| i % threads == t)
                    .collect()
            })
            .collect();
        let mut out: Vec<Option<Trial>> = (0..jobs.len()).map(|_| None).collect();
        let results = std::thread::scope(|s| {
            let handles: Vec<_> = chunks
                .into_iter()
                .map(|chunk| {
                    s.spawn(move || {
                        chunk
                            .into_iter()
                            .map(|(i, (p, seed))| (i, Trial::simulate(&p, seed)))
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join()).collect::<Vec<_>>()
        });
        for r in results {
            let r = r.map_err(|_| TrialError::Params("a simulation thread panicked".into()))?;
            for (i, t) in r {
                out[i] = Some(t?);
            }
        }
        Ok(out.into_iter().flatten().collect())
    }
}

/// The outcome of one training, scored on its split's test windows.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    pub label: String,
    pub split: SplitKind,
    pub seed: u64,
    pub lambda: [f64; 3],
    pub epochs: usize,
    pub best_epoch: usize,
    pub train_windows: usize,
    pub test_windows: usize,
    pub train_s: f64,
    pub val: Metrics,
    pub test: Evaluation,
    /// On freshly simulated trials of the same configurations (other seeds): no trial the model
    /// saw, so nothing a trial's drift or turbulence realisation could leak.
    pub fresh: Option<Evaluation>,
}

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Trial(#[from] TrialError),
    #[error(transparent)]
    Dataset(#[from] crate::data::dataset::DatasetError),
    #[error(transparent)]
    Train(#[from] TrainError),
}

/// Trains on a dataset and scores the test split, single-window and fused.
pub fn train_and_score<N: Net>(
    label: &str,
    ds: &Dataset,
    model_cfg: &ModelConfig,
    tc: &TrainConfig,
    fusion: &FusionConfig,
    ckpt: Option<&Checkpointing>,
    progress: &mut dyn FnMut(&EpochLog),
) -> Result<(Trained<N>, RunResult), RunError> {
    let trained = train_resumable::<N>(ds, model_cfg, tc, ckpt, progress)?;
    let test = evaluate_fused(
        &trained.model,
        ds,
        &trained.norm,
        &trained.model_cfg,
        tc.split,
        &trained.split.test,
        fusion,
    );
    let r = RunResult {
        label: label.to_owned(),
        split: tc.split,
        seed: tc.seed,
        lambda: tc.lambda,
        epochs: trained.history.len(),
        best_epoch: trained.best_epoch,
        train_windows: trained.split.train.len(),
        test_windows: trained.split.test.len(),
        train_s: trained.train_s,
        val: trained.val.clone(),
        test,
        fresh: None,
    };
    Ok((trained, r))
}

/// The dataset of one paper case.
pub fn paper_case(
    y: f64,
    data_seed: u64,
    repetitions: u32,
    sl: usize,
) -> Result<Dataset, RunError> {
    paper_case_with(y, data_seed, repetitions, sl, InputStage::recommended())
}

/// The dataset of one paper case through a given input stage (an existing model's own, to score
/// it).
pub fn paper_case_with(
    y: f64,
    data_seed: u64,
    repetitions: u32,
    sl: usize,
    input: InputStage,
) -> Result<Dataset, RunError> {
    let mut grid = Grid::paper(y, data_seed);
    grid.repetitions = repetitions;
    let trials = grid.simulate(&TestbedParams::default())?;
    Ok(Dataset::with_input(&trials, paper_labels(), sl, input)?)
}

/// Data seed of the fresh trials every experiment also scores its models on (trials 991 000+).
pub const FRESH_SEED: u64 = 991;

/// Scores a trained model on every labelled window (stride 2) of other trials.
pub fn score_fresh<N: Net>(
    trained: &Trained<N>,
    fresh: &Dataset,
    fusion: &FusionConfig,
) -> Evaluation {
    let windows = fresh.windows(2);
    evaluate_fused(
        &trained.model,
        fresh,
        &trained.norm,
        &trained.model_cfg,
        SplitKind::Random,
        &windows,
        fusion,
    )
}
