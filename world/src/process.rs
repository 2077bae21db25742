//! The world's side of an episode, over any transport: ground truth for one
//! run, driving every robot in lockstep.

use crate::World;
use crate::record::{Recorder, Summary};
use swarm_common::config::Scenario;
use swarm_common::messages::{Control, StepInput};
use swarm_common::transport::WorldLink;

/// Result of the world's episode: the record (complete or cut short) and the
/// error that cut it short, if any.
pub struct WorldRun {
    /// Summary (`complete` false on failure; `wall_s` left to the caller).
    pub summary: Summary,
    /// trajectory.csv contents.
    pub trajectory: String,
    /// What stopped the run early.
    pub error: Option<BoxError>,
}

/// Any transport or world error, boxed so `WorldRun` does not depend on the transport type.
pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// The world's step logic: truth, recording and the end condition.
pub struct Episode<'a> {
    scenario: &'a Scenario,
    world: World,
    recorder: Recorder,
}

impl<'a> Episode<'a> {
    /// The initial world of `scenario`.
    pub fn new(scenario: &'a Scenario) -> Self {
        Episode { scenario, world: World::new(scenario), recorder: Recorder::new(scenario) }
    }

    /// The current step.
    pub fn step(&self) -> u64 {
        self.world.step()
    }

    /// Every robot's input for the current step, or `None` once the episode is over.
    pub fn next_inputs(&mut self) -> Option<Vec<StepInput>> {
        (!self.world.episode_over(self.scenario)).then(|| self.world.step_inputs())
    }

    /// Records the step with the robots' controls and advances the world.
    pub fn apply(&mut self, controls: &[Control]) -> Result<(), crate::WorldError> {
        self.recorder.observe(&self.world, Some(controls));
        self.world.apply(controls)
    }

    /// The record: on success the final state is added and the run is complete.
    pub fn finish(mut self, error: Option<BoxError>) -> WorldRun {
        let complete = error.is_none();
        if complete {
            self.recorder.observe(&self.world, None);
        }
        WorldRun {
            summary: self.recorder.summary(&self.world, complete),
            trajectory: self.recorder.trajectory_csv().to_string(),
            error,
        }
    }
}

/// Runs the episode of `scenario` with the robots at the other end of `link`
/// (robot processes, or robot threads of this process).
pub fn run<L: WorldLink>(scenario: &Scenario, link: &mut L) -> WorldRun {
    let mut episode = Episode::new(scenario);
    tracing::info!(robots = scenario.robot_count(), "waiting for robots");
    let error = drive(&mut episode, link).err();
    // Tell every robot the episode is over (best effort on failure).
    let _ = link.end_episode(episode.step());
    episode.finish(error)
}

fn drive<L: WorldLink>(episode: &mut Episode, link: &mut L) -> Result<(), BoxError> {
    link.wait_for_robots()?;
    tracing::info!("all robots connected");
    while let Some(inputs) = episode.next_inputs() {
        let step = episode.step();
        link.send_inputs(&inputs)?;
        let controls = link.gather_controls(step)?;
        tracing::debug!(step, "controls gathered");
        episode.apply(&controls)?;
    }
    tracing::info!(step = episode.step(), "episode over");
    Ok(())
}
