//! The storage service: every trial to its own MCAP file (`record`, `file`), recovery after a
//! crash (`recover`), the trial index (`index`), queryables for the index and trial contents
//! (`service`), recordings made elsewhere imported as trials (`import`), and the JSON conversion that lets Foxglove and Python read the files (`convert`).

pub mod convert;
pub mod file;
pub mod import;
pub mod index;
pub mod play;
pub mod read;
pub mod record;
pub mod recover;
pub mod rosbag2;
pub mod service;
pub mod snapshot;
