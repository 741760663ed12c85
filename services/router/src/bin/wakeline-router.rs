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
            } => {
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
                println!("  signing keys: keys/trainer.key (wakeline-trainer --sign), keys/controller.key (wakeline trial --sign); their .pub files are what --trust takes");
                println!("keep tls/ca-key.pem offline; users.txt, clients/*.json5, tls/*-key.pem and keys/*.key are secrets (mode 0600)");
                Ok(())
            }
        }
    });
}
