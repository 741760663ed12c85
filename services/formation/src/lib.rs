//! wakeline-formation: robots following robots. For every link of a formation (a follower, the
//! robot it follows, the distance between them) the service reads the follower's estimates of
//! its leader (`wakeline/<follower>/estimate`), closes the loop on them with lateral commands
//! (`wakeline/<follower>/cmd/lateral`), and publishes the formation's state: each robot's offset
//! from the head of its column, chained from the links, and each link's health
//! (`wakeline/formation/<name>/state`).

pub mod control;
pub mod service;
pub mod spec;

pub use control::{ControlConfig, LinkController, Measurement};
pub use service::{run, FormationConfig, FormationReport};
pub use spec::{Formation, SpecError};
