//! One robot of the swarm: its particle filter and its planner.
//!
//! The robot's step logic ([`Robot`]) consumes and produces only message
//! values, so the same code runs inside the single-process simulator and inside
//! one OS process per robot.

pub mod filter;
pub mod info;
pub mod mpc;
pub mod problem;
pub mod readings;
pub mod robot;
pub mod tracker;

pub use filter::ParticleFilter;
pub use info::InformationPlanner;
pub use mpc::RobustMpc;
pub use robot::Robot;
pub use tracker::MultiTargetTracker;
