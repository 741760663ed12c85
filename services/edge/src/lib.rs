//! The edge service: serial acquisition on the Pi. Bytes from the Arduino become frames
//! (`frame`), frames become compensated, debiased, time-stamped samples (`acquire`, `ms5837` via
//! `wakeline-sensors`, `clock`, `debias`), and samples go onto zenoh (`publish`), with reconnects,
//! status and liveliness handled by `service`.

pub mod acquire;
pub mod clock;
pub mod debias;
pub mod frame;
pub mod link;
pub mod publish;
pub mod service;
pub mod trial_gate;
