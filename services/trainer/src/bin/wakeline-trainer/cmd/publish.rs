//! `publish`: a model file onto `wakeline/models/<name>`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use wakeline_model::modelfile;

use super::common::{read_signer, seal};

/// Publish a model file on wakeline/models/<name> (signing it first with --sign).
#[derive(Args, Debug)]
pub struct Publish {
    #[arg(long)]
    model: PathBuf,
    #[arg(long)]
    sign: Option<PathBuf>,
    #[command(flatten)]
    zenoh: wakeline_common::ZenohArgs,
}

impl Publish {
    pub async fn run(self) -> Result<()> {
        let signer = read_signer(self.sign.as_deref())?;
        let model = &self.model;
        let mut rec = modelfile::record_at(Some(model))
            .with_context(|| format!("model {}", model.display()))?;
        // Signing checks the id first; an unsigned record is checked here.
        match &signer {
            Some(_) => seal(&mut rec, signer.as_ref())?,
            None => {
                modelfile::verify_id(&rec).with_context(|| format!("model {}", model.display()))?
            }
        }
        let session = self.zenoh.open_connected().await?;
        wakeline_trainer::remote::publish_model(&session, &rec).await?;
        println!(
            "published {} on wakeline/models/{}",
            rec.header.model_id, rec.header.name
        );
        wakeline_common::close(session).await
    }
}
