//! Runs over Zenoh on loopback: the world and each robot a real process,
//! connected over TCP as they would be between hosts.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};
use support::{Procs, TwoHosts, certificates, run, swarm, wait_output};

fn dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("zenoh").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The world of a hand-started run on `port` with `key`, long enough to kill a robot in.
fn start_world(d: &Path, port: u16, key: &str, extra: &[&str]) -> Child {
    let mut c = swarm();
    c.args(["world", "configs/case4.toml", "--transport", "zenoh", "--listen", &format!("tcp/127.0.0.1:{port}")])
        .args(["--key", key, "--out"])
        .arg(d.join("run"));
    for s in extra {
        c.args(["--set", s]);
    }
    c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap()
}

fn start_agent(port: u16, key: &str, id: u32, extra: &[&str]) -> Child {
    swarm()
        .args(["agent", "--id", &id.to_string(), "--transport", "zenoh", "--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(["--key", key])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn port() -> u16 {
    swarm::runners::net::free_port().unwrap()
}

#[test]
fn a_killed_robot_is_noticed_through_liveliness_long_before_the_barrier_timeout() {
    let d = dir("sigkill");
    let p = port();
    // A long episode and a 60 s barrier: only liveliness can make this quick.
    let long = ["main.goal=[-5000.0, 0.0]", "max_steps=3000", "runtime.barrier_timeout_ms=60000"];
    let world = start_world(&d, p, "kill", &long);
    let mut agents = Procs((0..3).map(|id| start_agent(p, "kill", id, &[])).collect());
    // Let the episode get going, then kill robot 2 outright.
    std::thread::sleep(Duration::from_secs(3));
    let killed = Instant::now();
    agents.0[2].kill().unwrap();
    let out = wait_output(world, Duration::from_secs(30));
    let took = killed.elapsed();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let blame = format!("agent-2: {} at step", swarm_runtime::link::ENDED);
    assert!(err.contains(&blame), "{err}");
    assert!(took < Duration::from_secs(10), "noticed after {took:?}, the barrier timeout is 60 s");
    // Partial outputs, marked incomplete.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("run/summary.json")).unwrap()).unwrap();
    assert_eq!(summary["complete"], false);
    assert!(summary["steps"].as_u64().unwrap() > 0);
}

#[test]
fn wrong_keys_duplicate_ids_and_other_versions_are_refused_without_disturbing_the_run() {
    let d = dir("refusals");
    let p = port();
    let world = start_world(&d, p, "right", &[]);
    let mut procs = Procs(vec![start_agent(p, "right", 0, &[])]);
    // Refusals, each with its reason on the robot's side (exit 2).
    let refused = |key: &str, id: u32, extra: &[&str], want: &str| {
        let out = wait_output(start_agent(p, key, id, extra), Duration::from_secs(60));
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{want}: {err}");
        assert!(err.contains(want), "expected {want:?} in: {err}");
    };
    refused("wrong", 1, &[], "wrong key");
    refused("right", 7, &[], "out of range");
    refused("right", 1, &["--claim-version", "9.9.9"], "runs swarm 9.9.9");
    // Robot 0 is in: a second robot 0 is a duplicate (asked until the first has surely joined).
    std::thread::sleep(Duration::from_secs(2));
    refused("right", 0, &[], "already joined");
    // The run goes on with the right robots.
    procs.0.push(start_agent(p, "right", 1, &[]));
    procs.0.push(start_agent(p, "right", 2, &[]));
    let out = wait_output(world, Duration::from_secs(60));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // The world says whom it refused.
    for why in ["wrong key", "out of range", "runs swarm 9.9.9", "already joined"] {
        assert!(err.contains(why), "the world did not report {why:?}: {err}");
    }
    // And the run is the same as ever.
    let ours = std::fs::read(d.join("run/trajectory.csv")).unwrap();
    let reference =
        swarm::runners::sim::run_in_process(&swarm::load_scenario(Some(Path::new("configs/case4.toml"))).unwrap())
            .unwrap()
            .trajectory;
    assert!(ours == reference.as_bytes(), "the refusals changed the run");
}

#[test]
fn two_runs_at_once_on_different_ports_stay_isolated() {
    let d = dir("isolation");
    let start = |seed: &str, out: &Path| {
        swarm()
            .args(["run", "configs/case4.toml", "--transport", "zenoh", "--seed", seed, "--out"])
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (start("1", &d.join("a")), start("2", &d.join("b")));
    for (c, seed, name) in [(a, 1, "a"), (b, 2, "b")] {
        let out = wait_output(c, Duration::from_secs(120));
        assert!(out.status.success(), "run {name}: {}", String::from_utf8_lossy(&out.stderr));
        let mut s = swarm::load_scenario(Some(Path::new("configs/case4.toml"))).unwrap();
        s.seed = seed;
        let reference = swarm::runners::sim::run_in_process(&s).unwrap().trajectory;
        assert!(std::fs::read(d.join(name).join("trajectory.csv")).unwrap() == reference.as_bytes(), "run {name}");
    }
}

#[test]
fn a_failing_robot_is_named_and_the_others_stop_at_once() {
    let d = dir("inject");
    // Robot 1 fails at step 10; a 60 s barrier, so only liveliness can make this quick.
    let out = run(
        &[
            "run",
            "configs/case4.toml",
            "--transport",
            "zenoh",
            "--set",
            "runtime.inject_failures=[{robot = 1, step = 10}]",
            "--set",
            "runtime.barrier_timeout_ms=60000",
        ],
        &d.join("abort"),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let blame = format!("agent-1: {} at step 10 (controls)", swarm_runtime::link::ENDED);
    assert!(err.contains(&blame), "{err}");
    assert!(!err.contains("agent-0") && !err.contains("agent-2"), "blamed the wrong robots: {err}");
    // `continue` drops it, as in one process.
    let sets = ["runtime.inject_failures=[{robot = 2, step = 10}]", "runtime.on_observer_failure=\"continue\""];
    let mut args = vec!["run", "configs/case4.toml"];
    for s in sets {
        args.extend(["--set", s]);
    }
    let over_zenoh = run(&[args.as_slice(), &["--transport", "zenoh"]].concat(), &d.join("zenoh"));
    assert!(over_zenoh.status.success(), "{}", String::from_utf8_lossy(&over_zenoh.stderr));
    let in_process = run(&[args.as_slice(), &["--in-process"]].concat(), &d.join("in"));
    assert!(in_process.status.success(), "{}", String::from_utf8_lossy(&in_process.stderr));
    let traj = |p: &str| std::fs::read(d.join(p).join("trajectory.csv")).unwrap();
    assert!(traj("zenoh") == traj("in"), "dropping a robot over Zenoh differs from one process");
    let lost = |p: &str| -> serde_json::Value {
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(d.join(p).join("summary.json")).unwrap()).unwrap()
            ["lost_robots"][0]["robot"]
            .clone()
    };
    assert_eq!(lost("zenoh"), serde_json::json!(2));
}

fn quic_agent(locator: &str, id: u32, ca: Option<&Path>) -> Child {
    let mut c = swarm();
    c.args(["agent", "--id", &id.to_string(), "--transport", "zenoh", "--connect", locator, "--key", "tls"]);
    if let Some(ca) = ca {
        c.arg("--tls-ca").arg(ca);
    }
    c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
}

#[test]
fn a_run_over_quic_with_tls_is_byte_identical_and_robots_must_trust_the_world() {
    let d = dir("tls");
    let [ca, cert, key] = certificates(&d, "world");
    let [other_ca, _, _] = certificates(&d, "other");
    let port = std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let locator = format!("quic/localhost:{port}");
    // Zenoh's tls/ link is refused, naming the alternative; so is a quic/ endpoint without an authority.
    let refused = |args: &[&str], says: &str| {
        let out = wait_output(swarm().args(args).stderr(Stdio::piped()).spawn().unwrap(), Duration::from_secs(30));
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    };
    let agent = ["agent", "--id", "0", "--transport", "zenoh", "--key", "tls", "--connect"];
    refused(&[&agent[..], &[&format!("tls/localhost:{port}")]].concat(), "quic/localhost");
    refused(&[&agent[..], &[&locator]].concat(), "--tls-ca");
    let world = swarm()
        .args(["world", "configs/case4.toml", "--transport", "zenoh", "--listen", &locator, "--key", "tls"])
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .arg("--out")
        .arg(d.join("run"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A robot 0 that trusts another authority comes first, alone for 3 s (a robot that trusts
    // the world joins in a fraction of that): had it joined, the real robot 0 would be
    // refused as a duplicate.
    let mut impostor = Procs(vec![quic_agent(&locator, 0, Some(&other_ca))]);
    std::thread::sleep(Duration::from_secs(3));
    let robots: Vec<Child> = (0..3).map(|id| quic_agent(&locator, id, Some(&ca))).collect();
    let out = wait_output(world, Duration::from_secs(90));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for (id, r) in robots.into_iter().enumerate() {
        let o = wait_output(r, Duration::from_secs(30));
        assert!(o.status.success(), "robot {id}: {}", String::from_utf8_lossy(&o.stderr));
    }
    let reference =
        swarm::runners::sim::run_in_process(&swarm::load_scenario(Some(Path::new("configs/case4.toml"))).unwrap())
            .unwrap()
            .trajectory;
    assert!(std::fs::read(d.join("run/trajectory.csv")).unwrap() == reference.as_bytes(), "the run over QUIC differs");
    // The impostor never got in: it is still trying, or it gave up with an error.
    if let Some(st) = impostor.0[0].try_wait().unwrap() {
        assert!(!st.success(), "the robot with the wrong authority finished a run");
    }
}

#[test]
fn a_swarm_across_two_network_namespaces_is_byte_identical_to_one_process() {
    let Some(hosts) = TwoHosts::new() else {
        assert!(std::env::var_os("SWARM_REQUIRE_NETNS").is_none(), "SWARM_REQUIRE_NETNS is set but no namespaces");
        eprintln!("SKIPPED: network namespaces cannot be made here (needs ip and CAP_NET_ADMIN)");
        return;
    };
    let d = dir("netns");
    let sets = ["swarm.observers=6", "filter.particles=500", "comm.drop_probability=0.2", "comm.delay_steps=1"];
    let mut world = hosts.swarm(0);
    world.args(["world", "configs/swarm32.toml", "--transport", "zenoh", "--listen", "tcp/10.77.0.1:7447"]);
    world.args(["--key", "netns", "--out"]).arg(d.join("run"));
    for s in sets {
        world.args(["--set", s]);
    }
    let world = world.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let robots = Procs(
        (0..7)
            .map(|id| {
                hosts
                    .swarm(1)
                    .args(["agent", "--id", &id.to_string(), "--transport", "zenoh"])
                    .args(["--connect", "tcp/10.77.0.1:7447", "--key", "netns"])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
                    .unwrap()
            })
            .collect(),
    );
    let out = wait_output(world, Duration::from_secs(90));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    drop(robots);
    let mut args = vec!["run", "configs/swarm32.toml", "--in-process"];
    for s in sets {
        args.extend(["--set", s]);
    }
    let in_process = run(&args, &d.join("in"));
    assert!(in_process.status.success(), "{}", String::from_utf8_lossy(&in_process.stderr));
    let traj = |p: &str| std::fs::read(d.join(p).join("trajectory.csv")).unwrap();
    assert!(traj("run") == traj("in"), "the run across namespaces differs from one process");
}

#[test]
fn a_hand_started_run_prints_each_robots_command_and_writes_figures_and_logs_without_colour() {
    let d = dir("hand-outputs");
    let p = port();
    let world = start_world(&d, p, "outputs", &["max_steps=8"]);
    let agents: Vec<Child> = (0..3).map(|id| start_agent(p, "outputs", id, &[])).collect();
    let w = wait_output(world, Duration::from_secs(90));
    let err = String::from_utf8_lossy(&w.stderr);
    assert!(w.status.success(), "{err}");
    for id in 0..3 {
        let command = format!("swarm agent --id {id} --transport zenoh --connect tcp/127.0.0.1:{p} --key outputs");
        assert!(err.contains(&command), "no command for robot {id} in {err}");
    }
    for (id, a) in agents.into_iter().enumerate() {
        let o = wait_output(a, Duration::from_secs(30));
        assert!(o.status.success(), "agent {id}: {}", String::from_utf8_lossy(&o.stderr));
        let said = String::from_utf8_lossy(&o.stdout);
        assert!(said.contains(&format!("agent-{id}: episode over after 8 steps")), "agent {id} printed {said:?}");
    }
    let out = d.join("run");
    for f in ["trajectories.svg", "distance.svg", "estimate_error.svg", "replay.html", "logs/world.log"] {
        assert!(out.join(f).is_file(), "no {f}");
    }
    let log = std::fs::read_to_string(out.join("logs/world.log")).unwrap();
    assert!(log.contains("INFO") && !log.contains('\u{1b}'), "world.log: {log}");

    // `swarm run --transport zenoh` names its logs as the other modes do.
    let o = run(&["run", "--transport", "zenoh", "--set", "max_steps=5"], &d.join("local"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for name in ["world", "agent-0", "agent-1", "agent-2"] {
        let log = std::fs::read_to_string(d.join("local/logs").join(format!("{name}.log"))).unwrap();
        assert!(log.contains("INFO") && !log.contains('\u{1b}'), "{name}.log: {log}");
    }
}
