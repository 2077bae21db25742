//! The command-line contract: outputs, exit codes, determinism, `swarm mpc`.

mod support;

use std::path::Path;
use std::process::Command;
use support::{strip_timing, swarm};
use swarm_common::math::hypot;

fn tmp(name: &str) -> swarm::TempDir {
    swarm::TempDir::new("swarm-test", name).unwrap()
}

#[test]
fn same_scenario_and_seed_give_identical_outputs() {
    let d = tmp("determinism");
    let mut outs = Vec::new();
    for run in ["a", "b"] {
        let out = d.join(run);
        let st = swarm()
            .args(["run", "configs/case3.toml", "--seed", "5", "--in-process", "--out"])
            .arg(&out)
            .status()
            .unwrap();
        assert!(st.success());
        outs.push(out);
    }
    let ta = std::fs::read(outs[0].join("trajectory.csv")).unwrap();
    let tb = std::fs::read(outs[1].join("trajectory.csv")).unwrap();
    assert!(ta.len() > 1000);
    assert!(ta == tb, "trajectory.csv differs between identical runs");
    let sa: serde_json::Value = serde_json::from_slice(&std::fs::read(outs[0].join("summary.json")).unwrap()).unwrap();
    let sb: serde_json::Value = serde_json::from_slice(&std::fs::read(outs[1].join("summary.json")).unwrap()).unwrap();
    for key in [
        "scenario",
        "seed",
        "steps",
        "dt",
        "reached_goal",
        "time_to_goal_s",
        "path_length_m",
        "min_distance_m",
        "margin_violated",
        "estimation_rmse_m",
        "mpc_solve_us",
        "wall_s",
    ] {
        assert!(sa.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(strip_timing(sa), strip_timing(sb));
    // A different seed gives a different episode.
    let out = d.join("c");
    assert!(
        swarm()
            .args(["run", "configs/case3.toml", "--seed", "6", "--in-process", "--out"])
            .arg(&out)
            .status()
            .unwrap()
            .success()
    );
    assert!(std::fs::read(out.join("trajectory.csv")).unwrap() != ta);
}

#[test]
fn particle_snapshots_are_written_and_drawn_identically_in_both_modes() {
    let d = tmp("particles");
    let mut csvs = Vec::new();
    for mode in [None, Some("--in-process")] {
        let out = d.join(if mode.is_some() { "ip" } else { "mp" });
        let mut c = swarm();
        c.args(["run", "configs/case2.toml", "--seed", "1", "--set", "output.particle_steps=[0,7]", "--out"]).arg(&out);
        c.args(mode);
        assert!(c.status().unwrap().success());
        let csv = std::fs::read_to_string(out.join("particles.csv")).unwrap();
        assert_eq!(csv.lines().count(), 1 + 2 * 300);
        let svg = std::fs::read_to_string(out.join("particles.svg")).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let texts: Vec<&str> = doc.descendants().filter(|n| n.has_tag_name("text")).filter_map(|n| n.text()).collect();
        assert!(
            texts.iter().any(|t| t.contains("Particles")) && texts.iter().any(|t| t.contains("step 7")),
            "{texts:?}"
        );
        csvs.push(csv);
    }
    assert_eq!(csvs[0], csvs[1], "particles differ between multi-process and in-process runs");
}

#[test]
fn invalid_scenario_exits_2_naming_the_field() {
    let d = tmp("invalid");
    let f = d.join("bad.toml");
    std::fs::write(&f, "name = \"bad\"\n[mpc]\nhorizon = 0\nv_max = -1.0\n").unwrap();
    let o = swarm().arg("run").arg(&f).arg("--in-process").output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("mpc.horizon = 0") && err.contains("mpc.v_max = -1"), "{err}");
    std::fs::write(&f, "[mpc]\nhorizn = 3\n").unwrap();
    let o = swarm().arg("validate").arg(&f).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("horizn"));
    let o = swarm().args(["run", "/nonexistent/x.toml"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn every_shipped_config_validates() {
    let mut cmd = swarm();
    cmd.arg("validate");
    let mut files = Vec::new();
    for dir in ["configs", "configs/comm", "configs/crowd"] {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                files.push(p);
            }
        }
    }
    assert!(files.len() >= 9, "{files:?}");
    cmd.args(&files);
    assert!(cmd.status().unwrap().success());
}

#[test]
fn mpc_command_solves_a_problem_file() {
    let d = tmp("mpc");
    let obstacle: Vec<serde_json::Value> = (1..=20)
        .map(|k| serde_json::json!({"mean": [110.0, -3.0 + 0.2 * k as f64], "cov": [[4.0 + 0.5 * k as f64, 0.0], [0.0, 4.0 + 0.5 * k as f64]]}))
        .collect();
    let problem = serde_json::json!({
        "dt": 0.1, "horizon": 20, "safe_distance": 10.0, "alpha": 1.0, "v_max": 40.0, "a_max": 40.0,
        "goal": [0.0, 0.0], "position": [150.0, 0.0], "velocity": [-30.0, 0.0], "obstacle": obstacle
    });
    let f = d.join("p.json");
    std::fs::write(&f, problem.to_string()).unwrap();
    let o = swarm().args(["mpc", "--problem"]).arg(&f).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sol: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(sol["status"], "optimal");
    assert_eq!(sol["controls"].as_array().unwrap().len(), 20);
    assert_eq!(sol["positions"].as_array().unwrap().len(), 20);
    assert_eq!(sol["max_violation"].as_f64().unwrap(), 0.0);
    for k in ["cost", "iterations", "solve_us"] {
        assert!(sol[k].is_number(), "{k}");
    }
    // Wrong sizes are invalid input.
    let mut bad = problem.clone();
    bad["horizon"] = serde_json::json!(19);
    std::fs::write(&f, bad.to_string()).unwrap();
    let o = swarm().args(["mpc", "--problem"]).arg(&f).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("obstacle"));
}

/// `tests/data/NAME` and what `swarm mpc --problem` makes of it.
fn solve_data_file(name: &str) -> (serde_json::Value, serde_json::Value) {
    let f = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name);
    let problem = serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
    let o = swarm().args(["mpc", "--problem"]).arg(&f).output().unwrap();
    assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
    (problem, serde_json::from_slice(&o.stdout).unwrap())
}

/// A real instance where no control keeps the margin, from a closed-loop run. The fallback
/// plan must still keep clear of the obstacle's mean over the whole horizon:
/// `late-estimate-jump.json` (case 2): the estimate jumped across the path late. An earlier
/// fallback enforced only the near steps and planned a pass 1.1 m from the mean at k = 6.
#[test]
fn mpc_fallback_keeps_clear_of_the_obstacle_when_the_margin_cannot_be_kept() {
    for name in ["late-estimate-jump.json"] {
        let (problem, sol) = solve_data_file(name);
        assert_eq!(sol["status"], "infeasible", "{name}");
        assert!(sol["max_violation"].as_f64().unwrap() > 0.0, "{name}");
        let xy = |v: &serde_json::Value| (v[0].as_f64().unwrap(), v[1].as_f64().unwrap());
        let closest = sol["positions"]
            .as_array()
            .unwrap()
            .iter()
            .zip(problem["obstacle"].as_array().unwrap())
            .map(|(p, o)| {
                let ((px, py), (ox, oy)) = (xy(p), xy(&o["mean"]));
                hypot(px - ox, py - oy)
            })
            .fold(f64::INFINITY, f64::min);
        assert!(closest > 9.0, "{name}: fallback plan passes {closest:.1} m from the obstacle's mean");
        for u in sol["controls"].as_array().unwrap() {
            let (ux, uy) = xy(u);
            assert!(hypot(ux, uy) <= 40.0 + 1e-9, "{name}: acceleration limit broken: {u}");
        }
    }
}

/// `far-horizon-spread.json` (case 2 at alpha = 3, from a closed-loop run): the forecast's
/// spread grows to 7.8 m over the horizon, so the far steps need the robot far out. Phase I
/// with one slack for every step stalled there and called it infeasible; the fallback that
/// followed had once planned a pass 0.5 m from the mean. A plan that keeps every step exists
/// (the near steps first, then a wide arc), and the solver must find it.
#[test]
fn mpc_finds_the_plan_that_keeps_a_fast_growing_forecast_spread() {
    let (problem, sol) = solve_data_file("far-horizon-spread.json");
    assert_eq!(sol["status"], "optimal");
    assert_eq!(sol["max_violation"].as_f64().unwrap(), 0.0);
    assert_keeps_the_margin(&problem, &sol);
}

/// Checks a `swarm mpc` solution against the problem's own definition of the sigma-tightened
/// collision constraint and the limits, independently of the solver's code.
fn assert_keeps_the_margin(problem: &serde_json::Value, sol: &serde_json::Value) {
    let num = |v: &serde_json::Value| v.as_f64().unwrap();
    let (d, alpha) = (num(&problem["safe_distance"]), num(&problem["alpha"]));
    for (k, (p, o)) in
        sol["positions"].as_array().unwrap().iter().zip(problem["obstacle"].as_array().unwrap()).enumerate()
    {
        let (dx, dy) = (num(&p[0]) - num(&o["mean"][0]), num(&p[1]) - num(&o["mean"][1]));
        let c = &o["cov"];
        let q = dx * (num(&c[0][0]) * dx + num(&c[0][1]) * dy) + dy * (num(&c[1][0]) * dx + num(&c[1][1]) * dy);
        let g = d * d - (dx * dx + dy * dy) + alpha * 2.0 * q.max(0.0).sqrt();
        assert!(g <= 1e-9, "k = {}: constraint value {g}", k + 1);
    }
    for u in sol["controls"].as_array().unwrap() {
        assert!(hypot(num(&u[0]), num(&u[1])) <= num(&problem["a_max"]) + 1e-9, "acceleration limit broken: {u}");
    }
}

/// IPOPT's cost (3.14 through CasADi 3.8.2, cold start, tol 1e-8) on
/// `front-cheaper-than-behind.json`: instance 952 of `python3 tools/ipopt_compare.py --seed 1`.
const IPOPT_FRONT_COST: f64 = 120403.75183745325;

/// `front-cheaper-than-behind.json`: a fast robot meets the obstacle crossing its path. Passing
/// in front of it, at the acceleration and speed limits, costs 14 % less than braking behind it.
/// Phase I from rest and from both lateral swerves ends behind; the solver must also start in the
/// other passing class, keep the cheaper plan and say which side it took.
#[test]
fn mpc_passes_in_front_of_the_obstacle_when_that_is_cheaper_and_says_so() {
    for name in ["front-cheaper-than-behind.json", "front-cheaper-warm-on-limits.json"] {
        let (problem, sol) = solve_data_file(name);
        assert_eq!(sol["status"], "optimal", "{name}");
        assert_eq!(sol["passing"], "front", "{name}");
        let cost = sol["cost"].as_f64().unwrap();
        assert!(cost <= IPOPT_FRONT_COST * 1.001, "{name}: cost {cost} against IPOPT's {IPOPT_FRONT_COST}");
        assert_keeps_the_margin(&problem, &sol);
    }
}

/// Every obstacle's sigma-tightened constraint, the problem's own and the `others`', at every
/// planned position.
fn assert_keeps_every_margin(problem: &serde_json::Value, sol: &serde_json::Value) {
    assert_keeps_the_margin(problem, sol);
    for other in problem["others"].as_array().into_iter().flatten() {
        let mut one = problem.clone();
        one["obstacle"] = other["obstacle"].clone();
        one["safe_distance"] = other["safe_distance"].clone();
        assert_keeps_the_margin(&one, sol);
    }
}

/// Instances 221 and 177 of `python3 tools/ipopt_compare.py --crowd` (seed 1) and IPOPT's
/// costs on them (3.14 through CasADi 3.8.2, cold start, tol 1e-8): a robot meeting six
/// obstacles and three walls, and seven obstacles on an open plane. Phase I from the start and
/// from the swerves reached feasibility on the far side of the crowd, 63 % and 14 % costlier
/// than IPOPT; Phase I with the cost in it finds IPOPT's way between them.
#[test]
fn mpc_finds_the_cheap_way_through_a_crowd() {
    for (name, ipopt) in
        [("crowd-between-two.json", 181261.02465803252), ("crowd-seven-obstacles.json", 221176.99834545315)]
    {
        let sol = solve_as_cheaply_as_ipopt(name, ipopt);
        assert_eq!(sol["status"], "optimal", "{name}");
    }
}

/// `swarm mpc` on `tests/data/NAME`: a plan within 0.1 % of IPOPT's cost `ipopt` that keeps every
/// obstacle's margin.
fn solve_as_cheaply_as_ipopt(name: &str, ipopt: f64) -> serde_json::Value {
    let (problem, sol) = solve_data_file(name);
    let cost = sol["cost"].as_f64().unwrap();
    assert!(cost <= ipopt * 1.001, "{name}: cost {cost} against IPOPT's {ipopt}");
    assert_keeps_every_margin(&problem, &sol);
    sol
}

/// Instance 135 of `python3 tools/ipopt_compare.py --crowd` (seed 1), six obstacles and five
/// walls, which IPOPT solves: under the half-planes taken along the start (a straight run
/// along a wall's face) no start kept the obstacles, and the solver called it infeasible. Taken
/// again along the least violating plan, they leave a way open.
#[test]
fn mpc_does_not_call_a_crowd_with_walls_infeasible_when_a_way_exists() {
    let (problem, sol) = solve_data_file("crowd-wall-face.json");
    assert_ne!(sol["status"], "infeasible");
    assert_eq!(sol["max_violation"].as_f64().unwrap(), 0.0);
    assert_keeps_every_margin(&problem, &sol);
}

/// Instances 296 and 714 of `python3 tools/ipopt_compare.py --crowd --seed 2` and IPOPT's costs on
/// them: a robot at 30 m/s meeting two and three obstacles among five and six walls. From
/// constant velocity (and the swerves, the other class and Phase I with the cost in it) no start
/// kept the obstacles, and the solver called them infeasible; IPOPT turned through a gap between
/// walls. Heading for the goal at 0.9 v_max, the solver finds IPOPT's plan.
#[test]
fn mpc_heads_for_the_goal_when_no_start_at_constant_velocity_keeps_a_crowd() {
    for (name, ipopt) in
        [("crowd-from-a-heading-a.json", 162813.48456473596), ("crowd-from-a-heading-b.json", 136328.13522107888)]
    {
        let sol = solve_as_cheaply_as_ipopt(name, ipopt);
        assert_ne!(sol["status"], "infeasible", "{name}");
        assert_eq!(sol["max_violation"].as_f64().unwrap(), 0.0, "{name}");
    }
}

/// An observer's planning instance in the corridor (`configs/crowd/corridor.toml`, seed 120 with
/// `sensor.occlusion = false`, step 23 of observer 1), recorded by `output.planner_steps`: its
/// previous plan stopped 1 m short of the cross wall's corner and still keeps the map once shifted
/// (ending braking), but under the planner's cap of 15 Newton iterations Phase I stopped in the
/// corner and the plan returned ran through the cross wall (`max_violation` 1.0, reported as
/// `iteration_limit`); three steps later the observer met the wall. A solve started from a
/// feasible plan ends no worse than it.
#[test]
fn plan_does_not_leave_a_feasible_start_for_a_way_through_a_wall() {
    let file = std::path::Path::new("tests/data/plan/corridor-observer-corner.json");
    let o = swarm().args(["plan", "--problem"]).arg(file).output().unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let sol: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(sol["max_violation"].as_f64().unwrap(), 0.0, "{sol}");
    assert_ne!(sol["status"], "infeasible");
}

#[test]
fn replay_passes_on_a_fresh_run_and_names_the_field_of_an_edited_one() {
    let d = tmp("replay");
    let run = d.join("run");
    assert!(
        swarm()
            .args(["run", "configs/case3.toml", "--seed", "2", "--in-process", "--out"])
            .arg(&run)
            .status()
            .unwrap()
            .success()
    );
    for f in ["scenario.toml", "provenance.json", "trajectories.svg", "distance.svg", "estimate_error.svg"] {
        assert!(run.join(f).exists(), "{f} missing from the run directory");
    }
    let o = swarm().arg("replay").arg(&run).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Edit one estimate value of robot1 at step 4.
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let edited: Vec<String> = csv
        .lines()
        .map(|l| {
            let mut f: Vec<&str> = l.split(',').collect();
            if f[0] == "4" && f[2] == "robot1" {
                f[10] = "0.125";
            }
            f.join(",")
        })
        .collect();
    std::fs::write(run.join("trajectory.csv"), edited.join("\n") + "\n").unwrap();
    let o = swarm().arg("replay").arg(&run).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("step 4") && err.contains("robot1") && err.contains("est_py"), "{err}");
}

#[test]
fn validate_names_every_error_class() {
    let d = tmp("validate-classes");
    let cases = [
        ("unknown field", "[mpc]\nhorizn = 3\n", "horizn"),
        ("wrong type", "dt = \"fast\"\n", "dt"),
        ("out of range", "[comm]\ndrop_probability = 1.5\n", "comm.drop_probability = 1.5"),
        ("non-finite", "[obstacle]\nposition = [nan, 0.0]\n", "obstacle.position[0] = NaN"),
        ("capacity", &"[[observers]]\nstart = [0.0, 0.0]\n".repeat(128), "at most 128 robots"),
        ("capacity of a generated swarm", "[swarm]\nobservers = 200\n", "swarm.observers = 200"),
        ("inconsistent sizes", "[planner]\nmi_particles = 50\n[filter]\nparticles = 20\n", "planner.mi_particles = 50"),
        ("bad link", "[[comm.links]]\nfrom = 0\nto = 5\n", "comm.links[0].from/to"),
    ];
    for (class, text, needle) in cases {
        let f = d.join("s.toml");
        std::fs::write(&f, text).unwrap();
        let o = swarm().arg("validate").arg(&f).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{class}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{class}: {needle:?} not in {err}");
    }
}

#[test]
fn sweep_writes_tables_and_resumes_without_rerunning() {
    let d = tmp("sweep");
    let out = d.join("sw");
    let args = |o: &std::path::Path| {
        let mut c = swarm();
        c.args(["sweep", "configs/case2.toml", "--seeds", "0..3", "--grid", "mpc.alpha=0,1", "--jobs", "2", "--out"])
            .arg(o);
        c
    };
    let o = args(&out).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let runs = std::fs::read_to_string(out.join("runs.csv")).unwrap();
    assert_eq!(runs.lines().count(), 1 + 6);
    assert!(runs.lines().next().unwrap().contains("path_length_m"));
    let summary = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert_eq!(summary.lines().count(), 1 + 2);
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("case2 mpc.alpha=0") && md.contains("case2 mpc.alpha=1"), "{md}");
    // One column per grid axis, holding the axis' value (not the label's "KEY=VALUE").
    for (table, rows) in [(&runs, 6), (&summary, 2)] {
        let header: Vec<&str> = table.lines().next().unwrap().split(',').collect();
        let col = header.iter().position(|h| *h == "mpc.alpha").unwrap_or_else(|| panic!("no mpc.alpha in {header:?}"));
        let mut values: Vec<&str> = table.lines().skip(1).map(|l| l.split(',').nth(col).unwrap()).collect();
        assert_eq!(values.len(), rows);
        values.dedup();
        assert_eq!(values, ["0", "1"], "{table}");
    }
    // Simulate an interrupted sweep: one run lost, one left half-written (no summary.json).
    let dirs: Vec<_> =
        std::fs::read_dir(&out).unwrap().flatten().filter(|e| e.path().is_dir()).map(|e| e.path()).collect();
    std::fs::remove_dir_all(&dirs[0]).unwrap();
    std::fs::remove_file(dirs[1].join("summary.json")).unwrap();
    let untouched = dirs[2].join("trajectory.csv");
    let before = std::fs::metadata(&untouched).unwrap().modified().unwrap();
    let o = args(&out).output().unwrap();
    assert!(o.status.success());
    assert_eq!(std::fs::metadata(&untouched).unwrap().modified().unwrap(), before, "a finished run was run again");
    assert!(dirs[0].join("summary.json").exists() && dirs[1].join("summary.json").exists());
    // The MPC timing column (the last) may differ between runs; everything else must match.
    let without_timing = |md: &str| -> Vec<String> {
        md.lines().map(|l| l.trim_end_matches('|').rsplit_once('|').map_or(l, |(a, _)| a).to_string()).collect()
    };
    let resumed = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert_eq!(without_timing(&resumed), without_timing(&md), "resumed sweep gives different tables");
    // An uninterrupted sweep into a fresh directory gives the same table.
    let fresh = d.join("fresh");
    assert!(args(&fresh).output().unwrap().status.success());
    assert_eq!(without_timing(&std::fs::read_to_string(fresh.join("summary.md")).unwrap()), without_timing(&md));
    // A run made by another build is not taken as done: a rebuilt program may give other numbers.
    let provenance = dirs[2].join("provenance.json");
    let mut p: serde_json::Value = serde_json::from_slice(&std::fs::read(&provenance).unwrap()).unwrap();
    assert!(p["build"].is_string(), "{p}");
    p["build"] = serde_json::json!("another build");
    std::fs::write(&provenance, p.to_string()).unwrap();
    let before = std::fs::metadata(&untouched).unwrap().modified().unwrap();
    assert!(args(&out).output().unwrap().status.success());
    assert_ne!(std::fs::metadata(&untouched).unwrap().modified().unwrap(), before, "another build's run was reused");
}

#[test]
fn interrupted_sweep_resumes_with_the_same_tables() {
    let d = tmp("sweep-sigint");
    let sweep = |out: &std::path::Path| {
        let mut c = swarm();
        c.args(["sweep", "configs/case3.toml", "--seeds", "0..6", "--jobs", "1", "--out"]).arg(out);
        c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
        c
    };
    let out = d.join("sw");
    let mut child = sweep(&out).spawn().unwrap();
    // Interrupt once two runs are finished.
    let t = std::time::Instant::now();
    loop {
        let done = std::fs::read_dir(&out)
            .map(|r| r.flatten().filter(|e| e.path().join("summary.json").exists()).count())
            .unwrap_or(0);
        if done >= 2 {
            break;
        }
        assert!(t.elapsed() < std::time::Duration::from_secs(60), "sweep made no progress");
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), nix::sys::signal::Signal::SIGINT).unwrap();
    assert!(!child.wait().unwrap().success());
    let finished: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("summary.json").exists())
        .map(|e| (e.path(), std::fs::metadata(e.path().join("summary.json")).unwrap().modified().unwrap()))
        .collect();
    assert!(finished.len() < 6, "the interrupt came too late to test anything");
    // The runs it never started are counted as not run, not as failed, in every table.
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let (header, row) = (csv.lines().next().unwrap(), csv.lines().nth(1).unwrap());
    let cell = |name: &str| row.split(',').nth(header.split(',').position(|h| h == name).unwrap()).unwrap().to_string();
    let (n, failed, not_run): (usize, usize, usize) =
        (cell("n").parse().unwrap(), cell("failed").parse().unwrap(), cell("not_run").parse().unwrap());
    assert_eq!((failed, n + not_run), (0, 6), "{csv}");
    assert!(not_run > 0, "{csv}");
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains(&format!("| case3 | {n} | 0 | {not_run} |")), "{md}");
    let html = std::fs::read_to_string(out.join("summary.html")).unwrap();
    assert!(html.contains(&format!("<td>case3</td><td>{n}</td><td>0</td><td>{not_run}</td>")), "{html}");
    let runs = std::fs::read_to_string(out.join("runs.csv")).unwrap();
    assert_eq!(runs.lines().filter(|l| l.contains(",not run: the sweep was interrupted")).count(), not_run, "{runs}");
    assert!(sweep(&out).status().unwrap().success());
    for (p, m) in &finished {
        assert_eq!(std::fs::metadata(p.join("summary.json")).unwrap().modified().unwrap(), *m, "{p:?} was run again");
    }
    let fresh = d.join("fresh");
    assert!(sweep(&fresh).status().unwrap().success());
    let without_timing = |md: String| -> Vec<String> {
        md.lines().map(|l| l.trim_end_matches('|').rsplit_once('|').map_or(l, |(a, _)| a).to_string()).collect()
    };
    assert_eq!(
        without_timing(std::fs::read_to_string(out.join("summary.md")).unwrap()),
        without_timing(std::fs::read_to_string(fresh.join("summary.md")).unwrap())
    );
}

#[test]
fn hostile_inputs_are_rejected_or_solved_without_hanging() {
    let d = tmp("hostile");
    let obstacle: Vec<serde_json::Value> =
        (0..20).map(|_| serde_json::json!({"mean": [110.0, 0.0], "cov": [[1e200, 0.0], [0.0, 1e200]]})).collect();
    let base = serde_json::json!({
        "dt": 0.1, "horizon": 20, "safe_distance": 10.0, "alpha": 1.0, "v_max": 40.0, "a_max": 40.0,
        "goal": [0.0, 0.0], "position": [150.0, 0.0], "velocity": [-30.0, 0.0], "obstacle": obstacle
    });
    let f = d.join("p.json");
    // Absurd covariance: must come back (any status), not spin.
    std::fs::write(&f, base.to_string()).unwrap();
    let mut child = swarm().args(["mpc", "--problem"]).arg(&f).stdout(std::process::Stdio::null()).spawn().unwrap();
    let t = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t.elapsed() > std::time::Duration::from_secs(20) {
            let _ = child.kill();
            panic!("swarm mpc hung on a huge covariance");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    for (key, value, needle) in [
        ("gap_tolerance", serde_json::json!(0.0), "gap_tolerance"),
        ("max_newton_iterations", serde_json::json!(0), "max_newton"),
    ] {
        let mut p = base.clone();
        p[key] = value;
        std::fs::write(&f, p.to_string()).unwrap();
        let o = swarm().args(["mpc", "--problem"]).arg(&f).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{key}");
        assert!(String::from_utf8_lossy(&o.stderr).contains(needle));
    }
    let o = swarm().args(["run", "--in-process", "--set", "comm.jitter_steps=1e30"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("comm.jitter_steps"));
}

#[test]
fn a_new_run_never_keeps_stale_outputs() {
    let t = tmp("stale");
    let d = t.join("run");
    let run = |extra: &[&str]| {
        let mut c = swarm();
        c.args(["run", "configs/case2.toml", "--in-process", "--out"]).arg(&d).args(extra);
        assert!(c.status().unwrap().success());
    };
    run(&["--set", "output.particle_steps=[0]"]);
    assert!(d.join("particles.csv").exists() && d.join("particles.svg").exists());
    run(&[]);
    assert!(!d.join("particles.csv").exists() && !d.join("particles.svg").exists());
}

/// A short case 4 (few particles and steps) for tests that only need a run to exist.
fn short_case4(dir: &Path, name: &str, extra: &str) -> std::path::PathBuf {
    let text = std::fs::read_to_string("configs/case4.toml")
        .unwrap()
        .replace("particles = 2000 ", "particles = 300 ")
        .replace("max_steps = 300", "max_steps = 12");
    assert!(text.contains("max_steps = 12"), "configs/case4.toml changed: update short_case4");
    let f = dir.join(format!("{name}.toml"));
    std::fs::write(&f, text.replace("alpha = 1.0", extra)).unwrap();
    f
}

fn stderr_of(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn every_u64_seed_works_on_the_command_line_in_sweeps_and_in_files() {
    let d = tmp("seeds");
    let f = short_case4(&d, "c", "alpha = 1.0");
    let out = d.join("max");
    let o = swarm().args(["run", "--in-process", "--seed", "18446744073709551615", "--out"]).arg(&out).arg(&f).output();
    let o = o.unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let resolved = std::fs::read_to_string(out.join("scenario.toml")).unwrap();
    assert!(resolved.contains("seed = \"18446744073709551615\""), "{resolved}");
    // The recorded scenario (seed as a string) loads again: replay works.
    let o = swarm().arg("replay").arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let o = swarm()
        .args(["sweep", "--seeds", "18446744073709551614..=18446744073709551615", "--jobs", "1", "--out"])
        .arg(d.join("sw"))
        .arg(&f)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    assert!(d.join("sw/case4-seed18446744073709551615/summary.json").exists());
    for (args, needle) in [
        (vec!["run", "--seed", "-1"], "non-negative"),
        (vec!["sweep", "configs/case4.toml", "--seeds", "5..2"], "reversed"),
        (vec!["sweep", "configs/case4.toml", "--seeds", "3..3"], "empty"),
        (vec!["sweep", "configs/case4.toml", "--jobs", "0"], "--jobs"),
        (vec!["timing", "--repeats", "0"], "--repeats"),
    ] {
        let o = swarm().args(&args).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr_of(&o));
        assert!(stderr_of(&o).contains(needle), "{args:?}: {}", stderr_of(&o));
        assert!(!stderr_of(&o).contains("-- -1"), "{args:?}: {}", stderr_of(&o));
    }
}

#[test]
fn errors_name_the_override_the_line_and_what_is_supported() {
    let d = tmp("messages");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["run".into(), "--set".into(), "mpc.alpha=abc".into()], "--set mpc.alpha=abc"),
        (
            vec!["sweep".into(), "configs/case4.toml".into(), "--grid".into(), "mpc.alpha=1,abc".into()],
            "--grid mpc.alpha=abc",
        ),
    ];
    for (args, needle) in cases {
        let o = swarm().args(&args).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let e = stderr_of(&o);
        assert!(e.contains(needle) && !e.contains("case4.toml: invalid type"), "{args:?}: {e}");
    }
    let bad = d.join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\n\n[mpc]\nalpha = \"abc\"\nhorizn = 3\n").unwrap();
    let e = stderr_of(&swarm().arg("validate").arg(&bad).output().unwrap());
    assert!(e.contains("line 4"), "{e}");
    std::fs::write(&bad, "[mpc]\nhorizn = 3\n").unwrap();
    let e = stderr_of(&swarm().arg("validate").arg(&bad).output().unwrap());
    assert!(e.contains("line 2") && e.contains("horizn"), "{e}");
}

#[test]
fn several_obstacles_are_checked_field_by_field() {
    let d = tmp("obstacles");
    let bad = d.join("bad.toml");
    let refused = |text: &str, needles: &[&str]| {
        std::fs::write(&bad, text).unwrap();
        let o = swarm().arg("validate").arg(&bad).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{text}");
        let e = stderr_of(&o);
        for n in needles {
            assert!(e.contains(n), "{n:?} not in {e}");
        }
    };
    let case4 = std::fs::read_to_string("configs/case4.toml").unwrap();
    // The singular table written twice: the error says how to write several.
    let two = case4.replace("[obstacle]", "[[obstacle]]");
    refused(&format!("{two}\n[[obstacle]]\nposition = [1.0, 1.0]\n"), &["[[obstacles]]"]);
    let crossing = std::fs::read_to_string("configs/crowd/crossing3.toml").unwrap();
    refused(&format!("{crossing}\n[obstacle]\nposition = [1.0, 1.0]\n"), &["obstacle and obstacles both given"]);
    let many: String = (0..33).map(|i| format!("[[obstacles]]\nposition = [{i}.0, 50.0]\n")).collect();
    refused(&many, &["obstacles: 33 obstacles given; a run holds at most 32"]);
    let wrong = crossing
        .replacen("safe_distance = 8.0", "safe_distance = -1.0", 1)
        .replacen("accel_noise = 0.5", "accel_noise = -2.0", 2)
        .replacen("position = [75.0, 19.0]", "position = [75.0, nan]", 1);
    refused(
        &wrong,
        &[
            "obstacles[2].safe_distance = -1: expected a number > 0",
            "obstacles[1].accel_noise = -2",
            "obstacles[1].position[1] = NaN: expected a finite number",
        ],
    );
    refused(&crossing.replacen("velocity = [0.0, 6.0]", "velocity = [0.0, 6.0]\nsize = 3", 1), &["size"]);
    // Every field is reachable from the command line, and a bad value there is named by its flag.
    let o = swarm()
        .args(["validate", "configs/crowd/crossing3.toml", "--set", "obstacles.1.velocity=[0,-6]"])
        .args(["--set", "obstacles.0.safe_distance=12"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let o = swarm()
        .args(["validate", "configs/crowd/crossing3.toml", "--set", "obstacles.5.velocity=[0,-6]"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr_of(&o)
            .contains("--set obstacles.5.velocity=[0,-6]: obstacles.5.velocity: index 5 but the list has 3 entries")
    );
    // The singular table's fields do not reach a scenario of several obstacles: said, not ignored.
    let o =
        swarm().args(["validate", "configs/crowd/crossing3.toml", "--set", "obstacle.accel_noise=2"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr_of(&o).contains("--set obstacle.accel_noise=2: obstacle and obstacles both given"),
        "{}",
        stderr_of(&o)
    );
    let o = swarm()
        .args(["validate", "configs/crowd/crossing3.toml", "--set", "obstacles.2.safe_distance=0"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr_of(&o).contains("obstacles[2].safe_distance = 0"), "{}", stderr_of(&o));
}

#[test]
fn the_map_is_checked_field_by_field_from_the_file_and_the_command_line() {
    let validate = |sets: &[&str]| {
        let mut cmd = swarm();
        cmd.args(["validate", "configs/crowd/corridor.toml"]);
        for s in sets {
            cmd.args(["--set", s]);
        }
        cmd.output().unwrap()
    };
    assert!(validate(&["map.walls.2.thickness=2", "sensor.occlusion=false"]).status.success());
    for (set, want) in [
        ("map.clearance=-1", "map.clearance = -1: expected a number >= 0"),
        ("map.walls.1.thickness=-0.5", "map.walls[1].thickness = -0.5: expected a number >= 0"),
        ("map.walls.3.to=[75,6]", "map.walls[3]: from = to = [75.0, 6.0]: expected a wall of positive length"),
        ("map.polygons=[{points=[[0,5],[5,5],[5,10],[4,6]]}]", "map.polygons[0].points = "),
        ("main.goal=[75,20]", "main.goal = [75.0, 20.0]: inside map.walls[3]; expected a goal clear of the map"),
        ("observers.1.start=[45,29]", "observers[1].start = [45.0, 29.0]: 0.750 m from map.walls[0]"),
        ("obstacles.1.position=[75,-20]", "obstacles[1].position = [75.0, -20.0]: inside map.walls[2]"),
        ("observers.0.sensor={occlusion=1}", "occlusion"),
        ("map.walls.0.height=3", "height"),
    ] {
        let o = validate(&[set]);
        assert_eq!(o.status.code(), Some(2), "{set}: {}", stderr_of(&o));
        assert!(stderr_of(&o).contains(want), "{set}: want {want:?} in {}", stderr_of(&o));
    }
}

#[test]
fn missing_inputs_and_file_outputs_exit_2_with_what_is_wrong() {
    let d = tmp("exit2");
    let file = d.join("a-file");
    std::fs::write(&file, "x").unwrap();
    let nope = d.join("nope");
    let cases: Vec<(Vec<&std::ffi::OsStr>, &str)> = vec![
        (vec!["replay".as_ref(), nope.as_os_str()], "no such run directory"),
        (vec!["plot".as_ref(), nope.as_os_str()], "not a run directory"),
        (vec!["run".as_ref(), "--out".as_ref(), file.as_os_str()], "not a directory"),
        (vec!["sweep".as_ref(), "configs/case4.toml".as_ref(), "--out".as_ref(), file.as_os_str()], "not a directory"),
    ];
    for (args, needle) in cases {
        let o = swarm().args(&args).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr_of(&o));
        assert!(stderr_of(&o).contains(needle), "{args:?}: {}", stderr_of(&o));
    }
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "x");
}

#[test]
fn replay_of_a_cut_short_run_says_so_without_simulating() {
    let d = tmp("replay-cut");
    let run = d.join("run");
    let f = short_case4(&d, "c", "alpha = 1.0");
    assert!(swarm().args(["run", "--in-process", "--out"]).arg(&run).arg(&f).status().unwrap().success());
    let p = run.join("summary.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    v["complete"] = false.into();
    std::fs::write(&p, v.to_string()).unwrap();
    // A scenario that would take minutes: the check must come before any simulation.
    let slow =
        std::fs::read_to_string(run.join("scenario.toml")).unwrap().replace("particles = 300", "particles = 1000000");
    std::fs::write(run.join("scenario.toml"), slow).unwrap();
    let t = std::time::Instant::now();
    let o = swarm().arg("replay").arg(&run).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr_of(&o));
    assert!(stderr_of(&o).contains("cut short"), "{}", stderr_of(&o));
    assert!(t.elapsed() < std::time::Duration::from_secs(10), "replay simulated first: {:?}", t.elapsed());
}

#[test]
fn an_overridden_run_gets_its_own_default_directory() {
    let d = tmp("default-dir");
    let run = |sets: &[&str]| {
        let mut c = swarm();
        c.current_dir(d.path()).args(["run", "--in-process", "--set", "max_steps=5", "--set", "filter.particles=300"]);
        for s in sets {
            c.args(["--set", s]);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", stderr_of(&o));
        let line = String::from_utf8_lossy(&o.stdout).to_string();
        line.trim().rsplit_once("-> ").unwrap().1.to_string()
    };
    let base = run(&[]);
    let alpha = run(&["mpc.alpha=3"]);
    assert_ne!(base, alpha);
    assert!(alpha.starts_with("runs/case4-") && alpha.ends_with("-seed0"), "{alpha}");
    let recorded = |dir: &str| std::fs::read_to_string(d.join(dir).join("scenario.toml")).unwrap();
    assert!(recorded(&alpha).contains("alpha = 3.0"));
    assert!(recorded(&base).contains("alpha = 1.0"), "the alpha = 3 run overwrote the other");
    // The same overrides find the same directory again.
    assert_eq!(run(&["mpc.alpha=3"]), alpha);
}

#[test]
fn sweeps_keep_distinct_same_named_scenarios_apart_and_count_a_file_once() {
    let d = tmp("sweep-names");
    let a = short_case4(&d, "a", "alpha = 1.0");
    let b = short_case4(&d, "b", "alpha = 3.0");
    let out = d.join("sw");
    let o = swarm().args(["sweep", "--seeds", "0..2", "--jobs", "2", "--out"]).arg(&out).args([&a, &b, &a]).output();
    let o = o.unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    assert!(stderr_of(&o).contains("run once"), "{}", stderr_of(&o));
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    let rows: Vec<&str> = md.lines().skip(2).collect();
    assert_eq!(rows.len(), 2, "{md}");
    for r in &rows {
        assert!(r.starts_with("| case4-") && r.contains("| 2 | 0 |"), "n = 2 and 0 failed per scenario: {md}");
    }
    let alphas: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("scenario.toml").exists())
        .map(|e| {
            let t = std::fs::read_to_string(e.path().join("scenario.toml")).unwrap();
            t.lines().find(|l| l.starts_with("alpha")).unwrap().to_string()
        })
        .collect();
    assert_eq!(alphas.len(), 4);
    assert_eq!(alphas.iter().filter(|l| l.contains("3.0")).count(), 2, "{alphas:?}");
    let one = swarm().args(["sweep", "--seeds", "0..1", "--out"]).arg(d.join("one")).arg(&a).output().unwrap();
    assert!(one.status.success());
    let md = String::from_utf8_lossy(&one.stdout).to_string();
    assert!(md.contains("n = 1, no interval") && !md.contains("NaN"), "{md}");
}

#[test]
fn run_shows_a_step_counter_on_a_terminal_and_nothing_otherwise() {
    let d = tmp("progress");
    let exe = env!("CARGO_BIN_EXE_swarm");
    for mode in ["", " --in-process"] {
        let out = d.join(format!("run{}", mode.len()));
        let cmd = format!("{exe} run --set max_steps=8 --set filter.particles=300{mode} --out {}", out.display());
        // `script` gives the command a terminal (util-linux, part of every Debian image).
        let o =
            Command::new("script").args(["-q", "-e", "-c", &cmd, "/dev/null"]).output().expect("script(1) is needed");
        let text = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(o.status.success(), "{mode}: {text}");
        assert!(text.contains("/8 (at most)"), "no step counter{mode}: {text:?}");
        let mut plain = swarm();
        plain.args(["run", "--set", "max_steps=8", "--set", "filter.particles=300", "--out"]).arg(&out);
        let plain = plain.output().unwrap();
        assert!(!String::from_utf8_lossy(&plain.stderr).contains("at most"), "a counter without a terminal{mode}");
    }
}

#[test]
fn a_failed_sweep_run_is_printed_without_a_terminal_and_counted_in_the_table() {
    let d = tmp("sweep-failed");
    let f = short_case4(&d, "c", "alpha = 1.0");
    let out = d.join("sw");
    // Both seeds of the second grid point fail on purpose (robot 1 at step 3); stderr is a pipe.
    let o = swarm()
        .args(["sweep", "--seeds", "0..2", "--jobs", "2", "--grid"])
        .arg("runtime.inject_failures=[],[{robot = 1, step = 3}]")
        .arg("--out")
        .arg(&out)
        .arg(&f)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr_of(&o));
    let e = stderr_of(&o);
    assert_eq!(e.lines().filter(|l| l.starts_with("failed: ")).count(), 2, "{e}");
    assert!(e.contains("injected failure at step 3"), "{e}");
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    let rows: Vec<&str> = md.lines().skip(2).collect();
    assert_eq!(rows.len(), 2, "{md}");
    assert!(rows[0].contains("| 2 | 0 |") && rows[1].contains("| 0 | 2 |"), "n and failed per row: {md}");
}

#[test]
fn calibrate_measures_the_chance_constraint_against_the_sigma_tightening() {
    let d = tmp("calibrate");
    let out = d.join("cal");
    let o = swarm()
        .args(["calibrate", "configs/case4.toml", "--seeds", "0..2", "--risks", "0.2", "--alphas", "0,1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let csv = std::fs::read_to_string(out.join("calibration.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 3, "{csv}");
    assert_eq!((rows[0][0], rows[0][1], rows[0][2], rows[0][4]), ("case4", "chance", "0.2", "2"), "{csv}");
    assert_eq!((rows[1][1], rows[1][3], rows[2][3]), ("sigma", "0", "1"), "{csv}");
    // The chance runs really ran with the chance constraint.
    let scenario =
        std::fs::read_to_string(out.join("case4_mpc.tightening=chance_mpc.risk=0.2-seed0/scenario.toml")).unwrap();
    assert!(scenario.contains("tightening = \"chance\"") && scenario.contains("risk = 0.2"), "{scenario}");
    let svg = roxmltree::Document::parse(&std::fs::read_to_string(out.join("reliability.svg")).unwrap()).map(|_| ());
    assert!(svg.is_ok(), "reliability.svg is not SVG");
    let md = std::fs::read_to_string(out.join("calibration.md")).unwrap();
    assert!(md.contains("| case4 | 0.2 | 2 |"), "{md}");
    // A risk that is not a probability in (0, 0.5] is refused, naming the field.
    let o = swarm()
        .args(["calibrate", "configs/case4.toml", "--risks", "0.7", "--out"])
        .arg(d.join("bad"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr_of(&o));
    assert!(stderr_of(&o).contains("mpc.risk"), "{}", stderr_of(&o));
}

#[test]
fn study_comm_runs_every_series_and_writes_its_tables_and_figures() {
    let d = tmp("study");
    let out = d.join("study");
    let args =
        ["study", "comm", "configs/comm/range-main.toml", "--seeds", "0..2", "--losses", "0,0.8", "--delays", "0"];
    let o = swarm().args(args).args(["--ranges", "60", "--out"]).arg(&out).output().unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let csv = std::fs::read_to_string(out.join("study.csv")).unwrap();
    let series: Vec<(&str, &str, &str)> = csv
        .lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[1], f[2], f[5])
        })
        .collect();
    // alone; i.i.d. at 0 and 0.8; bursts at 0.8; range 60 m; joint at 0 and 0.8; two seeds each.
    assert_eq!(
        series,
        vec![
            ("alone", "0", "2"),
            ("iid", "0", "2"),
            ("iid", "0.8", "2"),
            ("burst", "0.8", "2"),
            ("range", "0", "2"),
            ("joint", "0", "2"),
            ("joint", "0.8", "2")
        ],
        "{csv}"
    );
    for f in ["heatmap-range-main.svg", "curves-range-main.svg"] {
        let text = std::fs::read_to_string(out.join(f)).unwrap();
        assert!(roxmltree::Document::parse(&text).is_ok(), "{f} is not SVG");
    }
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert!(md.contains("none: the main robot alone") && md.contains("| 0.8 | bursts"), "{md}");
    // The burst runs really are Gilbert-Elliott runs of mean loss 0.8 (stationary bad share).
    let burst = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().contains("comm.burst=true"));
    let scenario = swarm::load_scenario(Some(&burst.expect("a burst run").join("scenario.toml"))).unwrap();
    let c = &scenario.comm;
    let bad_share = c.burst_enter / (c.burst_enter + c.burst_exit);
    assert!(c.burst && c.burst_loss == 1.0 && c.drop_probability == 0.0, "{c:?}");
    assert!((bad_share - 0.8).abs() < 1e-12 && (c.burst_exit - 0.1).abs() < 1e-12, "{c:?}");
    // The heat map has its cells even with a single delay (one row).
    let svg = std::fs::read_to_string(out.join("heatmap-range-main.svg")).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    let size = |n: &roxmltree::Node, a: &str| n.attribute(a).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    let cells = doc
        .descendants()
        .filter(|n| n.has_tag_name("rect") && size(n, "width") > 20.0 && size(n, "height") > 20.0)
        .count();
    // Three panels of 2 x 1 cells, plus the background.
    assert!(cells > 3 * 2, "{cells} cells drawn");
    // A loss rate that is not a probability is refused, naming the flag.
    let o = swarm().args(["study", "comm", "--losses", "0,1.5", "--out"]).arg(d.join("bad")).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr_of(&o));
    assert!(stderr_of(&o).contains("--losses 1.5"), "{}", stderr_of(&o));
}

#[test]
fn scale_measures_each_size_in_both_modes() {
    let d = tmp("scale");
    let out = d.join("scale");
    let o = swarm()
        .args(["scale", "--robots", "1,3", "--set", "max_steps=3", "--set", "filter.particles=200", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let csv = std::fs::read_to_string(out.join("scale.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 4, "{csv}");
    assert!(rows[2].starts_with("3,multi-process,3,") && rows[3].starts_with("3,in-process,3,"), "{csv}");
    // The processes' CPU time is counted in both modes (cores busy, column 6).
    for row in &rows {
        let cores: f64 = row.split(',').nth(5).unwrap().parse().unwrap();
        assert!(cores > 0.0 && cores < 64.0, "{row}");
    }
    let svg = roxmltree::Document::parse(&std::fs::read_to_string(out.join("scale.svg")).unwrap()).map(|_| ());
    assert!(svg.is_ok(), "scale.svg is not SVG");
    let o = swarm().args(["scale", "--robots", "0,129", "--out"]).arg(d.join("bad")).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr_of(&o).contains("1..=128"), "{}", stderr_of(&o));
    // Over obstacle counts: the last column counts them, the table has the ratios to one.
    let out = d.join("obstacles");
    let o = swarm()
        .args(["scale", "--obstacles", "1,3", "--robots", "2", "--set", "max_steps=3", "--set", "filter.particles=200"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let csv = std::fs::read_to_string(out.join("scale.csv")).unwrap();
    let counts: Vec<(&str, &str)> =
        csv.lines().skip(1).map(|r| (r.split(',').next().unwrap(), r.rsplit(',').next().unwrap())).collect();
    assert_eq!(counts, [("2", "1"), ("2", "1"), ("2", "3"), ("2", "3")], "{csv}");
    let md = std::fs::read_to_string(out.join("scale.md")).unwrap();
    assert!(md.contains("against the fewest obstacles") && md.contains("| 1.00 / 1.00 / 1.00 |"), "{md}");
    for bad in ["0", "33"] {
        let o = swarm().args(["scale", "--obstacles", bad, "--out"]).arg(d.join("bad")).output().unwrap();
        assert_eq!(o.status.code(), Some(2));
        assert!(stderr_of(&o).contains(&format!("--obstacles {bad}: expected counts in 1..=32")), "{}", stderr_of(&o));
    }
}

/// The main robot's applied control (ux, uy) and MPC status at `step`, from `trajectory.csv`.
fn applied_control(trajectory: &str, step: u64) -> ([f64; 2], u32) {
    applied_control_of(trajectory, step, 0)
}

/// Robot `robot`'s applied control and solver status at `step`.
fn applied_control_of(trajectory: &str, step: u64, robot: u32) -> ([f64; 2], u32) {
    let entity = format!("robot{robot}");
    let row = trajectory
        .lines()
        .map(|l| l.split(',').collect::<Vec<_>>())
        .find(|f| f[0] == step.to_string() && f[2] == entity)
        .unwrap_or_else(|| panic!("no {entity} row at step {step}"));
    ([row[7].parse().unwrap(), row[8].parse().unwrap()], row[16].parse().unwrap())
}

/// A solution's first control and status code, as `trajectory.csv` gives them.
fn first_control(sol: &serde_json::Value) -> ([f64; 2], u32) {
    let u = [sol["controls"][0][0].as_f64().unwrap(), sol["controls"][0][1].as_f64().unwrap()];
    let code = match sol["status"].as_str().unwrap() {
        "optimal" => 0,
        "iteration_limit" => 1,
        _ => 2,
    };
    (u, code)
}

#[test]
fn a_recorded_observer_plan_solves_again_to_the_control_the_run_applied_bit_for_bit() {
    let d = tmp("planner-steps");
    let joint = ["--set", "planner.coordination=\"joint\"", "--set", "comm.drop_probability=0.3"];
    let risk = ["--set", "planner.target_weighting=\"risk\""];
    let steps = [0u64, 7, 19, 30];
    for (case, multi, extra, fields) in [
        ("case4", false, &[][..], &[][..]),
        ("case4", true, &[], &[]),
        // The peers' plans (some lost on the links) are part of the instance.
        ("case4", true, &joint, &["peers"]),
        // Range-only sensors.
        ("comm/range-all", false, &[], &[]),
        // Several obstacles, each weighted by its threat to the main robot's plan.
        ("crowd/crossing3", false, &risk, &["weights"]),
        // The map, occlusion and a limited range.
        ("crowd/corridor", true, &[], &["field_of_view"]),
        // Tracks of unlabelled readings, each worth what a reading tells of whether it exists.
        ("crowd/clutter", false, &[], &["existence_information", "weights"]),
    ] {
        let out = d.join(format!("{}-{multi}-{}", case.replace('/', "-"), extra.len()));
        let mut cmd = swarm();
        cmd.args(["run", &format!("configs/{case}.toml"), "--set", "output.planner_steps=[0,7,19,30]", "--out"]);
        cmd.arg(&out).args(["--set", "filter.particles=500"]).args(extra);
        if !multi {
            cmd.arg("--in-process");
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{case}: {}", stderr_of(&o));
        let trajectory = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
        let mut files: Vec<_> = std::fs::read_dir(out.join("planner")).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        let observers = trajectory.lines().filter(|l| l.starts_with("0,") && l.contains(",robot")).count() - 1;
        assert_eq!(files.len(), steps.len() * observers, "{case}: {files:?}");
        for file in files {
            let name = file.file_stem().unwrap().to_string_lossy().to_string();
            let (step, robot) = name.strip_prefix("step-").unwrap().split_once("-robot-").unwrap();
            let (step, robot): (u64, u32) = (step.parse().unwrap(), robot.parse().unwrap());
            let instance: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
            assert_eq!(instance["problem"]["warm_start"].is_array(), step > 0, "{name}: the warm start is part of it");
            for f in fields.iter().filter(|_| step > 0) {
                assert!(!instance[*f].is_null(), "{case} {name}: {f}");
            }
            let o = swarm().args(["plan", "--problem"]).arg(&file).output().unwrap();
            assert!(o.status.success(), "{}", stderr_of(&o));
            let sol: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            let (u, code) = first_control(&sol);
            let (applied, status) = applied_control_of(&trajectory, step, robot);
            assert_eq!(
                (u[0].to_bits(), u[1].to_bits(), code),
                (applied[0].to_bits(), applied[1].to_bits(), status),
                "{case} (multi-process {multi}) {name}: solved {u:?}, applied {applied:?}"
            );
            assert!(sol["cost"].as_f64().unwrap() <= 0.0, "{name}: the cost is minus the information");
        }
    }
    // Bad input names the field.
    let file = d.join("case4-false-0/planner/step-7-robot-1.json");
    let good: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    let bad = d.join("bad.json");
    for (field, value, want) in [
        ("sensor", serde_json::json!({"kind": "position", "sigma_d": 0.0, "sigma_b": 10.0}), "sensor.sigma_d = 0"),
        ("hypotheses", serde_json::json!([[]]), "hypotheses[0]: 0 entries"),
        ("weights", serde_json::json!([1.0, 2.0]), "weights: 2 entries"),
        (
            "existence_information",
            serde_json::json!([-1.0]),
            "existence_information[0] = -1: expected a finite number >= 0",
        ),
        ("field_of_view", serde_json::json!({"range_m": -1.0, "occlusion": false}), "field_of_view.range_m = -1"),
    ] {
        let mut v = good.clone();
        v[field] = value;
        std::fs::write(&bad, v.to_string()).unwrap();
        let o = swarm().args(["plan", "--problem"]).arg(&bad).output().unwrap();
        assert_eq!(o.status.code(), Some(2), "{field}");
        assert!(stderr_of(&o).contains(want), "{field}: {}", stderr_of(&o));
    }
    let mut v = good.clone();
    v["problem"]["horizon"] = serde_json::json!(0);
    std::fs::write(&bad, v.to_string()).unwrap();
    let o = swarm().args(["plan", "--problem"]).arg(&bad).output().unwrap();
    assert!(stderr_of(&o).contains("problem.horizon = 0"), "{}", stderr_of(&o));
    a_step_beyond_the_episode_is_refused("output.planner_steps", &d.join("bad-run"));
}

/// `swarm run` with step 400 (beyond case 4's 300) in the step list `field` exits 2 naming it.
fn a_step_beyond_the_episode_is_refused(field: &str, out: &std::path::Path) {
    let o = swarm()
        .args(["run", "configs/case4.toml", "--set", &format!("{field}=[400]"), "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr_of(&o).contains(&format!("{field}[0] = 400")), "{}", stderr_of(&o));
}

#[test]
fn a_recorded_mpc_step_solves_again_to_the_control_the_run_applied_bit_for_bit() {
    let d = tmp("mpc-steps");
    let chance = ["--set", "mpc.tightening=\"chance\"", "--set", "mpc.risk=0.05"];
    for (case, multi, extra) in [
        ("case2", false, &[][..]),
        ("case2", true, &[]),
        ("case4", false, &[]),
        ("case4", true, &[]),
        ("case2", false, &chance),
        // Several obstacles: every forecast, each with its own D, is part of the instance.
        ("crowd/crossing3", false, &[]),
        ("crowd/crossing3", true, &chance),
        // And the map: its shapes, as the solver saw them.
        ("crowd/corridor", false, &[]),
        ("crowd/corridor", true, &chance),
    ] {
        let out = d.join(format!("{}-{multi}-{}", case.replace('/', "-"), extra.len()));
        let mut cmd = swarm();
        cmd.args(["run", &format!("configs/{case}.toml"), "--set", "output.mpc_steps=[0,7,19,30]", "--out"]).arg(&out);
        cmd.args(extra);
        if !multi {
            cmd.arg("--in-process");
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{case}: {}", stderr_of(&o));
        let trajectory = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
        for step in [0u64, 7, 19, 30] {
            let file = out.join(format!("mpc/step-{step}.json"));
            let instance: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
            assert_eq!(instance["warm_start"].is_array(), step > 0, "{case} step {step}: the warm start is part of it");
            assert_eq!(instance["tightening"] == "chance", !extra.is_empty(), "{case}: {instance}");
            let others = instance["others"].as_array().map_or(0, Vec::len);
            let (want_others, want_shapes) = match case {
                "crowd/crossing3" => (2, 0),
                "crowd/corridor" => (1, 4),
                _ => (0, 0),
            };
            assert_eq!(others, want_others, "{case} step {step}: the other obstacles");
            let shapes = instance["map"]["shapes"].as_array().map_or(0, Vec::len);
            assert_eq!(shapes, want_shapes, "{case} step {step}: the map");
            let o = swarm().args(["mpc", "--problem"]).arg(&file).output().unwrap();
            assert!(o.status.success(), "{}", stderr_of(&o));
            let sol: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            let (u, code) = first_control(&sol);
            let (applied, status) = applied_control(&trajectory, step);
            assert_eq!(
                (u[0].to_bits(), u[1].to_bits()),
                (applied[0].to_bits(), applied[1].to_bits()),
                "{case} (multi-process {multi}) step {step}: solved {u:?}, applied {applied:?}"
            );
            assert_eq!(code, status, "{case} step {step}: status");
        }
    }
    // "all" records every step; a step beyond the episode is refused.
    let out = d.join("all");
    let o = swarm()
        .args([
            "run",
            "configs/case1.toml",
            "--in-process",
            "--set",
            "output.mpc_steps=\"all\"",
            "--set",
            "max_steps=6",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    assert_eq!(std::fs::read_dir(out.join("mpc")).unwrap().count(), 6);
    a_step_beyond_the_episode_is_refused("output.mpc_steps", &d.join("bad"));
}

#[test]
fn a_goal_at_the_start_is_refused_alike_in_every_mode() {
    let d = tmp("goal-at-start");
    for mode in [&["--in-process"][..], &[], &["--transport", "zenoh"]] {
        let o = swarm()
            .args(["run", "--set", "main.goal=[150,0]", "--out"])
            .arg(d.join("run"))
            .args(mode)
            .output()
            .unwrap();
        let err = stderr_of(&o);
        assert_eq!(o.status.code(), Some(2), "{mode:?}: {err}");
        assert!(err.contains("main.goal = [150.0, 0.0]") && err.contains("goal_tolerance"), "{mode:?}: {err}");
        assert!(!d.join("run").exists(), "{mode:?}: a refused run wrote outputs");
    }
}

#[test]
fn a_link_setting_in_a_scenario_without_links_is_warned_about() {
    let d = tmp("inert");
    let run = |sets: &[&str]| {
        let mut c = swarm();
        c.args(["run", "configs/case2.toml", "--in-process", "--set", "max_steps=3", "--out"]).arg(d.join("r"));
        for s in sets {
            c.args(["--set", s]);
        }
        c.output().unwrap()
    };
    let o = run(&["comm.drop_probability=0.3"]);
    assert!(o.status.success(), "{}", stderr_of(&o));
    let err = stderr_of(&o);
    assert!(
        err.contains("warning: comm.drop_probability cannot change this run") && err.contains("no observers"),
        "{err}"
    );
    let o = run(&["mpc.alpha=2"]);
    assert!(o.status.success() && !stderr_of(&o).contains("warning"), "{}", stderr_of(&o));
}

/// Every file of a directory with its bytes.
fn snapshot(dir: &Path) -> Vec<(std::ffi::OsString, Vec<u8>)> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().is_file())
        .map(|e| (e.file_name(), std::fs::read(e.path()).unwrap()))
        .collect();
    files.sort();
    files
}

#[test]
fn overlaid_runs_are_told_apart_by_their_overrides_and_leave_the_runs_as_they_were() {
    let d = tmp("overlay");
    let (a, b) = (d.join("a"), d.join("b"));
    for (dir, extra) in [(&a, None), (&b, Some("comm.drop_probability=0.3"))] {
        let mut c = swarm();
        c.args(["run", "--in-process", "--set", "max_steps=5", "--out"]).arg(dir);
        if let Some(set) = extra {
            c.args(["--set", set]);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", stderr_of(&o));
    }
    // The replay page's title names what the run changed.
    let page = std::fs::read_to_string(b.join("replay.html")).unwrap();
    assert!(page.contains(r#""label":"max_steps=5 comm.drop_probability=0.3""#), "no label in b's replay page");
    let before = (snapshot(&a), snapshot(&b));
    // Several runs need their own output directory ...
    let o = swarm().arg("plot").arg(&a).arg(&b).output().unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", stderr_of(&o));
    assert!(stderr_of(&o).contains("--out"), "{}", stderr_of(&o));
    // ... and leave the runs' own files as they were.
    let overlay = d.join("overlay");
    let o = swarm().arg("plot").arg(&a).arg(&b).arg("--out").arg(&overlay).output().unwrap();
    assert!(o.status.success(), "{}", stderr_of(&o));
    assert!(before == (snapshot(&a), snapshot(&b)), "plotting an overlay changed a run's files");
    let legend = std::fs::read_to_string(overlay.join("trajectories.svg")).unwrap();
    assert!(legend.contains("case4 seed 0 (max_steps=5)"), "a's legend entry");
    assert!(legend.contains("case4 seed 0 (max_steps=5 comm.drop_probability=0.3)"), "b's legend entry");
    assert!(!overlay.join("replay.html").exists(), "an overlay has no replay page of its own");
}

#[test]
fn a_sweep_says_where_its_outputs_are_and_what_it_kept_and_ran_without_a_terminal() {
    let d = tmp("sweep-tally");
    let out = d.join("sw");
    let run = || {
        swarm()
            .args(["sweep", "configs/case2.toml", "--seeds", "0..2", "--grid", "max_steps=5", "--jobs", "1", "--out"])
            .arg(&out)
            .output()
            .unwrap()
    };
    let o = run();
    assert!(o.status.success(), "{}", stderr_of(&o));
    let err = stderr_of(&o);
    assert!(
        err.contains(&format!("{}: 2 runs: 0 kept from before, 2 run (0 failed), 0 not run", out.display())),
        "{err}"
    );
    let o = run();
    assert!(stderr_of(&o).contains("2 runs: 2 kept from before, 0 run (0 failed), 0 not run"), "{}", stderr_of(&o));
}
