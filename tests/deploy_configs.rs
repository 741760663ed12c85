//! The zenoh configs shipped in deploy/ parse with this zenoh version (ACL and TLS sections
//! included), so an operator's first start does not fail on syntax.

#[test]
fn deploy_configs_parse() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/zenoh");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).expect("deploy/zenoh exists") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "json5") {
            zenoh::Config::from_file(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            n += 1;
        }
    }
    assert!(
        n >= 3,
        "expected the peer, router and client configs, found {n}"
    );
}
