//! The single-process simulator: the world and every robot in one process,
//! stepped in a fixed order, exchanging the same message values the
//! multi-process runtime carries.

use std::time::Instant;
use swarm_agent::Robot;
use swarm_common::config::Scenario;
use swarm_common::messages::{Control, Measurement};
use swarm_world::World;
use swarm_world::record::{Recorder, Summary};

/// What a run produces.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// `summary.json` contents.
    pub summary: Summary,
    /// `trajectory.csv` contents.
    pub trajectory: String,
}

/// Runs one episode of a validated scenario in this process.
pub fn run_in_process(s: &Scenario) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    let mut world = World::new(s);
    let mut recorder = Recorder::new(s);
    let mut robots: Vec<Robot> = (0..s.robot_count() as u32).map(|id| Robot::new(s, id)).collect();
    while !world.episode_over(s) {
        let inputs = world.step_inputs();
        // Phase 1: every robot senses and broadcasts.
        let broadcast: Vec<Measurement> = robots.iter_mut().zip(&inputs).map(|(r, i)| r.sense(i)).collect();
        // Phase 2: every robot fuses what it received and plans.
        let controls: Vec<Control> = robots.iter_mut().map(|r| r.act(&broadcast).0).collect();
        recorder.observe(&world, Some(&controls));
        world.apply(&controls)?;
    }
    recorder.observe(&world, None);
    let mut summary = recorder.summary(&world, true);
    summary.wall_s = started.elapsed().as_secs_f64();
    Ok(Outcome { summary, trajectory: recorder.trajectory_csv().to_string() })
}
