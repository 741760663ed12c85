//! `train`: a model from simulated, recorded, stored or live trials; written, and published when
//! the trials came over zenoh.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_estimate::FusionConfig;
use wakeline_model::model::ModelConfig;
use wakeline_model::modelfile;
use wakeline_trainer::fit::train::TrainConfig;
use wakeline_trainer::score::experiment::{train_and_score, RunResult};
use wakeline_trainer::score::passes;
use wakeline_trainer::{Dataset, SplitKind, Trial};

use super::args::{CheckpointArgs, DataArgs, TrainArgs};
use super::common::{column_settle_s, load_column_trials, print_run, read_signer, seal, PASS_HOP};

/// Train a model on simulated trials of the paper grid, recorded trial files, a storage node's
/// trials or trials collected live; save it, and publish it when the trials came over zenoh.
#[derive(Args, Debug)]
pub struct Train {
    /// Storage node to pull every finished trial from (wakeline/storage/<node>/trials/**).
    #[arg(long, conflicts_with_all = ["live", "trials"])]
    storage: Option<String>,
    /// Collect trials live from this robot's keys instead (Start to Stop).
    #[arg(long, conflicts_with = "trials")]
    live: Option<String>,
    /// With --live: how many trials to collect.
    #[arg(long = "trials", default_value_t = 1)]
    live_trials: usize,
    /// With --live: give up after this many seconds.
    #[arg(long, default_value_t = 3600.0)]
    timeout: f64,
    /// With --storage: only this robot's trials.
    #[arg(long)]
    robot: Option<String>,
    #[command(flatten)]
    data: DataArgs,
    #[command(flatten)]
    train: TrainArgs,
    /// Give the network a fourth head, the probability that the leader is inside the
    /// effective range, trained with the windows beyond it too (the per-pass stage leaves the
    /// windows it puts beyond out of the speed's fit; `PassConfig::in_range_min`).
    #[arg(long)]
    in_range: bool,
    /// Closed-loop column trials (`tools/column-trials`: every trial file under DIR, recorded by
    /// `wakeline formation`): a follower that moves as it is commanded. Their windows train x̂
    /// and the in-range head (a column's relative motion has no passes, so no speed or
    /// direction), at the training stride, and never validate or test.
    #[arg(long, value_name = "DIR")]
    column_trials: Option<PathBuf>,
    /// With --column-trials: thin each column trial's labels to a flat share of offsets (a
    /// closed loop piles them near 0, and the network would learn that as a prior).
    #[arg(long, requires = "column_trials")]
    column_flat: bool,
    /// Model name (in the file and on wakeline/models/<name>).
    #[arg(long, default_value = "paper-grid")]
    name: String,
    /// Where to write the model file (default: model.wlm for simulated or recorded trials; not
    /// written for trials from zenoh unless given).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Sign the model with this secret key (`wakeline-trainer keygen`) before it is written
    /// or published: estimators started with `--trust` load only signed models.
    #[arg(long)]
    sign: Option<PathBuf>,
    #[command(flatten)]
    checkpoint: CheckpointArgs,
    #[command(flatten)]
    zenoh: wakeline_common::ZenohArgs,
}

impl Train {
    pub async fn run(self) -> Result<()> {
        let tc = self.train.config()?;
        self.checkpoint.check(tc.engine)?;
        // The name goes into the file and the key: refused now, not after a training.
        wakeline_schema::keys::model(&self.name).context("--name")?;
        let signer = read_signer(self.sign.as_deref())?;
        if self.storage.is_none() && self.live.is_none() {
            let (trials, what) = self.data.load()?;
            let (mut rec, r) = self.fit(&trials, &tc, &what)?;
            seal(&mut rec, signer.as_ref())?;
            let out = self
                .out
                .clone()
                .unwrap_or_else(|| PathBuf::from("model.wlm"));
            modelfile::write(&out, &rec).with_context(|| format!("writing {}", out.display()))?;
            println!(
                "model {} → {} ({} bytes of weights)",
                rec.header.model_id,
                out.display(),
                rec.weights.len()
            );
            print_run(&r);
            return Ok(());
        }
        // Names before the network: a bad one is named, not hidden behind a connection error.
        if let Some(node) = &self.storage {
            wakeline_schema::keys::storage_trials(node).context("--storage")?;
        }
        if let Some(r) = &self.robot {
            wakeline_schema::RobotId::new(r).context("--robot")?;
        }
        let live = self
            .live
            .as_deref()
            .map(wakeline_schema::RobotId::new)
            .transpose()
            .context("--live")?;
        let session = self.zenoh.open_connected().await?;
        let mut unused = Vec::new();
        let (trials, source) = match (&self.storage, live) {
            (Some(node), _) => {
                let (trials, skipped) =
                    wakeline_trainer::remote::fetch_trials(&session, node, self.robot.as_deref())
                        .await?;
                unused = skipped;
                (trials, format!("storage node {node}"))
            }
            (None, Some(id)) => {
                let d = std::time::Duration::from_secs_f64(self.timeout.max(1.0));
                (
                    wakeline_trainer::remote::collect_trials(
                        &session,
                        &id,
                        self.live_trials.max(1),
                        d,
                    )
                    .await?,
                    format!("robot {id} live"),
                )
            }
            (None, None) => unreachable!("handled above"),
        };
        // A trial that cannot be labelled is left out with its reason; the others train.
        let (trials, unlabelled) =
            wakeline_trainer::data::dataset::screen(trials, &wakeline_model::paper_labels());
        unused.extend(unlabelled);
        print_trials(&trials, &unused);
        if trials.is_empty() {
            bail!("no usable trial from {source}");
        }
        let what = format!("{} trials from {source}", trials.len());
        let (mut rec, r) = self.fit(&trials, &tc, &what)?;
        seal(&mut rec, signer.as_ref())?;
        if let Some(p) = &self.out {
            modelfile::write(p, &rec).with_context(|| format!("writing {}", p.display()))?;
        }
        println!(
            "{what}: model {} (best epoch {}), test {}",
            rec.header.model_id,
            r.best_epoch,
            r.test.single.line()
        );
        wakeline_trainer::remote::publish_model(&session, &rec).await?;
        println!("published on wakeline/models/{}", self.name);
        wakeline_common::close(session).await
    }
}

/// The trials training uses and those it leaves out, with why.
fn print_trials(used: &[Trial], unused: &[wakeline_trainer::data::dataset::Unused]) {
    println!("| trial | used | samples | messages left out / reason |");
    println!("|---|---|---|---|");
    for t in used {
        let left: Vec<String> = t.skipped.iter().map(|(w, n)| format!("{n} {w}")).collect();
        println!(
            "| {} | yes | {} | {} |",
            t.origin,
            t.pressure.len(),
            if left.is_empty() {
                "-".to_owned()
            } else {
                left.join(", ")
            }
        );
    }
    for u in unused {
        println!("| {} | no | - | {} |", u.origin, u.reason);
    }
    println!("{} used, {} left out", used.len(), unused.len());
}

impl Train {
    fn fit(
        &self,
        trials: &[Trial],
        tc: &TrainConfig,
        what: &str,
    ) -> Result<(wakeline_schema::ModelRecord, RunResult)> {
        let mut ds = Dataset::new(trials, wakeline_model::paper_labels(), self.data.sl)?;
        let mut what = what.to_owned();
        if let Some(dir) = &self.column_trials {
            let columns = load_column_trials(dir)?;
            ds.add_column_trials(&columns, column_settle_s(), self.column_flat)?;
            let n = ds.series.iter().filter(|s| s.column).count();
            let windows = ds
                .windows(tc.stride)
                .iter()
                .filter(|w| ds.series[w.series as usize].column)
                .count();
            tracing::info!(trials = n, windows, "closed-loop column trials train x̂");
            what = format!(
                "{what} and {n} closed-loop column trials{} from {}",
                if self.column_flat { " (flattened)" } else { "" },
                dir.display()
            );
        }
        let what = what.as_str();
        let model_cfg = ModelConfig::reference(
            ds.channels,
            self.data.sl,
            ds.spec.speed_classes_mm_min.len(),
            ds.spec.direction_classes.len(),
        );
        let model_cfg = if self.in_range {
            model_cfg.with_in_range_head()
        } else {
            model_cfg
        };
        let (mut trained, r) = train_and_score(
            &self.name,
            &ds,
            &model_cfg,
            tc,
            &FusionConfig::default(),
            self.checkpoint.get().as_ref(),
            &mut |l| tracing::info!("{}", l.line()),
        )?;
        if tc.split == SplitKind::Trial {
            // The per-pass stage is calibrated on the validation trials (whole trials the
            // network never trained on).
            let val: std::collections::BTreeSet<usize> = trained
                .split
                .val
                .iter()
                .map(|w| w.series as usize)
                .collect();
            let val: Vec<usize> = val.into_iter().collect();
            let reps = passes::replay(
                &trained.model,
                &ds,
                &trained.norm,
                &trained.model_cfg,
                &val,
                PASS_HOP,
            );
            trained.pass = passes::calibrate(&reps, &ds, &trained.pass, PASS_HOP);
            tracing::info!(
                trials = val.len(),
                slope_factor = trained.pass.slope_factor,
                rel_sigma = trained.pass.rel_sigma,
                "per-pass stage calibrated on the validation trials"
            );
        } else {
            tracing::info!("per-pass stage left uncalibrated (needs --split trial)");
        }
        Ok((trained.record(&self.name, &ds.spec, what)?, r))
    }
}
