//! SVG figures drawn from run directories.
//!
//! [`write_figures`] reads each run directory's `trajectory.csv`, `summary.json` and, when present,
//! `scenario.toml`, and writes its figures:
//!
//! - `trajectories.svg` (cf. the paper's Fig. 5): the paths of the main robot, the observers and the
//!   obstacle, the safety circle of radius D around the obstacle at the main robot's closest
//!   approach, and, for the first run, the main robot's obstacle estimate with its 2-sigma ellipse
//!   every [`ESTIMATE_EVERY`] steps;
//! - `distance.svg`: the true main-robot-to-obstacle distance over time, with a line at D;
//! - `estimate_error.svg`: the distance between the main robot's estimate of the obstacle position
//!   and the true position over time, with the estimate's own 1-sigma for the first run;
//! - `particles.svg` (cf. the paper's Fig. 6), when the first run logged particles
//!   (`output.particle_steps`): the main robot's particle clouds at those steps.
//!
//! Text is measured with DejaVu Sans, embedded from `assets/`; the SVG files name the generic
//! `sans-serif` family, so a viewer renders the text with its own sans-serif font.

use anyhow::{Context, Result, bail, ensure};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Safe distance D (m) used when a run has no `scenario.toml` or it sets no `mpc.safe_distance`.
pub const DEFAULT_SAFE_DISTANCE: f64 = 10.0;

/// Steps between two estimates (with their ellipses) drawn in `trajectories.svg`.
pub const ESTIMATE_EVERY: u64 = 10;

/// DejaVu Sans (see `assets/DejaVuSans-LICENSE.txt`); plotters needs a font to lay out text.
const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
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

/// Reads the given run directories and writes `trajectories.svg`, `distance.svg` and
/// `estimate_error.svg` into `out_dir` (created if needed), returning the paths written.
///
/// Each run directory must hold `trajectory.csv` and `summary.json`; `scenario.toml` is optional
/// and only read for `mpc.safe_distance` (default [`DEFAULT_SAFE_DISTANCE`]). Runs are overlaid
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
    let particles_csv = run_dirs[0].join("particles.csv");
    if particles_csv.exists() {
        let text =
            std::fs::read_to_string(&particles_csv).with_context(|| format!("reading {}", particles_csv.display()))?;
        let snapshots = parse_particles(&text).with_context(|| format!("parsing {}", particles_csv.display()))?;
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

/// A robot's estimate of the obstacle: position mean and position covariance (xx, xy, yy).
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
    estimate: Option<Estimate>,
}

/// The logged tracks of one run.
#[derive(Debug)]
struct Run {
    label: String,
    safe_distance: f64,
    /// The main robot's goal (`main.goal` of `scenario.toml`, when present), m.
    goal: Option<(f64, f64)>,
    obstacle: Vec<Sample>,
    main: Vec<Sample>,
    observers: Vec<Vec<Sample>>,
}

impl Run {
    fn load(dir: &Path) -> Result<Run> {
        let csv_path = dir.join("trajectory.csv");
        let text = std::fs::read_to_string(&csv_path).with_context(|| format!("reading {}", csv_path.display()))?;
        let Tracks { obstacle, mut robots } =
            parse_trajectory(&text).with_context(|| format!("parsing {}", csv_path.display()))?;
        ensure!(!obstacle.is_empty(), "{} has no obstacle rows", csv_path.display());
        let main = robots.remove(&0).with_context(|| format!("{} has no robot0 rows", csv_path.display()))?;
        Ok(Run {
            label: run_label(dir)?,
            safe_distance: safe_distance(dir)?,
            goal: goal(dir),
            obstacle,
            main,
            observers: robots.into_values().collect(),
        })
    }

    /// The true obstacle position by step.
    fn obstacle_by_step(&self) -> HashMap<u64, (f64, f64)> {
        self.obstacle.iter().map(|s| (s.step, s.pos)).collect()
    }

    /// (time, distance) from the main robot to the obstacle at each step where both are logged.
    fn distances(&self) -> Vec<(f64, f64)> {
        let obstacle = self.obstacle_by_step();
        self.main.iter().filter_map(|s| obstacle.get(&s.step).map(|&o| (s.time, dist(s.pos, o)))).collect()
    }

    /// Main robot and obstacle positions at the step of closest approach.
    fn closest_approach(&self) -> Option<((f64, f64), (f64, f64))> {
        let obstacle = self.obstacle_by_step();
        self.main
            .iter()
            .filter_map(|s| obstacle.get(&s.step).map(|&o| (s.pos, o)))
            .filter(|&(r, o)| dist(r, o).is_finite())
            .min_by(|a, b| dist(a.0, a.1).total_cmp(&dist(b.0, b.1)))
    }

    /// (time, |estimate - truth|, 1-sigma) at each step where the main robot has an estimate.
    fn estimate_errors(&self) -> Vec<(f64, f64, f64)> {
        let obstacle = self.obstacle_by_step();
        self.main
            .iter()
            .filter_map(|s| {
                let e = s.estimate?;
                let truth = obstacle.get(&s.step)?;
                Some((s.time, dist(e.pos, *truth), cov_axes(e.cov).0.sqrt()))
            })
            .collect()
    }
}

/// "`<scenario>` seed `<seed>`" from the run's `summary.json`, with its `output.label` (what
/// `--set` or the sweep's grid point changed) from `scenario.toml` in parentheses.
fn run_label(dir: &Path) -> Result<String> {
    let path = dir.join("summary.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let summary: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let scenario = summary["scenario"]
        .as_str()
        .with_context(|| format!("{}: `scenario` is missing or not a string", path.display()))?;
    let seed = match &summary["seed"] {
        serde_json::Value::Number(n) => n.to_string(),
        serde_json::Value::String(s) => s.clone(),
        _ => bail!("{}: `seed` is missing or not a number", path.display()),
    };
    let label = std::fs::read_to_string(dir.join("scenario.toml"))
        .ok()
        .and_then(|t| toml::from_str::<toml::Value>(&t).ok())
        .and_then(|doc| Some(doc.get("output")?.get("label")?.as_str()?.to_string()))
        .filter(|l| !l.is_empty());
    Ok(match label {
        Some(l) => format!("{scenario} seed {seed} ({l})"),
        None => format!("{scenario} seed {seed}"),
    })
}

/// `mpc.safe_distance` from the run's `scenario.toml`, or [`DEFAULT_SAFE_DISTANCE`].
fn safe_distance(dir: &Path) -> Result<f64> {
    let path = dir.join("scenario.toml");
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(DEFAULT_SAFE_DISTANCE),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let doc: toml::Value = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let Some(value) = doc.get("mpc").and_then(|mpc| mpc.get("safe_distance")) else {
        return Ok(DEFAULT_SAFE_DISTANCE);
    };
    let d = value
        .as_float()
        .or_else(|| value.as_integer().map(|i| i as f64))
        .with_context(|| format!("{}: mpc.safe_distance is not a number", path.display()))?;
    ensure!(d.is_finite() && d >= 0.0, "{}: mpc.safe_distance = {d} is not a distance", path.display());
    Ok(d)
}

/// `main.goal` from the run's `scenario.toml`, if it has one.
fn goal(dir: &Path) -> Option<(f64, f64)> {
    let doc: toml::Value = toml::from_str(&std::fs::read_to_string(dir.join("scenario.toml")).ok()?).ok()?;
    let g = doc.get("main")?.get("goal")?.as_array()?;
    let num = |v: &toml::Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
    Some((num(g.first()?)?, num(g.get(1)?)?))
}

/// The tracks of `trajectory.csv`: the obstacle, and each robot by index (0 is the main robot).
#[derive(Debug, Default)]
struct Tracks {
    obstacle: Vec<Sample>,
    robots: BTreeMap<u32, Vec<Sample>>,
}

/// Column indices of the fields that the figures use.
struct Columns {
    count: usize,
    step: usize,
    time: usize,
    entity: usize,
    px: usize,
    py: usize,
    est: [usize; 5],
}

impl Columns {
    fn from_header(header: &str) -> Result<Columns> {
        let names: Vec<&str> = header.split(',').map(str::trim).collect();
        let col = |name: &str| names.iter().position(|n| *n == name).with_context(|| format!("no `{name}` column"));
        Ok(Columns {
            count: names.len(),
            step: col("step")?,
            time: col("time_s")?,
            entity: col("entity")?,
            px: col("px")?,
            py: col("py")?,
            est: [col("est_px")?, col("est_py")?, col("est_cxx")?, col("est_cxy")?, col("est_cyy")?],
        })
    }
}

fn parse_trajectory(text: &str) -> Result<Tracks> {
    let mut lines = text.lines().enumerate().filter(|(_, line)| !line.trim().is_empty());
    let (_, header) = lines.next().context("the file is empty")?;
    let cols = Columns::from_header(header)?;
    let mut tracks = Tracks::default();
    for (i, line) in lines {
        let (entity, sample) = parse_row(line, &cols).with_context(|| format!("line {}", i + 1))?;
        if entity == "obstacle" {
            tracks.obstacle.push(sample);
        } else if let Some(index) = entity.strip_prefix("robot").and_then(|n| n.parse::<u32>().ok()) {
            tracks.robots.entry(index).or_default().push(sample);
        } else {
            bail!("line {}: unknown entity {entity:?}", i + 1);
        }
    }
    tracks.obstacle.sort_by_key(|s| s.step);
    for samples in tracks.robots.values_mut() {
        samples.sort_by_key(|s| s.step);
    }
    Ok(tracks)
}

fn parse_row<'a>(line: &'a str, cols: &Columns) -> Result<(&'a str, Sample)> {
    let fields: Vec<&str> = line.split(',').map(str::trim).collect();
    ensure!(fields.len() == cols.count, "{} fields where the header has {}", fields.len(), cols.count);
    let num = |i: usize| -> Result<Option<f64>> {
        let field = fields[i];
        if field.is_empty() {
            return Ok(None);
        }
        field.parse().map(Some).with_context(|| format!("field {} ({field:?}) is not a number", i + 1))
    };
    let req = |i: usize| num(i)?.with_context(|| format!("field {} is empty", i + 1));
    let estimate = match num(cols.est[0])? {
        None => None,
        Some(px) => {
            let [_, py, cxx, cxy, cyy] = cols.est;
            Some(Estimate { pos: (px, req(py)?), cov: [req(cxx)?, req(cxy)?, req(cyy)?] })
        }
    };
    let step = fields[cols.step];
    let sample = Sample {
        step: step.parse().with_context(|| format!("step {step:?} is not a step number"))?,
        time: req(cols.time)?,
        pos: (req(cols.px)?, req(cols.py)?),
        estimate,
    };
    Ok((fields[cols.entity], sample))
}

// ---------------------------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------------------------

fn dist(a: (f64, f64), b: (f64, f64)) -> f64 {
    (a.0 - b.0).hypot(a.1 - b.1)
}

/// Eigen-decomposition of the symmetric 2x2 matrix [[xx, xy], [xy, yy]]: (largest eigenvalue,
/// smallest eigenvalue, angle of the largest one's eigenvector from the x axis). Negative
/// eigenvalues (from rounding) are clamped to zero.
fn cov_axes([xx, xy, yy]: [f64; 3]) -> (f64, f64, f64) {
    let mean = 0.5 * (xx + yy);
    let radius = (0.5 * (xx - yy)).hypot(xy);
    let angle = 0.5 * (2.0 * xy).atan2(xx - yy);
    ((mean + radius).max(0.0), (mean - radius).max(0.0), angle)
}

/// Closed polyline of the ellipse {p : (p - c)^T cov^-1 (p - c) = k^2}.
fn ellipse(center: (f64, f64), cov: [f64; 3], k: f64) -> Vec<(f64, f64)> {
    const N: usize = 64;
    let (l1, l2, angle) = cov_axes(cov);
    let (a, b) = (k * l1.sqrt(), k * l2.sqrt());
    let (sin, cos) = angle.sin_cos();
    (0..=N)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / N as f64;
            let (u, v) = (a * t.cos(), b * t.sin());
            (center.0 + cos * u - sin * v, center.1 + sin * u + cos * v)
        })
        .collect()
}

fn circle(center: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    ellipse(center, [r * r, 0.0, r * r], 1.0)
}

/// An axis-aligned box in data coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Bounds {
    x: (f64, f64),
    y: (f64, f64),
}

impl Bounds {
    /// The smallest box holding every finite point, or None if there is none.
    fn of(points: impl IntoIterator<Item = (f64, f64)>) -> Option<Bounds> {
        points.into_iter().filter(|p| p.0.is_finite() && p.1.is_finite()).fold(None, |b, (x, y)| {
            let Some(b) = b else { return Some(Bounds { x: (x, x), y: (y, y) }) };
            Some(Bounds { x: (b.x.0.min(x), b.x.1.max(x)), y: (b.y.0.min(y), b.y.1.max(y)) })
        })
    }

    /// Grows each side by `frac` of the span, and a zero span to one of 2.
    fn padded(self, frac: f64) -> Bounds {
        let pad = |(lo, hi): (f64, f64)| {
            if hi - lo > 1e-9 {
                let d = frac * (hi - lo);
                (lo - d, hi + d)
            } else {
                (lo - 1.0, hi + 1.0)
            }
        };
        Bounds { x: pad(self.x), y: pad(self.y) }
    }

    /// Grows the box about its centre so that one metre spans as many pixels along x as along y
    /// in a plotting area of `px` pixels.
    fn with_equal_aspect(self, px: (u32, u32)) -> Bounds {
        let (w, h) = (f64::from(px.0.max(1)), f64::from(px.1.max(1)));
        let per_px = ((self.x.1 - self.x.0) / w).max((self.y.1 - self.y.0) / h);
        let around = |(lo, hi): (f64, f64), n: f64| {
            let c = 0.5 * (lo + hi);
            (c - 0.5 * per_px * n, c + 0.5 * per_px * n)
        };
        Bounds { x: around(self.x, w), y: around(self.y, h) }
    }
}

// ---------------------------------------------------------------------------------------------
// Figures
// ---------------------------------------------------------------------------------------------

#[derive(Clone, Copy, Debug, PartialEq)]
enum Dash {
    Solid,
    Dashed,
    Dotted,
}

/// A polyline, with a legend entry when labelled; a labelled series without points is a legend
/// entry only.
struct Series {
    label: Option<String>,
    color: RGBAColor,
    width: u32,
    dash: Dash,
    points: Vec<(f64, f64)>,
}

impl Series {
    fn new(color: impl Color, width: u32, dash: Dash, points: Vec<(f64, f64)>) -> Series {
        let points = points.into_iter().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        Series { label: None, color: color.to_rgba(), width, dash, points }
    }

    fn label(mut self, label: impl Into<String>) -> Series {
        self.label = Some(label.into());
        self
    }
}

/// A filled dot of `radius` pixels (or another [`Shape`]).
struct Marker {
    pos: (f64, f64),
    color: RGBAColor,
    radius: i32,
    shape: Shape,
}

/// How a marker is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Shape {
    /// A filled dot.
    Dot,
    /// A hollow square: where a path starts.
    Start,
    /// A hollow five-pointed star: the main robot's goal.
    Goal,
}

impl Marker {
    fn dot(pos: (f64, f64), color: impl Color, radius: i32) -> Marker {
        Marker { pos, color: color.to_rgba(), radius, shape: Shape::Dot }
    }
}

/// A legend entry's sample: a line, points, or a marker.
#[derive(Debug, Clone, Copy)]
enum Glyph {
    Line { color: RGBAColor, width: u32, dash: Dash },
    Points(RGBAColor),
    Marker(Shape, RGBAColor),
}

/// Width of the legend panel to the right of every chart, pixels: the legend never covers data.
const LEGEND_WIDTH: u32 = 300;
/// Height of one legend row, pixels.
const LEGEND_ROW: i32 = 22;

/// A chart of polylines and dots in data coordinates, with a title, axis descriptions and legend.
struct Figure {
    title: &'static str,
    x_desc: &'static str,
    y_desc: &'static str,
    size: (u32, u32),
    /// Same scale on both axes (for maps); otherwise the y axis starts at zero or below.
    equal_aspect: bool,
    series: Vec<Series>,
    markers: Vec<Marker>,
    /// Legend entries after the labelled series' own.
    legend: Vec<(Glyph, String)>,
}

impl Figure {
    fn bounds(&self, plot_px: (u32, u32)) -> Bounds {
        let points =
            self.series.iter().flat_map(|s| s.points.iter().copied()).chain(self.markers.iter().map(|m| m.pos));
        let bounds = Bounds::of(points).unwrap_or(Bounds { x: (0.0, 1.0), y: (0.0, 1.0) });
        if self.equal_aspect {
            return bounds.padded(0.05).with_equal_aspect(plot_px);
        }
        // The x axis (time) spans the data exactly; the y axis starts at zero, or below if the
        // data do, with 5 % head room.
        let padded = bounds.padded(0.05);
        let x = if bounds.x.1 - bounds.x.0 > 1e-9 { bounds.x } else { padded.x };
        let lo = bounds.y.0.min(0.0);
        let hi = if bounds.y.1 - lo > 1e-9 { bounds.y.1 } else { lo + 1.0 };
        let pad = 0.05 * (hi - lo);
        Bounds { x, y: (if lo < 0.0 { lo - pad } else { 0.0 }, hi + pad) }
    }

    fn draw(&self, path: &Path) -> Result<()> {
        let root = SVGBackend::new(path, (self.size.0 + LEGEND_WIDTH, self.size.1)).into_drawing_area();
        root.fill(&WHITE)?;
        let titled = root.titled(self.title, (FONT, TITLE_SIZE))?;
        let (area, legend_area) = titled.split_horizontally(self.size.0);
        // Building a chart draws nothing; the first one only measures the plotting area.
        let plot_px = chart_builder(&area).build_cartesian_2d(0.0..1.0, 0.0..1.0)?.plotting_area().dim_in_pixel();
        let b = self.bounds(plot_px);
        let mut chart = chart_builder(&area).build_cartesian_2d(b.x.0..b.x.1, b.y.0..b.y.1)?;
        chart
            .configure_mesh()
            .x_desc(self.x_desc)
            .y_desc(self.y_desc)
            .axis_desc_style((FONT, AXIS_DESC_SIZE))
            .label_style((FONT, LABEL_SIZE))
            .x_label_formatter(&tick_label)
            .y_label_formatter(&tick_label)
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()?;
        let mut legend = Vec::new();
        for s in &self.series {
            let style = s.color.stroke_width(s.width);
            match s.dash.pattern() {
                None => chart.draw_series(LineSeries::new(s.points.iter().copied(), style))?,
                Some((on, off)) => {
                    chart.draw_series(DashedLineSeries::new(s.points.iter().copied(), on, off, style))?
                }
            };
            if let Some(label) = &s.label {
                legend.push((Glyph::Line { color: s.color, width: s.width, dash: s.dash }, label.clone()));
            }
        }
        for m in &self.markers {
            chart.plotting_area().draw(&(EmptyElement::at(m.pos) + marker_element(m.shape, m.radius, m.color)))?;
        }
        legend.extend(self.legend.iter().cloned());
        draw_legend(&legend_area, &legend)?;
        root.present()?;
        Ok(())
    }
}

/// A marker as pixel offsets around its anchor.
fn marker_element<DB: DrawingBackend>(shape: Shape, r: i32, color: RGBAColor) -> DynElement<'static, DB, (i32, i32)> {
    match shape {
        Shape::Dot => Circle::new((0, 0), r, color.filled()).into_dyn(),
        Shape::Start => Rectangle::new([(-r, -r), (r, r)], color.stroke_width(2)).into_dyn(),
        Shape::Goal => {
            let pts: Vec<(i32, i32)> = (0..=10)
                .map(|i| {
                    let a = -std::f64::consts::FRAC_PI_2 + f64::from(i) * std::f64::consts::PI / 5.0;
                    let len = if i % 2 == 1 { 0.45 } else { 1.0 } * f64::from(r);
                    ((len * a.cos()).round() as i32, (len * a.sin()).round() as i32)
                })
                .collect();
            PathElement::new(pts, color.stroke_width(2)).into_dyn()
        }
    }
}

/// The legend, one row per entry, in the panel right of the chart (the rows that fit).
fn draw_legend<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, entries: &[(Glyph, String)]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let rows = ((area.dim_in_pixel().1 as i32 - 2 * MARGIN as i32) / LEGEND_ROW).max(1) as usize;
    // What does not fit is said, not dropped silently.
    let more = entries.len().saturating_sub(rows);
    let shown = if more > 0 { rows - 1 } else { rows };
    if more > 0 {
        let y = MARGIN as i32 + LEGEND_ROW * shown as i32 + LEGEND_ROW / 2;
        let text = format!("... and {} more", more + 1);
        area.draw(&Text::new(text, (44, y - 8), (FONT, LABEL_SIZE).into_font().color(&LEGEND_COLOR)))?;
    }
    for (i, (glyph, label)) in entries.iter().take(shown).enumerate() {
        let y = MARGIN as i32 + LEGEND_ROW * i as i32 + LEGEND_ROW / 2;
        let (x0, x1) = (8, 36);
        match *glyph {
            Glyph::Line { color, width, dash } => {
                let style = color.stroke_width(width);
                let ends = vec![(x0, y), (x1, y)];
                match dash.pattern() {
                    None => area.draw(&PathElement::new(ends, style))?,
                    Some((on, off)) => area.draw(&DashedPathElement::new(ends, on, off, style))?,
                }
            }
            Glyph::Points(color) => {
                for dx in [10, 17, 24, 31] {
                    area.draw(&Circle::new((dx, y + if dx % 2 == 0 { -2 } else { 2 }), 2, color.filled()))?;
                }
            }
            Glyph::Marker(shape, color) => {
                let r = if shape == Shape::Dot { 4 } else { 6 };
                area.draw(&(EmptyElement::at(((x0 + x1) / 2, y)) + marker_element(shape, r, color)))?;
            }
        }
        area.draw(&Text::new(label.clone(), (x1 + 8, y - 8), (FONT, LABEL_SIZE).into_font().color(&LEGEND_COLOR)))?;
    }
    Ok(())
}

impl Dash {
    /// (dash, gap) lengths in pixels, or None for a solid line.
    fn pattern(self) -> Option<(u32, u32)> {
        match self {
            Dash::Solid => None,
            Dash::Dashed => Some((8, 5)),
            Dash::Dotted => Some((2, 4)),
        }
    }
}

/// A tick value with at most three decimals and no trailing zeros: "20", "2.5", "-0.125".
fn tick_label(v: &f64) -> String {
    if v.abs() < 5e-4 {
        return "0".into();
    }
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn chart_builder<'a, 'b, DB: DrawingBackend>(area: &'a DrawingArea<DB, Shift>) -> ChartBuilder<'a, 'b, DB> {
    let mut builder = ChartBuilder::on(area);
    builder.margin(MARGIN).x_label_area_size(X_LABEL_AREA).y_label_area_size(Y_LABEL_AREA);
    builder
}

/// [`ROBOT_COLORS`]`[i]`, repeating.
fn robot_color(i: usize) -> RGBColor {
    let hex = ROBOT_COLORS[i % ROBOT_COLORS.len()];
    let v = u32::from_str_radix(&hex[1..], 16).unwrap_or(0);
    RGBColor((v >> 16) as u8, (v >> 8) as u8, v as u8)
}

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
        series.push(Series::new(OBSTACLE_COLOR, 2, Dash::Dotted, positions(&run.obstacle)));
        markers.extend(time_ticks(&run.obstacle, OBSTACLE_COLOR));
        markers.extend(start_marker(&run.obstacle, OBSTACLE_COLOR));
        let label = if single { format!("main robot ({})", run.label) } else { run.label.clone() };
        // The main robots' entries first in the legend, in run order.
        series.insert(i, Series::new(color, 2, Dash::Solid, positions(&run.main)).label(label));
        markers.extend(time_ticks(&run.main, color));
        markers.extend(start_marker(&run.main, color));
        if let Some(goal) = run.goal {
            markers.push(Marker { pos: goal, color: color.to_rgba(), radius: 9, shape: Shape::Goal });
        }
        if let Some((robot, obstacle)) = run.closest_approach() {
            series.push(Series::new(SAFETY_COLOR.mix(0.8), 1, Dash::Solid, circle(obstacle, run.safe_distance)));
            markers.push(Marker::dot(robot, color, 4));
            markers.push(Marker::dot(obstacle, OBSTACLE_COLOR, 4));
        }
    }
    let first = &runs[0];
    for s in first.main.iter().filter(|s| s.step % ESTIMATE_EVERY == 0) {
        if let Some(e) = s.estimate {
            series.push(Series::new(ESTIMATE_COLOR, 1, Dash::Solid, ellipse(e.pos, e.cov, 2.0)));
            markers.push(Marker::dot(e.pos, ESTIMATE_COLOR, 2));
        }
    }
    // The line styles and markers, after the robots' and runs' own entries.
    let observers = runs.iter().map(|r| r.observers.len()).max().unwrap_or(0);
    if observers > 0 && !(single && observers <= LEGEND_OBSERVERS) {
        let what = if single { format!("observers 1-{observers}, a colour each") } else { "observers".into() };
        legend.push((Glyph::Line { color: LEGEND_COLOR.to_rgba(), width: 1, dash: Dash::Dashed }, what));
    }
    legend.push((
        Glyph::Line { color: OBSTACLE_COLOR.to_rgba(), width: 2, dash: Dash::Dotted },
        "obstacle (true)".into(),
    ));
    legend.push((
        Glyph::Line { color: SAFETY_COLOR.to_rgba(), width: 1, dash: Dash::Solid },
        "safety circle D at closest approach".into(),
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
    Figure {
        title: "Trajectories",
        x_desc: "x (m)",
        y_desc: "y (m)",
        size: TRAJECTORY_SIZE,
        equal_aspect: true,
        series,
        markers,
        legend,
    }
}

/// One logged step's particle positions.
type Snapshot = (u64, Vec<(f64, f64)>);

/// `particles.csv` rows (step, px, py) grouped by step, in file order.
fn parse_particles(text: &str) -> Result<Vec<Snapshot>> {
    let mut out: Vec<Snapshot> = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        ensure!(f.len() == 3, "line {}: expected step,px,py", i + 1);
        let step: u64 = f[0].parse().with_context(|| format!("line {}: bad step", i + 1))?;
        let p = (f[1].parse::<f64>()?, f[2].parse::<f64>()?);
        match out.last_mut() {
            Some((s, ps)) if *s == step => ps.push(p),
            _ => out.push((step, vec![p])),
        }
    }
    Ok(out)
}

/// The main robot's particles at the logged steps, with the true obstacle and the main robot.
fn particles_figure(run: &Run, snapshots: &[Snapshot]) -> Figure {
    let obstacle = run.obstacle_by_step();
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
    legend.push((Glyph::Marker(Shape::Dot, OBSTACLE_COLOR.to_rgba()), "obstacle (true) at those steps".into()));
    legend.push((Glyph::Marker(Shape::Dot, robot_color(0).to_rgba()), "main robot at those steps".into()));
    Figure {
        title: "Particles of the main robot's filter",
        x_desc: "x (m)",
        y_desc: "y (m)",
        size: TRAJECTORY_SIZE,
        equal_aspect: true,
        series: Vec::new(),
        markers,
        legend,
    }
}

fn distance_figure(runs: &[Run]) -> Figure {
    let mut series: Vec<Series> = runs
        .iter()
        .enumerate()
        .map(|(i, run)| Series::new(robot_color(i), 2, Dash::Solid, run.distances()).label(run.label.as_str()))
        .collect();
    let t_max = runs.iter().flat_map(|r| r.main.iter().map(|s| s.time)).filter(|t| t.is_finite()).fold(0.0, f64::max);
    let mut ds: Vec<f64> = runs.iter().map(|r| r.safe_distance).collect();
    ds.sort_by(f64::total_cmp);
    ds.dedup();
    for d in ds {
        let line = vec![(0.0, d), (t_max, d)];
        series.push(Series::new(BLACK, 1, Dash::Dashed, line).label(format!("safe distance D = {d} m")));
    }
    Figure {
        title: "Distance to obstacle",
        x_desc: "time (s)",
        y_desc: "distance (m)",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series,
        markers: Vec::new(),
        legend: Vec::new(),
    }
}

fn estimate_error_figure(runs: &[Run]) -> Figure {
    let mut series = Vec::new();
    for (i, run) in runs.iter().enumerate() {
        let errors = run.estimate_errors();
        let error_points = errors.iter().map(|&(t, e, _)| (t, e)).collect();
        series.push(Series::new(robot_color(i), 2, Dash::Solid, error_points).label(run.label.as_str()));
        let sigma = errors.iter().map(|&(t, _, s)| (t, s)).collect();
        series
            .push(Series::new(robot_color(i), 1, Dash::Dashed, sigma).label(format!("1σ of estimate ({})", run.label)));
    }
    Figure {
        title: "Main robot: obstacle estimate error, and its own 1σ (dashed)",
        x_desc: "time (s)",
        y_desc: "position error (m)",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series,
        markers: Vec::new(),
        legend: Vec::new(),
    }
}

/// One line of an interval figure: its label and, per x value (as given on the command line),
/// the estimate there with its 95 % interval `(value, low, high)` (NaN bounds: no interval).
pub type IntervalSeries = (String, Vec<(String, (f64, f64, f64))>);

/// A small SVG (as text, for inlining in a page): `title` against `x_desc`, each series' means
/// joined by a line, with error bars of their 95 % intervals. The x values are placed by value when
/// every one is a number, otherwise in first-seen order as categories. The y axis spans the data
/// (151.4 against 151.5 m must not look flat), and the lines are set a little apart along x, so
/// lines with equal values stay visible side by side.
pub fn interval_svg(title: &str, x_desc: &str, series: &[IntervalSeries]) -> Result<String> {
    register_font()?;
    let mut xs: Vec<&str> = Vec::new();
    for (_, pts) in series {
        for (x, _) in pts {
            if !xs.contains(&x.as_str()) {
                xs.push(x);
            }
        }
    }
    let numeric: Option<Vec<f64>> = xs.iter().map(|x| x.parse::<f64>().ok().filter(|v| v.is_finite())).collect();
    let place = |x: &str| -> f64 {
        match &numeric {
            Some(_) => x.parse().unwrap_or(f64::NAN),
            None => xs.iter().position(|v| *v == x).map_or(f64::NAN, |i| i as f64),
        }
    };
    let finite = |v: &f64| v.is_finite();
    let all_x: Vec<f64> = xs.iter().map(|x| place(x)).filter(finite).collect();
    let (x0, x1) = all_x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (x0, x1) = if x0.is_finite() && x1 > x0 { (x0, x1) } else { (x0.min(0.0) - 0.5, x1.max(0.0) + 0.5) };
    let pad = 0.06 * (x1 - x0);
    let ys: Vec<f64> =
        series.iter().flat_map(|(_, p)| p.iter().flat_map(|(_, (m, lo, hi))| [*m, *lo, *hi])).filter(finite).collect();
    let (ylo, y1) = ys.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    let (ylo, y1) = match (ylo.is_finite(), y1 > ylo) {
        (false, _) => (0.0, 1.0),
        // Padded, but never below 0 for data that cannot be (rates, lengths, times).
        (true, true) => {
            ((ylo - 0.08 * (y1 - ylo)).max(if ylo >= 0.0 { 0.0 } else { f64::NEG_INFINITY }), y1 + 0.08 * (y1 - ylo))
        }
        // One value: a span around it.
        (true, false) => (ylo - 0.5 * ylo.abs().max(1e-3), ylo + 0.5 * ylo.abs().max(1e-3)),
    };
    // Line i of n sits (i - (n - 1) / 2) * 1.5 % of the x range off its value (less for many lines).
    let step = 0.015f64.min(0.1 / series.len().max(1) as f64);
    let dodge = |i: usize| (i as f64 - (series.len() as f64 - 1.0) / 2.0) * step * (x1 - x0 + 2.0 * pad);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (520, 360)).into_drawing_area();
        root.fill(&WHITE)?;
        let titled = root.titled(title, (FONT, 18.0))?;
        // The legend below the chart: a row per line (at most 6).
        let legend_px = 2 * MARGIN + LEGEND_ROW as u32 * series.len().clamp(1, 6) as u32;
        let (area, legend_area) = titled.split_vertically(titled.dim_in_pixel().1.saturating_sub(legend_px));
        let mut chart = ChartBuilder::on(&area)
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d((x0 - pad)..(x1 + pad), ylo..y1)?;
        let labels = xs.clone();
        let categorical = numeric.is_none();
        let x_label = move |v: &f64| {
            if categorical {
                let i = v.round();
                if (v - i).abs() < 1e-9 && i >= 0.0 {
                    labels.get(i as usize).map_or(String::new(), |s| s.to_string())
                } else {
                    String::new()
                }
            } else {
                tick_label(v)
            }
        };
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .axis_desc_style((FONT, 14.0))
            .label_style((FONT, 12.0))
            .x_label_formatter(&x_label)
            .y_label_formatter(&tick_label)
            .x_labels(if categorical { xs.len().max(2) * 4 + 1 } else { 8 })
            .light_line_style(RGBColor(238, 238, 238))
            .draw()?;
        let mut legend = Vec::new();
        for (i, (label, pts)) in series.iter().enumerate() {
            let color = robot_color(i);
            let mut p: Vec<(f64, f64, f64, f64)> = pts
                .iter()
                .map(|(x, (m, lo, hi))| (place(x) + dodge(i), *m, *lo, *hi))
                .filter(|(x, m, _, _)| x.is_finite() && m.is_finite())
                .collect();
            p.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart.draw_series(LineSeries::new(p.iter().map(|&(x, m, _, _)| (x, m)), color.stroke_width(2)))?;
            // Error bars: the interval, with caps 2 % of the axis wide.
            let cap = 0.01 * (x1 - x0 + 2.0 * pad);
            for &(x, _, lo, hi) in p.iter().filter(|(_, _, lo, hi)| lo.is_finite() && hi.is_finite()) {
                for seg in
                    [vec![(x, lo), (x, hi)], vec![(x - cap, lo), (x + cap, lo)], vec![(x - cap, hi), (x + cap, hi)]]
                {
                    chart.plotting_area().draw(&PathElement::new(seg, color.stroke_width(1)))?;
                }
            }
            chart.draw_series(p.iter().map(|&(x, m, _, _)| Circle::new((x, m), 3, color.filled())))?;
            legend.push((Glyph::Line { color: color.to_rgba(), width: 2, dash: Dash::Solid }, label.clone()));
        }
        draw_legend(&legend_area, &legend)?;
        root.present()?;
    }
    Ok(svg)
}

/// One mode's line of the scale figure: its name, (robots, median step us) and fitted exponent.
pub type ScaleSeries<'a> = (&'a str, Vec<(usize, f64)>, Option<f64>);

/// The scale figure: median step wall time against robots, both on log scales
/// (log2 of the robots, log10 of the time in ms), one line per mode, the fitted
/// growth exponent in the legend.
pub fn write_scale_figure(series: &[ScaleSeries<'_>], path: &Path) -> Result<()> {
    register_font()?;
    let lines = series
        .iter()
        .enumerate()
        .map(|(i, (mode, pts, exponent))| {
            let points = pts.iter().map(|(n, us)| ((*n as f64).log2(), (us / 1000.0).log10())).collect();
            let label = match exponent {
                Some(e) => format!("{mode}: ~ N^{e:.2}"),
                None => (*mode).to_string(),
            };
            Series::new(robot_color(i), 2, Dash::Solid, points).label(label)
        })
        .collect();
    let markers = series
        .iter()
        .enumerate()
        .flat_map(|(i, (_, pts, _))| {
            pts.iter().map(move |(n, us)| Marker::dot(((*n as f64).log2(), (us / 1000.0).log10()), robot_color(i), 3))
        })
        .collect();
    Figure {
        title: "Step wall time against swarm size",
        x_desc: "log2 robots",
        y_desc: "log10 median step wall time (ms)",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series: lines,
        markers,
        legend: Vec::new(),
    }
    .draw(path)
}

/// One scenario's reliability points: (requested risk, measured rate, its
/// Wilson interval's low and high end).
pub type ReliabilitySeries<'a> = (&'a str, Vec<(f64, f64, f64, f64)>);

/// The reliability diagram: measured violation rate against requested risk,
/// one line per scenario with its 95 % intervals as bars, and the diagonal
/// (a calibrated controller's points lie on or below it).
pub fn write_reliability_figure(series: &[ReliabilitySeries<'_>], path: &Path) -> Result<()> {
    register_font()?;
    let top = series.iter().flat_map(|(_, pts)| pts.iter().map(|p| p.0.max(p.3))).fold(0.05, f64::max) * 1.05;
    let mut lines = vec![
        Series::new(RGBColor(90, 90, 90), 1, Dash::Dashed, vec![(0.0, 0.0), (top, top)]).label("measured = requested"),
    ];
    let mut markers = Vec::new();
    for (i, (name, pts)) in series.iter().enumerate() {
        let color = robot_color(i);
        lines.push(Series::new(color, 2, Dash::Solid, pts.iter().map(|p| (p.0, p.1)).collect()).label(*name));
        for &(req, rate, lo, hi) in pts {
            lines.push(Series::new(color, 1, Dash::Solid, vec![(req, lo), (req, hi)]));
            markers.push(Marker::dot((req, rate), color, 3));
        }
    }
    Figure {
        title: "Chance constraint: measured against requested collision risk",
        x_desc: "requested risk per horizon (mpc.risk)",
        y_desc: "measured margin-violation rate per episode",
        size: LINE_CHART_SIZE,
        equal_aspect: false,
        series: lines,
        markers,
        legend: Vec::new(),
    }
    .draw(path)
}

/// One panel of a heat map: its title, the value of each cell (`values[delay][loss]`, NaN for
/// none), and how a value is printed in its cell.
pub struct HeatPanel<'a> {
    /// Panel title (the metric and its unit).
    pub title: &'a str,
    /// Values by row (y axis) then column (x axis).
    pub values: Vec<Vec<f64>>,
    /// Decimals printed in the cells.
    pub digits: usize,
}

/// A sequential colour (light yellow to dark blue) for `f` in 0..=1.
fn sequential(f: f64) -> RGBColor {
    const STOPS: [(f64, (f64, f64, f64)); 4] = [
        (0.0, (255.0, 255.0, 204.0)),
        (0.35, (161.0, 218.0, 180.0)),
        (0.7, (65.0, 182.0, 196.0)),
        (1.0, (37.0, 52.0, 148.0)),
    ];
    let f = if f.is_finite() { f.clamp(0.0, 1.0) } else { 0.0 };
    let i = STOPS.iter().position(|s| s.0 >= f).unwrap_or(STOPS.len() - 1).max(1);
    let ((a, ca), (b, cb)) = (STOPS[i - 1], STOPS[i]);
    let t = if b > a { (f - a) / (b - a) } else { 0.0 };
    let mix = |x: f64, y: f64| (x + t * (y - x)).round() as u8;
    RGBColor(mix(ca.0, cb.0), mix(ca.1, cb.1), mix(ca.2, cb.2))
}

/// Heat maps side by side over the same grid: x categories (`x_labels`), y categories
/// (`y_labels`), each cell coloured by its value within the panel's range and labelled with it.
pub fn write_heatmaps(
    title: &str,
    (x_desc, x_labels): (&str, &[String]),
    (y_desc, y_labels): (&str, &[String]),
    panels: &[HeatPanel<'_>],
    path: &Path,
) -> Result<()> {
    register_font()?;
    ensure!(!x_labels.is_empty() && !y_labels.is_empty(), "a heat map needs at least one cell");
    let width = 430 * panels.len().max(1) as u32;
    let root = SVGBackend::new(path, (width, 430)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = root.titled(title, (FONT, 22.0))?;
    let (nx, ny) = (x_labels.len(), y_labels.len());
    for (panel, sub) in panels.iter().zip(area.split_evenly((1, panels.len().max(1)))) {
        let finite: Vec<f64> = panel.values.iter().flatten().copied().filter(|v| v.is_finite()).collect();
        let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut chart = ChartBuilder::on(&sub)
            .caption(panel.title, (FONT, 17.0))
            .margin(MARGIN)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(0.0..nx as f64, 0.0..ny as f64)?;
        // Cell i spans [i, i + 1]; its label sits at the centre i + 0.5.
        let label = |labels: &[String], v: &f64| {
            let i = (v - 0.5).round();
            if (v - 0.5 - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .axis_desc_style((FONT, 15.0))
            .label_style((FONT, 14.0))
            .x_labels(2 * nx + 1)
            .y_labels(2 * ny + 1)
            .x_label_formatter(&|v| label(x_labels, v))
            .y_label_formatter(&|v| label(y_labels, v))
            .draw()?;
        for (j, row) in panel.values.iter().enumerate().take(ny) {
            for (i, &v) in row.iter().enumerate().take(nx) {
                let f = if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
                let color = if v.is_finite() { sequential(f) } else { RGBColor(230, 230, 230) };
                let (x, y) = (i as f64, j as f64);
                chart.draw_series(std::iter::once(Rectangle::new([(x, y), (x + 1.0, y + 1.0)], color.filled())))?;
                let text = if v.is_finite() { format!("{v:.*}", panel.digits) } else { "-".into() };
                // Dark text on light cells, white on dark ones.
                let ink = if f > 0.6 && v.is_finite() { WHITE } else { BLACK };
                let centre = plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Center,
                    plotters::style::text_anchor::VPos::Center,
                );
                let style = TextStyle::from((FONT, 15.0).into_font()).color(&ink).pos(centre);
                chart.draw_series(std::iter::once(Text::new(text, (x + 0.5, y + 0.5), style)))?;
            }
        }
    }
    root.present()?;
    Ok(())
}

/// A line with its 95 % band: name, colour index, dashed or not, and (x, value, band low, band
/// high) points.
pub type BandSeries<'a> = (&'a str, usize, bool, Vec<(f64, f64, f64, f64)>);

/// Panels side by side, each a set of lines with shaded 95 % bands against the same x axis.
pub fn write_band_curves(title: &str, x_desc: &str, panels: &[(&str, Vec<BandSeries<'_>>)], path: &Path) -> Result<()> {
    register_font()?;
    let width = 430 * panels.len().max(1) as u32;
    let root = SVGBackend::new(path, (width, 430)).into_drawing_area();
    root.fill(&WHITE)?;
    let area = root.titled(title, (FONT, 22.0))?;
    for ((y_desc, series), sub) in panels.iter().zip(area.split_evenly((1, panels.len().max(1)))) {
        let pts = series.iter().flat_map(|s| s.3.iter().flat_map(|&(x, m, lo, hi)| [(x, m), (x, lo), (x, hi)]));
        let b = Bounds::of(pts).unwrap_or(Bounds { x: (0.0, 1.0), y: (0.0, 1.0) }).padded(0.05);
        let y0 = if b.y.0 > 0.0 && b.y.0 < 0.3 * b.y.1 { 0.0 } else { b.y.0 };
        let mut chart = chart_builder(&sub).build_cartesian_2d(b.x.0..b.x.1, y0..b.y.1)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(*y_desc)
            .axis_desc_style((FONT, 15.0))
            .label_style((FONT, 14.0))
            .x_label_formatter(&tick_label)
            .y_label_formatter(&tick_label)
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()?;
        for (name, color, dashed, points) in series {
            let c = robot_color(*color);
            let band: Vec<(f64, f64)> = points
                .iter()
                .map(|&(x, m, _, hi)| (x, if hi.is_finite() { hi } else { m }))
                .chain(points.iter().rev().map(|&(x, m, lo, _)| (x, if lo.is_finite() { lo } else { m })))
                .filter(|p| p.1.is_finite())
                .collect();
            if points.len() > 1 {
                chart.draw_series(std::iter::once(Polygon::new(band, c.mix(0.18).filled())))?;
            }
            let line: Vec<(f64, f64)> = points.iter().map(|&(x, m, _, _)| (x, m)).filter(|p| p.1.is_finite()).collect();
            let style = c.stroke_width(2);
            let anno = if *dashed {
                chart.draw_series(DashedLineSeries::new(line.clone(), 8, 5, style))?
            } else {
                chart.draw_series(LineSeries::new(line.clone(), style))?
            };
            let dash = *dashed;
            anno.label(*name).legend(move |(x, y)| {
                let ends = vec![(x, y), (x + 24, y)];
                if dash {
                    DashedPathElement::new(ends, 8, 5, style).into_dyn()
                } else {
                    PathElement::new(ends, style).into_dyn()
                }
            });
            chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font((FONT, 13.0))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fmt::Write as _;

    const HEADER: &str =
        "step,time_s,entity,px,py,vx,vy,ux,uy,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy,status,fused";

    /// A synthetic run: the obstacle moves up along x = 75, the main robot flies from (150, 0) to
    /// (0, 0), two observers fly out; estimates lag the obstacle by half a metre and tighten.
    fn synthetic_csv(steps: u64) -> String {
        let mut csv = format!("{HEADER}\n");
        for k in 0..=steps {
            let t = 0.1 * k as f64;
            let last = k == steps;
            let obstacle = (75.0, -20.0 + 8.0 * t);
            writeln!(csv, "{k},{t},obstacle,{},{},0,8,,,,,,,,,,,", obstacle.0, obstacle.1).unwrap();
            let f = k as f64 / steps as f64;
            let robots = [
                (150.0 * (1.0 - f), 15.0 * (std::f64::consts::PI * f).sin()),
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

    fn write_run(dir: &Path, seed: u64, safe_distance: Option<f64>) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("trajectory.csv"), synthetic_csv(45)).unwrap();
        let summary = format!(r#"{{"scenario": "synth", "seed": {seed}, "min_distance_m": 11.0, "steps": 45}}"#);
        std::fs::write(dir.join("summary.json"), summary).unwrap();
        if let Some(d) = safe_distance {
            std::fs::write(
                dir.join("scenario.toml"),
                format!("name = \"synth\"\n\n[main]\ngoal = [0.0, 0.0]\n\n[mpc]\nsafe_distance = {d}\n"),
            )
            .unwrap();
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
        assert_eq!(run.safe_distance, 9.0);
        assert_eq!((run.obstacle.len(), run.main.len(), run.observers.len()), (46, 46, 2));
        assert!(run.main[45].estimate.is_none());
        let e = run.main[0].estimate.unwrap();
        assert_eq!(e, Estimate { pos: (75.5, -20.5), cov: [4.0, 0.1, 2.0] });

        let errors = run.estimate_errors();
        assert_eq!(errors.len(), 45);
        assert!(errors.iter().all(|&(_, err, _)| (err - 0.5f64.hypot(0.5)).abs() < 1e-9));
        let (_, l2, _) = cov_axes([4.0, 0.1, 2.0]);
        assert!((errors[0].2 - (6.0 - l2).sqrt()).abs() < 1e-12);

        let d = run.distances();
        let (r, o) = run.closest_approach().unwrap();
        let min = d.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        assert_eq!(dist(r, o), min);
    }

    #[test]
    fn scenario_toml_is_optional() {
        let tmp = crate::TempDir::new("swarm-plot", "toml").unwrap();
        assert_eq!(safe_distance(tmp.path()).unwrap(), DEFAULT_SAFE_DISTANCE);
        std::fs::write(tmp.join("scenario.toml"), "[mpc]\nhorizon = 20\n").unwrap();
        assert_eq!(safe_distance(tmp.path()).unwrap(), DEFAULT_SAFE_DISTANCE);
        std::fs::write(tmp.join("scenario.toml"), "[mpc]\nsafe_distance = 8\n").unwrap();
        assert_eq!(safe_distance(tmp.path()).unwrap(), 8.0);
        std::fs::write(tmp.join("scenario.toml"), "[mpc]\nsafe_distance = \"far\"\n").unwrap();
        assert!(safe_distance(tmp.path()).is_err());
    }

    #[test]
    fn malformed_trajectories_are_errors() {
        let err = |text: &str| format!("{:#}", parse_trajectory(text).unwrap_err());
        assert!(err("").contains("empty"));
        assert!(err("step,time_s,entity,px\n").contains("`py`"));
        let row = "0,0,robot0,1,2,0,0,,,,,,,,,,,";
        assert!(err(&format!("{HEADER}\n{row}\n0,0,drone,1,2,0,0,,,,,,,,,,,\n")).contains("unknown entity \"drone\""));
        assert!(err(&format!("{HEADER}\n0,0,robot0,1,x,0,0,,,,,,,,,,,\n")).contains("not a number"));
        assert!(err(&format!("{HEADER}\n0,0,robot0,1,2\n")).contains("fields"));
        assert!(err(&format!("{HEADER}\n0,0,robot0,1,2,0,0,,,5,,,,,,,,\n")).contains("empty"));
        let tracks = parse_trajectory(&format!("{HEADER}\n{row}\n")).unwrap();
        assert_eq!(tracks.robots[&0][0].pos, (1.0, 2.0));
    }

    #[test]
    fn ellipse_axes_follow_the_covariance() {
        // Variance 9 along x and 1 along y: the 2-sigma ellipse spans ±6 in x and ±2 in y.
        let pts = ellipse((1.0, -1.0), [9.0, 0.0, 1.0], 2.0);
        let b = Bounds::of(pts).unwrap();
        assert!((b.x.0 + 5.0).abs() < 1e-9 && (b.x.1 - 7.0).abs() < 1e-9, "{b:?}");
        assert!((b.y.0 + 3.0).abs() < 1e-2 && (b.y.1 - 1.0).abs() < 1e-2, "{b:?}");
        // Correlated: the major axis lies along the diagonal.
        let (l1, l2, angle) = cov_axes([2.0, 1.0, 2.0]);
        assert!((l1 - 3.0).abs() < 1e-12 && (l2 - 1.0).abs() < 1e-12);
        assert!((angle - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }

    #[test]
    fn equal_aspect_keeps_the_box_and_matches_scales() {
        let b = Bounds { x: (0.0, 100.0), y: (-10.0, 10.0) }.with_equal_aspect((400, 300));
        let (sx, sy) = ((b.x.1 - b.x.0) / 400.0, (b.y.1 - b.y.0) / 300.0);
        assert!((sx - sy).abs() < 1e-12);
        assert_eq!(b.x, (0.0, 100.0));
        assert!(b.y.0 <= -10.0 && b.y.1 >= 10.0);
    }

    #[test]
    fn tick_labels_drop_trailing_zeros() {
        let labels: Vec<_> = [0.0, -0.0, 1e-12, 20.0, 2.5, -0.125, 0.1 + 0.2, 1234.0].iter().map(tick_label).collect();
        assert_eq!(labels, ["0", "0", "0", "20", "2.5", "-0.125", "0.3", "1234"]);
    }

    #[test]
    fn line_chart_y_axis_starts_at_zero() {
        let series = vec![Series::new(BLACK, 1, Dash::Solid, vec![(0.0, 5.0), (2.0, 15.0)])];
        let fig = Figure {
            title: "t",
            x_desc: "x",
            y_desc: "y",
            size: LINE_CHART_SIZE,
            equal_aspect: false,
            series,
            markers: Vec::new(),
            legend: Vec::new(),
        };
        assert_eq!(fig.bounds((100, 100)), Bounds { x: (0.0, 2.0), y: (0.0, 15.75) });
    }

    #[test]
    fn interval_figures_span_their_data_and_keep_equal_lines_apart() {
        let line = |label: &str| -> IntervalSeries {
            let pts = [("0", 151.4), ("0.5", 151.5)].map(|(x, m)| (x.to_string(), (m, m - 0.02, m + 0.02)));
            (label.to_string(), pts.to_vec())
        };
        let svg = interval_svg("path length (m)", "comm.drop_probability", &[line("case3"), line("case4")]).unwrap();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        // The y ticks lie around the data, not down to 0.
        let ticks: Vec<f64> = doc.descendants().filter_map(|n| n.text()?.trim().parse::<f64>().ok()).collect();
        let ys: Vec<f64> = ticks.iter().copied().filter(|v| *v > 1.0).collect();
        assert!(!ys.is_empty() && ys.iter().all(|y| (151.0..152.0).contains(y)), "{ticks:?}");
        // Two lines of equal values: their points side by side, four dots at four places.
        let mut cx: Vec<String> = doc
            .descendants()
            .filter(|n| n.has_tag_name("circle"))
            .filter_map(|n| n.attribute("cx").map(String::from))
            .collect();
        cx.sort();
        cx.dedup();
        assert_eq!(cx.len(), 4, "{cx:?}");
    }

    #[test]
    fn no_runs_is_an_error() {
        assert!(write_figures(&[], Path::new("/nonexistent")).is_err());
    }
}
