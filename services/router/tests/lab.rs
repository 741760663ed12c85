//! The lab deployment on loopback: `wakeline-router lab` makes a CA, certificates, users and
//! configs; the `wakeline-router` binary runs with them; clients connect with their generated
//! configs. Every allowed flow is delivered and every forbidden one is not, each connection that
//! should be refused is, and a model published by the trainer is swapped into an estimator
//! running under its own role, which refuses what its trust set does not cover.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;
use wakeline_common::Shutdown;
use wakeline_router::lab::{self, LabFiles, LabSpec};
use wakeline_schema::{encode, ModelRecord, RobotId, ServiceStatus};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Loopback port of a test: per process and test, below the ephemeral range, above the ports
/// the workspace's other tests take (20 000 + …).
fn lab_port(offset: u16) -> u16 {
    30_000 + ((std::process::id() % 1_000) as u16) * 2 + offset
}

struct Router(Child);

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wakeline-lab-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn make_lab(name: &str, port: u16) -> LabFiles {
    let spec = LabSpec {
        robots: vec![
            RobotId::new("r1").expect("id"),
            RobotId::new("r2").expect("id"),
        ],
        hosts: vec!["localhost".into(), "127.0.0.1".into()],
        port,
        install_dir: None,
        days: lab::DEFAULT_DAYS,
    };
    lab::generate(&spec, &temp(name)).expect("generates the lab")
}

/// A client config as JSON, to be changed before use.
fn config_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).expect("client config");
    let body: String = text
        .lines()
        .filter(|l| !l.starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    serde_json::from_str(&body).expect("the generated config is JSON")
}

async fn open(cfg: &Value) -> zenoh::Result<zenoh::Session> {
    zenoh::open(zenoh::Config::from_json5(&cfg.to_string())?).await
}

async fn client(files: &LabFiles, user: &str) -> zenoh::Session {
    let cfg = config_json(&files.client_config(user));
    open(&cfg)
        .await
        .unwrap_or_else(|e| panic!("{user} connects with its own config: {e}"))
}

fn start_router(files: &LabFiles) -> Router {
    let child = Command::new(env!("CARGO_BIN_EXE_wakeline-router"))
        .args(["run", "--config"])
        .arg(&files.router_config)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("starts wakeline-router");
    Router(child)
}

/// Waits until the router accepts the monitor (it takes a moment to listen).
async fn wait_router(files: &LabFiles) {
    let cfg = config_json(&files.client_config("monitor"));
    let t0 = Instant::now();
    loop {
        match open(&cfg).await {
            Ok(s) => {
                let _ = s.close().await;
                return;
            }
            Err(e) if t0.elapsed() > Duration::from_secs(30) => {
                panic!("router never listened: {e}")
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// (key, payload) received by a subscriber, in order.
#[derive(Clone, Default)]
struct Seen(Arc<Mutex<Vec<(String, String)>>>);

impl Seen {
    fn has(&self, key: &str) -> bool {
        self.0.lock().expect("lock").iter().any(|(k, _)| k == key)
    }
    fn count(&self, key: &str) -> usize {
        self.0
            .lock()
            .expect("lock")
            .iter()
            .filter(|(k, _)| k == key)
            .count()
    }
    /// Whether a sample with this payload arrived.
    fn tagged(&self, tag: &str) -> bool {
        self.0.lock().expect("lock").iter().any(|(_, p)| p == tag)
    }
}

async fn watch(s: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Seen) {
    let seen = Seen::default();
    let inner = seen.clone();
    // Only what crossed the router: a session's own puts reach its subscribers locally.
    let sub = s
        .declare_subscriber(key)
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |sample| {
            let payload = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
            inner
                .0
                .lock()
                .expect("lock")
                .push((sample.key_expr().as_str().to_owned(), payload));
        })
        .await
        .expect("declare_subscriber");
    (sub, seen)
}

fn put(s: &zenoh::Session, key: &str) {
    put_tagged(s, key, "x");
}

fn put_tagged(s: &zenoh::Session, key: &str, tag: &str) {
    s.put(key, tag.as_bytes().to_vec())
        .congestion_control(CongestionControl::Block)
        .wait()
        .expect("a refused put is dropped by the router, not an error here");
}

/// Puts `key` (again and again) until `seen` has it: the subscription reached the router.
async fn until_seen(s: &zenoh::Session, key: &str, seen: &Seen) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        put(s, key);
        tokio::time::sleep(Duration::from_millis(100)).await;
        if seen.has(key) {
            return true;
        }
    }
    false
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_lab_router_delivers_what_roles_allow_and_refuses_the_rest() {
    let port = lab_port(0);
    let files = make_lab("matrix", port);
    let _router = start_router(&files);
    wait_router(&files).await;

    // Connections that must be refused.
    let monitor = config_json(&files.client_config("monitor"));
    let mut refused = Vec::new();
    let mut plain = monitor.clone();
    plain["connect"]["endpoints"] = serde_json::json!([format!("tcp/127.0.0.1:{port}")]);
    refused.push(("plain TCP", plain));
    let mut no_cert = monitor.clone();
    if let Some(tls) = no_cert["transport"]["link"]["tls"].as_object_mut() {
        tls.remove("connect_certificate");
        tls.remove("connect_private_key");
    }
    refused.push(("no client certificate", no_cert));
    let mut wrong_pw = monitor.clone();
    wrong_pw["transport"]["auth"]["usrpwd"]["password"] = "not-the-password".into();
    refused.push(("wrong password", wrong_pw));
    let mut no_user = monitor.clone();
    if let Some(auth) = no_user["transport"].as_object_mut() {
        auth.remove("auth");
    }
    refused.push(("no user", no_user));
    // A certificate and user from another lab's CA.
    let other = make_lab("other", port);
    refused.push((
        "another lab's certificate",
        config_json(&other.client_config("monitor")),
    ));
    // Another identity's password under the monitor's name.
    let mut swapped = monitor.clone();
    swapped["transport"]["auth"]["usrpwd"]["password"] =
        config_json(&files.client_config("trainer"))["transport"]["auth"]["usrpwd"]["password"]
            .clone();
    refused.push(("another user's password", swapped));
    for (what, cfg) in &refused {
        match open(cfg).await {
            Ok(s) => {
                let _ = s.close().await;
                panic!("{what}: the router accepted the connection");
            }
            Err(e) => eprintln!("refused as expected: {what}: {e}"),
        }
    }

    let storage = client(&files, "storage").await;
    let (_all, all) = watch(&storage, "wakeline/**").await;
    let robot1 = client(&files, "robot-r1").await;
    let (_trial_sub, r1_trials) = watch(&robot1, "wakeline/r1/trial").await;
    let est1 = client(&files, "estimator-r1").await;
    // An estimator follows one model name (its ACL names the models' key, not what lies below).
    let (_models_sub, est1_models) = watch(&est1, "wakeline/models/lab").await;
    let controller = client(&files, "controller").await;
    let trainer = client(&files, "trainer").await;
    let monitor_s = client(&files, "monitor").await;
    let (_mon, mon_seen) = watch(&monitor_s, "wakeline/**").await;

    // Allowed, each delivered (the first also waits for the subscriptions to reach the router).
    let allowed: Vec<(&str, &zenoh::Session, &str, &Seen)> = vec![
        (
            "robot r1 its pressure",
            &robot1,
            "wakeline/r1/all/pressure",
            &all,
        ),
        (
            "robot r1 its status",
            &robot1,
            "wakeline/r1/status/edge",
            &all,
        ),
        (
            "robot r1 its trial markers",
            &robot1,
            "wakeline/r1/trial",
            &all,
        ),
        (
            "estimator r1 its estimate",
            &est1,
            "wakeline/r1/estimate",
            &all,
        ),
        (
            "controller r1's trial",
            &controller,
            "wakeline/r1/trial",
            &r1_trials,
        ),
        (
            "trainer a model",
            &trainer,
            "wakeline/models/lab",
            &est1_models,
        ),
        (
            "a monitor reads pressure",
            &robot1,
            "wakeline/r1/all/range",
            &mon_seen,
        ),
    ];
    for (what, s, key, seen) in &allowed {
        assert!(
            until_seen(s, key, seen).await,
            "allowed flow not delivered: {what} ({key})"
        );
    }
    // Forbidden: each put once, then an allowed sentinel from the same session; when the
    // sentinel has arrived, anything allowed put before it would have too.
    let forbidden: Vec<(&str, &zenoh::Session, &str, &Seen)> = vec![
        (
            "robot r1 as robot r2",
            &robot1,
            "wakeline/r2/all/pressure",
            &all,
        ),
        (
            "robot r1 an estimate",
            &robot1,
            "wakeline/r1/estimate",
            &all,
        ),
        (
            "robot r1 a model",
            &robot1,
            "wakeline/models/lab",
            &est1_models,
        ),
        ("robot r1 r2's trial", &robot1, "wakeline/r2/trial", &all),
        ("estimator r1 for r2", &est1, "wakeline/r2/estimate", &all),
        (
            "estimator r1 a model",
            &est1,
            "wakeline/models/lab",
            &est1_models,
        ),
        (
            "monitor a trial event",
            &monitor_s,
            "wakeline/r1/trial",
            &r1_trials,
        ),
        (
            "monitor a model",
            &monitor_s,
            "wakeline/models/lab",
            &est1_models,
        ),
        (
            "monitor pressure",
            &monitor_s,
            "wakeline/r1/all/pressure",
            &all,
        ),
        (
            "controller a model",
            &controller,
            "wakeline/models/lab",
            &est1_models,
        ),
        (
            "storage a model",
            &storage,
            "wakeline/models/lab",
            &est1_models,
        ),
        (
            "trainer a trial event",
            &trainer,
            "wakeline/r1/trial",
            &r1_trials,
        ),
    ];
    for (what, s, key, _) in &forbidden {
        put_tagged(s, key, what);
    }
    // Sentinels: one allowed put per session used above.
    for (s, key, seen) in [
        (&robot1, "wakeline/r1/all/pressure", &all),
        (&est1, "wakeline/r1/estimate", &all),
        (&controller, "wakeline/r1/trial", &r1_trials),
        (&trainer, "wakeline/models/lab", &est1_models),
    ] {
        let n = seen.count(key);
        put(s, key);
        let t0 = Instant::now();
        while seen.count(key) <= n && t0.elapsed() < Duration::from_secs(20) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        assert!(seen.count(key) > n, "sentinel {key} not delivered");
    }
    // The monitor and storage have no allowed put: give their puts time to cross.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut delivered = Vec::new();
    for (what, _, key, seen) in &forbidden {
        if seen.tagged(what) || all.tagged(what) || mon_seen.tagged(what) {
            delivered.push(format!("{what} ({key})"));
        }
    }
    assert!(
        delivered.is_empty(),
        "forbidden flows delivered: {delivered:?}"
    );
    // Storage answers the trainer and monitors, and nobody else.
    let node_dir = temp("matrix-storage");
    let mut scfg = wakeline_storage::service::StorageConfig::new(node_dir.clone());
    scfg.node = "lab".into();
    let stop = Shutdown::new();
    let storage_task = {
        let (s, f) = (storage.clone(), stop.clone());
        tokio::spawn(async move { wakeline_storage::service::run(scfg, &s, f).await })
    };
    let index = "wakeline/storage/lab/trials/index";
    let replies = |s: zenoh::Session| async move {
        let r = s
            .get(index)
            .timeout(Duration::from_secs(3))
            .await
            .expect("get");
        let mut n = 0;
        while let Ok(reply) = r.recv_async().await {
            n += usize::from(reply.result().is_ok());
        }
        n
    };
    // The queryable is declared a moment after the service starts.
    let t0 = Instant::now();
    while replies(trainer.clone()).await == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "storage never answered the trainer"
        );
    }
    let queries = [
        ("trainer", &trainer, true),
        ("monitor", &monitor_s, true),
        ("robot r1", &robot1, false),
        ("estimator r1", &est1, false),
        ("controller", &controller, false),
    ];
    for (who, s, allowed) in &queries {
        let n = replies((*s).clone()).await;
        assert_eq!(n > 0, *allowed, "{who} asking storage's index: {n} replies");
    }
    // The training farm: a worker answers the trainer's jobs and nobody else's; the trainer
    // sees its token, and a robot cannot pose as a worker.
    let worker = client(&files, "worker").await;
    let job_key = "wakeline/farm/lab/job/w1";
    let _jobs = worker
        .declare_queryable(job_key)
        .callback(|q| {
            let _ = q.reply(q.key_expr().clone(), "result").wait();
        })
        .await
        .expect("the worker's queryable");
    let _token = worker
        .liveliness()
        .declare_token("wakeline/farm/lab/worker/w1/2")
        .await
        .expect("the worker's token");
    let _forged = robot1
        .liveliness()
        .declare_token("wakeline/farm/lab/worker/r1/64")
        .await;
    let answered = |s: zenoh::Session| async move {
        let r = s
            .get(job_key)
            .payload("job")
            .timeout(Duration::from_secs(3))
            .await
            .expect("get");
        let mut n = 0;
        while let Ok(reply) = r.recv_async().await {
            n += usize::from(reply.result().is_ok());
        }
        n
    };
    let t0 = Instant::now();
    while answered(trainer.clone()).await == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the worker never answered the trainer"
        );
    }
    for (who, s) in [
        ("monitor", &monitor_s),
        ("robot r1", &robot1),
        ("estimator r1", &est1),
        ("controller", &controller),
    ] {
        assert_eq!(answered((*s).clone()).await, 0, "{who} had a job answered");
    }
    let workers = |s: zenoh::Session| async move {
        let r = s
            .liveliness()
            .get("wakeline/farm/lab/worker/*/*")
            .timeout(Duration::from_secs(3))
            .await
            .expect("liveliness get");
        let mut keys = Vec::new();
        while let Ok(reply) = r.recv_async().await {
            if let Ok(s) = reply.result() {
                keys.push(s.key_expr().as_str().to_owned());
            }
        }
        keys
    };
    let t0 = Instant::now();
    let seen = loop {
        let k = workers(trainer.clone()).await;
        if k.iter().any(|k| k.ends_with("/w1/2")) || t0.elapsed() > Duration::from_secs(20) {
            break k;
        }
    };
    assert_eq!(
        seen,
        ["wakeline/farm/lab/worker/w1/2"],
        "workers the trainer sees"
    );
    let _ = worker.close().await;
    stop.set();
    storage_task.await.expect("joins").expect("storage ran");
    let _ = std::fs::remove_dir_all(&node_dir);
    eprintln!(
        "lab matrix: {} refused connections, {} allowed flows delivered, {} forbidden flows refused, storage queries answered for {} of {} identities (trainer, monitor)",
        refused.len(),
        allowed.len(),
        forbidden.len(),
        queries.iter().filter(|q| q.2).count(),
        queries.len()
    );
    for s in [storage, robot1, est1, controller, trainer, monitor_s] {
        let _ = s.close().await;
    }
}

/// A pressure sample of robot r1 (three sensors, baseline ready).
fn pressure(seq: u64) -> Vec<u8> {
    use wakeline_schema::{PressureSample, SensorReading};
    let sensors = (0..3)
        .map(|k| SensorReading {
            d1: 6_000_000,
            d2: 8_000_000,
            temp_centi_c: 1900,
            pressure_pa: 104_000,
            debiased_pa: ((seq as f32) * 0.05 + k as f32).sin() * 40.0,
            fault: 0,
        })
        .collect();
    encode(&PressureSample {
        seq,
        epoch: 0,
        device_time_us: seq * 20_000,
        host_time_ns: seq * 20_000_000,
        sensors,
        baseline_ready: true,
    })
}

async fn wait_for(what: &str, secs: u64, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The trainer's model reaches an estimator running as `estimator-r1` through the router while
/// robot r1 streams: the estimator refuses an unsigned, a wrongly signed and a tampered record,
/// swaps in the signed one, and estimates every window on both sides of the swap.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_signed_model_reaches_an_estimator_under_its_own_role() {
    use wakeline_model::modelfile;
    use wakeline_schema::Estimate;
    use wakeline_trust::{Signer, TrustSet};
    let port = lab_port(1);
    let files = make_lab("swap", port);
    let _router = start_router(&files);
    wait_router(&files).await;
    let dev = wakeline_model::cpu();
    let trainer_key = Signer::generate("trainer").expect("key");
    let intruder = Signer::generate("intruder").expect("key");
    let est = client(&files, "estimator-r1").await;
    let monitor = client(&files, "monitor").await;
    let statuses: Arc<Mutex<Vec<ServiceStatus>>> = Arc::default();
    let st = statuses.clone();
    let _sub = monitor
        .declare_subscriber("wakeline/r1/status/estimator")
        .callback(move |s| {
            if let Ok(v) = wakeline_schema::decode::<ServiceStatus>(&s.payload().to_bytes()) {
                st.lock().expect("lock").push(v);
            }
        })
        .await
        .expect("status subscriber");
    let estimates: Arc<Mutex<Vec<Estimate>>> = Arc::default();
    let es = estimates.clone();
    let _est_sub = monitor
        .declare_subscriber("wakeline/r1/estimate")
        .callback(move |s| {
            if let Ok(v) = wakeline_schema::decode::<Estimate>(&s.payload().to_bytes()) {
                es.lock().expect("lock").push(v);
            }
        })
        .await
        .expect("estimate subscriber");
    let model = modelfile::shipped(&dev).expect("shipped");
    let (name, sl) = (model.header.name.clone(), model.cfg().sl as u64);
    let mut cfg =
        wakeline_estimator::service::EstimatorConfig::new(RobotId::new("r1").expect("id"));
    cfg.key = "wakeline/r1/all/pressure".into();
    cfg.follow = Some(name.clone());
    cfg.trust = Some(TrustSet::of(&[&trainer_key]));
    cfg.status_interval = Duration::from_millis(100);
    let flag = Shutdown::new();
    let task = {
        let (s, f) = (est.clone(), flag.clone());
        tokio::spawn(async move { wakeline_estimator::service::run(cfg, model, dev, &s, f).await })
    };
    let counter = |name: &str| {
        statuses
            .lock()
            .expect("lock")
            .last()
            .and_then(|s| s.counter(name))
    };
    wait_for("the estimator's status", 30, || {
        counter("models_loaded").is_some()
    })
    .await;
    let robot = client(&files, "robot-r1").await;
    let stream = robot
        .declare_publisher("wakeline/r1/all/pressure")
        .encoding(wakeline_common::encoding::<wakeline_schema::PressureSample>())
        .congestion_control(CongestionControl::Block)
        .await
        .expect("publisher");
    // The estimator's subscription reaches the router a moment after it starts: the first
    // sample is sent until it is received.
    wait_for("the first sample to reach the estimator", 30, || {
        let _ = stream.put(pressure(0)).wait();
        std::thread::sleep(Duration::from_millis(50));
        counter("received").unwrap_or(0) > 0
    })
    .await;
    let half = 300u64;
    for seq in 1..half {
        stream.put(pressure(seq)).wait().expect("put");
    }
    let trainer = client(&files, "trainer").await;
    let base = modelfile::decode(modelfile::SHIPPED).expect("record");
    // The retrained model: another record (its id differs), a release signed by the trainer.
    let mut good = base.clone();
    let now_ms = wakeline_common::unix_ns() / 1_000_000;
    modelfile::stamp_release(
        &mut good,
        modelfile::Release {
            version: now_ms,
            not_after_unix_ms: now_ms + 86_400_000,
        },
    )
    .expect("release");
    let mut wrong = good.clone();
    modelfile::sign(&mut wrong, &intruder).expect("signs");
    let mut tampered = good.clone();
    modelfile::sign(&mut tampered, &trainer_key).expect("signs");
    tampered.header.norm_mean[0] += 5000.0;
    modelfile::sign(&mut good, &trainer_key).expect("signs");
    let key = wakeline_schema::keys::model(&name).expect("key");
    let publish = |r: &ModelRecord| {
        trainer
            .put(&key, encode(r))
            .encoding(wakeline_common::encoding::<ModelRecord>())
            .congestion_control(CongestionControl::Block)
            .wait()
            .expect("put");
    };
    // Unsigned until one is refused (the trainer's first puts may precede the route).
    let t0 = Instant::now();
    while counter("models_refused").unwrap_or(0) == 0 && t0.elapsed() < Duration::from_secs(30) {
        publish(&base);
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let unsigned = counter("models_refused").unwrap_or(0);
    assert!(unsigned >= 1, "an unsigned model is refused");
    for r in [&wrong, &tampered, &good] {
        publish(r);
    }
    wait_for("the signed model to be swapped in", 30, || {
        counter("models_loaded") == Some(1)
    })
    .await;
    for seq in half..2 * half {
        stream.put(pressure(seq)).wait().expect("put");
    }
    // The estimator makes one estimate per full window (its status counts them); the monitor
    // receives them through the router. A zenoh publisher's first puts can precede its route to
    // a subscriber, so the monitor's run must be contiguous from where it starts to the last
    // window, across the swap, not necessarily from the first.
    let expected = 2 * half - (sl - 1);
    let last = 2 * half - 1;
    let t0 = Instant::now();
    loop {
        let got_last = estimates
            .lock()
            .expect("lock")
            .iter()
            .any(|e| e.seq == last);
        if counter("estimates") == Some(expected) && got_last {
            break;
        }
        let n = estimates.lock().expect("lock").len();
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "{n} estimates received; status: received {:?}, estimates {:?} of {expected}, duplicates {:?}, gaps {:?}",
            counter("received"),
            counter("estimates"),
            counter("duplicates"),
            counter("gaps")
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(
        counter("models_refused"),
        Some(unsigned + 2),
        "wrong key and tampered refused"
    );
    flag.set();
    let report = task.await.expect("joins").expect("estimator ran");
    assert_eq!(
        report.counters.estimates, expected,
        "one estimate per full window, none lost"
    );
    let est_list = estimates.lock().expect("lock").clone();
    let new_id = good.header.model_id.clone();
    let after = est_list.iter().filter(|e| e.model_id == new_id).count() as u64;
    let seqs: Vec<u64> = est_list.iter().map(|e| e.seq).collect();
    let first = seqs.first().copied().unwrap_or(last);
    assert!(
        first < half,
        "the monitor's estimates begin before the swap (at {first})"
    );
    assert_eq!(
        seqs,
        (first..=last).collect::<Vec<_>>(),
        "contiguous across the swap"
    );
    assert_eq!(
        after, half,
        "the signed model made every estimate after the swap"
    );
    eprintln!(
        "estimator-r1 under the router: {} samples received ({} repeats of the first), {} estimates (of {expected} full windows: 0 dropped); the monitor received seq {first}..={last} contiguously, {after} by the signed model; models loaded {}, refused {} (unsigned {unsigned}, wrong key 1, tampered 1)",
        report.counters.received,
        report.counters.duplicates,
        report.counters.estimates,
        report.counters.models_loaded,
        report.counters.models_refused
    );
    for s in [est, monitor, trainer, robot] {
        let _ = s.close().await;
    }
}
