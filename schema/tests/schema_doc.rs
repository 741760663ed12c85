//! `schema/SCHEMA.md` and `schema/schema.json`: the wire schema written down once for every
//! language, generated from the Rust types by tracing their serde layout (field order, wire
//! types, enum tags), so they cannot drift from the code. Regenerate with
//! `WAKELINE_BLESS=1 cargo test -p wakeline-schema --test schema_doc`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;

use serde_reflection::{ContainerFormat, Format, Named, Tracer, TracerConfig, VariantFormat};
use wakeline_schema::codec::{ENCODING_PREFIX, MAX_MESSAGE_BYTES};

/// The package's directory, as cargo names it when it runs the test (a test binary reused from
/// a build in another clone, through a shared target directory, would otherwise read the other
/// clone's files), or as it was at build time.
fn manifest_dir() -> std::ffi::OsString {
    std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into())
}
use wakeline_schema::{
    Direction, Estimate, FollowMode, FormationSpec, FormationState, LateralCommand, LateralTarget,
    Message, ModelRecord, PressureSample, RangeSample, ServiceStatus, TrialEvent, TrialEventKind,
    TrialSource,
};

/// The messages of the keyspace: (name, version, where they travel).
fn messages() -> Vec<(&'static str, u32, &'static str)> {
    fn m<M: Message>(keys: &'static str) -> (&'static str, u32, &'static str) {
        (M::NAME, M::VERSION, keys)
    }
    vec![
        m::<PressureSample>("`wakeline/<robot>/all/pressure`"),
        m::<RangeSample>("`wakeline/<robot>/all/range`"),
        m::<TrialEvent>("`wakeline/<robot>/trial`"),
        m::<Estimate>("`wakeline/<robot>/estimate`"),
        m::<ServiceStatus>(
            "`wakeline/<robot>/status/<service>`, `wakeline/<node>/status/estimator`, `wakeline/storage/<node>/status`",
        ),
        m::<ModelRecord>("`wakeline/models/<name>`"),
        m::<LateralCommand>("`wakeline/<robot>/cmd/lateral`"),
        m::<FormationSpec>("`wakeline/formation/<name>/spec`"),
        m::<FormationState>("`wakeline/formation/<name>/state`"),
    ]
}

/// The wire revision: the sum of the message versions. A version only ever grows and a new
/// message adds its own, so every layout change raises it; the Python package's version ends
/// with it (`<workspace major>.<minor>.<revision>`).
fn revision() -> u32 {
    messages().iter().map(|m| m.1).sum()
}

fn registry() -> BTreeMap<String, ContainerFormat> {
    let mut t = Tracer::new(TracerConfig::default());
    // Enums first: tracing an enum on its own visits every variant.
    t.trace_simple_type::<TrialEventKind>().expect("traces");
    t.trace_simple_type::<TrialSource>().expect("traces");
    t.trace_simple_type::<Direction>().expect("traces");
    t.trace_simple_type::<FollowMode>().expect("traces");
    t.trace_simple_type::<LateralTarget>().expect("traces");
    t.trace_simple_type::<PressureSample>().expect("traces");
    t.trace_simple_type::<RangeSample>().expect("traces");
    t.trace_simple_type::<TrialEvent>().expect("traces");
    t.trace_simple_type::<Estimate>().expect("traces");
    t.trace_simple_type::<ServiceStatus>().expect("traces");
    t.trace_simple_type::<ModelRecord>().expect("traces");
    t.trace_simple_type::<LateralCommand>().expect("traces");
    t.trace_simple_type::<FormationSpec>().expect("traces");
    t.trace_simple_type::<FormationState>().expect("traces");
    t.registry().expect("every type traced completely")
}

/// A wire type in words: `u32`, `string`, `vec<f32>`, a type name.
fn ty(f: &Format) -> String {
    match f {
        Format::TypeName(n) => n.clone(),
        Format::Unit => "unit".into(),
        Format::Bool => "bool".into(),
        Format::I8 => "i8".into(),
        Format::I16 => "i16".into(),
        Format::I32 => "i32".into(),
        Format::I64 => "i64".into(),
        Format::U8 => "u8".into(),
        Format::U16 => "u16".into(),
        Format::U32 => "u32".into(),
        Format::U64 => "u64".into(),
        Format::F32 => "f32".into(),
        Format::F64 => "f64".into(),
        Format::Str => "string".into(),
        Format::Bytes => "bytes".into(),
        Format::Option(x) => format!("option<{}>", ty(x)),
        Format::Seq(x) => format!("vec<{}>", ty(x)),
        other => panic!("wire type {other:?} is not used by the schema; document it first"),
    }
}

fn fields(v: &[Named<Format>]) -> Vec<(String, String)> {
    v.iter().map(|n| (n.name.clone(), ty(&n.value))).collect()
}

/// One type: `{"struct": [[field, type], ...]}` or `{"enum": [[tag, variant, [[field, type]...]], ...]}`.
fn type_json(c: &ContainerFormat) -> serde_json::Value {
    match c {
        ContainerFormat::Struct(v) => serde_json::json!({ "struct": fields(v) }),
        ContainerFormat::Enum(vs) => {
            let vs: Vec<serde_json::Value> = vs
                .iter()
                .map(|(tag, n)| {
                    let f = match &n.value {
                        VariantFormat::Unit => Vec::new(),
                        VariantFormat::Struct(v) => fields(v),
                        other => panic!("variant {other:?} is not used by the schema"),
                    };
                    serde_json::json!([tag, n.name, f])
                })
                .collect();
            serde_json::json!({ "enum": vs })
        }
        other => panic!("container {other:?} is not used by the schema"),
    }
}

fn schema_json() -> String {
    let reg = registry();
    let msgs: serde_json::Map<String, serde_json::Value> = messages()
        .into_iter()
        .map(|(n, v, _)| (n.to_owned(), v.into()))
        .collect();
    let types: serde_json::Map<String, serde_json::Value> =
        reg.iter().map(|(n, c)| (n.clone(), type_json(c))).collect();
    let doc = serde_json::json!({
        "revision": revision(),
        "encoding_prefix": ENCODING_PREFIX,
        "max_message_bytes": MAX_MESSAGE_BYTES,
        "messages": msgs,
        "types": types,
    });
    serde_json::to_string_pretty(&doc).expect("json") + "\n"
}

fn link(t: &str, reg: &BTreeMap<String, ContainerFormat>) -> String {
    // `vec<SensorReading>` -> `vec<`[SensorReading](#sensorreading)`>`
    let inner = t
        .trim_start_matches("vec<")
        .trim_start_matches("option<")
        .trim_end_matches('>');
    if reg.contains_key(inner) {
        t.replace(inner, &format!("[{inner}](#{})", inner.to_lowercase()))
    } else {
        format!("`{t}`")
    }
}

fn schema_md() -> String {
    let reg = registry();
    let mut s = String::new();
    let w = &mut s;
    let _ = writeln!(w, "# The wakeline wire schema\n");
    let _ = writeln!(
        w,
        "Generated from the Rust types (`schema/src/messages.rs`) by \
         `WAKELINE_BLESS=1 cargo test -p wakeline-schema --test schema_doc`, which fails when this \
         file, `schema/schema.json` (the same, for programs) and the code differ. Golden vectors of \
         every message are in `schema/golden/` (`.bin` and its JSON rendering).\n"
    );
    let _ = writeln!(
        w,
        "Wire revision **{}**: the sum of the message versions below, so it grows with every \
         layout change. The Python package `clients/python` (`wakeline`) has version \
         `{}.{}.{}` and reads exactly these versions.\n",
        revision(),
        env!("CARGO_PKG_VERSION_MAJOR"),
        env!("CARGO_PKG_VERSION_MINOR"),
        revision()
    );
    let _ = writeln!(w, "## Layout\n");
    let _ = writeln!(
        w,
        "The bincode 1.x legacy layout, frozen: fields in the order below with no padding or \
         names; integers little-endian fixed-width; `f32` IEEE-754 little-endian; `bool` one byte, \
         0 or 1 (anything else is an error); `string` a `u64` byte length then UTF-8 (invalid \
         UTF-8 is an error); `vec<T>` a `u64` count then the items; an enum a `u32` tag (the \
         variant's index below; an unknown tag is an error) then the variant's fields. A payload \
         holds exactly one message (trailing bytes are an error) of at most {MAX_MESSAGE_BYTES} \
         bytes.\n"
    );
    let _ = writeln!(
        w,
        "Every zenoh sample carries its type in the encoding: \
         `{ENCODING_PREFIX};wakeline.<Type>.v<N>`. A reader refuses another type or version \
         than it reads; a layout change is a new version.\n"
    );
    let _ = writeln!(
        w,
        "## Signatures\n\n\
         A `ModelRecord` (v2) carries the trainer's ed25519 public key and signature over \
         `\"wakeline model record v2\" 0x00` followed by the SHA-256 of the record encoded with an \
         empty `model_id`, `signer_key` and `signature`; `model_id` is `<name>-` and the first 6 \
         bytes of that digest in hex, so a loader recomputes it and refuses a changed record. A \
         v1 record (no signature, an FNV id) is migrated on reading. A signed `TrialEvent` carries \
         its signature as the zenoh attachment: the 32-byte public key then the 64-byte signature \
         over `\"wakeline trial event v1\" 0x00`, the key expression, `0x00`, and the payload.\n"
    );
    let _ = writeln!(w, "## Messages\n");
    let _ = writeln!(w, "| message | version | encoding | keys |");
    let _ = writeln!(w, "|---|---|---|---|");
    for (n, v, keys) in messages() {
        let _ = writeln!(
            w,
            "| [{n}](#{}) | {v} | `{ENCODING_PREFIX};wakeline.{n}.v{v}` | {keys} |",
            n.to_lowercase()
        );
    }
    let _ = writeln!(w, "\n## Types\n");
    for (name, c) in &reg {
        let _ = writeln!(w, "### {name}\n");
        match c {
            ContainerFormat::Struct(v) => {
                let _ = writeln!(w, "| # | field | wire type |");
                let _ = writeln!(w, "|---|---|---|");
                for (i, (f, t)) in fields(v).iter().enumerate() {
                    let _ = writeln!(w, "| {} | `{f}` | {} |", i + 1, link(t, &reg));
                }
            }
            ContainerFormat::Enum(vs) => {
                let _ = writeln!(w, "| tag | variant | fields, in order |");
                let _ = writeln!(w, "|---|---|---|");
                for (tag, n) in vs {
                    let f = match &n.value {
                        VariantFormat::Struct(v) => fields(v)
                            .iter()
                            .map(|(f, t)| format!("`{f}`: {}", link(t, &reg)))
                            .collect::<Vec<_>>()
                            .join(", "),
                        _ => "—".into(),
                    };
                    let _ = writeln!(w, "| {tag} | `{}` | {f} |", n.name);
                }
            }
            other => panic!("container {other:?} is not used by the schema"),
        }
        let _ = writeln!(w);
    }
    s
}

fn dir() -> PathBuf {
    std::path::PathBuf::from(manifest_dir())
}

#[test]
fn schema_md_and_json_match_the_code() {
    let bless = std::env::var_os("WAKELINE_BLESS").is_some();
    for (file, text) in [("SCHEMA.md", schema_md()), ("schema.json", schema_json())] {
        let path = dir().join(file);
        if bless {
            std::fs::write(&path, &text).expect("writes");
            continue;
        }
        let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            on_disk == text,
            "{} differs from the Rust types: regenerate it with \
             `WAKELINE_BLESS=1 cargo test -p wakeline-schema --test schema_doc` (and bump the \
             message's VERSION if a layout changed)",
            path.display()
        );
    }
}

#[test]
fn the_trace_sees_every_variant_in_declaration_order() {
    // TrialEventKind's tags are its declaration order; a reordering would be a silent wire break.
    let reg = registry();
    let Some(ContainerFormat::Enum(vs)) = reg.get("TrialEventKind") else {
        panic!("TrialEventKind is an enum");
    };
    let names: Vec<&str> = vs.values().map(|n| n.name.as_str()).collect();
    assert_eq!(
        names,
        ["Start", "PropellerOn", "PassStart", "PassEnd", "Stop"]
    );
    let Some(ContainerFormat::Struct(f)) = reg.get("Estimate") else {
        panic!("Estimate is a struct");
    };
    assert_eq!(f[0].name, "robot");
}

/// The README's keyspace table is the topology's (`wakeline_schema::topology::keyspace_table`),
/// between its markers; regenerated with the same `WAKELINE_BLESS=1`.
#[test]
fn the_readme_keyspace_table_is_the_topologys() {
    const BEGIN: &str = "<!-- keyspace: generated from schema/src/topology.rs -->\n";
    const END: &str = "<!-- keyspace: end -->\n";
    let path = dir().join("..").join("README.md");
    let readme = std::fs::read_to_string(&path).expect("README.md");
    let (Some(a), Some(b)) = (readme.find(BEGIN), readme.find(END)) else {
        panic!("README.md has no keyspace markers ({BEGIN:?} … {END:?})");
    };
    let table = wakeline_schema::topology::keyspace_table();
    let current = &readme[a + BEGIN.len()..b];
    if std::env::var_os("WAKELINE_BLESS").is_some() {
        let mut out = readme[..a + BEGIN.len()].to_owned();
        out.push_str(&table);
        out.push_str(&readme[b..]);
        std::fs::write(&path, out).expect("writes");
        return;
    }
    assert!(
        current == table,
        "README.md's keyspace table differs from the topology: regenerate it with \
         `WAKELINE_BLESS=1 cargo test -p wakeline-schema --test schema_doc`"
    );
}
