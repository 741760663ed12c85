//! Key expressions of the wakeline keyspace, built and parsed in one place.
//!
//! | key | payload |
//! |---|---|
//! | `wakeline/<robot>/all/pressure` | [`crate::PressureSample`] |
//! | `wakeline/<robot>/all/range` | [`crate::RangeSample`] |
//! | `wakeline/<robot>/trial` | [`crate::TrialEvent`] |
//! | `wakeline/<robot>/estimate` | [`crate::Estimate`] |
//! | `wakeline/<robot>/cmd/lateral` | [`crate::LateralCommand`] |
//! | `wakeline/<robot>/status/<service>` | [`crate::ServiceStatus`] |
//! | `wakeline/<robot>/alive/<service>` | liveliness token |
//! | `wakeline/storage/<node>/trials/**` | storage queryables |
//! | `wakeline/models/<name>` | [`crate::ModelRecord`] |
//! | `wakeline/formation/<name>/spec` | [`crate::FormationSpec`] |
//! | `wakeline/formation/<name>/state` | [`crate::FormationState`] |

use std::fmt;

pub const ROOT: &str = "wakeline";

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum KeyError {
    #[error("invalid {what} {value:?}: use 1-64 characters of [a-z0-9_-]")]
    InvalidName { what: &'static str, value: String },
    #[error("key {0:?} is not a wakeline robot key")]
    NotRobotKey(String),
    #[error("robot id {0:?} is reserved: wakeline/{0}/… belongs to a service")]
    ReservedRobotId(String),
    #[error("invalid {what} {value}: out of range")]
    Invalid { what: &'static str, value: String },
}

/// Second segments of the keyspace that belong to services, never robots. A robot of one of
/// these names would make keys ambiguous: `wakeline/models/estimate` is also model `estimate`'s
/// record, `wakeline/formation/status/status` the status of formation `status`, and
/// `wakeline/storage/<node>/…` a storage node's.
pub const RESERVED_ROBOT_IDS: [&str; 5] = ["storage", "models", "formation", "pool", "farm"];

/// Validates a path segment: robot id, service, node or model name (`[a-z0-9_-]{1,64}`).
pub fn validate_name(what: &'static str, value: &str) -> Result<(), KeyError> {
    let ok = !value.is_empty()
        && value.len() <= 64
        && value
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(KeyError::InvalidName {
            what,
            value: value.to_owned(),
        })
    }
}

/// A validated robot id: the robot that carries the ALL (estimates describe its leader).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RobotId(String);

impl RobotId {
    pub fn new(id: &str) -> Result<Self, KeyError> {
        validate_name("robot id", id)?;
        if RESERVED_ROBOT_IDS.contains(&id) {
            return Err(KeyError::ReservedRobotId(id.to_owned()));
        }
        Ok(Self(id.to_owned()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn pressure(&self) -> String {
        format!("{ROOT}/{}/all/pressure", self.0)
    }
    pub fn range(&self) -> String {
        format!("{ROOT}/{}/all/range", self.0)
    }
    pub fn trial(&self) -> String {
        format!("{ROOT}/{}/trial", self.0)
    }
    pub fn estimate(&self) -> String {
        format!("{ROOT}/{}/estimate", self.0)
    }
    pub fn cmd_lateral(&self) -> String {
        format!("{ROOT}/{}/cmd/lateral", self.0)
    }
    pub fn status(&self, service: &str) -> Result<String, KeyError> {
        validate_name("service", service)?;
        Ok(format!("{ROOT}/{}/status/{service}", self.0))
    }
    pub fn alive(&self, service: &str) -> Result<String, KeyError> {
        validate_name("service", service)?;
        Ok(format!("{ROOT}/{}/alive/{service}", self.0))
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for RobotId {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

/// Which topic of a robot a key names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RobotTopic {
    Pressure,
    Range,
    Trial,
    Estimate,
    CmdLateral,
    Status(String),
    Alive(String),
}

/// Parses `wakeline/<robot>/...` into the robot and its topic.
pub fn parse_robot_key(key: &str) -> Result<(RobotId, RobotTopic), KeyError> {
    let bad = || KeyError::NotRobotKey(key.to_owned());
    let mut parts = key.split('/');
    if parts.next() != Some(ROOT) {
        return Err(bad());
    }
    let robot = RobotId::new(parts.next().ok_or_else(bad)?).map_err(|_| bad())?;
    let rest: Vec<&str> = parts.collect();
    let topic = match rest.as_slice() {
        ["all", "pressure"] => RobotTopic::Pressure,
        ["all", "range"] => RobotTopic::Range,
        ["trial"] => RobotTopic::Trial,
        ["estimate"] => RobotTopic::Estimate,
        ["cmd", "lateral"] => RobotTopic::CmdLateral,
        ["status", s] if validate_name("service", s).is_ok() => RobotTopic::Status((*s).to_owned()),
        ["alive", s] if validate_name("service", s).is_ok() => RobotTopic::Alive((*s).to_owned()),
        _ => return Err(bad()),
    };
    Ok((robot, topic))
}

/// Every robot's pressure samples.
pub const ALL_PRESSURE: &str = "wakeline/*/all/pressure";
/// Every robot's estimates.
pub const ALL_ESTIMATES: &str = "wakeline/*/estimate";

/// `wakeline/storage/<node>/trials/**` prefix for a storage node.
pub fn storage_trials(node: &str) -> Result<String, KeyError> {
    validate_name("storage node", node)?;
    Ok(format!("{ROOT}/storage/{node}/trials"))
}

/// `wakeline/storage/<node>/snapshot`: the queryable of a storage node in snapshot mode.
pub fn storage_snapshot(node: &str) -> Result<String, KeyError> {
    validate_name("storage node", node)?;
    Ok(format!("{ROOT}/storage/{node}/snapshot"))
}

/// `wakeline/storage/<node>/status`: the storage node's `ServiceStatus`.
pub fn storage_status(node: &str) -> Result<String, KeyError> {
    validate_name("storage node", node)?;
    Ok(format!("{ROOT}/storage/{node}/status"))
}

/// `wakeline/storage/<node>/alive`: the storage node's liveliness token.
pub fn storage_alive(node: &str) -> Result<String, KeyError> {
    validate_name("storage node", node)?;
    Ok(format!("{ROOT}/storage/{node}/alive"))
}

/// `wakeline/formation/<name>/spec`: the formation's [`crate::FormationSpec`].
pub fn formation_spec(name: &str) -> Result<String, KeyError> {
    validate_name("formation name", name)?;
    Ok(format!("{ROOT}/formation/{name}/spec"))
}

/// `wakeline/formation/<name>/state`: the formation's [`crate::FormationState`].
pub fn formation_state(name: &str) -> Result<String, KeyError> {
    validate_name("formation name", name)?;
    Ok(format!("{ROOT}/formation/{name}/state"))
}

/// `wakeline/formation/<name>/status`: the formation service's [`crate::ServiceStatus`].
pub fn formation_status(name: &str) -> Result<String, KeyError> {
    validate_name("formation name", name)?;
    Ok(format!("{ROOT}/formation/{name}/status"))
}

/// `wakeline/formation/<name>/alive`: the formation service's liveliness token.
pub fn formation_alive(name: &str) -> Result<String, KeyError> {
    validate_name("formation name", name)?;
    Ok(format!("{ROOT}/formation/{name}/alive"))
}

/// `wakeline/pool/<name>/member/<node>/<weight>`: an estimator pool member's liveliness token;
/// `weight` is its capacity weight in thousandths (1000: one share), 1 to [`MAX_WEIGHT`].
pub fn pool_member(name: &str, node: &str, weight: u32) -> Result<String, KeyError> {
    validate_name("pool name", name)?;
    validate_name("estimator node", node)?;
    if !(1..=MAX_WEIGHT).contains(&weight) {
        return Err(KeyError::Invalid {
            what: "pool weight",
            value: weight.to_string(),
        });
    }
    Ok(format!("{ROOT}/pool/{name}/member/{node}/{weight}"))
}

/// Every member token of pool `name`.
pub fn pool_members(name: &str) -> Result<String, KeyError> {
    validate_name("pool name", name)?;
    Ok(format!("{ROOT}/pool/{name}/member/*/*"))
}

/// The largest capacity weight a pool member or worker may give, in thousandths.
pub const MAX_WEIGHT: u32 = 1_000_000;

/// `(node, weight)` of a pool member's token key of pool `name` (None: not one of them, or a
/// weight out of range).
pub fn parse_pool_member(name: &str, key: &str) -> Option<(String, u32)> {
    let rest = key.strip_prefix(&format!("{ROOT}/pool/{name}/member/"))?;
    let (node, weight) = rest.split_once('/')?;
    validate_name("estimator node", node).ok()?;
    let w: u32 = weight.parse().ok()?;
    ((1..=MAX_WEIGHT).contains(&w) && w.to_string() == weight).then(|| (node.to_owned(), w))
}

/// `wakeline/farm/<name>/worker/<node>/<slots>`: a training worker's liveliness token; `slots`
/// is how many jobs it runs at once (1 to [`MAX_SLOTS`]).
pub fn farm_worker(name: &str, node: &str, slots: u32) -> Result<String, KeyError> {
    validate_name("farm name", name)?;
    validate_name("worker node", node)?;
    if !(1..=MAX_SLOTS).contains(&slots) {
        return Err(KeyError::Invalid {
            what: "worker slots",
            value: slots.to_string(),
        });
    }
    Ok(format!("{ROOT}/farm/{name}/worker/{node}/{slots}"))
}

/// Every worker token of farm `name`.
pub fn farm_workers(name: &str) -> Result<String, KeyError> {
    validate_name("farm name", name)?;
    Ok(format!("{ROOT}/farm/{name}/worker/*/*"))
}

/// The most jobs one worker may say it runs at once.
pub const MAX_SLOTS: u32 = 1024;

/// `(node, slots)` of a worker's token key of farm `name`.
pub fn parse_farm_worker(name: &str, key: &str) -> Option<(String, u32)> {
    let rest = key.strip_prefix(&format!("{ROOT}/farm/{name}/worker/"))?;
    let (node, slots) = rest.split_once('/')?;
    validate_name("worker node", node).ok()?;
    let s: u32 = slots.parse().ok()?;
    ((1..=MAX_SLOTS).contains(&s) && s.to_string() == slots).then(|| (node.to_owned(), s))
}

/// `wakeline/farm/<name>/job/<node>`: the worker's queryable; a query carries a job, the reply
/// its result.
pub fn farm_job(name: &str, node: &str) -> Result<String, KeyError> {
    validate_name("farm name", name)?;
    validate_name("worker node", node)?;
    Ok(format!("{ROOT}/farm/{name}/job/{node}"))
}

/// Every robot's liveliness tokens, of every service.
pub const ALL_ALIVE: &str = "wakeline/*/alive/*";
/// Every robot's edge token (an edge holds it while it runs).
pub const ALL_EDGE_TOKENS: &str = "wakeline/*/alive/edge";
/// Every robot's laser samples.
pub const ALL_RANGES: &str = "wakeline/*/all/range";
/// Every key of the keyspace.
pub const EVERYTHING: &str = "wakeline/**";

/// Every robot's lateral commands.
pub const ALL_LATERAL_COMMANDS: &str = "wakeline/*/cmd/lateral";

/// `wakeline/models/<name>`.
pub fn model(name: &str) -> Result<String, KeyError> {
    validate_name("model name", name)?;
    Ok(format!("{ROOT}/models/{name}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_and_farm_keys_round_trip_and_refuse_what_they_must() {
        let k = pool_member("fleet", "gpu-1", 4000).expect("valid");
        assert_eq!(k, "wakeline/pool/fleet/member/gpu-1/4000");
        assert_eq!(parse_pool_member("fleet", &k), Some(("gpu-1".into(), 4000)));
        assert_eq!(parse_pool_member("other", &k), None);
        for bad in [
            "wakeline/pool/fleet/member/gpu-1/0",
            "wakeline/pool/fleet/member/gpu-1/01000",
            "wakeline/pool/fleet/member/gpu-1/-5",
            "wakeline/pool/fleet/member/gpu-1/99999999",
            "wakeline/pool/fleet/member/GPU/1000",
            "wakeline/pool/fleet/member/gpu-1",
            "wakeline/pool/fleet/member/gpu-1/1000/x",
        ] {
            assert_eq!(parse_pool_member("fleet", bad), None, "{bad}");
        }
        assert!(pool_member("fleet", "e1", 0).is_err());
        assert!(pool_member("fleet", "e1", MAX_WEIGHT + 1).is_err());
        let w = farm_worker("paper", "w1", 4).expect("valid");
        assert_eq!(parse_farm_worker("paper", &w), Some(("w1".into(), 4)));
        assert_eq!(
            parse_farm_worker("paper", "wakeline/farm/paper/worker/w1/0"),
            None
        );
        assert!(farm_worker("paper", "w1", MAX_SLOTS + 1).is_err());
        assert_eq!(
            farm_job("paper", "w1").expect("valid"),
            "wakeline/farm/paper/job/w1"
        );
        assert!(RobotId::new("pool").is_err() && RobotId::new("farm").is_err());
    }

    #[test]
    fn robot_ids_are_validated() {
        assert!(RobotId::new("follower-1").is_ok());
        assert!(RobotId::new("f_2").is_ok());
        for bad in ["", "Follower", "a/b", "a*", "a b", "é", &"x".repeat(65)] {
            assert!(RobotId::new(bad).is_err(), "{bad:?} accepted");
        }
        // The services' own segments: their keys are no robot's.
        for reserved in RESERVED_ROBOT_IDS {
            assert_eq!(
                RobotId::new(reserved),
                Err(KeyError::ReservedRobotId(reserved.to_owned()))
            );
        }
        assert!(RobotId::new("models-1").is_ok());
        for key in [
            "wakeline/models/estimate",
            "wakeline/models/trial",
            "wakeline/formation/status/status",
            "wakeline/storage/all/pressure",
        ] {
            assert_eq!(
                parse_robot_key(key),
                Err(KeyError::NotRobotKey(key.to_owned()))
            );
        }
    }

    #[test]
    fn keys_round_trip() {
        let r = RobotId::new("f1").expect("valid");
        assert_eq!(
            parse_robot_key(&r.pressure()),
            Ok((r.clone(), RobotTopic::Pressure))
        );
        assert_eq!(
            parse_robot_key(&r.range()),
            Ok((r.clone(), RobotTopic::Range))
        );
        assert_eq!(
            parse_robot_key(&r.trial()),
            Ok((r.clone(), RobotTopic::Trial))
        );
        assert_eq!(
            parse_robot_key(&r.estimate()),
            Ok((r.clone(), RobotTopic::Estimate))
        );
        assert_eq!(
            parse_robot_key(&r.cmd_lateral()),
            Ok((r.clone(), RobotTopic::CmdLateral))
        );
        let s = r.status("edge").expect("valid");
        assert_eq!(
            parse_robot_key(&s),
            Ok((r.clone(), RobotTopic::Status("edge".into())))
        );
        let a = r.alive("edge").expect("valid");
        assert_eq!(
            parse_robot_key(&a),
            Ok((r, RobotTopic::Alive("edge".into())))
        );
        assert!(parse_robot_key("wakeline/F1/all/pressure").is_err());
        assert!(parse_robot_key("other/f1/all/pressure").is_err());
        assert!(parse_robot_key("wakeline/f1/all").is_err());
        assert!(model("ref-64").is_ok() && model("Ref").is_err());
        assert_eq!(
            formation_state("column").as_deref(),
            Ok("wakeline/formation/column/state")
        );
        assert!(formation_spec("a/b").is_err());
    }
}
