//! The single-process simulator: the world and every robot in one process,
//! stepped in a fixed order, exchanging the same message values the
//! multi-process runtime carries.

use std::time::Instant;
use swarm_agent::Robot;
use swarm_common::config::Scenario;
use swarm_common::transport::{MemoryBus, RobotLink, WorldLink};
use swarm_world::process::Episode;
use swarm_world::record::Summary;

/// What a run produces.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// `summary.json` contents.
    pub summary: Summary,
    /// `trajectory.csv` contents.
    pub trajectory: String,
    /// `particles.csv` contents, when the scenario asks for particle snapshots.
    pub particles: Option<String>,
}

/// Runs one episode of a validated scenario in this process: the same world
/// and robot step logic as the multi-process runtime, exchanging the same
/// messages over an in-memory bus, driven in a fixed order.
pub fn run_in_process(s: &Scenario) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    let n = s.robot_count();
    let bus = MemoryBus::new(n);
    let mut world_link = bus.world();
    let mut links: Vec<_> = (0..n as u32).map(|id| bus.robot(id)).collect();
    let mut robots: Vec<Robot> = (0..n as u32).map(|id| Robot::new(s, id)).collect();
    let mut episode = Episode::new(s);
    world_link.wait_for_robots()?;
    while let Some(inputs) = episode.next_inputs() {
        let step = episode.step();
        world_link.send_inputs(&inputs)?;
        // Phase 1: every robot senses and broadcasts.
        for (robot, link) in robots.iter_mut().zip(links.iter_mut()) {
            let input = link.next_input(step == 0)?;
            if robot.wants_peer_plans() && step > 0 {
                robot.set_peer_plans(link.peer_plans(step - 1)?);
            }
            link.broadcast(robot.sense(&input))?;
        }
        // Phase 2: every robot fuses what it received and plans.
        for (robot, link) in robots.iter_mut().zip(links.iter_mut()) {
            let peers = link.gather_measurements(step)?;
            let (control, plan) = robot.act(&peers);
            link.send_control(control, plan)?;
        }
        let controls = world_link.gather_controls(step)?;
        episode.apply(&controls)?;
    }
    let run = episode.finish(None);
    let mut summary = run.summary;
    summary.wall_s = started.elapsed().as_secs_f64();
    Ok(Outcome { summary, trajectory: run.trajectory, particles: robots[0].particles_csv() })
}
