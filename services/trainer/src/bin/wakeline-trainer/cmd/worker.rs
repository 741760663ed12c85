//! `worker`: a training farm's worker. It announces itself on
//! `wakeline/farm/<pool>/worker/<node>/<jobs>` and runs the jobs a coordinator (`weights --pool`)
//! sends to `wakeline/farm/<pool>/job/<node>`, each in a child process of this binary.

use anyhow::{bail, Context, Result};
use clap::Args;
use wakeline_common::ZenohArgs;
use wakeline_trainer::farm::{self, WorkerConfig};

/// Run training jobs sent by a coordinator on the farm (`weights --pool NAME`).
#[derive(Args, Debug)]
pub struct Worker {
    /// The farm's name.
    #[arg(long)]
    pool: String,
    /// This worker's name in the farm (default: the host's name and this process's id).
    #[arg(long)]
    node: Option<String>,
    /// Jobs run at once (one core each).
    #[arg(long, default_value_t = 1)]
    jobs: u32,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// A name of `[a-z0-9_-]` from the host's name and this process's id.
fn default_node() -> String {
    let host = std::fs::read_to_string("/etc/hostname").unwrap_or_default();
    let host: String = host
        .trim()
        .to_ascii_lowercase()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '-'
            }
        })
        .take(40)
        .collect();
    let host = if host.is_empty() {
        "worker".into()
    } else {
        host
    };
    format!("{host}-{}", std::process::id())
}

impl Worker {
    pub async fn run(self) -> Result<()> {
        let node = self.node.unwrap_or_else(default_node);
        if !(1..=wakeline_schema::keys::MAX_SLOTS).contains(&self.jobs) {
            bail!("--jobs must be 1 to {}", wakeline_schema::keys::MAX_SLOTS);
        }
        wakeline_schema::keys::farm_worker(&self.pool, &node, self.jobs)
            .context("--pool / --node")?;
        let exe = std::env::current_exe().context("locating wakeline-trainer")?;
        let session = self.zenoh.open().await?;
        let shutdown = wakeline_common::Shutdown::on_signal();
        let cfg = WorkerConfig {
            farm: self.pool,
            node,
            slots: self.jobs,
            exe,
        };
        let c = farm::serve(cfg, &session, shutdown).await?;
        tracing::info!(?c, "worker stopped");
        wakeline_common::close(session).await
    }
}
