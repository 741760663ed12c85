//! `fingerprint` (a research probe, `studies::fingerprint`): does a window's speed come from the
//! wake or from its trial?

use anyhow::Result;
use clap::Args;
use wakeline_testbed::TestbedParams;
use wakeline_trainer::score::experiment::{Grid, FRESH_SEED};
use wakeline_trainer::Dataset;

/// The fingerprint probe: a nearest-neighbour speed classifier on quarter-window means, scored
/// on held-out round trips of its training trials and on fresh trials, for each input stage.
#[derive(Args, Debug)]
pub struct Fingerprint {
    #[arg(long, value_delimiter = ',', default_value = "250,300")]
    y: Vec<f64>,
    /// Training trials per configuration (the paper had one).
    #[arg(long, default_value_t = 4)]
    per_config: u32,
    /// Round trips of each training trial.
    #[arg(long, default_value_t = 5)]
    repetitions: u32,
    #[arg(long, default_value_t = 7)]
    data_seed: u64,
    /// Fresh trials per configuration (y, speed), of `--fresh-repetitions` round trips each.
    #[arg(long, default_value_t = 20)]
    fresh_per_config: u32,
    #[arg(long, default_value_t = 2)]
    fresh_repetitions: u32,
    #[arg(long, default_value_t = FRESH_SEED)]
    fresh_seed: u64,
    /// Windows every N samples.
    #[arg(long, default_value_t = 8)]
    stride: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

impl Fingerprint {
    pub fn run(self) -> Result<()> {
        let labels = wakeline_model::paper_labels();
        let speeds: Vec<f64> = labels
            .speed_classes_mm_min
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let params = TestbedParams::default();
        let grid = |ys: Vec<f64>, per_config, repetitions, seed| Grid {
            ys,
            speeds: speeds.clone(),
            repetitions,
            per_config,
            seed,
        };
        println!(
            "fingerprint probe: {}-NN speed class on quarter-window means, stride {}",
            wakeline_trainer::studies::fingerprint::K,
            self.stride
        );
        println!("| y [mm] | input | held-out round trips, same trials | fresh trials |");
        println!("|---|---|---|---|");
        for &y in &self.y {
            let train = grid(vec![y], self.per_config, self.repetitions, self.data_seed)
                .simulate(&params)?;
            let fresh = grid(
                vec![y],
                self.fresh_per_config,
                self.fresh_repetitions,
                self.fresh_seed,
            )
            .simulate(&params)?;
            for stage in [
                wakeline_estimate::input::InputStage::Debiased,
                wakeline_estimate::input::InputStage::recommended(),
            ] {
                let a = Dataset::with_input(&train, labels.clone(), 64, stage.clone())?;
                let b = Dataset::with_input(&fresh, labels.clone(), 64, stage.clone())?;
                let r =
                    wakeline_trainer::studies::fingerprint::probe(&a, &b, self.stride, self.seed)?;
                println!(
                    "| {y:.0} | {} | {:.3} ± {:.3} ({} trials) | {:.3} ± {:.3} ({} trials) |",
                    match stage {
                        wakeline_estimate::input::InputStage::Debiased => "debiased",
                        _ => "rebased",
                    },
                    r.same_trials.0,
                    r.same_trials.1,
                    train.len(),
                    r.fresh_trials.0,
                    r.fresh_trials.1,
                    r.fresh_trial_count
                );
            }
        }
        Ok(())
    }
}
