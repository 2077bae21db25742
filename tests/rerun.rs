//! `run.mcap` as Rerun sees it: converted by Rerun's own MCAP loader (`rerun mcap convert`,
//! then `rerun rrd verify`), and the RRD read back with Rerun's RRD reader in Python
//! (`rerun.chunk.RrdReader`). The robots, the obstacle, the main robot's estimate and every
//! robot's plan must arrive as `Points3D` (3D geometry the viewer draws) in the frame
//! `world`, one row per state, with the points of `trajectory.csv` and `plans.csv`.
//!
//! Needs python3 with venv and pip, and once the network (or a wheel pip can find) to
//! install rerun-sdk (its wheel has the `rerun` CLI) into a venv under the target
//! directory, reused afterwards. Without them the test prints `skipped: ...` and passes,
//! unless `SWARM_REQUIRE_RERUN=1`. `SWARM_RERUN_PYTHON=/path/to/python` uses an interpreter
//! that already has it (its `rerun` CLI beside it).

mod support;

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;
use support::quiet;

/// The version the outside check used.
const RERUN_SDK: &str = "0.47.0";
/// Case 4, short: 20 steps (the goal is not reached by then).
const STEPS: u64 = 20;
/// What each of Rerun's commands may take.
const LIMIT: Duration = Duration::from_secs(120);

/// Reads the RRD with Rerun's reader: every entity's archetypes, and every row of every
/// `Points3D:positions` column with its MCAP log time, colours and coordinate frame.
const READ_RRD: &str = r#"
import json, sys
import pyarrow as pa
from rerun.chunk import RrdReader

archetypes, points = {}, {}
for chunk in RrdReader(sys.argv[1]).stream():
    rb = chunk.to_record_batch()
    path = chunk.entity_path
    kinds = archetypes.setdefault(path, set())
    for f in rb.schema:
        md = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
        if "rerun:archetype" in md:
            kinds.add(md["rerun:archetype"].removeprefix("rerun.archetypes."))
    names = rb.schema.names
    if "Points3D:positions" not in names or "message_log_time" not in names:
        continue
    def column(name):
        return rb.column(name).to_pylist() if name in names else [None] * rb.num_rows
    times = rb.column("message_log_time").cast(pa.int64()).to_pylist()
    rows = zip(times, column("Points3D:positions"), column("Points3D:colors"), column("CoordinateFrame:frame"))
    for t, p, c, frame in rows:
        points.setdefault(path, []).append({"t": t, "positions": p, "colors": c, "frame": frame})
json.dump({"archetypes": {k: sorted(v) for k, v in archetypes.items()}, "points": points}, sys.stdout)
"#;

/// Rerun's Python, or why there is none.
macro_rules! python_or_skip {
    () => {
        match rerun_python() {
            Ok(p) => p,
            Err(why) => {
                assert!(std::env::var_os("SWARM_REQUIRE_RERUN").is_none(), "SWARM_REQUIRE_RERUN is set, but {why}");
                eprintln!("skipped: {why}");
                return;
            }
        }
    };
}

/// The `rerun` CLI beside `py`.
fn cli(py: &Path) -> PathBuf {
    py.with_file_name("rerun")
}

fn has_rerun(py: &Path) -> bool {
    let check = format!("import importlib.metadata as m, rerun.chunk; assert m.version('rerun-sdk') == '{RERUN_SDK}'");
    quiet(Command::new(py).args(["-c", &check]), Duration::from_secs(60)).is_ok_and(|o| o.status.success())
        && cli(py).is_file()
}

/// A Python with rerun-sdk: `SWARM_RERUN_PYTHON`, or a venv under the target directory
/// (made once, reused while it has the right version).
fn rerun_python() -> Result<PathBuf, String> {
    support::python_with("SWARM_RERUN_PYTHON", "rerun-venv", &format!("rerun-sdk=={RERUN_SDK}"), has_rerun)
}

/// `rerun ARGS`, which must succeed.
fn rerun(py: &Path, args: &[&Path]) -> Output {
    let o = quiet(Command::new(cli(py)).args(args), LIMIT).unwrap();
    assert!(o.status.success(), "rerun {args:?} failed: {}", String::from_utf8_lossy(&o.stderr));
    o
}

/// `trajectory.csv` as {(step, entity): (px, py)}, and `est_px, est_py` of robot 0 by step.
type Positions = BTreeMap<(u64, String), (f64, f64)>;
fn trajectory(dir: &Path) -> (Positions, BTreeMap<u64, (f64, f64)>) {
    let csv = std::fs::read_to_string(dir.join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|c| *c == name).unwrap_or_else(|| panic!("no column {name}"));
    let (step, entity, px, py, ex, ey) =
        (col("step"), col("entity"), col("px"), col("py"), col("est_px"), col("est_py"));
    let (mut truth, mut estimate) = (BTreeMap::new(), BTreeMap::new());
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let k: u64 = f[step].parse().unwrap();
        truth.insert((k, f[entity].to_string()), (f[px].parse().unwrap(), f[py].parse().unwrap()));
        if f[entity] == "robot0" && !f[ex].is_empty() {
            estimate.insert(k, (f[ex].parse().unwrap(), f[ey].parse().unwrap()));
        }
    }
    (truth, estimate)
}

/// `plans.csv` as {(step, robot): positions}.
fn plans(dir: &Path) -> BTreeMap<(u64, u64), Vec<(f64, f64)>> {
    let csv = std::fs::read_to_string(dir.join("plans.csv")).unwrap();
    let mut out: BTreeMap<(u64, u64), Vec<(f64, f64)>> = BTreeMap::new();
    for l in csv.lines().skip(1) {
        let f: Vec<&str> = l.split(',').collect();
        out.entry((f[0].parse().unwrap(), f[1].parse().unwrap()))
            .or_default()
            .push((f[3].parse().unwrap(), f[4].parse().unwrap()));
    }
    out
}

/// A row's points as (x, y, z), each coordinate an f32 as Rerun holds it.
fn points(row: &Value) -> Vec<(f32, f32, f32)> {
    let v = |p: &Value, i: usize| p[i].as_f64().unwrap() as f32;
    row["positions"].as_array().unwrap().iter().map(|p| (v(p, 0), v(p, 1), v(p, 2))).collect()
}

/// The 2D points of the run, as the f32 (and z = 0) a `Points3D` holds.
fn as_f32(v: &[(f64, f64)]) -> Vec<(f32, f32, f32)> {
    v.iter().map(|&(x, y)| (x as f32, y as f32, 0.0)).collect()
}

#[test]
fn rerun_draws_the_robots_the_obstacle_the_estimate_and_the_plans() {
    let py = python_or_skip!();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("rerun");
    let _ = std::fs::remove_dir_all(&dir);
    let max_steps = format!("max_steps={STEPS}");
    let o = support::run(
        &["run", "configs/case4.toml", "--in-process", "--mcap", "--seed", "2", "--set", &max_steps],
        &dir,
    );
    assert!(o.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&o.stderr));
    let summary = support::summary(&dir);
    let (steps, robots, dt) =
        (summary["steps"].as_u64().unwrap(), summary["robots"].as_u64().unwrap(), summary["dt"].as_f64().unwrap());
    assert_eq!(steps, STEPS, "the run ended early");

    let (mcap, rrd) = (dir.join("run.mcap"), dir.join("run.rrd"));
    rerun(&py, &[Path::new("mcap"), Path::new("convert"), &mcap, Path::new("-o"), &rrd]);
    rerun(&py, &[Path::new("rrd"), Path::new("verify"), &rrd]);
    let script = dir.join("read_rrd.py");
    std::fs::write(&script, READ_RRD).unwrap();
    let o = quiet(Command::new(&py).arg(&script).arg(&rrd), LIMIT).unwrap();
    assert!(o.status.success(), "reading the RRD failed: {}", String::from_utf8_lossy(&o.stderr));
    let read: Value = serde_json::from_slice(&o.stdout).unwrap();
    let archetypes = &read["archetypes"];

    // Every state: the obstacle (1 point), the robots (one each), the estimate (its mean and
    // 48 points of its ellipse; none at the final state), each robot's plan (none at the final state).
    let (truth, estimate) = trajectory(&dir);
    let plans = plans(&dir);
    let drawn = |entity: &str| -> BTreeMap<u64, Vec<(f32, f32, f32)>> {
        let rows = read["points"][entity].as_array().unwrap_or_else(|| {
            panic!("Rerun draws no Points3D at {entity}; its entities and archetypes: {archetypes}")
        });
        let mut by_step = BTreeMap::new();
        for row in rows {
            let t = row["t"].as_u64().unwrap();
            let step = (t as f64 / 1e9 / dt).round() as u64;
            assert_eq!(t, (step as f64 * dt * 1e9).round() as u64, "{entity}: log time off the step grid");
            assert_eq!(row["frame"], serde_json::json!(["world"]), "{entity}, step {step}: frame");
            let p = points(row);
            let colors = row["colors"].as_array().map_or(0, Vec::len);
            assert_eq!(colors, p.len(), "{entity}, step {step}: a colour for every point");
            assert!(by_step.insert(step, p).is_none(), "{entity}: two rows at step {step}");
        }
        assert!(
            archetypes[entity].as_array().unwrap().iter().any(|a| a == "Points3D"),
            "{entity}: {}",
            archetypes[entity]
        );
        assert_eq!(by_step.len() as u64, steps + 1, "{entity}: a row for every state");
        by_step
    };
    let obstacle = drawn("/points/obstacle");
    let robots_drawn = drawn("/points/robots");
    let estimate_drawn = drawn("/points/estimate");
    let plans_drawn: Vec<_> = (0..robots).map(|r| drawn(&format!("/points/plan/robot{r}"))).collect();
    for k in 0..=steps {
        assert_eq!(obstacle[&k], as_f32(&[truth[&(k, "obstacle".into())]]), "the obstacle at step {k}");
        let want: Vec<(f64, f64)> = (0..robots).map(|r| truth[&(k, format!("robot{r}"))]).collect();
        assert_eq!(robots_drawn[&k], as_f32(&want), "the robots at step {k}");
        let est = &estimate_drawn[&k];
        match estimate.get(&k) {
            Some(&mean) => {
                assert_eq!(est.len(), 49, "the estimate at step {k}: its mean and 48 points of its ellipse");
                assert_eq!(est[0], as_f32(&[mean])[0], "the estimate's mean at step {k}");
            }
            None => assert!(est.is_empty(), "an estimate at step {k}, where trajectory.csv has none"),
        }
        for (r, drawn) in plans_drawn.iter().enumerate() {
            let want = plans.get(&(k, r as u64)).map(|p| as_f32(p)).unwrap_or_default();
            assert_eq!(drawn[&k], want, "robot {r}'s plan at step {k} against plans.csv");
        }
    }
    assert_eq!(estimate.len() as u64, steps, "trajectory.csv: robot 0's estimates");
    assert!(plans_drawn.iter().all(|p| p[&10].len() > 1), "no plan at step 10");
    // The step-10 numbers, spelled out: what a person would see in the viewer at that step.
    let (x, y) = truth[&(10, "robot1".into())];
    assert_eq!(robots_drawn[&10][1], (x as f32, y as f32, 0.0));
}
