//! The files of a finished run directory, read back: `trajectory.csv` as a
//! table, the plans, the particle snapshots, the robots lost, and every
//! message's fate replayed from the link models. The replay page
//! ([`crate::page`]) and the recording ([`crate::recording`]) are both made from these.

use anyhow::{Context, Result, ensure};
use std::collections::BTreeMap;
use std::path::Path;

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
        let mut lines = text.lines().filter(|l| !l.trim().is_empty());
        let names: Vec<String> = lines
            .next()
            .with_context(|| format!("{} is empty", path.display()))?
            .split(',')
            .map(|s| s.trim().to_string())
            .collect();
        let mut rows = Vec::new();
        for (i, l) in lines.enumerate() {
            let row: Vec<String> = l.split(',').map(|s| s.trim().to_string()).collect();
            ensure!(
                row.len() == names.len(),
                "{} line {}: {} fields where the header has {}",
                path.display(),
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
pub fn lost_robots(summary: &serde_json::Value) -> Vec<(u32, u64)> {
    summary["lost_robots"]
        .as_array()
        .map(|a| a.iter().filter_map(|l| Some((l["robot"].as_u64()? as u32, l["step"].as_u64()?))).collect())
        .unwrap_or_default()
}
