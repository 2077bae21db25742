//! SVG figures drawn from run directories.
//!
//! [`write_figures`] reads each run directory's `trajectory.csv`, `summary.json` and, when present,
//! `scenario.toml`, and writes its figures:
//!
//! - `trajectories.svg` (cf. the paper's Fig. 5): the paths of the main robot, the observers and
//!   every obstacle, the safety circle of radius D around each obstacle at the main robot's closest
//!   approach to it, and, for the first run, the main robot's estimate of each obstacle with its
//!   2-sigma ellipse every [`ESTIMATE_EVERY`] steps;
//! - `distance.svg`: the true main-robot-to-obstacle distance over time (a line per obstacle), with
//!   a line at each D;
//! - `estimate_error.svg`: the distance between the main robot's estimate of an obstacle's position
//!   and its true position over time (a line per obstacle), with the estimate's own 1-sigma;
//! - `particles.svg` (cf. the paper's Fig. 6), when the first run logged particles
//!   (`output.particle_steps`): the main robot's particle clouds (of obstacle 0) at those steps.
//!
//! The two figures of the plane draw a run's static map (`[map]` of `scenario.toml`) as grey
//! filled polygons under everything else: `trajectories.svg` shows all of it (every run's),
//! `particles.svg` the part around the particles. Without a map they are as before.
//!
//! Text is measured with DejaVu Sans, embedded from `assets/`; the SVG files name the generic
//! `sans-serif` family, so a viewer renders the text with its own sans-serif font.

use crate::rundir::{Entity, Estimates, RunDir, Table, map_outlines, num};
use anyhow::{Context, Result, ensure};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use swarm_common::config::Mpc;

mod charts;
mod figure;

pub use charts::*;
use figure::*;

/// Steps between two estimates (with their ellipses) drawn in `trajectories.svg`.
pub const ESTIMATE_EVERY: u64 = 10;

/// DejaVu Sans (see `assets/DejaVuSans-LICENSE.txt`); plotters needs a font to lay out text.
const FONT_BYTES: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");
/// The family the font is registered under, and the one the SVG files name.
const FONT: &str = "sans-serif";
const TITLE_SIZE: f64 = 26.0;
const AXIS_DESC_SIZE: f64 = 18.0;
const LABEL_SIZE: f64 = 15.0;

const MARGIN: u32 = 12;
const X_LABEL_AREA: u32 = 45;
const Y_LABEL_AREA: u32 = 60;
const TRAJECTORY_SIZE: (u32, u32) = (900, 800);
const LINE_CHART_SIZE: (u32, u32) = (900, 500);

/// One colour per robot (one run) or per run (several overlaid), repeating after the last; the
/// replay page uses the same. Chosen greedily, farthest first in CIELAB, so that every colour keeps
/// a WCAG contrast of at least 4.5:1 against white and any two differ by a CIE76 distance of at
/// least 27 (the unit tests check both).
pub const ROBOT_COLORS: [&str; 20] = [
    "#1f5eaa", "#008800", "#dd00aa", "#886600", "#221199", "#aa5577", "#227755", "#bb11ee", "#662211", "#dd0066",
    "#9955bb", "#0000ff", "#442255", "#0066ee", "#334400", "#007799", "#880066", "#bb5500", "#5544ff", "#996644",
];
const OBSTACLE_COLOR: RGBColor = RGBColor(34, 34, 34);
const SAFETY_COLOR: RGBColor = RGBColor(200, 30, 30);
const ESTIMATE_COLOR: RGBColor = RGBColor(255, 127, 14);
const LEGEND_COLOR: RGBColor = RGBColor(60, 60, 60);
/// The static map's fill and outline (the replay page's too).
const MAP_FILL: RGBColor = RGBColor(180, 180, 180);
const MAP_EDGE: RGBColor = RGBColor(120, 120, 120);

/// Reads the given run directories and writes `trajectories.svg`, `distance.svg` and
/// `estimate_error.svg` into `out_dir` (created if needed), returning the paths written.
///
/// Each run directory must hold `trajectory.csv` and `summary.json`; `scenario.toml` is optional
/// (without it, D is the default `mpc.safe_distance` and no goal is drawn). Runs are overlaid
/// and labelled "`<scenario>` seed `<seed>`" from `summary.json`; estimates and their uncertainty are
/// drawn for the first run only.
pub fn write_figures(run_dirs: &[PathBuf], out_dir: &Path) -> Result<Vec<PathBuf>> {
    ensure!(!run_dirs.is_empty(), "no run directories to plot");
    register_font()?;
    let runs = run_dirs.iter().map(|dir| Run::load(dir)).collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let figures = [
        ("trajectories.svg", trajectories_figure(&runs)),
        ("distance.svg", distance_figure(&runs)),
        ("estimate_error.svg", estimate_error_figure(&runs)),
    ];
    let mut written = Vec::with_capacity(figures.len() + 1);
    for (name, figure) in figures {
        let path = out_dir.join(name);
        figure.draw(&path).with_context(|| format!("drawing {}", path.display()))?;
        written.push(path);
    }
    // Particles like Fig. 6, when the first run logged snapshots (`output.particle_steps`).
    if run_dirs[0].join("particles.csv").exists() {
        let snapshots: Vec<Snapshot> = RunDir::new(&run_dirs[0]).particles()?.into_iter().collect();
        let path = out_dir.join("particles.svg");
        particles_figure(&runs[0], &snapshots).draw(&path).with_context(|| format!("drawing {}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}

/// Registers the embedded font with plotters once per process.
fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok());
    ensure!(ok, "the embedded font assets/DejaVuSans.ttf cannot be loaded");
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Run data
// ---------------------------------------------------------------------------------------------

/// A robot's estimate of an obstacle: position mean and position covariance (xx, xy, yy), m and m^2.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Estimate {
    pos: (f64, f64),
    cov: [f64; 3],
}

/// One entity at one step.
#[derive(Clone, Debug, PartialEq)]
struct Sample {
    step: u64,
    time: f64,
    pos: (f64, f64),
}

/// The logged tracks of one run.
#[derive(Debug)]
struct Run {
    label: String,
    /// Safety distance D from each obstacle, by id, m.
    safe_distances: Vec<f64>,
    /// The main robot's goal (`main.goal` of `scenario.toml`, when present), m.
    goal: Option<(f64, f64)>,
    /// Each obstacle's track, by id.
    obstacles: Vec<Vec<Sample>>,
    main: Vec<Sample>,
    observers: Vec<Vec<Sample>>,
    /// The main robot's estimate of each obstacle (by id), by step.
    estimates: Vec<BTreeMap<u64, Estimate>>,
    /// The static map's shapes, each as its vertices ([`map_outlines`]), m; empty without a map
    /// or a `scenario.toml`.
    map: Vec<Vec<(f64, f64)>>,
}

impl Run {
    fn load(dir: &Path) -> Result<Run> {
        let run = RunDir::new(dir);
        let csv_path = run.file("trajectory.csv");
        let table = run.trajectory()?;
        let Tracks { obstacles, mut robots } =
            tracks(&table).with_context(|| format!("parsing {}", csv_path.display()))?;
        ensure!(!obstacles.is_empty(), "{} has no obstacle rows", csv_path.display());
        if let Some(j) = obstacles.iter().position(Vec::is_empty) {
            anyhow::bail!("{} has no rows of obstacle {j}", csv_path.display());
        }
        let main = robots.remove(&0).with_context(|| format!("{} has no robot0 rows", csv_path.display()))?;
        let estimates = main_estimates(&run.estimates(&table)?, obstacles.len());
        let summary = run.summary()?;
        let scenario = run.scenario_if_any()?;
        let label = match scenario.as_ref().map(|s| s.output.label.as_str()).filter(|l| !l.is_empty()) {
            Some(l) => format!("{} seed {} ({l})", summary.scenario, summary.seed),
            None => format!("{} seed {}", summary.scenario, summary.seed),
        };
        let n = obstacles.len();
        Ok(Run {
            label,
            safe_distances: (0..n)
                .map(|j| scenario.as_ref().map_or_else(|| Mpc::default().safe_distance, |s| s.safe_distance_of(j)))
                .collect(),
            goal: scenario.as_ref().map(|s| (s.main.goal[0], s.main.goal[1])),
            obstacles,
            main,
            observers: robots.into_values().collect(),
            estimates,
            map: scenario.as_ref().map(map_outlines).unwrap_or_default(),
        })
    }

    /// Obstacle `j`'s true position by step.
    fn obstacle_by_step(&self, j: usize) -> HashMap<u64, (f64, f64)> {
        self.obstacles[j].iter().map(|s| (s.step, s.pos)).collect()
    }

    /// (time, distance) from the main robot to obstacle `j` at each step where both are logged.
    fn distances(&self, j: usize) -> Vec<(f64, f64)> {
        let obstacle = self.obstacle_by_step(j);
        self.main.iter().filter_map(|s| obstacle.get(&s.step).map(|&o| (s.time, dist(s.pos, o)))).collect()
    }

    /// Main robot and obstacle `j` positions at the step of their closest approach.
    fn closest_approach(&self, j: usize) -> Option<((f64, f64), (f64, f64))> {
        let obstacle = self.obstacle_by_step(j);
        self.main
            .iter()
            .filter_map(|s| obstacle.get(&s.step).map(|&o| (s.pos, o)))
            .filter(|&(r, o)| dist(r, o).is_finite())
            .min_by(|a, b| dist(a.0, a.1).total_cmp(&dist(b.0, b.1)))
    }

    /// (time, |estimate - truth|, 1-sigma) of obstacle `j` at each step where the main robot has
    /// an estimate of it.
    fn estimate_errors(&self, j: usize) -> Vec<(f64, f64, f64)> {
        let obstacle = self.obstacle_by_step(j);
        self.main
            .iter()
            .filter_map(|s| {
                let e = self.estimates[j].get(&s.step)?;
                let truth = obstacle.get(&s.step)?;
                Some((s.time, dist(e.pos, *truth), cov_axes(e.cov).0.sqrt()))
            })
            .collect()
    }

    /// What to call obstacle `j` in a legend: the run's label, and the obstacle's id when it has several.
    fn label_of(&self, j: usize) -> String {
        if self.obstacles.len() == 1 { self.label.clone() } else { format!("{}, obstacle {j}", self.label) }
    }
}

/// The main robot's estimates of each of `n` obstacles, by step.
fn main_estimates(all: &Estimates, n: usize) -> Vec<BTreeMap<u64, Estimate>> {
    let mut out = vec![BTreeMap::new(); n];
    for (&(step, robot, j), e) in all {
        if let Some(by_step) = out.get_mut(j as usize).filter(|_| robot == 0) {
            by_step.insert(step, Estimate { pos: (e.mean[0], e.mean[1]), cov: e.cov });
        }
    }
    out
}

/// The tracks of `trajectory.csv`: each obstacle by id, and each robot by index (0 is the main robot).
#[derive(Debug, Default)]
struct Tracks {
    obstacles: Vec<Vec<Sample>>,
    robots: BTreeMap<u32, Vec<Sample>>,
}

/// The tracks of the trajectory table, each ordered by step.
fn tracks(t: &Table) -> Result<Tracks> {
    let c_time = t.col("time_s")?;
    let (c_px, c_py) = (t.col("px")?, t.col("py")?);
    let mut tracks = Tracks::default();
    for (i, (&(step, entity), row)) in t.entities()?.iter().zip(&t.rows).enumerate() {
        let line = i + 2;
        let req = |c: usize| {
            num(&row[c], &t.names[c])
                .with_context(|| format!("line {line}"))?
                .with_context(|| format!("line {line}: {} is empty", t.names[c]))
        };
        let sample = Sample { step: step as u64, time: req(c_time)?, pos: (req(c_px)?, req(c_py)?) };
        match entity {
            Entity::Obstacle(j) => {
                if tracks.obstacles.len() <= j {
                    tracks.obstacles.resize(j + 1, Vec::new());
                }
                tracks.obstacles[j].push(sample);
            }
            Entity::Robot(r) => tracks.robots.entry(r as u32).or_default().push(sample),
        }
    }
    for samples in tracks.obstacles.iter_mut().chain(tracks.robots.values_mut()) {
        samples.sort_by_key(|s| s.step);
    }
    Ok(tracks)
}

// ---------------------------------------------------------------------------------------------
fn positions(samples: &[Sample]) -> Vec<(f64, f64)> {
    samples.iter().map(|s| s.pos).collect()
}

/// Dots at every whole second along `samples` (not at t = 0, where the start marker is).
fn time_ticks(samples: &[Sample], color: impl Color + Copy) -> Vec<Marker> {
    samples
        .iter()
        .filter(|s| s.time > 1e-9 && (s.time - s.time.round()).abs() < 1e-6)
        .map(|s| Marker::dot(s.pos, color, 2))
        .collect()
}

/// A hollow square at the first sample of `samples`.
fn start_marker(samples: &[Sample], color: impl Color) -> Option<Marker> {
    samples.first().map(|s| Marker { pos: s.pos, color: color.to_rgba(), radius: 5, shape: Shape::Start })
}

/// The map's shapes of `runs` as grey areas, each drawn once (runs of one scenario share theirs).
fn map_areas<'a>(runs: impl IntoIterator<Item = &'a Run>) -> Vec<Area> {
    let mut shapes: Vec<&Vec<(f64, f64)>> = Vec::new();
    for shape in runs.into_iter().flat_map(|r| &r.map) {
        if !shapes.contains(&shape) {
            shapes.push(shape);
        }
    }
    shapes
        .into_iter()
        .map(|points| Area { points: points.clone(), fill: MAP_FILL.to_rgba(), edge: MAP_EDGE.to_rgba() })
        .collect()
}

/// The legend entry of the map, when the figure draws one.
fn map_legend(areas: &[Area]) -> Option<(Glyph, String)> {
    (!areas.is_empty()).then(|| {
        (Glyph::Area { fill: MAP_FILL.to_rgba(), edge: MAP_EDGE.to_rgba() }, "map (walls and polygons)".into())
    })
}

/// Observers listed one by one in the legend up to this many; more are summarised in one row.
const LEGEND_OBSERVERS: usize = 24;

fn trajectories_figure(runs: &[Run]) -> Figure {
    let mut series = Vec::new();
    let mut markers = Vec::new();
    let mut legend = Vec::new();
    // One run: a colour per robot. Several: a colour per run, its observers in the same colour.
    let single = runs.len() == 1;
    for (i, run) in runs.iter().enumerate() {
        let color = robot_color(i);
        for (k, observer) in run.observers.iter().enumerate() {
            let c = if single { robot_color(k + 1) } else { color };
            let s = Series::new(c.mix(0.8), 1, Dash::Dashed, positions(observer));
            series.push(if single && run.observers.len() <= LEGEND_OBSERVERS {
                s.label(format!("observer {}", k + 1))
            } else {
                s
            });
            markers.extend(time_ticks(observer, c));
            markers.extend(start_marker(observer, c));
        }
        for obstacle in &run.obstacles {
            series.push(Series::new(OBSTACLE_COLOR, 2, Dash::Dotted, positions(obstacle)));
            markers.extend(time_ticks(obstacle, OBSTACLE_COLOR));
            markers.extend(start_marker(obstacle, OBSTACLE_COLOR));
        }
        let label = if single { format!("main robot ({})", run.label) } else { run.label.clone() };
        // The main robots' entries first in the legend, in run order.
        series.insert(i, Series::new(color, 2, Dash::Solid, positions(&run.main)).label(label));
        markers.extend(time_ticks(&run.main, color));
        markers.extend(start_marker(&run.main, color));
        if let Some(goal) = run.goal {
            markers.push(Marker { pos: goal, color: color.to_rgba(), radius: 9, shape: Shape::Goal });
        }
        for (j, &d) in run.safe_distances.iter().enumerate() {
            if let Some((robot, obstacle)) = run.closest_approach(j) {
                series.push(Series::new(SAFETY_COLOR.mix(0.8), 1, Dash::Solid, circle(obstacle, d)));
                markers.push(Marker::dot(robot, color, 4));
                markers.push(Marker::dot(obstacle, OBSTACLE_COLOR, 4));
            }
        }
    }
    let first = &runs[0];
    for s in first.main.iter().filter(|s| s.step % ESTIMATE_EVERY == 0) {
        for e in first.estimates.iter().filter_map(|by_step| by_step.get(&s.step)) {
            series.push(Series::new(ESTIMATE_COLOR, 1, Dash::Solid, ellipse(e.pos, e.cov, 2.0)));
            markers.push(Marker::dot(e.pos, ESTIMATE_COLOR, 2));
        }
    }
    let several = runs.iter().any(|r| r.obstacles.len() > 1);
    // The line styles and markers, after the robots' and runs' own entries.
    let observers = runs.iter().map(|r| r.observers.len()).max().unwrap_or(0);
    if observers > 0 && !(single && observers <= LEGEND_OBSERVERS) {
        let what = if single { format!("observers 1-{observers}, a colour each") } else { "observers".into() };
        legend.push((Glyph::Line { color: LEGEND_COLOR.to_rgba(), width: 1, dash: Dash::Dashed }, what));
    }
    legend.push((
        Glyph::Line { color: OBSTACLE_COLOR.to_rgba(), width: 2, dash: Dash::Dotted },
        if several { "obstacles (true)" } else { "obstacle (true)" }.into(),
    ));
    legend.push((
        Glyph::Line { color: SAFETY_COLOR.to_rgba(), width: 1, dash: Dash::Solid },
        if several { "safety circle D of each at closest approach" } else { "safety circle D at closest approach" }
            .into(),
    ));
    legend.push((
        Glyph::Line { color: ESTIMATE_COLOR.to_rgba(), width: 1, dash: Dash::Solid },
        format!("main robot's estimate, 2σ ({})", first.label),
    ));
    legend.push((Glyph::Marker(Shape::Start, LEGEND_COLOR.to_rgba()), "start".into()));
    if runs.iter().any(|r| r.goal.is_some()) {
        legend.push((Glyph::Marker(Shape::Goal, LEGEND_COLOR.to_rgba()), "main robot's goal".into()));
    }
    legend.push((Glyph::Marker(Shape::Dot, LEGEND_COLOR.to_rgba()), "a dot every 1 s along each path".into()));
    let areas = map_areas(runs);
    legend.extend(map_legend(&areas));
    Figure {
        title: "Trajectories",
        x_desc: "x (m)",
        y_desc: "y (m)",
        size: TRAJECTORY_SIZE,
        equal_aspect: true,
        series,
        markers,
        areas,
        fit_areas: true,
        legend,
    }
}

/// One logged step's particle positions.
type Snapshot = (u64, Vec<(f64, f64)>);

/// The main robot's particles (of its filter of obstacle 0) at the logged steps, with the true
/// obstacle and the main robot.
fn particles_figure(run: &Run, snapshots: &[Snapshot]) -> Figure {
    let obstacle = run.obstacle_by_step(0);
    let mut markers = Vec::new();
    let mut legend = Vec::new();
    for (i, (step, ps)) in snapshots.iter().enumerate() {
        let color = robot_color(i + 1);
        markers.extend(ps.iter().map(|&pos| Marker::dot(pos, color.mix(0.5), 1)));
        if let Some(&o) = obstacle.get(step) {
            markers.push(Marker::dot(o, OBSTACLE_COLOR, 4));
        }
        if let Some(r) = run.main.iter().find(|s| s.step == *step) {
            markers.push(Marker::dot(r.pos, robot_color(0), 4));
        }
        let time = run.main.iter().find(|s| s.step == *step).map_or(f64::NAN, |s| s.time);
        legend.push((Glyph::Points(color.to_rgba()), format!("particles, step {step} (t = {time:.1} s)")));
    }
    let which = if run.obstacles.len() > 1 { "obstacle 0" } else { "obstacle" };
    legend.push((Glyph::Marker(Shape::Dot, OBSTACLE_COLOR.to_rgba()), format!("{which} (true) at those steps")));
    legend.push((Glyph::Marker(Shape::Dot, robot_color(0).to_rgba()), "main robot at those steps".into()));
    let areas = map_areas([run]);
    legend.extend(map_legend(&areas));
    Figure {
        title: "Particles of the main robot's filter",
        x_desc: "x (m)",
        y_desc: "y (m)",
        size: TRAJECTORY_SIZE,
        equal_aspect: true,
        series: Vec::new(),
        markers,
        // The particles set the view; the map is cut at its edges.
        areas,
        fit_areas: false,
        legend,
    }
}

/// Every (run, obstacle) pair in order, with its colour: one each (with one obstacle per run,
/// the run's).
fn obstacle_series(runs: &[Run]) -> impl Iterator<Item = (RGBColor, &Run, usize)> {
    runs.iter()
        .flat_map(|run| (0..run.obstacles.len()).map(move |j| (run, j)))
        .enumerate()
        .map(|(k, (run, j))| (robot_color(k), run, j))
}

fn distance_figure(runs: &[Run]) -> Figure {
    let mut series: Vec<Series> = obstacle_series(runs)
        .map(|(color, run, j)| Series::new(color, 2, Dash::Solid, run.distances(j)).label(run.label_of(j)))
        .collect();
    let t_max = runs.iter().flat_map(|r| r.main.iter().map(|s| s.time)).filter(|t| t.is_finite()).fold(0.0, f64::max);
    let mut ds: Vec<f64> = runs.iter().flat_map(|r| r.safe_distances.iter().copied()).collect();
    ds.sort_by(f64::total_cmp);
    ds.dedup();
    for d in ds {
        let line = vec![(0.0, d), (t_max, d)];
        series.push(Series::new(BLACK, 1, Dash::Dashed, line).label(format!("safe distance D = {d} m")));
    }
    Figure {
        title: if runs.iter().any(|r| r.obstacles.len() > 1) {
            "Distance to each obstacle"
        } else {
            "Distance to obstacle"
        },
        x_desc: "time (s)",
        y_desc: "distance (m)",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series,
        markers: Vec::new(),
        areas: Vec::new(),
        fit_areas: false,
        legend: Vec::new(),
    }
}

fn estimate_error_figure(runs: &[Run]) -> Figure {
    let mut series = Vec::new();
    for (color, run, j) in obstacle_series(runs) {
        let errors = run.estimate_errors(j);
        let error_points = errors.iter().map(|&(t, e, _)| (t, e)).collect();
        series.push(Series::new(color, 2, Dash::Solid, error_points).label(run.label_of(j)));
        let sigma = errors.iter().map(|&(t, _, s)| (t, s)).collect();
        series.push(Series::new(color, 1, Dash::Dashed, sigma).label(format!("1σ of estimate ({})", run.label_of(j))));
    }
    Figure {
        title: "Main robot: obstacle estimate error, and its own 1σ (dashed)",
        x_desc: "time (s)",
        y_desc: "position error (m)",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series,
        markers: Vec::new(),
        areas: Vec::new(),
        fit_areas: false,
        legend: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Write as _;
    use swarm_common::math::{cos, hypot, sin};

    const HEADER: &str =
        "step,time_s,entity,px,py,vx,vy,ux,uy,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy,status,fused";

    /// Obstacle `j` of the synthetic runs at time `t`: obstacle 0 moves up along x = 75, obstacle 1
    /// down along x = 40, m.
    fn synthetic_obstacle(j: usize, t: f64) -> (f64, f64) {
        if j == 0 { (75.0, -20.0 + 8.0 * t) } else { (40.0, 20.0 - 8.0 * t) }
    }

    /// A synthetic run: the obstacle moves up along x = 75, the main robot flies from (150, 0) to
    /// (0, 0), two observers fly out; estimates lag the obstacle by half a metre and tighten.
    /// With `obstacles` = 2 a second one moves down along x = 40 (entities `obstacle0`, `obstacle1`).
    fn synthetic_csv(steps: u64, obstacles: usize) -> String {
        let mut csv = format!("{HEADER}\n");
        for k in 0..=steps {
            let t = 0.1 * k as f64;
            let last = k == steps;
            for j in 0..obstacles {
                let (x, y) = synthetic_obstacle(j, t);
                let name = crate::rundir::obstacle_name(j, obstacles);
                writeln!(csv, "{k},{t},{name},{x},{y},0,8,,,,,,,,,,,").unwrap();
            }
            let obstacle = synthetic_obstacle(0, t);
            let f = k as f64 / steps as f64;
            let robots = [
                (150.0 * (1.0 - f), 15.0 * sin(std::f64::consts::PI * f)),
                (110.0, 50.0 - 30.0 * f),
                (110.0, -60.0 + 30.0 * f),
            ];
            for (r, (x, y)) in robots.into_iter().enumerate() {
                if last {
                    writeln!(csv, "{k},{t},robot{r},{x},{y},0,0,,,,,,,,,,,").unwrap();
                } else {
                    let var = 4.0 / (1.0 + t);
                    let (ex, ey) = (obstacle.0 + 0.5, obstacle.1 - 0.5);
                    writeln!(csv, "{k},{t},robot{r},{x},{y},0,0,-1,1,{ex},{ey},0,8,{var},0.1,{},0,3", 0.5 * var)
                        .unwrap();
                }
            }
        }
        csv
    }

    /// `estimates.csv` of the synthetic run with two obstacles: every robot sees obstacle 0 from
    /// the start, only the main robot sees obstacle 1, from step 5, 1 m off along x.
    fn synthetic_estimates_csv(steps: u64) -> String {
        let mut csv = swarm_world::record::ESTIMATES_HEADER.to_string();
        for k in 0..steps {
            let t = 0.1 * k as f64;
            let var = 4.0 / (1.0 + t);
            let (x0, y0) = synthetic_obstacle(0, t);
            for r in 0..3 {
                writeln!(csv, "{k},{r},0,{},{},0,8,{var},0.1,{}", x0 + 0.5, y0 - 0.5, 0.5 * var).unwrap();
                if r == 0 && k >= 5 {
                    let (x1, y1) = synthetic_obstacle(1, t);
                    writeln!(csv, "{k},0,1,{},{y1},0,-8,{var},0,{var}", x1 + 1.0).unwrap();
                }
            }
        }
        csv
    }

    fn write_run(dir: &Path, seed: u64, safe_distance: Option<f64>) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("trajectory.csv"), synthetic_csv(45, 1)).unwrap();
        let mut s = crate::load_scenario(None).unwrap();
        let mut summary = swarm_world::record::Recorder::new(&s).summary(&swarm_world::World::new(&s), true);
        (summary.scenario, summary.seed, summary.min_distance_m, summary.steps) = ("synth".into(), seed, 11.0, 45);
        std::fs::write(dir.join("summary.json"), serde_json::to_string(&summary).unwrap()).unwrap();
        if let Some(d) = safe_distance {
            (s.name, s.main.goal, s.mpc.safe_distance) = ("synth".into(), [0.0, 0.0], d);
            std::fs::write(dir.join("scenario.toml"), toml::to_string(&s).unwrap()).unwrap();
        }
    }

    /// The text of every <text> element, and the count of elements by tag name.
    fn parse_svg(path: &Path) -> (Vec<String>, HashMap<String, usize>) {
        let text = std::fs::read_to_string(path).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!(doc.root_element().tag_name().name(), "svg", "{}", path.display());
        let mut texts = Vec::new();
        let mut counts = HashMap::new();
        for node in doc.descendants().filter(|n| n.is_element()) {
            *counts.entry(node.tag_name().name().to_string()).or_default() += 1;
            if node.tag_name().name() == "text" {
                texts.push(
                    node.descendants()
                        .filter(|n| n.is_text())
                        .filter_map(|n| n.text())
                        .collect::<String>()
                        .trim()
                        .to_string(),
                );
            }
        }
        (texts, counts)
    }

    fn assert_texts(path: &Path, texts: &[String], expected: &[&str]) {
        for want in expected {
            assert!(texts.iter().any(|t| t == want), "{}: no <text> {want:?} among {texts:?}", path.display());
        }
    }

    /// The <rect>s that are not markers: the background fills (one per drawing area).
    fn rects_without_markers(path: &Path) -> usize {
        let text = std::fs::read_to_string(path).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap();
        doc.descendants().filter(|n| n.has_tag_name("rect") && n.attribute("fill").is_some_and(|f| f != "none")).count()
    }

    /// Each of `labels` is a <text> right of the chart (in the legend panel), never over the data.
    fn assert_legend_outside(path: &Path, labels: &[&str]) {
        let text = std::fs::read_to_string(path).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap();
        for label in labels {
            let node = doc
                .descendants()
                .find(|n| n.has_tag_name("text") && n.text().map(str::trim) == Some(*label))
                .unwrap_or_else(|| panic!("{}: no legend text {label:?}", path.display()));
            let x: f64 = node.attribute("x").unwrap().parse().unwrap();
            assert!(
                x > f64::from(TRAJECTORY_SIZE.0),
                "{}: legend text {label:?} at x = {x}, over the chart",
                path.display()
            );
        }
    }

    #[test]
    fn one_run_gives_every_observer_its_own_colour_and_legend_entry() {
        let tmp = crate::TempDir::new("swarm-plot", "single").unwrap();
        write_run(tmp.path(), 1, Some(10.0));
        let out = tmp.join("figures");
        let written = write_figures(&[tmp.path().to_path_buf()], &out).unwrap();
        let (texts, _) = parse_svg(&written[0]);
        assert_texts(&written[0], &texts, &["main robot (synth seed 1)", "observer 1", "observer 2"]);
        assert_legend_outside(&written[0], &["observer 1", "observer 2", "main robot's goal"]);
        let svg = std::fs::read_to_string(&written[0]).unwrap();
        for c in &ROBOT_COLORS[..3] {
            assert!(
                svg.to_lowercase().contains(&c.to_lowercase()[1..]) || svg.contains(&hex_to_rgb(c)),
                "no colour {c}"
            );
        }
    }

    fn hex_to_rgb(hex: &str) -> String {
        let c = robot_color(ROBOT_COLORS.iter().position(|h| *h == hex).unwrap());
        format!("rgb({},{},{})", c.0, c.1, c.2)
    }

    fn lines(counts: &HashMap<String, usize>) -> usize {
        counts.get("polyline").copied().unwrap_or(0) + counts.get("path").copied().unwrap_or(0)
    }

    #[test]
    fn writes_three_figures_with_text_and_series() {
        let tmp = crate::TempDir::new("swarm-plot", "figures").unwrap();
        let (a, b) = (tmp.join("run-a"), tmp.join("run-b"));
        write_run(&a, 7, Some(12.5));
        write_run(&b, 8, None);
        let out = tmp.join("figures");
        let written = write_figures(&[a, b], &out).unwrap();
        let names: Vec<_> = written.iter().map(|p| p.file_name().unwrap().to_str().unwrap()).collect();
        assert_eq!(names, ["trajectories.svg", "distance.svg", "estimate_error.svg"]);

        let (texts, counts) = parse_svg(&written[0]);
        assert_texts(&written[0], &texts, &["Trajectories", "x (m)", "y (m)", "synth seed 7", "synth seed 8"]);
        assert_texts(
            &written[0],
            &texts,
            &["observers", "obstacle (true)", "main robot's estimate, 2σ (synth seed 7)"],
        );
        assert_texts(&written[0], &texts, &["start", "main robot's goal", "a dot every 1 s along each path"]);
        // Starts: per run the main robot, 2 observers and the obstacle, plus the legend's.
        assert_eq!(
            counts.get("rect").copied().unwrap_or(0) - rects_without_markers(&written[0]),
            2 * 4 + 1,
            "{counts:?}"
        );
        assert_legend_outside(&written[0], &["synth seed 7", "observers", "start"]);
        // Per run: 2 observers, obstacle, main robot, safety circle; 5 estimates (steps 0..=40)
        // for the first run; each labelled series adds a legend line too.
        assert!(lines(&counts) >= 2 * 5 + 5, "{counts:?}");
        assert!(counts.get("circle").copied().unwrap_or(0) >= 2 * 2 + 5, "{counts:?}");

        let (texts, counts) = parse_svg(&written[1]);
        assert_texts(&written[1], &texts, &["time (s)", "distance (m)", "synth seed 7", "synth seed 8"]);
        assert_texts(&written[1], &texts, &["safe distance D = 10 m", "safe distance D = 12.5 m"]);
        assert!(lines(&counts) >= 4, "{counts:?}");

        let (texts, counts) = parse_svg(&written[2]);
        assert_texts(&written[2], &texts, &["time (s)", "position error (m)", "synth seed 7", "synth seed 8"]);
        assert_texts(&written[2], &texts, &["1σ of estimate (synth seed 7)", "1σ of estimate (synth seed 8)"]);
        assert_texts(&written[2], &texts, &["Main robot: obstacle estimate error, and its own 1σ (dashed)"]);
        assert!(lines(&counts) >= 3, "{counts:?}");
    }

    #[test]
    fn reads_tracks_and_derived_series() {
        let tmp = crate::TempDir::new("swarm-plot", "tracks").unwrap();
        write_run(tmp.path(), 3, Some(9.0));
        let run = Run::load(tmp.path()).unwrap();
        assert_eq!(run.label, "synth seed 3");
        assert_eq!(run.safe_distances, [9.0]);
        assert_eq!((run.obstacles.len(), run.obstacles[0].len(), run.main.len(), run.observers.len()), (1, 46, 46, 2));
        // From the est_* columns: every step but the final state.
        assert_eq!(run.estimates[0].len(), 45);
        assert!(!run.estimates[0].contains_key(&45));
        assert_eq!(run.estimates[0][&0], Estimate { pos: (75.5, -20.5), cov: [4.0, 0.1, 2.0] });

        let errors = run.estimate_errors(0);
        assert_eq!(errors.len(), 45);
        assert!(errors.iter().all(|&(_, err, _)| (err - hypot(0.5f64, 0.5)).abs() < 1e-9));
        let (_, l2, _) = cov_axes([4.0, 0.1, 2.0]);
        assert!((errors[0].2 - (6.0 - l2).sqrt()).abs() < 1e-12);

        let d = run.distances(0);
        let (r, o) = run.closest_approach(0).unwrap();
        let min = d.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        assert_eq!(dist(r, o), min);
    }

    #[test]
    fn scenario_toml_is_optional() {
        let tmp = crate::TempDir::new("swarm-plot", "toml").unwrap();
        let d = || RunDir::new(tmp.path()).scenario_if_any().map(|s| s.map(|s| s.mpc.safe_distance));
        assert_eq!(d().unwrap(), None);
        std::fs::write(tmp.join("scenario.toml"), "[mpc]\nhorizon = 20\n").unwrap();
        assert_eq!(d().unwrap(), Some(Mpc::default().safe_distance));
        std::fs::write(tmp.join("scenario.toml"), "[mpc]\nsafe_distance = 8\n").unwrap();
        assert_eq!(d().unwrap(), Some(8.0));
        std::fs::write(tmp.join("scenario.toml"), "[mpc]\nsafe_distance = \"far\"\n").unwrap();
        assert!(d().is_err());
    }

    #[test]
    fn malformed_trajectories_are_errors() {
        let parse = |text: &str| tracks(&Table::parse(text, "trajectory.csv")?);
        let err = |text: &str| format!("{:#}", parse(text).unwrap_err());
        assert!(err("").contains("empty"));
        assert!(err("step,time_s,entity,px\n").contains("`py`"));
        let row = "0,0,robot0,1,2,0,0,,,,,,,,,,,";
        assert!(err(&format!("{HEADER}\n{row}\n0,0,drone,1,2,0,0,,,,,,,,,,,\n")).contains("unknown entity \"drone\""));
        assert!(err(&format!("{HEADER}\n0,0,robot0,1,x,0,0,,,,,,,,,,,\n")).contains("not a number"));
        assert!(err(&format!("{HEADER}\n0,0,robot0,1,2\n")).contains("fields"));
        assert!(err(&format!("{HEADER}\n0,0,obstacle2x,1,2,0,0,,,,,,,,,,,\n")).contains("unknown entity"));
        assert!(err(&format!("{HEADER}\nx,0,robot0,1,2,0,0,,,,,,,,,,,\n")).contains("not a step number"));
        let t = parse(&format!("{HEADER}\n{row}\n")).unwrap();
        assert_eq!(t.robots[&0][0].pos, (1.0, 2.0));
    }

    /// A run with two obstacles, the second with its own D = 7 m, and its estimates.csv.
    fn write_two_obstacle_run(dir: &Path) {
        write_run(dir, 5, Some(10.0));
        std::fs::write(dir.join("trajectory.csv"), synthetic_csv(45, 2)).unwrap();
        std::fs::write(dir.join("estimates.csv"), synthetic_estimates_csv(45)).unwrap();
        let mut s = RunDir::new(dir).scenario().unwrap();
        let second = swarm_common::config::Obstacle {
            position: [40.0, 20.0],
            velocity: [0.0, -8.0],
            accel_noise: 0.5,
            safe_distance: Some(7.0),
        };
        s.obstacles = vec![s.obstacle.clone(), second];
        std::fs::write(dir.join("scenario.toml"), toml::to_string(&s).unwrap()).unwrap();
    }

    #[test]
    fn reads_every_obstacle_its_own_d_and_the_main_robots_estimates_of_each() {
        let tmp = crate::TempDir::new("swarm-plot", "two-obstacles").unwrap();
        write_two_obstacle_run(tmp.path());
        let run = Run::load(tmp.path()).unwrap();
        assert_eq!(run.safe_distances, [10.0, 7.0]);
        assert_eq!(run.obstacles.iter().map(Vec::len).collect::<Vec<_>>(), [46, 46]);
        assert_eq!(run.obstacles[1][10].pos, synthetic_obstacle(1, 1.0));
        // From estimates.csv: obstacle 1 from step 5 on, 1 m off.
        assert_eq!((run.estimates[0].len(), run.estimates[1].len()), (45, 40));
        let errors = run.estimate_errors(1);
        assert_eq!(errors.len(), 40);
        assert!(errors.iter().all(|&(_, e, _)| (e - 1.0).abs() < 1e-9), "{errors:?}");
        // Obstacle 1 crosses the main robot's path about half way: its own closest approach.
        let (r, o) = run.closest_approach(1).unwrap();
        assert_eq!(dist(r, o), run.distances(1).iter().map(|p| p.1).fold(f64::INFINITY, f64::min));
        assert!((o.0 - 40.0).abs() < 1e-9);
    }

    #[test]
    fn figures_of_several_obstacles_draw_each_with_its_own_d() {
        let tmp = crate::TempDir::new("swarm-plot", "two-obstacle-figures").unwrap();
        write_two_obstacle_run(tmp.path());
        let one = tmp.join("one");
        write_run(&one, 5, Some(10.0));
        let svg = |dir: &Path, name: &str| {
            let out = dir.join("figures");
            write_figures(&[dir.to_path_buf()], &out).unwrap();
            let path = out.join(name);
            let (texts, counts) = parse_svg(&path);
            (path, texts, counts)
        };
        let (path, texts, counts) = svg(tmp.path(), "trajectories.svg");
        assert_texts(&path, &texts, &["obstacles (true)", "safety circle D of each at closest approach"]);
        // Starts: the main robot, 2 observers and 2 obstacles, plus the legend's.
        assert_eq!(counts.get("rect").copied().unwrap_or(0) - rects_without_markers(&path), 5 + 1, "{counts:?}");
        let (one_path, _, one_counts) = svg(&one, "trajectories.svg");
        // The second obstacle's dots at 1, 2, 3 and 4 s, its estimates' means at steps 10, 20, 30
        // and 40, and its own closest approach (its dot and the main robot's).
        let circles = |c: &HashMap<String, usize>| c.get("circle").copied().unwrap_or(0);
        assert_eq!(circles(&counts), circles(&one_counts) + 4 + 4 + 2, "{counts:?} against {one_counts:?}");
        // Its path (dotted: drawn in pieces), its safety circle and those estimates' ellipses.
        assert!(lines(&counts) > lines(&one_counts) + 1 + 4, "{counts:?} against {one_counts:?}");
        assert!(std::fs::read(&path).unwrap() != std::fs::read(&one_path).unwrap());

        let (path, texts, _) = svg(tmp.path(), "distance.svg");
        assert_texts(
            &path,
            &texts,
            &["Distance to each obstacle", "synth seed 5, obstacle 0", "synth seed 5, obstacle 1"],
        );
        assert_texts(&path, &texts, &["safe distance D = 7 m", "safe distance D = 10 m"]);
        let (path, texts, _) = svg(tmp.path(), "estimate_error.svg");
        assert_texts(&path, &texts, &["synth seed 5, obstacle 1", "1σ of estimate (synth seed 5, obstacle 1)"]);
    }

    /// Gives the run in `dir` a map: a wall 1 m thick along y = 40 from x = 0 to 150, a wall of no
    /// thickness along x = 75 from y = 50 to 60 and a triangle far out, about (300, 300); and
    /// particles at step 10 about (75, 40), across the first wall.
    fn add_map(dir: &Path) {
        let mut s = RunDir::new(dir).scenario().unwrap();
        s.map.walls = vec![
            swarm_common::config::Wall { from: [0.0, 40.0], to: [150.0, 40.0], thickness: 1.0 },
            swarm_common::config::Wall { from: [75.0, 50.0], to: [75.0, 60.0], thickness: 0.0 },
        ];
        s.map.polygons =
            vec![swarm_common::config::Polygon { points: vec![[300.0, 300.0], [310.0, 300.0], [300.0, 310.0]] }];
        std::fs::write(dir.join("scenario.toml"), toml::to_string(&s).unwrap()).unwrap();
        let mut csv = "step,px,py\n".to_string();
        for i in 0..50 {
            let a = f64::from(i) * 0.7;
            writeln!(csv, "10,{},{}", 75.0 + 3.0 * cos(a), 40.0 + 3.0 * sin(a)).unwrap();
        }
        std::fs::write(dir.join("particles.csv"), csv).unwrap();
    }

    /// The `points` of every <polygon> filled with the map's grey, in pixels.
    fn map_polygons(path: &Path) -> Vec<Vec<(f64, f64)>> {
        let text = std::fs::read_to_string(path).unwrap();
        let doc = roxmltree::Document::parse(&text).unwrap();
        let fill = format!("#{:02X}{:02X}{:02X}", MAP_FILL.0, MAP_FILL.1, MAP_FILL.2);
        doc.descendants()
            .filter(|n| n.has_tag_name("polygon") && n.attribute("fill") == Some(fill.as_str()))
            .map(|n| {
                let pairs = n.attribute("points").unwrap().split_whitespace();
                pairs
                    .map(|p| {
                        let (x, y) = p.split_once(',').unwrap();
                        (x.parse().unwrap(), y.parse().unwrap())
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn the_figures_of_the_plane_draw_the_map_grey_under_the_rest() {
        let tmp = crate::TempDir::new("swarm-plot", "map").unwrap();
        let (open, walled) = (tmp.join("open"), tmp.join("walled"));
        write_run(&open, 4, Some(10.0));
        write_run(&walled, 4, Some(10.0));
        add_map(&walled);
        std::fs::copy(walled.join("particles.csv"), open.join("particles.csv")).unwrap();
        let run = Run::load(&walled).unwrap();
        assert_eq!(run.map.len(), 3);
        assert_eq!(run.map[1], [(75.0, 50.0), (75.0, 60.0)]);
        let draw = |dir: &Path| write_figures(&[dir.to_path_buf()], &dir.join("figures")).unwrap();
        let (open_figures, walled_figures) = (draw(&open), draw(&walled));
        let names = |w: &[PathBuf]| w.iter().map(|p| p.file_name().unwrap().to_owned()).collect::<Vec<_>>();
        assert_eq!(names(&open_figures), names(&walled_figures));
        let within = |p: &(f64, f64)| {
            (0.0..=f64::from(TRAJECTORY_SIZE.0)).contains(&p.0) && (0.0..=f64::from(TRAJECTORY_SIZE.1)).contains(&p.1)
        };
        let [trajectories, _, _, particles] = &walled_figures[..] else { panic!("{walled_figures:?}") };
        // trajectories.svg: all of the map, the far triangle too (the axes hold it), inside the chart.
        let polygons = map_polygons(trajectories);
        assert_eq!(polygons.len(), 2, "the wall's rectangle and the triangle: {polygons:?}");
        assert!(polygons.iter().flatten().all(within), "{polygons:?}");
        assert_eq!(polygons[1].len(), 3, "the triangle whole: {polygons:?}");
        let (texts, counts) = parse_svg(trajectories);
        assert_texts(trajectories, &texts, &["map (walls and polygons)"]);
        assert_legend_outside(trajectories, &["map (walls and polygons)"]);
        // The segment, 2 px, and the outlines of the two polygons, 1 px, in the map's edge grey.
        let svg = std::fs::read_to_string(trajectories).unwrap();
        let edge = format!("#{:02X}{:02X}{:02X}", MAP_EDGE.0, MAP_EDGE.1, MAP_EDGE.2);
        assert_eq!(svg.matches(&format!(r#"stroke="{edge}" stroke-width="2""#)).count(), 1, "the segment");
        assert_eq!(svg.matches(&format!(r#"stroke="{edge}" stroke-width="1""#)).count(), 2, "the outlines");
        // The map is drawn before (under) the series: the main robot's path comes after it.
        let main = svg.find(&format!(r#"stroke="{}""#, ROBOT_COLORS[0].to_uppercase())).unwrap();
        assert!(svg.find(r##"<polygon opacity="1" fill="#B4B4B4""##).unwrap() < main);
        let (_, open_counts) = parse_svg(&open_figures[0]);
        assert_eq!(counts.get("polygon"), Some(&(open_counts.get("polygon").copied().unwrap_or(0) + 2)));
        // particles.svg: only the wall across the particles, cut at the chart's edges.
        let polygons = map_polygons(particles);
        assert_eq!(polygons.len(), 1, "{polygons:?}");
        assert!(polygons[0].iter().all(within), "{polygons:?}");
        let (texts, _) = parse_svg(particles);
        assert_texts(particles, &texts, &["map (walls and polygons)"]);
        // Without a map, nothing of it.
        for path in &open_figures {
            let svg = std::fs::read_to_string(path).unwrap();
            assert!(map_polygons(path).is_empty() && !svg.contains("map (walls"), "{}", path.display());
        }
    }

    #[test]
    fn no_runs_is_an_error() {
        assert!(write_figures(&[], Path::new("/nonexistent")).is_err());
    }
}
