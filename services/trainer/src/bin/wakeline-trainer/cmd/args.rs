//! Flags several commands share: the data of a training, its settings and checkpoint, the
//! fresh trials a per-pass score replays and the calibration trials of a per-pass evidence.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;
use wakeline_model::modelfile::LoadedModel;
use wakeline_model::recipe::Augment;
use wakeline_testbed::TestbedParams;
use wakeline_trainer::fit::train::{Checkpointing, TrainConfig, TrainEngine};
use wakeline_trainer::score::experiment::{Grid, FRESH_SEED};
use wakeline_trainer::score::passes;
use wakeline_trainer::Trial;
use wakeline_trainer::{Dataset, SplitKind};

use super::common::{positive, replay_grid, PASS_HOP};

#[derive(Args, Debug, Clone)]
pub struct DataArgs {
    /// Lateral distances y to simulate, mm.
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    pub y: Vec<f64>,
    /// Speeds to simulate, mm/min.
    #[arg(long, value_delimiter = ',', default_value = "400,500,600,700,800")]
    pub speeds: Vec<f64>,
    /// Round trips per trial.
    #[arg(long, default_value_t = 10)]
    pub repetitions: u32,
    /// Independent trials (seeds) per configuration.
    #[arg(long, default_value_t = 1)]
    pub trials_per_config: u32,
    /// Seed of the simulated trials.
    #[arg(long, default_value_t = 7)]
    pub data_seed: u64,
    /// Recorded trial files (MCAP from wakeline-storage) instead of simulating.
    #[arg(long = "trial", conflicts_with_all = ["y", "speeds"])]
    pub trials: Vec<PathBuf>,
    /// Window length, samples.
    #[arg(long, default_value_t = 64)]
    pub sl: usize,
}

impl DataArgs {
    pub fn load(&self) -> Result<(Vec<Trial>, String)> {
        if !self.trials.is_empty() {
            let mut out = Vec::new();
            for p in &self.trials {
                out.push(Trial::from_mcap_file(p)?);
            }
            let what = format!("{} recorded trials", out.len());
            return Ok((out, what));
        }
        let grid = Grid {
            ys: self.y.clone(),
            speeds: self.speeds.clone(),
            repetitions: self.repetitions,
            per_config: self.trials_per_config,
            seed: self.data_seed,
        };
        let t0 = std::time::Instant::now();
        let trials = grid.simulate(&TestbedParams::default())?;
        tracing::info!(
            trials = trials.len(),
            secs = t0.elapsed().as_secs_f64(),
            "simulated"
        );
        Ok((trials, grid.describe()))
    }
}

#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    #[arg(long, default_value_t = 200)]
    pub epochs: usize,
    #[arg(long, default_value_t = 10)]
    pub patience: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Task weights λ1,λ2,λ3.
    #[arg(long, value_delimiter = ',', default_value = "1,1,1")]
    pub lambda: Vec<f64>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// round-trip (honest), trial (whole trials held out; needs --trials-per-config ≥ 3) or
    /// random (the paper's).
    #[arg(long, default_value = "round-trip")]
    pub split: SplitKind,
    /// Training windows every N samples.
    #[arg(long, default_value_t = 4)]
    pub stride: usize,
    /// Validation and test windows every N samples.
    #[arg(long, default_value_t = 2)]
    pub eval_stride: usize,
    /// At most this many training windows per epoch (random each epoch).
    #[arg(long)]
    pub max_windows: Option<usize>,
    /// fused (the hand-written engine, default) or burn (burn's autodiff: the engine before,
    /// kept for comparison).
    #[arg(long, default_value = "fused")]
    pub engine: TrainEngine,
    /// Each training window plus a per-channel offset drawn from N(0, PA²), as a sensor's
    /// drift since its last baseline would add (0: none). A follower in a column never leaves
    /// the wake, so its input stage never re-baselines and its sensors drift (the testbed's
    /// 10 Pa RMS over 120 s).
    #[arg(long, default_value_t = 0.0)]
    pub augment_offset: f32,
    /// Keep an exponential moving average of the weights with this decay per step (0: none;
    /// 0.999 averages over about a thousand steps); validation, the best epoch and the model
    /// are the average's. The fused engine only.
    #[arg(long, default_value_t = 0.0)]
    pub average: f32,
}

impl TrainArgs {
    pub fn config(&self) -> Result<TrainConfig> {
        let lambda: [f64; 3] =
            self.lambda.clone().try_into().map_err(|v: Vec<f64>| {
                anyhow::anyhow!("--lambda takes 3 weights, got {}", v.len())
            })?;
        if lambda.iter().any(|l| !(l.is_finite() && *l >= 0.0)) {
            bail!("--lambda weights must be finite and non-negative");
        }
        if self.batch < 2 || self.epochs == 0 || self.stride == 0 || self.eval_stride == 0 {
            bail!("--batch must be ≥ 2 and --epochs, --stride, --eval-stride ≥ 1");
        }
        positive("--lr", self.lr)?;
        if !(self.augment_offset.is_finite() && self.augment_offset >= 0.0) {
            bail!("--augment-offset must be a finite number of Pa ≥ 0");
        }
        let tc = TrainConfig {
            lr: self.lr,
            batch: self.batch,
            max_epochs: self.epochs,
            patience: self.patience.max(1),
            lambda,
            seed: self.seed,
            split: self.split,
            stride: self.stride,
            eval_stride: self.eval_stride,
            max_windows_per_epoch: self.max_windows,
            engine: self.engine,
            augment: (self.augment_offset != 0.0).then_some(Augment {
                gain: 1.0,
                offset_pa: self.augment_offset,
            }),
            average: (self.average != 0.0).then_some(self.average),
            ..TrainConfig::default()
        };
        tc.check_average()
            .map_err(|e| anyhow::anyhow!("--average (0: no average): {e}"))?;
        Ok(tc)
    }
}

/// A training's checkpoint: `--checkpoint FILE` writes one at the end of every epoch,
/// `--resume` continues from it (an interrupted training goes on where it stopped and ends
/// with the same model as one that never stopped).
#[derive(clap::Args, Debug, Clone)]
pub struct CheckpointArgs {
    /// Write the training's state here at the end of every epoch (refused if the file exists,
    /// unless --resume).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Continue from --checkpoint if it exists (it must be of the same data and settings).
    #[arg(long, requires = "checkpoint")]
    pub resume: bool,
}

impl CheckpointArgs {
    /// Refused with burn's engine, before any work.
    pub fn check(&self, engine: TrainEngine) -> Result<()> {
        if self.checkpoint.is_some() && engine == TrainEngine::Burn {
            bail!("--checkpoint needs the fused engine (burn's optimiser state is not saved)");
        }
        Ok(())
    }
}

impl CheckpointArgs {
    pub fn get(&self) -> Option<Checkpointing> {
        self.checkpoint.clone().map(|path| Checkpointing {
            path,
            resume: self.resume,
            stop_after: None,
        })
    }
}

/// The model and the fresh trials a per-pass score replays (`passes`, `lag`).
#[derive(Args, Debug)]
pub struct FreshArgs {
    /// Model file (default: the shipped model).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    pub y: Vec<f64>,
    /// Fresh trials per configuration (y, speed).
    #[arg(long, default_value_t = 20)]
    pub per_config: u32,
    /// Round trips per fresh trial.
    #[arg(long, default_value_t = 2)]
    pub repetitions: u32,
    #[arg(long, default_value_t = FRESH_SEED)]
    pub seed: u64,
    /// Windows every N samples.
    #[arg(long, default_value_t = PASS_HOP)]
    pub hop: usize,
}

impl FreshArgs {
    /// Trials of the cases `ys` with these round trips and hop, replayed: `per_config` per
    /// configuration of seed `seed` (the fresh ones, or calibration and tuning trials).
    pub fn replay(
        &self,
        m: &LoadedModel,
        ys: &[f64],
        per_config: u32,
        seed: u64,
    ) -> Result<(Grid, Dataset, Vec<passes::Replay>)> {
        replay_grid(m, ys, per_config, self.repetitions, seed, self.hop)
    }
}

/// The calibration trials of a per-pass evidence (`lag`: its K; `templates`: the templates).
#[derive(Args, Debug)]
pub struct CalibArgs {
    /// Calibration trials per configuration (seed `--calib-seed`).
    #[arg(long, default_value_t = 4)]
    pub calib_per_config: u32,
    #[arg(long, default_value_t = 8)]
    pub calib_seed: u64,
}

/// The budget of a full training (the Table I budget by default).
#[derive(clap::Args, Debug, Clone)]
pub struct Budget {
    #[arg(long, default_value_t = 15)]
    pub epochs: usize,
    #[arg(long, default_value_t = 4)]
    pub patience: usize,
    /// Training windows every N samples.
    #[arg(long, default_value_t = 8)]
    pub stride: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
}

impl Budget {
    pub fn train_config(&self, seed: u64) -> TrainConfig {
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

#[cfg(test)]
mod tests {
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        train: super::TrainArgs,
    }

    fn config(args: &[&str]) -> anyhow::Result<wakeline_trainer::fit::train::TrainConfig> {
        let cli = Cli::try_parse_from(std::iter::once("t").chain(args.iter().copied()))?;
        cli.train.config()
    }

    #[test]
    fn an_offset_augmentation_is_a_per_channel_offset_alone_and_never_negative() {
        assert_eq!(config(&[]).expect("defaults").augment, None);
        let a = config(&["--augment-offset", "10"]).expect("10 Pa").augment;
        assert_eq!(a.map(|a| (a.gain, a.offset_pa)), Some((1.0, 10.0)));
        assert!(config(&["--augment-offset", "-1"]).is_err());
        assert!(config(&["--augment-offset", "NaN"]).is_err());
    }

    #[test]
    fn an_average_of_weights_takes_a_decay_below_one() {
        assert_eq!(config(&[]).expect("defaults").average, None);
        let a = config(&["--average", "0.999"]).expect("0.999").average;
        assert_eq!(a, Some(0.999));
        for bad in ["1", "1.5", "-0.1", "NaN"] {
            assert!(config(&["--average", bad]).is_err(), "{bad}");
        }
    }
}
