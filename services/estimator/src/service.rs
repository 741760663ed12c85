//! The estimator service: subscribes to the pressure of every robot, feeds the engine from a
//! bounded queue (a full queue back-pressures zenoh rather than dropping), publishes
//! `wakeline/<robot>/estimate`, a status every second and a liveliness token.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, Sender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use burn::tensor::Device;
use wakeline_common::{Presence, Shutdown};
use wakeline_schema::{keys, AnyModelRecord, Estimate, RobotId, ServiceStatus};
use wakeline_trust::TrustSet;
use zenoh::key_expr::KeyExpr;
use zenoh::Wait;

use crate::engine::{Delivery, Engine, EngineCounters};
use crate::gate::ModelGate;
use crate::pool::Shares;
use crate::routes::{self, Announcements, Met, RobotKeys};
use wakeline_estimate::fusion::FusionConfig;
use wakeline_model::modelfile::LoadedModel;

#[derive(Debug, Clone)]
pub struct EstimatorConfig {
    /// Node name (its status and liveliness keys: `wakeline/<node>/status/estimator`).
    pub node: RobotId,
    /// Key expression of the pressure samples to estimate from.
    pub key: String,
    pub fusion: FusionConfig,
    /// Most deliveries taken into one inference batch.
    pub max_batch: usize,
    /// Estimate each robot at every `every`-th sample.
    pub every: usize,
    pub queue: usize,
    pub status_interval: Duration,
    /// Swap in every model published on `wakeline/models/<name>` (None: keep the model).
    pub follow: Option<String>,
    /// Swap in only models signed by one of these keys (None: any model whose id holds).
    pub trust: Option<TrustSet>,
    /// Where the highest release version run per model name is kept (None: in memory only).
    pub model_state: Option<std::path::PathBuf>,
    /// Published records larger than this are refused before they are decoded.
    pub max_model_bytes: usize,
    /// Share the fleet with the other members of this pool (None: estimate every robot).
    pub pool: Option<PoolConfig>,
}

/// Membership of an estimator pool.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    pub name: String,
    /// Capacity weight in thousandths ([`crate::pool::UNIT_WEIGHT`] is one share).
    pub weight: u32,
    /// How long the member fills windows for the robots it will own before it declares its
    /// token (None: one second plus the model's window at 50 Hz), so that the robots it takes
    /// over on joining are estimated at once.
    pub warmup: Option<Duration>,
}

impl EstimatorConfig {
    pub fn new(node: RobotId) -> Self {
        Self {
            node,
            key: keys::ALL_PRESSURE.to_owned(),
            fusion: FusionConfig::default(),
            max_batch: 256,
            every: 1,
            queue: 65_536,
            status_interval: Duration::from_secs(1),
            follow: None,
            trust: None,
            model_state: None,
            max_model_bytes: crate::gate::DEFAULT_MAX_MODEL_BYTES,
            pool: None,
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct EstimatorReport {
    pub counters: EngineCounters,
    pub robots: usize,
    pub publish_errors: u64,
    /// Time the publisher thread spent encoding and putting estimates, µs.
    pub publish_us: u64,
    /// Time the declarer thread spent declaring new robots' keys, µs.
    pub declare_us: u64,
    /// Edge tokens seen that announced a robot (each appearance of a token counts), and token
    /// keys refused.
    pub robots_announced: u64,
    pub announcements_refused: u64,
}

/// What the status counts beside the engine's counters.
struct Beside<'a> {
    publish_errors: u64,
    last_refusal: &'a Option<String>,
    trusted: bool,
    pool: Option<&'a Membership>,
    announced: &'a Announcements,
}

fn status(presence: &Presence, state: &str, engine: &Engine, beside: &Beside<'_>) -> ServiceStatus {
    let (pool, announced) = (beside.pool, beside.announced);
    let pool_refused = pool.map_or(0, |p| p.refused.load(Ordering::Relaxed));
    let k = engine.counters;
    let owned = engine.owned_robots() as u64;
    let (members, live) = engine.shares().map_or((0, 0), |s| {
        (s.members().len() as u64, u64::from(s.is_live()))
    });
    let (early_others, warm_dropped) = pool.map_or((0, 0), |p| {
        (
            p.gate.others.load(Ordering::Relaxed),
            p.gate.dropped.load(Ordering::Relaxed),
        )
    });
    // The last refused model and why, so an operator sees it without the log.
    let state = match beside.last_refusal {
        Some(why) => format!("{state} model={} last_refused={why}", engine.model().id()),
        None => format!("{state} model={}", engine.model().id()),
    };
    presence.status(
        &state,
        &[
            ("received", k.received),
            ("estimates", k.estimates),
            ("batches", k.batches),
            ("robots", engine.robots() as u64),
            ("malformed", k.malformed),
            ("unknown", k.unknown),
            ("wrong_channels", k.wrong_channels),
            ("not_debiased", k.not_debiased),
            ("invalid_samples", k.invalid_samples),
            ("invalid_predictions", k.invalid_predictions),
            ("duplicates", k.duplicates),
            ("robots_evicted", k.robots_evicted),
            ("seq_outliers", k.seq_outliers),
            ("gaps", k.gaps),
            ("turnarounds", k.turnarounds),
            ("passes", k.passes),
            ("models_loaded", k.models_loaded),
            ("models_refused", k.models_refused),
            // 1: published models are swapped in unsigned (no --trust): anyone allowed on the
            // model key chooses what this estimator runs.
            ("trust_off", u64::from(!beside.trusted)),
            ("publish_errors", beside.publish_errors),
            ("prepare_us", k.prepare_us),
            ("infer_us", k.infer_us),
            ("fuse_us", k.fuse_us),
            // In a pool: members seen (itself included), whether its token is declared, the
            // robots it estimates and those it keeps warm, samples of other members' robots,
            // robots handed to another member, and member tokens refused (a bad key).
            ("pool_members", members),
            ("pool_live", live),
            ("pool_owned", owned),
            (
                "pool_warm",
                engine.robots() as u64 - owned.min(engine.robots() as u64),
            ),
            ("pool_others", k.others + early_others),
            ("pool_warmup_dropped", warm_dropped),
            ("robots_handed_over", k.robots_handed_over),
            ("pool_refused", pool_refused),
            // Edge tokens that announced a robot (its keys declared before its samples come;
            // each appearance counts), and token keys that named no robot.
            ("robots_announced", announced.robots.load(Ordering::Relaxed)),
            (
                "announcements_refused",
                announced.refused.load(Ordering::Relaxed),
            ),
        ],
    )
}

/// The most robots whose pressure and estimate keys are declared to the session for their
/// cached routes (see [`wakeline_common::KnownKeys`]). Robots beyond it are estimated all the
/// same.
const MAX_KNOWN_KEYS: usize = 4096;

/// Runs the estimator until `shutdown` is set.
pub async fn run(
    cfg: EstimatorConfig,
    model: LoadedModel,
    device: Device,
    session: &zenoh::Session,
    shutdown: Shutdown,
) -> Result<EstimatorReport> {
    let (tx, rx) = sync_channel::<Delivery>(cfg.queue);
    // The robots the edges' tokens announce go to the declarer before their samples do.
    let (to_declarer, from_worker) = std::sync::mpsc::channel::<Vec<Met>>();
    let announced = Arc::new(Announcements::default());
    let announcing: routes::ToDeclarer = Arc::new(std::sync::Mutex::new(Some(to_declarer.clone())));
    let announcer =
        routes::announce_robots(session, &cfg.key, announcing.clone(), announced.clone()).await?;
    let declarer = DeclarerInput {
        tx: to_declarer,
        rx: from_worker,
        announcing,
        announcer,
        announced,
    };
    let pool_gate = cfg.pool.as_ref().map(|_| Arc::new(PoolGate::default()));
    let sub_gate = pool_gate.clone();
    let _sub = session
        .declare_subscriber(cfg.key.clone())
        .callback(move |s| {
            let key = s.key_expr().as_str();
            if let Some(g) = &sub_gate {
                if g.other_members(key) {
                    return;
                }
            }
            let d = Delivery {
                key: key.to_owned(),
                encoding: s.encoding().to_string(),
                payload: s.payload().to_bytes().into_owned(),
                received: Instant::now(),
            };
            match &sub_gate {
                // A pool member still warming up never holds the fleet back: its queue full, a
                // sample is dropped (its window restarts after the gap).
                Some(g) if !g.live.load(Ordering::Relaxed) => {
                    if tx.try_send(d).is_err() {
                        g.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
                // Blocks when the engine is behind: back-pressure, not loss.
                _ => {
                    let _ = tx.send(d);
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", cfg.key))?;
    // New models arrive as records on wakeline/models/<name>; the worker swaps between batches.
    // A record that is too large or does not decode is refused by the subscriber (counted for the
    // worker, never queued), so junk cannot crowd a real record out of the short queue; a
    // decodable record that does not fit in it is refused too.
    let (gate, model) = match &cfg.follow {
        Some(name) => {
            let mut g = ModelGate::open(name, cfg.trust.clone(), cfg.model_state.clone())?;
            let now_ms = wakeline_common::unix_ns() / 1_000_000;
            let model = g.resume(model, &device, now_ms)?;
            (Some(g), model)
        }
        None => (None, model),
    };
    let early: Arc<std::sync::Mutex<EarlyRefusals>> = Arc::default();
    let (model_tx, model_rx) = sync_channel::<AnyModelRecord>(4);
    let _model_sub = match &cfg.follow {
        Some(name) => {
            let key = keys::model(name)?;
            let (max, early) = (cfg.max_model_bytes, early.clone());
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |s| {
                    let len = s.payload().len();
                    let why = if len > max {
                        format!("{len} bytes, over the limit of {max} bytes")
                    } else {
                        match AnyModelRecord::decode(
                            Some(&s.encoding().to_string()),
                            &s.payload().to_bytes(),
                        ) {
                            Ok(rec) => match model_tx.try_send(rec) {
                                Ok(()) => return,
                                Err(_) => "arrived faster than records are checked".into(),
                            },
                            Err(e) => format!("does not decode: {e}"),
                        }
                    };
                    if let Ok(mut r) = early.lock() {
                        r.count += 1;
                        r.last = Some(why);
                    }
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
            tracing::info!(
                key,
                trusted = cfg.trust.is_some(),
                "following published models"
            );
            if cfg.trust.is_none() {
                tracing::warn!("no --trust: any record whose id holds is swapped in (the status says trust_off=1)");
            }
            Some(sub)
        }
        None => None,
    };
    // A pool's membership: every member token, those alive now first (history). Each change
    // goes to the worker, which applies it between two batches.
    let (pool_tx, pool_rx) = std::sync::mpsc::channel::<PoolEvent>();
    let pool_refused = Arc::new(AtomicU64::new(0));
    let _pool_sub = match &cfg.pool {
        Some(p) => {
            let key = keys::pool_members(&p.name)?;
            let (name, refused) = (p.name.clone(), pool_refused.clone());
            let sub = session
                .liveliness()
                .declare_subscriber(key.clone())
                .history(true)
                .callback(move |s| {
                    let Some((node, weight)) =
                        keys::parse_pool_member(&name, s.key_expr().as_str())
                    else {
                        refused.fetch_add(1, Ordering::Relaxed);
                        return;
                    };
                    let ev = match s.kind() {
                        zenoh::sample::SampleKind::Put => {
                            PoolEvent::Join(node, weight, wakeline_common::unix_ns())
                        }
                        zenoh::sample::SampleKind::Delete => {
                            PoolEvent::Leave(node, weight, wakeline_common::unix_ns())
                        }
                    };
                    let _ = pool_tx.send(ev);
                })
                .await
                .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
            tracing::info!(pool = %p.name, weight = p.weight, "joining the estimator pool");
            Some(sub)
        }
        None => None,
    };
    // Alive once it listens: a peer that sees the token has seen the subscribers declared
    // before it on the same session.
    let presence = Presence::declare(
        session,
        "estimator",
        cfg.node.as_str(),
        cfg.node.status("estimator")?,
        cfg.node.alive("estimator")?,
        cfg.status_interval,
    )
    .await?;
    tracing::info!(key = %cfg.key, model = %model.id(), sl = model.cfg().sl, "estimator running");
    let session = session.clone();
    let report = tokio::task::spawn_blocking(move || {
        let models = Models {
            rx: model_rx,
            gate,
            early,
        };
        let pool = cfg.pool.clone().map(|p| {
            let sl = model.cfg().sl as u64;
            Membership {
                gate: pool_gate.clone().unwrap_or_default(),
                shares: Shares::new(cfg.node.as_str(), p.weight),
                warm_until: Instant::now()
                    + p.warmup.unwrap_or(Duration::from_millis(1000 + 20 * sl)),
                rx: pool_rx,
                refused: pool_refused,
                token: None,
                cfg: p,
            }
        });
        worker(
            cfg, model, device, session, presence, rx, models, pool, declarer, shutdown,
        )
    })
    .await
    .context("estimator thread failed")??;
    Ok(report)
}

/// The estimate keys the declarer thread has declared, by robot, for the publisher thread to
/// take at the robot's next estimate: `None` for a robot whose estimate key could not be
/// declared (its estimates go by name for good). A robot a pool member keeps warm has its keys declared
/// before it inherits the robot, so a takeover declares nothing.
type Declared = Arc<std::sync::Mutex<HashMap<String, Option<KeyExpr<'static>>>>>;

/// The declarer thread's input: robots the worker began to track and robots the edges' tokens
/// announced (the announcer's sender is taken from it before the declarer is joined).
struct DeclarerInput {
    tx: Sender<Vec<Met>>,
    rx: Receiver<Vec<Met>>,
    announcing: routes::ToDeclarer,
    announcer: zenoh::pubsub::Subscriber<()>,
    announced: Arc<Announcements>,
}

/// Declares to the session the pressure key and the estimate key of every robot the worker has
/// begun to track or an edge's token announced, for zenoh's cached routes (see
/// [`crate::routes`]), while the robot's window fills. Each declaration takes zenoh's routing
/// tables for a time that grows with the keys they hold, so it runs on its own thread: with a
/// thousand robots starting together, declaring from the worker held the worker for 0.4–1 s
/// while samples queued. Each robot is declared once, announced robots up to `MAX_KNOWN_KEYS`
/// (made-up tokens fill a bounded table); `done` counts the tracked ones. Ends when every
/// sender is dropped, or at `shutdown` (what is left undeclared is only a cache).
fn declare_loop(
    session: &zenoh::Session,
    rx: Receiver<Vec<Met>>,
    declared: &Declared,
    busy_us: &AtomicU64,
    done: &AtomicU64,
    shutdown: &Shutdown,
) {
    let mut keys = RobotKeys::new(MAX_KNOWN_KEYS);
    for robots in rx {
        let t0 = Instant::now();
        for met in robots {
            if shutdown.is_set() {
                return;
            }
            let (robot, key, tracked) = match met {
                Met::Tracked(robot, key) => (robot, key, true),
                Met::Announced(robot) => {
                    let key = robot.pressure();
                    (robot, key, false)
                }
            };
            // An announced robot only while the tables have room: made-up tokens fill nothing.
            if !keys.knows(&robot) && (tracked || !keys.is_full()) {
                let (ke, _) = keys.declare(session, &robot, &key);
                if let Ok(mut d) = declared.lock() {
                    d.insert(robot.as_str().to_owned(), ke);
                }
            }
            if tracked {
                done.fetch_add(1, Ordering::Relaxed);
            }
        }
        busy_us.fetch_add(t0.elapsed().as_micros() as u64, Ordering::Relaxed);
    }
}

/// Encodes and puts every batch of estimates the worker hands over, on the key expression the
/// declarer declared for the robot or, until it has, by name; ends when the worker drops its
/// sender (after the last batch is out).
fn publish_loop(
    session: &zenoh::Session,
    rx: Receiver<Vec<(RobotId, Estimate)>>,
    declared: &Declared,
    errors: &AtomicU64,
    busy_us: &AtomicU64,
) {
    let encoding = wakeline_common::encoding::<Estimate>();
    // Each robot's estimate key, and whether it is for good (the declarer's answer has come),
    // or by name until it does.
    let mut keys: HashMap<String, (KeyExpr<'static>, bool)> = HashMap::new();
    for batch in rx {
        let t0 = Instant::now();
        for (robot, est) in batch {
            let name = robot.as_str();
            if !matches!(keys.get(name), Some((_, true))) {
                let answer = declared.lock().ok().and_then(|mut d| d.remove(name));
                let new = !keys.contains_key(name);
                if new {
                    tracing::info!(robot = %robot, "estimating for a new robot");
                }
                if answer.is_some() || new {
                    let settled = answer.is_some();
                    match answer.flatten().map_or_else(|| routes::by_name(&robot), Ok) {
                        Ok(ke) => {
                            keys.insert(name.to_owned(), (ke, settled));
                        }
                        Err(e) => {
                            errors.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!(error = %e, robot = %robot, "no key expression for its estimates");
                            continue;
                        }
                    }
                }
            }
            if let Some((ke, _)) = keys.get(name) {
                if let Err(e) = routes::put(session, ke, &encoding, &est) {
                    let n = errors.fetch_add(1, Ordering::Relaxed) + 1;
                    if n % 1000 == 1 {
                        tracing::warn!(error = %e, publish_errors = n, "publish failed");
                    }
                }
            }
        }
        busy_us.fetch_add(t0.elapsed().as_micros() as u64, Ordering::Relaxed);
    }
}

/// Published records on their way to the worker, and the gate that admits them.
struct Models {
    rx: Receiver<AnyModelRecord>,
    gate: Option<ModelGate>,
    /// Records the subscriber refused before they were queued.
    early: Arc<std::sync::Mutex<EarlyRefusals>>,
}

/// A change of a pool's membership, as liveliness reports it.
#[derive(Debug)]
enum PoolEvent {
    /// With the time it was seen, ns since the Unix epoch.
    Join(String, u32, u64),
    /// The token of the member at this weight went (a member restarted at another weight has
    /// declared its new token already, maybe).
    Leave(String, u32, u64),
}

/// What the pressure subscriber's callback needs of the pool: samples of robots that are
/// another member's, before and after the last change, are dropped there (never queued, never
/// copied), and a member warming up drops rather than blocks when its queue is full.
#[derive(Debug, Default)]
struct PoolGate {
    /// The shares now and before the last change, and when it came.
    shares: std::sync::RwLock<(Option<Shares>, Option<Shares>, Option<Instant>)>,
    live: std::sync::atomic::AtomicBool,
    /// Samples dropped in the callback: other members' robots, and a full queue while warming.
    others: AtomicU64,
    dropped: AtomicU64,
}

impl PoolGate {
    /// Whether the sample on `key` is another member's robot's, now and before the last change
    /// (counted if so).
    fn other_members(&self, key: &str) -> bool {
        let Ok((robot, _)) = keys::parse_robot_key(key) else {
            return false;
        };
        let Ok(g) = self.shares.read() else {
            return false;
        };
        let other = |s: &Option<Shares>| {
            s.as_ref()
                .is_some_and(|s| s.interest(robot.as_str()) == crate::pool::Interest::Other)
        };
        let recent = g.2.is_some_and(|at| at.elapsed() < Duration::from_secs(10));
        let drop = other(&g.0) && (!recent || g.1.is_none() || other(&g.1));
        if drop {
            self.others.fetch_add(1, Ordering::Relaxed);
        }
        drop
    }

    fn set(&self, shares: &Shares) {
        if let Ok(mut g) = self.shares.write() {
            let before = g.0.replace(shares.clone());
            *g = (g.0.take(), before, Some(Instant::now()));
        }
        self.live.store(shares.is_live(), Ordering::Relaxed);
    }
}

/// The longest a joining member waits past its warm-up for its declarations.
const MAX_EXTRA_WARMUP: Duration = Duration::from_secs(10);

/// This member's part in its pool: the members it sees, its token once declared.
struct Membership {
    cfg: PoolConfig,
    gate: Arc<PoolGate>,
    shares: Shares,
    rx: Receiver<PoolEvent>,
    /// When it declares its token (its windows for the robots it will own are full by then).
    warm_until: Instant,
    token: Option<zenoh::liveliness::LivelinessToken>,
    refused: Arc<AtomicU64>,
}

impl Membership {
    /// Applies the membership changes reported since the last call, and declares the token once
    /// warm; the moment of the last change (ns since the Unix epoch) if what this member
    /// estimates may have changed (the samples taken before it go by the shares before).
    fn update(&mut self, session: &zenoh::Session, ready_all: bool) -> Result<Option<u64>> {
        let mut changed = None;
        while let Ok(ev) = self.rx.try_recv() {
            match ev {
                PoolEvent::Join(node, w, at) => {
                    if self.shares.members().get(&node) != Some(&w) {
                        tracing::info!(member = %node, weight = w, "pool member joined");
                        self.shares.join(&node, w);
                        changed = Some(at);
                    }
                }
                PoolEvent::Leave(node, w, at) => {
                    if node != self.shares.me() && self.shares.members().get(&node) == Some(&w) {
                        tracing::info!(member = %node, "pool member left");
                        self.shares.leave(&node);
                        changed = Some(at);
                    }
                }
            }
        }
        // Live once warm, every robot it tracks has a full window (a sample dropped while warming
        // restarts one) and its keys and publisher declared (a declaration costs milliseconds: a
        // member that took robots before would declare them while it should estimate them), or
        // at the latest `MAX_EXTRA_WARMUP` later.
        let now = Instant::now();
        let ready =
            now >= self.warm_until && (ready_all || now >= self.warm_until + MAX_EXTRA_WARMUP);
        if self.token.is_none() && ready {
            let key = keys::pool_member(&self.cfg.name, self.shares.me(), self.cfg.weight)?;
            let token = session
                .liveliness()
                .declare_token(key.clone())
                .wait()
                .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
            self.token = Some(token);
            self.shares.go_live();
            tracing::info!(key, members = ?self.shares.members(), "pool member live");
            changed = Some(wakeline_common::unix_ns());
        }
        Ok(changed)
    }
}

/// Records refused as they arrived (too large, undecodable, no room in the queue): how many
/// since the worker last looked, and the last one's reason.
#[derive(Debug, Default)]
struct EarlyRefusals {
    count: u64,
    last: Option<String>,
}

fn worker(
    cfg: EstimatorConfig,
    model: LoadedModel,
    device: Device,
    session: zenoh::Session,
    mut presence: Presence,
    rx: Receiver<Delivery>,
    mut models: Models,
    mut pool: Option<Membership>,
    declarer: DeclarerInput,
    shutdown: Shutdown,
) -> Result<EstimatorReport> {
    // Estimates are encoded and put by their own thread, so inference never waits on zenoh
    // (a bounded queue: a publisher that falls behind slows the worker rather than losing).
    let errors = Arc::new(AtomicU64::new(0));
    let publish_us = Arc::new(AtomicU64::new(0));
    let (out_tx, out_rx) = sync_channel::<Vec<(RobotId, Estimate)>>(64);
    let declared: Declared = Default::default();
    let publisher = {
        let (session, declared) = (session.clone(), declared.clone());
        let (errors, busy) = (errors.clone(), publish_us.clone());
        std::thread::Builder::new()
            .name("estimate-publisher".into())
            .spawn(move || publish_loop(&session, out_rx, &declared, &errors, &busy))
            .context("starting the publisher thread")?
    };
    // New robots' keys go to the declarer unbounded, so the worker never waits on it: each robot
    // is sent once, and the declarer's tables stop at `MAX_KNOWN_KEYS`.
    let declare_us = Arc::new(AtomicU64::new(0));
    let DeclarerInput {
        tx: new_tx,
        rx: new_rx,
        announcing,
        announcer,
        announced,
    } = declarer;
    // Robots handed to the declarer, and robots it has declared: a pool member declares its
    // token only once they are equal (a takeover then finds every route declared).
    let (mut handed, declared_robots) = (0u64, Arc::new(AtomicU64::new(0)));
    let declarer = {
        let (session, busy, stop) = (session.clone(), declare_us.clone(), shutdown.clone());
        let done = declared_robots.clone();
        std::thread::Builder::new()
            .name("key-declarer".into())
            .spawn(move || declare_loop(&session, new_rx, &declared, &busy, &done, &stop))
            .context("starting the declarer thread")?
    };
    let mut engine = Engine::new(model, cfg.fusion.clone(), device.clone())
        .with_every(cfg.every)
        .with_node(cfg.node.as_str());
    if let Some(p) = &pool {
        engine.set_shares(p.shares.clone());
        p.gate.set(&p.shares);
    }
    let mut last_refusal: Option<String> = None;
    let mut batch = Vec::with_capacity(cfg.max_batch);
    while !shutdown.is_set() {
        let early = models
            .early
            .lock()
            .map(|mut r| std::mem::take(&mut *r))
            .unwrap_or_default();
        if let Some(why) = early.last {
            engine.counters.models_refused += early.count;
            tracing::error!(why = %why, records = early.count, keeping = %engine.model().id(), "refused published records");
            last_refusal = Some(why);
        }
        while let Ok(rec) = models.rx.try_recv() {
            let now_ms = wakeline_common::unix_ns() / 1_000_000;
            let refusal = models.gate.as_mut().and_then(|gate| {
                let id = rec.header().model_id.escape_debug().to_string();
                gate.admit(rec, &device, now_ms)
                    .and_then(|m| engine.swap(m).map_err(|e| e.to_string()))
                    .err()
                    .map(|e| format!("{id}: {e}"))
            });
            if let Some(why) = refusal {
                engine.counters.models_refused += 1;
                tracing::error!(why = %why, keeping = %engine.model().id(), "refused a published model");
                last_refusal = Some(why);
            }
        }
        if let Some(p) = pool.as_mut() {
            let (full, tracked) = engine.windows_full();
            let ready_all = declared_robots.load(Ordering::Relaxed) >= handed && full == tracked;
            if let Some(at) = p.update(&session, ready_all)? {
                engine.set_shares_at(p.shares.clone(), at);
                p.gate.set(&p.shares);
            }
        }
        batch.clear();
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(d) => batch.push(d),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        while batch.len() < cfg.max_batch {
            match rx.try_recv() {
                Ok(d) => batch.push(d),
                Err(_) => break,
            }
        }
        let estimates = engine.process(&batch);
        // Only keys of robots the engine took a valid sample from: made-up keys fill no table.
        // The declarer declares a new robot's pressure and estimate keys while its window fills.
        let new_robots: Vec<Met> = engine
            .take_new_robots()
            .into_iter()
            .map(|(robot, key)| Met::Tracked(robot, key))
            .collect();
        handed += new_robots.len() as u64;
        if !new_robots.is_empty() && new_tx.send(new_robots).is_err() {
            anyhow::bail!("the declarer thread stopped");
        }
        if !estimates.is_empty() && out_tx.send(estimates).is_err() {
            anyhow::bail!("the publisher thread stopped");
        }
        let publish_errors = errors.load(Ordering::Relaxed);
        if presence.due() {
            let st = status(
                &presence,
                "running",
                &engine,
                &Beside {
                    publish_errors,
                    last_refusal: &last_refusal,
                    trusted: cfg.trust.is_some(),
                    pool: pool.as_ref(),
                    announced: &announced,
                },
            );
            presence.publish(&st);
        }
    }
    // Leave the pool first: the others take the robots over while this one winds down.
    if let Some(t) = pool.as_mut().and_then(|p| p.token.take()) {
        if let Err(e) = t.undeclare().wait() {
            tracing::warn!(error = %e, "undeclaring the pool token");
        }
    }
    drop(out_tx);
    drop(new_tx);
    if let Ok(mut t) = announcing.lock() {
        t.take();
    }
    if let Err(e) = announcer.undeclare().wait() {
        tracing::warn!(error = %e, "undeclaring the edge tokens' subscriber");
    }
    if publisher.join().is_err() {
        tracing::error!("the publisher thread panicked");
    }
    if declarer.join().is_err() {
        tracing::error!("the declarer thread panicked");
    }
    let publish_errors = errors.load(Ordering::Relaxed);
    let st = status(
        &presence,
        "stopped",
        &engine,
        &Beside {
            publish_errors,
            last_refusal: &last_refusal,
            trusted: cfg.trust.is_some(),
            pool: pool.as_ref(),
            announced: &announced,
        },
    );
    presence.publish(&st);
    Ok(EstimatorReport {
        counters: engine.counters,
        robots: engine.robots(),
        publish_errors,
        publish_us: publish_us.load(Ordering::Relaxed),
        declare_us: declare_us.load(Ordering::Relaxed),
        robots_announced: announced.robots.load(Ordering::Relaxed),
        announcements_refused: announced.refused.load(Ordering::Relaxed),
    })
}
