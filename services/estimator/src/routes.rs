//! What the estimator declares to its zenoh session for each robot, so that the robot's
//! samples and estimates find their routes cached, and how an estimate is put on its key.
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

/// The robot's estimate key, undeclared: for a robot the declarer has not reached yet (zenoh
/// finds its route by the key's name) or one past the table's bound.
pub fn by_name(robot: &RobotId) -> zenoh::Result<KeyExpr<'static>> {
    KeyExpr::new(robot.estimate())
}

/// Encodes and puts `est` on `key` (blocking when the link is congested: back-pressure, not
/// loss).
pub fn put(
    session: &zenoh::Session,
    key: &KeyExpr<'static>,
    encoding: &Encoding,
    est: &Estimate,
) -> zenoh::Result<()> {
    session
        .put(key, wakeline_schema::encode(est))
        .encoding(encoding.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
}

/// How long each of a robot's declarations took.
#[derive(Debug, Clone, Copy, Default)]
pub struct DeclareTimes {
    pub pressure: Duration,
    pub estimate: Duration,
}

/// The key expressions declared for the robots met so far, at most `max` of each.
#[derive(Debug)]
pub struct RobotKeys {
    pressure: KnownKeys,
    estimate: KnownKeys,
}

impl RobotKeys {
    /// Tables of at most `max` keys each.
    pub fn new(max: usize) -> Self {
        Self {
            pressure: KnownKeys::new(max),
            estimate: KnownKeys::new(max),
        }
    }

    /// Declares the robot's pressure key (`pressure_key`, the key its samples came on) and its
    /// estimate key; the declared estimate key to put its estimates on, `None` when it could
    /// not be declared (the table is full, or zenoh refused it: the robot's estimates then go
    /// by name), and how long each declaration took.
    pub fn declare(
        &mut self,
        session: &zenoh::Session,
        robot: &RobotId,
        pressure_key: &str,
    ) -> (Option<KeyExpr<'static>>, DeclareTimes) {
        let t0 = Instant::now();
        let _ = self.pressure.learn(session, pressure_key);
        let t1 = Instant::now();
        let ke = self.estimate.learn(session, &robot.estimate());
        let times = DeclareTimes {
            pressure: t1 - t0,
            estimate: t1.elapsed(),
        };
        (ke, times)
    }
}
