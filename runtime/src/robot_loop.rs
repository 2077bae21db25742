//! A robot's side of an episode over any transport: one robot's filter and
//! planner, in lockstep with the world and its peers. The scenario's link
//! faults are applied here, above the transport ([`FaultyLink`]), so they
//! mean the same on every transport.

use crate::link::RobotLink;
use swarm_agent::Robot;
use swarm_common::comm::FaultyLink;
use swarm_common::config::Scenario;
use swarm_common::messages::{LinkCounters, Plan, RobotInput, StepInput};

/// Why a robot stopped before the end of the episode.
#[derive(Debug, thiserror::Error)]
pub enum AgentError<E: std::error::Error + 'static> {
    /// Its transport failed.
    #[error(transparent)]
    Link(#[from] E),
    /// The scenario made it fail (`runtime.inject_failures`).
    #[error("agent-{robot}: injected failure at step {step} (runtime.inject_failures)")]
    Injected {
        /// The robot.
        robot: u32,
        /// The step it failed at.
        step: u64,
    },
}

/// A robot at the end of its episode.
#[derive(Debug)]
pub struct Finished {
    /// Steps taken.
    pub steps: u64,
    /// The robot (for its particle snapshots).
    pub robot: Robot,
    /// Its incoming links' counters, indexed by sender, reported once at the
    /// end rather than on every control message (they would make it O(robots)).
    pub links: Vec<LinkCounters>,
    /// Every plan it made, in step order, when the scenario records them
    /// (`output.replay`): the replay page draws them.
    pub plans: Vec<Plan>,
}

/// Runs robot `id` until the world says the episode is over.
pub fn run<L: RobotLink>(scenario: &Scenario, id: u32, link: L) -> Result<Finished, AgentError<L::Error>> {
    let mut link = FaultyLink::new(link, &scenario.comm, scenario.seed, id, scenario.robot_count());
    let mut robot = Robot::new(scenario, id);
    let mut steps = 0;
    let mut plans = Vec::new();
    loop {
        match link.next_input()? {
            RobotInput::Step(input) => {
                if scenario.runtime.inject_failures.iter().any(|f| f.robot == id && f.step == input.step) {
                    return Err(AgentError::Injected { robot: id, step: input.step });
                }
                let plan = step(&mut robot, &mut link, &input)?;
                if scenario.output.replay {
                    plans.push(plan);
                }
                steps += 1;
            }
            RobotInput::EndOfEpisode { step } => {
                tracing::info!(robot = id, step, "episode over");
                return Ok(Finished { steps, robot, links: link.counters().to_vec(), plans });
            }
            // Transports keep track of lost peers themselves.
            RobotInput::PeerLost { .. } => {}
        }
    }
}

/// One step of one robot: sense and broadcast, gather the peers', fuse and
/// plan, reply. Returns the plan it sent.
pub fn step<L: RobotLink>(robot: &mut Robot, link: &mut L, input: &StepInput) -> Result<Plan, L::Error> {
    if robot.wants_peer_plans() && input.step > 0 {
        robot.set_peer_plans(link.peer_plans(input.step - 1)?);
    }
    let m = robot.take_input(input);
    link.broadcast(m)?;
    let peers = link.gather_measurements(input.step)?;
    let (control, plan) = robot.act(&peers);
    tracing::debug!(robot = robot.id(), step = input.step, status = control.status, "planned");
    link.send_control(control, plan)?;
    Ok(plan)
}
