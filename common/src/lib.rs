//! Plumbing every wakeline service shares: the zenoh flags of zenoh's own examples (`--mode`,
//! `--connect`, `--listen`, `--no-multicast-scouting`, `--config`), turned into a session config,
//! and tracing set-up that reads well both in a terminal and in a log file.

pub mod presence;
pub mod seq;
pub mod shutdown;
pub mod state;

pub use seq::{SeqGuard, SeqStep};

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    Peer,
    Client,
    Router,
}

/// zenoh session flags.
#[derive(Args, Debug, Clone, Default)]
pub struct ZenohArgs {
    /// zenoh mode.
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Endpoints to connect to, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(short = 'e', long = "connect")]
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(short = 'l', long = "listen")]
    pub listen: Vec<String>,
    /// Disable multicast scouting (recommended with explicit endpoints).
    #[arg(long)]
    pub no_multicast_scouting: bool,
    /// A zenoh json5 config file; the flags above override it.
    #[arg(short = 'c', long = "config")]
    pub config: Option<PathBuf>,
}

impl ZenohArgs {
    /// Loopback peer with explicit endpoints and no scouting: what tests and the local demo use.
    pub fn loopback(listen: Vec<String>, connect: Vec<String>) -> Self {
        Self {
            mode: Some(Mode::Peer),
            connect,
            listen,
            no_multicast_scouting: true,
            config: None,
        }
    }

    /// Builds the zenoh config.
    pub fn config(&self) -> Result<zenoh::Config> {
        let mut c = match &self.config {
            Some(p) => zenoh::Config::from_file(p)
                .map_err(|e| anyhow::anyhow!("zenoh config {}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, key: &str, value: String| -> Result<()> {
            c.insert_json5(key, &value)
                .map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
        };
        if let Some(m) = self.mode {
            let m = match m {
                Mode::Peer => "peer",
                Mode::Client => "client",
                Mode::Router => "router",
            };
            set(&mut c, "mode", format!("{m:?}"))?;
        }
        for e in self.connect.iter().chain(&self.listen) {
            validate_endpoint(e)?;
        }
        if !self.connect.is_empty() {
            set(
                &mut c,
                "connect/endpoints",
                serde_json::to_string(&self.connect)?,
            )?;
        }
        if !self.listen.is_empty() {
            set(
                &mut c,
                "listen/endpoints",
                serde_json::to_string(&self.listen)?,
            )?;
        }
        if self.no_multicast_scouting {
            set(&mut c, "scouting/multicast/enabled", "false".into())?;
        }
        // A missing peer must not hang start-up or teardown.
        set(&mut c, "transport/unicast/open_timeout", "3000".into())?;
        Ok(c)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        let c = self.config()?;
        zenoh::open(c)
            .await
            .map_err(|e| anyhow::anyhow!("opening zenoh session: {e}"))
    }

    /// Opens a session and, when `--connect` endpoints were given, waits up to 5 s for the peer:
    /// what is put before the link is up is lost.
    pub async fn open_connected(&self) -> Result<zenoh::Session> {
        let session = self.open().await?;
        if !self.connect.is_empty() {
            if let Err(e) = wait_for_peers(&session, 1, Duration::from_secs(5)).await {
                tracing::warn!(error = %e, "going on without a peer");
            }
        }
        Ok(session)
    }
}

/// A key expression given on the command line (`what` names the flag), checked before any
/// session opens.
pub fn validate_key_expr(what: &str, k: &str) -> Result<()> {
    zenoh::key_expr::KeyExpr::try_from(k)
        .map(|_| ())
        .map_err(|e| anyhow::anyhow!("{what} {k:?}: {e}"))
}

/// A clear error for an endpoint that zenoh would reject with a less helpful message.
pub fn validate_endpoint(e: &str) -> Result<()> {
    let Some((proto, addr)) = e.split_once('/') else {
        bail!("endpoint {e:?}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447");
    };
    if proto.is_empty() || addr.is_empty() {
        bail!("endpoint {e:?}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447");
    }
    Ok(())
}

/// Waits until the session sees at least `n` peers or routers (first samples are lost otherwise).
pub async fn wait_for_peers(session: &zenoh::Session, n: usize, timeout: Duration) -> Result<()> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let peers =
            session.info().peers_zid().await.count() + session.info().routers_zid().await.count();
        if peers >= n {
            return Ok(());
        }
        if tokio::time::Instant::now() >= deadline {
            bail!("no zenoh peer after {:?} (have {peers}, want {n})", timeout);
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Logs to stderr; `RUST_LOG` filters (default `info`, zenoh at `warn`). ANSI colours only on a
/// terminal, so log files stay clean.
pub fn init_tracing() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}

/// The `main` of every async wakeline binary: tracing, a multi-threaded runtime (zenoh needs
/// one), and errors as one line on stderr with exit status 1.
pub fn run_main(name: &str, fut: impl std::future::Future<Output = Result<()>>) {
    quiet_on_closed_stdout();
    init_tracing();
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("{name}: cannot start the runtime: {e}");
            std::process::exit(1);
        }
    };
    if let Err(e) = rt.block_on(fut) {
        eprintln!("{name}: {}", error_chain(&e));
        std::process::exit(1);
    }
}

/// A closed stdout (`wakeline-estimator inspect | head`) ends the process quietly with status
/// 141 (128 + SIGPIPE, what a shell reports for a program whose pipe closed), not with a panic:
/// Rust ignores SIGPIPE, so `print!` to a closed pipe panics. Every other panic is reported as
/// before.
fn quiet_on_closed_stdout() {
    let report = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let p = info.payload();
        let msg = p
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| p.downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.starts_with("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(141);
        }
        report(info);
    }));
}

/// An error and its causes on one line, each cause once: a cause whose text its context already
/// shows (`path: No such file or directory`) is not repeated.
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain().map(|c| c.to_string()) {
        if out.contains(&cause) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&cause);
    }
    out
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM (systemd, `kill`), so every service stops cleanly on
/// either.
pub async fn shutdown_signal() {
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        Err(e) => {
            tracing::warn!(error = %e, "cannot watch SIGTERM; Ctrl-C only");
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Closes a session with a readable error.
pub async fn close(session: zenoh::Session) -> Result<()> {
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing zenoh session: {e}"))
}

/// A service's status message, as every service publishes it once a second.
pub fn service_status(
    service: &str,
    node: &str,
    started: std::time::Instant,
    state: String,
    counters: &[(&str, u64)],
) -> wakeline_schema::ServiceStatus {
    wakeline_schema::ServiceStatus {
        service: service.into(),
        node: node.into(),
        uptime_ms: started.elapsed().as_millis() as u64,
        host_time_ns: unix_ns(),
        state,
        counters: counters
            .iter()
            .map(|&(name, value)| wakeline_schema::Counter {
                name: name.into(),
                value,
            })
            .collect(),
    }
}

/// Nanoseconds since the Unix epoch.
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// A zenoh payload's encoding as text, for the schema codec.
pub fn encoding_of(sample: &zenoh::sample::Sample) -> String {
    sample.encoding().to_string()
}

/// The zenoh encoding of a wakeline message type.
pub fn encoding<M: wakeline_schema::Message>() -> zenoh::bytes::Encoding {
    zenoh::bytes::Encoding::APPLICATION_OCTET_STREAM.with_schema(M::schema())
}

pub use anyhow;
pub use presence::Presence;
pub use shutdown::Shutdown;

/// The keys heard on a wildcard subscription (`wakeline/*/all/pressure`), each declared to the
/// session the first time it is heard. zenoh caches a sample's route on the key's resource in
/// its routing tables, but only a declared key has one: the sample of an undeclared key is
/// matched afresh against every key the session knows, and with a thousand robots that matching
/// took most of a core on each receiving session. Declaring is local (nothing is sent to the
/// peers) and is kept for at most `max` keys, so a stream of made-up keys costs a bounded table.
#[derive(Debug)]
pub struct KnownKeys {
    max: usize,
    declared: std::collections::HashMap<String, zenoh::key_expr::KeyExpr<'static>>,
}

impl KnownKeys {
    pub fn new(max: usize) -> Self {
        Self {
            max,
            declared: std::collections::HashMap::new(),
        }
    }

    /// The declared key expression of `key`, declaring it if it is new and there is room; `None`
    /// when the table is full or zenoh refuses it (the key still works, undeclared).
    pub fn learn(
        &mut self,
        session: &zenoh::Session,
        key: &str,
    ) -> Option<zenoh::key_expr::KeyExpr<'static>> {
        use zenoh::Wait;
        if let Some(k) = self.declared.get(key) {
            return Some(k.clone());
        }
        if self.is_full() {
            return None;
        }
        match session.declare_keyexpr(key.to_owned()).wait() {
            Ok(k) => {
                self.declared.insert(key.to_owned(), k.clone());
                Some(k)
            }
            Err(e) => {
                tracing::debug!(key, error = %e, "cannot declare a key expression");
                None
            }
        }
    }

    /// Whether `key` is declared already.
    pub fn knows(&self, key: &str) -> bool {
        self.declared.contains_key(key)
    }

    pub fn len(&self) -> usize {
        self.declared.len()
    }

    /// Whether the table is full: a new key is then no longer declared.
    pub fn is_full(&self) -> bool {
        self.declared.len() >= self.max
    }

    pub fn is_empty(&self) -> bool {
        self.declared.is_empty()
    }
}

/// Context helper re-exported for binaries.
pub trait ResultExt<T> {
    fn ctx(self, what: &str) -> Result<T>;
}

impl<T, E: std::fmt::Display> ResultExt<T> for std::result::Result<T, E> {
    fn ctx(self, what: &str) -> Result<T> {
        self.map_err(|e| anyhow::anyhow!("{what}: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Keys are declared once, up to the cap; a key zenoh refuses is not kept.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn known_keys_are_declared_once_and_bounded() {
        let s = ZenohArgs::loopback(vec![], vec![])
            .open()
            .await
            .expect("session");
        let mut k = KnownKeys::new(2);
        let a = k.learn(&s, "wakeline/r1/all/pressure").expect("declared");
        assert_eq!(a.as_str(), "wakeline/r1/all/pressure");
        assert!(k.learn(&s, "wakeline/r1/all/pressure").is_some());
        assert_eq!(k.len(), 1);
        assert!(k.knows("wakeline/r1/all/pressure") && !k.knows("wakeline/r2/all/pressure"));
        assert!(
            k.learn(&s, "wakeline//bad").is_none(),
            "not a key expression"
        );
        assert_eq!(k.len(), 1);
        assert!(k.learn(&s, "wakeline/r2/all/pressure").is_some());
        assert!(k.learn(&s, "wakeline/r3/all/pressure").is_none(), "full");
        assert_eq!(k.len(), 2);
        // The known ones still are.
        assert!(k.learn(&s, "wakeline/r1/all/pressure").is_some());
        s.close().await.expect("close");
    }

    #[test]
    fn flags_build_the_config_they_name() {
        let z = ZenohArgs::loopback(
            vec!["tcp/127.0.0.1:17001".into()],
            vec!["tcp/127.0.0.1:17002".into()],
        );
        let c = z.config().expect("config");
        assert_eq!(c.get_json("mode").expect("mode"), "\"peer\"");
        assert_eq!(
            c.get_json("listen/endpoints").expect("listen"),
            r#"["tcp/127.0.0.1:17001"]"#
        );
        assert_eq!(
            c.get_json("connect/endpoints").expect("connect"),
            r#"["tcp/127.0.0.1:17002"]"#
        );
        assert_eq!(
            c.get_json("scouting/multicast/enabled").expect("scouting"),
            "false"
        );
    }

    #[test]
    fn a_config_file_is_read_and_flags_override_it() {
        let dir = std::env::temp_dir().join(format!("wakeline-common-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        let f = dir.join("z.json5");
        std::fs::write(
            &f,
            r#"{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }"#,
        )
        .expect("write");
        let from_file = ZenohArgs {
            config: Some(f.clone()),
            ..Default::default()
        };
        let c = from_file.config().expect("config");
        assert_eq!(c.get_json("mode").expect("mode"), "\"client\"");
        let overridden = ZenohArgs {
            config: Some(f.clone()),
            mode: Some(Mode::Peer),
            connect: vec!["tcp/127.0.0.1:9".into()],
            ..Default::default()
        };
        let c = overridden.config().expect("config");
        assert_eq!(c.get_json("mode").expect("mode"), "\"peer\"");
        assert_eq!(
            c.get_json("connect/endpoints").expect("connect"),
            r#"["tcp/127.0.0.1:9"]"#
        );
        std::fs::write(&f, "{ mode: ").expect("write");
        let err = from_file.config().expect_err("a broken file is refused");
        assert!(err.to_string().contains("zenoh config"), "{err}");
        let missing = ZenohArgs {
            config: Some(dir.join("absent.json5")),
            ..Default::default()
        };
        assert!(missing.config().is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_endpoints_and_key_expressions_are_refused_before_zenoh() {
        for bad in ["127.0.0.1:7447", "tcp/", "/127.0.0.1:7447", ""] {
            assert!(validate_endpoint(bad).is_err(), "{bad:?} accepted");
            let z = ZenohArgs::loopback(vec![bad.into()], vec![]);
            assert!(z.config().is_err(), "{bad:?} reached the config");
        }
        assert!(validate_endpoint("tcp/127.0.0.1:7447").is_ok());
        assert!(validate_key_expr("--key", "wakeline/*/all/pressure").is_ok());
        for bad in ["wakeline//x", "a/**/**", "", "x?y", "wakeline/#"] {
            assert!(validate_key_expr("--key", bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn a_status_carries_its_counters_in_order() {
        let started = std::time::Instant::now();
        let st = service_status(
            "edge",
            "pi-1",
            started,
            "streaming".into(),
            &[("frames", 3), ("gaps", 0)],
        );
        assert_eq!((st.service.as_str(), st.node.as_str()), ("edge", "pi-1"));
        assert_eq!(st.state, "streaming");
        assert_eq!(st.counter("frames"), Some(3));
        assert_eq!(st.counter("gaps"), Some(0));
        assert_eq!(st.counter("nope"), None);
        let names: Vec<&str> = st.counters.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["frames", "gaps"]);
        assert!(
            st.host_time_ns > 1_600_000_000_000_000_000,
            "a Unix time in ns"
        );
    }

    #[test]
    fn an_error_chain_names_every_cause() {
        let e = anyhow::anyhow!("root cause")
            .context("middle")
            .context("top");
        let s = error_chain(&e);
        assert!(
            s.contains("top") && s.contains("middle") && s.contains("root cause"),
            "{s}"
        );
    }
}
