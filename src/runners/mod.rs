//! The runners of one episode: on threads of this process ([`sim`]), as one
//! OS process per robot over iceoryx2 ([`launch`]), and between hosts over
//! Zenoh ([`net`]). Each writes the same run directory, and assembles the
//! run's outcome from the robots' end-of-run reports the same way ([`report`]).

pub mod launch;
pub mod net;
pub mod report;
pub mod sim;

/// A runner that only runs in lockstep refuses `runtime.clock = "wall"`, naming the field.
pub fn lockstep_only(s: &swarm_common::config::Scenario, runner: &str) -> Result<(), crate::cli::InvalidInput> {
    match s.runtime.clock {
        swarm_common::config::Clock::Lockstep => Ok(()),
        swarm_common::config::Clock::Wall => Err(crate::cli::InvalidInput(format!(
            "runtime.clock = \"wall\": {runner} runs in lockstep; only a run over Zenoh (swarm run --transport zenoh, or swarm world --transport zenoh) follows the wall clock"
        ))),
    }
}
