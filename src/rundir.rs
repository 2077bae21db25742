//! The files of a finished run directory, read back typed ([`RunDir`]): the
//! summary, the resolved scenario, `trajectory.csv` as a table with each row's
//! [`Entity`], every robot's [`Estimates`] of every obstacle, the plans, the
//! particle snapshots, every robot's exact positions for replaying message
//! fates from the link models, and the static map's outlines
//! ([`map_outlines`]). The figures, the replay page, the recording, sweeps,
//! shards and `swarm replay` all read runs through here.

use anyhow::{Context, Result, ensure};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use swarm_common::config::Scenario;
use swarm_world::record::Summary;

/// A run directory (of `swarm run`, a sweep, a study or a Zenoh world), read typed.
#[derive(Debug, Clone)]
pub struct RunDir {
    dir: PathBuf,
}

impl RunDir {
    /// The run directory `dir` (nothing is read yet).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        RunDir { dir: dir.into() }
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// `name` inside the directory.
    pub fn file(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// `summary.json`.
    pub fn summary(&self) -> Result<Summary> {
        let path = self.file("summary.json");
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))
    }

    /// `summary.json` when it is there, readable and of a complete run.
    pub fn complete_summary(&self) -> Option<Summary> {
        self.summary().ok().filter(|s| s.complete)
    }

    /// The resolved `scenario.toml`, exactly as the run wrote it.
    pub fn scenario_text(&self) -> Result<String> {
        let path = self.file("scenario.toml");
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))
    }

    /// The resolved scenario the run ran (`scenario.toml`).
    pub fn scenario(&self) -> Result<Scenario> {
        let path = self.file("scenario.toml");
        toml::from_str(&self.scenario_text()?).with_context(|| format!("parsing {}", path.display()))
    }

    /// The resolved scenario, or `None` when the directory has no `scenario.toml`.
    pub fn scenario_if_any(&self) -> Result<Option<Scenario>> {
        if self.file("scenario.toml").exists() { self.scenario().map(Some) } else { Ok(None) }
    }

    /// `trajectory.csv` as a table.
    pub fn trajectory(&self) -> Result<Table> {
        Table::read(&self.file("trajectory.csv"))
    }

    /// Every robot's estimate of every obstacle it had seen: `estimates.csv`
    /// when the run wrote one (several obstacles), else the `est_*` columns of
    /// `trajectory` (this run's trajectory.csv; they hold obstacle 0).
    ///
    /// When the robots tracked (`tracks.csv`), each robot's confirmed track
    /// that the scoring matches to obstacle j at a step (the optimal one-to-one
    /// assignment within c = 10 m) is its estimate of obstacle j there; a false
    /// track is not drawn.
    pub fn estimates(&self, trajectory: &Table) -> Result<Estimates> {
        let tracks = self.file("tracks.csv");
        if tracks.exists() {
            let t = Table::read(&tracks)?;
            let all = read_estimates(&t, "track").with_context(|| format!("parsing {}", tracks.display()))?;
            return matched_tracks(&all, trajectory);
        }
        let path = self.file("estimates.csv");
        if path.exists() {
            let t = Table::read(&path)?;
            read_estimates(&t, "obstacle").with_context(|| format!("parsing {}", path.display()))
        } else {
            let path = self.file("trajectory.csv");
            read_estimates(trajectory, "").with_context(|| format!("parsing the est_* columns of {}", path.display()))
        }
    }

    /// `plans.csv` (empty when the run has none).
    pub fn plans(&self) -> Result<Plans> {
        read_plans(&self.dir)
    }

    /// `particles.csv` as {step: positions} (empty when the run has none).
    pub fn particles(&self) -> Result<BTreeMap<u64, Vec<(f64, f64)>>> {
        read_particles(&self.dir)
    }
}

/// A CSV file as its header and rows of fields.
pub struct Table {
    /// The header's column names.
    pub names: Vec<String>,
    /// Every row's fields (as many as the header has).
    pub rows: Vec<Vec<String>>,
}

impl Table {
    /// Reads `path`; a row with more or fewer fields than the header is an error naming its line.
    pub fn read(path: &Path) -> Result<Table> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Table::parse(&text, &path.display().to_string())
    }

    /// The CSV `text` of the file named `name` (in errors).
    pub fn parse(text: &str, name: &str) -> Result<Table> {
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let names: Vec<String> = lines
            .next()
            .with_context(|| format!("{name} is empty"))?
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        let mut rows = Vec::new();
        for (i, l) in lines.enumerate() {
            let row: Vec<String> = l.split(',').map(|s| s.trim().to_string()).collect();
            ensure!(
                row.len() == names.len(),
                "{name} line {}: {} fields where the header has {}",
                i + 2,
                row.len(),
                names.len()
            );
            rows.push(row);
        }
        Ok(Table { names, rows })
    }

    /// The index of column `name`.
    pub fn col(&self, name: &str) -> Result<usize> {
        self.names.iter().position(|n| n == name).with_context(|| format!("no `{name}` column"))
    }

    /// The step and [`Entity`] of every row of trajectory.csv, in row order; a
    /// step that is not a number or an unknown entity is an error naming its line.
    pub fn entities(&self) -> Result<Vec<(usize, Entity)>> {
        let (c_step, c_entity) = (self.col("step")?, self.col("entity")?);
        self.rows
            .iter()
            .enumerate()
            .map(|(i, row)| {
                let line = i + 2;
                let step = &row[c_step];
                let step = step.parse().with_context(|| format!("line {line}: step {step:?} is not a step number"))?;
                let e = &row[c_entity];
                Ok((step, Entity::parse(e).with_context(|| format!("line {line}: unknown entity {e:?}"))?))
            })
            .collect()
    }
}

/// Who a row of trajectory.csv is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Entity {
    /// Obstacle `j`: `obstacle` when the run has one, `obstacle0`, `obstacle1`, ... with several.
    Obstacle(usize),
    /// Robot `r` (`robot<r>`; 0 is the main robot).
    Robot(usize),
}

impl Entity {
    /// The entity named `name`, if it is one.
    pub fn parse(name: &str) -> Option<Entity> {
        let index = |digits: &str| {
            (!digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit())).then(|| digits.parse().ok()).flatten()
        };
        match name.strip_prefix("obstacle") {
            Some("") => Some(Entity::Obstacle(0)),
            Some(j) => index(j).map(Entity::Obstacle),
            None => name.strip_prefix("robot").and_then(index).map(Entity::Robot),
        }
    }
}

/// The name of obstacle `j` of a run with `count` obstacles, in trajectory.csv and
/// in the recording's topics: `obstacle` when it is the only one, else `obstacle<j>`.
pub fn obstacle_name(j: usize, count: usize) -> String {
    if count == 1 { "obstacle".into() } else { format!("obstacle{j}") }
}

/// A robot's estimate of one obstacle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Mean position (m) and velocity (m/s): px, py, vx, vy.
    pub mean: [f64; 4],
    /// Position covariance xx, xy, yy, m^2.
    pub cov: [f64; 3],
}

/// Every robot's estimate of every obstacle it had seen, by (step, robot, obstacle).
pub type Estimates = BTreeMap<(u64, u32, u32), Estimate>;

/// Robot by robot and step, the tracks of `tracks` (keyed by track id) matched to the true
/// obstacles of `trajectory`, keyed by obstacle id.
fn matched_tracks(tracks: &Estimates, trajectory: &Table) -> Result<Estimates> {
    let (c_step, c_entity, c_px, c_py) =
        (trajectory.col("step")?, trajectory.col("entity")?, trajectory.col("px")?, trajectory.col("py")?);
    let mut truth: BTreeMap<u64, BTreeMap<usize, swarm_common::Vec2>> = BTreeMap::new();
    for row in &trajectory.rows {
        if let Some(Entity::Obstacle(j)) = Entity::parse(&row[c_entity]) {
            let (Ok(step), Some(x), Some(y)) =
                (row[c_step].parse::<u64>(), num(&row[c_px], "px")?, num(&row[c_py], "py")?)
            else {
                continue;
            };
            truth.entry(step).or_default().insert(j, swarm_common::Vec2::new(x, y));
        }
    }
    let mut by_robot_step: BTreeMap<(u64, u32), Vec<&Estimate>> = BTreeMap::new();
    for (&(step, robot, _), e) in tracks {
        by_robot_step.entry((step, robot)).or_default().push(e);
    }
    let mut out = Estimates::new();
    for ((step, robot), es) in by_robot_step {
        let Some(obstacles) = truth.get(&step) else { continue };
        let ids: Vec<usize> = obstacles.keys().copied().collect();
        let d =
            |t: usize, o: usize| (swarm_common::Vec2::new(es[t].mean[0], es[t].mean[1]) - obstacles[&ids[o]]).norm();
        let (rows, cols, by_track) =
            if es.len() <= ids.len() { (es.len(), ids.len(), true) } else { (ids.len(), es.len(), false) };
        let cost: Vec<f64> = (0..rows)
            .flat_map(|i| (0..cols).map(move |j| (i, j)))
            .map(|(i, j)| if by_track { d(i, j) } else { d(j, i) }.min(swarm_world::tracking::CUTOFF_M))
            .collect();
        for (i, j) in swarm_common::tracking::assign(&cost, rows, cols).into_iter().enumerate() {
            let (t, o) = if by_track { (i, j) } else { (j, i) };
            if d(t, o) < swarm_world::tracking::CUTOFF_M {
                out.insert((step, robot, ids[o] as u32), *es[t]);
            }
        }
    }
    Ok(out)
}

/// The `est_*` columns of `t` by (step, robot, obstacle): of estimates.csv (`id` =
/// "obstacle") or tracks.csv (`id` = "track", keyed by track id), or of trajectory.csv
/// (`id` empty), whose robot rows hold obstacle 0 (a row without one is skipped).
fn read_estimates(t: &Table, id: &str) -> Result<Estimates> {
    let estimates_csv = !id.is_empty();
    const COLUMNS: [&str; 7] = ["est_px", "est_py", "est_vx", "est_vy", "est_cxx", "est_cxy", "est_cyy"];
    let c_step = t.col("step")?;
    let who = if estimates_csv { [t.col("robot")?, t.col(id)?] } else { [t.col("entity")?; 2] };
    let cols: Vec<usize> = COLUMNS.iter().map(|c| t.col(c)).collect::<Result<_>>()?;
    let mut out = Estimates::new();
    for (i, row) in t.rows.iter().enumerate() {
        let line = i + 2;
        let id = |c: usize| row[c].parse::<u32>().with_context(|| format!("line {line}: {} {:?}", t.names[c], row[c]));
        let (robot, obstacle) = if estimates_csv {
            (id(who[0])?, id(who[1])?)
        } else {
            match Entity::parse(&row[who[0]]) {
                Some(Entity::Robot(r)) => (r as u32, 0),
                _ => continue,
            }
        };
        let v: Vec<Option<f64>> = cols
            .iter()
            .map(|&c| num(&row[c], &t.names[c]).with_context(|| format!("line {line}")))
            .collect::<Result<_>>()?;
        if !estimates_csv && v.iter().all(Option::is_none) {
            continue;
        }
        let v: Vec<f64> = v
            .iter()
            .zip(COLUMNS)
            .map(|(x, name)| x.with_context(|| format!("line {line}: {name} is empty")))
            .collect::<Result<_>>()?;
        let step = &row[c_step];
        let step = step.parse().with_context(|| format!("line {line}: step {step:?} is not a step number"))?;
        out.insert((step, robot, obstacle), Estimate { mean: [v[0], v[1], v[2], v[3]], cov: [v[4], v[5], v[6]] });
    }
    Ok(out)
}

/// A CSV field as a number (`None` when empty); `what` names it in the error.
pub fn num(field: &str, what: &str) -> Result<Option<f64>> {
    if field.is_empty() {
        return Ok(None);
    }
    field.parse::<f64>().map(Some).with_context(|| format!("{what} {field:?} is not a number"))
}

/// Every live robot's exact position (full precision, as the links saw it)
/// at every step it acted (and so broadcast).
pub fn exact_positions(
    t: &Table,
    steps: usize,
    robots: usize,
    lost: &[(u32, u64)],
) -> Result<Vec<Vec<Option<[f64; 2]>>>> {
    let (c_step, c_entity, c_px, c_py) = (t.col("step")?, t.col("entity")?, t.col("px")?, t.col("py")?);
    let c_status = t.col("status")?;
    let mut at = vec![vec![None; robots]; steps];
    for row in &t.rows {
        let Some(Entity::Robot(id)) = Entity::parse(&row[c_entity]) else { continue };
        // A row without a control is the final state: nobody took a step, or broadcast, there.
        if row[c_status].is_empty() {
            continue;
        }
        let step: usize = row[c_step].parse()?;
        if id >= robots || lost.iter().any(|&(l, s)| l as usize == id && step as u64 >= s) {
            continue;
        }
        if let (Some(x), Some(y)) = (num(&row[c_px], "px")?, num(&row[c_py], "py")?) {
            at[step][id] = Some([x, y]);
        }
    }
    Ok(at)
}

/// Every plan of a run: (step, robot) -> the planned positions over the horizon, m.
pub type Plans = BTreeMap<(u64, u32), Vec<(f64, f64)>>;

/// `plans.csv` (empty when the run has none).
pub fn read_plans(dir: &Path) -> Result<Plans> {
    let mut out = Plans::new();
    let path = dir.join("plans.csv");
    if !path.exists() {
        return Ok(out);
    }
    let t = Table::read(&path)?;
    let (cs, cr, cx, cy) = (t.col("step")?, t.col("robot")?, t.col("px")?, t.col("py")?);
    for row in &t.rows {
        out.entry((row[cs].parse()?, row[cr].parse()?)).or_default().push((row[cx].parse()?, row[cy].parse()?));
    }
    Ok(out)
}

/// `particles.csv` as {step: positions}.
pub fn read_particles(dir: &Path) -> Result<BTreeMap<u64, Vec<(f64, f64)>>> {
    let mut out: BTreeMap<u64, Vec<(f64, f64)>> = BTreeMap::new();
    let path = dir.join("particles.csv");
    if !path.exists() {
        return Ok(out);
    }
    let t = Table::read(&path)?;
    let (cs, cx, cy) = (t.col("step")?, t.col("px")?, t.col("py")?);
    for row in &t.rows {
        out.entry(row[cs].parse()?).or_default().push((row[cx].parse()?, row[cy].parse()?));
    }
    Ok(out)
}

/// The static map of `scenario` (its `[map]`) as the outline of each shape, walls first and
/// then polygons in the scenario's order ([`swarm_common::map::Geometry::of`]): a wall with a
/// thickness as its 4-corner rectangle, a wall of none as its 2 ends, a polygon as its corners
/// anticlockwise; vertices in m. Empty without a map. Every view draws the map from this.
pub fn map_outlines(scenario: &Scenario) -> Vec<Vec<(f64, f64)>> {
    swarm_common::map::Geometry::of(&scenario.map)
        .shapes
        .iter()
        .map(|shape| shape.vertices().iter().map(|v| (v.x, v.y)).collect())
        .collect()
}

/// The robots lost during the run and the step each was lost at (`summary.json`'s `lost_robots`).
pub fn lost_robots(summary: &Summary) -> Vec<(u32, u64)> {
    summary.lost_robots.iter().map(|l| (l.robot, l.step)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER: &str =
        "step,time_s,entity,px,py,vx,vy,ux,uy,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy,status,fused,passing";

    #[test]
    fn entities_name_one_obstacle_or_several_and_the_robots() {
        assert_eq!(Entity::parse("obstacle"), Some(Entity::Obstacle(0)));
        assert_eq!(Entity::parse("obstacle2"), Some(Entity::Obstacle(2)));
        assert_eq!(Entity::parse("robot11"), Some(Entity::Robot(11)));
        for bad in ["obstacle+1", "obstacle-1", "obstacles", "robot", "robot 1", "drone", ""] {
            assert_eq!(Entity::parse(bad), None, "{bad:?}");
        }
        assert_eq!(obstacle_name(0, 1), "obstacle");
        assert_eq!((obstacle_name(0, 3), obstacle_name(2, 3)), ("obstacle0".into(), "obstacle2".into()));
        for (j, n) in [(0, 1), (0, 3), (2, 3)] {
            assert_eq!(Entity::parse(&obstacle_name(j, n)), Some(Entity::Obstacle(j)));
        }
        let t = Table::parse(&format!("{HEADER}\n0,0,obstacle0,1,2,0,0,,,,,,,,,,,,\n0,0,obstacle1,3,4,0,0,,,,,,,,,,,,\n3,0.3,robot0,5,6,0,0,,,,,,,,,,,,\n"), "t").unwrap();
        assert_eq!(t.entities().unwrap(), [(0, Entity::Obstacle(0)), (0, Entity::Obstacle(1)), (3, Entity::Robot(0))]);
        let bad =
            Table::parse(&format!("{HEADER}\n0,0,obstacle0,1,2,0,0,,,,,,,,,,,,\n0,0,ufo,1,2,0,0,,,,,,,,,,,,\n"), "t")
                .unwrap();
        assert_eq!(format!("{:#}", bad.entities().unwrap_err()), "line 3: unknown entity \"ufo\"");
    }

    #[test]
    fn a_tracking_runs_estimates_are_the_tracks_matched_to_each_obstacle() {
        // Two obstacles; robot 0's track 7 near obstacle 1, track 3 near obstacle 0, track 9 far from both.
        let t = Table::parse(
            &format!("{HEADER}\n4,0.4,obstacle0,0,0,0,0,,,,,,,,,,,,\n4,0.4,obstacle1,50,0,0,0,,,,,,,,,,,,\n"),
            "t",
        )
        .unwrap();
        let e = |x: f64| Estimate { mean: [x, 1.0, 0.0, 0.0], cov: [1.0, 0.0, 1.0] };
        let tracks: Estimates = [((4, 0, 7), e(49.0)), ((4, 0, 3), e(2.0)), ((4, 0, 9), e(25.0))].into_iter().collect();
        let got = matched_tracks(&tracks, &t).unwrap();
        let want: Estimates = [((4, 0, 0), e(2.0)), ((4, 0, 1), e(49.0))].into_iter().collect();
        assert_eq!(got, want);
    }

    #[test]
    fn the_map_outlines_are_each_walls_rectangle_or_ends_then_each_polygons_corners_anticlockwise() {
        let mut s = crate::load_scenario(None).unwrap();
        assert!(map_outlines(&s).is_empty(), "no map");
        s.map = toml::from_str(
            "clearance = 1.0\n\
             [[walls]]\nfrom = [0.0, 0.0]\nto = [10.0, 0.0]\nthickness = 2.0\n\
             [[walls]]\nfrom = [0.0, 5.0]\nto = [0.0, 9.0]\nthickness = 0.0\n\
             [[polygons]]\npoints = [[20.0, 0.0], [20.0, 4.0], [24.0, 0.0]]\n",
        )
        .unwrap();
        let got = map_outlines(&s);
        let want = [
            vec![(0.0, -1.0), (10.0, -1.0), (10.0, 1.0), (0.0, 1.0)],
            vec![(0.0, 5.0), (0.0, 9.0)],
            // Given clockwise: reversed.
            vec![(24.0, 0.0), (20.0, 4.0), (20.0, 0.0)],
        ];
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.len(), w.len(), "{got:?}");
            assert!(g.iter().zip(w).all(|(a, b)| (a.0 - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12), "{got:?}");
        }
    }

    #[test]
    fn estimates_come_from_estimates_csv_with_several_obstacles_else_from_the_trajectory() {
        let tmp = crate::TempDir::new("swarm-rundir", "estimates").unwrap();
        let run = RunDir::new(tmp.path());
        // One obstacle: robot rows' est_* columns are obstacle 0; the final state has none.
        let one = Table::parse(
            &format!(
                "{HEADER}\n0,0,obstacle,1,2,0,0,,,,,,,,,,,,\n0,0,robot1,5,6,0,0,1,1,1.5,2.5,0.1,0.2,4,0.5,3,0,1,none\n1,0.1,robot1,5,6,0,0,,,,,,,,,,,,\n"
            ),
            "t",
        )
        .unwrap();
        let e = run.estimates(&one).unwrap();
        assert_eq!(e.len(), 1);
        assert_eq!(e[&(0, 1, 0)], Estimate { mean: [1.5, 2.5, 0.1, 0.2], cov: [4.0, 0.5, 3.0] });
        let partial = Table::parse(&format!("{HEADER}\n0,0,robot0,5,6,0,0,1,1,1.5,,,,,,,0,1,none\n"), "t").unwrap();
        assert!(format!("{:#}", run.estimates(&partial).unwrap_err()).contains("line 2: est_py is empty"));

        // Several: estimates.csv, every robot's of every obstacle it saw (the trajectory is not read).
        std::fs::write(
            tmp.join("estimates.csv"),
            "step,robot,obstacle,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy\n\
             0,0,0,1,2,3,4,5,6,7\n0,0,2,10,20,30,40,50,60,70\n4,1,1,-1,-2,-3,-4,1,0,1\n",
        )
        .unwrap();
        let e = run.estimates(&one).unwrap();
        assert_eq!(e.keys().copied().collect::<Vec<_>>(), [(0, 0, 0), (0, 0, 2), (4, 1, 1)]);
        assert_eq!(e[&(0, 0, 2)], Estimate { mean: [10.0, 20.0, 30.0, 40.0], cov: [50.0, 60.0, 70.0] });
        std::fs::write(
            tmp.join("estimates.csv"),
            "step,robot,obstacle,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy\n0,0,x,1,2,3,4,5,6,7\n",
        )
        .unwrap();
        let err = format!("{:#}", run.estimates(&one).unwrap_err());
        assert!(err.contains("estimates.csv") && err.contains("line 2: obstacle \"x\""), "{err}");
    }
}
