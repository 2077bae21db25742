//! The world process: ground truth for one run, driving every robot process
//! in lockstep over iceoryx2.

use crate::World;
use crate::record::{Recorder, Summary};
use swarm_common::config::Scenario;
use swarm_common::ipc::{IpcError, LockstepBarrier, RunId, WorldPorts};
use swarm_common::messages::StepInput;

/// Result of the world's episode: the record (complete or cut short) and the
/// error that cut it short, if any.
pub struct WorldRun {
    /// Summary (`complete` false on failure; `wall_s` left to the caller).
    pub summary: Summary,
    /// trajectory.csv contents.
    pub trajectory: String,
    /// What stopped the run early.
    pub error: Option<IpcError>,
}

/// Runs the episode of `scenario` with one robot process per robot.
pub fn run(scenario: &Scenario, run_id: &RunId, barrier: LockstepBarrier) -> Result<WorldRun, IpcError> {
    let mut ports = WorldPorts::open(run_id, scenario.robot_count(), barrier)?;
    let mut world = World::new(scenario);
    let mut recorder = Recorder::new(scenario);
    tracing::info!(robots = scenario.robot_count(), "waiting for robots");
    let error = drive(scenario, &mut ports, &mut world, &mut recorder).err();
    let complete = error.is_none();
    if complete {
        recorder.observe(&world, None);
    }
    // Tell every robot the episode is over (best effort on failure).
    let done: Vec<StepInput> = (0..scenario.robot_count() as u32)
        .map(|robot| StepInput { step: world.step(), robot, finished: 1, ..Default::default() })
        .collect();
    let _ = ports.send_inputs(&done);
    Ok(WorldRun {
        summary: recorder.summary(&world, complete),
        trajectory: recorder.trajectory_csv().to_string(),
        error,
    })
}

fn drive(s: &Scenario, ports: &mut WorldPorts, world: &mut World, recorder: &mut Recorder) -> Result<(), IpcError> {
    ports.wait_for_robots()?;
    tracing::info!("all robots connected");
    while !world.episode_over(s) {
        let step = world.step();
        let inputs = world.step_inputs();
        ports.send_inputs(&inputs)?;
        let controls = ports.gather_controls(step)?;
        tracing::debug!(step, "controls gathered");
        recorder.observe(world, Some(&controls));
        world.apply(&controls).map_err(|e| IpcError::Iceoryx { what: "apply".into(), detail: e.to_string() })?;
    }
    tracing::info!(step = world.step(), "episode over");
    Ok(())
}
