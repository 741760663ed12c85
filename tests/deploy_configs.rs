//! The zenoh configs shipped in deploy/ parse with this zenoh version (ACL and TLS sections
//! included), so an operator's first start does not fail on syntax.

/// The package's directory, as cargo names it when it runs the test (a test binary reused from
/// a build in another clone, through a shared target directory, would otherwise read the other
/// clone's files), or as it was at build time.
fn manifest_dir() -> std::ffi::OsString {
    std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}

#[test]
fn deploy_configs_parse() {
    let dir = std::path::Path::new(&manifest_dir()).join("../deploy/zenoh");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).expect("deploy/zenoh exists") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "json5") {
            zenoh::Config::from_file(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 2, "expected the peer and router configs, found {n}");
}

/// No secret is checked in: client configs with passwords are made per lab by
/// `deploy/tls/make-lab`, never shipped.
#[test]
fn deploy_holds_no_password_or_key() {
    let root = std::path::Path::new(&manifest_dir()).join("../deploy");
    let mut todo = vec![root];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).expect("readable") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                todo.push(p);
                continue;
            }
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            for needle in [
                "\"password\"",
                "password:",
                "PRIVATE KEY",
                "wakeline-ed25519-secret",
            ] {
                assert!(!text.contains(needle), "{} contains {needle}", p.display());
            }
        }
    }
}
