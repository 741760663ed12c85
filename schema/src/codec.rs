//! The wire codec: serde structs in the bincode 1.x *legacy* layout (little-endian fixed-width
//! integers and floats, u64 lengths, u32 enum tags, u8 option tags).
//!
//! That layout is frozen. The `bincode` crate is unmaintained (RUSTSEC-2025-0141) and its 3.0.0
//! release is a tombstone, so it is pinned at `=1.3.3` and used only here: swapping the crate for
//! another implementation of the same layout touches this module alone.

use bincode::Options;
use serde::{de::DeserializeOwned, Serialize};

/// Upper bound on one decoded message, so a corrupt length prefix cannot make the decoder
/// allocate gigabytes. Model records carry weights, hence the generous limit.
pub const MAX_MESSAGE_BYTES: u64 = 64 * 1024 * 1024;

/// Prefix of every wakeline payload encoding; the schema suffix is `wakeline.<Type>.v<N>`.
pub const ENCODING_PREFIX: &str = "application/octet-stream";

/// A message type of the wakeline schema with its name and version, carried in the zenoh
/// encoding as `application/octet-stream;wakeline.<NAME>.v<VERSION>`.
pub trait Message: Serialize + DeserializeOwned {
    const NAME: &'static str;
    const VERSION: u32;

    /// The schema suffix, e.g. `wakeline.PressureSample.v1`.
    fn schema() -> String {
        format!("wakeline.{}.v{}", Self::NAME, Self::VERSION)
    }
}

/// Why a payload could not be decoded. Never a panic: every malformed input maps to one of these.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("encoding {0:?} is not a wakeline encoding (expected {ENCODING_PREFIX};wakeline.<Type>.v<N>)")]
    NotWakeline(String),
    #[error("payload is a wakeline.{got}, expected a wakeline.{expected}")]
    WrongType { expected: &'static str, got: String },
    #[error("wakeline.{name} version {got} is not supported (this build reads v{supported})")]
    UnsupportedVersion {
        name: &'static str,
        got: String,
        supported: u32,
    },
    #[error("malformed wakeline.{name} payload ({len} bytes): {reason}")]
    Malformed {
        name: &'static str,
        len: usize,
        reason: String,
    },
}

fn options() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_little_endian()
        .with_limit(MAX_MESSAGE_BYTES)
        .reject_trailing_bytes()
}

/// Encodes a message in the frozen layout.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    // Serialising our own structs into a Vec cannot fail except by exceeding the size limit,
    // which only a model record of over 64 MiB could; that is a programming error upstream.
    options()
        .serialize(msg)
        .unwrap_or_else(|e| panic!("encoding wakeline.{} failed: {e}", M::NAME))
}

/// Decodes a message, rejecting truncated, oversized and trailing bytes.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    options()
        .deserialize(bytes)
        .map_err(|e| DecodeError::Malformed {
            name: M::NAME,
            len: bytes.len(),
            reason: e.to_string(),
        })
}

/// The full zenoh encoding string of a message type.
pub fn encoding_string<M: Message>() -> String {
    format!("{ENCODING_PREFIX};{}", M::schema())
}

/// Checks that `encoding` names exactly `M` at a supported version, then decodes.
pub fn decode_with_encoding<M: Message>(encoding: &str, bytes: &[u8]) -> Result<M, DecodeError> {
    check_encoding::<M>(encoding)?;
    decode(bytes)
}

/// Parses `application/octet-stream;wakeline.<Type>.v<N>` into (type, version text).
pub fn parse_encoding(encoding: &str) -> Option<(&str, &str)> {
    let schema = encoding.strip_prefix(ENCODING_PREFIX)?.strip_prefix(';')?;
    let rest = schema.strip_prefix("wakeline.")?;
    let (name, version) = rest.rsplit_once(".v")?;
    if name.is_empty() || version.is_empty() {
        return None;
    }
    Some((name, version))
}

/// Checks an encoding string against a message type.
pub fn check_encoding<M: Message>(encoding: &str) -> Result<(), DecodeError> {
    let (name, version) =
        parse_encoding(encoding).ok_or_else(|| DecodeError::NotWakeline(encoding.to_owned()))?;
    if name != M::NAME {
        return Err(DecodeError::WrongType {
            expected: M::NAME,
            got: name.to_owned(),
        });
    }
    if version != M::VERSION.to_string() {
        return Err(DecodeError::UnsupportedVersion {
            name: M::NAME,
            got: version.to_owned(),
            supported: M::VERSION,
        });
    }
    Ok(())
}
