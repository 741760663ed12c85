//! `wakeline-formation`: closed-loop lateral control of a formation's followers from their
//! estimates, and the formation's state.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use wakeline_common::ZenohArgs;
use wakeline_formation::{ControlConfig, Formation, FormationConfig};
use wakeline_schema::RobotId;

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-formation",
    version,
    about = "Formation control: followers keep behind the robot ahead from their wake estimates"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the formation: estimates in, lateral commands and the formation's state out.
    Run(RunArgs),
    /// Check a spec file and print the formation it describes.
    Check {
        /// Formation spec (JSON or JSON5: {name, links: [{follower, leader, y_mm}]}).
        spec: PathBuf,
    },
    /// Print the default control configuration as JSON (edit and pass back with --control).
    Defaults,
}

#[derive(clap::Args, Debug)]
struct RunArgs {
    /// Formation spec file (JSON or JSON5).
    #[arg(long, conflicts_with = "column")]
    spec: Option<PathBuf>,
    /// A column instead of a spec file: robots head first, comma-separated.
    #[arg(long, value_delimiter = ',')]
    column: Vec<String>,
    /// The column's name (with --column).
    #[arg(long, default_value = "column")]
    name: String,
    /// The column's distance per link, mm (with --column).
    #[arg(long, default_value_t = 250.0)]
    y: f32,
    /// Control configuration (JSON; see `defaults`).
    #[arg(long)]
    control: Option<PathBuf>,
    /// Watch only: publish the state, send no command (open loop).
    #[arg(long)]
    observe: bool,
    /// Accept a new spec published on wakeline/formation/<name>/spec.
    #[arg(long)]
    follow_spec_key: bool,
    /// At exit, write the counters and latencies here (JSON: per follower, sample to estimate
    /// and sample to command, ms).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Fault injection for testbed runs: take each estimate of ROBOT MS late (`f2=300`),
    /// as over a slow link. Repeatable.
    #[arg(long = "delay-estimates", value_parser = parse_delay)]
    delay_estimates: Vec<(String, std::time::Duration)>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// `ROBOT=MS`, MS in 0–5000.
fn parse_delay(s: &str) -> Result<(String, std::time::Duration), String> {
    let (r, ms) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?}: expected ROBOT=MS"))?;
    let r = wakeline_schema::RobotId::new(r).map_err(|e| e.to_string())?;
    let ms: u64 = ms
        .parse()
        .ok()
        .filter(|m| *m <= 5000)
        .ok_or_else(|| format!("{ms:?}: milliseconds 0-5000"))?;
    Ok((r.to_string(), std::time::Duration::from_millis(ms)))
}

async fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Defaults => {
            println!(
                "{}",
                serde_json::to_string_pretty(&ControlConfig::default())?
            );
            Ok(())
        }
        Cmd::Check { spec } => {
            let f = Formation::read(&spec)?;
            println!("formation {}: {} links", f.spec.name, f.links().len());
            for r in f.robots() {
                let chain = f.chain(&r)?;
                match chain.first() {
                    Some(l) => println!(
                        "  {r} follows {} at y = {} mm ({} from the head)",
                        l.leader,
                        l.y_mm,
                        chain.len()
                    ),
                    None => println!("  {r}: head"),
                }
            }
            Ok(())
        }
        Cmd::Run(a) => {
            let formation = match (&a.spec, a.column.is_empty()) {
                (Some(p), _) => Formation::read(p)?,
                (None, false) => {
                    let robots = a
                        .column
                        .iter()
                        .map(|r| RobotId::new(r))
                        .collect::<Result<Vec<_>, _>>()?;
                    Formation::column(&a.name, &robots, a.y)?
                }
                (None, true) => bail!("give --spec FILE or --column ROBOT,ROBOT,..."),
            };
            let control: ControlConfig = match &a.control {
                Some(p) => serde_json::from_str(
                    &std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?,
                )
                .with_context(|| format!("parsing {}", p.display()))?,
                None => ControlConfig::default(),
            };
            control.validate().map_err(anyhow::Error::msg)?;
            let session = a.zenoh.open().await?;
            let report = wakeline_formation::run(
                FormationConfig {
                    formation,
                    control,
                    closed_loop: !a.observe,
                    follow_spec_key: a.follow_spec_key,
                    delay_estimates: a.delay_estimates.iter().cloned().collect(),
                },
                &session,
                wakeline_common::Shutdown::on_signal(),
            )
            .await?;
            let counters: Vec<String> = report
                .counters
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            println!("formation stopped: {}", counters.join(", "));
            if let Some(p) = &a.report {
                let json = serde_json::json!({
                    "counters": report.counters,
                    "sample_to_estimate_ms": report.sample_to_estimate_ms,
                    "sample_to_command_ms": report.sample_to_command_ms,
                });
                std::fs::write(p, serde_json::to_string(&json)?)
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            wakeline_common::close(session).await
        }
    }
}

fn main() {
    wakeline_common::run_main("wakeline-formation", run(Cli::parse()));
}

#[cfg(test)]
mod tests {
    use super::parse_delay;

    #[test]
    fn a_delay_names_a_robot_and_milliseconds_within_bounds() {
        assert_eq!(
            parse_delay("f2=300").expect("valid"),
            ("f2".to_string(), std::time::Duration::from_millis(300))
        );
        for bad in ["f2", "f2=", "f2=-1", "f2=5001", "f2=1e3", "=300", "a/b=300"] {
            assert!(parse_delay(bad).is_err(), "{bad:?} accepted");
        }
    }
}
