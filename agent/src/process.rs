//! A robot's side of an episode over any transport: one robot's filter and
//! planner, in lockstep with the world and its peers.

use crate::Robot;
use swarm_common::config::Scenario;
use swarm_common::transport::RobotLink;

/// Runs robot `id` until the world says the episode is over. Returns the
/// steps taken and the robot (for its particle snapshots).
pub fn run<L: RobotLink>(scenario: &Scenario, id: u32, link: &mut L) -> Result<(u64, Robot), L::Error> {
    let mut robot = Robot::new(scenario, id);
    let mut first = true;
    let mut steps = 0;
    loop {
        let input = link.next_input(first)?;
        first = false;
        if input.finished != 0 {
            tracing::info!(robot = id, step = input.step, "episode over");
            return Ok((steps, robot));
        }
        step(&mut robot, link, &input)?;
        steps += 1;
    }
}

/// One step of one robot: sense and broadcast, gather the peers', fuse and plan, reply.
pub fn step<L: RobotLink>(
    robot: &mut Robot,
    link: &mut L,
    input: &swarm_common::messages::StepInput,
) -> Result<(), L::Error> {
    if robot.wants_peer_plans() && input.step > 0 {
        robot.set_peer_plans(link.peer_plans(input.step - 1)?);
    }
    let m = robot.sense(input);
    link.broadcast(m)?;
    let peers = link.gather_measurements(input.step)?;
    let (control, plan) = robot.act(&peers);
    tracing::debug!(robot = robot.id(), step = input.step, status = control.status, "planned");
    link.send_control(control, plan)
}
