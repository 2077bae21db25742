//! A robot of another program: the Python client in `python/` (which uses
//! nothing of this code, only `docs/protocol.md`) joins a Zenoh run as an
//! external observer (`swarm run --external-robots`). Running the same policy
//! as a built-in twin (`planner.kind`), the run is byte-identical to the twin's:
//! the protocol's conformance test.
//!
//! Each test makes (once) a venv under the target directory and installs
//! `./python` into it with pip, which fetches eclipse-zenoh from PyPI. Where
//! that cannot be done each test prints `skipped: ...` and passes, unless
//! `SWARM_REQUIRE_PYTHON=1` (CI sets it). `SWARM_ROBOT_PYTHON=/path/to/python`
//! uses an interpreter that already has the client.

mod support;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::Duration;
use support::{Procs, files, quiet, strip_timing, summary, tail, wait_output};
use swarm_common::math::hypot;

/// How long a run with a Python robot may take (case 4 takes a few seconds).
const LIMIT: Duration = Duration::from_secs(180);

/// One run at a time: each is four processes on a machine that may have two cores.
fn serial() -> MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

fn package() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python")
}

fn has_client(py: &Path) -> bool {
    Command::new(py)
        .args(["-c", "import swarm_robot, zenoh"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// A Python with the client: `SWARM_ROBOT_PYTHON`, or a venv under the target
/// directory with `pip install ./python`, the client installed again from this
/// tree once per test run (the venv outlives edits of `python/`).
fn robot_python() -> Result<&'static Path, &'static str> {
    static PY: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let found = PY.get_or_init(|| {
        let pkg = package();
        let py = support::python_with("SWARM_ROBOT_PYTHON", "robot-venv", &pkg.display().to_string(), has_client)?;
        if std::env::var_os("SWARM_ROBOT_PYTHON").is_none() {
            let pip =
                ["-m", "pip", "install", "--disable-pip-version-check", "--quiet", "--no-deps", "--force-reinstall"];
            let o =
                quiet(Command::new(&py).args(pip).arg(&pkg), Duration::from_secs(300)).map_err(|e| e.to_string())?;
            if !o.status.success() {
                return Err(format!("pip install ./python failed: {}", tail(&o)));
            }
        }
        Ok(py)
    });
    match found {
        Ok(p) => Ok(p.as_path()),
        Err(e) => Err(e.as_str()),
    }
}

macro_rules! python_or_skip {
    () => {
        match robot_python() {
            Ok(p) => p,
            Err(why) => {
                assert!(std::env::var_os("SWARM_REQUIRE_PYTHON").is_none(), "SWARM_REQUIRE_PYTHON is set, but {why}");
                eprintln!("skipped: {why}");
                return;
            }
        }
    };
}

fn dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("python-robot").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sets(overrides: &[&str]) -> Vec<String> {
    overrides.iter().flat_map(|s| ["--set".to_string(), s.to_string()]).collect()
}

/// An example of the Python package.
fn example(name: &str) -> PathBuf {
    package().join("examples").join(name)
}

/// Case 4 with `overrides` (and `swarm run`'s `flags`), robot 2 the Python `script`, written
/// to `out`. Returns the Python robot's output.
fn run_with_python(py: &Path, script: &Path, flags: &[&str], overrides: &[&str], out: &Path) -> std::process::Output {
    let mut procs = Procs(Vec::new());
    let mut world = support::swarm()
        .args(["run", "--transport", "zenoh", "--external-robots", "2"])
        .args(flags)
        .args(sets(overrides))
        .arg("--out")
        .arg(out)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The line that says how to start robot 2, read on a thread: a hard timeout on the wait.
    let stdout = world.stdout.take().unwrap();
    procs.0.push(world);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut lines = BufReader::new(stdout).lines();
        for line in lines.by_ref().map_while(Result::ok) {
            if let Some(args) = line.strip_prefix("external robot 2: ") {
                let _ = tx.send(args.to_string());
                break;
            }
        }
        // Keep reading: the run's summary line must not block on a full pipe.
        for _ in lines {}
    });
    let args = rx.recv_timeout(Duration::from_secs(60)).expect("swarm run printed no line for external robot 2");
    assert!(args.starts_with("--id 2 --connect tcp/127.0.0.1:") && args.contains(" --key "), "{args}");
    let robot = Command::new(py)
        .arg(script)
        .args(args.split(' '))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let robot = wait_output(robot, LIMIT);
    let world = procs.0.pop().unwrap();
    let world = wait_output(world, LIMIT);
    assert!(world.status.success(), "the world failed: {} / robot: {}", tail(&world), tail(&robot));
    assert!(robot.status.success(), "the Python robot failed: {}", tail(&robot));
    robot
}

/// The same scenario with the built-in twin, in one process.
fn run_twin(overrides: &[&str], out: &Path) {
    let o = support::run(
        &[&["run", "--in-process"][..], &sets(overrides).iter().map(String::as_str).collect::<Vec<_>>()].concat(),
        out,
    );
    assert!(o.status.success(), "{}", tail(&o));
}

/// Every output of the run with the Python robot is the twin's, byte for byte (the
/// summary but for its timings).
fn assert_same_run(twin: &Path, python: &Path) {
    let skip = ["provenance.json", "summary.json"];
    let (a, b) = (files(twin, &skip), files(python, &skip));
    assert_eq!(a.iter().map(|f| &f.0).collect::<Vec<_>>(), b.iter().map(|f| &f.0).collect::<Vec<_>>());
    for ((name, x), (_, y)) in a.iter().zip(&b) {
        assert!(x == y, "{} differs between the built-in twin and the Python robot", name.display());
    }
    assert_eq!(strip_timing(summary(twin)), strip_timing(summary(python)));
}

#[test]
fn a_python_hold_still_observer_gives_its_built_in_twins_run_byte_for_byte() {
    let py = python_or_skip!();
    let _one = serial();
    let d = dir("hold");
    let overrides = ["observers.1.planner=hold"];
    run_twin(&overrides, &d.join("twin"));
    run_with_python(py, &example("hold.py"), &[], &overrides, &d.join("python"));
    assert_same_run(&d.join("twin"), &d.join("python"));
    // The twin is not the paper's observer: robot 2 is the policy's, not an MI planner's.
    let mi = d.join("mi");
    run_twin(&[], &mi);
    let traj = |p: &Path| std::fs::read_to_string(p.join("trajectory.csv")).unwrap();
    let robot2 =
        |t: &str| t.lines().filter(|l| l.split(',').nth(2) == Some("robot2")).map(String::from).collect::<Vec<_>>();
    assert_ne!(robot2(&traj(&mi)), robot2(&traj(&d.join("twin"))));
}

#[test]
fn a_python_constant_heading_observer_over_faulty_links_gives_its_twins_run() {
    let py = python_or_skip!();
    let _one = serial();
    let d = dir("constant-heading");
    // Losses, delays, jitter and copies on every link: the world applies robot 2's for it.
    let overrides = [
        "observers.1.planner=constant_heading",
        "observers.1.cruise_velocity=[0,-3]",
        "comm.drop_probability=0.2",
        "comm.delay_steps=1",
        "comm.jitter=uniform",
        "comm.jitter_steps=2",
        "comm.duplicate_probability=0.1",
    ];
    run_twin(&overrides, &d.join("twin"));
    run_with_python(py, &example("constant_heading.py"), &[], &overrides, &d.join("python"));
    assert_same_run(&d.join("twin"), &d.join("python"));
    let s = summary(&d.join("python"));
    let into_2: Vec<&serde_json::Value> =
        s["comm"]["links"].as_array().unwrap().iter().filter(|l| l["to"] == 2).collect();
    assert!(into_2.iter().any(|l| l["dropped"].as_u64() > Some(0)), "robot 2's links lost nothing: {into_2:?}");
}

#[test]
fn the_greedy_example_observer_completes_a_run_and_reports_its_own_estimate() {
    let py = python_or_skip!();
    let _one = serial();
    let d = dir("greedy");
    run_with_python(py, &example("greedy.py"), &[], &["output.replay=true"], &d.join("python"));
    // The world kept the plans it published for the replay page (an external robot reports none).
    let plans = std::fs::read_to_string(d.join("python").join("plans.csv")).unwrap();
    let rows = plans.lines().filter(|l| l.split(',').nth(1) == Some("2")).count();
    assert!(rows >= 10 * 40, "{rows} plan rows of robot 2");
    let traj = std::fs::read_to_string(d.join("python").join("trajectory.csv")).unwrap();
    let rows: Vec<Vec<&str>> =
        traj.lines().map(|l| l.split(',').collect::<Vec<_>>()).filter(|r| r[2] == "robot2").collect();
    assert!(rows.len() > 10, "{} rows of robot 2", rows.len());
    let at = |r: &[&str]| (r[3].parse::<f64>().unwrap(), r[4].parse::<f64>().unwrap());
    let ((x0, y0), (x1, y1)) = (at(&rows[0]), at(rows.last().unwrap()));
    assert!(hypot(x1 - x0, y1 - y0) > 5.0, "robot 2 did not move: {x0},{y0} -> {x1},{y1}");
    // Its estimate of the obstacle (the last reading it got) is near the truth.
    let last = rows.iter().rev().find(|r| !r[9].is_empty()).expect("a step with robot 2's control");
    let truth = traj.lines().map(|l| l.split(',').collect::<Vec<_>>()).find(|r| r[2] == "obstacle" && r[0] == last[0]);
    let real = at(&truth.expect("the obstacle at that step"));
    let est = (last[9].parse::<f64>().unwrap(), last[10].parse::<f64>().unwrap());
    assert!(hypot(est.0 - real.0, est.1 - real.1) < 10.0, "estimate {est:?}, obstacle at {real:?}");
}

#[test]
fn a_client_of_another_protocol_or_for_a_built_in_id_is_refused_by_name() {
    let py = python_or_skip!();
    let _one = serial();
    let d = dir("refused");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let locator = format!("tcp/127.0.0.1:{port}");
    let world = support::swarm()
        .args(["world", "--transport", "zenoh", "--listen", &locator, "--key", "py-refusals", "--external-robots", "2"])
        .arg("--out")
        .arg(d.join("run"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _world = Procs(vec![world]);
    let client = |id: &str, protocol: &str| {
        let code = format!(
            "import sys, swarm_robot.client as c; c.PROTOCOL = {protocol}; sys.exit(c.main(lambda o: (0.0, 0.0), sys.argv[1:]))"
        );
        let mut cmd = Command::new(py);
        cmd.args(["-c", &code, "--id", id, "--connect", &locator, "--key", "py-refusals"]);
        quiet(&mut cmd, Duration::from_secs(90)).unwrap()
    };
    let built_in = client("1", "1");
    assert_eq!(built_in.status.code(), Some(2), "{}", tail(&built_in));
    let why = String::from_utf8_lossy(&built_in.stderr);
    assert!(why.contains("built-in robot") && why.contains("external robots 2"), "{why}");
    let other = client("2", "9");
    assert_eq!(other.status.code(), Some(2), "{}", tail(&other));
    let why = String::from_utf8_lossy(&other.stderr);
    assert!(why.contains("protocol 9") && why.contains("protocol 1"), "{why}");
}

#[test]
fn a_python_observer_on_another_host_completes_a_run_with_the_world() {
    let py = python_or_skip!();
    let _one = serial();
    let Some(hosts) = support::TwoHosts::new() else {
        assert!(std::env::var_os("SWARM_REQUIRE_NETNS").is_none(), "SWARM_REQUIRE_NETNS is set but no namespaces");
        eprintln!("SKIPPED: network namespaces cannot be made here (needs ip and CAP_NET_ADMIN)");
        return;
    };
    let d = dir("netns");
    let overrides = ["observers.1.planner=hold", "comm.drop_probability=0.2"];
    let mut world = hosts.swarm(0);
    world.args(["world", "--transport", "zenoh", "--listen", "tcp/10.77.0.1:7447", "--key", "py-netns"]);
    world.args(["--external-robots", "2"]).args(sets(&overrides)).arg("--out").arg(d.join("run"));
    let world = world.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let connect = ["--connect", "tcp/10.77.0.1:7447", "--key", "py-netns"];
    let robots = Procs(
        (0..2)
            .map(|id| {
                let mut c = hosts.swarm(1);
                c.args(["agent", "--id", &id.to_string(), "--transport", "zenoh"]).args(connect);
                c.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap()
            })
            .collect(),
    );
    let mut python = hosts.exec(1, py);
    python.arg(example("hold.py")).args(["--id", "2"]).args(connect);
    finish_like_the_twin(world, &mut python, robots, &overrides, &d, "across hosts");
}

/// Starts the Python robot `python`, waits for it, the `world` (writing `d/run`) and the
/// built-in `robots`, and checks the run's trajectory is the built-in twin's (`how` it ran).
fn finish_like_the_twin(
    world: std::process::Child,
    python: &mut Command,
    mut robots: Procs,
    overrides: &[&str],
    d: &Path,
    how: &str,
) {
    let python = python.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let world = wait_output(world, LIMIT);
    let python = wait_output(python, LIMIT);
    assert!(world.status.success(), "the world failed: {} / robot: {}", tail(&world), tail(&python));
    assert!(python.status.success(), "the Python robot failed: {}", tail(&python));
    for r in robots.0.drain(..) {
        assert!(wait_output(r, LIMIT).status.success());
    }
    run_twin(overrides, &d.join("twin"));
    let traj = |p: &str| std::fs::read(d.join(p).join("trajectory.csv")).unwrap();
    assert!(traj("run") == traj("twin"), "the run {how} differs from the built-in twin's");
}

/// The robots' deadline misses of a wall-clock run: (robot, steps), every robot.
fn misses(dir: &Path) -> Vec<(u64, Vec<u64>)> {
    let s = summary(dir);
    let list = s["deadline_misses"].as_array().unwrap_or_else(|| panic!("no deadline_misses in {s}"));
    list.iter()
        .map(|m| {
            let steps: Vec<u64> = m["steps"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
            assert_eq!(m["misses"].as_u64(), Some(steps.len() as u64));
            (m["robot"].as_u64().unwrap(), steps)
        })
        .collect()
}

#[test]
fn by_the_wall_clock_case_4_meets_every_deadline_and_gives_the_lockstep_trajectory() {
    let _one = serial();
    let d = dir("wall");
    let o = support::run(&["run", "--transport", "zenoh", "--set", "runtime.clock=wall"], &d.join("wall"));
    assert!(o.status.success(), "{}", tail(&o));
    run_twin(&[], &d.join("lockstep"));
    assert_eq!(misses(&d.join("wall")), vec![(0, vec![]), (1, vec![]), (2, vec![])]);
    let traj = |p: &str| std::fs::read(d.join(p).join("trajectory.csv")).unwrap();
    assert!(traj("wall") == traj("lockstep"), "a wall-clock run that met every deadline differs from lockstep");
    // It took the episode's time: 45 steps of 0.1 s.
    let wall = summary(&d.join("wall"))["wall_s"].as_f64().unwrap();
    assert!(wall >= 4.4, "a wall-clock run of 45 steps of 0.1 s took {wall} s");
    // One process and iceoryx2 run only in lockstep, and say so.
    let o = support::run(&["run", "--in-process", "--set", "runtime.clock=wall"], &d.join("refused"));
    assert_eq!(o.status.code(), Some(2), "{}", tail(&o));
    assert!(String::from_utf8_lossy(&o.stderr).contains("runtime.clock = \"wall\""), "{}", tail(&o));
}

#[test]
fn a_python_robot_that_sleeps_past_its_deadline_misses_exactly_those_steps() {
    let py = python_or_skip!();
    let _one = serial();
    let d = dir("sleepy");
    // The hold policy, sleeping 1.3 steps at the chosen steps (its control then arrives
    // during the next step; it catches up at once, the next input waiting for it).
    let script = d.join("sleepy_hold.py");
    std::fs::write(
        &script,
        "import sys, time\nfrom swarm_robot import main\n\
         SLEEP = {5, 17, 30}\n\
         def step(obs):\n    if obs.step in SLEEP:\n        time.sleep(1.3 * obs.dt)\n    \
         return (-obs.velocity[0] / obs.dt, -obs.velocity[1] / obs.dt)\n\
         raise SystemExit(main(step))\n",
    )
    .unwrap();
    let wall = ["--set", "runtime.clock=wall"];
    run_with_python(py, &script, &wall, &["observers.1.planner=hold"], &d.join("run"));
    assert_eq!(misses(&d.join("run")), vec![(0, vec![]), (1, vec![]), (2, vec![5, 17, 30])]);
}

#[test]
fn a_python_observer_joins_over_quic_trusting_the_worlds_authority() {
    let py = python_or_skip!();
    let _one = serial();
    let d = dir("quic");
    let [ca, cert, key] = support::certificates(&d, "world");
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let locator = format!("quic/localhost:{port}");
    let overrides = ["observers.1.planner=hold"];
    let world = support::swarm()
        .args(["world", "--transport", "zenoh", "--listen", &locator, "--key", "py-tls", "--external-robots", "2"])
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .args(sets(&overrides))
        .arg("--out")
        .arg(d.join("run"))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let connect = ["--connect", &locator, "--key", "py-tls"];
    let robots = Procs(
        (0..2)
            .map(|id| {
                let mut c = support::swarm();
                c.args(["agent", "--id", &id.to_string(), "--transport", "zenoh"])
                    .args(connect)
                    .arg("--tls-ca")
                    .arg(&ca);
                c.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap()
            })
            .collect(),
    );
    // Without the authority a quic/ endpoint is refused before anything is sent.
    let mut bare = Command::new(py);
    bare.arg(example("hold.py")).args(["--id", "2"]).args(connect);
    let bare = quiet(&mut bare, Duration::from_secs(60)).unwrap();
    assert_eq!(bare.status.code(), Some(2), "{}", tail(&bare));
    assert!(String::from_utf8_lossy(&bare.stderr).contains("--tls-ca"), "{}", tail(&bare));
    let mut python = Command::new(py);
    python.arg(example("hold.py")).args(["--id", "2"]).args(connect).arg("--tls-ca").arg(&ca);
    finish_like_the_twin(world, &mut python, robots, &overrides, &d, "over QUIC");
}

/// Decodes each `name hex` line on stdin with the reference decoder and prints what it read
/// (floats as their bits), then encodes a control, a plan and the readings it read back.
const WIRE_CHECK: &str = r#"
import json, struct, sys
from swarm_robot import wire
bits = lambda x: struct.unpack("<Q", struct.pack("<d", x))[0]
def readings(r):
    return [r.step, r.sender, r.kind, [bits(x) for x in r.sensor_position],
            [[s.obstacle, bits(s.value[0]), bits(s.value[1])] for s in r.sightings]]
for line in sys.stdin:
    name, data = line.split()
    data = bytes.fromhex(data)
    if name.startswith("delivery"):
        d = wire.decode_delivery(data)
        out = None if d is None else [d.step, [readings(r) for r in d.readings]]
    else:
        m = wire.decode_input(data)
        if isinstance(m, wire.StepInput):
            out = ["step", m.step, m.robot, [bits(x) for x in m.position + m.velocity], readings(m.readings),
                   m.readings.encode().hex()]
        elif isinstance(m, wire.EndOfEpisode):
            out = ["end", m.step]
        elif isinstance(m, wire.PeerLost):
            out = ["lost", m.step, m.robot]
        else:
            out = None
    print(json.dumps([name, out]))
est = [wire.Estimate((1.5, -2.0, 0.25, 4.0), (9.0, -0.5, 1e-300), True), wire.Estimate(), wire.Estimate((0.0, 1.0, 2.0, 3.0), (1.0, 0.0, 1.0), True)]
c = wire.Control(7, 2, (0.1, -3e-9), est, status=1, iterations=12, fused=3, passing=0, solve_us=12.5, filter_us=0.0)
print(json.dumps(["control", c.encode().hex()]))
print(json.dumps(["hello", wire.hello(2).hex()]))
print(json.dumps(["plan", wire.Plan(7, 2, (110.0, 50.0), [(1.0, 2.0), (3.0, -4.5)]).encode().hex()]))
"#;

#[test]
fn the_python_reference_decoder_reads_and_writes_every_message_bit_for_bit() {
    use swarm_common::messages::{Control, HELLO_STEP, Measurement, Plan, Readings, RobotInput, StepInput};
    use swarm_runtime::wire::{Delivery, Wire};
    let py = python_or_skip!();
    let seen = |obstacle, value| Measurement { obstacle, value, ..Default::default() };
    let r = Readings::of(9, 1, 0, [f64::MIN_POSITIVE, -0.0], &[seen(0, [75.25, -1e300]), seen(4, [f64::EPSILON, 3.0])]);
    let step =
        StepInput { step: 9, robot: 2, reserved: 0, position: [110.0, -0.1], velocity: [1e-310, 8.5], readings: r };
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("input-step", RobotInput::Step(step).to_bytes()),
        ("input-end", RobotInput::EndOfEpisode { step: u64::MAX - 1 }.to_bytes()),
        ("input-lost", RobotInput::PeerLost { step: 4, robot: 127 }.to_bytes()),
        ("input-short", RobotInput::Step(step).to_bytes()[..60].to_vec()),
        ("input-long", [RobotInput::Step(step).to_bytes(), vec![0]].concat()),
        ("input-tag", vec![9, 0, 0, 0, 0, 0, 0, 0, 0]),
        ("delivery", Delivery { step: 10, readings: vec![r, Readings::of(8, 0, 1, [1.0, 2.0], &[])] }.to_bytes()),
        ("delivery-empty", Delivery { step: 3, readings: vec![] }.to_bytes()),
        ("delivery-short", Delivery { step: 10, readings: vec![r] }.to_bytes()[..40].to_vec()),
    ];
    let input: String = cases.iter().map(|(n, b)| format!("{n} {}\n", hex(b))).collect();
    let mut child = Command::new(py)
        .args(["-c", WIRE_CHECK])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
    let out = wait_output(child, Duration::from_secs(60));
    assert!(out.status.success(), "{}", tail(&out));
    let lines: Vec<serde_json::Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let got = |name: &str| lines.iter().find(|l| l[0] == name).unwrap_or_else(|| panic!("no {name}"))[1].clone();
    let b = |x: f64| serde_json::json!(x.to_bits());
    let readings = |r: &Readings| {
        let s: Vec<serde_json::Value> =
            r.measurements().map(|m| serde_json::json!([m.obstacle, b(m.value[0]), b(m.value[1])])).collect();
        serde_json::json!([r.step, r.sender, r.kind, [b(r.sensor_position[0]), b(r.sensor_position[1])], s])
    };
    let step_bytes = RobotInput::Step(step).to_bytes();
    assert_eq!(
        got("input-step"),
        serde_json::json!([
            "step",
            9,
            2,
            [b(110.0), b(-0.1), b(1e-310), b(8.5)],
            readings(&r),
            hex(&step_bytes[1 + 48..])
        ])
    );
    assert_eq!(got("input-end"), serde_json::json!(["end", u64::MAX - 1]));
    assert_eq!(got("input-lost"), serde_json::json!(["lost", 4, 127]));
    for bad in ["input-short", "input-long", "input-tag", "delivery-short"] {
        assert_eq!(got(bad), serde_json::Value::Null, "{bad} was not refused");
    }
    let other = Readings::of(8, 0, 1, [1.0, 2.0], &[]);
    assert_eq!(got("delivery"), serde_json::json!([10, [readings(&r), readings(&other)]]));
    assert_eq!(got("delivery-empty"), serde_json::json!([3, []]));
    // What Python writes, Rust reads exactly.
    let bytes = |name: &str| unhex(got(name).as_str().unwrap());
    let c = Control::from_bytes(&bytes("control")).expect("the Python control decodes");
    assert_eq!((c.step, c.robot, c.status, c.iterations, c.fused, c.passing), (7, 2, 1, 12, 3, 0));
    assert_eq!((c.accel, c.solve_us, c.filter_us, c.first_unknown, c.more), ([0.1, -3e-9], 12.5, 0.0, 0, 2));
    assert_eq!((c.estimate_mean, c.estimate_cov), ([1.5, -2.0, 0.25, 4.0], [9.0, -0.5, 1e-300]));
    assert_eq!((c.estimates[0].seen, c.estimates[1].seen, c.estimates[1].mean), (0, 1, [0.0, 1.0, 2.0, 3.0]));
    assert_eq!(
        Control::from_bytes(&bytes("hello")),
        Some(Control { step: HELLO_STEP, robot: 2, ..Control::default() })
    );
    let p = Plan::from_bytes(&bytes("plan")).expect("the Python plan decodes");
    assert_eq!((p.step, p.robot, p.len, p.origin), (7, 2, 2, [110.0, 50.0]));
    assert_eq!(&p.positions[..2], &[[1.0, 2.0], [3.0, -4.5]]);
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}
