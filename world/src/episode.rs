//! The world's step logic of one episode: ground truth, recording and the end
//! condition, driven by a world loop over any transport (`swarm-runtime`).

use crate::World;
use crate::record::{Recorder, Summary, TRAJECTORY_HEADER};
use std::io::Write;
use swarm_common::config::Scenario;
use swarm_common::messages::{Control, StepInput};

/// Result of the world's episode: the summary (complete or cut short) and
/// the error that cut it short, if any. The trajectory went to the episode's writer.
pub struct WorldRun {
    /// Summary (`complete` false on failure; `wall_s` left to the caller).
    pub summary: Summary,
    /// What stopped the run early.
    pub error: Option<BoxError>,
    /// `estimates.csv` (runs with several obstacles; `None` with one).
    pub estimates: Option<String>,
    /// `tracking.csv` and `tracks.csv` (runs whose robots track unlabelled readings).
    pub tracking: Option<(String, String)>,
    /// With `output.readings`: every reading's true source, rows `step,sender,reading,source`.
    pub sources: Option<String>,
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

    /// The scenario being run.
    pub fn scenario(&self) -> &Scenario {
        self.scenario
    }

    /// Records one step's timing for the summary (reporting only, never used in a decision).
    pub fn time_step(&mut self, step_us: f64, world_us: f64, controls: &[Control]) {
        self.recorder.time_step(step_us, world_us, controls);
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
        let estimates = self.recorder.estimates_csv().map(str::to_owned);
        let tracking = self.recorder.tracking_csvs().map(|(a, b)| (a.to_owned(), b.to_owned()));
        let sources = self.world.sources_log().map(str::to_owned);
        WorldRun { summary: self.recorder.summary(&self.world, complete), error, estimates, tracking, sources }
    }
}
