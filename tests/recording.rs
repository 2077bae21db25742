//! `run.mcap`, read back with the `mcap` crate: its channels, message counts
//! and values against the run's own `trajectory.csv` and `summary.json`.

mod support;

use foxglove::Decode;
use foxglove::messages::{PoseInFrame, PosesInFrame, SceneUpdate};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use swarm_common::math::hypot;

fn record(dir: &Path, multi_process: bool) {
    let _ = std::fs::remove_dir_all(dir);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_swarm"));
    cmd.args(["run", "configs/case4.toml", "--mcap", "--seed", "2", "--out"]).arg(dir);
    if !multi_process {
        cmd.arg("--in-process");
    }
    for set in ["comm.drop_probability=0.3", "comm.delay_steps=1", "output.particle_steps=[10, 30]"] {
        cmd.args(["--set", set]);
    }
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// trajectory.csv's value of `column` for `entity` at `step`.
fn csv_value(dir: &Path, step: u64, entity: &str, column: &str) -> f64 {
    let csv = std::fs::read_to_string(dir.join("trajectory.csv")).unwrap();
    let col = csv.lines().next().unwrap().split(',').position(|c| c == column).unwrap();
    let line = csv.lines().find(|l| l.starts_with(&format!("{step},")) && l.split(',').nth(2) == Some(entity)).unwrap();
    line.split(',').nth(col).unwrap().parse().unwrap()
}

#[test]
fn the_recording_holds_every_step_and_the_values_of_the_run() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("recording");
    record(&dir, false);
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let steps = summary["steps"].as_u64().unwrap();
    let dt = summary["dt"].as_f64().unwrap();

    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut schemas: BTreeMap<String, String> = BTreeMap::new();
    let mut fates: BTreeMap<String, u64> = BTreeMap::new();
    let mut checked = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        *counts.entry(topic.clone()).or_default() += 1;
        if let Some(s) = &m.channel.schema {
            schemas.insert(topic.clone(), s.name.clone());
        }
        // The log time is the step's simulated time.
        let step = (m.log_time as f64 / 1e9 / dt).round() as u64;
        assert_eq!(m.log_time, (step as f64 * dt * 1e9).round() as u64, "{topic}: log time off the step grid");
        match topic.as_str() {
            "/truth/robot0" if step == 10 => {
                let p = PoseInFrame::decode(&m.data[..]).unwrap().pose.unwrap().position.unwrap();
                assert_eq!((p.x, p.y), (csv_value(&dir, 10, "robot0", "px"), csv_value(&dir, 10, "robot0", "py")));
                checked += 1;
            }
            "/estimate/robot0" if step == 10 => {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(v["mean"]["px"].as_f64().unwrap(), csv_value(&dir, 10, "robot0", "est_px"));
                assert_eq!(v["cov"]["xy"].as_f64().unwrap(), csv_value(&dir, 10, "robot0", "est_cxy"));
                checked += 1;
            }
            "/plan/robot1" if step == 10 => {
                let plan = PosesInFrame::decode(&m.data[..]).unwrap();
                let csv = std::fs::read_to_string(dir.join("plans.csv")).unwrap();
                let want: Vec<(f64, f64)> = csv
                    .lines()
                    .filter(|l| l.starts_with("10,1,"))
                    .map(|l| {
                        let f: Vec<&str> = l.split(',').collect();
                        (f[3].parse().unwrap(), f[4].parse().unwrap())
                    })
                    .collect();
                let got: Vec<(f64, f64)> =
                    plan.poses.iter().map(|p| p.position.as_ref().map(|v| (v.x, v.y)).unwrap()).collect();
                assert!(!want.is_empty());
                assert_eq!(got, want, "robot 1's step-10 plan against plans.csv");
                checked += 1;
            }
            "/scene" => {
                let update = SceneUpdate::decode(&m.data[..]).unwrap();
                assert!(update.entities.iter().any(|e| e.id == "obstacle"), "step {step}: no obstacle in the scene");
            }
            "/comm" => {
                let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(v["step"].as_u64(), Some(step), "/comm at the wrong time");
                for e in v["events"].as_array().unwrap() {
                    assert!(e["taken"].as_u64().unwrap() <= step);
                    *fates.entry(e["fate"].as_str().unwrap().to_string()).or_default() += 1;
                }
            }
            _ => {}
        }
    }
    assert_eq!(checked, 3, "the step-10 messages were not all found");
    let robots = summary["robots"].as_u64().unwrap();
    let states = steps + 1; // the final state too
    assert_eq!(counts["/truth/obstacle"], states);
    assert_eq!(counts["/scene"], states);
    for r in 0..robots {
        assert_eq!(counts[&format!("/truth/robot{r}")], states, "robot {r}");
        assert_eq!(counts[&format!("/estimate/robot{r}")], steps, "robot {r}");
        assert_eq!(counts[&format!("/plan/robot{r}")], steps, "robot {r}");
    }
    assert_eq!(counts["/comm"], steps);
    // The point clouds Rerun draws (tests/rerun.rs checks their points): one at every state.
    for topic in ["/points/obstacle", "/points/robots", "/points/estimate"] {
        assert_eq!(counts[topic], states, "{topic}");
        assert_eq!(schemas[topic], "foxglove.PointCloud", "{topic}");
    }
    for r in 0..robots {
        assert_eq!(counts[&format!("/points/plan/robot{r}")], states, "robot {r}");
    }
    assert_eq!(counts["/particles"], 2);
    assert_eq!(schemas["/scene"], "foxglove.SceneUpdate");
    assert_eq!(schemas["/truth/robot0"], "foxglove.PoseInFrame");
    assert_eq!(schemas["/plan/robot0"], "foxglove.PosesInFrame");
    // The messages' fates are the links' own counts.
    let total = &summary["comm"]["total"];
    let n = |k: &str| fates.get(k).copied().unwrap_or(0);
    assert_eq!(n("on_time") + n("delayed"), total["delivered"].as_u64().unwrap());
    assert_eq!(n("delayed"), total["delayed"].as_u64().unwrap());
    assert_eq!(n("dropped"), total["dropped"].as_u64().unwrap());
    assert_eq!(n("too_late"), total["too_late"].as_u64().unwrap());
    assert!(n("dropped") > 0 && n("delayed") > 0, "{fates:?}");

    // The scenario is in the metadata, as the run resolved it.
    let scenario = std::fs::read_to_string(dir.join("scenario.toml")).unwrap();
    let mut found = false;
    for r in mcap::read::LinearReader::new(&bytes).unwrap() {
        if let mcap::records::Record::Metadata(m) = r.unwrap()
            && m.name == "scenario"
        {
            assert_eq!(m.metadata["toml"], scenario);
            assert_eq!(m.metadata["seed"], "2");
            found = true;
        }
    }
    assert!(found, "no scenario metadata");
}

#[test]
fn the_recording_is_the_same_in_one_process_or_many() {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("recording-modes");
    record(&root.join("in"), false);
    record(&root.join("multi"), true);
    let a = std::fs::read(root.join("in/run.mcap")).unwrap();
    let b = std::fs::read(root.join("multi/run.mcap")).unwrap();
    assert!(a.len() > 10_000);
    assert!(a == b, "run.mcap differs between one process and many");
}

/// The little-endian (x, y) of each 16-byte point of a `PointCloud` (see src/views/recording.rs).
fn cloud_points(data: &[u8]) -> Vec<(f32, f32)> {
    let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    data.chunks(16).map(|p| (f(&p[0..4]), f(&p[4..8]))).collect()
}

#[test]
fn a_recording_of_several_obstacles_has_each_its_truth_estimates_circle_and_point() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("recording-crossing3");
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_swarm"))
        .args(["run", "configs/crowd/crossing3.toml", "--in-process", "--mcap", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let (steps, dt) = (summary["steps"].as_u64().unwrap(), summary["dt"].as_f64().unwrap());
    let robots = summary["robots"].as_u64().unwrap();
    let ds: Vec<f64> =
        summary["obstacles"].as_array().unwrap().iter().map(|o| o["safe_distance_m"].as_f64().unwrap()).collect();
    assert_eq!(ds, [10.0, 10.0, 8.0]);
    // estimates.csv: (step, robot, obstacle) -> (px, cxy).
    let csv = std::fs::read_to_string(dir.join("estimates.csv")).unwrap();
    let mut want: BTreeMap<(u64, u64, u64), (f64, f64)> = BTreeMap::new();
    for l in csv.lines().skip(1) {
        let f: Vec<&str> = l.split(',').collect();
        want.insert(
            (f[0].parse().unwrap(), f[1].parse().unwrap(), f[2].parse().unwrap()),
            (f[3].parse().unwrap(), f[8].parse().unwrap()),
        );
    }
    assert!((0..3).all(|j| want.keys().any(|k| k.1 == 0 && k.2 == j)), "the main robot saw every obstacle");

    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut got: BTreeMap<(u64, u64, u64), (f64, f64)> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        *counts.entry(topic.clone()).or_default() += 1;
        let step = (m.log_time as f64 / 1e9 / dt).round() as u64;
        if let Some(rest) = topic.strip_prefix("/estimate/robot") {
            let (r, j) = rest.split_once("/obstacle").unwrap_or_else(|| panic!("{topic}: no obstacle in the topic"));
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            assert_eq!(v["step"].as_u64(), Some(step), "{topic}");
            let key = (step, r.parse().unwrap(), j.parse().unwrap());
            got.insert(key, (v["mean"]["px"].as_f64().unwrap(), v["cov"]["xy"].as_f64().unwrap()));
        }
        match topic.as_str() {
            "/scene" => {
                let update = SceneUpdate::decode(&m.data[..]).unwrap();
                for (j, d) in ds.iter().enumerate() {
                    let e = update.entities.iter().find(|e| e.id == format!("obstacle/{j}"));
                    let e = e.unwrap_or_else(|| panic!("step {step}: no obstacle/{j} in the scene"));
                    let truth = (
                        csv_value(&dir, step, &format!("obstacle{j}"), "px"),
                        csv_value(&dir, step, &format!("obstacle{j}"), "py"),
                    );
                    let c = e.spheres[0].pose.as_ref().unwrap().position.as_ref().unwrap();
                    assert_eq!((c.x, c.y), truth, "step {step}: obstacle {j}");
                    // Its safety circle: its own D.
                    for p in &e.lines[0].points {
                        assert!((hypot(p.x - c.x, p.y - c.y) - d).abs() < 1e-9, "step {step}: obstacle {j}'s circle");
                    }
                    assert_eq!(e.texts[0].text, format!("obstacle {j}"));
                }
                assert!(update.entities.iter().all(|e| e.id != "obstacle"), "step {step}: the one-obstacle entity");
                if step < steps {
                    for j in 0..3 {
                        let id = format!("estimate/0/{j}");
                        assert_eq!(
                            update.entities.iter().any(|e| e.id == id),
                            want.contains_key(&(step, 0, j)),
                            "step {step}: {id} against estimates.csv"
                        );
                    }
                }
            }
            "/points/obstacle" => {
                let cloud = foxglove::messages::PointCloud::decode(&m.data[..]).unwrap();
                let truth: Vec<(f32, f32)> = (0..3)
                    .map(|j| {
                        let e = format!("obstacle{j}");
                        (csv_value(&dir, step, &e, "px") as f32, csv_value(&dir, step, &e, "py") as f32)
                    })
                    .collect();
                assert_eq!(cloud_points(&cloud.data), truth, "step {step}: the obstacles' points");
            }
            "/points/estimate" => {
                let cloud = foxglove::messages::PointCloud::decode(&m.data[..]).unwrap();
                let seen = (0..3).filter(|&j| want.contains_key(&(step, 0, j))).count();
                assert_eq!(
                    cloud_points(&cloud.data).len(),
                    49 * seen,
                    "step {step}: a mean and 48 points per estimate"
                );
            }
            _ => {}
        }
    }
    assert_eq!(got, want, "the /estimate/robot<K>/obstacle<J> messages against estimates.csv");
    let states = steps + 1;
    for j in 0..3 {
        assert_eq!(counts[&format!("/truth/obstacle{j}")], states, "obstacle {j}");
    }
    for topic in ["/truth/obstacle", "/estimate/robot0"] {
        assert!(!counts.contains_key(topic), "{topic}: the one-obstacle topic");
    }
    for r in 0..robots {
        assert_eq!(counts[&format!("/truth/robot{r}")], states, "robot {r}");
    }
    assert_eq!((counts["/scene"], counts["/points/obstacle"], counts["/points/estimate"]), (states, states, states));
}

#[test]
fn a_recording_with_a_map_holds_it_once_at_the_start_for_the_whole_run() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("recording-corridor");
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_swarm"))
        .args(["run", "configs/crowd/corridor.toml", "--in-process", "--mcap", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
    let walls = support::map_of(&dir);
    assert_eq!(walls.len(), 4);
    assert!(walls.iter().all(|w| w.len() == 4), "each wall a rectangle: {walls:?}");
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        *counts.entry(topic.clone()).or_default() += 1;
        match topic.as_str() {
            "/map" => {
                assert_eq!(m.log_time, 0, "the map is logged at the start");
                assert_eq!(m.channel.schema.as_ref().unwrap().name, "foxglove.SceneUpdate");
                let update = SceneUpdate::decode(&m.data[..]).unwrap();
                assert_eq!(update.entities.len(), 1);
                let e = &update.entities[0];
                assert_eq!((e.id.as_str(), e.frame_id.as_str()), ("map", "world"));
                let life = e.lifetime.as_ref().unwrap();
                assert_eq!((life.sec(), life.nsec()), (0, 0), "a lifetime of 0: it stays until replaced");
                // Each wall: two triangles over its rectangle, and its closed outline.
                assert_eq!(e.triangles.len(), walls.len());
                for (t, wall) in e.triangles.iter().zip(&walls) {
                    assert_eq!(t.points.len(), 6);
                    for p in &t.points {
                        assert!(wall.iter().any(|v| v.0 == p.x && v.1 == p.y), "{p:?} is no corner of {wall:?}");
                    }
                    let c = t.color.as_ref().unwrap();
                    assert!(c.r == c.g && c.g == c.b && c.r > 0.3 && c.r < 0.9 && c.a == 1.0, "grey: {c:?}");
                }
                let area: f64 = e
                    .triangles
                    .iter()
                    .flat_map(|t| t.points.chunks(3))
                    .map(|p| {
                        0.5 * ((p[1].x - p[0].x) * (p[2].y - p[0].y) - (p[2].x - p[0].x) * (p[1].y - p[0].y)).abs()
                    })
                    .sum();
                // Two sides 170 m long and the cross wall's two pieces of 24 m, all 0.5 m thick.
                assert!((area - 0.5 * (2.0 * 170.0 + 2.0 * 24.0)).abs() < 1e-9, "{area}");
                assert_eq!(e.lines.len(), walls.len());
                for (l, wall) in e.lines.iter().zip(&walls) {
                    let got: Vec<(f64, f64)> = l.points.iter().map(|p| (p.x, p.y)).collect();
                    let closed: Vec<(f64, f64)> = wall.iter().chain(&wall[..1]).copied().collect();
                    assert_eq!(got, closed);
                }
            }
            "/points/map" => {
                assert_eq!(m.log_time, 0);
                let cloud = foxglove::messages::PointCloud::decode(&m.data[..]).unwrap();
                let points = cloud_points(&cloud.data);
                // Every point on a wall's outline (as float32), every wall's corners among them.
                let on_outline = |p: &(f32, f32)| {
                    walls.iter().any(|w| {
                        (0..4).any(|i| {
                            let (a, b) = (w[i], w[(i + 1) % 4]);
                            let (px, py) = (f64::from(p.0), f64::from(p.1));
                            let cross = (b.0 - a.0) * (py - a.1) - (b.1 - a.1) * (px - a.0);
                            let within = (px - a.0) * (b.0 - a.0) + (py - a.1) * (b.1 - a.1);
                            let len2 = (b.0 - a.0).powi(2) + (b.1 - a.1).powi(2);
                            cross.abs() / len2.sqrt() < 1e-4 && within >= -1e-4 && within <= len2 + 1e-4
                        })
                    })
                };
                assert!(points.iter().all(on_outline), "a /points/map point off the walls");
                for v in walls.iter().flatten() {
                    assert!(points.contains(&(v.0 as f32, v.1 as f32)), "corner {v:?} missing");
                }
                // The walls' 2 x (2 x 170 + 2 x 24) + 8 x 0.5 m of outline, 0.25 m apart at most.
                assert!(points.len() >= 3120, "{} points", points.len());
            }
            _ => {}
        }
    }
    assert_eq!((counts["/map"], counts["/points/map"]), (1, 1), "the map once");
    assert_eq!(counts["/scene"], read_steps(&dir) + 1);
}

fn read_steps(dir: &Path) -> u64 {
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    summary["steps"].as_u64().unwrap()
}

#[test]
fn a_recording_without_a_map_has_no_map_topics() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("recording-open");
    let _ = std::fs::remove_dir_all(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_swarm"))
        .args(["run", "configs/case4.toml", "--in-process", "--mcap", "--set", "max_steps=5", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "swarm run failed: {}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(dir.join("run.mcap")).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let topics: Vec<&str> = summary.channels.values().map(|c| c.topic.as_str()).collect();
    assert!(topics.contains(&"/scene") && !topics.iter().any(|t| t.contains("map")), "{topics:?}");
}
