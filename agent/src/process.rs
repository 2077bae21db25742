//! A robot process: one robot's filter and planner, in lockstep with the
//! world and its peers over iceoryx2.

use crate::Robot;
use swarm_common::config::Scenario;
use swarm_common::ipc::{IpcError, LockstepBarrier, RobotPorts, RunId};

/// Runs robot `id` until the world says the episode is over. Returns the steps taken.
pub fn run(scenario: &Scenario, id: u32, run_id: &RunId, barrier: LockstepBarrier) -> Result<u64, IpcError> {
    let mut ports = RobotPorts::open(run_id, id, scenario.robot_count(), barrier)?;
    let mut robot = Robot::new(scenario, id);
    let mut first = true;
    let mut steps = 0;
    loop {
        let input = ports.next_input(first)?;
        first = false;
        if input.finished != 0 {
            tracing::info!(robot = id, step = input.step, "episode over");
            return Ok(steps);
        }
        let m = robot.sense(&input);
        ports.broadcast(m)?;
        let peers = ports.gather_measurements(input.step)?;
        let (control, plan) = robot.act(&peers);
        tracing::debug!(robot = id, step = input.step, status = control.status, solve_us = control.solve_us, "planned");
        ports.send_control(control, plan)?;
        steps += 1;
    }
}
