//! The world's side of an episode, over any transport: ground truth for one
//! run, driving every robot in lockstep.

use crate::World;
use crate::record::{Recorder, Summary, TRAJECTORY_HEADER};
use std::io::Write;
use swarm_common::config::{ObserverFailure, Scenario};
use swarm_common::messages::{Control, MAIN_ROBOT, StepInput};
use swarm_common::transport::{Gathered, WorldLink};

/// Result of the world's episode: the summary (complete or cut short) and
/// the error that cut it short, if any. The trajectory went to the episode's writer.
pub struct WorldRun {
    /// Summary (`complete` false on failure; `wall_s` left to the caller).
    pub summary: Summary,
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
    trajectory: &'a mut dyn Write,
}

impl<'a> Episode<'a> {
    /// The initial world of `scenario`, writing `trajectory.csv` to `trajectory`.
    pub fn new(scenario: &'a Scenario, trajectory: &'a mut dyn Write) -> std::io::Result<Self> {
        trajectory.write_all(TRAJECTORY_HEADER.as_bytes())?;
        Ok(Episode { scenario, world: World::new(scenario), recorder: Recorder::new(scenario), trajectory })
    }

    /// The current step.
    pub fn step(&self) -> u64 {
        self.world.step()
    }

    /// Every robot's input for the current step, or `None` once the episode is over.
    pub fn next_inputs(&mut self) -> Option<Vec<StepInput>> {
        (!self.world.episode_over(self.scenario)).then(|| self.world.step_inputs())
    }

    /// Drops `robot` from the swarm at the current step.
    pub fn lose(&mut self, robot: u32, reason: &str) {
        tracing::warn!(robot, step = self.world.step(), reason, "robot lost; the swarm goes on without it");
        self.world.lose(robot);
        self.recorder.lose(robot, self.world.step(), reason);
    }

    /// Records the step with the robots' controls and advances the world.
    pub fn apply(&mut self, controls: &[Control]) -> Result<(), BoxError> {
        self.recorder.observe(&self.world, Some(controls), self.trajectory)?;
        Ok(self.world.apply(controls)?)
    }

    /// The record: on success the final state is added and the run is complete.
    pub fn finish(mut self, mut error: Option<BoxError>) -> WorldRun {
        if error.is_none() {
            let last = self.recorder.observe(&self.world, None, self.trajectory);
            error = last.and_then(|()| self.trajectory.flush()).err().map(Into::into);
        }
        let complete = error.is_none();
        WorldRun { summary: self.recorder.summary(&self.world, complete), error }
    }
}

/// Runs the episode of `scenario` with the robots at the other end of `link`
/// (robot processes, or robot threads of this process), writing
/// `trajectory.csv` to `trajectory` as it goes.
pub fn run<L: WorldLink>(scenario: &Scenario, link: &mut L, trajectory: &mut dyn Write) -> WorldRun {
    run_reporting(scenario, link, trajectory, &mut |_| {})
}

/// [`run`], calling `on_step` with the number of steps done after each step
/// (a progress display; it must not fail or take long).
pub fn run_reporting<L: WorldLink>(
    scenario: &Scenario,
    link: &mut L,
    trajectory: &mut dyn Write,
    on_step: &mut dyn FnMut(u64),
) -> WorldRun {
    let mut episode = match Episode::new(scenario, trajectory) {
        Ok(e) => e,
        Err(e) => {
            let _ = link.end_episode(0);
            let summary = Recorder::new(scenario).summary(&World::new(scenario), false);
            return WorldRun { summary, error: Some(e.into()) };
        }
    };
    tracing::info!(robots = scenario.robot_count(), "waiting for robots");
    let error = drive(&mut episode, link, on_step).err();
    // Tell every robot the episode is over (best effort on failure).
    let _ = link.end_episode(episode.step());
    episode.finish(error)
}

fn drive<L: WorldLink>(episode: &mut Episode, link: &mut L, on_step: &mut dyn FnMut(u64)) -> Result<(), BoxError> {
    link.wait_for_robots()?;
    tracing::info!("all robots connected");
    let mut world_started = std::time::Instant::now();
    while let Some(inputs) = episode.next_inputs() {
        let step = episode.step();
        let step_started = std::time::Instant::now();
        let mut world_us = (step_started - world_started).as_secs_f64() * 1e6;
        link.send_inputs(&inputs)?;
        let controls = loop {
            match link.gather_controls(step)? {
                Gathered::All(c) => break c,
                Gathered::Stalled(stall) => {
                    let lost = stall.lost();
                    let policy = episode.scenario.runtime.on_observer_failure;
                    if policy == ObserverFailure::Abort || lost.contains(&MAIN_ROBOT) {
                        return Err(stall.into());
                    }
                    link.drop_robots(step, &lost)?;
                    for r in lost {
                        episode.lose(r, &stall.why);
                    }
                }
            }
        };
        tracing::debug!(step, "controls gathered");
        let step_us = step_started.elapsed().as_secs_f64() * 1e6;
        world_started = std::time::Instant::now();
        episode.apply(&controls)?;
        world_us += world_started.elapsed().as_secs_f64() * 1e6;
        // Timing only: recorded for the summary, never used in a decision.
        episode.recorder.time_step(step_us, world_us, &controls);
        world_started = std::time::Instant::now();
        on_step(episode.step());
    }
    tracing::info!(step = episode.step(), "episode over");
    Ok(())
}
