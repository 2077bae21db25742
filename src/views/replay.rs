//! `swarm replay`: rerun a run directory's recorded scenario and check that
//! the outputs are identical.

use crate::rundir::RunDir;
use crate::runners::sim::run_in_process;
use anyhow::Context;
use std::path::Path;

/// The first difference between two trajectories: step, entity and column.
#[derive(Debug, Clone, PartialEq)]
pub struct Difference {
    /// 1-based line number in trajectory.csv.
    pub line: usize,
    /// Step of that row (or the raw text when the row cannot be read).
    pub step: String,
    /// Entity of that row.
    pub entity: String,
    /// Column that differs.
    pub field: String,
    /// Recorded value.
    pub recorded: String,
    /// Replayed value.
    pub replayed: String,
}

impl std::fmt::Display for Difference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "trajectory.csv line {}: step {}, {}, field {}: recorded {:?}, replayed {:?}",
            self.line, self.step, self.entity, self.field, self.recorded, self.replayed
        )
    }
}

/// Compares two trajectory.csv texts; `None` when identical.
pub fn first_difference(recorded: &str, replayed: &str) -> Option<Difference> {
    let header: Vec<&str> = replayed.lines().next().unwrap_or("").split(',').collect();
    let (mut a, mut b) = (recorded.lines(), replayed.lines());
    let mut line = 0;
    loop {
        line += 1;
        match (a.next(), b.next()) {
            (None, None) => return None,
            (x, y) if x == y => continue,
            (x, y) => {
                let xs: Vec<&str> = x.unwrap_or("").split(',').collect();
                let ys: Vec<&str> = y.unwrap_or("").split(',').collect();
                let row = if y.is_some() { &ys } else { &xs };
                let col = (0..xs.len().max(ys.len())).find(|&i| xs.get(i) != ys.get(i)).unwrap_or(0);
                return Some(Difference {
                    line,
                    step: row.first().unwrap_or(&"").to_string(),
                    entity: row.get(2).unwrap_or(&"").to_string(),
                    field: header.get(col).map_or(format!("column {}", col + 1), |h| h.to_string()),
                    recorded: x.map_or("<missing row>".into(), |_| xs.get(col).unwrap_or(&"").to_string()),
                    replayed: y.map_or("<missing row>".into(), |_| ys.get(col).unwrap_or(&"").to_string()),
                });
            }
        }
    }
}

/// Why `dir` cannot be replayed, if it cannot: it is not a run directory, or
/// its run was cut short (a replay would re-simulate everything only to
/// differ where the recording stops).
pub fn not_replayable(dir: &Path) -> Option<String> {
    if !dir.is_dir() {
        return Some(format!("{}: no such run directory", dir.display()));
    }
    for f in ["scenario.toml", "trajectory.csv", "summary.json"] {
        if !dir.join(f).is_file() {
            return Some(format!("{}: not a complete run directory ({f} is missing)", dir.display()));
        }
    }
    let Ok(summary) = RunDir::new(dir).summary() else {
        return Some(format!("{}/summary.json: not a summary written by swarm", dir.display()));
    };
    if !summary.complete {
        return Some(format!(
            "{}: the run was cut short after {} steps (summary.json has complete: false); only complete runs can be replayed",
            dir.display(),
            summary.steps
        ));
    }
    None
}

/// Reruns `dir`'s `scenario.toml` in one process; returns the first
/// difference from the recorded trajectory or summary, if any.
pub fn replay(dir: &Path) -> anyhow::Result<Option<String>> {
    if let Some(why) = not_replayable(dir) {
        anyhow::bail!(why);
    }
    let scenario = crate::load_scenario(Some(&dir.join("scenario.toml"))).map_err(|e| anyhow::anyhow!("{e}"))?;
    let recorded = std::fs::read_to_string(dir.join("trajectory.csv"))
        .with_context(|| format!("reading {}/trajectory.csv", dir.display()))?;
    let outcome = run_in_process(&scenario)?;
    if let Some(d) = first_difference(&recorded, &outcome.trajectory) {
        return Ok(Some(d.to_string()));
    }
    let mut a = serde_json::to_value(RunDir::new(dir).summary()?)?;
    let mut b = serde_json::to_value(&outcome.summary)?;
    for v in [&mut a, &mut b] {
        if let Some(m) = v.as_object_mut() {
            // Timing fields (`*_us`, `wall_s`) are the only ones that may differ.
            m.retain(|k, _| !k.ends_with("_us") && k != "wall_s");
            // Why a robot was lost is worded by the transport that saw it; who and when must agree.
            if let Some(serde_json::Value::Array(lost)) = m.get_mut("lost_robots") {
                lost.iter_mut().filter_map(|l| l.as_object_mut()).for_each(|l| {
                    l.remove("reason");
                });
            }
        }
    }
    if a != b {
        let (ma, mb) = (a.as_object().cloned().unwrap_or_default(), b.as_object().cloned().unwrap_or_default());
        let key = mb.keys().chain(ma.keys()).find(|k| ma.get(*k) != mb.get(*k)).cloned().unwrap_or_default();
        return Ok(Some(format!(
            "summary.json field {key}: recorded {}, replayed {}",
            ma.get(&key).map_or("missing".into(), |v| v.to_string()),
            mb.get(&key).map_or("missing".into(), |v| v.to_string())
        )));
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_difference_names_step_entity_and_field() {
        let a = "step,time_s,entity,px\n0,0,obstacle,1\n0,0,robot0,2\n";
        let b = "step,time_s,entity,px\n0,0,obstacle,1\n0,0,robot0,3\n";
        let d = first_difference(a, b).unwrap();
        assert_eq!((d.line, d.step.as_str(), d.entity.as_str(), d.field.as_str()), (3, "0", "robot0", "px"));
        assert!(first_difference(a, a).is_none());
        assert_eq!(first_difference(a, "step,time_s,entity,px\n0,0,obstacle,1\n").unwrap().replayed, "<missing row>");
    }
}
