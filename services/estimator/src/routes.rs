//! What the estimator declares to its zenoh session for each robot, so that the robot's
//! samples and estimates find their routes cached, and how an estimate is put on its route.
//!
//! zenoh caches a key's routes on the key's resource in the session's routing tables; only a
//! declared key has one (see [`wakeline_common::KnownKeys`]). Per robot the estimator declares
//! its pressure key expression (the samples arriving on it) and its estimate key expression
//! (the estimates it puts), and puts each estimate with `session.put` on the declared one. It
//! used to declare an estimate publisher per robot as well: a publisher adds nothing to the put's
//! route (both go through the session's one `put` path), but its declaration sends an interest to
//! every connected peer, each of which answers with its matching subscribers, and the session
//! looks for a twin among all its publishers first; `benches/declarations.rs` measures both.

use std::time::{Duration, Instant};

use wakeline_common::KnownKeys;
use wakeline_schema::{Estimate, RobotId};
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Where a robot's estimates are put.
#[derive(Debug)]
pub enum Route {
    /// The declared estimate key expression, put on by the session.
    Key(KeyExpr<'static>),
    /// An estimate publisher declared on it (the `publishers` variant, measured by the bench).
    Publisher(zenoh::pubsub::Publisher<'static>),
}

impl Route {
    /// An undeclared key expression: the estimate of a robot the declarer has not reached yet
    /// (zenoh finds its route by the key's name) or of one past the table's bound.
    pub fn by_name(robot: &RobotId) -> zenoh::Result<Self> {
        Ok(Self::Key(KeyExpr::new(robot.estimate())?))
    }

    /// Encodes and puts `est` (blocking when the link is congested: back-pressure, not loss).
    pub fn put(
        &self,
        session: &zenoh::Session,
        encoding: &Encoding,
        est: &Estimate,
    ) -> zenoh::Result<()> {
        let bytes = wakeline_schema::encode(est);
        match self {
            Self::Key(ke) => session
                .put(ke, bytes)
                .encoding(encoding.clone())
                .congestion_control(CongestionControl::Block)
                .wait(),
            Self::Publisher(p) => p.put(bytes).wait(),
        }
    }
}

/// How long each of a robot's declarations took.
#[derive(Debug, Clone, Copy, Default)]
pub struct DeclareTimes {
    pub pressure: Duration,
    pub estimate: Duration,
    pub publisher: Duration,
}

/// The key expressions declared for the robots met so far, at most `max` of each.
#[derive(Debug)]
pub struct RobotKeys {
    pressure: KnownKeys,
    estimate: KnownKeys,
    publishers: bool,
}

impl RobotKeys {
    /// Tables of at most `max` keys each; with `publishers`, an estimate publisher is declared
    /// for each robot as well (what the service did before; kept for the bench's comparison).
    pub fn new(max: usize, publishers: bool) -> Self {
        Self {
            pressure: KnownKeys::new(max),
            estimate: KnownKeys::new(max),
            publishers,
        }
    }

    /// Declares the robot's pressure key (`pressure_key`, the key its samples came on) and its
    /// estimate key; the route to put its estimates on, `None` when the estimate key could not
    /// be declared (the table is full, or zenoh refused it: the robot's estimates then go by
    /// name), and how long each declaration took.
    pub fn declare(
        &mut self,
        session: &zenoh::Session,
        robot: &RobotId,
        pressure_key: &str,
    ) -> (Option<Route>, DeclareTimes) {
        let t0 = Instant::now();
        let _ = self.pressure.learn(session, pressure_key);
        let t1 = Instant::now();
        let ke = self.estimate.learn(session, &robot.estimate());
        let t2 = Instant::now();
        let route = match ke {
            Some(ke) if self.publishers => match session
                .declare_publisher(ke.clone())
                .encoding(wakeline_common::encoding::<Estimate>())
                .congestion_control(CongestionControl::Block)
                .wait()
            {
                Ok(p) => Some(Route::Publisher(p)),
                Err(e) => {
                    tracing::warn!(error = %e, robot = %robot, "cannot declare an estimate publisher");
                    Some(Route::Key(ke))
                }
            },
            Some(ke) => Some(Route::Key(ke)),
            None => None,
        };
        let times = DeclareTimes {
            pressure: t1 - t0,
            estimate: t2 - t1,
            publisher: t2.elapsed(),
        };
        (route, times)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn estimate(robot: &str) -> Estimate {
        let p = wakeline_estimate::Prediction {
            x_norm: 0.0,
            speed_probs: vec![0.2; 5],
            direction_probs: vec![0.5; 2],
        };
        Estimate {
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

    /// The first robot gets its declared estimate key; the second, past a table of one, gets no
    /// route, and its estimate put by name arrives all the same, each on its own robot's key.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_robot_past_the_bound_is_put_by_name_and_still_arrives() {
        let session = wakeline_common::ZenohArgs::loopback(vec![], vec![])
            .open()
            .await
            .expect("session");
        let (tx, rx) = std::sync::mpsc::channel();
        let _sub = session
            .declare_subscriber("wakeline/*/estimate")
            .callback(move |s| {
                let est = wakeline_schema::decode::<Estimate>(&s.payload().to_bytes()).ok();
                let _ = tx.send((s.key_expr().as_str().to_owned(), est.map(|e| e.robot)));
            })
            .await
            .expect("subscribe");
        let mut keys = RobotKeys::new(1, false);
        let (a, b) = (
            RobotId::new("a").expect("id"),
            RobotId::new("b").expect("id"),
        );
        let (ra, _) = keys.declare(&session, &a, &a.pressure());
        let (rb, _) = keys.declare(&session, &b, &b.pressure());
        let ra = ra.expect("the first robot's estimate key is declared");
        assert!(matches!(&ra, Route::Key(k) if k.as_str() == "wakeline/a/estimate"));
        assert!(
            rb.is_none(),
            "a table of one has no room for the second robot"
        );
        let rb = Route::by_name(&b).expect("a valid key");
        let enc = wakeline_common::encoding::<Estimate>();
        ra.put(&session, &enc, &estimate("a")).expect("put a");
        rb.put(&session, &enc, &estimate("b")).expect("put b");
        let mut got: Vec<_> = (0..2)
            .map(|_| {
                rx.recv_timeout(std::time::Duration::from_secs(5))
                    .expect("an estimate arrives")
            })
            .collect();
        got.sort();
        assert_eq!(
            got,
            vec![
                ("wakeline/a/estimate".to_owned(), Some("a".to_owned())),
                ("wakeline/b/estimate".to_owned(), Some("b".to_owned())),
            ]
        );
        let _ = session.close().await;
    }
}
