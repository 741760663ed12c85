//! The lab router: zenoh in router mode with the repository's config (TLS only, mutual TLS,
//! one user per robot and per service, ACLs by role), and `lab`, the offline generator of the
//! CA, certificates, users and configs it runs with.

pub mod lab;

use std::path::Path;

use anyhow::{Context, Result};

/// Opens the router described by `config` (a zenoh json5 file, mode router). What it enforces
/// is the file's: nothing is added or relaxed here.
pub async fn open(config: &Path) -> Result<zenoh::Session> {
    let cfg = zenoh::Config::from_file(config)
        .map_err(|e| anyhow::anyhow!("router config {}: {e}", config.display()))?;
    let mode = cfg.get_json("mode").unwrap_or_default();
    if mode.trim_matches('"') != "router" {
        anyhow::bail!(
            "router config {}: mode is {mode}, not \"router\"",
            config.display()
        );
    }
    zenoh::open(cfg)
        .await
        .map_err(|e| anyhow::anyhow!("starting the router: {e}"))
        .context("check the listen endpoints, certificates and users file the config names")
}
