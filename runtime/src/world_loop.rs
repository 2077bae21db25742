//! The world's side of an episode over any transport: ground truth for one
//! run ([`Episode`]), driving every robot in lockstep.

use crate::link::{DeadlineLink, Gathered, WorldLink};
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
    let mut episode = match start(scenario, link, trajectory) {
        Ok(e) => e,
        Err(run) => return *run,
    };
    tracing::info!(robots = scenario.robot_count(), "waiting for robots");
    let error = drive(&mut episode, link, on_step).err();
    // Tell every robot the episode is over (best effort on failure).
    let _ = link.end_episode(episode.step());
    episode.finish(error)
}

/// The episode of `scenario`, or the run that failed to start (the robots told it is over).
fn start<'a, L: WorldLink>(
    scenario: &'a Scenario,
    link: &mut L,
    trajectory: &'a mut dyn Write,
) -> Result<Episode<'a>, Box<WorldRun>> {
    Episode::new(scenario, trajectory).map_err(|e| {
        let _ = link.end_episode(0);
        let summary = Recorder::new(scenario).summary(&World::new(scenario), false);
        Box::new(WorldRun { summary, error: Some(e.into()), estimates: None, tracking: None, sources: None })
    })
}

/// The robots a stall lost, dropped from the swarm, or the run's failure: when the
/// scenario says so (`runtime.on_observer_failure = "abort"`) or the main robot is lost.
fn lose<L: WorldLink>(episode: &mut Episode, link: &mut L, stall: crate::link::Stall) -> Result<Vec<u32>, BoxError> {
    let lost = stall.lost();
    let policy = episode.scenario().runtime.on_observer_failure;
    if policy == ObserverFailure::Abort || lost.contains(&MAIN_ROBOT) {
        return Err(stall.into());
    }
    link.drop_robots(stall.step, &lost)?;
    for &r in &lost {
        episode.lose(r, &stall.why);
    }
    Ok(lost)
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
                    lose(episode, link, stall)?;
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

/// [`run`] by the wall clock (`runtime.clock = "wall"`): step `t`'s inputs go out
/// `t * dt` after the start, and its controls are whatever arrived `dt` later. A
/// robot whose control of `t` has not arrived by then keeps its newest earlier one
/// (zero acceleration before its first), and the miss is counted at `t` in
/// `summary.json`'s `deadline_misses`. When every robot meets every deadline the
/// trajectory is [`run`]'s.
pub fn run_wall<L: DeadlineLink>(scenario: &Scenario, link: &mut L, trajectory: &mut dyn Write) -> WorldRun {
    let mut episode = match start(scenario, link, trajectory) {
        Ok(e) => e,
        Err(run) => return *run,
    };
    let robots = scenario.robot_count();
    let mut misses: Vec<Vec<u64>> = vec![Vec::new(); robots];
    let error = drive_wall(&mut episode, link, &mut misses).err();
    let _ = link.end_episode(episode.step());
    let mut run = episode.finish(error);
    run.summary.deadline_misses = Some(
        misses
            .into_iter()
            .enumerate()
            .map(|(r, steps)| swarm_world::record::DeadlineMisses { robot: r as u32, misses: steps.len(), steps })
            .collect(),
    );
    run
}

fn drive_wall<L: DeadlineLink>(episode: &mut Episode, link: &mut L, misses: &mut [Vec<u64>]) -> Result<(), BoxError> {
    link.wait_for_robots()?;
    tracing::info!("all robots connected; the world advances every dt of wall time");
    let dt = std::time::Duration::from_secs_f64(episode.scenario().dt);
    let started = std::time::Instant::now();
    // The newest control each robot sent, whatever its step.
    let mut newest: Vec<Option<swarm_common::messages::Control>> = vec![None; misses.len()];
    let mut live: Vec<u32> = (0..misses.len() as u32).collect();
    while let Some(inputs) = episode.next_inputs() {
        let step = episode.step();
        let due = started + dt * step as u32;
        std::thread::sleep(due.saturating_duration_since(std::time::Instant::now()));
        let step_started = std::time::Instant::now();
        link.send_inputs(&inputs)?;
        let deadline = started + dt * (step as u32 + 1);
        let arrived = loop {
            match link.gather_controls_by(step, deadline)? {
                Gathered::All(c) => break c,
                Gathered::Stalled(stall) => {
                    let lost = lose(episode, link, stall)?;
                    live.retain(|r| !lost.contains(r));
                }
            }
        };
        for c in arrived {
            let slot = &mut newest[c.robot as usize];
            if slot.is_none_or(|n| n.step < c.step) {
                *slot = Some(c);
            }
        }
        let controls: Vec<swarm_common::messages::Control> = live
            .iter()
            .map(|&r| match newest[r as usize] {
                Some(c) if c.step == step => c,
                stale => {
                    misses[r as usize].push(step);
                    let none = swarm_common::messages::Control { robot: r, first_unknown: 1, ..Default::default() };
                    swarm_common::messages::Control { step, ..stale.unwrap_or(none) }
                }
            })
            .collect();
        let step_us = step_started.elapsed().as_secs_f64() * 1e6;
        let world_started = std::time::Instant::now();
        episode.apply(&controls)?;
        let world_us = world_started.elapsed().as_secs_f64() * 1e6;
        episode.time_step(step_us, world_us, &controls);
    }
    tracing::info!(step = episode.step(), "episode over");
    Ok(())
}
