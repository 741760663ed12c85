//! wakeline-storage: records every trial to MCAP and serves the index and trial contents over
//! zenoh; lists, inspects, exports and replays stored trials.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use wakeline_common::ZenohArgs;
use wakeline_schema::{PressureSample, RangeSample};
use wakeline_storage::index::{self, TrialEntry};
use wakeline_storage::play;
use wakeline_storage::read::{self, StoredMessage};
use wakeline_storage::service::{self, StorageConfig};

mod replay;

#[derive(Parser, Debug)]
#[command(
    name = "wakeline-storage",
    version,
    about = "Trial recording to MCAP, served over zenoh; list, inspect, export and replay trials"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Record the keyspace into DIR (one MCAP file per trial) and serve it.
    Run {
        /// Storage directory.
        #[arg(long, default_value = "wakeline-data")]
        dir: PathBuf,
        /// Node name in `wakeline/storage/<node>/trials/**`.
        #[arg(long, default_value = "lab")]
        node: String,
        /// Key expressions to record (repeatable; default: sensors, trials, estimates, status).
        #[arg(long = "key")]
        keys: Vec<String>,
        /// Flush interval, s (at most 1).
        #[arg(long, default_value_t = 0.5)]
        flush: f64,
        /// Largest payload recorded, bytes; larger ones are dropped and counted (`oversize`).
        #[arg(long, default_value_t = wakeline_storage::record::DEFAULT_MAX_MESSAGE_BYTES)]
        max_message_bytes: usize,
        /// Close a session file (a robot's traffic outside trials) at this many MB of messages
        /// and begin the next; a trial is always one file.
        #[arg(long)]
        split_size: Option<f64>,
        /// Close a session file once it spans this many seconds and begin the next.
        #[arg(long)]
        split_duration: Option<f64>,
        /// Snapshot mode: hold the last S seconds in memory and write nothing until a query on
        /// wakeline/storage/<node>/snapshot (`wakeline-storage snapshot`) asks.
        #[arg(long)]
        snapshot: Option<f64>,
        /// Snapshot mode's bound on what it holds, MB of payload.
        #[arg(long, default_value_t = 512.0)]
        snapshot_max_mb: f64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Ask a storage node in snapshot mode to write what it holds; prints the directory.
    Snapshot {
        #[arg(long, default_value = "lab")]
        node: String,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// List the trials in DIR, or those a remote storage serves (--remote NODE).
    List {
        #[arg(long, default_value = "wakeline-data")]
        dir: PathBuf,
        /// Ask a running storage node over zenoh instead of reading DIR.
        #[arg(long)]
        remote: Option<String>,
        /// Only this robot.
        #[arg(long)]
        robot: Option<String>,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Channels, encodings, counts and metadata of a trial file.
    Inspect { file: PathBuf },
    /// A trial as CSV (pressure and range, one row per sample, joined on seq; --out a file) or
    /// as a ROS 2 bag (--format rosbag2; --out a new directory: metadata.yaml and MCAP with CDR
    /// messages of the wakeline_msgs types, docs/ros2.md).
    Export {
        file: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "csv")]
        format: ExportFormat,
    },
    /// Import CSV recordings (described by a label specification) as trial files in DIR, one
    /// trial per file: `replay` plays them, the trainer's `--trial` reads them.
    Import {
        /// Label specification (JSON; see examples/leg-kick-labels.json).
        #[arg(long)]
        labels: PathBuf,
        #[arg(long = "csv", required = true, num_args = 1..)]
        files: Vec<PathBuf>,
        /// The robot the trials are of.
        #[arg(long)]
        robot: String,
        #[arg(long, default_value = "wakeline-data")]
        dir: PathBuf,
        /// The distance from the source to the array, mm, if known (a trial's configuration
        /// needs one; for the leg-kick recordings the level is a stand-in).
        #[arg(long, default_value_t = 1.0)]
        y_mm: f32,
        /// Host time of the first row, s since the Unix epoch (default: now).
        #[arg(long)]
        start_unix_s: Option<f64>,
    },
    /// Publish a stored trial onto zenoh at its original timing (or --rate times faster; 0 =
    /// unpaced). While it plays, space pauses and resumes, the right arrow (or n) steps one
    /// message while paused, q stops (keys from the terminal, or bytes on stdin).
    Replay {
        file: PathBuf,
        #[arg(long, default_value_t = 1.0)]
        rate: f64,
        /// Publish under this robot id instead of the recorded one.
        #[arg(long)]
        robot: Option<String>,
        /// Play the window again and again until stopped (each repeat a new sensor epoch).
        #[arg(long = "loop")]
        looping: bool,
        /// Start at this many seconds after the file's first message.
        #[arg(long, default_value_t = 0.0)]
        start: f64,
        /// Stop at this many seconds after the file's first message.
        #[arg(long)]
        end: Option<f64>,
        /// Only messages on these key expressions (e.g. 'wakeline/*/all/**').
        #[arg(long, num_args = 1..)]
        keys: Vec<String>,
        /// Wait for space (or a step) before the first message.
        #[arg(long)]
        start_paused: bool,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum ExportFormat {
    Csv,
    Rosbag2,
}

fn print_entries(entries: &[TrialEntry]) {
    println!(
        "{:<10} {:<34} {:<10} {:>9} {:>9} {:>10}  config",
        "robot", "trial", "status", "messages", "seconds", "bytes"
    );
    for e in entries {
        let secs = e.end_ns.saturating_sub(e.start_ns) as f64 / 1e9;
        let cfg = e
            .config
            .as_ref()
            .map(|c| match &c.source {
                wakeline_schema::TrialSource::Recording { file } => {
                    format!("recording {file}, class index {}", c.speed_mm_min)
                }
                _ => format!(
                    "y {} mm, {} mm/min, {} reps",
                    c.y_mm, c.speed_mm_min, c.repetitions
                ),
            })
            .unwrap_or_default();
        println!(
            "{:<10} {:<34} {:<10} {:>9} {:>9.1} {:>10}  {cfg}",
            e.robot,
            e.name,
            format!("{:?}", e.status).to_lowercase(),
            e.messages,
            secs,
            e.bytes
        );
        if let Some(err) = &e.error {
            println!("           error: {err}");
        }
        if let Some(first) = &e.continues {
            println!("           continues {first} (storage restarted during the trial)");
        }
        if let Some(why) = e
            .metadata
            .get(wakeline_storage::index::META_UNATTRIBUTED)
            .and_then(|m| m.get("reason"))
        {
            println!("           not a trial: {why}");
        }
    }
}

fn read_file(path: &Path) -> Result<Vec<StoredMessage>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    read::messages(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

async fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Run {
            dir,
            node,
            keys,
            flush,
            max_message_bytes,
            split_size,
            split_duration,
            snapshot,
            snapshot_max_mb,
            zenoh,
        } => {
            if !(flush > 0.0 && flush.is_finite()) {
                bail!("--flush must be a positive number of seconds");
            }
            let mut cfg = StorageConfig::new(dir);
            cfg.node = node;
            if !keys.is_empty() {
                cfg.keys = keys;
            }
            cfg.flush_interval = Duration::from_secs_f64(flush.min(1.0));
            if max_message_bytes == 0 {
                bail!("--max-message-bytes must be positive");
            }
            cfg.max_message_bytes = max_message_bytes;
            let positive = |flag: &str, v: f64| -> Result<f64> {
                if !(v.is_finite() && v > 0.0) {
                    bail!("{flag} {v}: must be a positive number");
                }
                Ok(v)
            };
            if let Some(mb) = split_size {
                cfg.split.max_bytes = Some((positive("--split-size", mb)? * 1e6) as u64);
            }
            if let Some(s) = split_duration {
                cfg.split.max_ns = Some((positive("--split-duration", s)? * 1e9) as u64);
            }
            if let Some(s) = snapshot {
                if split_size.is_some() || split_duration.is_some() {
                    bail!("--snapshot writes only when asked: --split-size and --split-duration do not apply");
                }
                cfg.snapshot = Some(wakeline_storage::service::SnapshotConfig {
                    keep: Duration::from_secs_f64(positive("--snapshot", s)?),
                    max_bytes: (positive("--snapshot-max-mb", snapshot_max_mb)? * 1e6) as u64,
                });
            }
            // Local arguments first: a bad node name or directory is named before the network.
            cfg.check()?;
            let session = zenoh.open().await?;
            let shutdown = wakeline_common::Shutdown::on_signal();
            let report = service::run(cfg, &session, shutdown).await?;
            println!("{}", serde_json::to_string(&report.counters)?);
            wakeline_common::close(session).await
        }
        Cmd::Snapshot { node, zenoh } => {
            let key = wakeline_schema::keys::storage_snapshot(&node)?;
            let session = zenoh.open_connected().await?;
            let replies = session
                .get(key.clone())
                .timeout(Duration::from_secs(30))
                .await
                .map_err(|e| anyhow::anyhow!("querying {key}: {e}"))?;
            let mut answered = false;
            let mut result = Ok(());
            while let Ok(r) = replies.recv_async().await {
                answered = true;
                match r.result() {
                    Ok(s) => println!(
                        "snapshot written: {}",
                        String::from_utf8_lossy(&s.payload().to_bytes())
                    ),
                    Err(e) => {
                        result = Err(anyhow::anyhow!(
                            "storage node {node}: {}",
                            String::from_utf8_lossy(&e.payload().to_bytes())
                        ))
                    }
                }
            }
            wakeline_common::close(session).await?;
            if !answered {
                bail!("no storage node {node} in snapshot mode answered on {key}");
            }
            result
        }
        Cmd::List {
            dir,
            remote,
            robot,
            zenoh,
        } => {
            if let Some(r) = &robot {
                wakeline_schema::keys::validate_name("robot id", r)?;
            }
            let entries: Vec<TrialEntry> = match remote {
                None => {
                    if !dir.is_dir() {
                        bail!("storage directory {} does not exist", dir.display());
                    }
                    index::scan(&dir)
                }
                Some(node) => {
                    wakeline_schema::keys::validate_name("storage node", &node)?;
                    let session = zenoh.open().await?;
                    let key = format!("{}/index", wakeline_schema::keys::storage_trials(&node)?);
                    let params = robot
                        .as_ref()
                        .map(|r| format!("robot={r}"))
                        .unwrap_or_default();
                    let replies = session
                        .get(format!("{key}?{params}"))
                        .timeout(Duration::from_secs(5))
                        .await
                        .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
                    let reply = replies
                        .recv_async()
                        .await
                        .map_err(|_| anyhow::anyhow!("no storage node {node:?} answered"))?;
                    let sample = reply.result().map_err(|e| {
                        anyhow::anyhow!("{}", String::from_utf8_lossy(&e.payload().to_bytes()))
                    })?;
                    serde_json::from_slice(&sample.payload().to_bytes())
                        .context("parsing the index")?
                }
            };
            let entries: Vec<TrialEntry> = entries
                .into_iter()
                .filter(|e| robot.as_ref().is_none_or(|r| &e.robot == r))
                .collect();
            print_entries(&entries);
            Ok(())
        }
        Cmd::Import {
            labels,
            files,
            robot,
            dir,
            y_mm,
            start_unix_s,
        } => {
            let robot = wakeline_schema::RobotId::new(&robot)?;
            let lf = wakeline_recordings::LabelFile::read(&labels)?;
            let start_ns = match start_unix_s {
                Some(s) if s.is_finite() && s >= 0.0 && s < 1e10 => (s * 1e9) as u64,
                Some(s) => bail!("--start-unix-s {s} is not a time since 1970 (s)"),
                None => std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64),
            };
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let opts = wakeline_storage::import::ImportOptions {
                robot,
                y_mm,
                start_ns,
            };
            let (entries, done) = wakeline_storage::import::import(&dir, &files, &lf, &opts)?;
            for d in &done {
                println!("{}", wakeline_storage::import::describe(d));
            }
            print_entries(&entries);
            Ok(())
        }
        Cmd::Inspect { file } => {
            let root = file
                .parent()
                .and_then(Path::parent)
                .unwrap_or(Path::new("."));
            let e = index::read_entry(root, &file);
            print_entries(std::slice::from_ref(&e));
            println!("\nchannels:");
            for c in &e.channels {
                println!(
                    "  {:<36} {:<14} {:<26} {:>8} messages",
                    c.topic, c.message_encoding, c.schema, c.messages
                );
            }
            println!("\nmetadata:");
            for (name, m) in &e.metadata {
                println!("  {name}: {}", serde_json::to_string(m)?);
            }
            if e.status == index::FileStatus::Corrupt {
                bail!("{} is corrupt", file.display());
            }
            Ok(())
        }
        Cmd::Export {
            file,
            out,
            format: ExportFormat::Rosbag2,
        } => {
            let msgs = read_file(&file)?;
            let r = wakeline_storage::rosbag2::export(&msgs, &out)
                .with_context(|| format!("exporting {}", file.display()))?;
            println!(
                "wrote {} (rosbag2, mcap storage, cdr): {} messages on {} topics",
                r.dir.display(),
                r.messages,
                r.topics.len()
            );
            for (topic, (ty, n)) in &r.topics {
                println!("  {topic:<40} {ty:<36} {n:>8}");
            }
            if r.skipped > 0 {
                println!(
                    "{} payloads with no wakeline_msgs type (kept raw or refused by the recorder) are not in the bag",
                    r.skipped
                );
            }
            Ok(())
        }
        Cmd::Export {
            file,
            out,
            format: ExportFormat::Csv,
        } => {
            let msgs = read_file(&file)?;
            let mut ranges: BTreeMap<(u32, u64), RangeSample> = BTreeMap::new();
            // Data messages that do not parse mean a damaged file: an error naming the first.
            let unreadable = |m: &wakeline_storage::read::StoredMessage| {
                anyhow::anyhow!(
                    "{}: a {} message on {} (log time {} ns) does not parse: the file is damaged",
                    file.display(),
                    m.ty.as_deref().unwrap_or("?"),
                    m.topic,
                    m.log_time
                )
            };
            for m in msgs
                .iter()
                .filter(|m| m.ty.as_deref() == Some("RangeSample"))
            {
                let r = m.typed::<RangeSample>().ok_or_else(|| unreadable(m))?;
                ranges.insert((r.epoch, r.seq), r);
            }
            let rejected = msgs.iter().filter(|m| m.is_rejected()).count();
            let mut w = std::io::BufWriter::new(
                std::fs::File::create(&out)
                    .with_context(|| format!("creating {}", out.display()))?,
            );
            let mut header = false;
            let mut rows = 0u64;
            for m in msgs
                .iter()
                .filter(|m| m.ty.as_deref() == Some("PressureSample"))
            {
                let p = m.typed::<PressureSample>().ok_or_else(|| unreadable(m))?;
                if !header {
                    write!(w, "robot_key,epoch,seq,device_time_us,host_time_ns")?;
                    for i in 0..p.sensors.len() {
                        write!(
                            w,
                            ",d1_{i},d2_{i},temp_centi_c_{i},pressure_pa_{i},debiased_pa_{i},fault_{i}"
                        )?;
                    }
                    writeln!(w, ",laser_adc,range_mm,x_mm,baseline_ready")?;
                    header = true;
                }
                write!(
                    w,
                    "{},{},{},{},{}",
                    m.topic, p.epoch, p.seq, p.device_time_us, p.host_time_ns
                )?;
                for s in &p.sensors {
                    write!(
                        w,
                        ",{},{},{},{},{},{}",
                        s.d1, s.d2, s.temp_centi_c, s.pressure_pa, s.debiased_pa, s.fault
                    )?;
                }
                match ranges.get(&(p.epoch, p.seq)) {
                    Some(r) => write!(w, ",{},{},{}", r.adc, r.range_mm, r.x_mm)?,
                    None => write!(w, ",,,")?,
                }
                writeln!(w, ",{}", p.baseline_ready)?;
                rows += 1;
            }
            w.flush()?;
            println!("wrote {} ({rows} rows)", out.display());
            if rejected > 0 {
                println!(
                    "{rejected} payloads the recorder had refused (the file's rejected channels) are not exported"
                );
            }
            Ok(())
        }
        Cmd::Replay {
            file,
            rate,
            robot,
            looping,
            start,
            end,
            keys,
            start_paused,
            zenoh,
        } => {
            let robot = robot
                .map(|r| wakeline_schema::RobotId::new(&r))
                .transpose()?;
            let opts = play::PlayOptions {
                rate,
                start_s: start,
                end_s: end,
                keys,
                robot: robot.map(|r| r.as_str().to_owned()),
            };
            let msgs = read_file(&file)?;
            let slots = play::schedule(&msgs, &opts).with_context(|| file.display().to_string())?;
            let session = zenoh.open_connected().await?;
            let r = replay::run(&session, &msgs, &slots, &opts, looping, start_paused).await;
            wakeline_common::close(session).await?;
            r
        }
    }
}

fn main() {
    wakeline_common::run_main("wakeline-storage", run(Cli::parse()));
}
