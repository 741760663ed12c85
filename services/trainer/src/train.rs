//! Training: Adam, mini-batches of windows, the weighted multi-task loss, early stopping on the
//! validation fitness g. A plain loop (burn 0.22's `Learner` is heavier than many short
//! trainings need). Deterministic under a seed for a given thread count.

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};
pub use wakeline_model::cpu;
use wakeline_model::metrics::{Metrics, Scored};
pub use wakeline_model::model::targets;
use wakeline_model::model::{losses, predict, to_vec, ModelConfig, Net, Prediction, WakeNet};
use wakeline_model::modelfile::{self, ModelFileError, ModelMeta};
use wakeline_model::pass::PassConfig;
use wakeline_model::rebase::InputStage;
pub use wakeline_model::recipe::TrainConfig;
use wakeline_schema::{LabelSpec, ModelRecord};
use wakeline_testbed::rng::Rng;

use crate::dataset::{shuffle, Dataset, Label, Norm, Split, WindowRef};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("model configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error("the {0} split is empty (too few labelled windows)")]
    EmptySplit(&'static str),
    #[error("training diverged (loss {0}) at epoch {1}")]
    Diverged(f32, usize),
}

/// What one epoch did.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub max_epochs: usize,
    pub loss: f64,
    pub loss_mse: f64,
    pub loss_speed: f64,
    pub loss_dir: f64,
    pub val: Metrics,
    pub best_epoch: usize,
    pub best_fitness: f64,
    pub epoch_s: f64,
    pub windows_per_s: f64,
    /// Upper bound on the time left (all remaining epochs at this pace), s.
    pub max_left_s: f64,
}

impl EpochLog {
    /// A line that reads well in a terminal and in a log file.
    pub fn line(&self) -> String {
        format!(
            "epoch {:>3}/{}  loss {:.4} (mse {:.4} ce_v {:.4} ce_d {:.4})  val {}  best g {:.4} @{}  {:.1} s ({:.0} win/s)  ≤ {} left",
            self.epoch,
            self.max_epochs,
            self.loss,
            self.loss_mse,
            self.loss_speed,
            self.loss_dir,
            self.val.line(),
            self.best_fitness,
            self.best_epoch,
            self.epoch_s,
            self.windows_per_s,
            human_s(self.max_left_s)
        )
    }
}

pub fn human_s(s: f64) -> String {
    if s < 90.0 {
        format!("{s:.0} s")
    } else if s < 5400.0 {
        format!("{:.1} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

/// A trained model (inference mode) with everything needed to use and describe it.
#[derive(Debug)]
pub struct Trained<N = WakeNet> {
    pub model: N,
    pub model_cfg: ModelConfig,
    pub train_cfg: TrainConfig,
    pub norm: Norm,
    pub split: Split,
    pub history: Vec<EpochLog>,
    pub best_epoch: usize,
    pub val: Metrics,
    pub train_s: f64,
    /// The input stage the dataset applied (recorded in the model file, applied live).
    pub input: InputStage,
    /// The per-pass stage (defaults until calibrated on validation trials).
    pub pass: PassConfig,
}

impl Trained {
    /// Packs the trained model with its recipe and validation figures into a model record.
    pub fn record(
        &self,
        name: &str,
        labels: &LabelSpec,
        data: &str,
    ) -> Result<ModelRecord, ModelFileError> {
        let meta = ModelMeta {
            model: self.model_cfg.clone(),
            train: Some(self.train_cfg.clone()),
            data: data.to_owned(),
            val: Some(self.val.clone()),
            best_epoch: Some(self.best_epoch),
            input: self.input.clone(),
            pass: self.pass.clone(),
        };
        modelfile::pack(&self.model, name, labels, &self.norm, &meta)
    }
}

/// Trains on `ds` and returns the model of the epoch with the best validation fitness.
pub fn train<N: Net>(
    ds: &Dataset,
    model_cfg: &ModelConfig,
    tc: &TrainConfig,
    progress: &mut dyn FnMut(&EpochLog),
) -> Result<Trained<N>, TrainError> {
    model_cfg.check().map_err(TrainError::Config)?;
    if model_cfg.sl != ds.sl || model_cfg.channels != ds.channels {
        return Err(TrainError::Config(format!(
            "model sl {} / channels {} but dataset sl {} / channels {}",
            model_cfg.sl, model_cfg.channels, ds.sl, ds.channels
        )));
    }
    let split = ds.split(tc.split, tc.stride, tc.eval_stride, tc.seed)?;
    if split.train.is_empty() {
        return Err(TrainError::EmptySplit("training"));
    }
    if split.val.is_empty() {
        return Err(TrainError::EmptySplit("validation"));
    }
    let norm = ds.fit_norm(&split.train);
    let t_start = Instant::now();
    let dev = cpu().autodiff();
    dev.seed(tc.seed);
    let mut model = N::build(model_cfg, &dev);
    let mut optim = AdamConfig::new().with_epsilon(tc.adam_epsilon).init();
    let mut rng = Rng::fork(tc.seed, 0x7a11);
    let (ns, nd) = (model_cfg.speed_classes, model_cfg.direction_classes);
    let mut order = split.train.clone();
    let mut inputs = Vec::new();
    let mut best: Option<(f64, usize, N, Metrics)> = None;
    let mut history = Vec::new();
    let (c, sl) = (ds.channels, ds.sl);
    for epoch in 1..=tc.max_epochs {
        let t0 = Instant::now();
        shuffle(&mut order, &mut rng);
        let take = tc
            .max_windows_per_epoch
            .unwrap_or(order.len())
            .min(order.len());
        let (mut sum, mut sum_m, mut sum_s, mut sum_d, mut batches) =
            (0f64, 0f64, 0f64, 0f64, 0usize);
        for chunk in order[..take].chunks(tc.batch) {
            if chunk.len() < 2 {
                continue; // BatchNorm needs more than one sample
            }
            ds.inputs(chunk, &norm, &mut inputs);
            let labels: Vec<Label> = chunk.iter().map(|w| ds.label(*w)).collect();
            let x: Tensor<3> = Tensor::from_data(
                TensorData::new(std::mem::take(&mut inputs), [chunk.len(), c, sl]),
                &dev,
            );
            let targets = targets(&labels, ns, nd, &dev);
            let out = model.forward(x);
            let l = losses(&out, &targets, tc.lambda);
            let parts = to_vec(Tensor::cat(
                vec![
                    l.total.clone().detach(),
                    l.mse.detach(),
                    l.ce_speed.detach(),
                    l.ce_dir.detach(),
                ],
                0,
            ));
            if !parts[0].is_finite() {
                return Err(TrainError::Diverged(parts[0], epoch));
            }
            sum += f64::from(parts[0]);
            sum_m += f64::from(parts[1]);
            sum_s += f64::from(parts[2]);
            sum_d += f64::from(parts[3]);
            batches += 1;
            let grads = GradientsParams::from_grads(l.total.backward(), &model);
            model = optim.step(tc.lr, model, grads);
        }
        let train_s = t0.elapsed().as_secs_f64();
        let valid = model.valid();
        let (_, val) = evaluate(&valid, ds, &norm, &split.val, model_cfg);
        let better = best.as_ref().is_none_or(|b| val.fitness < b.0);
        if better {
            best = Some((val.fitness, epoch, valid, val.clone()));
        }
        let (best_g, best_epoch) = best.as_ref().map_or((f64::NAN, 0), |b| (b.0, b.1));
        let epoch_s = t0.elapsed().as_secs_f64();
        let nb = batches.max(1) as f64;
        let log = EpochLog {
            epoch,
            max_epochs: tc.max_epochs,
            loss: sum / nb,
            loss_mse: sum_m / nb,
            loss_speed: sum_s / nb,
            loss_dir: sum_d / nb,
            val,
            best_epoch,
            best_fitness: best_g,
            epoch_s,
            windows_per_s: take as f64 / train_s.max(1e-9),
            max_left_s: epoch_s * (tc.max_epochs - epoch) as f64,
        };
        progress(&log);
        history.push(log);
        if epoch - best_epoch >= tc.patience {
            break;
        }
    }
    let (_, best_epoch, model, val) = best.ok_or(TrainError::EmptySplit("training"))?;
    Ok(Trained {
        model,
        model_cfg: model_cfg.clone(),
        train_cfg: tc.clone(),
        norm,
        split,
        history,
        best_epoch,
        val,
        train_s: t_start.elapsed().as_secs_f64(),
        input: ds.input.clone(),
        pass: PassConfig::default(),
    })
}

/// Predictions for these windows (batches of 256) and their metrics.
pub fn evaluate<N: Net>(
    model: &N,
    ds: &Dataset,
    norm: &Norm,
    windows: &[WindowRef],
    cfg: &ModelConfig,
) -> (Vec<Prediction>, Metrics) {
    let preds = predict_windows(model, ds, norm, windows, cfg);
    let pairs: Vec<(Scored, Label)> = preds
        .iter()
        .zip(windows)
        .map(|(p, w)| {
            (
                Scored::from_probs(p.x_norm, &p.speed_probs, &p.direction_probs),
                ds.label(*w),
            )
        })
        .collect();
    let m = Metrics::compute(&pairs, cfg.speed_classes, cfg.direction_classes);
    (preds, m)
}

/// Predictions for any windows (labelled or not), in batches of 256.
pub fn predict_windows<N: Net>(
    model: &N,
    ds: &Dataset,
    norm: &Norm,
    windows: &[WindowRef],
    cfg: &ModelConfig,
) -> Vec<Prediction> {
    let dev = cpu();
    let mut out = Vec::with_capacity(windows.len());
    let mut inputs = Vec::new();
    for chunk in windows.chunks(256) {
        ds.inputs(chunk, norm, &mut inputs);
        out.extend(predict(model, &inputs, cfg, &dev));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::paper_labels;
    use crate::trial::Trial;
    use wakeline_testbed::TestbedParams;

    fn tiny_dataset() -> Dataset {
        let trials: Vec<Trial> = [400.0, 800.0]
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let mut p = TestbedParams::default();
                p.trial.repetitions = 3;
                p.trial.speed_mm_min = v;
                Trial::simulate(&p, 10 + i as u64).expect("simulates")
            })
            .collect();
        Dataset::new(&trials, paper_labels(), 32).expect("dataset")
    }

    fn small_model() -> ModelConfig {
        let mut m = ModelConfig::reference(3, 32, 5, 2);
        m.conv = vec![8, 16];
        m.hidden = 16;
        m.trunk = 16;
        m
    }

    #[test]
    fn a_tiny_training_learns_and_is_deterministic() {
        let ds = tiny_dataset();
        let tc = TrainConfig {
            lr: 3e-3,
            max_epochs: 6,
            patience: 10,
            stride: 4,
            eval_stride: 4,
            max_windows_per_epoch: Some(2000),
            ..TrainConfig::default()
        };
        let mut lines = Vec::new();
        let t: Trained =
            train(&ds, &small_model(), &tc, &mut |l| lines.push(l.line())).expect("trains");
        assert_eq!(lines.len(), 6);
        assert!(lines[0].contains("epoch   1/6"), "{}", lines[0]);
        let first = &t.history[0];
        let last = t.history.last().expect("epochs");
        assert!(
            last.loss < 0.9 * first.loss,
            "loss falls: {} → {}",
            first.loss,
            last.loss
        );
        // Held-out round trips. Chance: predicting x = 0 gives RMSE ≈ 0.58 (x uniform over the
        // range); two speeds are present, so guessing gives ACC₁ 0.5.
        let (_, test) = evaluate(&t.model, &ds, &t.norm, &t.split.test, &t.model_cfg);
        eprintln!(
            "tiny training: {} → {}; test {}",
            first.loss,
            last.loss,
            test.line()
        );
        assert!(
            test.rmse < 0.45,
            "x̂ well below the RMSE of guessing the centre: {}",
            test.line()
        );
        assert!(
            test.acc_speed > 0.57,
            "speed above chance by 0.07: {}",
            test.line()
        );
        // Same seed, same losses.
        let again: Trained = train(
            &ds,
            &small_model(),
            &TrainConfig {
                max_epochs: 1,
                ..tc
            },
            &mut |_| {},
        )
        .expect("trains");
        assert_eq!(again.history[0].loss, t.history[0].loss);
    }
}
