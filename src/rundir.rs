//! The files of a finished run directory, read back typed ([`RunDir`]): the
//! summary, the resolved scenario, `trajectory.csv` as a table, the plans, the
//! particle snapshots, and every robot's exact positions for replaying
//! message fates from the link models. The figures, the replay page, the
//! recording, sweeps, shards and `swarm replay` all read runs through here.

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
        let Some(id) = row[c_entity].strip_prefix("robot").and_then(|n| n.parse::<usize>().ok()) else { continue };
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

/// The robots lost during the run and the step each was lost at (`summary.json`'s `lost_robots`).
pub fn lost_robots(summary: &Summary) -> Vec<(u32, u64)> {
    summary.lost_robots.iter().map(|l| (l.robot, l.step)).collect()
}
