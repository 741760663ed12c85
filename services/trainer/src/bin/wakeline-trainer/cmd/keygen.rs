//! `keygen`: a signing key for models and trial control.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

/// Make a signing key: the secret at OUT (mode 0600, never overwritten; keep it out of git) and
/// the public key at OUT.pub, for estimators' `--trust`.
#[derive(Args, Debug)]
pub struct Keygen {
    #[arg(long)]
    out: PathBuf,
    /// The key's name in its public file (default: the file's stem).
    #[arg(long)]
    name: Option<String>,
}

impl Keygen {
    pub fn run(self) -> Result<()> {
        let name = match self.name {
            Some(n) => n,
            None => self
                .out
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .context("--out names no file")?,
        };
        let key = wakeline_trust::Signer::generate(&name)?;
        let public = key.write(&self.out)?;
        println!(
            "key {name} ({}): secret {}, public {}",
            wakeline_trust::fingerprint(&key.public_key()),
            self.out.display(),
            public.display()
        );
        Ok(())
    }
}
