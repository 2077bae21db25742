//! Experiments over many runs: sweeps over seeds and grids ([`sweep`]) and
//! their shards on a cluster ([`shard`]), the communication study
//! ([`study`]), the calibration of the chance constraint ([`calibrate`]),
//! and the cost of a step as the swarm grows ([`scale`]).

pub mod calibrate;
pub mod scale;
pub mod shard;
pub mod study;
pub mod sweep;
