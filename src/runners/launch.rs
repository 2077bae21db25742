//! The multi-process launcher: one world process and one process per robot,
//! supervised until the episode ends or something fails.

use crate::runners::report::RobotReport;
use crate::runners::sim::Outcome;
use anyhow::{Context, anyhow};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use swarm_common::config::{ObserverFailure, Scenario};
use swarm_common::messages::MAIN_ROBOT;
use swarm_runtime::ipc::RunId;
use swarm_world::record::Summary;

/// A child process of the run; killed and reaped when dropped.
struct Proc {
    name: String,
    /// Robot id (None: the world).
    robot: Option<u32>,
    child: Child,
    status: Option<ExitStatus>,
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.status.is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

fn describe(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(s)) => format!("was killed by signal {s}"),
        _ => "ended".into(),
    }
}

fn terminate(p: &Proc) {
    let pid = nix::unistd::Pid::from_raw(p.child.id() as i32);
    let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGTERM);
}

/// The process-wide flag SIGINT and SIGTERM set instead of killing the
/// process; registered once, on first use. Every later run of this process
/// sees it, so an interrupted sweep or timing loop stops instead of going on.
pub fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    stop_flag_init(false)
}

/// [`stop_flag`] for a process a user waits on (a sweep): a second SIGINT
/// or SIGTERM, while the first is being honoured, ends it at once (exit 130).
/// Not for the children of a run: a terminal's Ctrl-C reaches them too, and
/// the launcher's own SIGTERM to the world must not cut its outputs short.
pub fn stop_flag_forceable() -> anyhow::Result<Arc<AtomicBool>> {
    stop_flag_init(true)
}

fn stop_flag_init(forceable: bool) -> anyhow::Result<Arc<AtomicBool>> {
    static FLAG: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    if let Some(f) = FLAG.get() {
        return Ok(f.clone());
    }
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if forceable {
            // Runs before the flag is set, so only a second signal finds it set.
            signal_hook::flag::register_conditional_shutdown(sig, 130, flag.clone())
                .context("installing a signal handler")?;
        }
        signal_hook::flag::register(sig, flag.clone()).context("installing a signal handler")?;
    }
    Ok(FLAG.get_or_init(|| flag).clone())
}

/// Whether this process was asked to stop (SIGINT/SIGTERM) since it registered the flag.
pub fn stop_requested() -> bool {
    stop_flag().is_ok_and(|f| f.load(Ordering::Relaxed))
}

/// How often the launcher looks at its children (it sleeps in between).
const SUPERVISE_PERIOD: Duration = Duration::from_millis(10);
/// How long the world may take to write what it has once told to stop (a loaded machine is slow).
const WORLD_GRACE: Duration = Duration::from_secs(10);

/// Runs `s` as separate processes, writing outputs and logs under `dir`.
/// On failure the outputs written so far are kept (marked incomplete) and
/// the error names the process that failed.
pub fn run_multi_process(s: &Scenario, dir: &Path) -> anyhow::Result<Outcome> {
    run_multi_process_reporting(s, dir, None)
}

/// [`run_multi_process`], showing the world's step on `progress` (the world
/// process then writes its step count to `logs/progress` after every step).
pub fn run_multi_process_reporting(
    s: &Scenario,
    dir: &Path,
    progress: Option<&indicatif::ProgressBar>,
) -> anyhow::Result<Outcome> {
    crate::runners::lockstep_only(s, "a run over iceoryx2")?;
    let started = Instant::now();
    let stop = stop_flag()?;
    if stop.load(Ordering::Relaxed) {
        return Err(anyhow!("interrupted by a signal before the run started"));
    }
    // Best effort: what runs whose launcher was killed (SIGKILL) left behind.
    let stale = swarm_runtime::ipc::remove_stale_runs();
    if !stale.is_empty() {
        let mut runs: Vec<&str> = stale.iter().filter_map(|p| p.rsplit('/').next()?.split('_').next()).collect();
        runs.sort_unstable();
        runs.dedup();
        eprintln!("note: removed {} leftover file(s) of runs no longer alive: {}", stale.len(), runs.join(", "));
    }
    crate::clear_outputs(dir)?;
    std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("creating {}", dir.display()))?;
    // An earlier run's reports must not stand in for a robot that reports nothing now.
    for id in 0..swarm_common::messages::MAX_ROBOTS {
        let _ = std::fs::remove_file(report_path(dir, id as u32));
    }
    let _ = std::fs::remove_file(dir.join("logs").join(SOURCES_FILE));
    crate::write_atomic(&dir.join("provenance.json"), &(serde_json::to_string_pretty(&crate::provenance())? + "\n"))?;
    let scenario_path = dir.join("scenario.toml");
    crate::write_atomic(&scenario_path, &toml::to_string(s).context("encoding the scenario")?)?;
    let run = RunId::unique();
    let exe = std::env::current_exe().context("locating the swarm executable")?;
    let result = supervise(s, dir, &run, &exe, &scenario_path, &stop, progress);
    run.remove_all();
    let error = result.err();
    let summary_path = dir.join("summary.json");
    let summary: Option<Summary> = std::fs::read(&summary_path).ok().and_then(|b| serde_json::from_slice(&b).ok());
    match (summary, error) {
        (Some(summary), None) => {
            let sources = (s.output.readings && s.tracks())
                .then(|| std::fs::read_to_string(dir.join("logs").join(SOURCES_FILE)).ok())
                .flatten();
            let reports = robot_reports(dir, s.robot_count());
            let mut outcome = crate::runners::report::outcome(s, summary, reports, sources.as_deref());
            outcome.summary.wall_s = started.elapsed().as_secs_f64();
            crate::write_results(dir, &outcome)?;
            crate::write_views(dir, s)?;
            Ok(outcome)
        }
        (Some(summary), Some(e)) => {
            // Best effort: the page of what was recorded (marked incomplete) helps find why.
            if let Err(page) = crate::write_views(dir, s) {
                eprintln!("note: no replay page for the incomplete run: {page:#}");
            }
            Err(e.context(format!(
                "run incomplete after {} steps; partial outputs in {}",
                summary.steps,
                dir.display()
            )))
        }
        (None, Some(e)) => Err(e),
        (None, None) => Err(anyhow!("the world process ended without writing {}", summary_path.display())),
    }
}

/// Spawns a child of the run. It dies with the thread that spawns it (PR_SET_PDEATHSIG,
/// see `ProcArgs::setup`): call only from a thread that supervises it until it is reaped.
fn spawn(exe: &PathBuf, name: &str, robot: Option<u32>, args: &[String], dir: &Path) -> anyhow::Result<Proc> {
    let stderr = std::fs::File::create(dir.join("logs").join(format!("{name}.stderr")))?;
    let child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .with_context(|| format!("spawning {name}"))?;
    Ok(Proc { name: name.to_string(), robot, child, status: None })
}

fn supervise(
    s: &Scenario,
    dir: &Path,
    run: &RunId,
    exe: &PathBuf,
    scenario: &Path,
    stop: &AtomicBool,
    progress: Option<&indicatif::ProgressBar>,
) -> anyhow::Result<()> {
    let common = |role: &str| -> Vec<String> {
        vec![
            role.to_string(),
            "--scenario".into(),
            scenario.display().to_string(),
            "--prefix".into(),
            run.prefix.clone(),
            "--root".into(),
            run.root.clone(),
            "--logs".into(),
            dir.join("logs").display().to_string(),
            "--launcher-pid".into(),
            std::process::id().to_string(),
        ]
    };
    let mut procs = Vec::new();
    let mut world_args = common("world");
    world_args.extend(["--out".into(), dir.display().to_string()]);
    if progress.is_some() {
        world_args.push("--progress".into());
    }
    procs.push(spawn(exe, "world", None, &world_args, dir)?);
    for id in 0..s.robot_count() {
        let mut args = common("agent");
        args.extend(["--id".into(), id.to_string()]);
        procs.push(spawn(exe, &format!("agent-{id}"), Some(id as u32), &args, dir)?);
    }
    let timeout = s.barrier_timeout();
    // With "continue", an observer's end is the world's to judge: it drops the
    // observer at the step it stalled, and the summary says so.
    let tolerate = |p: &Proc| {
        s.runtime.on_observer_failure == ObserverFailure::Continue && p.robot.is_some_and(|r| r != MAIN_ROBOT)
    };
    let mut failure: Option<String> = None;
    let mut observer_failures: Vec<(u32, String)> = Vec::new();
    let mut world_done_at: Option<Instant> = None;
    let mut lost: Vec<u32> = Vec::new();
    loop {
        if failure.is_none() && stop.load(Ordering::Relaxed) {
            failure = Some("interrupted by a signal".into());
        }
        if let Some(bar) = progress {
            let step = std::fs::read_to_string(dir.join("logs").join("progress")).ok();
            if let Some(step) = step.and_then(|t| t.trim().parse().ok()) {
                bar.set_position(step);
            }
        }
        for p in procs.iter_mut().filter(|p| p.status.is_none()) {
            if let Some(st) = p.child.try_wait()? {
                p.status = Some(st);
                if !st.success() && failure.is_none() {
                    let why = std::fs::read_to_string(dir.join("logs").join(format!("{}.stderr", p.name)))
                        .unwrap_or_default();
                    let why = why.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("").to_string();
                    let what = format!(
                        "{} (pid {}) {}{}",
                        p.name,
                        p.child.id(),
                        describe(&st),
                        if why.is_empty() { String::new() } else { format!(": {why}") }
                    );
                    match p.robot {
                        Some(r) if tolerate(p) => observer_failures.push((r, what)),
                        _ => failure = Some(what),
                    }
                }
            }
        }
        if procs.iter().all(|p| p.status.is_some()) {
            break;
        }
        if procs[0].status.is_some() && world_done_at.is_none() {
            world_done_at = Some(Instant::now());
            // Robots the world dropped may still be alive (stopped, hung): they are done with.
            if procs[0].status.is_some_and(|st| st.success()) {
                lost = lost_robots(dir);
                for p in procs.iter_mut().filter(|p| p.status.is_none() && p.robot.is_some_and(|r| lost.contains(&r))) {
                    let _ = p.child.kill();
                    p.status = Some(p.child.wait()?);
                }
                continue;
            }
        }
        // Robots that outlive the world by a barrier timeout are hung.
        if failure.is_none() && world_done_at.is_some_and(|t| t.elapsed() > timeout) {
            let hung: Vec<&str> = procs.iter().filter(|p| p.status.is_none()).map(|p| p.name.as_str()).collect();
            failure = Some(format!("{} did not exit after the episode ended", hung.join(", ")));
        }
        if failure.is_some() {
            // Let the world write what it has, then stop everyone.
            if procs[0].status.is_none() {
                terminate(&procs[0]);
                let deadline = Instant::now() + WORLD_GRACE;
                while procs[0].status.is_none() && Instant::now() < deadline {
                    procs[0].status = procs[0].child.try_wait()?;
                    std::thread::sleep(SUPERVISE_PERIOD);
                }
            }
            for p in procs.iter_mut().filter(|p| p.status.is_none()) {
                let _ = p.child.kill();
                p.status = Some(p.child.wait()?);
            }
            break;
        }
        std::thread::sleep(SUPERVISE_PERIOD);
    }
    if failure.is_none() {
        if procs[0].status.is_some_and(|st| st.success()) {
            lost = lost_robots(dir);
        }
        // An observer that failed but was never dropped failed after the world stopped needing it.
        failure = observer_failures.into_iter().find(|(r, _)| !lost.contains(r)).map(|(_, what)| what);
    }
    match failure {
        Some(f) => Err(anyhow!(f)),
        None => Ok(()),
    }
}

/// Where robot `id`'s process leaves its end-of-run report in the run directory `dir`.
/// The world process's record of every reading's true source, in the run's `logs/`
/// (`output.readings`), for the launcher.
const SOURCES_FILE: &str = "sources.csv";

fn report_path(dir: &Path, id: u32) -> PathBuf {
    dir.join("logs").join(format!("report-agent-{id}.json"))
}

/// The reports the robots of the run in `dir` left (robots that did not finish left none).
fn robot_reports(dir: &Path, robots: usize) -> Vec<RobotReport> {
    (0..robots as u32)
        .filter_map(|id| {
            let report: RobotReport = serde_json::from_slice(&std::fs::read(report_path(dir, id)).ok()?).ok()?;
            (report.robot == id).then_some(report)
        })
        .collect()
}

/// The robots the world's summary lists as lost.
fn lost_robots(dir: &Path) -> Vec<u32> {
    std::fs::read(dir.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<Summary>(&b).ok())
        .map(|s| s.lost_robots.iter().map(|l| l.robot).collect())
        .unwrap_or_default()
}

/// The world process of a multi-process run (`swarm world`, started by [`run_multi_process`]):
/// runs the episode over iceoryx2 and writes the run's outputs into `out`; with `progress`,
/// the steps done go to `logs/progress` after every step.
pub fn world_process(
    s: &Scenario,
    run: &RunId,
    barrier: swarm_runtime::ipc::LockstepBarrier,
    out: &Path,
    logs: &Path,
    progress: bool,
) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut ports = swarm_runtime::ipc::WorldPorts::open(run, s.robot_count(), barrier)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut trajectory = crate::PendingFile::create(&out.join("trajectory.csv"))?;
    let progress_file = logs.join("progress");
    let mut on_step = |step: u64| {
        if progress {
            // Best effort: a display only.
            let _ = std::fs::write(&progress_file, step.to_string());
        }
    };
    let r = swarm_runtime::world_loop::run_reporting(s, &mut ports, trajectory.writer(), &mut on_step);
    let mut summary = r.summary;
    summary.wall_s = started.elapsed().as_secs_f64();
    let outcome = Outcome {
        summary,
        particles: None,
        mpc_instances: Vec::new(),
        planner_instances: Vec::new(),
        plans: None,
        estimates: r.estimates,
        tracking: r.tracking,
        readings: None,
    };
    // The launcher adds them to the robots' readings (readings.csv).
    if let Some(sources) = &r.sources {
        crate::write_atomic(&logs.join(SOURCES_FILE), sources)?;
    }
    crate::write_outputs(out, s, &outcome, trajectory)?;
    match r.error {
        Some(e) => {
            tracing::error!("{e}");
            Err(anyhow!("{e}"))
        }
        None => Ok(()),
    }
}

/// Robot `id`'s process of a multi-process run (`swarm agent`, started by [`run_multi_process`]):
/// runs its episode over iceoryx2 and leaves its [`RobotReport`] in `logs` (the run
/// directory's `logs/`) for the launcher, which assembles the run's outcome.
pub fn agent_process(
    s: &Scenario,
    id: u32,
    run: &RunId,
    barrier: swarm_runtime::ipc::LockstepBarrier,
    logs: &Path,
) -> anyhow::Result<()> {
    let peer_plans = swarm_agent::Robot::wants_peer_plans_in(s, id);
    let mut ports = swarm_runtime::ipc::RobotPorts::open(run, id, s.robot_count(), peer_plans, barrier)?;
    match swarm_runtime::robot_loop::run(s, id, &mut ports) {
        Ok(done) => {
            tracing::info!(robot = id, steps = done.steps, "done");
            let report = serde_json::to_string(&RobotReport::of(id, &done))?;
            crate::write_atomic(&logs.join(format!("report-agent-{id}.json")), &report)?;
            Ok(())
        }
        Err(e) => {
            tracing::error!(robot = id, "{e}");
            Err(e.into())
        }
    }
}
