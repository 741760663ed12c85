//! Training: Adam, mini-batches of windows, the weighted multi-task loss, early stopping on the
//! validation fitness g. A plain loop (burn 0.22's `Learner` is heavier than many short
//! trainings need). Deterministic under a seed for a given thread count.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};
use wakeline_estimate::input::InputStage;
use wakeline_estimate::pass::PassConfig;
pub use wakeline_model::cpu;
use wakeline_model::kernels::{Adam, DropoutRng, FusedNet};
use wakeline_model::metrics::{Metrics, Scored};
use wakeline_model::model::{
    losses, predict_burn, to_vec, ModelConfig, Net, Prediction, Targets, WakeNet,
};
use wakeline_model::modelfile::{self, ModelFileError, ModelMeta};
pub use wakeline_model::recipe::{TrainConfig, TrainEngine};
use wakeline_rng::Rng;
use wakeline_schema::{LabelSpec, ModelRecord};

use crate::data::dataset::{shuffle, Dataset, Label, Norm, Split, WindowRef};

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("model configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Dataset(#[from] crate::data::dataset::DatasetError),
    #[error("the {0} split is empty (too few labelled windows)")]
    EmptySplit(&'static str),
    #[error("training diverged (loss {0}) at epoch {1}")]
    Diverged(f32, usize),
    #[error("checkpoint {0}: {1}")]
    Checkpoint(String, String),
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
    /// The in-range head's loss (0 without the head).
    #[serde(default)]
    pub loss_in: f64,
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
        let head_in = if self.loss_in > 0.0 {
            format!(" bce_in {:.4}", self.loss_in)
        } else {
            String::new()
        };
        format!(
            "epoch {:>3}/{}  loss {:.4} (mse {:.4} ce_v {:.4} ce_d {:.4}{head_in})  val {}  best g {:.4} @{}  {:.1} s ({:.0} win/s)  ≤ {} left",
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
            release: None,
            window_norm: self.norm.window,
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
    train_resumable(ds, model_cfg, tc, None, progress)
}

/// Where a training keeps its checkpoint, and whether it continues from it.
#[derive(Debug, Clone)]
pub struct Checkpointing {
    /// Written (atomically) at the end of every epoch.
    pub path: PathBuf,
    /// Continue from the checkpoint at `path` if there is one (a fresh start if not). Without
    /// it an existing checkpoint is refused rather than overwritten.
    pub resume: bool,
    /// Stop after this many epochs in this call (the checkpoint says where to go on).
    pub stop_after: Option<usize>,
}

/// 2: the model configuration's `in_range_head`, the epochs' in-range loss.
/// 3: the average of weights and its step count.
const CHECKPOINT_FORMAT: u32 = 3;

/// Everything a fused training needs to go on exactly where it stopped.
#[derive(Debug, Serialize, Deserialize)]
struct Checkpoint {
    format: u32,
    /// The training it belongs to: configurations (as JSON) and the split.
    model_cfg: String,
    train_cfg: String,
    split: [u64; 3],
    epochs_done: usize,
    finished: bool,
    order: Vec<WindowRef>,
    rng: Rng,
    engine: FusedNet,
    adam: Adam,
    dropout: DropoutRng,
    best: Option<(f64, usize, FusedNet, Metrics)>,
    /// The average of weights (`TrainConfig::average`) and the steps it has taken.
    average: Option<(FusedNet, u64)>,
    history: Vec<EpochLog>,
    elapsed_s: f64,
}

/// A fingerprint of a list of windows (FNV-1a over series and end).
fn windows_digest(ws: &[WindowRef]) -> u64 {
    ws.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, w| {
        let h = (h ^ u64::from(w.series)).wrapping_mul(0x0000_0100_0000_01b3);
        (h ^ u64::from(w.end)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

impl Checkpoint {
    fn read(path: &Path) -> Result<Option<Self>, TrainError> {
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => {
                return Err(TrainError::Checkpoint(
                    path.display().to_string(),
                    e.to_string(),
                ))
            }
        };
        let bad = |why: String| TrainError::Checkpoint(path.display().to_string(), why);
        // The format first: another format's fields would not decode.
        let format: u32 =
            bincode::deserialize(&bytes).map_err(|e| bad(format!("unreadable: {e}")))?;
        if format != CHECKPOINT_FORMAT {
            return Err(bad(format!(
                "format {format} (this trainer writes {CHECKPOINT_FORMAT})"
            )));
        }
        let c: Self = bincode::deserialize(&bytes).map_err(|e| bad(format!("unreadable: {e}")))?;
        c.engine.check().map_err(|e| bad(format!("weights: {e}")))?;
        if let Some((g, _, e, _)) = &c.best {
            e.check().map_err(|e| bad(format!("best weights: {e}")))?;
            if !g.is_finite() {
                return Err(bad("best fitness is not finite".into()));
            }
        }
        if let Some((a, _)) = &c.average {
            a.check()
                .map_err(|e| bad(format!("averaged weights: {e}")))?;
        }
        if !c.adam.fits(c.engine.num_params()) {
            return Err(bad("the optimiser state does not fit the weights".into()));
        }
        Ok(Some(c))
    }

    fn write(&self, path: &Path) -> Result<(), TrainError> {
        let bad = |e: String| TrainError::Checkpoint(path.display().to_string(), e);
        let bytes = bincode::serialize(self).map_err(|e| bad(e.to_string()))?;
        let tmp = path.with_extension("partial");
        std::fs::write(&tmp, bytes).map_err(|e| bad(e.to_string()))?;
        std::fs::rename(&tmp, path).map_err(|e| bad(e.to_string()))
    }
}

/// [`train`], keeping a checkpoint each epoch and continuing from one (`ckpt`). A resumed
/// training gives the same model, bit for bit, as one that never stopped. Only networks with
/// a fused engine can be checkpointed.
pub fn train_resumable<N: Net>(
    ds: &Dataset,
    model_cfg: &ModelConfig,
    tc: &TrainConfig,
    ckpt: Option<&Checkpointing>,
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
    let mut norm = ds.fit_norm(&split.train);
    norm.window = tc.window_norm;
    if let Some(a) = &tc.augment {
        a.check().map_err(TrainError::Config)?;
    }
    tc.check_average().map_err(TrainError::Config)?;
    if tc.average.is_some() && tc.engine != TrainEngine::Fused {
        return Err(TrainError::Config(
            "only the fused engine keeps an average of weights".into(),
        ));
    }
    let t_start = Instant::now();
    let dev = cpu().autodiff();
    let mut model: N = wakeline_model::seeded(model_cfg, &dev, tc.seed);
    let mut optim = AdamConfig::new().with_epsilon(tc.adam_epsilon).init();
    // The fused engine trains the networks that have one (the same arithmetic, see
    // `wakeline_model::kernels`), from burn's seeded initial weights; burn trains the others.
    let mut fused = match tc.engine {
        TrainEngine::Fused => model.engine(model_cfg),
        TrainEngine::Burn => None,
    }
    .map(|e| {
        let adam = e.adam(tc.adam_epsilon);
        (e, adam, DropoutRng::new(tc.seed))
    });
    // The average starts at the initial weights; its decay ramps up over the first steps
    // ((1 + n) / (10 + n) after n steps, as TensorFlow's moving average does), so the start
    // does not weigh on it for long.
    let mut average: Option<(FusedNet, u64)> = match (tc.average, &fused) {
        (Some(_), Some((e, _, _))) => Some((e.clone(), 0)),
        (Some(_), None) => {
            return Err(TrainError::Config(
                "this network has no fused engine to average".into(),
            ))
        }
        _ => None,
    };
    let mut rng = Rng::fork(tc.seed, 0x7a11);
    let (ns, nd) = (model_cfg.speed_classes, model_cfg.direction_classes);
    // A network with the in-range head trains on the windows beyond the range too (only that
    // head learns from them); the normalisation stays the labelled windows'.
    let mut train_windows = split.train.clone();
    if model_cfg.in_range_head {
        train_windows.extend_from_slice(&split.train_beyond);
        tracing::info!(
            inside = split.train.len(),
            beyond = split.train_beyond.len(),
            "the in-range head trains on the windows beyond the range too"
        );
    }
    let mut order = train_windows.clone();
    let mut inputs = Vec::new();
    let mut best: Option<(f64, usize, N, Metrics)> = None;
    let mut best_engine: Option<FusedNet> = None;
    let mut history = Vec::new();
    let (c, sl) = (ds.channels, ds.sl);
    let identity = (
        serde_json::to_string(model_cfg).map_err(|e| TrainError::Config(e.to_string()))?,
        serde_json::to_string(tc).map_err(|e| TrainError::Config(e.to_string()))?,
        [
            windows_digest(&train_windows),
            windows_digest(&split.val),
            windows_digest(&split.test),
        ],
    );
    let mut first_epoch = 1;
    let mut finished = false;
    let mut elapsed_before = 0.0;
    if let Some(ck) = ckpt {
        if fused.is_none() {
            return Err(TrainError::Config(
                "only networks with a fused engine (the CNN-BiLSTM) can be checkpointed".into(),
            ));
        }
        match Checkpoint::read(&ck.path)? {
            Some(_) if !ck.resume => {
                return Err(TrainError::Checkpoint(
                    ck.path.display().to_string(),
                    "it exists: continue it with --resume, or remove it".into(),
                ))
            }
            Some(saved) => {
                let other = |what: &str| {
                    TrainError::Checkpoint(
                        ck.path.display().to_string(),
                        format!("it is of another training (its {what} differs)"),
                    )
                };
                if saved.model_cfg != identity.0 {
                    return Err(other("model configuration"));
                }
                if saved.train_cfg != identity.1 {
                    return Err(other("training configuration"));
                }
                if saved.split != identity.2 || saved.order.len() != train_windows.len() {
                    return Err(other("data split"));
                }
                let mut sorted = saved.order.clone();
                sorted.sort_unstable();
                let mut want = train_windows.clone();
                want.sort_unstable();
                if sorted != want {
                    return Err(other("training windows"));
                }
                if let Some((g, at, e, m)) = &saved.best {
                    let net = N::from_engine(e, &cpu())
                        .ok_or(TrainError::Config("the network lost its engine".into()))?;
                    best = Some((*g, *at, net, m.clone()));
                    best_engine = Some(e.clone());
                }
                if saved.average.is_some() != average.is_some() {
                    return Err(other("average of weights"));
                }
                average = saved.average;
                fused = Some((saved.engine, saved.adam, saved.dropout));
                order = saved.order;
                rng = saved.rng;
                history = saved.history;
                first_epoch = saved.epochs_done + 1;
                finished = saved.finished;
                elapsed_before = saved.elapsed_s;
                tracing::info!(
                    "resuming {} after epoch {}",
                    ck.path.display(),
                    saved.epochs_done
                );
            }
            None => {}
        }
    }
    let mut ran = 0usize;
    for epoch in first_epoch..=tc.max_epochs {
        if finished || ckpt.and_then(|c| c.stop_after).is_some_and(|n| ran >= n) {
            break;
        }
        ran += 1;
        let t0 = Instant::now();
        shuffle(&mut order, &mut rng);
        let take = tc
            .max_windows_per_epoch
            .unwrap_or(order.len())
            .min(order.len());
        let (mut sum, mut sum_m, mut sum_s, mut sum_d, mut sum_i, mut batches) =
            (0f64, 0f64, 0f64, 0f64, 0f64, 0usize);
        for chunk in order[..take].chunks(tc.batch) {
            if chunk.len() < 2 {
                continue; // BatchNorm needs more than one sample
            }
            match &tc.augment {
                Some(a) => ds.inputs_augmented(chunk, &norm, a, &mut rng, &mut inputs),
                None => ds.inputs(chunk, &norm, &mut inputs),
            }
            let labels: Vec<Label> = chunk.iter().map(|w| ds.label(*w)).collect();
            let parts = if let Some((engine, adam, drop)) = fused.as_mut() {
                let l = engine.train_step(&inputs, &labels, tc.lambda, tc.lr, adam, drop);
                if let (Some((avg, n)), Some(decay)) = (average.as_mut(), tc.average) {
                    let ramp = (1.0 + *n as f32) / (10.0 + *n as f32);
                    avg.average_toward(engine, decay.min(ramp))
                        .map_err(TrainError::Config)?;
                    *n += 1;
                }
                [l.total, l.mse, l.ce_speed, l.ce_dir, l.bce_in]
            } else {
                let x: Tensor<3> = Tensor::from_data(
                    TensorData::new(std::mem::take(&mut inputs), [chunk.len(), c, sl]),
                    &dev,
                );
                let targets = Targets::new(&labels, ns, nd, &dev);
                // burn's dropout draws from its process-wide generator: a training on another
                // thread would otherwise shift this one's masks.
                let out = wakeline_model::with_burn_rng(|| model.forward(x));
                let l = losses(&out, &targets, tc.lambda);
                let parts = to_vec(Tensor::cat(
                    vec![
                        l.total.clone().detach(),
                        l.mse.detach(),
                        l.ce_speed.detach(),
                        l.ce_dir.detach(),
                        l.bce_in.detach(),
                    ],
                    0,
                ));
                let grads = GradientsParams::from_grads(l.total.backward(), &model);
                model = optim.step(tc.lr, model, grads);
                [parts[0], parts[1], parts[2], parts[3], parts[4]]
            };
            if !parts[0].is_finite() {
                return Err(TrainError::Diverged(parts[0], epoch));
            }
            sum += f64::from(parts[0]);
            sum_m += f64::from(parts[1]);
            sum_s += f64::from(parts[2]);
            sum_d += f64::from(parts[3]);
            sum_i += f64::from(parts[4]);
            batches += 1;
        }
        let train_s = t0.elapsed().as_secs_f64();
        // What this epoch yields: the average of weights where there is one.
        let yielded = average
            .as_ref()
            .map(|a| &a.0)
            .or(fused.as_ref().map(|f| &f.0));
        let valid = match yielded {
            Some(engine) => N::from_engine(engine, &cpu())
                .ok_or(TrainError::Config("the network lost its engine".into()))?,
            None => model.valid(),
        };
        let (_, val) = evaluate(&valid, ds, &norm, &split.val, model_cfg);
        let better = best.as_ref().is_none_or(|b| val.fitness < b.0);
        if better {
            best = Some((val.fitness, epoch, valid, val.clone()));
            best_engine = yielded.cloned();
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
            loss_in: sum_i / nb,
            val,
            best_epoch,
            best_fitness: best_g,
            epoch_s,
            windows_per_s: take as f64 / train_s.max(1e-9),
            max_left_s: epoch_s * (tc.max_epochs - epoch) as f64,
        };
        progress(&log);
        history.push(log);
        finished = epoch - best_epoch >= tc.patience;
        if let (Some(ck), Some((engine, adam, dropout))) = (ckpt, fused.as_ref()) {
            Checkpoint {
                format: CHECKPOINT_FORMAT,
                model_cfg: identity.0.clone(),
                train_cfg: identity.1.clone(),
                split: identity.2,
                epochs_done: epoch,
                finished,
                order: order.clone(),
                rng: rng.clone(),
                engine: engine.clone(),
                adam: adam.clone(),
                dropout: dropout.clone(),
                best: best
                    .as_ref()
                    .zip(best_engine.as_ref())
                    .map(|(b, e)| (b.0, b.1, e.clone(), b.3.clone())),
                average: average.clone(),
                history: history.clone(),
                elapsed_s: elapsed_before + t_start.elapsed().as_secs_f64(),
            }
            .write(&ck.path)?;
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
        train_s: elapsed_before + t_start.elapsed().as_secs_f64(),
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
    // The weights go into the fused engine once, not once per batch.
    let engine = model.engine(cfg);
    let mut out = Vec::with_capacity(windows.len());
    let mut inputs = Vec::new();
    for chunk in windows.chunks(256) {
        ds.inputs(chunk, norm, &mut inputs);
        out.extend(match &engine {
            Some(e) => e.predict(&inputs),
            None => predict_burn(model, &inputs, cfg, &dev),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::paper_labels;
    use crate::data::trial::Trial;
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

    /// A short training of the tiny model: `epochs` epochs of at most `windows` windows.
    fn tiny_config(epochs: usize, windows: usize) -> TrainConfig {
        TrainConfig {
            lr: 3e-3,
            max_epochs: epochs,
            patience: 10,
            stride: 4,
            eval_stride: 4,
            max_windows_per_epoch: Some(windows),
            ..TrainConfig::default()
        }
    }

    #[test]
    fn a_tiny_training_learns_and_is_deterministic() {
        let ds = tiny_dataset();
        let tc = tiny_config(6, 2000);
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

    /// A checkpoint of another format is refused by its format, before its fields (which would
    /// not decode) are read; a missing one is no checkpoint.
    #[test]
    fn a_checkpoint_of_another_format_is_refused_by_its_format() {
        let dir = std::env::temp_dir().join(format!("wakeline-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("old.ckpt");
        let mut bytes = bincode::serialize(&1u32).expect("encodes");
        bytes.extend_from_slice(b"fields of the first format");
        std::fs::write(&path, &bytes).expect("writes");
        let e = Checkpoint::read(&path).expect_err("format 1");
        assert!(
            e.to_string().contains("format 1 (this trainer writes 3)"),
            "{e}"
        );
        assert!(Checkpoint::read(&dir.join("none.ckpt"))
            .expect("a missing file is no error")
            .is_none());
        std::fs::remove_dir_all(&dir).ok();
    }

    /// The average of weights leaves the training itself alone (the same losses step for step)
    /// and yields other weights than the last step's, validated as such.
    #[test]
    fn an_average_of_weights_is_validated_and_kept_without_steering_the_training() {
        let ds = tiny_dataset();
        let tc = tiny_config(2, 600);
        let averaged = TrainConfig {
            average: Some(0.99),
            ..tc.clone()
        };
        let plain: Trained = train(&ds, &small_model(), &tc, &mut |_| {}).expect("trains");
        let avg: Trained = train(&ds, &small_model(), &averaged, &mut |_| {}).expect("trains");
        for (a, b) in avg.history.iter().zip(&plain.history) {
            assert_eq!(a.loss, b.loss, "epoch {}: the same steps", a.epoch);
            assert_ne!(
                a.val.fitness, b.val.fitness,
                "epoch {}: other weights",
                a.epoch
            );
        }
        let cfg = small_model();
        assert_ne!(
            FusedNet::from_net(&avg.model, &cfg),
            FusedNet::from_net(&plain.model, &cfg)
        );
        for bad in [0.0, 1.0, f32::NAN] {
            let tc = TrainConfig {
                average: Some(bad),
                ..tc.clone()
            };
            let e = train::<WakeNet>(&ds, &small_model(), &tc, &mut |_| {}).expect_err("refused");
            assert!(e.to_string().contains("decay in (0, 1)"), "{e}");
        }
        let burn = TrainConfig {
            engine: TrainEngine::Burn,
            ..averaged
        };
        let e = train::<WakeNet>(&ds, &small_model(), &burn, &mut |_| {}).expect_err("refused");
        assert!(e.to_string().contains("only the fused engine"), "{e}");
    }

    #[test]
    fn an_interrupted_training_resumes_to_the_same_model() {
        resumes_to_the_same_model(None);
    }

    #[test]
    fn an_interrupted_training_with_an_average_of_weights_resumes_to_the_same_model() {
        resumes_to_the_same_model(Some(0.99));
    }

    fn resumes_to_the_same_model(average: Option<f32>) {
        let ds = tiny_dataset();
        let tc = TrainConfig {
            average,
            ..tiny_config(4, 600)
        };
        let path = std::env::temp_dir().join(format!(
            "wakeline-resume-{}-{}.ckpt",
            std::process::id(),
            average.is_some()
        ));
        let _ = std::fs::remove_file(&path);
        let ck = |resume, stop_after| Checkpointing {
            path: path.clone(),
            resume,
            stop_after,
        };
        let straight: Trained = train(&ds, &small_model(), &tc, &mut |_| {}).expect("trains");
        let first: Trained = train_resumable(
            &ds,
            &small_model(),
            &tc,
            Some(&ck(false, Some(2))),
            &mut |_| {},
        )
        .expect("first two epochs");
        assert_eq!(first.history.len(), 2);
        // An existing checkpoint is never overwritten by a fresh start.
        let err = train_resumable::<WakeNet>(
            &ds,
            &small_model(),
            &tc,
            Some(&ck(false, None)),
            &mut |_| {},
        )
        .expect_err("refused");
        assert!(err.to_string().contains("--resume"), "{err}");
        // Nor continued by another training.
        let other = TrainConfig {
            lr: 1e-3,
            ..tc.clone()
        };
        let err = train_resumable::<WakeNet>(
            &ds,
            &small_model(),
            &other,
            Some(&ck(true, None)),
            &mut |_| {},
        )
        .expect_err("refused");
        assert!(err.to_string().contains("training configuration"), "{err}");
        let mut epochs = Vec::new();
        let resumed: Trained =
            train_resumable(&ds, &small_model(), &tc, Some(&ck(true, None)), &mut |l| {
                epochs.push(l.epoch)
            })
            .expect("resumes");
        assert_eq!(epochs, [3, 4], "it went on after epoch 2");
        assert_eq!(resumed.history.len(), 4);
        for (a, b) in resumed.history.iter().zip(&straight.history) {
            assert_eq!(
                (a.loss, a.val.fitness),
                (b.loss, b.val.fitness),
                "epoch {}",
                a.epoch
            );
        }
        assert_eq!(resumed.best_epoch, straight.best_epoch);
        let cfg = small_model();
        assert_eq!(
            FusedNet::from_net(&resumed.model, &cfg),
            FusedNet::from_net(&straight.model, &cfg),
            "the same weights, bit for bit"
        );
        // A damaged checkpoint is refused with its reason.
        let mut bytes = std::fs::read(&path).expect("written");
        bytes.truncate(bytes.len() / 2);
        std::fs::write(&path, &bytes).expect("writes");
        let err = train_resumable::<WakeNet>(
            &ds,
            &small_model(),
            &tc,
            Some(&ck(true, None)),
            &mut |_| {},
        )
        .expect_err("refused");
        assert!(err.to_string().contains("unreadable"), "{err}");
        let _ = std::fs::remove_file(&path);
    }
}
