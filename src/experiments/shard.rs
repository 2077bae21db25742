//! Sweeps on a cluster: `swarm sweep --shard I/N` runs one shard of a sweep
//! (the runs whose index in the sweep's stable order is I modulo N) and
//! describes it in `shard.json`; `swarm sweep merge` checks that a set of
//! shard directories covers the sweep exactly once and writes its tables.
//!
//! The order is the one [`crate::experiments::sweep::tasks`] gives: scenario file, grid
//! point, seed. The cluster's scheduler starts the shards (a Slurm job array,
//! a Kubernetes Indexed Job); nothing here talks to it beyond reading the
//! index it sets.

use crate::experiments::sweep::Task;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Which shard of how many.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// This shard's index, 0-based.
    pub index: usize,
    /// How many shards the sweep is split into.
    pub count: usize,
}

impl Shard {
    /// Parses `I/N` (0 <= I < N).
    pub fn parse(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard {s:?}: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) =
            (i.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// The shard the cluster's scheduler gave this process, if any: a Slurm
    /// job array (`SLURM_ARRAY_TASK_ID` counted from `SLURM_ARRAY_TASK_MIN` in
    /// steps of `SLURM_ARRAY_TASK_STEP`, of `SLURM_ARRAY_TASK_COUNT`), or a Kubernetes Indexed Job
    /// (`JOB_COMPLETION_INDEX`, of `SWARM_SHARD_COUNT`: the Job's
    /// `completions`, which Kubernetes does not put in the environment).
    pub fn from_env(var: impl Fn(&str) -> Option<String>) -> Result<Option<Shard>, String> {
        let num = |name: &str| -> Result<Option<usize>, String> {
            var(name)
                .map(|v| v.trim().parse::<usize>().map_err(|_| format!("{name}={v:?}: expected a whole number")))
                .transpose()
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let count = num("SLURM_ARRAY_TASK_COUNT")?
                .ok_or("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not: give --shard I/N")?;
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            // `--array=0-30:2` numbers its tasks 0, 2, 4, ...: the step divides it out.
            let step = num("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1).max(1);
            let offset = id
                .checked_sub(min)
                .ok_or(format!("SLURM_ARRAY_TASK_ID = {id} is below SLURM_ARRAY_TASK_MIN = {min}"))?;
            if offset % step != 0 {
                return Err(format!(
                    "SLURM_ARRAY_TASK_ID = {id} is not on the array's grid (min {min}, step {step}): give --shard I/N"
                ));
            }
            let index = offset / step;
            return Self::checked(index, count, "SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_COUNT")
                .map(Some);
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num("SWARM_SHARD_COUNT")?.ok_or(
                "JOB_COMPLETION_INDEX is set but SWARM_SHARD_COUNT is not: set it to the Job's completions, or give --shard I/N",
            )?;
            return Self::checked(index, count, "JOB_COMPLETION_INDEX", "SWARM_SHARD_COUNT").map(Some);
        }
        Ok(None)
    }

    fn checked(index: usize, count: usize, i: &str, n: &str) -> Result<Shard, String> {
        if count == 0 || index >= count {
            return Err(format!("{i} = {index} and {n} = {count}: expected 0 <= index < count"));
        }
        Ok(Shard { index, count })
    }

    /// Whether the run at `index` of the sweep's order is this shard's.
    pub fn owns(&self, index: usize) -> bool {
        index % self.count == self.index
    }
}

/// One run of the sweep, as a shard records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunEntry {
    /// Its index in the sweep's order.
    pub index: usize,
    /// Scenario name plus grid point.
    pub label: String,
    /// Its directory, relative to the shard's.
    pub dir: String,
    /// Its scenario's name, which its summary must carry.
    #[serde(default)]
    pub scenario: String,
    /// Its seed, likewise.
    #[serde(default)]
    pub seed: u64,
    /// Its grid point, `KEY=VALUE` per `--grid` axis (the merged tables' axis columns).
    #[serde(default)]
    pub point: Vec<String>,
}

/// `shard.json`: what a shard ran, of which sweep, with which program.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardFile {
    /// This shard.
    pub shard: Shard,
    /// A hash of the whole sweep's definition: every run's directory and resolved scenario, in order.
    pub definition: String,
    /// Runs in the whole sweep.
    pub total_runs: usize,
    /// The program (`provenance.json`'s version, revision and dirty flag).
    pub program: serde_json::Value,
    /// This shard's runs.
    pub runs: Vec<RunEntry>,
}

/// A hash of the sweep `tasks` (FNV-1a over each run's directory and resolved scenario).
pub fn definition(tasks: &[Task]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for t in tasks {
        let text = format!("{}\t{}\t{}\n", t.dir, t.scenario.fingerprint(), t.scenario.seed);
        for b in text.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

/// The program that runs a shard: what all shards of a sweep must share.
pub fn program() -> serde_json::Value {
    let p = crate::provenance();
    serde_json::json!({"version": p["version"], "revision": p["revision"], "dirty": p["dirty"]})
}

/// The shard's part of `tasks` (with their indices) and its `shard.json`.
pub fn select(tasks: &[Task], shard: Shard) -> (Vec<Task>, ShardFile) {
    let mine: Vec<(usize, &Task)> = tasks.iter().enumerate().filter(|(i, _)| shard.owns(*i)).collect();
    let file = ShardFile {
        shard,
        definition: definition(tasks),
        total_runs: tasks.len(),
        program: program(),
        runs: mine
            .iter()
            .map(|(i, t)| RunEntry {
                index: *i,
                label: t.label.clone(),
                dir: t.dir.clone(),
                scenario: t.scenario.name.clone(),
                seed: t.scenario.seed,
                point: t.point.clone(),
            })
            .collect(),
    };
    (mine.into_iter().map(|(_, t)| t.clone()).collect(), file)
}

/// Why shards cannot be merged (exit 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct MergeError(pub String);

/// The merged sweep: every run's (entry, directory, summary) in the sweep's order.
pub type Merged = Vec<(RunEntry, PathBuf, swarm_world::record::Summary)>;

/// Reads the shard directories and checks that they are shards of one sweep,
/// by one program, that every shard is there once, and that every run of the
/// sweep is there exactly once with a complete summary.
pub fn merge(dirs: &[PathBuf]) -> Result<Merged> {
    let mut shards: Vec<(PathBuf, ShardFile)> = Vec::new();
    for d in dirs {
        let path = d.join("shard.json");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            MergeError(format!("{}: {e} (not a shard directory of `swarm sweep --shard`)", path.display()))
        })?;
        let f: ShardFile = serde_json::from_str(&text).map_err(|e| MergeError(format!("{}: {e}", path.display())))?;
        shards.push((d.clone(), f));
    }
    let Some((first_dir, first)) = shards.first().cloned() else {
        bail!(MergeError("no shard directories given".into()))
    };
    let mut problems = Vec::new();
    for (d, f) in &shards[1..] {
        if f.definition != first.definition || f.total_runs != first.total_runs || f.shard.count != first.shard.count {
            problems.push(format!(
                "{} ran another sweep (definition {}, {} runs in {} shards) than {} (definition {}, {} runs in {} shards)",
                d.display(),
                f.definition,
                f.total_runs,
                f.shard.count,
                first_dir.display(),
                first.definition,
                first.total_runs,
                first.shard.count
            ));
        }
        if f.program != first.program {
            problems.push(format!(
                "{} ran program {} but {} ran {}",
                d.display(),
                f.program,
                first_dir.display(),
                first.program
            ));
        }
    }
    if !problems.is_empty() {
        bail!(MergeError(problems.join("\n")));
    }
    let count = first.shard.count;
    for i in 0..count {
        let with: Vec<String> =
            shards.iter().filter(|(_, f)| f.shard.index == i).map(|(d, _)| d.display().to_string()).collect();
        match with.len() {
            0 => problems.push(format!("shard {i}/{count} is missing")),
            1 => {}
            _ => problems.push(format!("shard {i}/{count} is given {} times: {}", with.len(), with.join(", "))),
        }
    }
    let mut by_index: Vec<Vec<(PathBuf, &RunEntry)>> = vec![Vec::new(); first.total_runs];
    for (d, f) in &shards {
        for r in &f.runs {
            match by_index.get_mut(r.index) {
                Some(slot) => slot.push((d.join(&r.dir), r)),
                None => problems.push(format!(
                    "{}: run {} is beyond the sweep's {} runs",
                    d.display(),
                    r.index,
                    first.total_runs
                )),
            }
        }
    }
    if !problems.is_empty() {
        bail!(MergeError(problems.join("\n")));
    }
    let mut merged = Vec::new();
    let mut missing = Vec::new();
    for (i, slot) in by_index.iter().enumerate() {
        match slot.as_slice() {
            [] => missing.push(format!("run {i} is in no shard")),
            [(dir, entry)] => match read_summary(dir) {
                // The summary must be this run's, not one copied or left from another.
                Some(s) if s.scenario == entry.scenario && s.seed == entry.seed => {
                    merged.push((RunEntry::clone(entry), dir.clone(), s))
                }
                Some(s) => missing.push(format!(
                    "run {i} ({}): its summary.json is of {} seed {}, not {} seed {}",
                    dir.display(),
                    s.scenario,
                    s.seed,
                    entry.scenario,
                    entry.seed
                )),
                None => {
                    missing.push(format!("run {i} ({} in {}) has no complete summary.json", entry.dir, dir.display()))
                }
            },
            many => missing.push(format!(
                "run {i} is in {} shards: {}",
                many.len(),
                many.iter().map(|(d, _)| d.display().to_string()).collect::<Vec<_>>().join(", ")
            )),
        }
    }
    if !missing.is_empty() {
        let n = missing.len();
        let shown: Vec<String> = missing.into_iter().take(20).collect();
        bail!(MergeError(format!(
            "{n} of {} runs missing or duplicated:\n{}{}",
            first.total_runs,
            shown.join("\n"),
            if n > 20 { format!("\n... and {} more", n - 20) } else { String::new() }
        )));
    }
    Ok(merged)
}

fn read_summary(dir: &Path) -> Option<swarm_world::record::Summary> {
    crate::rundir::RunDir::new(dir).complete_summary()
}

/// Writes `shard.json` into `out`.
pub fn write_shard_file(out: &Path, f: &ShardFile) -> Result<()> {
    crate::write_atomic(
        &out.join("shard.json"),
        &(serde_json::to_string_pretty(f).context("encoding shard.json")? + "\n"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_cover_every_index_once() {
        assert_eq!(Shard::parse("1/3"), Ok(Shard { index: 1, count: 3 }));
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
        let shards: Vec<Shard> = (0..3).map(|index| Shard { index, count: 3 }).collect();
        for i in 0..20 {
            assert_eq!(shards.iter().filter(|s| s.owns(i)).count(), 1);
        }
    }

    #[test]
    fn the_scheduler_sets_the_shard() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
        };
        assert_eq!(Shard::from_env(env(&[])), Ok(None));
        const SLURM: &[(&str, &str)] =
            &[("SLURM_ARRAY_TASK_ID", "5"), ("SLURM_ARRAY_TASK_COUNT", "4"), ("SLURM_ARRAY_TASK_MIN", "3")];
        assert_eq!(Shard::from_env(env(SLURM)), Ok(Some(Shard { index: 2, count: 4 })));
        const STEPPED: &[(&str, &str)] = &[
            ("SLURM_ARRAY_TASK_ID", "6"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
        ];
        assert_eq!(Shard::from_env(env(STEPPED)), Ok(Some(Shard { index: 3, count: 4 })));
        const K8S: &[(&str, &str)] = &[("JOB_COMPLETION_INDEX", "0"), ("SWARM_SHARD_COUNT", "2")];
        assert_eq!(Shard::from_env(env(K8S)), Ok(Some(Shard { index: 0, count: 2 })));
        let e = Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "0")])).unwrap_err();
        assert!(e.contains("SWARM_SHARD_COUNT"), "{e}");
        let e = Shard::from_env(env(&[("SLURM_ARRAY_TASK_ID", "4"), ("SLURM_ARRAY_TASK_COUNT", "4")])).unwrap_err();
        assert!(e.contains("SLURM_ARRAY_TASK_COUNT = 4"), "{e}");
    }
}
