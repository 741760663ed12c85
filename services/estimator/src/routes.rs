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
//!
//! The declarer learns a robot two ways ([`Met`]): from the worker, once it has taken a valid
//! sample of the robot, and from the liveliness token the robot's edge holds
//! (`wakeline/<robot>/alive/edge`, [`announce_robots`]), which an edge declares before it
//! publishes. Until its key is declared, each of a robot's samples is matched against every key
//! in the session's tables, and in a fleet whose edges hold tokens those tables hold a resource
//! per robot from the start: with a thousand robots starting together that matching held a
//! receive thread for seconds (`benches/e2e_latency.rs --tokens`, docs/figures.md).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use wakeline_common::KnownKeys;
use wakeline_schema::keys::{self, RobotTopic};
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

    /// Whether the robot's estimate key is declared already.
    pub fn knows(&self, robot: &RobotId) -> bool {
        self.estimate.knows(&robot.estimate())
    }

    /// Whether the estimate keys' table is full.
    pub fn is_full(&self) -> bool {
        self.estimate.is_full()
    }
}

/// How the declarer met a robot.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Met {
    /// The worker took a valid sample of it, on this key.
    Tracked(RobotId, String),
    /// Its edge's liveliness token appeared: its samples are on their way, on
    /// [`RobotId::pressure`].
    Announced(RobotId),
}

/// What the edges' tokens told the estimator: tokens that announced a robot (each appearance),
/// and token keys refused (not a robot's edge token: a robot id the keyspace refuses).
#[derive(Debug, Default)]
pub struct Announcements {
    pub robots: AtomicU64,
    pub refused: AtomicU64,
}

/// What an edge token's key says to this estimator.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Token {
    /// A robot whose samples fall under the estimator's subscription.
    Ours(RobotId),
    /// A robot's edge token, its samples outside the subscription.
    Elsewhere,
    /// Not a robot's edge token (a robot id the keyspace refuses, another service's token).
    Refused,
}

/// The edge tokens an estimator subscribed to `subscribed` watches: one robot's where the
/// subscription is one of its keys (`wakeline/R/all/pressure`: all a lab's `estimator-R`
/// identity may see),
/// every robot's ([`keys::ALL_EDGE_TOKENS`]) otherwise.
pub fn edge_tokens_for(subscribed: &str) -> String {
    keys::parse_robot_key(subscribed)
        .and_then(|(robot, _)| robot.alive("edge"))
        .unwrap_or_else(|_| keys::ALL_EDGE_TOKENS.to_owned())
}

/// Reads the key of a token seen under [`edge_tokens_for`] against the estimator's
/// subscription `subscribed`.
pub fn announced(key: &str, subscribed: &KeyExpr<'_>) -> Token {
    match keys::parse_robot_key(key) {
        Ok((robot, RobotTopic::Alive(service))) if service == "edge" => {
            let ours = KeyExpr::new(robot.pressure())
                .map(|k| k.intersects(subscribed))
                .unwrap_or(false);
            if ours {
                Token::Ours(robot)
            } else {
                Token::Elsewhere
            }
        }
        _ => Token::Refused,
    }
}

/// The announcer's way to the declarer: taken (`None`) when the worker stops, so that the
/// declarer ends once the worker's sender is dropped too, whatever zenoh still holds of the
/// subscriber's callback.
pub type ToDeclarer = Arc<Mutex<Option<Sender<Vec<Met>>>>>;

/// Subscribes to the edges' liveliness tokens (those alive now first) and sends each robot a
/// token announces, whose samples fall under `subscribed`, to the declarer: its keys are then
/// declared before its first samples arrive, or soon after. A departed token changes nothing
/// (a declared key is only a cache); a key that names no robot is counted and dropped.
pub async fn announce_robots(
    session: &zenoh::Session,
    subscribed: &str,
    to_declarer: ToDeclarer,
    counts: Arc<Announcements>,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let tokens = edge_tokens_for(subscribed);
    let subscribed = KeyExpr::new(subscribed.to_owned())
        .map_err(|e| anyhow::anyhow!("subscribing to {subscribed}: {e}"))?;
    session
        .liveliness()
        .declare_subscriber(tokens.clone())
        .history(true)
        .callback(move |s| {
            if s.kind() != zenoh::sample::SampleKind::Put {
                return;
            }
            match announced(s.key_expr().as_str(), &subscribed) {
                Token::Ours(robot) => {
                    counts.robots.fetch_add(1, Ordering::Relaxed);
                    if let Some(tx) = to_declarer.lock().ok().as_ref().and_then(|t| t.as_ref()) {
                        let _ = tx.send(vec![Met::Announced(robot)]);
                    }
                }
                Token::Elsewhere => {}
                Token::Refused => {
                    counts.refused.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {tokens}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_edge_token_names_its_robot_under_the_subscription() {
        let all = KeyExpr::new("wakeline/*/all/pressure").expect("valid");
        let f1 = RobotId::new("f1").expect("valid");
        assert_eq!(announced("wakeline/f1/alive/edge", &all), Token::Ours(f1));
        // The estimator of one robot does not declare the others.
        let one = KeyExpr::new("wakeline/f2/all/pressure").expect("valid");
        assert_eq!(announced("wakeline/f1/alive/edge", &one), Token::Elsewhere);
        assert!(matches!(
            announced("wakeline/f2/alive/edge", &one),
            Token::Ours(_)
        ));
    }

    #[test]
    fn an_estimator_of_one_robot_watches_that_robots_edge_token_only() {
        assert_eq!(
            edge_tokens_for("wakeline/r1/all/pressure"),
            "wakeline/r1/alive/edge"
        );
        for wide in [
            "wakeline/*/all/pressure",
            "wakeline/**",
            "wakeline/models/all/pressure",
            "other/r1/all/pressure",
        ] {
            assert_eq!(edge_tokens_for(wide), keys::ALL_EDGE_TOKENS, "{wide}");
        }
    }

    #[test]
    fn a_key_that_is_no_robots_edge_token_is_refused() {
        let all = KeyExpr::new("wakeline/*/all/pressure").expect("valid");
        for key in [
            "wakeline/models/alive/edge",
            "wakeline/storage/alive/edge",
            "wakeline/f1/alive/actuator",
            "wakeline/f1/all/pressure",
            "wakeline/f1/alive/edge/extra",
            "other/f1/alive/edge",
        ] {
            assert_eq!(announced(key, &all), Token::Refused, "{key}");
        }
    }
}
