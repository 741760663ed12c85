//! Any wakeline message as JSON, by its type name, with its JSON Schema (the `json` feature). The
//! tools that show live traffic (`wakeline topic`, `wakeline view`) and storage's MCAP files use
//! the same names and schemas, so what a person sees live is what a trial file holds.
//!
//! A model record's weights are not shown: its JSON is the header and the lengths of the weights,
//! key and signature (the bytes themselves are a model file, not something to read).

use serde::Serialize;

use crate::codec::{check_encoding, decode, DecodeError, Message};
use crate::messages::{
    Estimate, FormationSpec, FormationState, LateralCommand, ModelRecord, PressureSample,
    RangeSample, ServiceStatus, TrialEvent,
};

/// Every message type, by its wire name.
pub const TYPES: [&str; 9] = [
    PressureSample::NAME,
    RangeSample::NAME,
    TrialEvent::NAME,
    Estimate::NAME,
    LateralCommand::NAME,
    ServiceStatus::NAME,
    ModelRecord::NAME,
    FormationSpec::NAME,
    FormationState::NAME,
];

#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error(transparent)]
    Decode(#[from] DecodeError),
    #[error("{0} is not a wakeline message type")]
    Unknown(String),
    #[error(
        "{0} carries no message (a liveliness token, queryable replies, or outside the keyspace)"
    )]
    NoType(String),
    #[error("JSON of {name}: {source}")]
    Json {
        name: &'static str,
        source: serde_json::Error,
    },
}

fn as_json<M: Message + Serialize>(
    encoding: Option<&str>,
    payload: &[u8],
) -> Result<serde_json::Value, JsonError> {
    if let Some(e) = encoding {
        check_encoding::<M>(e)?;
    }
    let m: M = decode(payload)?;
    serde_json::to_value(&m).map_err(|source| JsonError::Json {
        name: M::NAME,
        source,
    })
}

/// The JSON a model record is shown as: its header, and the sizes of its byte fields.
#[derive(Serialize)]
struct ModelRecordView<'a> {
    header: &'a crate::messages::ModelHeader,
    weights_bytes: usize,
    signer_key_bytes: usize,
    signature_bytes: usize,
}

/// A payload of type `ty` as JSON; `encoding`, when given, must name that type and version.
pub fn to_json(
    ty: &str,
    encoding: Option<&str>,
    payload: &[u8],
) -> Result<serde_json::Value, JsonError> {
    match ty {
        "PressureSample" => as_json::<PressureSample>(encoding, payload),
        "RangeSample" => as_json::<RangeSample>(encoding, payload),
        "TrialEvent" => as_json::<TrialEvent>(encoding, payload),
        "Estimate" => as_json::<Estimate>(encoding, payload),
        "LateralCommand" => as_json::<LateralCommand>(encoding, payload),
        "ServiceStatus" => as_json::<ServiceStatus>(encoding, payload),
        "FormationSpec" => as_json::<FormationSpec>(encoding, payload),
        "FormationState" => as_json::<FormationState>(encoding, payload),
        "ModelRecord" => {
            if let Some(e) = encoding {
                check_encoding::<ModelRecord>(e)?;
            }
            let m: ModelRecord = decode(payload)?;
            let view = ModelRecordView {
                header: &m.header,
                weights_bytes: m.weights.len(),
                signer_key_bytes: m.signer_key.len(),
                signature_bytes: m.signature.len(),
            };
            serde_json::to_value(&view).map_err(|source| JsonError::Json {
                name: ModelRecord::NAME,
                source,
            })
        }
        other => Err(JsonError::Unknown(other.to_owned())),
    }
}

/// A sample on the concrete key `key` as JSON, decoded as the one type the keyspace gives that key
/// (`encoding` must name it): the type's name and the JSON. A sample of another type is an error,
/// never decoded as what it claims.
pub fn key_to_json(
    key: &str,
    encoding: &str,
    payload: &[u8],
) -> Result<(&'static str, serde_json::Value), JsonError> {
    let ty = crate::topology::type_of_key(key).ok_or_else(|| JsonError::NoType(key.to_owned()))?;
    Ok((ty, to_json(ty, Some(encoding), payload)?))
}

/// The JSON Schema (draft 2020-12, as schemars writes it) of the JSON [`to_json`] gives for `ty`.
pub fn json_schema(ty: &str) -> Option<String> {
    use schemars::schema_for;
    let s = match ty {
        "PressureSample" => schema_for!(PressureSample),
        "RangeSample" => schema_for!(RangeSample),
        "TrialEvent" => schema_for!(TrialEvent),
        "Estimate" => schema_for!(Estimate),
        "LateralCommand" => schema_for!(LateralCommand),
        "ServiceStatus" => schema_for!(ServiceStatus),
        "FormationSpec" => schema_for!(FormationSpec),
        "FormationState" => schema_for!(FormationState),
        "ModelRecord" => {
            #[derive(schemars::JsonSchema)]
            #[allow(dead_code)]
            struct ModelRecordView {
                header: crate::messages::ModelHeader,
                weights_bytes: u64,
                signer_key_bytes: u64,
                signature_bytes: u64,
            }
            schema_for!(ModelRecordView)
        }
        _ => return None,
    };
    serde_json::to_string(&s).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{encode, encoding_string};
    use crate::messages::{Counter, ServiceStatus};

    #[test]
    fn every_type_has_a_schema_and_decodes_by_name() {
        for t in TYPES {
            let s = json_schema(t).unwrap_or_else(|| panic!("{t}: no schema"));
            assert!(s.contains("\"properties\""), "{t}: {s}");
        }
        let st = ServiceStatus {
            service: "edge".into(),
            node: "pi-1".into(),
            uptime_ms: 5,
            host_time_ns: 7,
            state: "streaming".into(),
            counters: vec![Counter {
                name: "frames".into(),
                value: 3,
            }],
        };
        let bytes = encode(&st);
        let enc = encoding_string::<ServiceStatus>();
        let v = to_json("ServiceStatus", Some(&enc), &bytes).expect("decodes");
        assert_eq!(v["node"], "pi-1");
        assert_eq!(v["counters"][0]["value"], 3);
        // The wrong type for the encoding, a truncated payload, and an unknown name are errors.
        assert!(to_json("PressureSample", Some(&enc), &bytes).is_err());
        assert!(to_json("ServiceStatus", None, &bytes[..bytes.len() / 2]).is_err());
        assert!(matches!(
            to_json("Nope", None, &bytes),
            Err(JsonError::Unknown(_))
        ));
    }
}
