//! The single-process simulator: the world and every robot on threads of
//! this process, running the same `world::process::run` and
//! `agent::process::run` as the processes of a multi-process run, over a
//! blocking in-memory bus instead of iceoryx2.

use anyhow::{Context, anyhow};
use std::time::Instant;
use swarm_common::config::Scenario;
use swarm_common::transport::MemoryBus;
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

/// Runs one episode of a validated scenario in this process: one thread per
/// robot and the world on this one. The outputs are byte-identical to a
/// multi-process run's: every robot's inputs arrive ordered by sender,
/// whatever the threads' timing.
pub fn run_in_process(s: &Scenario) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    let n = s.robot_count();
    let bus = MemoryBus::new(n);
    std::thread::scope(|scope| {
        let mut robots = Vec::with_capacity(n);
        for id in 0..n as u32 {
            let link = bus.robot(id);
            let thread = std::thread::Builder::new()
                .name(format!("agent-{id}"))
                .spawn_scoped(scope, move || swarm_agent::process::run(s, id, link))
                .with_context(|| format!("starting the thread of agent-{id}"))?;
            robots.push(thread);
        }
        let run = swarm_world::process::run(s, &mut bus.world());
        // A robot's own failure says more than the world's view of it.
        let mut particles = None;
        for (id, thread) in robots.into_iter().enumerate() {
            match thread.join() {
                Ok(Ok((_, robot))) if id == 0 => particles = robot.particles_csv(),
                Ok(Ok(_)) => {}
                Ok(Err(e)) => return Err(anyhow!(e).context(format!("agent-{id} failed"))),
                Err(_) => return Err(anyhow!("agent-{id} panicked")),
            }
        }
        if let Some(e) = run.error {
            return Err(anyhow!(e).context(format!("the world stopped at step {}", run.summary.steps)));
        }
        let mut summary = run.summary;
        summary.wall_s = started.elapsed().as_secs_f64();
        Ok(Outcome { summary, trajectory: run.trajectory, particles })
    })
}
