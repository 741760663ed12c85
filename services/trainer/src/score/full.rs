//! One full training as a recipe ([`FullSpec`]): its data (a paper case, simulated from its
//! seeds), its settings and seed, the thread count it runs on, the fresh trials it is scored on.
//! `table1`, the studies (`baselines`, `seqlen`) and the weight search's full trainings train
//! every model through [`run_on`], in their own process or as a training farm's job
//! (`wakeline-trainer train-job`), so a job gives the result the command gives without the farm.

use serde::{Deserialize, Serialize};
use wakeline_estimate::FusionConfig;
use wakeline_model::baselines::{Cnn1dNet, StftNet};
use wakeline_model::model::{ModelConfig, WakeNet};
use wakeline_schema::ModelRecord;

use crate::data::dataset::Dataset;
use crate::fit::train::{TrainConfig, TrainEngine};
use crate::score::experiment::{
    paper_case, score_fresh, train_and_score, Grid, RunError, RunResult,
};

/// The network family a full training builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NetKind {
    /// The paper's CNN-BiLSTM.
    CnnBilstm,
    /// The plain 1-D CNN baseline.
    Cnn1d,
    /// The STFT + 2-D CNN baseline.
    Stft2d,
}

/// One full training: a paper case, a training configuration, scored on the test split and on
/// fresh trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FullSpec {
    /// The run's label in its result (`y=250`, `cnn1d`, `Woa-optimised`, …).
    pub label: String,
    pub net: NetKind,
    pub y_mm: f64,
    pub repetitions: u32,
    pub data_seed: u64,
    /// Window length, samples.
    pub sl: usize,
    /// The fresh trials it is also scored on (`Grid::paper` of this seed, these round trips).
    pub fresh_seed: u64,
    pub fresh_repetitions: u32,
    pub train: TrainConfig,
    /// Threads the training runs on: a result is deterministic for a given thread count.
    pub threads: u32,
    /// Keep the trained model in the outcome, under this name in its record (`table1`).
    pub model_name: Option<String>,
}

/// What a full training gives.
#[derive(Debug, Clone)]
pub struct FullOutcome {
    pub run: RunResult,
    pub model: Option<ModelRecord>,
}

/// What travels (a farm worker's answer, a `train-job` process's output): the result and the
/// model file's bytes in hex.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FullWire {
    pub run: RunResult,
    pub model_hex: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum FullError {
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("model file: {0}")]
    Model(String),
    #[error("impossible full training: {0}")]
    Impossible(String),
}

/// What any training job of this project must have, a fitness evaluation's or a full
/// training's: a paper case at a possible distance, 1–100 round trips, 1–10 000 epochs, a
/// training window every 1–4 096 samples, a learning rate in (0, 1).
pub fn check_budget(
    y_mm: f64,
    repetitions: u32,
    epochs: usize,
    stride: usize,
    lr: f64,
) -> Result<(), String> {
    if !(y_mm.is_finite() && (50.0..=2000.0).contains(&y_mm)) {
        return Err(format!("y {y_mm} mm"));
    }
    if !(1..=100).contains(&repetitions) {
        return Err(format!("{repetitions} repetitions"));
    }
    if !(1..=10_000).contains(&epochs) || !(1..=4096).contains(&stride) {
        return Err(format!("{epochs} epochs, stride {stride}"));
    }
    if !(lr.is_finite() && lr > 0.0 && lr < 1.0) {
        return Err(format!("lr {lr}"));
    }
    Ok(())
}

/// The most threads a job may ask for.
pub const MAX_THREADS: u32 = 256;

impl FullSpec {
    /// Refuses what decodes but no training of this project could be.
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.train;
        if self.label.is_empty()
            || self.label.chars().count() > 64
            || self.label.chars().any(char::is_control)
        {
            return Err(format!(
                "label {:?}: 1 to 64 printable characters",
                self.label
            ));
        }
        check_budget(self.y_mm, self.repetitions, t.max_epochs, t.stride, t.lr)?;
        if !(1..=20).contains(&self.fresh_repetitions) {
            return Err(format!("{} fresh repetitions", self.fresh_repetitions));
        }
        if !(8..=512).contains(&self.sl) {
            return Err(format!("window of {} samples", self.sl));
        }
        if !(1..=MAX_THREADS).contains(&self.threads) {
            return Err(format!("{} threads", self.threads));
        }
        if !(2..=4096).contains(&t.batch)
            || !(1..=10_000).contains(&t.patience)
            || !(1..=4096).contains(&t.eval_stride)
            || t.max_windows_per_epoch == Some(0)
        {
            return Err(format!(
                "batch {}, patience {}, eval stride {}",
                t.batch, t.patience, t.eval_stride
            ));
        }
        if !t
            .lambda
            .iter()
            .all(|l| l.is_finite() && (0.0..=100.0).contains(l))
        {
            return Err(format!("λ {:?}: three weights in [0, 100]", t.lambda));
        }
        if !(t.adam_epsilon.is_finite() && t.adam_epsilon > 0.0 && t.adam_epsilon < 1.0) {
            return Err(format!("Adam ε {}", t.adam_epsilon));
        }
        if t.engine != TrainEngine::Fused {
            return Err("a full training job runs the fused engine".into());
        }
        if let Some(a) = &t.augment {
            a.check()?;
        }
        match (&self.model_name, self.net) {
            (None, _) => {}
            (Some(n), NetKind::CnnBilstm)
                if !n.is_empty()
                    && n.len() <= 32
                    && n.bytes()
                        .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_') => {}
            (Some(n), _) => return Err(format!("model name {n:?} (only a CNN-BiLSTM is kept)")),
        }
        Ok(())
    }

    /// The paper case it trains on.
    pub fn dataset(&self) -> Result<Dataset, RunError> {
        paper_case(self.y_mm, self.data_seed, self.repetitions, self.sl)
    }

    /// The fresh trials it is scored on.
    pub fn fresh(&self) -> Result<Dataset, RunError> {
        paper_case(self.y_mm, self.fresh_seed, self.fresh_repetitions, self.sl)
    }

    /// What the kept model's record says it was trained on.
    fn data_description(&self) -> String {
        let mut grid = Grid::paper(self.y_mm, self.data_seed);
        grid.repetitions = self.repetitions;
        grid.describe()
    }
}

/// Trains and scores `spec` on its datasets (`ds` = `spec.dataset()`, `fresh` =
/// `spec.fresh()`, built once by a caller that trains several runs of a case), on this
/// process's threads.
pub fn run_on(spec: &FullSpec, ds: &Dataset, fresh: &Dataset) -> Result<FullOutcome, FullError> {
    let cfg = ModelConfig::reference(ds.channels, spec.sl, 5, 2);
    let fusion = FusionConfig::default();
    let mut progress = |l: &crate::fit::train::EpochLog| tracing::info!("{}", l.line());
    macro_rules! scored {
        ($net:ty) => {{
            let (trained, mut run) = train_and_score::<$net>(
                &spec.label,
                ds,
                &cfg,
                &spec.train,
                &fusion,
                None,
                &mut progress,
            )?;
            run.fresh = Some(score_fresh(&trained, fresh, &fusion));
            (trained, run)
        }};
    }
    Ok(match spec.net {
        NetKind::CnnBilstm => {
            let (trained, run) = scored!(WakeNet);
            let model = match &spec.model_name {
                Some(name) => Some(
                    trained
                        .record(name, &ds.spec, &spec.data_description())
                        .map_err(|e| FullError::Model(e.to_string()))?,
                ),
                None => None,
            };
            FullOutcome { run, model }
        }
        NetKind::Cnn1d => FullOutcome {
            run: scored!(Cnn1dNet).1,
            model: None,
        },
        NetKind::Stft2d => FullOutcome {
            run: scored!(StftNet).1,
            model: None,
        },
    })
}

impl FullOutcome {
    pub fn to_wire(&self) -> FullWire {
        FullWire {
            run: self.run.clone(),
            model_hex: self
                .model
                .as_ref()
                .map(|m| hex::encode(wakeline_schema::encode(m))),
        }
    }

    /// Reads what a worker sent as hostile: the model must decode and verify as a model file,
    /// be there exactly when the spec keeps one, and the result must be the spec's run.
    pub fn from_wire(spec: &FullSpec, w: &FullWire) -> Result<Self, FullError> {
        let bad = |s: String| Err(FullError::Impossible(s));
        if w.run.seed != spec.train.seed
            || w.run.split != spec.train.split
            || w.run.label != spec.label
            || w.run.lambda != spec.train.lambda
        {
            return bad("a result of another training".into());
        }
        if !w.run.train_s.is_finite() || w.run.train_s < 0.0 {
            return bad(format!("training time {}", w.run.train_s));
        }
        let model = match (&spec.model_name, &w.model_hex) {
            (Some(_), Some(h)) => {
                let bytes = hex::decode(h).map_err(|e| FullError::Model(e.to_string()))?;
                let rec = wakeline_model::modelfile::decode(&bytes)
                    .map_err(|e| FullError::Model(e.to_string()))?;
                wakeline_model::modelfile::verify_id(&rec)
                    .map_err(|e| FullError::Model(e.to_string()))?;
                Some(rec)
            }
            (None, None) => None,
            (Some(_), None) => return bad("the model is missing".into()),
            (None, Some(_)) => return bad("a model that was not asked for".into()),
        };
        Ok(Self {
            run: w.run.clone(),
            model,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn spec() -> FullSpec {
        FullSpec {
            label: "y=250".into(),
            net: NetKind::CnnBilstm,
            y_mm: 250.0,
            repetitions: 2,
            data_seed: 7,
            sl: 64,
            fresh_seed: 991,
            fresh_repetitions: 1,
            train: TrainConfig {
                max_epochs: 1,
                stride: 64,
                ..TrainConfig::default()
            },
            threads: 1,
            model_name: Some("table1".into()),
        }
    }

    #[test]
    fn impossible_trainings_are_refused() {
        assert_eq!(spec().validate(), Ok(()));
        let mut cases: Vec<FullSpec> = Vec::new();
        let mut s = spec();
        s.train.lr = f64::NAN;
        cases.push(s);
        let mut s = spec();
        s.train.lambda = [1.0, f64::INFINITY, 1.0];
        cases.push(s);
        let mut s = spec();
        s.train.max_epochs = 0;
        cases.push(s);
        let mut s = spec();
        s.threads = 0;
        cases.push(s);
        let mut s = spec();
        s.sl = 1 << 20;
        cases.push(s);
        let mut s = spec();
        s.label = "a\nb".into();
        cases.push(s);
        let mut s = spec();
        s.net = NetKind::Cnn1d;
        cases.push(s);
        let mut s = spec();
        s.model_name = Some("../../etc".into());
        cases.push(s);
        let mut s = spec();
        s.train.engine = TrainEngine::Burn;
        cases.push(s);
        for s in cases {
            assert!(s.validate().is_err(), "{s:?}");
        }
    }
}
