//! The command-line contract: outputs, exit codes, determinism, `swarm mpc`.

use std::path::PathBuf;
use std::process::Command;

fn swarm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_swarm"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("swarm-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn strip_timing(mut v: serde_json::Value) -> serde_json::Value {
    for k in ["mpc_solve_us", "observer_plan_us", "wall_s"] {
        v.as_object_mut().unwrap().remove(k);
    }
    v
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
    for e in std::fs::read_dir("configs").unwrap() {
        cmd.arg(e.unwrap().path());
    }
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
