//! The simulated tank of the seed paper: propeller wake physics, the ALL cylinder and its
//! sensors, the sliding guide, the laser, and an Arduino emulator that speaks the real serial
//! protocol (over a pseudo-terminal or in process). Same seed, same bytes.

pub mod cli;
pub mod column;
pub mod column_serve;
pub mod emulator;
pub mod firmware;
pub mod guide;
pub mod jet;
pub mod params;
pub mod plot;
pub mod pty;
pub mod realdata;
/// The house's generator (the `wakeline-rng` crate), under the name the simulator uses.
pub use wakeline_rng as rng;
pub mod sim;
pub mod stats;

pub use emulator::{Emulator, Fault, FaultPlan, SentSample};
pub use firmware::Firmware;
pub use params::TestbedParams;
pub use sim::{Simulator, Truth};

/// A ready-to-run emulator for one trial.
pub fn emulator(
    params: TestbedParams,
    seed: u64,
    faults: FaultPlan,
) -> Result<Emulator, params::ParamError> {
    Ok(Emulator::new(
        Firmware::new(Simulator::new(params, seed)?),
        faults,
    ))
}
