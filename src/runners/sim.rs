//! The single-process simulator: the world and every robot on threads of
//! this process, running the same `world::process::run` and
//! `agent::process::run` as the processes of a multi-process run, over a
//! blocking in-memory bus instead of iceoryx2.

use crate::runners::report::RobotReport;
use anyhow::{Context, anyhow};
use std::io::Write;
use std::path::Path;
use std::time::Instant;
use swarm_common::config::Scenario;
use swarm_runtime::link::{BusError, MemoryBus};
use swarm_runtime::robot_loop::AgentError;
use swarm_world::record::Summary;

/// What a run produces besides its trajectory (which is streamed).
#[derive(Debug, Clone)]
pub struct Outcome {
    /// `summary.json` contents.
    pub summary: Summary,
    /// `particles.csv` contents, when the scenario asks for particle snapshots.
    pub particles: Option<String>,
    /// The main robot's MPC instances of `output.mpc_steps`, for `mpc/step-N.json`.
    pub mpc_instances: Vec<(u64, swarm_agent::problem::ProblemJson)>,
    /// The observers' planning instances of `output.planner_steps` (robot, step, instance),
    /// for `planner/step-N-robot-K.json`.
    pub planner_instances: Vec<(u32, u64, swarm_agent::problem::PlanJson)>,
    /// `plans.csv` contents, when the scenario records plans (`output.replay`).
    pub plans: Option<String>,
    /// `estimates.csv` contents (runs with several obstacles).
    pub estimates: Option<String>,
    /// `tracking.csv` and `tracks.csv` contents (runs whose robots track).
    pub tracking: Option<(String, String)>,
    /// `readings.csv` contents (`output.readings`).
    pub readings: Option<String>,
}

/// A run whose trajectory was kept in memory (tests, replay).
#[derive(Debug, Clone)]
pub struct Recorded {
    /// `summary.json` contents.
    pub summary: Summary,
    /// `trajectory.csv` contents.
    pub trajectory: String,
    /// `particles.csv` contents, when the scenario asks for particle snapshots.
    pub particles: Option<String>,
}

/// [`run_streaming`] with the trajectory kept in memory.
pub fn run_in_process(s: &Scenario) -> anyhow::Result<Recorded> {
    let mut csv = Vec::new();
    let o = run_streaming(s, &mut csv)?;
    let trajectory = String::from_utf8(csv).context("trajectory.csv is not UTF-8")?;
    Ok(Recorded { summary: o.summary, trajectory, particles: o.particles })
}

/// [`run_streaming`] into `dir`: every output written, the trajectory
/// streamed to disk and renamed into place, `summary.json` last.
pub fn run_to_dir(s: &Scenario, dir: &Path) -> anyhow::Result<Outcome> {
    run_to_dir_reporting(s, dir, &mut |_| {})
}

/// [`run_to_dir`], calling `on_step` with the steps done after each step.
pub fn run_to_dir_reporting(s: &Scenario, dir: &Path, on_step: &mut dyn FnMut(u64)) -> anyhow::Result<Outcome> {
    crate::clear_outputs(dir)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating output directory {}", dir.display()))?;
    let mut trajectory = crate::PendingFile::create(&dir.join("trajectory.csv"))?;
    let o = run_streaming_reporting(s, trajectory.writer(), on_step)?;
    crate::write_outputs(dir, s, &o, trajectory)?;
    crate::write_views(dir, s)?;
    Ok(o)
}

/// Runs one episode of a validated scenario in this process: one thread per
/// robot and the world on this one, writing `trajectory.csv` to
/// `trajectory` as it goes. The outputs are byte-identical to a
/// multi-process run's: every robot's inputs arrive ordered by sender,
/// whatever the threads' timing.
pub fn run_streaming(s: &Scenario, trajectory: &mut dyn Write) -> anyhow::Result<Outcome> {
    run_streaming_reporting(s, trajectory, &mut |_| {})
}

/// [`run_streaming`], calling `on_step` with the steps done after each step.
pub fn run_streaming_reporting(
    s: &Scenario,
    trajectory: &mut dyn Write,
    on_step: &mut dyn FnMut(u64),
) -> anyhow::Result<Outcome> {
    crate::runners::lockstep_only(s, "a run in one process")?;
    let started = Instant::now();
    let n = s.robot_count();
    let bus = MemoryBus::new(n);
    std::thread::scope(|scope| {
        // The world's end exists before any robot starts, so a failed start
        // drops it and the robots already waiting for it fail instead of hanging.
        let mut world = bus.world();
        let mut robots = Vec::with_capacity(n);
        for id in 0..n as u32 {
            let link = bus.robot(id);
            let thread = std::thread::Builder::new()
                .name(format!("agent-{id}"))
                .spawn_scoped(scope, move || swarm_runtime::robot_loop::run(s, id, link))
                .with_context(|| format!("starting the thread of agent-{id}"))?;
            robots.push(thread);
        }
        let run = swarm_runtime::world_loop::run_reporting(s, &mut world, trajectory, on_step);
        drop(world);
        let lost: Vec<u32> = run.summary.lost_robots.iter().map(|l| l.robot).collect();
        // A robot's own failure says more than the world's view of it, and
        // more than a robot that only saw another leave.
        let mut failures = Vec::new();
        let mut reports = Vec::new();
        for (id, thread) in robots.into_iter().enumerate() {
            match thread.join() {
                Ok(Ok(done)) => reports.push(RobotReport::of(id as u32, &done)),
                // Dropped by the world ("continue"): recorded in the summary, not a failure.
                Ok(Err(_)) if lost.contains(&(id as u32)) => {}
                Ok(Err(e)) => {
                    let consequence = matches!(e, AgentError::Link(BusError::Departed { .. }));
                    failures.push((consequence, anyhow!(e).context(format!("agent-{id} failed"))));
                }
                Err(_) if lost.contains(&(id as u32)) => {}
                Err(_) => failures.push((false, anyhow!("agent-{id} panicked"))),
            }
        }
        if let Some(i) = failures.iter().position(|(consequence, _)| !consequence) {
            return Err(failures.swap_remove(i).1);
        }
        if let Some(e) = run.error {
            return Err(anyhow!(e).context(format!("the world stopped at step {}", run.summary.steps)));
        }
        if let Some((_, e)) = failures.into_iter().next() {
            return Err(e);
        }
        let mut outcome = crate::runners::report::outcome(s, run.summary, reports, run.sources.as_deref());
        outcome.estimates = run.estimates;
        outcome.tracking = run.tracking;
        outcome.summary.wall_s = started.elapsed().as_secs_f64();
        Ok(outcome)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer that fails after `left` bytes, like a full disk.
    struct FullDisk {
        left: usize,
    }

    impl Write for FullDisk {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            if buf.len() > self.left {
                return Err(std::io::Error::other("no space left on device"));
            }
            self.left -= buf.len();
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn short_case4() -> Scenario {
        let mut s = crate::load_scenario(None).unwrap();
        (s.max_steps, s.filter.particles) = (8, 300);
        s
    }

    #[test]
    fn the_streamed_trajectory_is_the_recorded_one_and_lands_atomically() {
        let s = short_case4();
        let dir = crate::TempDir::new("swarm-sim", "stream").unwrap();
        run_to_dir(&s, &dir).unwrap();
        let streamed = std::fs::read_to_string(dir.join("trajectory.csv")).unwrap();
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert_eq!(streamed, run_in_process(&s).unwrap().trajectory);
        assert_eq!(streamed.lines().count(), 1 + 9 * 4, "header, 8 steps and the final state, obstacle and 3 robots");
        assert!(leftovers.is_empty(), "{leftovers:?}");
    }

    #[test]
    fn a_failed_run_leaves_no_temporary_trajectory() {
        let dir = crate::TempDir::new("swarm-sim", "failed").unwrap();
        {
            let mut t = crate::PendingFile::create(&dir.join("trajectory.csv")).unwrap();
            t.writer().write_all(b"partial").unwrap();
        }
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.file_name()).collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn a_failing_trajectory_writer_fails_the_run_and_stops_the_robots() {
        let e = run_streaming(&short_case4(), &mut FullDisk { left: 2000 }).unwrap_err();
        assert!(format!("{e:#}").contains("no space left"), "{e:#}");
    }
}
