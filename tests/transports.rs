//! The central promise, as one table: the same scenario and seed give the
//! same bytes on every transport. Each row runs on threads of one process
//! (`--in-process`), as one process per robot over iceoryx2 shared memory,
//! and as one process per robot over Zenoh on loopback TCP, and compares
//! every file of the run directories: the trajectory, the plans, the
//! particles, the figures, the replay page, and the summary without its
//! timing fields. Only `provenance.json` (which names the build and the
//! processes) and `logs/` may differ.

mod support;

use support::{files, run, strip_timing, summary, tmp};

/// The transports, as `swarm run` flags.
const TRANSPORTS: [(&str, &[&str]); 3] =
    [("threads", &["--in-process"]), ("iceoryx2", &[]), ("zenoh", &["--transport", "zenoh"])];

/// Lossy, late links with joint planning, whose plans cross the transport too.
const FAULTS: [&str; 4] =
    ["comm.drop_probability=0.3", "comm.delay_steps=1", "comm.jitter=\"geometric\"", "planner.coordination=\"joint\""];

/// Runs `scenario` with `--seed seed` and `sets` on every transport and compares the outputs.
fn same_bytes_everywhere(row: &str, scenario: &str, seed: &str, sets: &[&str]) {
    let d = tmp("swarm-transports", row);
    let mut args = vec!["run", scenario, "--seed", seed];
    for s in sets {
        args.extend(["--set", s]);
    }
    for (name, flags) in TRANSPORTS {
        let o = run(&[args.as_slice(), flags].concat(), &d.join(name));
        assert!(o.status.success(), "{row} on {name}: {}", String::from_utf8_lossy(&o.stderr));
    }
    for log in ["world.log", "agent-0.log"] {
        assert!(d.join("iceoryx2").join("logs").join(log).exists(), "{row}: {log} missing");
    }
    let skip = ["provenance.json", "summary.json"];
    let threads = files(&d.join("threads"), &skip);
    assert!(threads.iter().any(|(p, b)| p.ends_with("trajectory.csv") && b.len() > 1000), "{row}: no trajectory");
    for (name, _) in &TRANSPORTS[1..] {
        let other = files(&d.join(name), &skip);
        let listed = |fs: &[(std::path::PathBuf, Vec<u8>)]| fs.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
        assert_eq!(listed(&other), listed(&threads), "{row}: {name} wrote other files than threads");
        for ((path, a), (_, b)) in other.iter().zip(&threads) {
            assert!(a == b, "{row}: {} on {name} differs from threads", path.display());
        }
        assert_eq!(strip_timing(summary(&d.join(name))), strip_timing(summary(&d.join("threads"))), "{row}: {name}");
    }
}

#[test]
fn case4() {
    // With the main robot's MPC instances and particle snapshots, and the observers' planning
    // instances, which reach the run in the robots' reports.
    same_bytes_everywhere(
        "case4",
        "configs/case4.toml",
        "3",
        &["output.mpc_steps=[3, 10]", "output.particle_steps=[0, 20]", "output.planner_steps=[3, 10]"],
    );
}

#[test]
fn case4_with_lossy_late_links_and_joint_plans() {
    same_bytes_everywhere("case4-faults", "configs/case4.toml", "2", &FAULTS);
}

#[test]
fn heterogeneous_sensors_with_lossy_late_links_and_joint_plans() {
    // Every robot its own sensor (one range-only).
    let sets = [&FAULTS[..], &["comm.delay_steps=2", "filter.particles=500", "max_steps=30"]].concat();
    same_bytes_everywhere("hetero", "configs/comm/hetero.toml", "4", &sets);
}

#[test]
fn a_seven_robot_swarm() {
    // Fewer particles keep seven processes quick on two cores.
    same_bytes_everywhere("swarm7", "configs/swarm32.toml", "1", &["swarm.observers=6", "filter.particles=500"]);
}

#[test]
fn a_seven_robot_swarm_with_lossy_late_links_and_joint_plans() {
    let sets = [&["swarm.observers=6", "filter.particles=500"][..], &FAULTS].concat();
    same_bytes_everywhere("swarm7-faults", "configs/swarm32.toml", "0", &sets);
}

#[test]
fn every_crowd_config() {
    // Several obstacles: the labelled readings, the estimates of each and the MPC instances
    // with every obstacle's forecast cross each transport.
    let mut configs: Vec<_> = std::fs::read_dir("configs/crowd")
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    configs.sort();
    assert!(!configs.is_empty());
    for c in configs {
        let row = format!("crowd-{}", c.file_stem().unwrap().to_string_lossy());
        let sets = ["output.mpc_steps=[3, 10]", "output.planner_steps=[10]", "filter.particles=500", "max_steps=30"];
        same_bytes_everywhere(&row, c.to_str().unwrap(), "1", &sets);
    }
}

#[test]
fn crossing3_with_lossy_late_links_and_joint_plans() {
    let sets = [&["filter.particles=500"][..], &FAULTS].concat();
    same_bytes_everywhere("crossing3-faults", "configs/crowd/crossing3.toml", "2", &sets);
}

#[test]
fn crossing3_with_risk_weighted_observers() {
    // The observers read the main robot's plans (over faulty links) to weigh each obstacle.
    let sets = ["filter.particles=500", "planner.target_weighting=\"risk\"", "comm.drop_probability=0.2"];
    same_bytes_everywhere("crossing3-risk", "configs/crowd/crossing3.toml", "3", &sets);
}

#[test]
fn clutter_with_lossy_late_links_and_the_readings_recorded() {
    // Unlabelled readings, missed detections and false ones: every robot's tracker on scans that
    // come late or not at all, and readings.csv joined from the robots' reports and the world's
    // record of each reading's source.
    let sets = [&["filter.particles=300", "output.readings=true", "max_steps=40"][..], &FAULTS].concat();
    same_bytes_everywhere("clutter-faults", "configs/crowd/clutter.toml", "2", &sets);
}
