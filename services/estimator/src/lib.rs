//! The live estimator: the engine (a window per robot, batched inference, the fuser per robot;
//! no I/O) and the zenoh service around it. The network, its file and the fusion are
//! `wakeline-model`; training is the trainer's.

pub mod engine;
pub mod gate;
pub mod pool;
pub mod routes;
pub mod service;
