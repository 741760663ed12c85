//! The crate graph's direction is a checked rule, read from `cargo metadata`:
//!
//! - the runtime services (edge, estimator, storage, router) depend on no other service, on the testbed
//!   or on the trainer, except through dev-dependencies or an optional dependency that no default
//!   feature turns on (the edge's `sim`);
//! - the shared crates (schema, rng, trust, sensors, common, estimate, model, recordings) depend on no
//!   service, not even for their tests (dev-dependencies count here); the estimation chain
//!   (estimate) on nothing of ours but the schema, the random generator (rng) on nothing of
//!   ours, and the model on nothing of ours but the schema, the estimation chain and trust;
//! - the testbed (the simulated tank) depends on shared crates only;
//! - the training side (the trainer) may use the testbed and the edge's and storage's libraries
//!   (its trial sources replay the edge's acquisition and read storage's files), and no service
//!   depends on it.
//!
//! `app/` (the `wakeline` command that starts every service) and `tests/` are hosts, not services.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;

use serde_json::Value;

/// The package's directory, as cargo names it when it runs the test (a test binary reused from
/// a build in another clone, through a shared target directory, would otherwise read the other
/// clone's files), or as it was at build time.
fn manifest_dir() -> std::ffi::OsString {
    std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

const RUNTIME: &[&str] = &[
    "wakeline-edge",
    "wakeline-estimator",
    "wakeline-storage",
    "wakeline-router",
    "wakeline-formation",
];
const SHARED: &[&str] = &[
    "wakeline-schema",
    "wakeline-rng",
    "wakeline-trust",
    "wakeline-sensors",
    "wakeline-common",
    "wakeline-estimate",
    "wakeline-model",
    "wakeline-recordings",
];
const TESTBED: &str = "wakeline-testbed";
const TRAINER: &str = "wakeline-trainer";

/// One package's dependencies on workspace crates that count: normal and build dependencies,
/// optional ones only where a default feature turns them on; with `dev`, dev-dependencies too.
fn effective_deps(pkg: &Value, ours: &BTreeSet<String>, dev: bool) -> BTreeSet<String> {
    let features: BTreeMap<String, Vec<String>> = pkg["features"]
        .as_object()
        .map(|m| {
            m.iter()
                .map(|(k, v)| {
                    let list = v
                        .as_array()
                        .map(|a| {
                            a.iter()
                                .filter_map(|x| x.as_str().map(String::from))
                                .collect()
                        })
                        .unwrap_or_default();
                    (k.clone(), list)
                })
                .collect()
        })
        .unwrap_or_default();
    // The optional dependencies that the default features enable, transitively.
    let mut enabled = BTreeSet::new();
    let mut todo = vec!["default".to_string()];
    let mut seen = BTreeSet::new();
    while let Some(f) = todo.pop() {
        if !seen.insert(f.clone()) {
            continue;
        }
        for item in features.get(&f).into_iter().flatten() {
            let item = item.strip_prefix("dep:").unwrap_or(item);
            let dep = item.split('/').next().unwrap_or(item).trim_end_matches('?');
            enabled.insert(dep.to_string());
            if features.contains_key(item) {
                todo.push(item.to_string());
            }
        }
    }
    pkg["dependencies"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|d| dev || d["kind"].as_str() != Some("dev"))
        .filter(|d| {
            let name = d["name"].as_str().unwrap_or_default();
            let renamed = d["rename"].as_str().unwrap_or(name);
            !d["optional"].as_bool().unwrap_or(false) || enabled.contains(renamed)
        })
        .filter_map(|d| d["name"].as_str().map(String::from))
        .filter(|n| ours.contains(n))
        .collect()
}

/// Every broken rule, in words.
fn violations(metadata: &Value) -> Vec<String> {
    let pkgs: Vec<&Value> = metadata["packages"]
        .as_array()
        .into_iter()
        .flatten()
        .collect();
    let ours: BTreeSet<String> = pkgs
        .iter()
        .filter_map(|p| p["name"].as_str().map(String::from))
        .collect();
    let mut out = Vec::new();
    for p in &pkgs {
        let name = p["name"].as_str().unwrap_or_default();
        // A shared crate's tests may not need a service or the simulator either.
        let deps = effective_deps(p, &ours, SHARED.contains(&name));
        for d in &deps {
            let d = d.as_str();
            let why = if RUNTIME.contains(&name)
                && (RUNTIME.contains(&d) || d == TESTBED || d == TRAINER)
            {
                Some("a runtime service may depend on schema, sensors, common and model only")
            } else if SHARED.contains(&name) && !SHARED.contains(&d) {
                Some("a shared crate may not depend on a service, the testbed or the trainer")
            } else if name == "wakeline-model"
                && ![
                    "wakeline-schema",
                    "wakeline-estimate",
                    "wakeline-trust",
                    "wakeline-rng",
                ]
                .contains(&d)
            {
                Some("the model depends on the schema, the estimation chain and trust (and burn) only")
            } else if name == "wakeline-estimate"
                && !["wakeline-schema", "wakeline-rng"].contains(&d)
            {
                Some("the estimation chain depends on the schema only (the generator in its tests)")
            } else if name == "wakeline-recordings" && d != "wakeline-schema" {
                Some("the recordings' reader depends on the schema only")
            } else if name == "wakeline-rng" {
                Some("the random generator depends on nothing of ours")
            } else if name == TESTBED && !SHARED.contains(&d) {
                Some("the testbed may depend on shared crates only")
            } else if d == TRAINER && name != "wakeline-tests" {
                Some("nothing but the tests depends on the trainer")
            } else {
                None
            };
            if let Some(why) = why {
                out.push(format!("{name} depends on {d}: {why}"));
            }
        }
    }
    out
}

fn metadata() -> Value {
    let root = Path::new(&manifest_dir()).join("..");
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(&root)
        .output()
        .expect("run cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON")
}

#[test]
fn the_workspace_keeps_its_dependency_direction() {
    let m = metadata();
    let names: Vec<&str> = m["packages"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|p| p["name"].as_str())
        .collect();
    for must in [
        "wakeline-edge",
        "wakeline-estimator",
        "wakeline-storage",
        "wakeline-model",
        TRAINER,
        TESTBED,
    ] {
        assert!(
            names.contains(&must),
            "{must} is not in the workspace: {names:?}"
        );
    }
    let v = violations(&m);
    assert!(
        v.is_empty(),
        "dependency rules broken:\n  {}",
        v.join("\n  ")
    );
}

/// Adds a dependency of `from` on `to` to the metadata, as `cargo metadata` would list it.
fn with_dep(m: &Value, from: &str, to: &str, kind: Option<&str>, optional: bool) -> Value {
    let mut m = m.clone();
    let pkgs = m["packages"].as_array_mut().expect("packages");
    let p = pkgs
        .iter_mut()
        .find(|p| p["name"] == from)
        .expect("package");
    p["dependencies"]
        .as_array_mut()
        .expect("dependencies")
        .push(serde_json::json!({
            "name": to, "kind": kind, "optional": optional, "rename": null,
            "features": [], "uses_default_features": true, "req": "*",
        }));
    m
}

#[test]
fn the_rule_check_catches_wrong_dependencies() {
    let m = metadata();
    let cases = [
        (
            "wakeline-estimator",
            TESTBED,
            None,
            "wakeline-estimator depends on wakeline-testbed",
        ),
        (
            "wakeline-estimator",
            "wakeline-storage",
            None,
            "wakeline-estimator depends on wakeline-storage",
        ),
        (
            "wakeline-edge",
            TRAINER,
            Some("build"),
            "wakeline-edge depends on wakeline-trainer",
        ),
        (
            "wakeline-storage",
            "wakeline-edge",
            None,
            "wakeline-storage depends on wakeline-edge",
        ),
        (
            "wakeline-model",
            "wakeline-common",
            None,
            "wakeline-model depends on wakeline-common",
        ),
        (
            "wakeline-common",
            "wakeline-estimator",
            None,
            "wakeline-common depends on wakeline-estimator",
        ),
        (
            "wakeline-testbed",
            "wakeline-edge",
            None,
            "wakeline-testbed depends on wakeline-edge",
        ),
        (
            "wakeline",
            TRAINER,
            None,
            "wakeline depends on wakeline-trainer",
        ),
        (
            "wakeline-estimate",
            "wakeline-model",
            None,
            "wakeline-estimate depends on wakeline-model",
        ),
        (
            "wakeline-model",
            TESTBED,
            Some("dev"),
            "wakeline-model depends on wakeline-testbed",
        ),
        (
            "wakeline-rng",
            "wakeline-schema",
            None,
            "wakeline-rng depends on wakeline-schema",
        ),
    ];
    for (from, to, kind, expect) in cases {
        let v = violations(&with_dep(&m, from, to, kind, false));
        assert!(
            v.iter().any(|l| l.starts_with(expect)),
            "{from} → {to} was not caught: {v:?}"
        );
    }
    let base = violations(&m);
    // Dev-dependencies and optional dependencies behind a non-default feature are allowed …
    assert_eq!(
        violations(&with_dep(
            &m,
            "wakeline-estimator",
            TESTBED,
            Some("dev"),
            false
        )),
        base
    );
    assert_eq!(
        violations(&with_dep(&m, "wakeline-estimator", TESTBED, None, true)),
        base
    );
    // … but not once a default feature turns the optional one on.
    let mut on = with_dep(&m, "wakeline-estimator", TESTBED, None, true);
    let pkgs = on["packages"].as_array_mut().expect("packages");
    let est = pkgs
        .iter_mut()
        .find(|p| p["name"] == "wakeline-estimator")
        .expect("estimator");
    est["features"]["default"] = serde_json::json!(["sim"]);
    est["features"]["sim"] = serde_json::json!(["dep:wakeline-testbed"]);
    let v = violations(&on);
    assert!(
        v.iter()
            .any(|l| l.starts_with("wakeline-estimator depends on wakeline-testbed")),
        "{v:?}"
    );
}
