//! Where training data comes from and what it becomes: trials (simulated through the testbed's
//! emulator and the edge's own acquisition, or recorded by storage), CSV recordings, and the
//! labelled windows and splits of a dataset.

pub mod csv;
pub mod dataset;
pub mod trial;
