//! wakeline-router: the lab's zenoh router, and the generator of what it runs with.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use wakeline_router::lab::{self, LabSpec};
use wakeline_schema::RobotId;

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-router",
    version,
    about = "The lab's zenoh router (TLS only, users, ACLs by role), and `lab`: its CA, certificates, users and configs, made offline"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the router with a config made by `lab` (or any zenoh router config) until Ctrl-C or
    /// SIGTERM.
    Run {
        #[arg(long, default_value = "/etc/wakeline/router.json5")]
        config: PathBuf,
    },
    /// Make the lab's CA, the router's and every identity's certificate, users with random
    /// passwords, the router's config with its ACLs and a client config per identity.
    Lab {
        /// Directory to write into (it must not hold a CA already).
        #[arg(long)]
        out: PathBuf,
        /// A robot's id (repeatable): identities robot-<id> and estimator-<id>.
        #[arg(long = "robot", required = true)]
        robots: Vec<String>,
        /// A name the router is reached by (repeatable; the first is what clients connect to).
        #[arg(long = "host", default_values = ["localhost", "127.0.0.1"])]
        hosts: Vec<String>,
        #[arg(long, default_value_t = 7448)]
        port: u16,
        /// Where the files will live on the hosts (paths written into the configs); default:
        /// --out.
        #[arg(long)]
        install_dir: Option<PathBuf>,
        /// How long the router's and clients' certificates are valid, days (the CA: ten years).
        #[arg(long, default_value_t = lab::DEFAULT_DAYS)]
        days: u32,
    },
    /// Take an identity out of a lab made by `lab`: its user and ACL subject go, so its
    /// certificate and password open nothing once the router restarts. Run where the lab's
    /// files are made, then copy users.txt and router.json5 to the router host.
    Revoke {
        /// The lab's directory (`lab --out`).
        #[arg(long)]
        dir: PathBuf,
        /// The identity, e.g. robot-r1.
        #[arg(long)]
        identity: String,
    },
}

fn main() {
    wakeline_common::run_main("wakeline-router", async {
        match Cli::parse().cmd {
            Cmd::Run { config } => {
                let session = wakeline_router::open(&config).await?;
                tracing::info!(config = %config.display(), zid = %session.zid(), "router running");
                wakeline_common::shutdown_signal().await;
                tracing::info!("router stopping");
                wakeline_common::close(session).await
            }
            Cmd::Lab {
                out,
                robots,
                hosts,
                port,
                install_dir,
                days,
            } => {
                if days == 0 {
                    anyhow::bail!("--days must be at least 1");
                }
                let robots = robots
                    .iter()
                    .map(|r| RobotId::new(r))
                    .collect::<Result<Vec<_>, _>>()
                    .context("--robot")?;
                let spec = LabSpec {
                    robots,
                    hosts,
                    port,
                    install_dir,
                    days,
                };
                let files = lab::generate(&spec, &out)?;
                println!(
                    "lab CA, router certificate and {} identities under {}",
                    files.identities.len(),
                    out.display()
                );
                println!(
                    "  router: wakeline-router run --config {}",
                    files.router_config.display()
                );
                for who in &files.identities {
                    println!(
                        "  {:<16} --config {}",
                        who.user,
                        files.client_config(&who.user).display()
                    );
                }
                println!("  signing keys: offline/trainer.key (wakeline-trainer --sign), offline/controller.key (wakeline trial --sign); keys/*.pub are what --trust takes");
                println!(
                    "  certificates valid for {days} days, the CA for {} days",
                    lab::CA_DAYS
                );
                println!("keep offline/ (the CA key, the signing keys) off every networked host; users.txt, clients/*.json5 and tls/*-key.pem are secrets (mode 0600)");
                Ok(())
            }
            Cmd::Revoke { dir, identity } => {
                lab::revoke(&dir, &identity)?;
                println!("{identity} revoked in {}: copy users.txt and router.json5 to the router host and restart it", dir.display());
                Ok(())
            }
        }
    });
}
