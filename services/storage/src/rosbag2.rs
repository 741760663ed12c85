//! A trial as a ROS 2 bag: a rosbag2 directory (`metadata.yaml` and one MCAP file with the `ros2`
//! profile), each wakeline message CDR-encoded under a `wakeline_msgs/msg/<Type>` definition
//! (`ros2msg`) written here once: the `.msg` text and the encoder are both read off [`DEFS`], so
//! they cannot disagree.
//!
//! The mapping (docs/ros2.md):
//! - a key becomes a topic: `wakeline/f1/all/pressure` → `/wakeline/f1/all/pressure` (a character
//!   ROS names do not allow becomes `_`; a segment that starts with a digit gets a `_` in front);
//! - integers, floats, bools and strings keep their width; a list becomes an unbounded sequence;
//! - a Rust enum becomes a message with `uint8 variant` (constants name the variants, in
//!   declaration order) and the fields of every variant, those of the other variants left at 0
//!   or empty;
//! - the bag's log time is storage's log time, and nothing else changes.

use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;
use mcap::WriteOptions;
use serde_json::Value;

use crate::read::StoredMessage;

/// The ROS 2 package the types are in.
pub const PACKAGE: &str = "wakeline_msgs";

/// A field's type.
#[derive(Debug, Clone, Copy)]
pub enum Ty {
    Bool,
    U8,
    U16,
    U32,
    U64,
    I32,
    F32,
    Str,
    Msg(&'static Def),
    Seq(&'static Ty),
}

/// One message definition; `variants` makes it an enum's message (JSON: a variant's name, or an
/// object `{name: {fields}}`).
#[derive(Debug)]
pub struct Def {
    pub name: &'static str,
    pub fields: &'static [(&'static str, Ty)],
    pub variants: &'static [&'static str],
}

const F32S: Ty = Ty::Seq(&Ty::F32);

pub const SENSOR_READING: Def = Def {
    name: "SensorReading",
    fields: &[
        ("d1", Ty::U32),
        ("d2", Ty::U32),
        ("temp_centi_c", Ty::I32),
        ("pressure_pa", Ty::I32),
        ("debiased_pa", Ty::F32),
        ("fault", Ty::U8),
    ],
    variants: &[],
};
pub const PRESSURE_SAMPLE: Def = Def {
    name: "PressureSample",
    fields: &[
        ("seq", Ty::U64),
        ("epoch", Ty::U32),
        ("device_time_us", Ty::U64),
        ("host_time_ns", Ty::U64),
        ("sensors", Ty::Seq(&Ty::Msg(&SENSOR_READING))),
        ("baseline_ready", Ty::Bool),
    ],
    variants: &[],
};
pub const RANGE_SAMPLE: Def = Def {
    name: "RangeSample",
    fields: &[
        ("seq", Ty::U64),
        ("epoch", Ty::U32),
        ("device_time_us", Ty::U64),
        ("host_time_ns", Ty::U64),
        ("adc", Ty::U16),
        ("range_mm", Ty::F32),
        ("x_mm", Ty::F32),
    ],
    variants: &[],
};
pub const DIRECTION: Def = Def {
    name: "Direction",
    fields: &[],
    variants: &["P", "N"],
};
pub const TRIAL_EVENT_KIND: Def = Def {
    name: "TrialEventKind",
    fields: &[
        ("index", Ty::U32),
        ("direction", Ty::Msg(&DIRECTION)),
        ("completed", Ty::Bool),
        ("reason", Ty::Str),
    ],
    variants: &["Start", "PropellerOn", "PassStart", "PassEnd", "Stop"],
};
pub const TRIAL_SOURCE: Def = Def {
    name: "TrialSource",
    fields: &[("seed", Ty::U64), ("file", Ty::Str)],
    variants: &["Testbed", "Guide", "Operator", "Recording"],
};
pub const TRIAL_CONFIG: Def = Def {
    name: "TrialConfig",
    fields: &[
        ("y_mm", Ty::F32),
        ("speed_mm_min", Ty::F32),
        ("repetitions", Ty::U32),
        ("x_limit_mm", Ty::F32),
        ("source", Ty::Msg(&TRIAL_SOURCE)),
    ],
    variants: &[],
};
pub const TRIAL_EVENT: Def = Def {
    name: "TrialEvent",
    fields: &[
        ("trial_id", Ty::Str),
        ("kind", Ty::Msg(&TRIAL_EVENT_KIND)),
        ("device_time_us", Ty::U64),
        ("host_time_ns", Ty::U64),
        ("config", Ty::Msg(&TRIAL_CONFIG)),
    ],
    variants: &[],
};
pub const STATE_ESTIMATE: Def = Def {
    name: "StateEstimate",
    fields: &[
        ("x_norm", Ty::F32),
        ("x_mm", Ty::F32),
        ("speed_probs", F32S),
        ("direction_probs", F32S),
    ],
    variants: &[],
};
pub const PASS_ESTIMATE: Def = Def {
    name: "PassEstimate",
    fields: &[
        ("index", Ty::U32),
        ("since_start_s", Ty::F32),
        ("span_s", Ty::F32),
        ("speed_mm_min", Ty::F32),
        ("speed_probs", F32S),
        ("direction_probs", F32S),
        ("x_mm", Ty::F32),
    ],
    variants: &[],
};
pub const ESTIMATE: Def = Def {
    name: "Estimate",
    fields: &[
        ("robot", Ty::Str),
        ("epoch", Ty::U32),
        ("seq", Ty::U64),
        ("host_time_ns", Ty::U64),
        ("fused", Ty::Msg(&STATE_ESTIMATE)),
        ("single", Ty::Msg(&STATE_ESTIMATE)),
        ("pass_estimate", Ty::Msg(&PASS_ESTIMATE)),
        ("x_reliable", Ty::Bool),
        ("speed_classes_mm_min", F32S),
        ("model_id", Ty::Str),
        ("latency_us", Ty::U32),
        ("node", Ty::Str),
    ],
    variants: &[],
};
pub const COUNTER: Def = Def {
    name: "Counter",
    fields: &[("name", Ty::Str), ("value", Ty::U64)],
    variants: &[],
};
pub const SERVICE_STATUS: Def = Def {
    name: "ServiceStatus",
    fields: &[
        ("service", Ty::Str),
        ("node", Ty::Str),
        ("uptime_ms", Ty::U64),
        ("host_time_ns", Ty::U64),
        ("state", Ty::Str),
        ("counters", Ty::Seq(&Ty::Msg(&COUNTER))),
    ],
    variants: &[],
};

/// ROS field names that are not the JSON's: `pass` is a keyword in Python, and ROS 2's Python
/// code (and rosbags) would rename it `pass_`.
const RENAMED: &[(&str, &str)] = &[("pass_estimate", "pass")];

/// The JSON field a ROS field is read from.
fn json_name(ros: &str) -> &str {
    RENAMED
        .iter()
        .find(|(r, _)| *r == ros)
        .map_or(ros, |(_, j)| j)
}

/// The top-level messages a trial file holds (storage's [`crate::convert::TYPES`]).
pub const DEFS: [&Def; 5] = [
    &PRESSURE_SAMPLE,
    &RANGE_SAMPLE,
    &TRIAL_EVENT,
    &ESTIMATE,
    &SERVICE_STATUS,
];

pub fn def_of(ty: &str) -> Option<&'static Def> {
    DEFS.iter().copied().find(|d| d.name == ty)
}

/// `ROS_TYPE` of a definition: `wakeline_msgs/msg/Name`.
pub fn ros_type(d: &Def) -> String {
    format!("{PACKAGE}/msg/{}", d.name)
}

fn upper_snake(s: &str) -> String {
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

fn ty_text(t: &Ty) -> String {
    match t {
        Ty::Bool => "bool".into(),
        Ty::U8 => "uint8".into(),
        Ty::U16 => "uint16".into(),
        Ty::U32 => "uint32".into(),
        Ty::U64 => "uint64".into(),
        Ty::I32 => "int32".into(),
        Ty::F32 => "float32".into(),
        Ty::Str => "string".into(),
        Ty::Msg(d) => format!("{PACKAGE}/{}", d.name),
        Ty::Seq(e) => format!("{}[]", ty_text(e)),
    }
}

/// The `.msg` text of one definition (its own fields only).
pub fn msg_text(d: &Def) -> String {
    let mut s = String::new();
    if !d.variants.is_empty() {
        for (i, v) in d.variants.iter().enumerate() {
            s += &format!("uint8 {}={i}\n", upper_snake(v));
        }
        s += "uint8 variant\n";
    }
    for (name, t) in d.fields {
        s += &format!("{} {name}\n", ty_text(t));
    }
    s
}

fn deps(t: &Ty, out: &mut Vec<&'static Def>) {
    match t {
        Ty::Msg(d) if !out.iter().any(|x| std::ptr::eq(*x, *d)) => {
            out.push(d);
            for (_, f) in d.fields {
                deps(f, out);
            }
        }
        Ty::Seq(e) => deps(e, out),
        _ => {}
    }
}

/// The MCAP schema data (`ros2msg`): the definition, then each nested one after a separator line
/// and `MSG: package/Name`, as `ros2 bag record` writes them.
pub fn schema_text(d: &Def) -> String {
    let mut s = msg_text(d);
    let mut nested = Vec::new();
    for (_, f) in d.fields {
        deps(f, &mut nested);
    }
    for n in nested {
        s += &format!(
            "{}\nMSG: {PACKAGE}/{}\n{}",
            "=".repeat(80),
            n.name,
            msg_text(n)
        );
    }
    s
}

#[derive(Debug, thiserror::Error)]
pub enum RosbagError {
    #[error("{ty}.{field}: {why}")]
    Field {
        ty: &'static str,
        field: String,
        why: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("{0} exists and is not empty: give --out a new directory")]
    Exists(PathBuf),
    #[error("a stored {ty} message is not valid JSON: {source}")]
    Json {
        ty: String,
        source: serde_json::Error,
    },
}

/// CDR (XCDR1, little-endian, as ROS 2's Fast-CDR): each primitive aligned to its size from the
/// start of the payload after the 4-byte encapsulation header.
struct Cdr {
    buf: Vec<u8>,
}

impl Cdr {
    fn new() -> Self {
        Self {
            buf: vec![0x00, 0x01, 0x00, 0x00],
        }
    }
    fn align(&mut self, n: usize) {
        while (self.buf.len() - 4) % n != 0 {
            self.buf.push(0);
        }
    }
    fn put(&mut self, bytes: &[u8]) {
        self.align(bytes.len());
        self.buf.extend_from_slice(bytes);
    }
    fn string(&mut self, s: &str) {
        self.put(&(s.len() as u32 + 1).to_le_bytes());
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
}

fn field_err(d: &Def, field: &str, why: impl Into<String>) -> RosbagError {
    RosbagError::Field {
        ty: d.name,
        field: field.to_owned(),
        why: why.into(),
    }
}

fn encode_ty(
    c: &mut Cdr,
    owner: &Def,
    field: &str,
    t: &Ty,
    v: Option<&Value>,
) -> Result<(), RosbagError> {
    let bad = |want: &str| field_err(owner, field, format!("{want} expected, got {v:?}"));
    // A field absent from the JSON is an enum's other variant's: its zero value.
    let uint = |max: u64| -> Result<u64, RosbagError> {
        match v {
            None => Ok(0),
            Some(v) => v
                .as_u64()
                .filter(|x| *x <= max)
                .ok_or_else(|| bad("an unsigned integer")),
        }
    };
    match t {
        Ty::Bool => c.put(&[u8::from(match v {
            None => false,
            Some(v) => v.as_bool().ok_or_else(|| bad("a bool"))?,
        })]),
        Ty::U8 => c.put(&[uint(u8::MAX.into())? as u8]),
        Ty::U16 => c.put(&(uint(u16::MAX.into())? as u16).to_le_bytes()),
        Ty::U32 => c.put(&(uint(u32::MAX.into())? as u32).to_le_bytes()),
        Ty::U64 => c.put(&uint(u64::MAX)?.to_le_bytes()),
        Ty::I32 => {
            let x = match v {
                None => 0,
                Some(v) => v
                    .as_i64()
                    .and_then(|x| i32::try_from(x).ok())
                    .ok_or_else(|| bad("an i32"))?,
            };
            c.put(&x.to_le_bytes())
        }
        Ty::F32 => {
            let x = match v {
                None => 0.0,
                Some(v) => v.as_f64().ok_or_else(|| bad("a number"))? as f32,
            };
            c.put(&x.to_le_bytes())
        }
        Ty::Str => c.string(match v {
            None => "",
            Some(v) => v.as_str().ok_or_else(|| bad("a string"))?,
        }),
        Ty::Seq(e) => {
            let items: &[Value] = match v {
                None => &[],
                Some(v) => v.as_array().ok_or_else(|| bad("a list"))?,
            };
            c.put(&(items.len() as u32).to_le_bytes());
            for (i, it) in items.iter().enumerate() {
                encode_ty(c, owner, &format!("{field}[{i}]"), e, Some(it))?;
            }
        }
        Ty::Msg(d) => encode_msg(c, d, v)?,
    }
    Ok(())
}

fn encode_msg(c: &mut Cdr, d: &Def, v: Option<&Value>) -> Result<(), RosbagError> {
    let fields = if d.variants.is_empty() {
        match v {
            None => None,
            Some(Value::Object(o)) => Some(o),
            Some(other) => {
                return Err(field_err(d, "", format!("an object expected, got {other}")))
            }
        }
    } else {
        // serde's externally tagged enum: "Name" for a unit variant, {"Name": {..}} otherwise.
        let (name, inner) = match v {
            None => (d.variants[0], None),
            Some(Value::String(s)) => (s.as_str(), None),
            Some(Value::Object(o)) if o.len() == 1 => {
                let (k, inner) = o.iter().next().expect("one entry");
                (k.as_str(), inner.as_object())
            }
            Some(other) => {
                return Err(field_err(
                    d,
                    "variant",
                    format!("a variant expected, got {other}"),
                ))
            }
        };
        let i = d
            .variants
            .iter()
            .position(|x| *x == name)
            .ok_or_else(|| field_err(d, "variant", format!("unknown variant {name}")))?;
        c.put(&[i as u8]);
        inner
    };
    // A struct that is there must have every field (a missing one would become a silent 0); the
    // fields of an enum's other variants, and of a struct that is not there, are 0 or empty.
    let required = d.variants.is_empty() && fields.is_some();
    for (name, t) in d.fields {
        let f = fields.and_then(|o| o.get(json_name(name)));
        if required && f.is_none() {
            return Err(field_err(d, name, "missing"));
        }
        encode_ty(c, d, name, t, f)?;
    }
    Ok(())
}

/// One message's JSON as CDR bytes under its definition. Every field of a struct must be there
/// (a missing one is an error: it would otherwise become a silent 0).
pub fn encode_json(d: &'static Def, json: &Value) -> Result<Vec<u8>, RosbagError> {
    let mut c = Cdr::new();
    encode_msg(&mut c, d, Some(json))?;
    Ok(c.buf)
}

/// A wakeline key as a ROS 2 topic name.
pub fn topic_name(key: &str) -> String {
    let mut out = String::new();
    for seg in key.split('/').filter(|s| !s.is_empty()) {
        out.push('/');
        if seg.starts_with(|c: char| c.is_ascii_digit()) {
            out.push('_');
        }
        out.extend(seg.chars().map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' {
                c
            } else {
                '_'
            }
        }));
    }
    out
}

/// What an export wrote and left out.
#[derive(Debug, Default)]
pub struct ExportReport {
    pub dir: PathBuf,
    pub messages: u64,
    /// Per topic: (ROS type, count).
    pub topics: BTreeMap<String, (String, u64)>,
    /// Payloads kept raw or refused by the recorder: they have no ROS type.
    pub skipped: u64,
}

/// Writes `msgs` (a trial file's, in order) as a rosbag2 directory `dir` (created; it must not
/// exist or be empty).
pub fn export(msgs: &[StoredMessage], dir: &Path) -> Result<ExportReport, RosbagError> {
    let io = |path: &Path| {
        let path = path.to_owned();
        move |source| RosbagError::Io { path, source }
    };
    if dir.exists() && std::fs::read_dir(dir).map_err(io(dir))?.next().is_some() {
        return Err(RosbagError::Exists(dir.to_owned()));
    }
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let stem = dir
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "bag".into());
    let file_name = format!("{stem}_0.mcap");
    let path = dir.join(&file_name);
    let f = std::fs::File::create(&path).map_err(io(&path))?;
    let mcap_err = |source| RosbagError::Mcap {
        path: path.clone(),
        source,
    };
    let mut w = WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("ros2")
        .library(concat!("wakeline-storage ", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(f))
        .map_err(mcap_err)?;
    let mut schemas: BTreeMap<&str, u16> = BTreeMap::new();
    let mut channels: BTreeMap<String, u16> = BTreeMap::new();
    let mut report = ExportReport {
        dir: dir.to_owned(),
        ..Default::default()
    };
    let (mut first, mut last) = (u64::MAX, 0u64);
    let mut seq = 0u32;
    for m in msgs {
        let Some(d) =
            m.ty.as_deref()
                .filter(|_| !m.is_rejected() && m.message_encoding == "json")
                .and_then(def_of)
        else {
            report.skipped += 1;
            continue;
        };
        let json: Value = serde_json::from_slice(&m.data).map_err(|source| RosbagError::Json {
            ty: d.name.into(),
            source,
        })?;
        let cdr = encode_json(d, &json)?;
        let schema_id = match schemas.get(d.name) {
            Some(&id) => id,
            None => {
                let id = w
                    .add_schema(&ros_type(d), "ros2msg", schema_text(d).as_bytes())
                    .map_err(mcap_err)?;
                schemas.insert(d.name, id);
                id
            }
        };
        let topic = topic_name(&m.topic);
        let channel_id = match channels.get(&topic) {
            Some(&id) => id,
            None => {
                let mut meta = BTreeMap::new();
                meta.insert("offered_qos_profiles".to_owned(), String::new());
                let id = w
                    .add_channel(schema_id, &topic, "cdr", &meta)
                    .map_err(mcap_err)?;
                channels.insert(topic.clone(), id);
                id
            }
        };
        seq = seq.wrapping_add(1);
        w.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence: seq,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &cdr,
        )
        .map_err(mcap_err)?;
        report.messages += 1;
        let e = report.topics.entry(topic).or_insert((ros_type(d), 0));
        e.1 += 1;
        first = first.min(m.log_time);
        last = last.max(m.log_time);
    }
    w.finish().map_err(mcap_err)?;
    drop(w);
    if report.messages == 0 {
        first = 0;
    }
    let yaml = metadata_yaml(&report, &file_name, first, last.saturating_sub(first));
    let meta_path = dir.join("metadata.yaml");
    let mut f = std::fs::File::create(&meta_path).map_err(io(&meta_path))?;
    f.write_all(yaml.as_bytes()).map_err(io(&meta_path))?;
    Ok(report)
}

/// rosbag2's `metadata.yaml`, version 5 (what Humble writes; later distributions read it).
fn metadata_yaml(r: &ExportReport, file: &str, start_ns: u64, duration_ns: u64) -> String {
    let mut s =
        String::from("rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n");
    s += &format!("  duration:\n    nanoseconds: {duration_ns}\n");
    s += &format!("  starting_time:\n    nanoseconds_since_epoch: {start_ns}\n");
    s += &format!(
        "  message_count: {}\n  topics_with_message_count:\n",
        r.messages
    );
    for (topic, (ty, n)) in &r.topics {
        s += &format!(
            "    - topic_metadata:\n        name: {topic}\n        type: {ty}\n        serialization_format: cdr\n        offered_qos_profiles: \"\"\n      message_count: {n}\n"
        );
    }
    s += "  compression_format: \"\"\n  compression_mode: \"\"\n";
    s += &format!("  relative_file_paths:\n    - {file}\n  files:\n    - path: {file}\n");
    s += &format!(
        "      starting_time:\n        nanoseconds_since_epoch: {start_ns}\n      duration:\n        nanoseconds: {duration_ns}\n      message_count: {}\n",
        r.messages
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn definitions_read_as_ros_writes_them() {
        let t = schema_text(&TRIAL_EVENT);
        assert!(
            t.starts_with("string trial_id\nwakeline_msgs/TrialEventKind kind\n"),
            "{t}"
        );
        assert!(
            t.contains("MSG: wakeline_msgs/TrialEventKind\nuint8 START=0\nuint8 PROPELLER_ON=1\n")
        );
        assert!(t.contains("MSG: wakeline_msgs/Direction\nuint8 P=0\nuint8 N=1\nuint8 variant\n"));
        assert_eq!(
            t.matches("MSG: wakeline_msgs/TrialSource").count(),
            1,
            "each nested type once"
        );
        assert_eq!(
            topic_name("wakeline/1a/status/edge-2"),
            "/wakeline/_1a/status/edge_2"
        );
    }

    #[test]
    fn cdr_aligns_and_flattens_enums() {
        let v: Value = serde_json::json!({"seq": 7, "epoch": 1, "device_time_us": 2, "host_time_ns": 3,
            "adc": 513, "range_mm": 400.5, "x_mm": -1.25});
        let b = encode_json(&RANGE_SAMPLE, &v).expect("in the test");
        // header, seq u64 @0, epoch u32 @8, pad to 16, device u64 @16, host u64 @24, adc u16 @32,
        // pad to 36, range f32 @36, x f32 @40.
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        let p = &b[4..];
        assert_eq!(p.len(), 44);
        assert_eq!(
            u64::from_le_bytes(p[0..8].try_into().expect("in the test")),
            7
        );
        assert_eq!(
            u32::from_le_bytes(p[8..12].try_into().expect("in the test")),
            1
        );
        assert_eq!(
            u64::from_le_bytes(p[16..24].try_into().expect("in the test")),
            2
        );
        assert_eq!(
            u16::from_le_bytes(p[32..34].try_into().expect("in the test")),
            513
        );
        assert_eq!(
            f32::from_le_bytes(p[36..40].try_into().expect("in the test")),
            400.5
        );
        assert_eq!(
            f32::from_le_bytes(p[40..44].try_into().expect("in the test")),
            -1.25
        );
        // A struct variant: the tag, then every field of every variant.
        let mut c = Cdr::new();
        encode_msg(
            &mut c,
            &TRIAL_EVENT_KIND,
            Some(&serde_json::json!({"PassStart": {"index": 3, "direction": "N"}})),
        )
        .expect("in the test");
        // variant 2 @0, pad, index u32 @4, direction variant 1 @8, completed @9, pad, reason "" @12.
        assert_eq!(
            &c.buf[4..],
            &[2, 0, 0, 0, 3, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0]
        );
        // A missing field, a wrong type, an out-of-range integer and an unknown variant are errors.
        let mut missing = v.clone();
        missing.as_object_mut().expect("in the test").remove("adc");
        assert!(encode_json(&RANGE_SAMPLE, &missing).is_err());
        let mut wide = v.clone();
        wide["adc"] = 70_000.into();
        assert!(encode_json(&RANGE_SAMPLE, &wide).is_err());
        wide["adc"] = "x".into();
        assert!(encode_json(&RANGE_SAMPLE, &wide).is_err());
        let mut c = Cdr::new();
        assert!(encode_msg(&mut c, &TRIAL_EVENT_KIND, Some(&"Jump".into())).is_err());
    }
}
