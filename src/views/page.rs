//! `replay.html`: one self-contained, interactive page per run.
//!
//! The page is a template (`assets/replay.html`: vanilla JavaScript on
//! canvases, no library, no network) with the run's data inlined as JSON;
//! with several obstacles it also inlines `assets/replay-obstacles.js`, which
//! draws the others (the page of a one-obstacle run stays as it was), and with
//! a map `assets/replay-map.js`, which draws its walls and polygons (the page
//! of a run without one stays as it was).
//! The data come from the run directory alone (`trajectory.csv`,
//! `scenario.toml`, `summary.json`, and `plans.csv`, `particles.csv` and
//! `estimates.csv` when present), so `swarm plot RUN_DIR` can write the page again. The messages
//! of each step are replayed from the scenario's link models
//! ([`swarm_common::comm::replay_link_events`]): the link faults are
//! deterministic, so these are exactly the fates the robots' links decided.

use crate::rundir::{Entity, RunDir, exact_positions, lost_robots, map_outlines, num};
use anyhow::{Context, Result, bail, ensure};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::Path;
use swarm_common::comm::{Fate, replay_link_events};

/// The page template; `/*DATA*/` is replaced by the run's JSON.
const TEMPLATE: &str = include_str!("../../assets/replay.html");

/// Where the template takes [`OBSTACLES`] (a line of its own, removed with one obstacle).
const OBSTACLES_MARKER: &str = "/*OBSTACLES*/\n";

/// The code that draws every obstacle but obstacle 0 (which the template draws), and plots
/// the main robot against each; inlined only for a run with several.
const OBSTACLES: &str = include_str!("../../assets/replay-obstacles.js");

/// Where the template takes [`MAP`] (a line of its own, removed without a map).
const MAP_MARKER: &str = "/*MAP*/\n";

/// The code that draws the static map under everything else; inlined only for a run with one.
const MAP: &str = include_str!("../../assets/replay-map.js");

/// Decimals kept for positions, velocities and estimates (0.1 mm): the page
/// shows two, and the file stays small.
const DECIMALS: i32 = 4;

/// Writes the replay page of the run in `dir` to `out` (usually `dir/replay.html`).
pub fn write_replay(dir: &Path, out: &Path) -> Result<()> {
    let data = replay_data(dir).with_context(|| format!("reading the run in {}", dir.display()))?;
    let html = render(&data)?;
    crate::write_atomic(out, &html)
}

/// The page: the template with `data` inlined (and the code for several obstacles when
/// `data` has `obstacles`, for the map when it has `map`).
pub fn render(data: &Value) -> Result<String> {
    // `</` inside a <script> element would end it early.
    let json = serde_json::to_string(data)?.replace("</", "<\\/");
    ensure!(TEMPLATE.matches("/*DATA*/").count() == 1, "the replay template must hold one /*DATA*/ marker");
    ensure!(TEMPLATE.matches(OBSTACLES_MARKER).count() == 1, "the replay template must hold one /*OBSTACLES*/ line");
    ensure!(TEMPLATE.matches(MAP_MARKER).count() == 1, "the replay template must hold one /*MAP*/ line");
    let several = if data.get("obstacles").is_some() { OBSTACLES } else { "" };
    let map = if data.get("map").is_some() { MAP } else { "" };
    // The data last: they may hold any text, a marker too.
    Ok(TEMPLATE.replace(MAP_MARKER, map).replace(OBSTACLES_MARKER, several).replace("/*DATA*/", &json))
}

fn round(v: f64) -> f64 {
    let s = 10f64.powi(DECIMALS);
    (v * s).round() / s
}

/// One entity's columns, indexed by step (`None` where it has no row or the field is empty).
#[derive(Default)]
struct Track {
    fields: BTreeMap<&'static str, Vec<Option<f64>>>,
}

impl Track {
    /// `v` at `step` in column `key`.
    fn set(&mut self, key: &'static str, step: usize, v: Option<f64>) {
        let column = self.fields.entry(key).or_default();
        if column.len() <= step {
            column.resize(step + 1, None);
        }
        column[step] = v;
    }

    /// An estimate's mean and position covariance, under the keys the page reads them by.
    fn set_estimate(&mut self, step: usize, e: &crate::rundir::Estimate) {
        for (key, v) in ESTIMATE.into_iter().zip(e.mean.into_iter().chain(e.cov)) {
            self.set(key, step, Some(round(v)));
        }
    }
}

/// The columns of trajectory.csv the page draws, and their short names in the page's data.
const FIELDS: [(&str, &str); 7] =
    [("px", "px"), ("py", "py"), ("vx", "vx"), ("vy", "vy"), ("ux", "ux"), ("uy", "uy"), ("status", "status")];

/// The short names of an estimate's mean (px, py, vx, vy) and position covariance (xx, xy, yy)
/// in the page's data.
const ESTIMATE: [&str; 7] = ["ex", "ey", "evx", "evy", "cxx", "cxy", "cyy"];

/// The page's data for the run in `dir` (see the template for how it is drawn).
pub fn replay_data(dir: &Path) -> Result<Value> {
    let run = RunDir::new(dir);
    let s = run.scenario()?;
    let summary = run.summary()?;

    let traj_path = run.file("trajectory.csv");
    let t = run.trajectory()?;
    let entities = t.entities().with_context(|| format!("parsing {}", traj_path.display()))?;
    let (c_entity, c_fused) = (t.col("entity")?, t.col("fused")?);
    let cols: Vec<(usize, &str)> =
        FIELDS.iter().map(|(csv, short)| Ok((t.col(csv)?, *short))).collect::<Result<_>>()?;
    let steps = entities.iter().map(|&(step, _)| step + 1).max().unwrap_or(0);
    let (obstacles_n, robots_n) = (s.obstacle_list().len(), s.robot_count());
    let mut obstacles: Vec<Track> = (0..obstacles_n).map(|_| Track::default()).collect();
    let mut robots: Vec<Track> = (0..robots_n).map(|_| Track::default()).collect();
    for (i, (&(step, entity), row)) in entities.iter().zip(&t.rows).enumerate() {
        let line = i + 2;
        let track = match entity {
            Entity::Obstacle(j) if j < obstacles_n => &mut obstacles[j],
            Entity::Robot(r) if r < robots_n => &mut robots[r],
            _ => bail!("{} line {line}: unknown entity {:?}", traj_path.display(), row[c_entity]),
        };
        for &(c, short) in cols.iter().chain([(c_fused, "fused")].iter()) {
            let v = num(&row[c], &format!("{} line {line}: {}", traj_path.display(), t.names[c]))?;
            track.set(short, step, v.map(|v| if matches!(short, "status" | "fused") { v } else { round(v) }));
        }
    }
    // Each robot's estimate of obstacle 0 in its track (the page draws every robot's), and
    // the main robot's of each obstacle apart (drawn with several).
    let mut main_estimates: Vec<Track> = (0..obstacles_n).map(|_| Track::default()).collect();
    for (&(step, robot, obstacle), e) in &run.estimates(&t)? {
        let (step, robot, obstacle) = (step as usize, robot as usize, obstacle as usize);
        ensure!(robot < robots_n && obstacle < obstacles_n, "an estimate of robot {robot} of obstacle {obstacle}");
        if obstacle == 0 {
            robots[robot].set_estimate(step, e);
        }
        if robot == 0 {
            main_estimates[obstacle].set_estimate(step, e);
        }
    }
    let track_json = |tr: &Track, keys: &[&str]| -> Value {
        let mut m = serde_json::Map::new();
        for k in keys {
            let mut v = tr.fields.get(k).cloned().unwrap_or_default();
            v.resize(steps, None);
            m.insert((*k).to_string(), json!(v));
        }
        Value::Object(m)
    };
    let robot_keys: Vec<&str> = FIELDS.iter().map(|(_, s)| *s).chain(ESTIMATE).chain(["fused"]).collect();
    let obstacle_keys = ["px", "py", "vx", "vy"];

    let lost = lost_robots(&summary);

    // Where every robot was at each step, at full precision, for the messages' replay.
    let exact = exact_positions(&t, steps, robots_n, &lost)?;
    let mut comm: Vec<Vec<u64>> = vec![Vec::new(); steps];
    for e in replay_link_events(&s.comm, s.seed, &exact) {
        let fate = match e.fate {
            Fate::OnTime => 0,
            Fate::Delayed => 1,
            Fate::Dropped => 2,
            Fate::TooLate => 3,
        };
        if let Some(list) = comm.get_mut(e.step as usize) {
            list.extend([e.from.into(), e.to.into(), e.taken, fate]);
        }
    }

    // plans[robot][step] = [x1, y1, x2, y2, ...] (empty where none); particles {step: [x1, y1, ...]}.
    let mut plans = vec![vec![Vec::new(); steps]; robots_n];
    for ((step, robot), ps) in run.plans()? {
        if let Some(slot) = plans.get_mut(robot as usize).and_then(|p| p.get_mut(step as usize)) {
            *slot = ps.iter().flat_map(|&(x, y)| [round(x), round(y)]).collect();
        }
    }
    let particles: BTreeMap<u64, Vec<f64>> = run
        .particles()?
        .into_iter()
        .map(|(step, ps)| (step, ps.iter().flat_map(|&(x, y)| [round(x), round(y)]).collect()))
        .collect();
    let sensors: Vec<String> = s.sensors().iter().map(|m| format!("{:?}", m.kind).to_lowercase()).collect();
    let mut data = json!({
        "name": s.name,
        "label": s.output.label,
        "seed": s.seed,
        "dt": s.dt,
        "D": s.safe_distance_of(0),
        "goal": s.main.goal,
        "steps": steps,
        "robots": robots_n,
        "sensors": sensors,
        "palette": crate::views::plot::ROBOT_COLORS,
        "lost": lost,
        "complete": summary.complete,
        "robot": robots.iter().map(|r| track_json(r, &robot_keys)).collect::<Vec<_>>(),
        "plans": plans,
        "particles": particles,
        "comm": comm,
        "comm_total": summary.comm.total,
    });
    if obstacles_n == 1 {
        data["obstacle"] = track_json(&obstacles[0], &obstacle_keys);
    } else {
        // Obstacle j's track, its D (m) and the main robot's estimate of it, by id.
        data["obstacles"] = obstacles.iter().map(|o| track_json(o, &obstacle_keys)).collect();
        data["Ds"] = (0..obstacles_n).map(|j| s.safe_distance_of(j)).collect();
        data["estimates"] = main_estimates.iter().map(|e| track_json(e, &["ex", "ey", "cxx", "cxy", "cyy"])).collect();
    }
    let map = map_outlines(&s);
    if !map.is_empty() {
        // Each shape's vertices, m: [x1, y1, x2, y2, ...] (see rundir::map_outlines).
        data["map"] =
            map.iter().map(|v| v.iter().flat_map(|&(x, y)| [round(x), round(y)]).collect::<Vec<_>>()).collect();
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_common::math::{cbrt, powf};

    fn rgb(hex: &str) -> [f64; 3] {
        let v = u32::from_str_radix(&hex[1..], 16).unwrap();
        [(v >> 16) as f64, ((v >> 8) & 255) as f64, (v & 255) as f64]
    }
    fn linear(c: f64) -> f64 {
        let c = c / 255.0;
        if c <= 0.04045 { c / 12.92 } else { powf((c + 0.055) / 1.055, 2.4) }
    }
    fn luminance(c: [f64; 3]) -> f64 {
        0.2126 * linear(c[0]) + 0.7152 * linear(c[1]) + 0.0722 * linear(c[2])
    }
    fn lab(c: [f64; 3]) -> [f64; 3] {
        let [r, g, b] = c.map(linear);
        let x = (0.4124 * r + 0.3576 * g + 0.1805 * b) / 0.95047;
        let y = 0.2126 * r + 0.7152 * g + 0.0722 * b;
        let z = (0.0193 * r + 0.1192 * g + 0.9505 * b) / 1.08883;
        let f = |t: f64| if t > 0.008856 { cbrt(t) } else { 7.787 * t + 16.0 / 116.0 };
        [116.0 * f(y) - 16.0, 500.0 * (f(x) - f(y)), 200.0 * (f(y) - f(z))]
    }

    #[test]
    fn palette_keeps_contrast_on_white_and_colours_apart() {
        for c in crate::views::plot::ROBOT_COLORS {
            let ratio = 1.05 / (luminance(rgb(c)) + 0.05);
            assert!(ratio >= 4.5, "{c}: contrast {ratio:.2} against white is below WCAG AA (4.5)");
        }
        let palette = crate::views::plot::ROBOT_COLORS;
        for (i, a) in palette.iter().enumerate() {
            for b in &palette[i + 1..] {
                let (la, lb) = (lab(rgb(a)), lab(rgb(b)));
                let d = ((la[0] - lb[0]).powi(2) + (la[1] - lb[1]).powi(2) + (la[2] - lb[2]).powi(2)).sqrt();
                assert!(d >= 27.0, "{a} and {b} are only {d:.1} apart (CIE76)");
            }
        }
    }

    #[test]
    fn the_code_for_several_obstacles_is_inlined_only_with_several() {
        let one = render(&json!({"obstacle": {}})).unwrap();
        assert!(!one.contains("/*OBSTACLES*/") && !one.contains("obstacleOf"));
        // Exactly the template without its marker line: the page of a one-obstacle run is as before.
        assert_eq!(
            one,
            TEMPLATE.replace(MAP_MARKER, "").replace(OBSTACLES_MARKER, "").replace("/*DATA*/", r#"{"obstacle":{}}"#)
        );
        let several = render(&json!({"obstacles": [{}, {}], "name": "/*DATA*/ /*OBSTACLES*/"})).unwrap();
        assert_eq!(several.matches("function obstacleOf(").count(), 1);
        assert!(several.find("D.obstacle = D.obstacles[0]").unwrap() < several.rfind("\ncomputeBounds();").unwrap());
        assert!(several.contains(r#""name":"/*DATA*/ /*OBSTACLES*/""#), "a marker in the data is data");
        // Its own text inlined into a <script> element: nothing that would end it or take the data.
        assert!(!OBSTACLES.to_lowercase().contains("</script") && !OBSTACLES.contains("/*DATA*/"));
        assert!(OBSTACLES.ends_with('\n'));
    }

    #[test]
    fn the_code_for_the_map_is_inlined_only_with_one_and_before_the_obstacles() {
        let open = render(&json!({"obstacles": [{}, {}]})).unwrap();
        assert!(!open.contains("/*MAP*/") && !open.contains("function mapShape("));
        // Without a map: exactly the page as before the map was drawn (the marker line gone).
        assert_eq!(open, render(&json!({"obstacles": [{}, {}]})).unwrap());
        assert_eq!(
            open,
            TEMPLATE
                .replace(MAP_MARKER, "")
                .replace(OBSTACLES_MARKER, OBSTACLES)
                .replace("/*DATA*/", r#"{"obstacles":[{},{}]}"#)
        );
        let map = render(&json!({"obstacles": [{}, {}], "map": [[0, 0, 1, 0, 1, 1]]})).unwrap();
        assert_eq!(map.matches("function mapShape(").count(), 1);
        // It wraps the functions before the obstacles' code does (their obstacles go over the
        // map), and both before the page starts.
        let (at_map, at_obstacles) =
            (map.find("const gridWithoutMap = grid").unwrap(), map.find("const gridAlone = grid").unwrap());
        assert!(at_map < at_obstacles && at_obstacles < map.rfind("\ncomputeBounds();").unwrap());
        let one = render(&json!({"obstacle": {}, "map": []})).unwrap();
        assert!(one.contains("function mapShape(") && !one.contains("function obstacleOf("));
        assert!(
            !MAP.to_lowercase().contains("</script") && !MAP.contains("/*DATA*/") && !MAP.contains("/*OBSTACLES*/")
        );
        assert!(MAP.ends_with('\n'));
    }

    #[test]
    fn the_data_hold_the_map_as_each_shapes_vertices_and_nothing_without_one() {
        let tmp = crate::TempDir::new("swarm-page", "map").unwrap();
        let mut s = crate::load_scenario(None).unwrap();
        let write = |s: &swarm_common::config::Scenario| {
            std::fs::write(tmp.join("scenario.toml"), toml::to_string(s).unwrap()).unwrap();
            let summary = swarm_world::record::Recorder::new(s).summary(&swarm_world::World::new(s), true);
            std::fs::write(tmp.join("summary.json"), serde_json::to_string(&summary).unwrap()).unwrap();
            std::fs::write(
                tmp.join("trajectory.csv"),
                format!(
                    "{}0,0,obstacle,75,-20,0,8,,,,,,,,,,,,\n0,0,robot0,150,0,0,0,,,,,,,,,,,,\n",
                    swarm_world::record::TRAJECTORY_HEADER
                ),
            )
            .unwrap();
            replay_data(tmp.path()).unwrap()
        };
        assert!(write(&s).get("map").is_none(), "no map, no map in the data");
        s.map.walls.push(swarm_common::config::Wall { from: [0.0, 0.0], to: [10.0, 0.0], thickness: 1.0 / 3.0 });
        s.map.walls.push(swarm_common::config::Wall { from: [0.0, 5.0], to: [0.0, 9.0], thickness: 0.0 });
        let data = write(&s);
        // Rounded to the page's 4 decimals.
        let t = 0.1667;
        assert_eq!(data["map"], json!([[0.0, -t, 10.0, -t, 10.0, t, 0.0, t], [0.0, 5.0, 0.0, 9.0]]));
    }

    #[test]
    fn data_cannot_end_the_script_early() {
        let html = render(&json!({"name": "</script><b>x"})).unwrap();
        assert!(!html.contains("</script><b>"));
        assert!(html.contains("<\\/script><b>x"));
    }
}
