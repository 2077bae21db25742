//! A run over Zenoh against an attacker who can reach the world's endpoint and knows the
//! run's key (part of every key expression, no secret) but no robot's secret: forged,
//! altered and replayed controls for robot 0, junk on every key the world and the robots
//! read, a squatted join, a join that fishes for the world's revision, and, with `--auth`,
//! a session without the run's credentials. The attacker is `tests/attack/zenoh_attacker.py`,
//! built only on the official Python binding (eclipse-zenoh 1.10.2, the Zenoh the project
//! uses). Every attacked run must complete and give the `trajectory.csv` of the same
//! scenario in one process; rejected messages are counted in `summary.json`.
//!
//! Needs python3 with venv and pip, and once the network (or a wheel pip can find) to
//! install eclipse-zenoh into a venv under the target directory, reused afterwards. Without
//! them each test prints `skipped: ...` and passes, unless `SWARM_REQUIRE_ATTACKER=1`.
//! `SWARM_ATTACKER_PYTHON=/path/to/python` uses an interpreter that already has it.

mod support;

use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};
use support::{swarm, wait_output};

/// The binding's version: the Zenoh of Cargo.lock.
const ZENOH_PY: &str = "1.10.2";
const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/attack/zenoh_attacker.py");
/// Case 4, short: 40 steps (the goal is not reached by then), long enough for every attack
/// to land (they aim at steps 5 to 15); with joint planning, so that the observers read
/// each other's plans and junk on plan/K has a reader.
const SETS: &[&str] = &["max_steps=40", "planner.coordination=\"joint\""];
/// How long an attacked run may take, and the attacker to say what it did.
const RUN_LIMIT: Duration = Duration::from_secs(120);
const ATTACKER_LIMIT: Duration = Duration::from_secs(60);
/// The user every session of a run with `--auth` gives (`swarm_runtime::zenoh_link::AUTH_USER`;
/// written out so this file also builds against a tree without `--auth`); the key is the password.
const AUTH_USER: &str = "swarm";

/// One test at a time: the machine may have two cores, and the attacks that race the run
/// (a copy published a few steps ahead) should not also race the other tests.
fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("zenoh-security").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The attacker's Python, or why there is none.
macro_rules! python_or_skip {
    () => {
        match attacker_python() {
            Ok(p) => p,
            Err(why) => {
                assert!(
                    std::env::var_os("SWARM_REQUIRE_ATTACKER").is_none(),
                    "SWARM_REQUIRE_ATTACKER is set, but {why}"
                );
                eprintln!("skipped: {why}");
                return;
            }
        }
    };
}

fn has_zenoh(py: &Path) -> bool {
    let check = format!("import importlib.metadata as m, zenoh; assert m.version('eclipse-zenoh') == '{ZENOH_PY}'");
    Command::new(py)
        .args(["-c", &check])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// A Python with eclipse-zenoh: `SWARM_ATTACKER_PYTHON`, or a venv under the target
/// directory (made once, reused while it has the right version).
fn attacker_python() -> Result<&'static Path, &'static str> {
    static PY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match PY.get_or_init(find_python) {
        Ok(p) => Ok(p.as_path()),
        Err(e) => Err(e.as_str()),
    }
}

fn find_python() -> Result<PathBuf, String> {
    support::python_with(
        "SWARM_ATTACKER_PYTHON",
        "zenoh-attacker-venv",
        &format!("eclipse-zenoh=={ZENOH_PY}"),
        has_zenoh,
    )
}

/// The same scenario in one process: what every attacked run must give.
fn reference() -> &'static [u8] {
    static REF: OnceLock<Vec<u8>> = OnceLock::new();
    REF.get_or_init(|| {
        let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("zenoh-security").join("in-process");
        let mut args = vec!["run", "configs/case4.toml", "--in-process"];
        for &s in SETS {
            args.extend(["--set", s]);
        }
        let o = support::run(&args, &out);
        assert!(o.status.success(), "the run in one process failed: {}", String::from_utf8_lossy(&o.stderr));
        std::fs::read(out.join("trajectory.csv")).unwrap()
    })
}

/// The total count of messages rejected on `key` (e.g. `control/0`), whatever the reasons.
fn rejected(summary: &Value, key: &str) -> u64 {
    summary["rejected_messages"][key].as_object().map_or(0, |reasons| reasons.values().filter_map(Value::as_u64).sum())
}

/// A hand-started run over Zenoh on loopback: the world, and the robots as they are
/// started. Every process is killed and reaped on drop; their output goes to files in
/// the run's directory (`world.stderr`, `agent-K.stderr`, ...), so no pipe fills up.
struct Run {
    d: PathBuf,
    port: u16,
    key: String,
    /// Given to the world and to every robot (`--auth`).
    extra: Vec<String>,
    world: Option<Child>,
    agents: Vec<(u32, Child)>,
}

impl Run {
    fn start(name: &str, extra: &[&str]) -> Run {
        let d = dir(name);
        let port = swarm::runners::net::free_port().unwrap();
        let key = format!("sec-{name}");
        let mut c = swarm();
        c.args(["world", "configs/case4.toml", "--transport", "zenoh", "--listen", &format!("tcp/127.0.0.1:{port}")])
            .args(["--key", &key])
            .args(extra)
            .arg("--out")
            .arg(d.join("run"));
        for &s in SETS {
            c.args(["--set", s]);
        }
        let world = Some(logged(c, &d, "world"));
        Run { d, port, key, extra: extra.iter().map(|s| s.to_string()).collect(), world, agents: Vec::new() }
    }

    fn locator(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.port)
    }

    fn agent(&mut self, id: u32) {
        let mut c = swarm();
        c.args(["agent", "--id", &id.to_string(), "--transport", "zenoh", "--connect", &self.locator()])
            .args(["--key", &self.key])
            .args(&self.extra);
        self.agents.push((id, logged(c, &self.d, &format!("agent-{id}"))));
    }

    /// What a process said (its stdout and stderr files).
    fn said(&self, name: &str) -> String {
        let read = |ext: &str| std::fs::read_to_string(self.d.join(format!("{name}.{ext}"))).unwrap_or_default();
        format!("{}{}", read("stdout"), read("stderr"))
    }

    /// Waits for the world and every robot: each must exit 0, and the trajectory must be the
    /// one of the same scenario in one process. Returns the run's summary.
    fn finish(&mut self, what: &str) -> Value {
        let world = self.world.take().expect("the world was waited for already");
        let out = wait_output(world, RUN_LIMIT);
        assert!(out.status.success(), "{what}: the world failed ({}):\n{}", out.status, self.said("world"));
        while !self.agents.is_empty() {
            let (id, a) = self.agents.remove(0);
            let o = wait_output(a, Duration::from_secs(30));
            let name = format!("agent-{id}");
            assert!(o.status.success(), "{what}: robot {id} failed ({}):\n{}", o.status, self.said(&name));
        }
        let ours = std::fs::read(self.d.join("run/trajectory.csv")).unwrap();
        assert!(
            ours == reference(),
            "{what}: trajectory.csv differs from the same scenario in one process (the attack changed the run; {})",
            self.d.join("run").display()
        );
        support::summary(&self.d.join("run"))
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        for c in self.world.iter_mut().chain(self.agents.iter_mut().map(|(_, c)| c)) {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn logged(mut c: Command, d: &Path, name: &str) -> Child {
    let file = |ext: &str| std::fs::File::create(d.join(format!("{name}.{ext}"))).unwrap();
    c.stdin(Stdio::null()).stdout(file("stdout")).stderr(file("stderr")).spawn().unwrap()
}

/// The attacker script, running: its stdout is JSON lines, read as they come; its stderr
/// goes to `NAME.stderr`. Killed and reaped on drop.
struct Attacker {
    child: Child,
    lines: Receiver<String>,
    said: Vec<String>,
    stderr: PathBuf,
}

impl Attacker {
    fn start(py: &Path, d: &Path, name: &str, args: &[&str]) -> Attacker {
        let stderr = d.join(format!("{name}.stderr"));
        let mut child = Command::new(py)
            .arg("-u")
            .arg(SCRIPT)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Attacker { child, lines, said: Vec::new(), stderr }
    }

    /// The next line `{"event": EVENT, ...}`, within `limit`.
    fn event(&mut self, event: &str, limit: Duration) -> Value {
        let deadline = Instant::now() + limit;
        loop {
            match self.lines.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) => {
                    self.said.push(line.clone());
                    if let Ok(v) = serde_json::from_str::<Value>(&line)
                        && v["event"] == event
                    {
                        return v;
                    }
                }
                Err(e) => panic!(
                    "the attacker printed no {event:?} line ({e:?} after {:?}); it printed {:?}; its stderr:\n{}",
                    limit,
                    self.said,
                    std::fs::read_to_string(&self.stderr).unwrap_or_default()
                ),
            }
        }
    }
}

impl Drop for Attacker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Robot 0's controls, forged by `mode` (`fresh`, `copy`, `replay`, with the attacker's
/// `args`), must change nothing and be counted as rejected on `control/0`.
fn forge(mode: &str, args: &[&str]) {
    let py = python_or_skip!();
    let _one = serial();
    let mut run = Run::start(&format!("forge-{mode}"), &[]);
    let (loc, key) = (run.locator(), run.key.clone());
    let base = ["forge-control", "--mode", mode, "--connect", &loc, "--key", &key];
    let mut attacker = Attacker::start(py, &run.d, "attacker", &[&base[..], args].concat());
    attacker.event("ready", ATTACKER_LIMIT);
    let what = format!("forge-control --mode {mode}");
    let result = if mode == "fresh" {
        // Robot 0 joins alone; the attacker forges its controls once it said hello, so
        // they are in before the run can start (today the first control of a step wins).
        run.agent(0);
        let r = attacker.event("result", ATTACKER_LIMIT);
        run.agent(1);
        run.agent(2);
        r
    } else {
        // It copies (or replays) what robot 0 sends once the run is going.
        for id in 0..3 {
            run.agent(id);
        }
        attacker.event("result", ATTACKER_LIMIT)
    };
    assert!(result["sent"].as_u64().unwrap_or(0) > 0, "{what}: the attacker sent nothing: {result}");
    eprintln!("{what}: {result}");
    let summary = run.finish(&what);
    let n = rejected(&summary, "control/0");
    assert!(
        n > 0,
        "{what}: {} forged controls on control/0, none counted as rejected (rejected_messages: {})",
        result["sent"],
        summary["rejected_messages"]
    );
}

#[test]
fn controls_forged_from_scratch_for_robot_0_change_nothing_and_are_counted() {
    // Steps 5..9, zero accelerations, in the message layout of today (no counter, no tag).
    forge("fresh", &["--first", "5", "--count", "5"]);
}

#[test]
fn a_copy_of_a_real_control_with_another_step_and_zero_accelerations_changes_nothing_and_is_counted() {
    // The first control of a step robot 0 sends, every byte kept (trailing ones too) but the
    // step (6..15 steps later: ahead of the run) and the accelerations (zero).
    forge("copy", &["--ahead", "6", "--count", "10"]);
}

#[test]
fn real_controls_replayed_verbatim_a_few_steps_later_change_nothing_and_are_counted() {
    // Robot 0's controls of its first 5 steps, sent again once it is 4 steps further.
    forge("replay", &["--count", "5", "--ahead", "4"]);
}

#[test]
fn junk_on_every_key_the_world_and_the_robots_read_is_survived_and_counted() {
    let py = python_or_skip!();
    let _one = serial();
    let mut run = Run::start("junk", &[]);
    let (loc, key) = (run.locator(), run.key.clone());
    let mut attacker = Attacker::start(py, &run.d, "attacker", &["junk", "--connect", &loc, "--key", &key]);
    attacker.event("ready", ATTACKER_LIMIT);
    for id in 0..3 {
        run.agent(id);
    }
    // Once robot 0 sent its first control: junk (empty, short, random, control-sized, long)
    // on meas/1, plan/1, input/0 and control/0, and report queries on report/0 with junk.
    let result = attacker.event("result", ATTACKER_LIMIT);
    for k in ["meas/1", "plan/1", "input/0", "control/0", "report/0"] {
        assert!(result["sent"][k].as_u64().unwrap_or(0) > 0, "the attacker sent no junk on {k}: {result}");
    }
    eprintln!("junk: {result}");
    let summary = run.finish("junk on meas/1, plan/1, input/0, control/0 and report/0");
    // Counted where it was read: by the world, and on input/0 by robot 0 (in its report).
    for k in ["meas/1", "plan/1", "input/0", "control/0", "report/0"] {
        assert!(
            rejected(&summary, k) > 0,
            "junk on {k} was not counted as rejected (rejected_messages: {})",
            summary["rejected_messages"]
        );
    }
    eprintln!("rejected_messages: {}", summary["rejected_messages"]);
}

#[test]
fn a_join_with_a_captured_payload_and_no_robot_behind_it_holds_the_id_only_for_a_grace_period() {
    let py = python_or_skip!();
    let _one = serial();
    let mut run = Run::start("squat", &[]);
    let (loc, key) = (run.locator(), run.key.clone());
    // A bystander's queryable on join/* captures a real robot's join payload (version,
    // revision); with it the attacker joins as robot 2 and keeps its session open 12 s,
    // without a liveliness token or a hello.
    let args = ["squat", "--id", "2", "--hold", "12", "--connect", &loc, "--key", &key];
    let mut attacker = Attacker::start(py, &run.d, "attacker", &args);
    attacker.event("ready", ATTACKER_LIMIT);
    run.agent(0);
    run.agent(1);
    let result = attacker.event("result", ATTACKER_LIMIT);
    let squatted = Instant::now();
    eprintln!("squat: {result}");
    assert!(result["captured"]["version"].is_string(), "no join payload captured: {result}");
    assert_eq!(
        result["reply"]["ok"], true,
        "the world did not accept the squatter's join, so this run shows nothing about the grace period: {result}"
    );
    // The real robot 2, at once (within the grace period of 5 s): refused with a retryable
    // answer, it asks again and joins once the grace period is over.
    run.agent(2);
    assert!(
        squatted.elapsed() < Duration::from_secs(4),
        "robot 2 started only {:?} after the squat",
        squatted.elapsed()
    );
    run.finish("robot 2's id squatted by a join without a robot");
}

#[test]
fn a_join_with_another_version_is_refused_without_the_worlds_revision() {
    let py = python_or_skip!();
    let _one = serial();
    let mut run = Run::start("wrong-version", &[]);
    let (loc, key) = (run.locator(), run.key.clone());
    // The attacker learns the real revision as a bystander can (robot 0's join payload),
    // then asks to join as robot 1 with version 0.0.0 and revision "x".
    let args = ["wrong-version", "--capture", "--id", "1", "--connect", &loc, "--key", &key];
    let mut attacker = Attacker::start(py, &run.d, "attacker", &args);
    attacker.event("ready", ATTACKER_LIMIT);
    run.agent(0);
    let result = attacker.event("result", ATTACKER_LIMIT);
    eprintln!("wrong-version: {result}");
    assert_eq!(result["reply"]["ok"], false, "a join with version 0.0.0 was not refused: {result}");
    let reply = result["reply"]["payload"].as_str().unwrap_or_default().to_string();
    let mut revisions: Vec<String> = vec![swarm::runners::net::program().revision];
    if let Some(r) = result["captured"]["revision"].as_str() {
        revisions.push(r.to_string());
    }
    revisions.dedup();
    for rev in revisions.iter().filter(|r| r.len() >= 7 && r.as_str() != "unknown") {
        assert!(!reply.contains(rev.as_str()), "the refusal tells a stranger the world's revision {rev}: {reply:?}");
        assert!(!reply.contains(&rev[..7]), "the refusal tells a stranger the world's revision {rev}: {reply:?}");
    }
    if revisions.iter().all(|r| r.len() < 7 || r == "unknown") {
        eprintln!("note: no source revision in this build ({revisions:?}): only the refusal was checked");
    }
    // The refusal did not disturb the run.
    run.agent(1);
    run.agent(2);
    run.finish("a join with another version");
}

#[test]
fn with_auth_a_client_without_the_runs_credentials_cannot_open_a_session() {
    let py = python_or_skip!();
    let _one = serial();
    let mut run = Run::start("auth", &["--auth"]);
    let (loc, key) = (run.locator(), run.key.clone());
    // The world listens (the attacker first opens a TCP connection to the port), but a Zenoh
    // session needs the run's user and password: none, or a wrong password, cannot open one.
    let wrong = ["--user", AUTH_USER, "--password", "not-the-key"];
    for (name, creds) in [("no-credentials", &[][..]), ("wrong-password", &wrong[..])] {
        let args = [&["no-auth", "--connect", &loc, "--key", &key][..], creds].concat();
        let mut attacker = Attacker::start(py, &run.d, &format!("attacker-{name}"), &args);
        let result = attacker.event("result", ATTACKER_LIMIT);
        eprintln!("no-auth ({name}): {result}");
        assert_eq!(result["reachable"], true, "the world does not listen on {loc} (did it start?): {result}");
        assert_eq!(result["opened"], false, "{name}: a Zenoh session opened to a world run with --auth: {result}");
    }
    // The same client with the run's credentials opens one: the refusals above were the
    // authentication's, not a client configuration that could never connect.
    let args = ["no-auth", "--connect", &loc, "--key", &key, "--user", AUTH_USER, "--password", &key];
    let result = Attacker::start(py, &run.d, "attacker-right-password", &args).event("result", ATTACKER_LIMIT);
    eprintln!("no-auth (right password): {result}");
    assert_eq!(
        result["opened"], true,
        "with user {AUTH_USER:?} and the key as password the attacker's client could not open a session, so its \
         refusals above prove nothing (another user name? a wrong client configuration?): {result}"
    );
    for id in 0..3 {
        run.agent(id);
    }
    run.finish("a run with --auth");
    // `swarm run --transport zenoh --auth` too.
    let mut args = vec!["run", "configs/case4.toml", "--transport", "zenoh", "--auth"];
    for &s in SETS {
        args.extend(["--set", s]);
    }
    let out = run.d.join("local");
    let o = support::run(&args, &out);
    assert!(o.status.success(), "swarm run --transport zenoh --auth: {}", String::from_utf8_lossy(&o.stderr));
    assert!(
        std::fs::read(out.join("trajectory.csv")).unwrap() == reference(),
        "swarm run --auth differs from one process"
    );
}
