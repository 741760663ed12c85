//! Helpers for the workspace integration tests: loopback zenoh sessions on per-test ports and a
//! collecting subscriber, and stopping a service task.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use wakeline_common::ZenohArgs;
use wakeline_schema::{decode_with_encoding, Message};

/// Loopback port for a test: distinct per test name and per process, so parallel tests and
/// parallel CI runs do not collide.
pub fn port(offset: u16) -> u16 {
    // Below the ephemeral range (32768+), so no outgoing connection can hold the port.
    20_000 + ((std::process::id() % 500) as u16) * 20 + offset
}

pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A peer session listening on `port`.
pub async fn listener(port: u16) -> zenoh::Session {
    ZenohArgs::loopback(vec![endpoint(port)], vec![])
        .open()
        .await
        .expect("open listening session")
}

/// A peer session connected to `port`, waiting until the link is up.
pub async fn connector(port: u16) -> zenoh::Session {
    let s = ZenohArgs::loopback(vec![], vec![endpoint(port)])
        .open()
        .await
        .expect("open connecting session");
    wakeline_common::wait_for_peers(&s, 1, Duration::from_secs(10))
        .await
        .expect("peer connected");
    s
}

/// Collects every decodable message of type M on a key expression; counts the rest.
#[derive(Debug)]
pub struct Collector<M> {
    pub items: Arc<Mutex<Vec<M>>>,
    pub malformed: Arc<Mutex<u64>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl<M: Message + Send + 'static> Collector<M> {
    pub async fn new(session: &zenoh::Session, key: &str) -> Self {
        let items = Arc::new(Mutex::new(Vec::new()));
        let malformed = Arc::new(Mutex::new(0));
        let (i, m) = (items.clone(), malformed.clone());
        let sub = session
            .declare_subscriber(key.to_owned())
            .callback(move |s| {
                match decode_with_encoding::<M>(&s.encoding().to_string(), &s.payload().to_bytes())
                {
                    Ok(v) => i.lock().expect("lock").push(v),
                    Err(_) => *m.lock().expect("lock") += 1,
                }
            })
            .await
            .expect("subscribe");
        Self {
            items,
            malformed,
            _sub: sub,
        }
    }

    pub fn len(&self) -> usize {
        self.items.lock().expect("lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How many collected messages satisfy `f` (without taking them).
    pub fn count(&self, f: impl Fn(&M) -> bool) -> usize {
        self.items
            .lock()
            .expect("lock")
            .iter()
            .filter(|m| f(m))
            .count()
    }

    pub fn take(&self) -> Vec<M> {
        std::mem::take(&mut *self.items.lock().expect("lock"))
    }

    /// The newest collected message.
    pub fn last(&self) -> Option<M>
    where
        M: Clone,
    {
        self.items.lock().expect("lock").last().cloned()
    }
}

impl Collector<wakeline_schema::ServiceStatus> {
    /// A counter of the newest status (0 before the first, or when it has no such counter).
    pub fn last_counter(&self, name: &str) -> u64 {
        self.last().and_then(|s| s.counter(name)).unwrap_or(0)
    }
}

/// Waits until `session` sees the liveliness token `key` (a service declares it once it listens),
/// for at most `timeout`; panics after that.
pub async fn wait_alive(session: &zenoh::Session, key: &str, timeout: Duration) {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let replies = session
            .liveliness()
            .get(key)
            .timeout(Duration::from_secs(1))
            .await
            .expect("liveliness get");
        if let Ok(r) = replies.recv_async().await {
            if r.result().is_ok() {
                return;
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "{key} never became alive"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Polls `cond` every 20 ms until it holds or `timeout` passes.
pub async fn wait_until(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = tokio::time::Instant::now() + timeout;
    while tokio::time::Instant::now() < deadline {
        if cond() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    cond()
}

/// A service task with its shutdown flag: sets the flag and waits (10 s at most) for its result.
pub async fn stop_service<T>(
    flag: &wakeline_common::Shutdown,
    task: tokio::task::JoinHandle<anyhow::Result<T>>,
    what: &str,
) -> T {
    flag.set();
    match tokio::time::timeout(Duration::from_secs(10), task).await {
        Ok(Ok(Ok(v))) => v,
        Ok(Ok(Err(e))) => panic!("{what} failed: {e:#}"),
        Ok(Err(e)) => panic!("{what} task: {e}"),
        Err(_) => panic!("{what} did not stop within 10 s"),
    }
}

/// A pressure sample of three sensors (a slow sine, baseline ready) encoded for the wire; `bad`
/// puts a value and fault flags on the second sensor.
pub fn synthetic_pressure(seq: u64, bad: Option<(f32, u8)>) -> Vec<u8> {
    use wakeline_schema::SensorReading;
    let mut sensors: Vec<SensorReading> = (0..3)
        .map(|k| SensorReading {
            d1: 6_000_000,
            d2: 8_000_000,
            temp_centi_c: 1900,
            pressure_pa: 104_000,
            debiased_pa: ((seq as f32) * 0.05 + k as f32).sin() * 40.0,
            fault: 0,
        })
        .collect();
    if let Some((v, f)) = bad {
        sensors[1].debiased_pa = v;
        sensors[1].fault = f;
    }
    wakeline_schema::encode(&wakeline_schema::PressureSample {
        seq,
        epoch: 0,
        device_time_us: seq.wrapping_mul(20_000),
        host_time_ns: seq.wrapping_mul(20_000_000),
        sensors,
        baseline_ready: true,
    })
}

/// An estimate for `robot` that decodes and is plausible (what an estimator would put).
pub fn an_estimate(robot: &str) -> wakeline_schema::Estimate {
    let p = wakeline_estimate::Prediction {
        x_norm: 0.0,
        speed_probs: vec![0.2; 5],
        direction_probs: vec![0.5; 2],
        in_range: None,
    };
    wakeline_schema::Estimate {
        robot: robot.into(),
        epoch: 0,
        seq: 1,
        host_time_ns: 1,
        fused: wakeline_estimate::single_state(&p, 120.0),
        single: wakeline_estimate::single_state(&p, 120.0),
        pass: wakeline_schema::PassEstimate::unknown(5, 2),
        x_reliable: false,
        speed_classes_mm_min: vec![400.0, 500.0, 600.0, 700.0, 800.0],
        model_id: "m".into(),
        latency_us: 1,
        node: "estimator".into(),
    }
}
