//! Datasheet arithmetic of the ALL hardware, shared by the edge (which applies it to real readings)
//! and the testbed (which inverts it to emulate the sensors).

pub mod laser;
pub mod ms5837;
