//! The keyspace's graph, declared once: every key expression with its payload, and per role what
//! it publishes, subscribes to, queries, answers and holds liveliness on. The lab router's ACL
//! (`wakeline-router`), storage's default keys and the README's keyspace table are derived from
//! it ([`keyspace_table`]; a test keeps the README's copy equal to it).
//!
//! A key's pattern names its variable segments in angle brackets: `<robot>`, `<service>`,
//! `<node>`, `<name>`; [`Key::expr`] fills them in (a wildcard `*` where none is given).

use crate::codec::Message;
use crate::messages::{
    Estimate, FormationSpec, FormationState, LateralCommand, ModelRecord, PressureSample,
    RangeSample, ServiceStatus, TrialEvent,
};

/// What travels on a key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Payload {
    /// A schema message: its type name and wire version.
    Message { name: &'static str, version: u32 },
    /// A liveliness token (no payload).
    Liveliness,
    /// A queryable's replies, described.
    Replies(&'static str),
    /// Whatever is on the keys below (a tool's wildcard subscription).
    Any,
}

impl Payload {
    pub const fn of<M: Message>() -> Self {
        Payload::Message {
            name: M::NAME,
            version: M::VERSION,
        }
    }
}

/// One key expression of the keyspace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Key {
    /// The pattern, e.g. `wakeline/<robot>/all/pressure`.
    pub pattern: &'static str,
    pub payload: Payload,
    /// What the payload holds, for the keyspace table.
    pub about: &'static str,
}

/// Values for a key's variable segments; `None` is a wildcard.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Bind<'a> {
    pub robot: Option<&'a str>,
    pub service: Option<&'a str>,
    pub node: Option<&'a str>,
    pub name: Option<&'a str>,
}

impl Key {
    /// The key expression with its variable segments bound (a wildcard `*` where `bind` gives
    /// none). The values are not validated here: the builders of [`crate::keys`] do that.
    pub fn expr(&self, bind: &Bind<'_>) -> String {
        self.pattern
            .split('/')
            .map(|seg| match seg {
                "<robot>" => bind.robot.unwrap_or("*"),
                "<service>" => bind.service.unwrap_or("*"),
                "<node>" => bind.node.unwrap_or("*"),
                "<name>" => bind.name.unwrap_or("*"),
                // A variable the binding has no field for (a pool member's weight).
                s if s.starts_with('<') => "*",
                s => s,
            })
            .collect::<Vec<_>>()
            .join("/")
    }

    /// The key with every variable segment a wildcard.
    pub fn any(&self) -> String {
        self.expr(&Bind::default())
    }
}

pub const PRESSURE: Key = Key {
    pattern: "wakeline/<robot>/all/pressure",
    payload: Payload::of::<PressureSample>(),
    about: "seq, epoch, device µs, host ns, per sensor D1, D2, TEMP, P and debiased P [Pa], `fault` bits; \
            baseline ready",
};
pub const RANGE: Key = Key {
    pattern: "wakeline/<robot>/all/range",
    payload: Payload::of::<RangeSample>(),
    about: "seq, epoch, device µs, host ns, ADC, range mm, x mm",
};
pub const TRIAL: Key = Key {
    pattern: "wakeline/<robot>/trial",
    payload: Payload::of::<TrialEvent>(),
    about: "trial id, Start / PropellerOn / PassStart{index, P\\|N} / PassEnd / Stop, config; in \
            simulation the testbed's markers relayed by the edge",
};
pub const ESTIMATE: Key = Key {
    pattern: "wakeline/<robot>/estimate",
    payload: Payload::of::<Estimate>(),
    about:
        "the window's epoch and seq; single-window, fused and per-pass estimates of x̂, speed and \
            direction; x̂ reliable; model id, latency µs, the estimator's node (fields: \
            schema/SCHEMA.md)",
};
pub const CMD_LATERAL: Key = Key {
    pattern: "wakeline/<robot>/cmd/lateral",
    payload: Payload::of::<LateralCommand>(),
    about: "source, seq, made at, the sample it rests on, horizon, target velocity or position",
};
pub const STATUS: Key = Key {
    pattern: "wakeline/<robot>/status/<service>",
    payload: Payload::of::<ServiceStatus>(),
    about:
        "state and named counters, once a second; an estimator's or worker's `<robot>` is its node",
};
pub const ALIVE: Key = Key {
    pattern: "wakeline/<robot>/alive/<service>",
    payload: Payload::Liveliness,
    about: "liveliness token of the service (an estimator's or worker's `<robot>` is its node)",
};
pub const STORAGE_TRIALS: Key = Key {
    pattern: "wakeline/storage/<node>/trials/**",
    payload: Payload::Replies(
        "`…/trials/index[?robot=R]`: JSON list of trials (robot, trial, config, time span, \
         counts per channel, file, status); `…/trials/<robot>/<trial>`: the trial's MCAP file",
    ),
    about: "queryable; `<node>` may be `*`: every node answers",
};
pub const STORAGE_SNAPSHOT: Key = Key {
    pattern: "wakeline/storage/<node>/snapshot",
    payload: Payload::Replies(
        "a query writes the last `--snapshot` seconds; the reply names where",
    ),
    about: "snapshot mode",
};
pub const STORAGE_STATUS: Key = Key {
    pattern: "wakeline/storage/<node>/status",
    payload: Payload::of::<ServiceStatus>(),
    about: "storage's status (received, recorded, malformed, write errors, files, recovered, …)",
};
pub const STORAGE_ALIVE: Key = Key {
    pattern: "wakeline/storage/<node>/alive",
    payload: Payload::Liveliness,
    about: "storage's liveliness token",
};
pub const MODEL: Key = Key {
    pattern: "wakeline/models/<name>",
    payload: Payload::of::<ModelRecord>(),
    about:
        "header (name, content id, sl, channels, normalisation, labels, config) + weights + the \
            trainer's key and signature; the bytes of a `.wlm` file",
};
pub const FORMATION_SPEC: Key = Key {
    pattern: "wakeline/formation/<name>/spec",
    payload: Payload::of::<FormationSpec>(),
    about: "links: follower, leader, y",
};
pub const FORMATION_STATE: Key = Key {
    pattern: "wakeline/formation/<name>/state",
    payload: Payload::of::<FormationState>(),
    about:
        "10 Hz: per link offset, σ, leader velocity, estimate age, liveness, stale, command, mode, lag, \
         clock offset; per \
            robot the offset from the head",
};
pub const FORMATION_STATUS: Key = Key {
    pattern: "wakeline/formation/<name>/status",
    payload: Payload::of::<ServiceStatus>(),
    about: "the formation service's counters",
};
pub const FORMATION_ALIVE: Key = Key {
    pattern: "wakeline/formation/<name>/alive",
    payload: Payload::Liveliness,
    about: "the formation service's liveliness token",
};
pub const POOL_MEMBER: Key = Key {
    pattern: "wakeline/pool/<name>/member/<node>/<weight>",
    payload: Payload::Liveliness,
    about: "a pool member's token, once its windows are warm; `<weight>`: its capacity \
            (1000: one share); robots go to members by rendezvous hashing",
};
pub const FARM_WORKER: Key = Key {
    pattern: "wakeline/farm/<name>/worker/<node>/<slots>",
    payload: Payload::Liveliness,
    about: "a training worker's token; `<slots>`: jobs at once",
};
pub const FARM_JOB: Key = Key {
    pattern: "wakeline/farm/<name>/job/<node>",
    payload: Payload::Replies(
        "a query carries a job (JSON, named by its hash), the reply its result",
    ),
    about: "the worker's queryable",
};
/// Every key: what a tool (monitor, recorder of `--key`) may subscribe to.
pub const EVERY: Key = Key {
    pattern: "wakeline/**",
    payload: Payload::Any,
    about: "every key above",
};

/// Whether a key expression names one key: no `*`, `**` or `$*` in it. Samples arrive with the
/// key expression they were put on, and a put on a wildcard reaches every subscriber it
/// intersects: a consumer refuses such a sample whatever its payload.
pub fn is_concrete(key: &str) -> bool {
    !key.is_empty() && !key.contains('*') && !key.contains('$')
}

impl Key {
    /// Whether the concrete key `key` is one of this pattern's (each variable segment a valid
    /// name, a trailing `**` any rest).
    pub fn matches(&self, key: &str) -> bool {
        if !is_concrete(key) {
            return false;
        }
        let (mut p, mut k) = (self.pattern.split('/'), key.split('/'));
        loop {
            match (p.next(), k.next()) {
                (None, None) => return true,
                (Some("**"), Some(_)) => return true,
                (Some(seg), Some(got)) if seg.starts_with('<') => {
                    if crate::keys::validate_name("key segment", got).is_err() {
                        return false;
                    }
                }
                (Some(seg), Some(got)) if seg == got => {}
                _ => return false,
            }
        }
    }

    /// The schema type travelling on this key, if it carries messages.
    pub fn message_name(&self) -> Option<&'static str> {
        match self.payload {
            Payload::Message { name, .. } => Some(name),
            _ => None,
        }
    }
}

/// The key of the keyspace a concrete key is (none for a wildcard or a key outside it). Robot
/// keys are tried before the service keys, and a robot id is never a service's segment
/// ([`crate::keys::RESERVED_ROBOT_IDS`]), so at most one key matches.
pub fn key_of(key: &str) -> Option<&'static Key> {
    let found = KEYS.iter().copied().find(|k| k.matches(key))?;
    // `wakeline/<robot>/…` patterns must not claim a service's keys.
    let second = key.split('/').nth(1).unwrap_or("");
    let robot_pattern = found.pattern.starts_with("wakeline/<robot>/");
    if robot_pattern && crate::keys::RESERVED_ROBOT_IDS.contains(&second) {
        return KEYS
            .iter()
            .copied()
            .find(|k| !k.pattern.starts_with("wakeline/<robot>/") && k.matches(key));
    }
    Some(found)
}

/// The schema type a concrete key carries: the one payload type a consumer accepts there.
pub fn type_of_key(key: &str) -> Option<&'static str> {
    key_of(key).and_then(Key::message_name)
}

/// Every key of the keyspace, in the table's order ([`EVERY`] aside).
pub const KEYS: [&Key; 19] = [
    &PRESSURE,
    &RANGE,
    &TRIAL,
    &ESTIMATE,
    &CMD_LATERAL,
    &STATUS,
    &ALIVE,
    &STORAGE_TRIALS,
    &STORAGE_SNAPSHOT,
    &STORAGE_STATUS,
    &STORAGE_ALIVE,
    &MODEL,
    &FORMATION_SPEC,
    &FORMATION_STATE,
    &FORMATION_STATUS,
    &FORMATION_ALIVE,
    &POOL_MEMBER,
    &FARM_WORKER,
    &FARM_JOB,
];

/// How a role uses a key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Access {
    /// Puts samples there.
    Publish,
    /// Subscribes to it (liveliness tokens included: a liveliness subscriber).
    Subscribe,
    /// Sends queries there and reads the replies.
    Query,
    /// Answers queries there (a queryable).
    Answer,
    /// Holds a liveliness token there.
    Token,
}

/// One use of one key by a role; `service` binds the key's `<service>` segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Flow {
    pub access: Access,
    pub key: &'static Key,
    pub service: Option<&'static str>,
}

const fn flow(access: Access, key: &'static Key) -> Flow {
    Flow {
        access,
        key,
        service: None,
    }
}

const fn of_service(access: Access, key: &'static Key, service: &'static str) -> Flow {
    Flow {
        access,
        key,
        service: Some(service),
    }
}

/// A role of the system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// The robot's edge (its Pi): sensors in, samples out.
    Edge,
    /// The robot's lateral actuator: commands in.
    Actuator,
    /// The estimator: samples and models in, estimates out.
    Estimator,
    /// The storage node: records trials, answers queries for them.
    Storage,
    /// The trainer: trials in (from storage or live), models out.
    Trainer,
    /// A training farm's worker: jobs in, results out (recorded trials from storage).
    Worker,
    /// The trial controller (`wakeline trial`, the guide's PC): trial events out.
    Controller,
    /// The formation service: estimates in, lateral commands and the formation's state out.
    Formation,
    /// A monitor or other read-only tool.
    Monitor,
}

use Access::{Answer, Publish, Query, Subscribe, Token};

const EDGE_FLOWS: &[Flow] = &[
    flow(Publish, &PRESSURE),
    flow(Publish, &RANGE),
    // In simulation the edge relays the testbed's trial markers.
    flow(Publish, &TRIAL),
    of_service(Publish, &STATUS, "edge"),
    of_service(Token, &ALIVE, "edge"),
    // Trial control: the still water to debias against.
    flow(Subscribe, &TRIAL),
];

const ACTUATOR_FLOWS: &[Flow] = &[
    flow(Subscribe, &CMD_LATERAL),
    of_service(Publish, &STATUS, "actuator"),
    of_service(Token, &ALIVE, "actuator"),
];

const ESTIMATOR_FLOWS: &[Flow] = &[
    flow(Subscribe, &PRESSURE),
    flow(Subscribe, &MODEL),
    flow(Publish, &ESTIMATE),
    of_service(Publish, &STATUS, "estimator"),
    of_service(Token, &ALIVE, "estimator"),
    // The edges' tokens announce the robots, whose keys it declares before their samples come.
    of_service(Subscribe, &ALIVE, "edge"),
    // A pool's members see one another.
    flow(Token, &POOL_MEMBER),
    flow(Subscribe, &POOL_MEMBER),
];

const STORAGE_FLOWS: &[Flow] = &[
    // Its default keys; `--key` may name any other, so it may read every key.
    flow(Subscribe, &PRESSURE),
    flow(Subscribe, &RANGE),
    flow(Subscribe, &TRIAL),
    flow(Subscribe, &ESTIMATE),
    flow(Subscribe, &STATUS),
    flow(Subscribe, &EVERY),
    flow(Answer, &STORAGE_TRIALS),
    flow(Answer, &STORAGE_SNAPSHOT),
    flow(Publish, &STORAGE_STATUS),
    flow(Token, &STORAGE_ALIVE),
];

const TRAINER_FLOWS: &[Flow] = &[
    flow(Query, &STORAGE_TRIALS),
    // Live collection of trials, and whatever a training host watches.
    flow(Subscribe, &EVERY),
    flow(Publish, &MODEL),
    // The coordinator of a training farm: sends jobs to the live workers.
    flow(Subscribe, &FARM_WORKER),
    flow(Query, &FARM_JOB),
];

const WORKER_FLOWS: &[Flow] = &[
    flow(Token, &FARM_WORKER),
    of_service(Publish, &STATUS, "worker"),
    of_service(Token, &ALIVE, "worker"),
    flow(Answer, &FARM_JOB),
    // Recorded trials a job names are fetched from storage.
    flow(Query, &STORAGE_TRIALS),
];

const CONTROLLER_FLOWS: &[Flow] = &[
    flow(Publish, &TRIAL),
    flow(Subscribe, &EVERY),
    // "Save the last minute": the operator's snapshot.
    flow(Query, &STORAGE_SNAPSHOT),
];

const FORMATION_FLOWS: &[Flow] = &[
    flow(Subscribe, &ESTIMATE),
    flow(Subscribe, &ALIVE),
    flow(Subscribe, &FORMATION_SPEC),
    flow(Publish, &CMD_LATERAL),
    flow(Publish, &FORMATION_SPEC),
    flow(Publish, &FORMATION_STATE),
    flow(Publish, &FORMATION_STATUS),
    flow(Token, &FORMATION_ALIVE),
];

const MONITOR_FLOWS: &[Flow] = &[
    flow(Subscribe, &EVERY),
    flow(Query, &STORAGE_TRIALS),
    flow(Query, &STORAGE_SNAPSHOT),
];

/// What each role does on which key. Robot-scoped keys are bound to the role's robot (an
/// estimator's node) where the deployment gives one.
pub fn flows(role: Role) -> &'static [Flow] {
    match role {
        Role::Edge => EDGE_FLOWS,
        Role::Actuator => ACTUATOR_FLOWS,
        Role::Estimator => ESTIMATOR_FLOWS,
        Role::Storage => STORAGE_FLOWS,
        Role::Trainer => TRAINER_FLOWS,
        Role::Worker => WORKER_FLOWS,
        Role::Controller => CONTROLLER_FLOWS,
        Role::Formation => FORMATION_FLOWS,
        Role::Monitor => MONITOR_FLOWS,
    }
}

pub const ROLES: [Role; 9] = [
    Role::Edge,
    Role::Actuator,
    Role::Estimator,
    Role::Storage,
    Role::Trainer,
    Role::Worker,
    Role::Controller,
    Role::Formation,
    Role::Monitor,
];

impl Role {
    pub fn name(self) -> &'static str {
        match self {
            Role::Edge => "edge",
            Role::Actuator => "actuator",
            Role::Estimator => "estimator",
            Role::Storage => "storage",
            Role::Trainer => "trainer",
            Role::Worker => "training worker",
            Role::Controller => "trial controller",
            Role::Formation => "formation",
            Role::Monitor => "monitors",
        }
    }
}

/// The key expressions a role uses with `access`, bound to `robot` (a wildcard for none).
pub fn exprs(role: Role, access: Access, robot: Option<&str>) -> Vec<String> {
    flows(role)
        .iter()
        .filter(|f| f.access == access)
        .map(|f| {
            f.key.expr(&Bind {
                robot,
                service: f.service,
                ..Bind::default()
            })
        })
        .collect()
}

/// The keys storage records when `--key` names none: its subscriptions but the wildcard.
pub fn storage_default_keys() -> Vec<String> {
    flows(Role::Storage)
        .iter()
        .filter(|f| f.access == Access::Subscribe && f.key != &EVERY)
        .map(|f| f.key.any())
        .collect()
}

/// Who uses `key` with one of `accesses` (a role listed once), as "a, b".
fn users(key: &Key, accesses: &[Access]) -> String {
    let mut who: Vec<&str> = Vec::new();
    for role in ROLES {
        let uses = flows(role)
            .iter()
            .any(|f| accesses.contains(&f.access) && f.key == key);
        if uses && !who.contains(&role.name()) {
            who.push(role.name());
        }
    }
    if who.is_empty() {
        "the readers of every key".into()
    } else {
        who.join(", ")
    }
}

/// The README's keyspace table (Markdown), generated from the topology.
pub fn keyspace_table() -> String {
    let mut t =
        String::from("| key expression | payload (schema type) | from → to |\n|---|---|---|\n");
    for key in KEYS {
        let payload = match key.payload {
            Payload::Message { name, version } => format!("`{name}` (v{version}): {}", key.about),
            Payload::Liveliness => key.about.to_owned(),
            Payload::Replies(r) => format!("{}: {r}", key.about),
            Payload::Any => key.about.to_owned(),
        };
        // Who writes (publishes, answers or holds a token) and who reads (subscribes, queries);
        // the roles that may read every key are named once, below the table.
        let producers: Vec<&str> = ROLES
            .iter()
            .filter(|&&r| {
                flows(r)
                    .iter()
                    .any(|f| f.key == key && matches!(f.access, Publish | Answer | Token))
            })
            .map(|r| r.name())
            .collect();
        t.push_str(&format!(
            "| `{}` | {payload} | {} → {} |\n",
            key.pattern,
            producers.join(", "),
            users(key, &[Subscribe, Query])
        ));
    }
    let everything: Vec<&str> = ROLES
        .iter()
        .filter(|&&r| flows(r).iter().any(|f| f.key == &EVERY))
        .map(|r| r.name())
        .collect();
    t.push_str(&format!(
        "\nThese may also read every key (`{}`): {}.\n",
        EVERY.pattern,
        everything.join(", ")
    ));
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::keys;
    use crate::RobotId;

    #[test]
    fn keys_bind_as_the_builders_build_them() {
        let r = RobotId::new("r1").expect("id");
        let bind = |service| Bind {
            robot: Some("r1"),
            service,
            ..Bind::default()
        };
        assert_eq!(PRESSURE.expr(&bind(None)), r.pressure());
        assert_eq!(RANGE.expr(&bind(None)), r.range());
        assert_eq!(TRIAL.expr(&bind(None)), r.trial());
        assert_eq!(ESTIMATE.expr(&bind(None)), r.estimate());
        assert_eq!(CMD_LATERAL.expr(&bind(None)), r.cmd_lateral());
        assert_eq!(
            STATUS.expr(&bind(Some("edge"))),
            r.status("edge").expect("ok")
        );
        assert_eq!(
            ALIVE.expr(&bind(Some("edge"))),
            r.alive("edge").expect("ok")
        );
        let node = Bind {
            node: Some("lab"),
            ..Bind::default()
        };
        assert_eq!(
            STORAGE_TRIALS.expr(&node),
            format!("{}/**", keys::storage_trials("lab").expect("ok"))
        );
        assert_eq!(
            STORAGE_SNAPSHOT.expr(&node),
            keys::storage_snapshot("lab").expect("ok")
        );
        assert_eq!(
            STORAGE_STATUS.expr(&node),
            keys::storage_status("lab").expect("ok")
        );
        assert_eq!(
            STORAGE_ALIVE.expr(&node),
            keys::storage_alive("lab").expect("ok")
        );
        let name = Bind {
            name: Some("col"),
            ..Bind::default()
        };
        assert_eq!(MODEL.expr(&name), keys::model("col").expect("ok"));
        assert_eq!(
            FORMATION_SPEC.expr(&name),
            keys::formation_spec("col").expect("ok")
        );
        assert_eq!(
            FORMATION_STATE.expr(&name),
            keys::formation_state("col").expect("ok")
        );
        assert_eq!(
            FORMATION_STATUS.expr(&name),
            keys::formation_status("col").expect("ok")
        );
        assert_eq!(
            FORMATION_ALIVE.expr(&name),
            keys::formation_alive("col").expect("ok")
        );
        assert_eq!(
            POOL_MEMBER.expr(&Bind {
                name: Some("fleet"),
                node: Some("gpu-1"),
                ..Bind::default()
            }),
            "wakeline/pool/fleet/member/gpu-1/*"
        );
        assert_eq!(
            POOL_MEMBER.expr(&name).replace("col", "fleet"),
            keys::pool_members("fleet").expect("ok")
        );
        assert_eq!(
            FARM_WORKER.expr(&Bind {
                name: Some("farm"),
                ..Bind::default()
            }),
            keys::farm_workers("farm").expect("ok")
        );
        assert_eq!(
            FARM_JOB.expr(&Bind {
                name: Some("f"),
                node: Some("w1"),
                ..Bind::default()
            }),
            keys::farm_job("f", "w1").expect("ok")
        );
        assert_eq!(PRESSURE.any(), keys::ALL_PRESSURE);
        assert_eq!(ESTIMATE.any(), keys::ALL_ESTIMATES);
        assert_eq!(CMD_LATERAL.any(), keys::ALL_LATERAL_COMMANDS);
    }

    #[test]
    fn every_key_has_a_writer_and_one_row() {
        let table = keyspace_table();
        for key in KEYS {
            let rows: Vec<&str> = table
                .lines()
                .filter(|l| l.starts_with(&format!("| `{}` |", key.pattern)))
                .collect();
            assert_eq!(rows.len(), 1, "{}", key.pattern);
            assert!(!rows[0].contains("|  →"), "no writer: {}", rows[0]);
        }
        assert!(table.contains("every key (`wakeline/**`): storage, trainer"));
    }

    #[test]
    fn a_concrete_key_has_one_type_and_a_wildcard_none() {
        assert_eq!(
            type_of_key("wakeline/r1/all/pressure"),
            Some("PressureSample")
        );
        assert_eq!(type_of_key("wakeline/r1/all/range"), Some("RangeSample"));
        assert_eq!(type_of_key("wakeline/r1/trial"), Some("TrialEvent"));
        assert_eq!(type_of_key("wakeline/r1/estimate"), Some("Estimate"));
        assert_eq!(
            type_of_key("wakeline/r1/status/edge"),
            Some("ServiceStatus")
        );
        assert_eq!(
            type_of_key("wakeline/models/paper-grid"),
            Some("ModelRecord")
        );
        assert_eq!(
            type_of_key("wakeline/storage/lab/status"),
            Some("ServiceStatus")
        );
        assert_eq!(
            type_of_key("wakeline/formation/col/state"),
            Some("FormationState")
        );
        assert_eq!(key_of("wakeline/r1/alive/edge"), Some(&ALIVE));
        assert_eq!(
            key_of("wakeline/pool/fleet/member/e1/1000"),
            Some(&POOL_MEMBER)
        );
        assert_eq!(key_of("wakeline/farm/f/worker/w1/2"), Some(&FARM_WORKER));
        assert_eq!(key_of("wakeline/farm/f/job/w1"), Some(&FARM_JOB));
        for wild in [
            "wakeline/r1/*",
            "wakeline/r1/**",
            "wakeline/r1/est$*",
            "wakeline/r1/*/lateral",
            "wakeline/*/estimate",
        ] {
            assert!(!is_concrete(wild), "{wild}");
            assert_eq!(key_of(wild), None, "{wild}");
        }
        assert_eq!(key_of("wakeline/R1/estimate"), None);
        assert_eq!(key_of("wakeline/r1/estimate/more"), None);
        assert_eq!(key_of("other/r1/estimate"), None);
    }

    #[test]
    fn storage_records_the_trial_keys_by_default() {
        assert_eq!(
            storage_default_keys(),
            [
                "wakeline/*/all/pressure",
                "wakeline/*/all/range",
                "wakeline/*/trial",
                "wakeline/*/estimate",
                "wakeline/*/status/*",
            ]
        );
        assert_eq!(
            exprs(Role::Estimator, Access::Publish, Some("r1")),
            ["wakeline/r1/estimate", "wakeline/r1/status/estimator"]
        );
    }
}
