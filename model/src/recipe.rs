//! The training recipe a model file records: hyper-parameters and the split it was validated on
//! (the `train` field of the file's configuration). The training itself lives in the trainer.

use serde::{Deserialize, Serialize};

pub use crate::norm::WindowNorm;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SplitKind {
    /// Train / validation / test by round trip within every trial (the honest split).
    RoundTrip,
    /// The paper's random 9:1 split of windows (a ninth of the training part for validation).
    Random,
    /// Whole trials: per configuration (y, speed) a quarter of the trials for test, a quarter for
    /// validation, the rest for training. Nothing of a test trial (its drift, its turbulence
    /// realisation) is seen in training. Needs several trials per configuration.
    Trial,
    /// Training and validation only: per trial, 15 % of the round trips (at least one) validate
    /// (early stopping), the rest train. The test data is not in the dataset at all (recordings
    /// or groups of recordings held out whole, see the trainer's `csv --split`).
    TrainVal,
}

impl std::str::FromStr for SplitKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "round-trip" | "round_trip" => Ok(Self::RoundTrip),
            "random" => Ok(Self::Random),
            "trial" => Ok(Self::Trial),
            "train-val" | "train_val" => Ok(Self::TrainVal),
            _ => Err(format!(
                "unknown split {s:?} (round-trip, trial, random or train-val)"
            )),
        }
    }
}

/// What computes the training steps. The arithmetic is the same network's either way
/// (`wakeline_model::kernels` checks its gradients against burn's); the dropout masks come from
/// different generators, so two trainings of one seed differ by as much as two seeds do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrainEngine {
    /// The hand-written forward, backward and Adam (`wakeline_model::kernels`), where the network
    /// has one (the CNN-BiLSTM); burn for the baselines.
    Fused,
    /// burn's autodiff and optimiser (what every model file before the fused engine records).
    Burn,
}

impl std::str::FromStr for TrainEngine {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fused" => Ok(Self::Fused),
            "burn" => Ok(Self::Burn),
            _ => Err(format!("unknown engine {s:?} (fused or burn)")),
        }
    }
}

fn trained_by_burn() -> TrainEngine {
    TrainEngine::Burn
}

/// Training hyper-parameters (docs/design.md: Adam, lr 1e-4, batch 64, up to 200 epochs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub lr: f64,
    pub batch: usize,
    pub max_epochs: usize,
    /// Stop after this many epochs without a better validation fitness.
    pub patience: usize,
    /// Task weights λ1 (x̂ MSE), λ2 (speed CE), λ3 (direction CE).
    pub lambda: [f64; 3],
    pub seed: u64,
    pub split: SplitKind,
    /// Training windows end every `stride` samples (1 = every window).
    pub stride: usize,
    /// Validation / test windows end every `eval_stride` samples.
    pub eval_stride: usize,
    /// Adam ε (burn's default is 1e-5; PyTorch's 1e-8).
    pub adam_epsilon: f32,
    /// At most this many training windows per epoch (a random subset each epoch).
    pub max_windows_per_epoch: Option<usize>,
    /// What trained it (absent in files written before there was a choice: burn).
    #[serde(default = "trained_by_burn")]
    pub engine: TrainEngine,
    /// The per-window step after the per-channel normalisation (absent: none).
    #[serde(default, skip_serializing_if = "WindowNorm::is_none")]
    pub window_norm: WindowNorm,
    /// Training windows drawn with a random gain and offset (absent: as recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augment: Option<Augment>,
    /// The decay of an exponential moving average of the weights, updated after every step
    /// (the fused engine only): validation, the best epoch and the model are the average's
    /// (absent: the weights as the last step left them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub average: Option<f32>,
}

/// Each training window (not validation or test ones) is changed as a source at another
/// distance or a sensor with another offset would change it: its pressures times a gain drawn
/// log-uniformly in [1/gain, gain], plus per channel an offset drawn from N(0, offset_pa²).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Augment {
    pub gain: f32,
    pub offset_pa: f32,
}

impl Augment {
    /// Why it cannot be used, if it cannot.
    pub fn check(&self) -> Result<(), String> {
        if !(self.gain.is_finite() && self.gain >= 1.0)
            || !(self.offset_pa.is_finite() && self.offset_pa >= 0.0)
        {
            return Err(format!(
                "augmentation gain {} must be ≥ 1 and offset {} Pa ≥ 0, both finite",
                self.gain, self.offset_pa
            ));
        }
        Ok(())
    }
}

impl TrainConfig {
    /// Why the average of weights cannot be kept, if it cannot: its decay must lie in (0, 1).
    pub fn check_average(&self) -> Result<(), String> {
        match self.average {
            Some(d) if !(d > 0.0 && d < 1.0) => Err(format!(
                "the average of weights needs a decay in (0, 1), not {d}"
            )),
            _ => Ok(()),
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            batch: 64,
            max_epochs: 200,
            patience: 10,
            lambda: [1.0, 1.0, 1.0],
            seed: 1,
            split: SplitKind::RoundTrip,
            stride: 4,
            eval_stride: 2,
            adam_epsilon: 1e-8,
            max_windows_per_epoch: None,
            engine: TrainEngine::Fused,
            window_norm: WindowNorm::None,
            augment: None,
            average: None,
        }
    }
}
