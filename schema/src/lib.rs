//! The wakeline wire schema: every message that crosses a process boundary, the key expressions
//! they travel on, the frozen binary codec, and the Arduino serial protocol.
//!
//! This crate is the only place a message layout or a key expression is written down; its
//! `topology` says which role uses which key, and the router's ACL, storage's default keys and
//! the README's keyspace table are derived from it.
//! `schema/SCHEMA.md` and `schema/schema.json` are generated from these types (the `schema_doc`
//! test keeps them in sync); the Python package `clients/python` (`wakeline`) reads the same
//! bytes, and its tests check its layout against `schema.json` and decode the golden vectors this
//! crate's tests write.

pub mod codec;
#[cfg(feature = "json")]
pub mod json;
pub mod keys;
pub mod messages;
pub mod plausible;
pub mod serial;
pub mod topology;

pub use codec::{decode, decode_with_encoding, encode, encoding_string, DecodeError, Message};
pub use keys::{KeyError, RobotId};
pub use messages::*;
pub use plausible::Plausible;
