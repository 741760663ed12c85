//! Attacks on the training loop (record → train → sign → publish → swap), one test per row of
//! the issue that found them, each built from the scenario as it was tried from outside: a lab
//! router with the shipped ACL (in process), the services in process, and an attacker that is a
//! plain zenoh client holding one identity's credentials.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;
use wakeline_common::Shutdown;
use wakeline_estimator::service::{self as estimator, EstimatorConfig};
use wakeline_model::modelfile;
use wakeline_router::lab::{self, LabFiles, LabSpec};
use wakeline_schema::{
    encode, encoding_string, Estimate, ModelRecord, PressureSample, RangeSample, RobotId,
    ServiceStatus, TrialEvent, TrialEventKind,
};
use wakeline_storage::service::{self as storage, StorageConfig};
use wakeline_tests::{
    an_estimate, connector, listener, port, stop_service, wait_alive, wait_until, Collector,
};
use wakeline_trainer::Trial;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use wakeline_model::cpu;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("wakeline-attacks-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmpdir");
    d
}

// ---- the lab: router in process, clients with the generated configs ----

fn make_lab(name: &str, port: u16) -> LabFiles {
    let spec = LabSpec {
        robots: vec![
            RobotId::new("r1").expect("id"),
            RobotId::new("r2").expect("id"),
        ],
        hosts: vec!["localhost".into()],
        port,
        install_dir: None,
        days: lab::DEFAULT_DAYS,
    };
    lab::generate(&spec, &tmpdir(&format!("lab-{name}"))).expect("generates the lab")
}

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

/// The router in this process, once it accepts the monitor.
async fn start_router(files: &LabFiles) -> zenoh::Session {
    let router = wakeline_router::open(&files.router_config)
        .await
        .expect("the router starts");
    let cfg = config_json(&files.client_config("monitor"));
    let t0 = Instant::now();
    loop {
        match open(&cfg).await {
            Ok(s) => {
                let _ = s.close().await;
                return router;
            }
            Err(e) if t0.elapsed() > Duration::from_secs(30) => {
                panic!("router never listened: {e}")
            }
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

/// Keys (and payloads) a subscriber received from across the router.
#[derive(Clone, Default)]
struct Seen(Arc<Mutex<Vec<(String, Vec<u8>)>>>);

impl Seen {
    fn keys(&self) -> Vec<String> {
        self.0
            .lock()
            .expect("lock")
            .iter()
            .map(|(k, _)| k.clone())
            .collect()
    }
    fn has(&self, key: &str) -> bool {
        self.keys().iter().any(|k| k == key)
    }
    fn tagged(&self, tag: &[u8]) -> bool {
        self.0.lock().expect("lock").iter().any(|(_, p)| p == tag)
    }
}

async fn watch(s: &zenoh::Session, key: &str) -> (zenoh::pubsub::Subscriber<()>, Seen) {
    let seen = Seen::default();
    let inner = seen.clone();
    let sub = s
        .declare_subscriber(key)
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |sample| {
            inner.0.lock().expect("lock").push((
                sample.key_expr().as_str().to_owned(),
                sample.payload().to_bytes().into_owned(),
            ));
        })
        .await
        .expect("declare_subscriber");
    (sub, seen)
}

fn put_tagged(s: &zenoh::Session, key: &str, tag: &[u8]) {
    // A put the ACL refuses is dropped by the router, not an error here.
    let _ = s
        .put(key, tag.to_vec())
        .congestion_control(CongestionControl::Block)
        .wait();
}

/// Puts `tag` on `key` from `s` until `seen` has it (the route is up), or 20 s.
async fn until_tagged(s: &zenoh::Session, key: &str, tag: &[u8], seen: &Seen) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        put_tagged(s, key, tag);
        tokio::time::sleep(Duration::from_millis(100)).await;
        if seen.tagged(tag) {
            return true;
        }
    }
    false
}

/// A lab router in this process with the monitor watching `key` through it.
struct Watched {
    files: LabFiles,
    seen: Seen,
    _router: zenoh::Session,
    _monitor: (zenoh::Session, zenoh::pubsub::Subscriber<()>),
}

async fn lab_watching(name: &str, port: u16, key: &str) -> Watched {
    let files = make_lab(name, port);
    let router = start_router(&files).await;
    let monitor = client(&files, "monitor").await;
    let (sub, seen) = watch(&monitor, key).await;
    Watched {
        files,
        seen,
        _router: router,
        _monitor: (monitor, sub),
    }
}

// ---- row 1: identity is the certificate ----

/// Robot r1's client certificate with the trainer's username and password: the router must
/// not take it for the trainer (its put on the models' key never arrives).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row01_a_certificate_with_another_identitys_password_is_not_that_identity() {
    let lab = lab_watching("row1", port(0), "wakeline/models/**").await;
    let (files, seen) = (&lab.files, &lab.seen);
    // The control: the trainer itself reaches the monitor.
    let trainer = client(&files, "trainer").await;
    assert!(
        until_tagged(&trainer, "wakeline/models/paper-grid", b"trainer", &seen).await,
        "the trainer's own put arrives"
    );
    let mut forged = config_json(&files.client_config("robot-r1"));
    forged["transport"]["auth"] =
        config_json(&files.client_config("trainer"))["transport"]["auth"].clone();
    match open(&forged).await {
        Err(e) => eprintln!("refused at connection: {e}"),
        Ok(s) => {
            for _ in 0..20 {
                put_tagged(&s, "wakeline/models/paper-grid", b"forged");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            assert!(
                !seen.tagged(b"forged"),
                "robot-r1's certificate with the trainer's password put a model"
            );
            let _ = s.close().await;
        }
    }
}

// ---- row 12: what the router host holds, and revocation ----

/// Nothing the router host gets (everything but `offline/`) holds the CA's key or a signing
/// key; a revoked identity's own certificate and password open nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row12_the_router_host_gets_no_ca_or_signing_key_and_a_revoked_identity_is_refused() {
    let files = make_lab("row12", port(11));
    for p in walk(&files.dir) {
        if p.starts_with(files.dir.join("offline")) {
            continue;
        }
        let text = std::fs::read_to_string(&p).unwrap_or_default();
        let name = p.display().to_string();
        assert!(!name.contains("ca-key"), "{name}");
        assert!(
            !text.contains("wakeline-ed25519-secret"),
            "a signing key in {name}"
        );
    }
    assert!(files.dir.join("offline/ca-key.pem").exists());
    assert!(files.dir.join("offline/trainer.key").exists());
    lab::revoke(&files.dir, "robot-r1").expect("revokes");
    let _router = start_router(&files).await;
    let monitor = client(&files, "monitor").await;
    let (_sub, seen) = watch(&monitor, "wakeline/**").await;
    let r2 = client(&files, "robot-r2").await;
    assert!(
        until_tagged(&r2, "wakeline/r2/status/edge", b"r2", &seen).await,
        "an identity not revoked still works"
    );
    let cfg = config_json(&files.client_config("robot-r1"));
    match open(&cfg).await {
        Err(e) => eprintln!("refused at connection: {e}"),
        Ok(s) => {
            for _ in 0..20 {
                put_tagged(&s, "wakeline/r1/status/edge", b"revoked");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            assert!(!seen.tagged(b"revoked"), "a revoked identity's put arrived");
        }
    }
}

// ---- storage in process, fed as the robot's edge would be ----

struct Storage {
    dir: PathBuf,
    stop: Shutdown,
    task: tokio::task::JoinHandle<anyhow::Result<storage::StorageReport>>,
    status: Collector<ServiceStatus>,
}

async fn start_storage(session: &zenoh::Session, watcher: &zenoh::Session, name: &str) -> Storage {
    let dir = tmpdir(name);
    let status = Collector::<ServiceStatus>::new(watcher, "wakeline/storage/lab/status").await;
    let stop = Shutdown::new();
    let mut cfg = StorageConfig::new(dir.clone());
    cfg.node = "lab".into();
    let (s, flag) = (session.clone(), stop.clone());
    let task = tokio::spawn(async move { storage::run(cfg, &s, flag).await });
    wait_alive(
        watcher,
        "wakeline/storage/lab/alive",
        Duration::from_secs(60),
    )
    .await;
    Storage {
        dir,
        stop,
        task,
        status,
    }
}

impl Storage {
    fn counter(&self, name: &str) -> u64 {
        self.status.last_counter(name)
    }
    async fn stop(self) -> (PathBuf, storage::StorageReport) {
        let report = stop_service(&self.stop, self.task, "storage").await;
        (self.dir, report)
    }
}

fn put_msg(s: &zenoh::Session, key: &str, encoding: String, payload: Vec<u8>) {
    s.put(key, payload)
        .encoding(encoding)
        .congestion_control(CongestionControl::Block)
        .wait()
        .expect("put");
}

/// A short simulated trial of robot r1, as its edge puts it.
fn simulated(seed: u64) -> Trial {
    simulated_at(250.0, 800.0, seed)
}

fn simulated_at(y_mm: f64, speed_mm_min: f64, seed: u64) -> Trial {
    let mut p = wakeline_testbed::TestbedParams::default();
    p.trial.repetitions = 1;
    p.trial.still_water_s = 2.0;
    p.trial.spinup_s = 1.0;
    p.trial.speed_mm_min = speed_mm_min;
    p.trial.y_mm = y_mm;
    Trial::simulate(&p, seed).expect("simulates")
}

/// The finished trial files of robot `robot` under `dir`.
fn trial_files(dir: &Path, robot: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join(robot))
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.retain(|p| {
        p.extension().is_some_and(|e| e == "mcap")
            && !p
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("session-"))
    });
    v.sort();
    v
}

// ---- row 2: a key has one type ----

/// An identity allowed on one of r1's keys (the estimator, on its estimate and status keys)
/// puts a RangeSample (x = 150 mm) on the estimate key and a Start (y 300, 800 mm/min) on its
/// status key during r1's trial: neither may become r1's labels or configuration.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row02_a_payload_of_another_type_than_its_key_never_becomes_a_label() {
    let port = port(1);
    let st_session = listener(port).await;
    let edge = connector(port).await;
    let attacker = connector(port).await;
    let st = start_storage(&st_session, &edge, "row2").await;
    let r1 = RobotId::new("r1").expect("id");
    let trial = simulated(21);
    let msgs = trial.wire_messages(&r1);
    let forged_at = msgs.len() / 2;
    for (i, (_, key, enc, payload)) in msgs.iter().enumerate() {
        if i == forged_at {
            let mut fake = trial.range[trial.range.len() / 2].clone();
            fake.x_mm = 150.0;
            put_msg(
                &attacker,
                &r1.estimate(),
                encoding_string::<RangeSample>(),
                encode(&fake),
            );
            let mut start = trial.events[0].clone();
            start.config.y_mm = 300.0;
            start.config.speed_mm_min = 800.0;
            // Earlier than the real Start, so "the earliest Start" would pick it.
            start.host_time_ns = trial.events[0].host_time_ns - 1;
            put_msg(
                &attacker,
                &r1.status("estimator").expect("key"),
                encoding_string::<TrialEvent>(),
                encode(&start),
            );
        }
        put_msg(&edge, key, enc.clone(), payload.clone());
    }
    assert!(
        wait_until(Duration::from_secs(20), || st.counter("wrong_type") >= 2).await,
        "storage counts both forged payloads as of another type than their key's"
    );
    let (dir, _) = st.stop().await;
    let files = trial_files(&dir, "r1");
    assert_eq!(files.len(), 1, "{files:?}");
    let bytes = std::fs::read(&files[0]).expect("trial file");
    // MCAP: every data channel carries its key's type only.
    for m in wakeline_storage::read::messages(&bytes).expect("mcap") {
        if m.is_rejected() {
            continue;
        }
        if let Some(want) = wakeline_schema::topology::type_of_key(&m.topic) {
            assert_eq!(m.ty.as_deref(), Some(want), "{}", m.topic);
        }
    }
    let t = Trial::from_mcap("row2", &bytes).expect("reads");
    // The laser's samples as the edge put them, and nothing else (the forged one has x = 150 mm
    // at a sample where the carriage was elsewhere).
    assert!(t.range == trial.range, "a forged label reached the trial");
    assert_eq!(t.config.y_mm, 250.0);
    assert_eq!(t.config.speed_mm_min, 800.0);
}

// ---- row 3: training survives bad data ----

/// Three trials on storage: one good, one with a NaN reading, and a lone event with a new trial
/// id; a fourth with an Estimate on its pressure key. Pulling trials for training uses every
/// usable one and says why it left the rest out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row03_one_bad_message_never_stops_training_on_the_others() {
    let port = port(2);
    let st_session = listener(port).await;
    let edge = connector(port).await;
    let st = start_storage(&st_session, &edge, "row3").await;
    let r1 = RobotId::new("r1").expect("id");
    let push = |t: &Trial, id: &str, poison: &dyn Fn(&[u8]) -> Option<(String, Vec<u8>)>| {
        let mut t = t.clone();
        for e in &mut t.events {
            e.trial_id = id.to_owned();
        }
        for (_, key, enc, payload) in t.wire_messages(&r1) {
            match poison(&payload) {
                Some((enc, bad)) => put_msg(&edge, &key, enc, bad),
                None => put_msg(&edge, &key, enc, payload),
            }
        }
    };
    let good = simulated(31);
    push(&good, "t-good", &|_| None);
    // One NaN reading (unflagged) in the middle of the trial.
    let mut nan = good.pressure[good.pressure.len() / 2].clone();
    nan.sensors[0].debiased_pa = f32::NAN;
    let nan_bytes = encode(&nan);
    let at = encode(&good.pressure[good.pressure.len() / 2]);
    push(&good, "t-nan", &|p| {
        (p == at.as_slice()).then(|| (encoding_string::<PressureSample>(), nan_bytes.clone()))
    });
    // A second payload type on the pressure key.
    let est = an_estimate("r1");
    let est_bytes = encode(&est);
    let at = encode(&good.pressure[good.pressure.len() / 2 + 1]);
    push(&good, "t-mixed", &|p| {
        (p == at.as_slice()).then(|| (encoding_string::<Estimate>(), est_bytes.clone()))
    });
    // A lone event with a new trial id.
    let mut lone = good.events[1].clone();
    lone.trial_id = "t-lone".into();
    put_msg(
        &edge,
        &r1.trial(),
        encoding_string::<TrialEvent>(),
        encode(&lone),
    );
    let mut stop = lone.clone();
    stop.kind = TrialEventKind::Stop {
        completed: false,
        reason: "probe".into(),
    };
    put_msg(
        &edge,
        &r1.trial(),
        encoding_string::<TrialEvent>(),
        encode(&stop),
    );
    assert!(
        wait_until(Duration::from_secs(30), || st.counter("files_finished")
            >= 4)
        .await,
        "four trial files"
    );
    let client = connector(port).await;
    let (trials, unused) = wakeline_trainer::remote::fetch_trials(&client, "lab", None)
        .await
        .expect("usable trials are pulled despite the bad ones");
    let ids: Vec<&str> = trials.iter().map(|t| t.trial_id.as_str()).collect();
    assert!(
        ids.contains(&"t-good") && ids.contains(&"t-nan") && ids.contains(&"t-mixed"),
        "{ids:?}"
    );
    let nan_trial = trials
        .iter()
        .find(|t| t.trial_id == "t-nan")
        .expect("t-nan");
    assert_eq!(
        nan_trial.pressure.len(),
        good.pressure.len() - 1,
        "the NaN sample is left out"
    );
    assert!(nan_trial
        .pressure
        .iter()
        .all(|p| p.sensors.iter().all(|r| r.debiased_pa.is_finite())));
    let mixed = trials
        .iter()
        .find(|t| t.trial_id == "t-mixed")
        .expect("t-mixed");
    assert_eq!(mixed.pressure.len(), good.pressure.len() - 1);
    assert!(
        unused
            .iter()
            .any(|u| u.origin.contains("t-lone") && u.reason.contains("no pressure")),
        "{unused:?}"
    );
    // Each is a training set: the screen keeps all three.
    let (used, left) =
        wakeline_trainer::data::dataset::screen(trials, &wakeline_model::paper_labels());
    assert_eq!(used.len(), 3, "{left:?}");
    let _ = st.stop().await;
}

// ---- row 4: models have a lifecycle ----

fn signed_release(
    signer: &wakeline_trust::Signer,
    name: &str,
    version: u64,
    not_after: u64,
) -> ModelRecord {
    let mut rec = modelfile::decode(modelfile::SHIPPED).expect("record");
    rec.header.name = name.into();
    rec.header.model_id = modelfile::content_id(&rec);
    modelfile::stamp_release(
        &mut rec,
        modelfile::Release {
            version,
            not_after_unix_ms: not_after,
        },
    )
    .expect("release");
    modelfile::sign(&mut rec, signer).expect("signs");
    rec
}

struct Est {
    stop: Shutdown,
    task: tokio::task::JoinHandle<anyhow::Result<estimator::EstimatorReport>>,
    status: Collector<ServiceStatus>,
}

async fn start_estimator(
    session: &zenoh::Session,
    watcher: &zenoh::Session,
    node: &str,
    follow: &str,
    trust: Option<wakeline_trust::TrustSet>,
    state: Option<PathBuf>,
) -> Est {
    let status =
        Collector::<ServiceStatus>::new(watcher, &format!("wakeline/{node}/status/estimator"))
            .await;
    let model = modelfile::shipped(&cpu()).expect("shipped");
    let stop = Shutdown::new();
    let mut cfg = EstimatorConfig::new(RobotId::new(node).expect("id"));
    cfg.follow = Some(follow.into());
    cfg.trust = trust;
    cfg.model_state = state;
    cfg.status_interval = Duration::from_millis(100);
    let (s, f) = (session.clone(), stop.clone());
    let task = tokio::spawn(async move { estimator::run(cfg, model, cpu(), &s, f).await });
    wait_alive(
        watcher,
        &format!("wakeline/{node}/alive/estimator"),
        Duration::from_secs(60),
    )
    .await;
    Est { stop, task, status }
}

impl Est {
    fn counter(&self, name: &str) -> u64 {
        self.status.last_counter(name)
    }
    async fn until(&self, name: &str, value: u64) -> bool {
        wait_until(Duration::from_secs(30), || self.counter(name) >= value).await
    }
}

fn put_model(s: &zenoh::Session, key: &str, rec: &ModelRecord) {
    put_msg(s, key, encoding_string::<ModelRecord>(), encode(rec));
}

/// With --trust: yesterday's signed record put again, a signed record of another name on the
/// followed key, and an expired one are refused, and so is the old record after a restart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row04_a_signed_model_cannot_be_rolled_back_renamed_or_expired() {
    let port = port(3);
    let est_session = listener(port).await;
    let client = connector(port).await;
    let signer = wakeline_trust::Signer::generate("trainer").expect("key");
    let trust = wakeline_trust::TrustSet::of(&[&signer]);
    let state = tmpdir("row4").join("models.json");
    let key = wakeline_schema::keys::model("paper-grid").expect("key");
    let now = wakeline_common::unix_ns() / 1_000_000;
    let year = 365 * 86_400_000;
    let yesterday = signed_release(&signer, "paper-grid", now - 86_400_000, now + year);
    let today = signed_release(&signer, "paper-grid", now, now + year);
    let other = signed_release(&signer, "experiment", now + 1, now + year);
    let expired = signed_release(&signer, "paper-grid", now + 2, now - 1);

    let est = start_estimator(
        &est_session,
        &client,
        "est-row4",
        "paper-grid",
        Some(trust.clone()),
        Some(state.clone()),
    )
    .await;
    put_model(&client, &key, &yesterday);
    assert!(
        est.until("models_loaded", 1).await,
        "yesterday's release loads first"
    );
    put_model(&client, &key, &today);
    assert!(est.until("models_loaded", 2).await, "today's release loads");
    put_model(&client, &key, &yesterday);
    put_model(&client, &key, &other);
    put_model(&client, &key, &expired);
    assert!(
        est.until("models_refused", 3).await,
        "rollback, other name and expired refused"
    );
    assert_eq!(est.counter("models_loaded"), 2);
    assert_eq!(est.counter("trust_off"), 0);
    let _ = stop_service(&est.stop, est.task, "estimator").await;

    // A restart keeps what it has run.
    let est = start_estimator(
        &est_session,
        &client,
        "est-row4-again",
        "paper-grid",
        Some(trust),
        Some(state),
    )
    .await;
    put_model(&client, &key, &yesterday);
    put_model(&client, &key, &today);
    assert!(
        est.until("models_refused", 2).await,
        "both refused after the restart"
    );
    // It runs the newest release it ran before, not its older start-up model.
    let running = est.status.last().map(|s| s.state).unwrap_or_default();
    assert!(
        running.contains(&format!("model={}", today.header.model_id)),
        "{running}"
    );
    assert_eq!(est.counter("models_loaded"), 0);
    let _ = stop_service(&est.stop, est.task, "estimator").await;
}

/// Without --trust the status says so; a record over the size limit is refused undecoded.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row04_without_trust_the_status_says_so_and_huge_records_are_refused() {
    let port = port(4);
    let est_session = listener(port).await;
    let client = connector(port).await;
    let est = start_estimator(&est_session, &client, "est-row4b", "paper-grid", None, None).await;
    let last = |est: &Est| est.status.last();
    assert!(
        wait_until(Duration::from_secs(30), || last(&est)
            .is_some_and(|s| s.counter("trust_off") == Some(1)))
        .await,
        "the status says the estimator runs without --trust"
    );
    let key = wakeline_schema::keys::model("paper-grid").expect("key");
    put_msg(
        &client,
        &key,
        encoding_string::<ModelRecord>(),
        vec![0u8; wakeline_estimator::gate::DEFAULT_MAX_MODEL_BYTES + 1],
    );
    assert!(est.until("models_refused", 1).await);
    // Refused for its size, before anything decoded it.
    let state = last(&est).map(|s| s.state).unwrap_or_default();
    assert!(state.contains("over the limit"), "{state}");
    let _ = stop_service(&est.stop, est.task, "estimator").await;
}

// ---- row 5: replay guards persist ----

/// A signed trial event obeyed, the edge restarted, the captured event put again: refused.
#[test]
fn row05_a_captured_trial_event_is_refused_after_the_edge_restarts() {
    use wakeline_edge::trial_gate::TrialGate;
    let controller = wakeline_trust::Signer::generate("controller").expect("key");
    let trust = wakeline_trust::TrustSet::of(&[&controller]);
    let state = tmpdir("row5").join("edge-r1-trial-gate.json");
    let key = RobotId::new("r1").expect("id").trial();
    let now = wakeline_common::unix_ns();
    let mut ev = simulated(5).events[0].clone();
    ev.host_time_ns = now;
    let payload = encode(&ev);
    let sig = controller.attachment(
        wakeline_trust::TRIAL_DOMAIN,
        &wakeline_trust::trial_message(&key, &payload),
    );
    let enc = encoding_string::<TrialEvent>();
    let gate = |state: &Path| {
        TrialGate::new(Some(trust.clone()), Duration::from_secs(30))
            .with_state(state.to_owned())
            .expect("state")
    };
    let mut running = gate(&state);
    assert!(running.admit(&key, &enc, &payload, Some(&sig), now).is_ok());
    assert!(running
        .admit(&key, &enc, &payload, Some(&sig), now)
        .is_err());
    // The restart, 7.3 s after signing.
    let mut restarted = gate(&state);
    let why = restarted
        .admit(&key, &enc, &payload, Some(&sig), now + 7_300_000_000)
        .expect_err("replayed after a restart");
    assert!(why.contains("replayed"), "{why}");
}

// ---- row 6: trials continue by identity ----

/// Storage is killed during trial t1; t1's Stop and t2's Start are lost; t2 runs while storage
/// comes back. The result is two trials, each with its own configuration, and no continuation
/// of t1 holding t2's samples.
#[test]
fn row06_a_trial_that_began_while_storage_was_down_is_not_the_old_trials_continuation() {
    use wakeline_storage::index::{self, FileStatus};
    use wakeline_storage::record::Recorder;
    let dir = tmpdir("row6");
    let r1 = RobotId::new("r1").expect("id");
    let rename = |mut t: Trial, id: &str| {
        for e in &mut t.events {
            e.trial_id = id.to_owned();
        }
        t
    };
    let t1 = rename(simulated_at(250.0, 800.0, 61), "t1");
    let t2 = rename(simulated_at(300.0, 600.0, 62), "t2");
    let m1 = t1.wire_messages(&r1);
    let mut rec = Recorder::new(&dir);
    for (t, key, enc, payload) in &m1[..m1.len() / 2] {
        rec.record(key, enc, payload, *t);
    }
    rec.flush();
    // SIGKILL: nothing is finished.
    std::mem::forget(rec);
    let interrupted: Vec<_> = wakeline_storage::recover::recover_all(&dir)
        .into_iter()
        .filter_map(|r| r.interrupted)
        .collect();
    assert_eq!(interrupted.len(), 1);
    let mut rec = Recorder::new(&dir);
    rec.resume(interrupted);
    // t2's Start is lost; its samples come first, within a minute of t1's last message.
    let last = m1[m1.len() / 2 - 1].0;
    let m2 = t2.wire_messages(&r1);
    let first = m2[0].0;
    for (t, key, enc, payload) in m2
        .iter()
        .filter(|m| !(m.1 == r1.trial() && m.3 == encode(&t2.events[0])))
    {
        rec.record(key, enc, payload, last + (t - first) + 1_000_000);
    }
    rec.finish_all();
    let entries = index::scan(&dir);
    let trials: Vec<_> = entries.iter().filter(|e| e.is_trial).collect();
    let names: Vec<&str> = trials.iter().map(|e| e.name.as_str()).collect();
    assert!(
        entries.iter().all(|e| e.continues.is_none()),
        "a continuation of t1: {names:?}"
    );
    assert_eq!(names.len(), 2, "{names:?}");
    let t1e = trials.iter().find(|e| e.name == "t1").expect("t1");
    assert_eq!(t1e.status, FileStatus::Recovered);
    let t2e = trials.iter().find(|e| e.name == "t2").expect("t2");
    let read = |e: &index::TrialEntry| {
        Trial::from_mcap(&e.file, &std::fs::read(dir.join(&e.file)).expect("file")).expect("trial")
    };
    let (a, b) = (read(t1e), read(t2e));
    assert_eq!((a.config.y_mm, a.config.speed_mm_min), (250.0, 800.0));
    assert_eq!((b.config.y_mm, b.config.speed_mm_min), (300.0, 600.0));
    assert!(
        b.pressure.len() > t2.pressure.len() / 2,
        "t2 holds its samples from its first event on"
    );
}

// ---- row 7: limits ----

/// A 100 MiB put through the lab router does not reach a subscriber; a small one does.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row07_the_router_drops_a_message_over_its_limit() {
    let lab = lab_watching("row7", port(12), "wakeline/**").await;
    let (files, seen) = (&lab.files, &lab.seen);
    let robot = client(&files, "robot-r1").await;
    assert!(
        until_tagged(&robot, "wakeline/r1/status/edge", b"small", &seen).await,
        "a small put arrives"
    );
    let huge = vec![0x5au8; 100 << 20];
    put_tagged(&robot, "wakeline/r1/all/pressure", &huge);
    // Something after it, so the huge one has had its chance to arrive first.
    assert!(until_tagged(&robot, "wakeline/r1/status/edge", b"after", &seen).await);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let big = seen
        .0
        .lock()
        .expect("lock")
        .iter()
        .map(|(_, p)| p.len())
        .max()
        .unwrap_or(0);
    assert!(big < 1 << 20, "a {big}-byte message passed the router");
}

/// Payloads far larger than any sample on a robot's pressure key are dropped and counted by
/// storage, never written into a file.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row07_storage_refuses_oversized_payloads() {
    let port = port(5);
    let st_session = listener(port).await;
    let edge = connector(port).await;
    let st = start_storage(&st_session, &edge, "row7").await;
    let r1 = RobotId::new("r1").expect("id");
    for _ in 0..4 {
        put_msg(
            &edge,
            &r1.pressure(),
            encoding_string::<PressureSample>(),
            vec![7u8; 4 << 20],
        );
    }
    // A sample after them: once it is recorded, the large ones have been dealt with.
    put_msg(
        &edge,
        &r1.pressure(),
        encoding_string::<PressureSample>(),
        sample(1),
    );
    assert!(
        wait_until(Duration::from_secs(30), || st.counter("recorded") >= 1).await,
        "the sample after them is recorded"
    );
    assert_eq!(st.counter("oversize"), 4);
    let (dir, _) = st.stop().await;
    let total: u64 = walk(&dir)
        .iter()
        .filter_map(|p| std::fs::metadata(p).ok())
        .map(|m| m.len())
        .sum();
    assert!(total < 1 << 20, "{total} bytes on disk");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}

// ---- row 8: wildcards ----

/// Robot r1 puts on wildcard key expressions over its own keys: nothing reaches the monitor,
/// and storage records none of it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row08_puts_on_wildcard_key_expressions_reach_nobody() {
    let lab = lab_watching("row8", port(6), "wakeline/**").await;
    let (files, seen) = (&lab.files, &lab.seen);
    let robot = client(&files, "robot-r1").await;
    assert!(
        until_tagged(&robot, "wakeline/r1/status/edge", b"control", &seen).await,
        "the robot's own key reaches the monitor"
    );
    let wild = [
        "wakeline/r1/*",
        "wakeline/r1/**",
        "wakeline/r1/est$*",
        "wakeline/r1/*/lateral",
    ];
    for _ in 0..10 {
        for k in wild {
            put_tagged(&robot, k, b"wild");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let reached: Vec<String> = seen
        .keys()
        .into_iter()
        .filter(|k| k.contains('*') || k.contains('$'))
        .collect();
    assert!(reached.is_empty(), "reached the monitor: {reached:?}");
}

/// Storage, whatever the router let through, records no sample put on a wildcard.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row08_storage_records_nothing_put_on_a_wildcard() {
    let port = port(7);
    let st_session = listener(port).await;
    let edge = connector(port).await;
    let st = start_storage(&st_session, &edge, "row8").await;
    let r1 = RobotId::new("r1").expect("id");
    let trial = simulated(41);
    let sample = encode(&trial.range[0]);
    for k in ["wakeline/r1/*", "wakeline/r1/**", "wakeline/r1/all/ran$*"] {
        put_msg(&edge, k, encoding_string::<RangeSample>(), sample.clone());
    }
    assert!(
        wait_until(Duration::from_secs(20), || st.counter("wildcard") >= 3).await,
        "counted"
    );
    let (dir, report) = st.stop().await;
    assert_eq!(report.counters.recorded, 0);
    assert!(walk(&dir)
        .iter()
        .all(|p| !p.to_string_lossy().contains(r1.as_str())));
}

// ---- row 9: sequence numbers ----

fn sample(seq: u64) -> Vec<u8> {
    wakeline_tests::synthetic_pressure(seq, None)
}

/// One sample with seq 2^64−1 in a robot's stream: the estimator goes on estimating.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row09_one_forged_sequence_number_does_not_wedge_a_stream() {
    let port = port(8);
    let est_session = listener(port).await;
    let client = connector(port).await;
    let robot = RobotId::new("rseq").expect("id");
    let estimates = Collector::<Estimate>::new(&client, &robot.estimate()).await;
    let est = start_estimator(&est_session, &client, "est-row9", "paper-grid", None, None).await;
    let sl = modelfile::shipped(&cpu()).expect("shipped").cfg().sl as u64;
    let enc = encoding_string::<PressureSample>();
    for seq in 0..200 {
        put_msg(&client, &robot.pressure(), enc.clone(), sample(seq));
        if seq == 100 {
            put_msg(&client, &robot.pressure(), enc.clone(), sample(u64::MAX));
        }
    }
    let expected = 200 - (sl - 1);
    assert!(
        wait_until(Duration::from_secs(60), || estimates.len() as u64
            >= expected)
        .await,
        "{} of {expected} estimates",
        estimates.len()
    );
    assert!(est.until("seq_outliers", 1).await);
    let _ = stop_service(&est.stop, est.task, "estimator").await;
    let got = estimates.take();
    assert_eq!(got.len() as u64, expected);
    assert!(got.iter().all(|e| e.seq < 200));
}

// ---- row 10: what a consumer shows ----

/// An Estimate on r1's edge status key, and a status whose strings carry terminal escape
/// sequences: storage refuses both as data.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row10_storage_refuses_a_mistyped_status_and_escape_sequences() {
    let port = port(9);
    let st_session = listener(port).await;
    let edge = connector(port).await;
    let st = start_storage(&st_session, &edge, "row10").await;
    let r1 = RobotId::new("r1").expect("id");
    let key = r1.status("edge").expect("key");
    let est = an_estimate("r1");
    put_msg(&edge, &key, encoding_string::<Estimate>(), encode(&est));
    let status = ServiceStatus {
        service: "edge".into(),
        node: "r1\u{1b}[2J\u{1b}[31m".into(),
        uptime_ms: 1,
        host_time_ns: 1,
        state: "streaming".into(),
        counters: vec![],
    };
    put_msg(
        &edge,
        &key,
        encoding_string::<ServiceStatus>(),
        encode(&status),
    );
    assert!(
        wait_until(Duration::from_secs(20), || st.counter("wrong_type") >= 1
            && st.counter("implausible") >= 1)
        .await,
        "both counted"
    );
    let (_, report) = st.stop().await;
    assert_eq!(report.counters.recorded, 0);
}

// ---- row 11: liveliness is an identity's ----

/// Robot r1 declares the liveliness token of r1's estimator: nobody sees it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn row11_a_robot_cannot_declare_an_estimators_liveliness() {
    let files = make_lab("row11", port(10));
    let _router = start_router(&files).await;
    let robot = client(&files, "robot-r1").await;
    // The tokens exist before the formation service starts, as when it is restarted.
    let _own = robot
        .liveliness()
        .declare_token("wakeline/r1/alive/edge")
        .await
        .expect("token");
    let _forged = robot
        .liveliness()
        .declare_token("wakeline/r1/alive/estimator")
        .await;
    let formation = client(&files, "formation").await;
    let seen = Seen::default();
    let inner = seen.clone();
    // As the formation service subscribes: with the tokens already alive (history).
    let _sub = formation
        .liveliness()
        .declare_subscriber("wakeline/*/alive/*")
        .history(true)
        .callback(move |s| {
            inner
                .0
                .lock()
                .expect("lock")
                .push((s.key_expr().as_str().to_owned(), Vec::new()));
        })
        .await
        .expect("liveliness subscriber");
    assert!(
        wait_until(Duration::from_secs(20), || seen
            .has("wakeline/r1/alive/edge"))
        .await,
        "the robot's own token is seen"
    );
    let later = robot
        .liveliness()
        .declare_token("wakeline/r1/alive/estimator")
        .await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    // And a query, as a monitor asks who is alive.
    let replies = formation
        .liveliness()
        .get("wakeline/*/alive/*")
        .timeout(Duration::from_secs(3))
        .await
        .expect("liveliness query");
    let mut answered = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            answered.push(s.key_expr().as_str().to_owned());
        }
    }
    drop(later);
    assert!(
        !seen.has("wakeline/r1/alive/estimator"),
        "{:?}",
        seen.keys()
    );
    assert!(
        !answered.iter().any(|k| k == "wakeline/r1/alive/estimator"),
        "{answered:?}"
    );
}
