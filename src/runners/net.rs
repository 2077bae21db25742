//! Runs over Zenoh ([`swarm_runtime::zenoh_link`]): the world on one host,
//! robots on others, or everything on this machine over loopback
//! (`swarm run --transport zenoh`).
//!
//! A robot knows only the world's endpoint and the run's key: it receives the
//! resolved scenario when it joins, and sends its end-of-episode report (its
//! links' counters, its plans, the main robot's particles and MPC instances)
//! back to the world, which writes the run directory as `swarm run` does.

use crate::runners::report::RobotReport;
use crate::runners::sim::Outcome;
use anyhow::{Context, anyhow};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use swarm_common::config::Scenario;
use swarm_runtime::robot_loop::AgentError;
use swarm_runtime::zenoh_link::seal::Rejections;
use swarm_runtime::zenoh_link::{Endpoint, JoinRequest, ZenohError, ZenohRobot, ZenohWorld};

/// How long the world waits for every robot to join, and a robot for the world to answer.
pub const JOIN_TIMEOUT: Duration = Duration::from_secs(60);
/// How long the world waits for the robots' reports after the episode.
pub const REPORT_TIMEOUT: Duration = Duration::from_secs(20);

/// This program, as robots and the world compare it when a robot joins.
pub fn program() -> JoinRequest {
    JoinRequest::new(env!("CARGO_PKG_VERSION"), env!("SWARM_REVISION"))
}

/// A fresh run key: 32 hex digits from the operating system's generator (a
/// name and, with `--auth`, the password: never a decision, and not guessable).
pub fn new_key() -> String {
    swarm_runtime::zenoh_link::seal::Secret::fresh().map_or_else(
        |_| {
            // No OS generator: still a name that differs between runs (then not a password to trust).
            let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
            format!("{:032x}", t ^ u128::from(std::process::id()) << 96)
        },
        |s| s.to_hex()[..32].to_string(),
    )
}

/// The line that tells the user how to start external robot `id`: the flags
/// every robot takes (`swarm agent`'s, and the Python client's).
pub fn external_line(endpoint: &Endpoint, id: u32) -> String {
    format!(
        "external robot {id}: --id {id} --connect {} --key {}{}{}",
        endpoint.locator,
        endpoint.key,
        if endpoint.is_tls() { " --tls-ca CA.pem" } else { "" },
        if endpoint.auth { " --auth" } else { "" }
    )
}

/// The world's side of a Zenoh run: listens on `endpoint`, runs the episode
/// of `s` with the robots that join, and writes `dir` (partial outputs, marked
/// incomplete, when the run fails). Robots `external` may be any program that
/// speaks the protocol (`docs/protocol.md`): the world applies their incoming
/// link faults for them. `announce` is told where robots should connect.
pub fn run_world(
    s: &Scenario,
    endpoint: &Endpoint,
    external: &[u32],
    dir: &Path,
    announce: &mut dyn FnMut(&str),
) -> anyhow::Result<Outcome> {
    let started = Instant::now();
    crate::clear_outputs(dir)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let scenario_text = toml::to_string(s).context("encoding the scenario")?;
    let mut world =
        ZenohWorld::open(endpoint, s.robot_count(), scenario_text, program(), s.barrier_timeout(), JOIN_TIMEOUT)
            .context("opening the world's Zenoh router")?;
    world.serve_externally(external, &s.comm, s.seed, s.output.replay).context("serving the external robots")?;
    announce(&format!("world listening on {} (key {}); start each robot:", endpoint.locator, endpoint.key));
    for id in 0..s.robot_count() as u32 {
        if external.contains(&id) {
            announce(&format!("  {}", external_line(endpoint, id)));
            continue;
        }
        announce(&format!(
            "  swarm agent --id {id} --transport zenoh --connect {} --key {}{}{}",
            endpoint.locator,
            endpoint.key,
            if endpoint.is_tls() { " --tls-ca CA.pem" } else { "" },
            if endpoint.auth { " --auth" } else { "" }
        ));
    }
    if endpoint.is_tls() {
        announce("  (CA.pem: the authority that signed --tls-cert)");
    }
    let mut trajectory = crate::PendingFile::create(&dir.join("trajectory.csv"))?;
    let run = match s.runtime.clock {
        swarm_common::config::Clock::Lockstep => swarm_runtime::world_loop::run(s, &mut world, trajectory.writer()),
        swarm_common::config::Clock::Wall => swarm_runtime::world_loop::run_wall(s, &mut world, trajectory.writer()),
    };
    let mut unreported = Vec::new();
    let mut outcome = if run.error.is_none() {
        let lost: Vec<u32> = run.summary.lost_robots.iter().map(|l| l.robot).collect();
        let mut reports = Vec::new();
        let got = world.collect_reports(REPORT_TIMEOUT);
        for id in (0..s.robot_count() as u32).filter(|id| !lost.contains(id)) {
            // The episode is whole without a report; only its counters and plans are not.
            match got.get(&id).and_then(|b| serde_json::from_slice::<RobotReport>(b).ok()) {
                Some(mut r) if r.robot == id => {
                    // An external robot's links are the world's, whatever it says of them.
                    if let Some(links) = world.external_links(id) {
                        r.links = links;
                    }
                    if let Some(plans) = world.external_plans(id) {
                        r.plans = swarm_world::record::plan_rows(plans);
                    }
                    reports.push(r)
                }
                _ => unreported.push(id),
            }
        }
        world.wait_for_robots_to_leave(REPORT_TIMEOUT);
        let sources = run.sources.as_deref();
        Outcome {
            estimates: run.estimates,
            tracking: run.tracking,
            ..crate::runners::report::outcome(s, run.summary, reports, sources)
        }
    } else {
        Outcome {
            summary: run.summary,
            particles: None,
            mpc_instances: Vec::new(),
            planner_instances: Vec::new(),
            plans: None,
            estimates: run.estimates,
            tracking: run.tracking,
            readings: None,
        }
    };
    let refused = world.refused();
    outcome.summary.reading_turnaround_us = world
        .turnarounds()
        .iter()
        .enumerate()
        .filter(|(_, t)| !t.is_empty())
        .map(|(r, t)| swarm_world::record::Turnaround::of(r as u32, t))
        .collect();
    Rejections::merge(&mut outcome.summary.rejected_messages, &world.rejected());
    world.close();
    outcome.summary.wall_s = started.elapsed().as_secs_f64();
    crate::write_outputs(dir, s, &outcome, trajectory)?;
    if let Err(e) = crate::write_views(dir, s) {
        eprintln!("note: {e:#}");
    }
    for why in refused {
        eprintln!("note: refused a robot during the run: {why}");
    }
    match run.error {
        Some(e) => Err(anyhow!("{e}").context(format!(
            "run incomplete after {} steps; partial outputs in {}",
            outcome.summary.steps,
            dir.display()
        ))),
        None if !unreported.is_empty() => Err(anyhow!(
            "{} sent no report within {} s after the episode: the trajectory in {} is whole, but the link counters and plans lack theirs",
            unreported.iter().map(|i| format!("agent-{i}")).collect::<Vec<_>>().join(", "),
            REPORT_TIMEOUT.as_secs(),
            dir.display()
        )),
        None => Ok(outcome),
    }
}

/// Why a robot could not run: refused by the world (invalid input, exit 2) or failed.
#[derive(Debug, thiserror::Error)]
pub enum AgentFailure {
    /// The world refused it (wrong key, duplicate or out-of-range id, other program).
    #[error("{0}")]
    Refused(String),
    /// Anything else.
    #[error(transparent)]
    Failed(#[from] anyhow::Error),
}

/// Robot `id` of the run at `endpoint`: joins, runs its episode, reports.
/// `program` is what it says it runs (the world refuses another).
pub fn run_agent(endpoint: &Endpoint, id: u32, program: &JoinRequest) -> Result<u64, AgentFailure> {
    let joined = ZenohRobot::join(endpoint, id, program, JOIN_TIMEOUT, |text| {
        let s = crate::scenario_from_str(text).map_err(|e| format!("the world's scenario does not load here: {e}"))?;
        Ok((s.robot_count(), 2 * s.barrier_timeout(), swarm_agent::Robot::wants_peer_plans_in(&s, id)))
    });
    let (mut robot, text) = match joined {
        Ok(r) => r,
        Err(e @ ZenohError::Refused { .. }) => return Err(AgentFailure::Refused(e.to_string())),
        Err(e) => return Err(anyhow!(e).into()),
    };
    let s = crate::scenario_from_str(&text).map_err(|e| anyhow!("the world's scenario: {e}"))?;
    tracing::info!(robot = id, scenario = %s.name, seed = s.seed, "joined");
    // Each message names this robot once (an injected failure already does).
    let done = swarm_runtime::robot_loop::run(&s, id, &mut robot).map_err(|e| match e {
        AgentError::Link(e) => anyhow!("agent-{id}: {e}"),
        e => anyhow!("{e}"),
    })?;
    let mut report = RobotReport::of(id, &done);
    report.rejected_messages = robot.rejected();
    robot
        .report(serde_json::to_vec(&report).map_err(|e| anyhow!(e))?, REPORT_TIMEOUT)
        .map_err(|e| anyhow!("agent-{id}: {e}"))?;
    robot.close();
    Ok(done.steps)
}

/// A free TCP port on loopback (bound and released: another program could take it first).
pub fn free_port() -> anyhow::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port")?;
    Ok(l.local_addr()?.port())
}

/// Children killed and reaped on drop.
struct Children(Vec<(String, Child)>);

impl Drop for Children {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `swarm run --transport zenoh`: the world and one process per robot on
/// this machine, over Zenoh on loopback, writing `dir` (logs in `dir/logs/`).
/// With `auth`, every session authenticates with the run key (`--auth`).
/// Robots `external` are not started: a line on standard output says how to
/// start each (`--id K --connect ENDPOINT --key KEY`), and the world waits for them.
pub fn run_local(s: &Scenario, dir: &Path, auth: bool, external: &[u32]) -> anyhow::Result<Outcome> {
    crate::clear_outputs(dir)?;
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let scenario_path = dir.join("scenario.toml");
    crate::write_atomic(&scenario_path, &toml::to_string(s).context("encoding the scenario")?)?;
    let exe = std::env::current_exe().context("locating the swarm executable")?;
    let port = free_port()?;
    let locator = format!("tcp/127.0.0.1:{port}");
    let key = new_key();
    let spawn = |name: &str, args: Vec<String>| -> anyhow::Result<(String, Child)> {
        let stderr = std::fs::File::create(logs.join(format!("{name}.stderr")))?;
        let child = Command::new(&exe)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        Ok((name.to_string(), child))
    };
    let mut children = Children(Vec::new());
    children.0.push(spawn(
        "world",
        vec![
            "world".into(),
            scenario_path.display().to_string(),
            "--transport".into(),
            "zenoh".into(),
            "--listen".into(),
            locator.clone(),
            "--key".into(),
            key.clone(),
            "--out".into(),
            dir.display().to_string(),
        ]
        .into_iter()
        .chain(auth.then(|| "--auth".to_string()))
        .chain(
            (!external.is_empty())
                .then(|| {
                    let ids: Vec<String> = external.iter().map(u32::to_string).collect();
                    ["--external-robots".to_string(), ids.join(",")]
                })
                .into_iter()
                .flatten(),
        )
        .collect(),
    )?);
    {
        use std::io::Write;
        let endpoint = Endpoint { locator: locator.clone(), key: key.clone(), tls: Default::default(), auth };
        let mut out = std::io::stdout().lock();
        for &id in external {
            writeln!(out, "{}", external_line(&endpoint, id))?;
        }
        out.flush()?;
    }
    for id in (0..s.robot_count()).filter(|id| !external.contains(&(*id as u32))) {
        children.0.push(spawn(
            &format!("agent-{id}"),
            vec![
                "agent".into(),
                "--id".into(),
                id.to_string(),
                "--transport".into(),
                "zenoh".into(),
                "--connect".into(),
                locator.clone(),
                "--key".into(),
                key.clone(),
                "--log".into(),
                logs.join(format!("agent-{id}.log")).display().to_string(),
            ]
            .into_iter()
            .chain(auth.then(|| "--auth".to_string()))
            .collect(),
        )?);
    }
    // The world decides the outcome; a robot that fails makes it fail too (liveliness).
    let status = children.0[0].1.wait().context("waiting for the world")?;
    if status.success() {
        // Every robot ends once the world acknowledged its report.
        for (name, c) in children.0.iter_mut().skip(1) {
            c.wait().with_context(|| format!("waiting for {name}"))?;
        }
    }
    // Otherwise the robots still waiting are stopped (and every child reaped) here.
    let names: Vec<String> = children.0.iter().map(|(n, _)| n.clone()).collect();
    drop(children);
    // Each process's log is `<name>.log`; its stderr is kept only when it said something there.
    for name in names {
        let stderr = logs.join(format!("{name}.stderr"));
        if std::fs::metadata(&stderr).is_ok_and(|m| m.len() == 0) {
            let _ = std::fs::remove_file(&stderr);
        }
    }
    let summary_path = dir.join("summary.json");
    if !status.success() {
        let why = std::fs::read_to_string(logs.join("world.stderr")).unwrap_or_default();
        let why = why.lines().rev().find_map(|l| l.strip_prefix("error: ")).unwrap_or("the world failed").to_string();
        return Err(anyhow!("{why} (logs in {})", logs.display()));
    }
    let summary = serde_json::from_slice(&std::fs::read(&summary_path).context("reading summary.json")?)?;
    let particles = std::fs::read_to_string(dir.join("particles.csv")).ok();
    let plans = std::fs::read_to_string(dir.join("plans.csv")).ok();
    let estimates = std::fs::read_to_string(dir.join("estimates.csv")).ok();
    let tracking = std::fs::read_to_string(dir.join("tracking.csv"))
        .ok()
        .zip(std::fs::read_to_string(dir.join("tracks.csv")).ok());
    Ok(Outcome {
        summary,
        particles,
        mpc_instances: Vec::new(),
        planner_instances: Vec::new(),
        plans,
        estimates,
        tracking,
        readings: std::fs::read_to_string(dir.join("readings.csv")).ok(),
    })
}
