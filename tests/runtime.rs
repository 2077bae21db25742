//! The multi-process runtime: real processes over real iceoryx2 shared memory.
//! Every run has its own iceoryx2 prefix (from the launcher's pid), so these
//! tests run in parallel; every child is killed and reaped on drop.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use support::strip_timing;

/// A launcher process, killed and reaped if the test ends early.
struct Launcher(Child);

impl Drop for Launcher {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Launcher {
    fn start(args: &[&str], out: &Path) -> Self {
        Self::start_logging(args, out, "info")
    }

    /// Like [`Launcher::start`], with `RUST_LOG` (inherited by every process) set to `filter`.
    fn start_logging(args: &[&str], out: &Path, filter: &str) -> Self {
        let child = Command::new(env!("CARGO_BIN_EXE_swarm"))
            .args(args)
            .arg("--out")
            .arg(out)
            .env("RUST_LOG", filter)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        Launcher(child)
    }

    /// Waits with a hard timeout; returns (exit code, stderr).
    fn finish(mut self, limit: Duration) -> (Option<i32>, String) {
        let t = Instant::now();
        loop {
            if let Some(st) = self.0.try_wait().unwrap() {
                let mut err = String::new();
                use std::io::Read;
                self.0.stderr.take().unwrap().read_to_string(&mut err).unwrap();
                return (st.code(), err);
            }
            assert!(t.elapsed() < limit, "launcher did not finish within {limit:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn pid(&self) -> u32 {
        self.0.id()
    }
}

fn tmp(name: &str) -> swarm::TempDir {
    swarm::TempDir::new("swarm-rt", name).unwrap()
}

/// Direct children of `pid`, with their command lines.
fn children(pid: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(p) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{p}/stat")) else { continue };
        // Field 4 (after the parenthesised name) is the parent pid.
        let after = &stat[stat.rfind(')').unwrap() + 2..];
        let ppid: u32 = after.split(' ').nth(1).unwrap().parse().unwrap();
        if ppid == pid {
            let cmd = std::fs::read_to_string(format!("/proc/{p}/cmdline")).unwrap_or_default().replace('\0', " ");
            out.push((p, cmd));
        }
    }
    out
}

/// The pid of the agent process with robot `id` launched by `launcher`.
fn agent_pid(launcher: u32, id: u32) -> u32 {
    let tail = format!("--id {id} ");
    children(launcher).into_iter().find(|(_, c)| c.contains(" agent ") && c.ends_with(&tail)).expect("agent process").0
}

/// Shared-memory files and roots of runs launched by `pid`.
fn leftovers(pid: u32) -> Vec<String> {
    let tag = format!("swarm{pid}x");
    let mut out: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(&tag))
        .collect();
    for e in std::fs::read_dir(std::env::temp_dir()).unwrap().flatten() {
        let n = e.file_name().to_string_lossy().to_string();
        if n.starts_with(&tag) {
            out.push(n);
        }
    }
    out
}

/// Case 4 with enough particles to keep a run going while a test acts on it,
/// plus `extra` TOML, written to `dir/name.toml`.
fn slow_case4(dir: &Path, name: &str, extra: &str) -> PathBuf {
    let text =
        std::fs::read_to_string("configs/case4.toml").unwrap().replace("particles = 2000 ", "particles = 20000 ");
    let f = dir.join(format!("{name}.toml"));
    std::fs::write(&f, text + extra).unwrap();
    f
}

/// Waits until the world process's log contains `line`.
fn wait_for_world_log(out: &Path, line: &str) {
    let t = Instant::now();
    while !std::fs::read_to_string(out.join("logs/world.log")).unwrap_or_default().contains(line) {
        assert!(t.elapsed() < Duration::from_secs(30), "world never logged {line:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until the world process has logged that every robot connected.
fn wait_until_stepping(out: &Path) {
    wait_for_world_log(out, "all robots connected");
}

/// Waits until the world process has logged a finished step (needs `swarm_runtime=debug`).
fn wait_until_stepped(out: &Path) {
    wait_for_world_log(out, "controls gathered");
}

#[test]
fn one_process_per_robot_while_running_and_none_after() {
    let d = tmp("procs");
    // Enough particles to keep the run going while we look.
    let f = slow_case4(&d, "slow", "");
    let l = Launcher::start(&["run", f.to_str().unwrap()], &d.join("out"));
    let pid = l.pid();
    let t = Instant::now();
    let mut seen = Vec::new();
    let count = |seen: &[(u32, String)]| {
        let worlds = seen.iter().filter(|(_, c)| c.contains(" world ")).count();
        let agents = seen.iter().filter(|(_, c)| c.contains(" agent ")).count();
        (worlds, agents)
    };
    // A child forked but not yet exec'd still shows the launcher's own command line (`swarm
    // run ...`): wait for the four to be what they become.
    while t.elapsed() < Duration::from_secs(30) {
        seen = children(pid);
        if seen.len() == 4 && count(&seen) == (1, 3) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(count(&seen), (1, 3), "{seen:?}");
    let (code, err) = l.finish(Duration::from_secs(300));
    assert_eq!(code, Some(0), "{err}");
    for (p, _) in &seen {
        assert!(!Path::new(&format!("/proc/{p}")).exists(), "child {p} still exists");
    }
    assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
}

#[test]
fn killed_agent_fails_the_run_cleanly() {
    let d = tmp("kill");
    let f = slow_case4(&d, "kill", "\n[runtime]\nbarrier_timeout_ms = 3000\n");
    let out = d.join("out");
    // A slow main robot: all 300 steps, so the run is still going when the agent is killed.
    let l = Launcher::start(&["run", f.to_str().unwrap(), "--set", "mpc.v_max=4"], &out);
    let pid = l.pid();
    wait_until_stepping(&out);
    std::thread::sleep(Duration::from_millis(300));
    let victim = agent_pid(pid, 1);
    let all = children(pid);
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(victim as i32), nix::sys::signal::Signal::SIGKILL).unwrap();
    let killed_at = Instant::now();
    let (code, err) = l.finish(Duration::from_secs(60));
    assert_eq!(code, Some(1), "{err}");
    assert!(killed_at.elapsed() < Duration::from_millis(3000 + 3000), "took {:?}", killed_at.elapsed());
    assert!(err.contains("agent-1"), "error does not name the agent: {err}");
    assert!(err.contains("step"), "error does not name the step: {err}");
    for (p, _) in &all {
        assert!(!Path::new(&format!("/proc/{p}")).exists(), "orphan {p}");
    }
    assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
    // What it had is kept, marked incomplete.
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["complete"], false);
}

#[test]
fn sigint_and_sigterm_stop_the_run_cleanly_keeping_partial_outputs() {
    for (name, sig) in [("sigint", nix::sys::signal::Signal::SIGINT), ("sigterm", nix::sys::signal::Signal::SIGTERM)] {
        let d = tmp(name);
        let f = slow_case4(&d, "slow", "");
        let out = d.join("out");
        let l = Launcher::start_logging(&["run", f.to_str().unwrap()], &out, "info,swarm_runtime=debug");
        let pid = l.pid();
        // A fixed wait after the start was not always a step on 2 loaded cores (steps = 0).
        wait_until_stepped(&out);
        let all = children(pid);
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), sig).unwrap();
        let (code, err) = l.finish(Duration::from_secs(20));
        assert_eq!(code, Some(1), "{name}: {err}");
        assert!(err.contains("interrupted"), "{name}: {err}");
        for (p, _) in &all {
            assert!(!Path::new(&format!("/proc/{p}")).exists(), "{name}: orphan {p}");
        }
        assert!(leftovers(pid).is_empty(), "{name}: {:?}", leftovers(pid));
        let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
        assert_eq!(s["complete"], false, "{name}");
        assert!(s["steps"].as_u64().unwrap() > 0, "{name}");
    }
}

#[test]
fn hung_agent_fails_the_run_within_the_barrier_timeout() {
    let d = tmp("hang");
    let f = slow_case4(&d, "hang", "\n[runtime]\nbarrier_timeout_ms = 2000\n");
    let out = d.join("out");
    // A slow main robot: all 300 steps, so the run is still going when the agent stops.
    let l = Launcher::start(&["run", f.to_str().unwrap(), "--set", "mpc.v_max=4"], &out);
    let pid = l.pid();
    wait_until_stepping(&out);
    std::thread::sleep(Duration::from_millis(200));
    let all = children(pid);
    let victim = agent_pid(pid, 2);
    // SIGSTOP: the process is alive but never answers.
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(victim as i32), nix::sys::signal::Signal::SIGSTOP).unwrap();
    let stopped_at = Instant::now();
    let (code, err) = l.finish(Duration::from_secs(30));
    assert_eq!(code, Some(1), "{err}");
    assert!(stopped_at.elapsed() < Duration::from_millis(2000 + 4000), "took {:?}", stopped_at.elapsed());
    assert!(err.contains("agent-2") && err.contains("step"), "{err}");
    for (p, _) in &all {
        assert!(!Path::new(&format!("/proc/{p}")).exists(), "orphan {p}");
    }
    assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
}

/// Case 4 with few particles, observer `robot` failing at step `step`, and the given policy.
fn failing_case4(dir: &Path, name: &str, robot: u32, step: u64, policy: &str) -> PathBuf {
    let text = std::fs::read_to_string("configs/case4.toml").unwrap().replace("particles = 2000 ", "particles = 500 ");
    let extra = format!(
        "\n[runtime]\nbarrier_timeout_ms = 1000\non_observer_failure = \"{policy}\"\ninject_failures = [{{ robot = {robot}, step = {step} }}]\n"
    );
    let f = dir.join(format!("{name}.toml"));
    std::fs::write(&f, text + &extra).unwrap();
    f
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn a_lost_observer_is_dropped_at_its_step_in_both_modes_with_continue() {
    let d = tmp("lost");
    let f = failing_case4(&d, "lost", 2, 10, "continue");
    let (mp, ip) = (d.join("mp"), d.join("ip"));
    let l = Launcher::start(&["run", f.to_str().unwrap()], &mp);
    let pid = l.pid();
    let (code, err) = l.finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
    let (code, err) =
        Launcher::start(&["run", f.to_str().unwrap(), "--in-process"], &ip).finish(Duration::from_secs(120));
    assert_eq!(code, Some(0), "{err}");
    let a = std::fs::read_to_string(mp.join("trajectory.csv")).unwrap();
    let b = std::fs::read_to_string(ip.join("trajectory.csv")).unwrap();
    assert!(a == b, "multi-process trajectory differs from in-process");
    for dir in [&mp, &ip] {
        let s = summary(dir);
        assert_eq!(s["complete"], true);
        let lost = s["lost_robots"].as_array().unwrap();
        assert_eq!(lost.len(), 1, "{lost:?}");
        assert_eq!((lost[0]["robot"].as_u64(), lost[0]["step"].as_u64()), (Some(2), Some(10)), "{lost:?}");
        assert!(!lost[0]["reason"].as_str().unwrap().is_empty());
    }
    // From step 10 on, robot 2 stands still and sends nothing; the others go on.
    let rows: Vec<Vec<&str>> =
        a.lines().skip(1).map(|l| l.split(',').collect::<Vec<&str>>()).filter(|r| r[2] == "robot2").collect();
    let at = |step: usize| &rows[step];
    assert!(!at(9)[7].is_empty() && at(10)[7].is_empty() && at(20)[7].is_empty(), "robot 2 still controlled");
    assert_eq!((at(10)[3], at(10)[4]), (at(30)[3], at(30)[4]), "robot 2 moved after it was lost");
    let main_rows = a.lines().filter(|l| l.split(',').nth(2) == Some("robot0")).count();
    assert!(main_rows > 30, "the main robot stopped with robot 2");
    // The multi-process run replays in one process, although each saw the loss its own way.
    let o = Command::new(env!("CARGO_BIN_EXE_swarm")).arg("replay").arg(&mp).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn a_robot_whose_process_ends_is_dropped_at_once_for_the_same_reason_in_both_modes() {
    let d = tmp("ended");
    // A minute's barrier: only noticing the process's end makes the multi-process run quick.
    let f = failing_case4(&d, "ended", 2, 10, "continue");
    let text = std::fs::read_to_string(&f).unwrap().replace("barrier_timeout_ms = 1000", "barrier_timeout_ms = 60000");
    std::fs::write(&f, text).unwrap();
    let mut lost = Vec::new();
    for mode in ["multi-process", "in-process"] {
        let out = d.join(mode);
        let mut args = vec!["run", f.to_str().unwrap()];
        if mode == "in-process" {
            args.push("--in-process");
        }
        let started = Instant::now();
        let (code, err) = Launcher::start(&args, &out).finish(Duration::from_secs(120));
        assert_eq!(code, Some(0), "{mode}: {err}");
        assert!(
            started.elapsed() < Duration::from_secs(40),
            "{mode}: took {:?}: the barrier timed out",
            started.elapsed()
        );
        lost.push(summary(&out)["lost_robots"].clone());
    }
    assert_eq!(lost[0], lost[1], "the modes disagree on the loss");
    assert_eq!(lost[0][0]["reason"], swarm_runtime::link::ENDED, "{}", lost[0]);
}

#[test]
fn a_lost_observer_aborts_the_run_by_default_and_the_main_robot_always_does() {
    let d = tmp("abort");
    for (name, robot, policy) in [("observer", 2, "abort"), ("main", 0, "continue")] {
        let f = failing_case4(&d, name, robot, 10, policy);
        for mode in ["multi-process", "in-process"] {
            let out = d.join(format!("{name}-{mode}"));
            let mut args = vec!["run", f.to_str().unwrap()];
            if mode == "in-process" {
                args.push("--in-process");
            }
            let l = Launcher::start(&args, &out);
            let pid = l.pid();
            let (code, err) = l.finish(Duration::from_secs(60));
            assert_eq!(code, Some(1), "{name} {mode}: {err}");
            assert!(
                err.contains(&format!("agent-{robot}")) && err.contains("injected failure"),
                "{name} {mode}: {err}"
            );
            assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
            if mode == "multi-process" {
                let s = summary(&out);
                assert_eq!((s["complete"].as_bool(), s["steps"].as_u64()), (Some(false), Some(10)), "{name}: {s}");
            }
        }
    }
}

/// Whether process `p` has ended (gone, or a zombie not reaped yet).
fn ended(p: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{p}/stat")).map_or(true, |s| s[s.rfind(')').unwrap() + 2..].starts_with('Z'))
}

#[test]
fn children_of_a_killed_launcher_stop_and_swarm_clean_removes_its_leftovers() {
    use nix::sys::signal::{Signal, kill};
    use nix::unistd::Pid;
    let d = tmp("launcher-kill");
    let f = slow_case4(&d, "slow", "");
    let out = d.join("out");
    // A slow main robot: all 300 steps, seconds longer than the children are given below.
    let l = Launcher::start(&["run", f.to_str().unwrap(), "--set", "mpc.v_max=4"], &out);
    let pid = l.pid();
    wait_until_stepping(&out);
    let all = children(pid);
    assert_eq!(all.len(), 4, "{all:?}");
    // Not reaped until `l` is dropped: the zombie launcher must count as dead.
    kill(Pid::from_raw(pid as i32), Signal::SIGKILL).unwrap();
    let killed_at = Instant::now();
    while !all.iter().all(|(p, _)| ended(*p)) && killed_at.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
    let took = killed_at.elapsed();
    let running: Vec<u32> = all.iter().map(|(p, _)| *p).filter(|p| !ended(*p)).collect();
    for p in &running {
        let _ = kill(Pid::from_raw(*p as i32), Signal::SIGKILL);
    }
    assert!(running.is_empty(), "{running:?} still running {took:?} after the launcher's SIGKILL");
    eprintln!("the children ended {took:?} after the launcher's SIGKILL");
    // The world was stopped, not left to finish the episode.
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["complete"], false);
    let o = Command::new(env!("CARGO_BIN_EXE_swarm")).arg("clean").output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
    drop(l);
}

/// One fault trial's draw: which agent dies how, at which step, under which policy.
#[derive(Debug, Clone, Copy)]
struct Trial {
    policy: &'static str,
    victim: u32,
    signal: nix::sys::signal::Signal,
    step: u64,
}

impl Trial {
    /// Trial `i` of the series seeded by `seed` (splitmix64: reproducible, no dependency).
    fn draw(seed: u64, i: u64) -> Trial {
        use nix::sys::signal::Signal;
        let mut z = seed.wrapping_add(i.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let mut next = || {
            z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            x ^ (x >> 31)
        };
        Trial {
            policy: ["abort", "continue"][(next() % 2) as usize],
            victim: (next() % 3) as u32,
            signal: [Signal::SIGKILL, Signal::SIGSTOP, Signal::SIGTERM][(next() % 3) as usize],
            step: 1 + next() % 15,
        }
    }

    /// The exit code the policy implies: an observer's loss is survivable only with "continue".
    fn expected_code(&self) -> i32 {
        if self.policy == "continue" && self.victim != 0 { 0 } else { 1 }
    }
}

/// Runs one trial; returns the launcher's exit code, or what went wrong.
fn fault_trial(d: &Path, i: u64, t: Trial) -> Result<i32, String> {
    let f = slow_case4(
        d,
        &format!("trial{i}"),
        &format!("\n[runtime]\nbarrier_timeout_ms = 1000\non_observer_failure = \"{}\"\n", t.policy),
    );
    let out = d.join(format!("trial{i}"));
    let l = Launcher::start_logging(&["run", f.to_str().unwrap()], &out, "info,swarm_runtime=debug");
    let pid = l.pid();
    wait_for_world_log(&out, &format!("controls gathered step={}\n", t.step));
    let all = children(pid);
    let victim = agent_pid(pid, t.victim);
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(victim as i32), t.signal).map_err(|e| e.to_string())?;
    let (code, err) = l.finish(Duration::from_secs(60));
    let code = code.ok_or("the launcher was killed by a signal")?;
    if code != t.expected_code() {
        return Err(format!("exit code {code}, expected {}: {err}", t.expected_code()));
    }
    if let Some((p, cmd)) = all.iter().find(|(p, _)| Path::new(&format!("/proc/{p}")).exists()) {
        return Err(format!("process {p} ({cmd}) left behind"));
    }
    if !leftovers(pid).is_empty() {
        return Err(format!("left in /dev/shm or /tmp: {:?}", leftovers(pid)));
    }
    let s: serde_json::Value = std::fs::read(out.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .ok_or("no readable summary.json")?;
    match s["complete"].as_bool() {
        Some(true) if !out.join("trajectory.csv").exists() => Err("complete without trajectory.csv".into()),
        Some(true) if code != 0 => Err("a failed run marked complete".into()),
        Some(false) if code == 0 => Err("a successful run marked incomplete".into()),
        Some(_) => Ok(code),
        None => Err(format!("summary.json without `complete`: {s}")),
    }
}

/// Kills a random agent (SIGKILL, SIGSTOP or SIGTERM) at a random step, under
/// a random policy, `SWARM_FAULT_TRIALS` times (default 20; seed
/// `SWARM_FAULT_SEED`, default 0), and prints the outcome table.
#[test]
fn fault_trials_end_with_the_policy_exit_code_and_leave_nothing_behind() {
    let trials: u64 = std::env::var("SWARM_FAULT_TRIALS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let seed: u64 = std::env::var("SWARM_FAULT_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0);
    let d = tmp("fault-trials");
    // (policy, victim kind, signal) -> (trials, passed, exit codes seen)
    type Row = (u32, u32, Vec<i32>);
    let mut table: std::collections::BTreeMap<(String, &str, String), Row> = Default::default();
    let mut failures = Vec::new();
    for i in 0..trials {
        let t = Trial::draw(seed, i);
        let r = fault_trial(&d, i, t);
        let kind = if t.victim == 0 { "main" } else { "observer" };
        let row = table.entry((t.policy.to_string(), kind, format!("{:?}", t.signal))).or_default();
        row.0 += 1;
        match r {
            Ok(code) => {
                row.1 += 1;
                if !row.2.contains(&code) {
                    row.2.push(code);
                }
            }
            Err(e) => failures.push(format!("trial {i} {t:?}: {e}")),
        }
        let _ = std::fs::remove_dir_all(d.join(format!("trial{i}")));
    }
    let mut md =
        String::from("| policy | victim | signal | trials | passed | exit codes |\n|---|---|---|---|---|---|\n");
    for ((policy, kind, signal), (n, ok, codes)) in &table {
        md += &format!("| {policy} | {kind} | {signal} | {n} | {ok} | {codes:?} |\n");
    }
    eprintln!("fault trials (seed {seed}):\n{md}");
    assert!(failures.is_empty(), "{} of {trials} trials failed:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn a_128_robot_swarm_runs_in_both_modes_byte_identical_leaving_nothing_behind() {
    let d = tmp("swarm128");
    let (mp, ip) = (d.join("mp"), d.join("ip"));
    // Few particles and steps: the point is the capacity (129 processes, every service at full size).
    let args = ["run", "configs/swarm128.toml", "--set", "max_steps=4", "--set", "filter.particles=200"];
    let l = Launcher::start(&args, &mp);
    let pid = l.pid();
    let (code, err) = l.finish(Duration::from_secs(180));
    assert_eq!(code, Some(0), "{err}");
    assert!(leftovers(pid).is_empty(), "{:?}", leftovers(pid));
    assert!(children(pid).is_empty(), "{:?}", children(pid));
    let mut in_process = args.to_vec();
    in_process.push("--in-process");
    let (code, err) = Launcher::start(&in_process, &ip).finish(Duration::from_secs(180));
    assert_eq!(code, Some(0), "{err}");
    let a = std::fs::read(mp.join("trajectory.csv")).unwrap();
    assert!(a == std::fs::read(ip.join("trajectory.csv")).unwrap(), "multi-process trajectory differs");
    assert_eq!(String::from_utf8_lossy(&a).lines().filter(|l| l.starts_with("0,")).count(), 1 + 128);
    let (sa, sb) = (summary(&mp), summary(&ip));
    assert_eq!(strip_timing(sa.clone()), strip_timing(sb));
    assert_eq!(sa["comm"]["links"].as_array().unwrap().len(), 128 * 127, "every link reported once");
}
