//! `csv`: a model trained on external CSV recordings described by a label file (for example the
//! leg-kick recordings with examples/leg-kick-labels.json), scored on held-out sweeps.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_model::model::ModelConfig;
use wakeline_model::modelfile;
use wakeline_trainer::data::csv;
use wakeline_trainer::fit::train::{TrainConfig, TrainEngine};

use super::args::CheckpointArgs;
use super::common::{read_signer, seal, PASS_HOP};

/// Train on external CSV recordings described by a label specification file (e.g. the leg-kick
/// recordings with examples/leg-kick-labels.json); scores held-out sweeps.
#[derive(Args, Debug)]
pub struct Csv {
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
    checkpoint: CheckpointArgs,
    /// fused (default) or burn (the engine before, for comparison).
    #[arg(long, default_value = "fused")]
    engine: TrainEngine,
}

impl Csv {
    pub fn run(self) -> Result<()> {
        self.checkpoint.check(self.engine)?;
        let signer = read_signer(self.sign.as_deref())?;
        let lf = csv::LabelFile::read(&self.labels)?;
        let ds = csv::dataset(&self.files, &lf, self.sl)?;
        let names = lf.class_names();
        let cfg = ModelConfig::reference(ds.channels, self.sl, names.len(), 2);
        let tc = TrainConfig {
            lr: self.lr,
            max_epochs: self.epochs.max(1),
            patience: self.patience.max(1),
            stride: self.stride.max(1),
            eval_stride: 1,
            seed: self.seed,
            engine: self.engine,
            ..TrainConfig::default()
        };
        let mut t = wakeline_trainer::fit::train::train_resumable::<wakeline_model::model::WakeNet>(
            &ds,
            &cfg,
            &tc,
            self.checkpoint.get().as_ref(),
            &mut |l| tracing::info!("{}", l.line()),
        )?;
        let (_, m) =
            wakeline_trainer::fit::train::evaluate(&t.model, &ds, &t.norm, &t.split.test, &cfg);
        let sweeps = |ws: &[wakeline_trainer::data::dataset::WindowRef]| {
            ws.iter()
                .map(|w| (w.series, ds.label(*w).round_trip()))
                .collect::<std::collections::BTreeSet<_>>()
                .len()
        };
        println!(
            "{} recordings, {} / {} / {} sweeps for training / validation / test; best epoch {} of {}",
            self.files.len(),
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
        let mut reps =
            wakeline_trainer::score::passes::replay(&t.model, &ds, &t.norm, &cfg, &all, PASS_HOP);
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
        t.pass = wakeline_estimate::pass::PassConfig {
            side_memory_s: 0.0,
            side_logodds: 0.0,
            ..t.pass.clone()
        };
        let rep = wakeline_trainer::score::passes::score(
            &reps,
            &ds,
            &FusionConfig::default(),
            &t.pass,
            PASS_HOP,
        );
        println!(
            "running estimates over the held-out sweeps (a sweep is a pass; \"speed\" is the class; the per-pass speed is the x̂ slope's, meaningless here):\n{}",
            rep.markdown(&ds.spec.speed_classes_mm_min)
        );
        if let Some(p) = &self.out {
            let what = format!(
                "{} CSV recordings ({}), classes {names:?}",
                self.files.len(),
                lf.description
            );
            let mut rec = t.record(&self.name, &ds.spec, &what)?;
            seal(&mut rec, signer.as_ref())?;
            modelfile::write(p, &rec)?;
            println!("model {} → {}", rec.header.model_id, p.display());
        }
        Ok(())
    }
}
