//! `sign`: a model file signed with a secret key.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use wakeline_model::modelfile;

use super::common::seal;

/// Sign a model file with a secret key (its id is verified first).
#[derive(Args, Debug)]
pub struct Sign {
    #[arg(long)]
    model: PathBuf,
    #[arg(long)]
    key: PathBuf,
    /// Where to write the signed model (default: over the input).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl Sign {
    pub fn run(self) -> Result<()> {
        let signer = wakeline_trust::Signer::read(&self.key).context("--key")?;
        let mut rec = modelfile::record_at(Some(&self.model))
            .with_context(|| format!("model {}", self.model.display()))?;
        seal(&mut rec, Some(&signer))?;
        let out = self.out.unwrap_or(self.model);
        modelfile::write(&out, &rec)?;
        println!("→ {}", out.display());
        Ok(())
    }
}
