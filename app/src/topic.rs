//! `wakeline topic list | echo | hz | info`: what `ros2 topic` gives a ROS lab, on the wakeline
//! keyspace. Keys are found from traffic and liveliness; payloads are decoded by the type the
//! keyspace says the key carries (`wakeline_schema::topology`), and a sample whose encoding is not
//! that type is shown as refused, never decoded as something else.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use wakeline_common::ZenohArgs;
use wakeline_schema::json::key_to_json;
use wakeline_schema::keys::EVERYTHING;
use wakeline_schema::topology::{self, Access, Payload};

#[derive(Args, Debug)]
pub struct TopicArgs {
    #[command(subcommand)]
    cmd: TopicCmd,
}

#[derive(Subcommand, Debug)]
enum TopicCmd {
    /// The keys live now (samples seen and liveliness tokens held), with type, rate and count.
    List {
        /// Key expression to look under.
        #[arg(default_value = EVERYTHING)]
        expr: String,
        /// How long to listen before printing, s.
        #[arg(long = "for", default_value_t = 2.0)]
        listen_s: f64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Every sample on the keys, decoded by the type the keyspace gives the key.
    Echo {
        expr: String,
        /// One JSON object per line: {"key", "type", "received_unix_ns", "message"}.
        #[arg(long)]
        json: bool,
        /// Stop after this many samples.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// Rates per key over a sliding window: mean, min/max/std of the intervals.
    Hz {
        expr: String,
        /// Intervals kept per key (ros2 topic hz's --window).
        #[arg(long, default_value_t = 500)]
        window: usize,
        /// Print every this many seconds.
        #[arg(long, default_value_t = 1.0)]
        every: f64,
        /// Stop after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
    /// What a key is (keyspace entry, type, which roles publish it) and who is on it now.
    Info {
        key: String,
        /// How long to listen, s.
        #[arg(long = "for", default_value_t = 2.0)]
        listen_s: f64,
        #[command(flatten)]
        zenoh: ZenohArgs,
    },
}

/// Arrivals on one key.
#[derive(Debug, Default)]
struct KeyStats {
    count: u64,
    bytes: u64,
    refused: u64,
    encodings: BTreeSet<String>,
    /// Arrival times, the newest last, at most `window + 1`.
    times: VecDeque<Instant>,
    /// zenoh ids that stamped or sourced the samples, when the samples say.
    sources: BTreeSet<String>,
}

impl KeyStats {
    fn arrive(&mut self, now: Instant, window: usize) {
        self.count += 1;
        self.times.push_back(now);
        while self.times.len() > window + 1 {
            self.times.pop_front();
        }
    }

    /// (mean rate Hz, min, max, std of the intervals in s, intervals) over the window.
    fn rate(&self) -> Option<(f64, f64, f64, f64, usize)> {
        if self.times.len() < 2 {
            return None;
        }
        let dts: Vec<f64> = self
            .times
            .iter()
            .zip(self.times.iter().skip(1))
            .map(|(a, b)| b.duration_since(*a).as_secs_f64())
            .collect();
        let n = dts.len() as f64;
        let mean = dts.iter().sum::<f64>() / n;
        if mean <= 0.0 {
            return None;
        }
        let var = dts.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n;
        let min = dts.iter().copied().fold(f64::INFINITY, f64::min);
        let max = dts.iter().copied().fold(0.0, f64::max);
        Some((1.0 / mean, min, max, var.sqrt(), dts.len()))
    }
}

type Table = Arc<Mutex<BTreeMap<String, KeyStats>>>;

/// Lines `echo` holds for a slow terminal.
const ECHO_QUEUE: usize = 10_000;

/// What the keyspace says a concrete key carries: its type name, or why it carries none.
fn expected_type(key: &str) -> Result<&'static str, &'static str> {
    match topology::key_of(key).map(|k| k.payload) {
        Some(Payload::Message { name, .. }) => Ok(name),
        Some(Payload::Liveliness) => Err("liveliness"),
        Some(Payload::Replies(_)) => Err("replies"),
        Some(Payload::Any) | None => Err("outside the keyspace"),
    }
}

/// Decodes one sample as its key's type: the JSON, or why it was refused.
fn decode(
    key: &str,
    encoding: &str,
    payload: &[u8],
) -> Result<(&'static str, serde_json::Value), String> {
    key_to_json(key, encoding, payload).map_err(|e| e.to_string())
}

fn source_of(s: &zenoh::sample::Sample) -> Option<String> {
    if let Some(i) = s.source_info() {
        return Some(i.source_id().zid().to_string());
    }
    s.timestamp().map(|t| t.get_id().to_string())
}

async fn listen(
    session: &zenoh::Session,
    expr: &str,
    window: usize,
) -> Result<(Table, zenoh::pubsub::Subscriber<()>)> {
    let table: Table = Arc::default();
    let t = table.clone();
    let sub = session
        .declare_subscriber(expr.to_owned())
        .callback(move |s| {
            let key = s.key_expr().as_str().to_owned();
            let encoding = s.encoding().to_string();
            let payload = s.payload().to_bytes();
            let ok = decode(&key, &encoding, &payload).is_ok();
            let source = source_of(&s);
            if let Ok(mut t) = t.lock() {
                let st = t.entry(key).or_default();
                st.arrive(Instant::now(), window);
                st.bytes += payload.len() as u64;
                st.refused += u64::from(!ok);
                st.encodings.insert(encoding);
                st.sources.extend(source);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {expr}: {e}"))?;
    Ok((table, sub))
}

/// Liveliness tokens alive under `expr` now.
async fn tokens(session: &zenoh::Session, expr: &str) -> Result<BTreeSet<String>> {
    let replies = session
        .liveliness()
        .get(expr.to_owned())
        .timeout(Duration::from_millis(800))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness query on {expr}: {e}"))?;
    let mut out = BTreeSet::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            out.insert(s.key_expr().as_str().to_owned());
        }
    }
    Ok(out)
}

fn secs(s: f64, flag: &str) -> Result<Duration> {
    if !(s.is_finite() && s > 0.0 && s < 1e7) {
        bail!("{flag} {s}: must be a positive number of seconds");
    }
    Ok(Duration::from_secs_f64(s))
}

fn check_expr(expr: &str) -> Result<()> {
    zenoh::key_expr::KeyExpr::try_from(expr.to_owned())
        .map(|_| ())
        .map_err(|e| anyhow::anyhow!("{expr:?} is not a key expression: {e}"))
}

pub async fn run(a: TopicArgs) -> Result<()> {
    let zenoh = match &a.cmd {
        TopicCmd::List { expr, zenoh, .. }
        | TopicCmd::Echo { expr, zenoh, .. }
        | TopicCmd::Hz { expr, zenoh, .. } => {
            check_expr(expr)?;
            zenoh.clone()
        }
        TopicCmd::Info { key, zenoh, .. } => {
            check_expr(key)?;
            if !topology::is_concrete(key) {
                bail!("info takes one key, not a pattern ({key}); `topic list` finds the keys");
            }
            zenoh.clone()
        }
    };
    let session = zenoh.open().await?;
    let r = match a.cmd {
        TopicCmd::List { expr, listen_s, .. } => {
            list(&session, &expr, secs(listen_s, "--for")?).await
        }
        TopicCmd::Echo {
            expr,
            json,
            count,
            duration,
            ..
        } => {
            echo(
                &session,
                &expr,
                json,
                count,
                duration.map(|d| secs(d, "--duration")).transpose()?,
            )
            .await
        }
        TopicCmd::Hz {
            expr,
            window,
            every,
            duration,
            ..
        } => {
            if window < 2 {
                bail!("--window {window}: at least 2 intervals");
            }
            hz(
                &session,
                &expr,
                window,
                secs(every, "--every")?,
                duration.map(|d| secs(d, "--duration")).transpose()?,
            )
            .await
        }
        TopicCmd::Info { key, listen_s, .. } => {
            info(&session, &key, secs(listen_s, "--for")?).await
        }
    };
    wakeline_common::close(session).await?;
    r
}

fn type_column(key: &str) -> String {
    match expected_type(key) {
        Ok(t) => t.to_owned(),
        Err(why) => format!("({why})"),
    }
}

async fn list(session: &zenoh::Session, expr: &str, listen_for: Duration) -> Result<()> {
    let (table, sub) = listen(session, expr, 1000).await?;
    // Asked at the end of the window: a session just opened may not reach its peers yet.
    tokio::time::sleep(listen_for.saturating_sub(Duration::from_millis(800))).await;
    let live = tokens(session, expr).await?;
    drop(sub);
    let t = table.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
    println!(
        "{:<44} {:<16} {:>8} {:>7} {:>8}",
        "KEY", "TYPE", "RATE Hz", "SAMPLES", "REFUSED"
    );
    for (key, st) in t.iter() {
        let rate = st.rate().map_or("-".to_owned(), |r| format!("{:.1}", r.0));
        println!(
            "{key:<44} {:<16} {rate:>8} {:>7} {:>8}",
            type_column(key),
            st.count,
            st.refused
        );
    }
    for key in live.iter().filter(|k| !t.contains_key(*k)) {
        println!(
            "{key:<44} {:<16} {:>8} {:>7} {:>8}",
            "liveliness", "-", "-", "-"
        );
    }
    if t.is_empty() && live.is_empty() {
        println!(
            "(nothing under {expr} in {:.1} s)",
            listen_for.as_secs_f64()
        );
    }
    Ok(())
}

async fn echo(
    session: &zenoh::Session,
    expr: &str,
    json: bool,
    count: Option<u64>,
    duration: Option<Duration>,
) -> Result<()> {
    // Bounded: a terminal slower than the key drops lines (counted), it does not grow memory.
    let (tx, mut rx) = tokio::sync::mpsc::channel(ECHO_QUEUE);
    let dropped = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let d = dropped.clone();
    let _sub = session
        .declare_subscriber(expr.to_owned())
        .callback(move |s| {
            let key = s.key_expr().as_str().to_owned();
            let line = match decode(&key, &s.encoding().to_string(), &s.payload().to_bytes()) {
                Ok((ty, v)) if json => serde_json::json!({
                    "key": key, "type": ty,
                    "received_unix_ns": wakeline_common::unix_ns(), "message": v,
                })
                .to_string(),
                Ok((ty, v)) => format!("{key} [{ty}] {v}"),
                Err(why) if json => serde_json::json!({
                    "key": key, "received_unix_ns": wakeline_common::unix_ns(), "refused": why,
                })
                .to_string(),
                Err(why) => format!("{key} REFUSED: {why}"),
            };
            if tx.try_send(line).is_err() {
                d.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {expr}: {e}"))?;
    let deadline = duration.map(|d| tokio::time::Instant::now() + d);
    let stop = wakeline_common::shutdown_signal();
    tokio::pin!(stop);
    let mut n = 0u64;
    loop {
        let until = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = &mut stop => break,
            _ = until => break,
            line = rx.recv() => {
                let Some(line) = line else { break };
                println!("{line}");
                n += 1;
                if count.is_some_and(|c| n >= c) { break; }
            }
        }
    }
    let lost = dropped.load(std::sync::atomic::Ordering::Relaxed);
    if lost > 0 {
        eprintln!("topic echo: {lost} sample(s) not shown: the output fell behind");
    }
    Ok(())
}

fn hz_line(key: &str, st: &KeyStats) -> String {
    match st.rate() {
        Some((hz, min, max, std, n)) => format!(
            "{key}: average rate {hz:.3} Hz  min {min:.4} s  max {max:.4} s  std dev {std:.5} s  window {n}{}",
            if st.refused > 0 {
                format!("  ({} refused)", st.refused)
            } else {
                String::new()
            }
        ),
        None => format!("{key}: {} sample(s), no rate yet", st.count),
    }
}

async fn hz(
    session: &zenoh::Session,
    expr: &str,
    window: usize,
    every: Duration,
    duration: Option<Duration>,
) -> Result<()> {
    let (table, _sub) = listen(session, expr, window).await?;
    let start = tokio::time::Instant::now();
    let stop = wakeline_common::shutdown_signal();
    tokio::pin!(stop);
    let mut tick = tokio::time::interval_at(start + every, every);
    loop {
        tokio::select! {
            _ = &mut stop => break,
            _ = tick.tick() => {
                {
                    let t = table.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
                    if t.is_empty() {
                        println!("no samples on {expr} yet");
                    }
                    for (k, st) in t.iter() {
                        println!("{}", hz_line(k, st));
                    }
                }
                if duration.is_some_and(|d| start.elapsed() >= d) { break; }
            }
        }
    }
    Ok(())
}

async fn info(session: &zenoh::Session, key: &str, listen_for: Duration) -> Result<()> {
    let Some(entry) = topology::key_of(key) else {
        bail!("{key} is not a key of the wakeline keyspace (README, 'Keyspace')");
    };
    println!("key:      {key}");
    println!("pattern:  {}", entry.pattern);
    match entry.payload {
        Payload::Message { name, version } => {
            println!("type:     {name} v{version} (encoding application/octet-stream;wakeline.{name}.v{version})")
        }
        Payload::Liveliness => println!("type:     liveliness token"),
        Payload::Replies(r) => println!("type:     queryable replies: {r}"),
        Payload::Any => {}
    }
    println!("about:    {}", entry.about);
    for (label, access) in [
        ("published by", Access::Publish),
        ("held by", Access::Token),
        ("answered by", Access::Answer),
        ("read by", Access::Subscribe),
        ("queried by", Access::Query),
    ] {
        let roles: Vec<&str> = topology::ROLES
            .iter()
            .filter(|r| {
                topology::flows(**r).iter().any(|f| {
                    f.access == access
                        && std::ptr::eq(f.key, entry)
                        && f.service.is_none_or(|s| key.split('/').any(|seg| seg == s))
                })
            })
            .map(|r| r.name())
            .collect();
        if !roles.is_empty() {
            println!("{label:<13} {} (roles of the lab's ACL)", roles.join(", "));
        }
    }
    // Who is on it now: the samples, and the services alive on the same robot or service.
    let (table, sub) = listen(session, key, 1000).await?;
    let owner = key.split('/').take(2).collect::<Vec<_>>().join("/");
    let (statuses, status_sub) = listen_statuses(session, &owner).await?;
    tokio::time::sleep(listen_for.saturating_sub(Duration::from_millis(800))).await;
    let alive = tokens(session, &format!("{owner}/**")).await?;
    drop(sub);
    drop(status_sub);
    let t = table.lock().map_err(|_| anyhow::anyhow!("poisoned"))?;
    match t.get(key) {
        Some(st) => {
            println!(
                "live:     {} sample(s) in {:.1} s, {} bytes, {} refused",
                st.count,
                listen_for.as_secs_f64(),
                st.bytes,
                st.refused
            );
            println!("          {}", hz_line(key, st));
            println!(
                "encoding: {}",
                st.encodings.iter().cloned().collect::<Vec<_>>().join(", ")
            );
            if !st.sources.is_empty() {
                println!(
                    "zenoh sources: {}",
                    st.sources.iter().cloned().collect::<Vec<_>>().join(", ")
                );
            }
        }
        None => println!("live:     no sample in {:.1} s", listen_for.as_secs_f64()),
    }
    for tok in &alive {
        let service = tok.rsplit('/').next().unwrap_or("");
        let node = statuses
            .lock()
            .ok()
            .and_then(|s| s.get(service).cloned())
            .map_or(String::new(), |(node, state)| {
                format!(" on node {node} ({state})")
            });
        println!("alive:    {tok}{node}");
    }
    Ok(())
}

type Statuses = Arc<Mutex<BTreeMap<String, (String, String)>>>;

/// The services' status messages under `owner` (service → (node, state)).
async fn listen_statuses(
    session: &zenoh::Session,
    owner: &str,
) -> Result<(Statuses, zenoh::pubsub::Subscriber<()>)> {
    let out: Statuses = Arc::default();
    let o = out.clone();
    let sub = session
        .declare_subscriber(format!("{owner}/**"))
        .callback(move |s| {
            let key = s.key_expr().as_str();
            if expected_type(key) != Ok("ServiceStatus") {
                return;
            }
            if let Ok((_, v)) = decode(key, &s.encoding().to_string(), &s.payload().to_bytes()) {
                if let (Some(svc), Some(node), Some(state)) = (
                    v["service"].as_str(),
                    v["node"].as_str(),
                    v["state"].as_str(),
                ) {
                    if let Ok(mut o) = o.lock() {
                        o.insert(svc.to_owned(), (node.to_owned(), state.to_owned()));
                    }
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {owner}/**: {e}"))?;
    Ok((out, sub))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_the_intervals_statistics() {
        let mut st = KeyStats::default();
        let t0 = Instant::now();
        for i in 0..11 {
            st.arrive(t0 + Duration::from_millis(20 * i), 500);
        }
        let (hz, min, max, std, n) = st.rate().expect("a rate");
        assert_eq!(n, 10);
        assert!((hz - 50.0).abs() < 1e-6, "{hz}");
        assert!((min - 0.02).abs() < 1e-9 && (max - 0.02).abs() < 1e-9 && std < 1e-9);
        // The window keeps the newest intervals only.
        for i in 11..20 {
            st.arrive(t0 + Duration::from_millis(200 + 100 * (i - 10)), 5);
        }
        let (hz, ..) = st.rate().expect("a rate");
        assert!((hz - 10.0).abs() < 1e-6, "{hz}");
    }

    #[test]
    fn samples_decode_only_as_their_keys_type() {
        use wakeline_schema::{encode, encoding_string, RangeSample};
        let r = RangeSample {
            seq: 4,
            epoch: 0,
            device_time_us: 1,
            host_time_ns: 2,
            adc: 300,
            range_mm: 80.0,
            x_mm: 12.5,
        };
        let bytes = encode(&r);
        let enc = encoding_string::<RangeSample>();
        let (ty, v) = decode("wakeline/f1/all/range", &enc, &bytes).expect("decodes");
        assert_eq!((ty, v["x_mm"].as_f64()), ("RangeSample", Some(12.5)));
        // The same bytes on the pressure key, or a liveliness key, are refused.
        assert!(decode("wakeline/f1/all/pressure", &enc, &bytes).is_err());
        assert!(decode("wakeline/f1/alive/edge", &enc, &bytes).is_err());
        assert!(decode("elsewhere/x", &enc, &bytes).is_err());
    }
}
