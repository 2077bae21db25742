//! The world's side of an episode over any transport: ground truth for one
//! run ([`Episode`]), driving every robot in lockstep.

use crate::link::{Gathered, WorldLink};
use std::io::Write;
use swarm_common::config::{ObserverFailure, Scenario};
use swarm_common::messages::MAIN_ROBOT;
use swarm_world::World;
use swarm_world::episode::{BoxError, Episode, WorldRun};
use swarm_world::record::Recorder;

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
            return WorldRun { summary, error: Some(e.into()), estimates: None };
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
                    let policy = episode.scenario().runtime.on_observer_failure;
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
        episode.time_step(step_us, world_us, &controls);
        world_started = std::time::Instant::now();
        on_step(episode.step());
    }
    tracing::info!(step = episode.step(), "episode over");
    Ok(())
}
