//! `--pool NAME` of the commands that send trainings to a training farm (`table1`, `baselines`,
//! `seqlen`, `weights`): the farm's session and the full trainings sent to it.

use std::path::Path;

use anyhow::{bail, Context, Result};
use wakeline_common::ZenohArgs;
use wakeline_trainer::farm::Farm;
use wakeline_trainer::score::full::{FullOutcome, FullSpec};
use zenoh::Wait;

#[derive(clap::Args, Debug, Clone)]
pub struct PoolArgs {
    /// Send the trainings to the workers of training farm NAME (`wakeline-trainer worker --pool
    /// NAME`) instead of training here; results are kept by job hash under OUT/jobs, and are
    /// the ones a run without the farm gives (on the same build and CPU features).
    #[arg(long)]
    pub pool: Option<String>,
    /// Threads each full training runs on as a farm job (default: this process's, so the
    /// results equal a run without the farm on this host; a result depends on its thread count).
    #[arg(long, requires = "pool", value_parser = clap::value_parser!(u32).range(1..=256))]
    pub job_threads: Option<u32>,
    /// Zenoh session of the farm's coordinator (with --pool).
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Runs `f` on a thread of its own, outside the async runtime (zenoh's blocking calls).
pub fn off_runtime<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    std::thread::scope(|s| match s.spawn(f).join() {
        Ok(v) => v,
        Err(p) => std::panic::resume_unwind(p),
    })
}

impl PoolArgs {
    /// The threads a full training of this run trains on.
    pub fn threads(&self) -> u32 {
        self.job_threads
            .unwrap_or_else(|| rayon::current_num_threads().min(256) as u32)
    }

    /// The coordinator's session on the farm, with --pool.
    pub fn coordinator(&self) -> Result<Option<Coordinator>> {
        let Some(name) = &self.pool else {
            return Ok(None);
        };
        wakeline_schema::keys::farm_workers(name).context("--pool")?;
        let c = self.zenoh.config()?;
        let session = off_runtime(|| zenoh::open(c).wait())
            .map_err(|e| anyhow::anyhow!("opening zenoh session: {e}"))?;
        tracing::info!(farm = %name, "sending the trainings to the farm");
        Ok(Some(Coordinator {
            name: name.clone(),
            session,
        }))
    }

    /// With --pool, trains `specs` on the farm (see [`Coordinator::train`]); without, nothing
    /// (the command trains as it goes).
    pub fn train(&self, out: &Path, specs: &[FullSpec], keep: &mut Keep<'_>) -> Result<()> {
        if specs.is_empty() {
            return Ok(());
        }
        let Some(c) = self.coordinator()? else {
            return Ok(());
        };
        let r = c.train(out, specs, keep);
        c.close();
        r
    }
}

/// What a command does with a training's outcome: writes it where it writes its own.
pub type Keep<'a> = dyn FnMut(&FullSpec, FullOutcome) -> Result<()> + Send + 'a;

/// A coordinator on farm `name`.
pub struct Coordinator {
    pub name: String,
    pub session: zenoh::Session,
}

impl Coordinator {
    /// Trains `specs` on the farm, each outcome to `keep` as it comes (the command then finds
    /// every run finished). An error when a job failed: a run on the farm never trains here
    /// instead.
    pub fn train(&self, out: &Path, specs: &[FullSpec], keep: &mut Keep<'_>) -> Result<()> {
        if specs.is_empty() {
            return Ok(());
        }
        for s in specs {
            s.validate()
                .map_err(|e| anyhow::anyhow!("{} cannot be a farm job: {e}", s.label))?;
        }
        let mut farm =
            off_runtime(|| Farm::join(self.session.clone(), &self.name, out.join("jobs")))?;
        let mut failed_keep: Option<anyhow::Error> = None;
        let missing = off_runtime(|| {
            farm.train(specs, &mut |spec, o| {
                if let Err(e) = keep(spec, o) {
                    tracing::error!(error = %e, label = %spec.label, "cannot keep a training");
                    failed_keep.get_or_insert(e);
                }
            })
        });
        println!(
            "farm {}: {} full trainings, {} run by workers for this run, {} sent again after their worker left",
            self.name,
            specs.len(),
            farm.trained,
            farm.resent
        );
        if let Some(e) = failed_keep {
            return Err(e);
        }
        if missing > 0 {
            bail!("{missing} of {} trainings failed on the farm", specs.len());
        }
        Ok(())
    }

    pub fn close(self) {
        let _ = off_runtime(|| self.session.close().wait());
    }
}
