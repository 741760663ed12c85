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
