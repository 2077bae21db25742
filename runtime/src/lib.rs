//! What carries the swarm's messages, and the loops that run over it: the
//! link traits between the step logic and a transport, the three transports
//! (threads of one process, iceoryx2 shared memory between processes, Zenoh
//! between hosts), the simulated link faults as a layer above any of them,
//! and the robot's and the world's episode loops.
//!
//! The model (`swarm-common`, `swarm-agent`, `swarm-world`) builds without
//! any of this, so the filter and the MPC compile and benchmark without
//! iceoryx2 or Zenoh.

pub mod ipc;
pub mod link;
pub mod robot_loop;
pub mod wire;
pub mod world_loop;
pub mod zenoh_link;
