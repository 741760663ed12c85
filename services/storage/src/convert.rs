//! Wire payloads ↔ JSON. Storage keeps messages as JSON with a JSON Schema per type, so Foxglove
//! and Python's `mcap` read and plot them without conversion; every field is kept (raw D1/D2
//! included), and converting back gives the original bytes.

use serde::{de::DeserializeOwned, Serialize};
use wakeline_schema::codec::{check_encoding, parse_encoding};
use wakeline_schema::{
    decode, encode, Estimate, Message, Plausible, PressureSample, RangeSample, ServiceStatus,
    TrialEvent,
};

/// Types storage records as JSON (model records are weights, not trial data).
pub const TYPES: [&str; 5] = [
    "PressureSample",
    "RangeSample",
    "TrialEvent",
    "Estimate",
    "ServiceStatus",
];

#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    #[error(transparent)]
    Decode(#[from] wakeline_schema::DecodeError),
    #[error("JSON of {name}: {source}")]
    Json {
        name: String,
        source: serde_json::Error,
    },
    #[error("{0} is not a type storage converts")]
    Unknown(String),
}

/// Messages that carry the host time they describe (the MCAP publish time).
trait HostTime {
    fn host_time_ns(&self) -> u64;
}

macro_rules! host_time {
    ($($t:ty),*) => {$(impl HostTime for $t { fn host_time_ns(&self) -> u64 { self.host_time_ns } })*};
}
host_time!(
    PressureSample,
    RangeSample,
    TrialEvent,
    Estimate,
    ServiceStatus
);

type Json = (Vec<u8>, u64, Option<String>);

fn to_json_as<M: Message + Serialize + HostTime + Plausible>(
    encoding: &str,
    payload: &[u8],
) -> Result<Json, ConvertError> {
    check_encoding::<M>(encoding)?;
    let m: M = decode(payload)?;
    let json = serde_json::to_vec(&m).map_err(|source| ConvertError::Json {
        name: M::NAME.into(),
        source,
    })?;
    Ok((json, m.host_time_ns(), m.implausible()))
}

fn from_json_as<M: Message + DeserializeOwned>(json: &[u8]) -> Result<Vec<u8>, ConvertError> {
    let m: M = serde_json::from_slice(json).map_err(|source| ConvertError::Json {
        name: M::NAME.into(),
        source,
    })?;
    Ok(encode(&m))
}

/// The wakeline type named by a zenoh encoding, if storage converts it.
pub fn type_of(encoding: &str) -> Option<&'static str> {
    let (name, _) = parse_encoding(encoding)?;
    TYPES.iter().copied().find(|t| *t == name)
}

/// A payload as storage keeps it.
#[derive(Debug)]
pub struct Converted {
    pub ty: &'static str,
    pub json: Vec<u8>,
    pub host_time_ns: u64,
    /// Why the message cannot be true, when it cannot ([`Plausible`]).
    pub implausible: Option<String>,
}

/// Payload → JSON, checking the encoding.
pub fn to_json(encoding: &str, payload: &[u8]) -> Result<Converted, ConvertError> {
    let ty = type_of(encoding).ok_or_else(|| ConvertError::Unknown(encoding.to_owned()))?;
    let (json, host_time_ns, implausible) = match ty {
        "PressureSample" => to_json_as::<PressureSample>(encoding, payload)?,
        "RangeSample" => to_json_as::<RangeSample>(encoding, payload)?,
        "TrialEvent" => to_json_as::<TrialEvent>(encoding, payload)?,
        "Estimate" => to_json_as::<Estimate>(encoding, payload)?,
        _ => to_json_as::<ServiceStatus>(encoding, payload)?,
    };
    Ok(Converted {
        ty,
        json,
        host_time_ns,
        implausible,
    })
}

/// JSON → the original wire payload and its zenoh encoding string.
pub fn from_json(ty: &str, json: &[u8]) -> Result<(Vec<u8>, String), ConvertError> {
    use wakeline_schema::encoding_string as enc;
    Ok(match ty {
        "PressureSample" => (
            from_json_as::<PressureSample>(json)?,
            enc::<PressureSample>(),
        ),
        "RangeSample" => (from_json_as::<RangeSample>(json)?, enc::<RangeSample>()),
        "TrialEvent" => (from_json_as::<TrialEvent>(json)?, enc::<TrialEvent>()),
        "Estimate" => (from_json_as::<Estimate>(json)?, enc::<Estimate>()),
        "ServiceStatus" => (from_json_as::<ServiceStatus>(json)?, enc::<ServiceStatus>()),
        other => return Err(ConvertError::Unknown(other.to_owned())),
    })
}

/// The JSON Schema of a type storage converts (draft 2020-12, as schemars writes it): the live
/// tools' ([`wakeline_schema::json`]).
pub fn json_schema(ty: &str) -> Option<String> {
    if !TYPES.contains(&ty) {
        return None;
    }
    wakeline_schema::json::json_schema(ty)
}

/// MCAP schema name of a type.
pub fn schema_name(ty: &str) -> String {
    format!("wakeline.{ty}")
}

#[cfg(test)]
mod tests {
    use super::*;
    use wakeline_schema::{encoding_string, SensorReading};

    #[test]
    fn json_round_trip_is_exact() {
        let p = PressureSample {
            seq: u64::MAX - 3,
            epoch: 1,
            device_time_us: 1 << 40,
            host_time_ns: 1_765_000_000_123_456_789,
            sensors: vec![SensorReading {
                d1: 6465444,
                d2: 8077636,
                temp_centi_c: -12,
                pressure_pa: 110002,
                debiased_pa: 0.1,
                fault: 0,
            }],
            baseline_ready: true,
        };
        let bytes = encode(&p);
        let c = to_json(&encoding_string::<PressureSample>(), &bytes).expect("converts");
        assert_eq!((c.ty, c.host_time_ns), ("PressureSample", p.host_time_ns));
        let (back, enc) = from_json(c.ty, &c.json).expect("back");
        assert_eq!(back, bytes, "JSON keeps every bit, u64 and f32 included");
        assert_eq!(enc, encoding_string::<PressureSample>());
        for t in TYPES {
            let s = json_schema(t).expect("schema");
            assert!(s.contains("\"properties\""), "{t}: {s}");
        }
    }

    #[test]
    fn wrong_or_unknown_encodings_are_errors() {
        let b = encode(&RangeSample {
            seq: 1,
            epoch: 0,
            device_time_us: 0,
            host_time_ns: 0,
            adc: 1,
            range_mm: 1.0,
            x_mm: 1.0,
        });
        assert!(to_json(&encoding_string::<PressureSample>(), &b).is_err());
        assert!(to_json("text/plain", &b).is_err());
        assert!(from_json("Nope", b"{}").is_err());
    }
}
