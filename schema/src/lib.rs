//! The wakeline wire schema: every message that crosses a process boundary, the key expressions
//! they travel on, the frozen binary codec, and the Arduino serial protocol.
//!
//! This crate is the only place a message layout or a key expression is written down. Python
//! clients read the same bytes with `schema/python/wakeline_schema.py`; golden vectors written by
//! this crate's tests and decoded by the Python tests keep the two from drifting.

pub mod codec;
pub mod keys;
pub mod messages;
pub mod serial;

pub use codec::{decode, decode_with_encoding, encode, encoding_string, DecodeError, Message};
pub use keys::{KeyError, RobotId};
pub use messages::*;
