//! Everything a lab needs to run the router, made offline in one command: a lab CA, the
//! router's certificate, one client certificate and one user (random password) per robot and per
//! service, the router's config with an ACL per role, and one client config per identity.
//!
//! ```text
//! <out>/tls/ca.pem                            the lab CA's certificate
//! <out>/tls/router.pem router-key.pem          the router's certificate (SANs: --host)
//! <out>/tls/<identity>.pem <identity>-key.pem  each client's certificate (CN = identity)
//! <out>/users.txt                              user:password per line (mode 0600)
//! <out>/router.json5                           the router's config: TLS only, mTLS, ACLs
//! <out>/clients/<identity>.json5               a client config per identity (mode 0600)
//! <out>/keys/trainer.pub controller.pub       the signing keys' public halves (--trust)
//! <out>/offline/ca-key.pem                     the CA's key: never on a networked host
//! <out>/offline/trainer.key controller.key     the signing keys: the trainer's and the
//!                                              controller's host only
//! ```
//!
//! Everything but `offline/` may be copied to the router host. Certificates are valid for
//! `days` (a year by default); the CA for ten years. [`revoke`] takes an identity out of the
//! router's users and ACL, so its certificate and password open nothing.
//!
//! Identities: `robot-<R>` (robot R's edge), `estimator-<R>` (an estimator for robot R),
//! `estimator` (one estimator for every robot), `trainer`, `worker` (a training farm's worker), `storage`, `controller` (the trial
//! controller), `formation` (the formation service: the only identity that commands robots),
//! and `monitor`. What each may do is what its roles do in the schema's topology
//! ([`role_rules`]).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use serde_json::{json, Value};
use wakeline_schema::{topology, RobotId};

#[derive(Debug, thiserror::Error)]
pub enum LabError {
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("certificate: {0}")]
    Cert(#[from] rcgen::Error),
    #[error("no randomness from the operating system: {0}")]
    Random(String),
    #[error("{0}")]
    Invalid(String),
}

/// What to make.
#[derive(Debug, Clone)]
pub struct LabSpec {
    pub robots: Vec<RobotId>,
    /// Names the router is reached by (certificate SANs); the first is what clients connect to.
    pub hosts: Vec<String>,
    pub port: u16,
    /// Where the files will be on the hosts (paths inside the configs); default: `out` itself.
    pub install_dir: Option<PathBuf>,
    /// How long the router's and the clients' certificates are valid, days.
    pub days: u32,
}

/// The largest message the router takes from a client, bytes.
pub const MAX_MESSAGE_BYTES: usize = 32 << 20;

/// Certificates' validity when none is given, days.
pub const DEFAULT_DAYS: u32 = 365;
/// The lab CA's validity, days.
pub const CA_DAYS: u32 = 3_650;

/// The civil date (year, month, day) `days` after 1970-01-01 (Howard Hinnant's algorithm).
fn civil(days: i64) -> (i32, u8, u8) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u8;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u8;
    let y = (yoe + era * 400 + i64::from(m <= 2)) as i32;
    (y, m, d)
}

/// Valid from yesterday (clocks differ) for `days` days.
fn validity(p: &mut CertificateParams, days: u32) {
    let today = (wakeline_common::unix_ns() / 86_400_000_000_000) as i64;
    let (y, m, d) = civil(today - 1);
    p.not_before = rcgen::date_time_ymd(y, m, d);
    let (y, m, d) = civil(today + i64::from(days));
    p.not_after = rcgen::date_time_ymd(y, m, d);
}

/// One identity: its user name and role.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub user: String,
    pub role: Role,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    Robot(RobotId),
    Estimator(Option<RobotId>),
    Trainer,
    /// A training farm's worker (`wakeline-trainer worker`): answers the trainer's jobs.
    Worker,
    Storage,
    Controller,
    Formation,
    Monitor,
}

impl LabSpec {
    pub fn identities(&self) -> Vec<Identity> {
        let mut v = Vec::new();
        for r in &self.robots {
            v.push(Identity {
                user: format!("robot-{r}"),
                role: Role::Robot(r.clone()),
            });
            v.push(Identity {
                user: format!("estimator-{r}"),
                role: Role::Estimator(Some(r.clone())),
            });
        }
        for (user, role) in [
            ("estimator", Role::Estimator(None)),
            ("trainer", Role::Trainer),
            ("worker", Role::Worker),
            ("storage", Role::Storage),
            ("controller", Role::Controller),
            ("formation", Role::Formation),
            ("monitor", Role::Monitor),
        ] {
            v.push(Identity {
                user: user.into(),
                role,
            });
        }
        v
    }
}

fn rule(id: &str, permission: &str, flows: &[&str], messages: &[&str], keys: &[String]) -> Value {
    json!({
        "id": id,
        "permission": permission,
        "flows": flows,
        "messages": messages,
        "key_exprs": keys,
    })
}

const IN: &[&str] = &["ingress"];
const OUT: &[&str] = &["egress"];
const BOTH: &[&str] = &["ingress", "egress"];

/// Reading keys: declaring a subscriber and receiving what is put there, seeing who subscribes
/// (matching) and liveliness.
fn read_rules(id: &str, keys: &[String]) -> Vec<Value> {
    vec![
        rule(
            &format!("{id}-subscribe"),
            "allow",
            BOTH,
            &[
                "declare_subscriber",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            keys,
        ),
        rule(
            &format!("{id}-receive"),
            "allow",
            OUT,
            &["put", "delete", "liveliness_token", "reply"],
            keys,
        ),
    ]
}

/// Writing keys: putting there, and learning whether anyone subscribes.
fn write_rules(id: &str, keys: &[String]) -> Vec<Value> {
    vec![
        rule(&format!("{id}-put"), "allow", IN, &["put", "delete"], keys),
        rule(
            &format!("{id}-matching"),
            "allow",
            OUT,
            &["declare_subscriber"],
            keys,
        ),
    ]
}

fn token_rule(id: &str, keys: &[String]) -> Value {
    rule(id, "allow", IN, &["liveliness_token"], keys)
}

/// The topology's roles an identity plays, and the robot (an estimator's node) its robot-scoped
/// keys are bound to (none: every robot).
fn plays(role: &Role) -> (&'static [topology::Role], Option<String>) {
    use topology::Role as T;
    match role {
        // A robot's identity is its edge and its actuator.
        Role::Robot(r) => (&[T::Edge, T::Actuator], Some(r.to_string())),
        Role::Estimator(r) => (&[T::Estimator], r.as_ref().map(ToString::to_string)),
        Role::Trainer => (&[T::Trainer], None),
        Role::Worker => (&[T::Worker], None),
        Role::Storage => (&[T::Storage], None),
        Role::Controller => (&[T::Controller], None),
        Role::Formation => (&[T::Formation], None),
        Role::Monitor => (&[T::Monitor], None),
    }
}

/// The rules of one identity, derived from what its roles do in the schema's topology
/// (`wakeline_schema::topology`): every key it publishes, subscribes to, queries, answers or
/// holds a token on, bound to its robot. Every message not allowed here is denied (the default).
pub fn role_rules(who: &Identity) -> Vec<Value> {
    use topology::Access;
    let id = who.user.as_str();
    let (roles, robot) = plays(&who.role);
    let mut rules = Vec::new();
    for access in [
        Access::Publish,
        Access::Subscribe,
        Access::Query,
        Access::Answer,
        Access::Token,
    ] {
        let mut keys: Vec<String> = Vec::new();
        for &role in roles {
            for k in topology::exprs(role, access, robot.as_deref()) {
                if !keys.contains(&k) {
                    keys.push(k);
                }
            }
        }
        if keys.is_empty() {
            continue;
        }
        match access {
            Access::Publish => rules.extend(write_rules(&format!("{id}-pub"), &keys)),
            Access::Subscribe => rules.extend(read_rules(&format!("{id}-sub"), &keys)),
            Access::Query => {
                rules.push(rule(&format!("{id}-query"), "allow", IN, &["query"], &keys));
                rules.push(rule(
                    &format!("{id}-replies"),
                    "allow",
                    OUT,
                    &["reply"],
                    &keys,
                ));
            }
            Access::Answer => rules.push(rule(
                &format!("{id}-answer"),
                "allow",
                BOTH,
                &["declare_queryable", "query", "reply"],
                &keys,
            )),
            Access::Token => rules.push(token_rule(&format!("{id}-alive"), &keys)),
        }
    }
    rules
}

/// The `access_control` section for every identity.
pub fn access_control(ids: &[Identity]) -> Value {
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for who in ids {
        let rs = role_rules(who);
        let names: Vec<Value> = rs.iter().map(|r| r["id"].clone()).collect();
        rules.extend(rs);
        // An identity is its certificate and its user together: a leaked password with another
        // lab certificate matches no subject, and is denied everything.
        subjects.push(json!({
            "id": who.user,
            "cert_common_names": [who.user],
            "usernames": [who.user],
        }));
        policies.push(json!({ "id": who.user, "rules": names, "subjects": [who.user] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

fn path_str(p: &Path) -> String {
    p.display().to_string()
}

/// The router's config.
pub fn router_config(spec: &LabSpec, dir: &Path, ids: &[Identity]) -> Value {
    let tls = dir.join("tls");
    json!({
        "mode": "router",
        "listen": { "endpoints": [format!("tls/[::]:{}", spec.port)] },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": path_str(&tls.join("ca.pem")),
                    "listen_private_key": path_str(&tls.join("router-key.pem")),
                    "listen_certificate": path_str(&tls.join("router.pem")),
                    "enable_mtls": true,
                },
                // Larger messages are dropped at the router: a model record may be 16 MiB
                // (what an estimator takes), everything else is far smaller.
                "rx": { "max_message_size": MAX_MESSAGE_BYTES },
            },
            "auth": { "usrpwd": { "dictionary_file": path_str(&dir.join("users.txt")) } },
        },
        "access_control": access_control(ids),
    })
}

/// The link lease of the identities whose death others act on (estimators in a pool, training
/// workers), ms: the router expires a link after this long without a message from its peer, and
/// the peer sends a keep-alive every `lease / keep_alive`, so a host that dies is seen gone, its
/// tokens with it, within about a second instead of zenoh's default ten.
pub const FAST_LEASE_MS: u64 = 1_000;

/// Whether an identity's death must be seen within a second (its config gets [`FAST_LEASE_MS`]).
fn fast_lease(user: &str) -> bool {
    user == "worker" || user == "estimator" || user.starts_with("estimator-")
}

/// One identity's client config.
pub fn client_config(spec: &LabSpec, dir: &Path, user: &str, password: &str) -> Value {
    let tls = dir.join("tls");
    let host = spec.hosts.first().map_or("localhost", String::as_str);
    let mut c = json!({
        "mode": "client",
        "connect": { "endpoints": [format!("tls/{host}:{}", spec.port)] },
        "scouting": { "multicast": { "enabled": false } },
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": path_str(&tls.join("ca.pem")),
                    "connect_private_key": path_str(&tls.join(format!("{user}-key.pem"))),
                    "connect_certificate": path_str(&tls.join(format!("{user}.pem"))),
                    "enable_mtls": true,
                },
            },
            "auth": { "usrpwd": { "user": user, "password": password } },
        },
    });
    if fast_lease(user) {
        c["transport"]["link"]["tx"] = json!({ "lease": FAST_LEASE_MS, "keep_alive": 4 });
    }
    c
}

fn password() -> Result<String, LabError> {
    let mut b = [0u8; 18];
    getrandom::getrandom(&mut b).map_err(|e| LabError::Random(e.to_string()))?;
    Ok(hex::encode(b))
}

fn write(path: &Path, text: &str, secret: bool) -> Result<(), LabError> {
    let io = |e| LabError::Io(path.display().to_string(), e);
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let _ = secret;
    use std::io::Write;
    let mut f = opts.open(path).map_err(io)?;
    f.write_all(text.as_bytes()).map_err(io)
}

fn ca() -> Result<(KeyPair, CertificateParams, String), LabError> {
    let key = KeyPair::generate()?;
    let mut p = CertificateParams::new(Vec::<String>::new())?;
    validity(&mut p, CA_DAYS);
    p.distinguished_name
        .push(DnType::CommonName, "wakeline lab CA");
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let pem = p.self_signed(&key)?.pem();
    Ok((key, p, pem))
}

fn leaf(
    issuer: &Issuer<'_, &KeyPair>,
    cn: &str,
    sans: Vec<String>,
    usage: ExtendedKeyUsagePurpose,
    days: u32,
) -> Result<(String, String), LabError> {
    let key = KeyPair::generate()?;
    let mut p = CertificateParams::new(sans)?;
    validity(&mut p, days);
    p.distinguished_name.push(DnType::CommonName, cn);
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    p.extended_key_usages = vec![usage];
    let cert = p.signed_by(&key, issuer)?;
    Ok((cert.pem(), key.serialize_pem()))
}

/// What [`generate`] made.
#[derive(Debug, Clone)]
pub struct LabFiles {
    pub dir: PathBuf,
    pub identities: Vec<Identity>,
    pub router_config: PathBuf,
}

impl LabFiles {
    pub fn client_config(&self, user: &str) -> PathBuf {
        self.dir.join("clients").join(format!("{user}.json5"))
    }
}

/// Makes the CA, certificates, users and configs under `out` (which must not hold a CA
/// already: a lab's CA is made once, and remaking it would orphan every host's certificate).
pub fn generate(spec: &LabSpec, out: &Path) -> Result<LabFiles, LabError> {
    if spec.hosts.is_empty() {
        return Err(LabError::Invalid(
            "at least one router host name is needed".into(),
        ));
    }
    let tls = out.join("tls");
    if tls.join("ca.pem").exists() {
        return Err(LabError::Invalid(format!(
            "{} already holds a lab CA; remove it or choose another directory",
            tls.display()
        )));
    }
    let mkdir =
        |p: &Path| std::fs::create_dir_all(p).map_err(|e| LabError::Io(p.display().to_string(), e));
    mkdir(&tls)?;
    mkdir(&out.join("clients"))?;
    let install = spec
        .install_dir
        .clone()
        .unwrap_or_else(|| out.to_path_buf());
    let (ca_key, ca_params, ca_pem) = ca()?;
    write(&tls.join("ca.pem"), &ca_pem, false)?;
    let offline = out.join("offline");
    mkdir(&offline)?;
    write(&offline.join("ca-key.pem"), &ca_key.serialize_pem(), true)?;
    let issuer = Issuer::from_params(&ca_params, &ca_key);
    let (cert, key) = leaf(
        &issuer,
        "wakeline router",
        spec.hosts.clone(),
        ExtendedKeyUsagePurpose::ServerAuth,
        spec.days,
    )?;
    write(&tls.join("router.pem"), &cert, false)?;
    write(&tls.join("router-key.pem"), &key, true)?;
    let ids = spec.identities();
    let mut users = String::new();
    for who in &ids {
        let (cert, key) = leaf(
            &issuer,
            &who.user,
            vec![who.user.clone()],
            ExtendedKeyUsagePurpose::ClientAuth,
            spec.days,
        )?;
        write(&tls.join(format!("{}.pem", who.user)), &cert, false)?;
        write(&tls.join(format!("{}-key.pem", who.user)), &key, true)?;
        let pw = password()?;
        let _ = writeln!(users, "{}:{pw}", who.user);
        let cfg = client_config(spec, &install, &who.user, &pw);
        write(
            &out.join("clients").join(format!("{}.json5", who.user)),
            &pretty(&cfg),
            true,
        )?;
    }
    write(&out.join("users.txt"), &users, true)?;
    let keys = out.join("keys");
    mkdir(&keys)?;
    for who in ["trainer", "controller"] {
        // The secret half offline, the public half (what `--trust` takes) with the rest.
        let public = wakeline_trust::Signer::generate(who)
            .and_then(|k| k.write(&offline.join(format!("{who}.key"))))
            .map_err(|e| LabError::Invalid(e.to_string()))?;
        let to = keys.join(format!("{who}.pub"));
        std::fs::copy(&public, &to).map_err(|e| LabError::Io(to.display().to_string(), e))?;
    }
    let router = out.join("router.json5");
    write(
        &router,
        &pretty(&router_config(spec, &install, &ids)),
        false,
    )?;
    Ok(LabFiles {
        dir: out.to_path_buf(),
        identities: ids,
        router_config: router,
    })
}

/// Takes identity `user` out of the lab under `dir`: its line of `users.txt` and its subject,
/// policy and rules of `router.json5` go, and it is listed in `revoked.txt`. Its certificate and
/// password then open nothing once the router restarts with the new files (the ACL requires
/// both, and the user is gone). Reissuing it needs the CA key (`offline/`).
pub fn revoke(dir: &Path, user: &str) -> Result<(), LabError> {
    let io = |p: &Path, e| LabError::Io(p.display().to_string(), e);
    let users_path = dir.join("users.txt");
    let users = std::fs::read_to_string(&users_path).map_err(|e| io(&users_path, e))?;
    let prefix = format!("{user}:");
    if !users.lines().any(|l| l.starts_with(&prefix)) {
        return Err(LabError::Invalid(format!(
            "{} has no user {user:?}",
            users_path.display()
        )));
    }
    let kept: String = users
        .lines()
        .filter(|l| !l.starts_with(&prefix))
        .map(|l| format!("{l}\n"))
        .collect();
    let router_path = dir.join("router.json5");
    let text = std::fs::read_to_string(&router_path).map_err(|e| io(&router_path, e))?;
    let body: String = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n");
    let mut cfg: Value = serde_json::from_str(&body)
        .map_err(|e| LabError::Invalid(format!("{}: {e}", router_path.display())))?;
    let acl = &mut cfg["access_control"];
    let mut rule_ids: Vec<Value> = Vec::new();
    if let Some(policies) = acl["policies"].as_array_mut() {
        for p in policies.iter().filter(|p| p["id"] == user) {
            rule_ids.extend(p["rules"].as_array().cloned().unwrap_or_default());
        }
        policies.retain(|p| p["id"] != user);
    }
    if let Some(subjects) = acl["subjects"].as_array_mut() {
        subjects.retain(|s| s["id"] != user);
    }
    if let Some(rules) = acl["rules"].as_array_mut() {
        rules.retain(|r| !rule_ids.contains(&r["id"]));
    }
    write(&users_path, &kept, true)?;
    write(&router_path, &pretty(&cfg), false)?;
    let revoked = dir.join("revoked.txt");
    let mut list = std::fs::read_to_string(&revoked).unwrap_or_default();
    list.push_str(&format!(
        "{user} {}\n",
        wakeline_common::unix_ns() / 1_000_000_000
    ));
    write(&revoked, &list, false)
}

fn pretty(v: &Value) -> String {
    let mut s = String::from(
        "// Made by `wakeline-router lab` (deploy/tls/make-lab). Regenerate rather than edit.\n",
    );
    s.push_str(&serde_json::to_string_pretty(v).unwrap_or_default());
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The package's directory, as cargo names it when it runs the test (a test binary reused from
    /// a build in another clone, through a shared target directory, would otherwise read the other
    /// clone's files), or as it was at build time.
    fn manifest_dir() -> std::ffi::OsString {
        std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
    }

    fn spec() -> LabSpec {
        LabSpec {
            robots: vec![
                RobotId::new("r1").expect("id"),
                RobotId::new("r2").expect("id"),
            ],
            hosts: vec!["localhost".into()],
            port: 7448,
            install_dir: None,
            days: DEFAULT_DAYS,
        }
    }

    #[test]
    fn civil_dates_are_right() {
        assert_eq!(civil(0), (1970, 1, 1));
        assert_eq!(civil(19_723), (2024, 1, 1));
        assert_eq!(civil(19_782), (2024, 2, 29));
        assert_eq!(civil(20_443), (2025, 12, 21));
    }

    /// deploy/zenoh/router.json5 is what the generator makes for the example lab (robots r1 and
    /// r2, router at wakeline-router.lab, files under /etc/wakeline): its ACLs cannot drift from
    /// the roles here. `WAKELINE_BLESS=1` rewrites it.
    #[test]
    fn the_shipped_router_config_is_the_generators() {
        let spec = LabSpec {
            hosts: vec!["wakeline-router.lab".into()],
            ..spec()
        };
        let dir = Path::new("/etc/wakeline");
        let made = pretty(&router_config(&spec, dir, &spec.identities()));
        let path = Path::new(&manifest_dir()).join("../../deploy/zenoh/router.json5");
        if std::env::var_os("WAKELINE_BLESS").is_some() {
            std::fs::write(&path, &made).expect("bless");
        }
        let shipped = std::fs::read_to_string(&path).expect("deploy/zenoh/router.json5");
        assert_eq!(
            shipped, made,
            "regenerate with WAKELINE_BLESS=1 cargo test -p wakeline-router"
        );
        assert!(!shipped.contains("tcp/"), "the router listens on TLS only");
        let parsed = zenoh::Config::from_json5(&made).expect("zenoh parses it");
        drop(parsed);
    }

    #[test]
    fn every_identity_has_a_policy_and_robots_are_confined_to_their_keys() {
        let ids = spec().identities();
        let users: Vec<&str> = ids.iter().map(|i| i.user.as_str()).collect();
        assert_eq!(
            users,
            [
                "robot-r1",
                "estimator-r1",
                "robot-r2",
                "estimator-r2",
                "estimator",
                "trainer",
                "worker",
                "storage",
                "controller",
                "formation",
                "monitor"
            ]
        );
        let acl = access_control(&ids);
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(acl["policies"].as_array().map(Vec::len), Some(ids.len()));
        let r1 = role_rules(&ids[0]);
        let puts: Vec<String> = r1
            .iter()
            .filter(|r| {
                r["permission"] == "allow"
                    && r["messages"]
                        .as_array()
                        .is_some_and(|m| m.contains(&json!("put")))
                    && r["flows"]
                        .as_array()
                        .is_some_and(|f| f.contains(&json!("ingress")))
            })
            .flat_map(|r| r["key_exprs"].as_array().cloned().unwrap_or_default())
            .filter_map(|k| k.as_str().map(str::to_owned))
            .collect();
        // Its edge's and actuator's keys, and nothing else of its own (no estimate, no command).
        assert_eq!(
            puts,
            [
                "wakeline/r1/all/pressure",
                "wakeline/r1/all/range",
                "wakeline/r1/trial",
                "wakeline/r1/status/edge",
                "wakeline/r1/status/actuator",
            ]
        );
        // Nobody but the trainer puts models.
        for who in &ids {
            let can = role_rules(who).iter().any(|r| {
                r["permission"] == "allow"
                    && r["flows"]
                        .as_array()
                        .is_some_and(|f| f.contains(&json!("ingress")))
                    && r["messages"]
                        .as_array()
                        .is_some_and(|m| m.contains(&json!("put")))
                    && r["key_exprs"].as_array().is_some_and(|k| {
                        k.iter().any(|k| {
                            let k = k.as_str().unwrap_or("");
                            k.starts_with("wakeline/models") || k == "wakeline/**"
                        })
                    })
            });
            assert_eq!(can, who.role == Role::Trainer, "{}", who.user);
        }
        // Nobody but the formation service commands a robot; a robot never commands itself.
        fn matches(pattern: &str, key: &str) -> bool {
            let (p, k): (Vec<&str>, Vec<&str>) =
                (pattern.split('/').collect(), key.split('/').collect());
            p.iter()
                .enumerate()
                .all(|(i, s)| *s == "**" || k.get(i).is_some_and(|k| s == k || *s == "*"))
                && (p.len() == k.len() || p.last() == Some(&"**"))
        }
        let key = "wakeline/r1/cmd/lateral";
        for who in &ids {
            let rs = role_rules(who);
            let puts = |permission: &str| {
                rs.iter().any(|r| {
                    r["permission"] == permission
                        && r["messages"]
                            .as_array()
                            .is_some_and(|m| m.contains(&json!("put")))
                        && r["flows"]
                            .as_array()
                            .is_some_and(|f| f.contains(&json!("ingress")))
                        && r["key_exprs"].as_array().is_some_and(|k| {
                            k.iter()
                                .any(|k| k.as_str().is_some_and(|k| matches(k, key)))
                        })
                })
            };
            assert_eq!(
                puts("allow") && !puts("deny"),
                who.role == Role::Formation,
                "{}",
                who.user
            );
        }
    }
}
