//! The swarm simulator's user-facing layer: scenario loading, the
//! single-process runner, and run outputs.

// The arguments' doc comments are the commands' --help text, drawn by clap, not rustdoc:
// they name paths such as `runs/<scenario>-seed<N>` as a user types them.
#[allow(rustdoc::invalid_html_tags)]
pub mod cli;
pub mod experiments;
pub mod rundir;
pub mod runners;
pub mod views;

use anyhow::Context;
use std::path::Path;
use swarm_common::config::{ConfigError, Scenario};

/// The embedded default scenario (case 4 of the paper).
pub const DEFAULT_SCENARIO: &str = include_str!("../configs/case4.toml");

/// Loads and validates a scenario file, or the embedded default when `path` is None.
pub fn load_scenario(path: Option<&Path>) -> Result<Scenario, ScenarioError> {
    load_scenario_with(path, &[])
}

/// Like [`load_scenario`], with `KEY=VALUE` overrides applied by dotted path
/// (e.g. `comm.drop_probability=0.3`, `observers.0.start=[90,40]`) before validation.
pub fn load_scenario_with(path: Option<&Path>, sets: &[String]) -> Result<Scenario, ScenarioError> {
    load_scenario_overridden(path, sets, "--set")
}

/// Like [`load_scenario_with`]; an override that cannot be applied is named
/// with `flag` (the command-line option that gave it, e.g. `--grid`).
pub fn load_scenario_overridden(path: Option<&Path>, sets: &[String], flag: &str) -> Result<Scenario, ScenarioError> {
    let (text, origin) = match path {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|e| ScenarioError::Read(p.display().to_string(), e))?,
            p.display().to_string(),
        ),
        None => (DEFAULT_SCENARIO.to_string(), "built-in default (case4)".to_string()),
    };
    let file_error = |e: String| ScenarioError::Config(origin.clone(), ConfigError::Parse(e));
    let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| file_error(e.to_string()))?;
    if let Some(toml::Value::Array(obstacles)) = table.get("obstacle") {
        return Err(file_error(format!(
            "obstacle: {} [[obstacle]] tables given: write several obstacles as [[obstacles]] tables, or one as a single [obstacle] table",
            obstacles.len()
        )));
    }
    // The file alone first, from its text: type and unknown-field errors then carry line and column.
    toml::from_str::<Scenario>(&text).map_err(|e| file_error(e.to_string()))?;
    // Then each override in turn, so a value that does not fit is blamed on the override that gave it.
    for set in sets {
        let named = |e: String| ScenarioError::Set(format!("{flag} {set}"), e);
        apply_set(&mut table, set).map_err(named)?;
        toml::Value::Table(table.clone()).try_into::<Scenario>().map_err(|e| named(e.to_string()))?;
    }
    // A resolved scenario (what a run writes, and what its robots read) has both, the first
    // obstacle repeated as `[obstacle]`: only a different `[obstacle]` (from the file or an
    // override) is a contradiction.
    let first = table.get("obstacles").and_then(|o| o.as_array()).and_then(|o| o.first());
    if table.contains_key("obstacle") && table.contains_key("obstacles") && table.get("obstacle") != first {
        let why = "obstacle and obstacles both given: write one obstacle as [obstacle] (`--set obstacle.*`), or all of them as [[obstacles]] (`--set obstacles.J.*`)";
        return Err(match sets.iter().find(|s| s.trim_start().starts_with("obstacle.")) {
            Some(set) => ScenarioError::Set(format!("{flag} {set}"), why.into()),
            None => file_error(why.into()),
        });
    }
    let s: Scenario = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| file_error(e.to_string()))?;
    let origin = if sets.is_empty() {
        origin
    } else {
        format!("{origin} with {}", sets.iter().map(|s| format!("{flag} {s}")).collect::<Vec<_>>().join(" "))
    };
    let mut s = s;
    s.resolve_obstacles();
    s.validate().map_err(|e| ScenarioError::Config(origin.clone(), e))?;
    // Generated observers become listed ones; checked again with them in place.
    s.expand_swarm();
    s.validate().map_err(|e| ScenarioError::Config(origin, e))?;
    Ok(s)
}

/// A resolved scenario sent as TOML text (e.g. by the world to a robot that joins), validated.
pub fn scenario_from_str(text: &str) -> Result<Scenario, ScenarioError> {
    let origin = "the world's scenario".to_string();
    let mut s: Scenario =
        toml::from_str(text).map_err(|e| ScenarioError::Config(origin.clone(), ConfigError::Parse(e.to_string())))?;
    s.validate().map_err(|e| ScenarioError::Config(origin.clone(), e))?;
    s.expand_swarm();
    s.validate().map_err(|e| ScenarioError::Config(origin, e))?;
    Ok(s)
}

/// The VALUE of a `KEY=VALUE` override: a TOML value, or else the text as a bare string.
pub fn set_value(raw: &str) -> toml::Value {
    match format!("v = {raw}").parse::<toml::Table>().map(|mut t| t.remove("v")) {
        Ok(Some(v)) => v,
        _ => toml::Value::String(raw.to_string()),
    }
}

/// Sets `KEY=VALUE` in a TOML table; VALUE is a TOML value, or a bare string.
/// Numeric path segments index lists (`observers.0.start`).
pub fn apply_set(table: &mut toml::Table, set: &str) -> Result<(), String> {
    let (key, raw) = set.split_once('=').ok_or("expected KEY=VALUE")?;
    let value = set_value(raw);
    let parts: Vec<&str> = key.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(format!("bad key {key:?}: expected a dotted path like comm.drop_probability"));
    }
    let mut root = toml::Value::Table(std::mem::take(table));
    let result = set_path(&mut root, &parts, value, key);
    if let toml::Value::Table(t) = root {
        *table = t;
    }
    result
}

fn set_path(node: &mut toml::Value, parts: &[&str], value: toml::Value, key: &str) -> Result<(), String> {
    let Some((head, rest)) = parts.split_first() else { return Ok(()) };
    let child = match node {
        toml::Value::Table(t) => {
            if rest.is_empty() {
                t.insert(head.to_string(), value);
                return Ok(());
            }
            t.entry(head.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()))
        }
        toml::Value::Array(a) => {
            let len = a.len();
            let idx: usize = head.parse().map_err(|_| format!("{key}: {head:?} is not an index into a list"))?;
            let elem = a.get_mut(idx).ok_or(format!("{key}: index {idx} but the list has {len} entries"))?;
            if rest.is_empty() {
                *elem = value;
                return Ok(());
            }
            elem
        }
        other => return Err(format!("{key}: {head:?} is inside a {}, not a table", other.type_str())),
    };
    set_path(child, rest, value, key)
}

/// A scenario that cannot be used (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("cannot read scenario {0}: {1}")]
    Read(String, std::io::Error),
    /// The file is not a valid scenario.
    #[error("{0}: {1}")]
    Config(String, ConfigError),
    /// A `--set` or `--grid` override (flag and `KEY=VALUE`) could not be applied.
    #[error("{0}: {1}")]
    Set(String, String),
}

/// Program version and source revision, recorded in every run directory.
pub fn provenance() -> serde_json::Value {
    serde_json::json!({
        "program": "swarm",
        "version": env!("CARGO_PKG_VERSION"),
        "revision": env!("SWARM_REVISION"),
        // Whether the build's tracked files differed from `revision` (null: git was not available).
        "dirty": match env!("SWARM_TREE_DIRTY") { "true" => serde_json::json!(true), "false" => serde_json::json!(false), _ => serde_json::Value::Null },
        "build": build_id(),
    })
}

/// Identifies the executable that made a run (a hash of its bytes; null when it cannot be read),
/// so a resumed sweep never counts a run of another build as done: a rebuilt program, dirty tree
/// or not, may give other numbers. Its bytes, not its modification time: cargo relinks an
/// unchanged program after a commit or an edit of a test, and that must not void a sweep.
pub fn build_id() -> Option<String> {
    static ID: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
    ID.get_or_init(|| {
        let exe = std::env::current_exe().ok()?;
        let bytes =
            std::fs::read(&exe).map_err(|e| eprintln!("note: {}: {e}; sweeps will not resume", exe.display())).ok()?;
        // Tens of MB in a few ms, once per process.
        Some(format!("{:016x}-{}", swarm_common::content_hash(&bytes), bytes.len()))
    })
    .clone()
}

/// A file written through a buffer into `.<name>.tmp` beside its final path
/// and renamed into place by [`PendingFile::commit`], so a killed process
/// never leaves a truncated file that looks finished, and a long trajectory
/// is never held in memory.
#[derive(Debug)]
pub struct PendingFile {
    tmp: std::path::PathBuf,
    path: std::path::PathBuf,
    writer: std::io::BufWriter<std::fs::File>,
}

impl PendingFile {
    /// Starts writing `path` (its directory must exist).
    pub fn create(path: &Path) -> anyhow::Result<Self> {
        let name = path.file_name().map_or("out".into(), |n| n.to_string_lossy().to_string());
        let tmp = path.with_file_name(format!(".{name}.tmp"));
        let file = std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        Ok(PendingFile { tmp, path: path.to_path_buf(), writer: std::io::BufWriter::new(file) })
    }

    /// Where to write the contents.
    pub fn writer(&mut self) -> &mut std::io::BufWriter<std::fs::File> {
        &mut self.writer
    }

    /// Flushes and renames the file into place.
    pub fn commit(mut self) -> anyhow::Result<()> {
        use std::io::Write;
        self.writer.flush().with_context(|| format!("writing {}", self.tmp.display()))?;
        std::fs::rename(&self.tmp, &self.path).with_context(|| format!("writing {}", self.path.display()))
    }
}

impl Drop for PendingFile {
    /// A file never committed (the run failed) leaves nothing behind.
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.tmp);
    }
}

/// A fresh directory under the system temp dir, removed with everything in it
/// when dropped (also when a test or a timing loop fails half-way).
#[derive(Debug)]
pub struct TempDir(std::path::PathBuf);

impl TempDir {
    /// Creates (empties) `<temp>/<prefix>-<pid>-<name>`.
    pub fn new(prefix: &str, name: &str) -> std::io::Result<TempDir> {
        let dir = std::env::temp_dir().join(format!("{prefix}-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir)?;
        Ok(TempDir(dir))
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for TempDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Writes the resolved `scenario.toml` and `provenance.json`, puts the
/// streamed `trajectory.csv` in place, and writes the results ([`write_results`],
/// `summary.json` last) into `dir`.
pub fn write_outputs(
    dir: &Path,
    scenario: &Scenario,
    outcome: &runners::sim::Outcome,
    trajectory: PendingFile,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating output directory {}", dir.display()))?;
    write_atomic(&dir.join("provenance.json"), &(serde_json::to_string_pretty(&provenance())? + "\n"))?;
    write_atomic(&dir.join("scenario.toml"), &toml::to_string(scenario)?)?;
    trajectory.commit()?;
    write_results(dir, outcome)
}

/// Writes what the robots reported, `particles.csv`, `plans.csv` and `mpc/`, when the
/// outcome has them, and `summary.json` last into `dir`.
pub fn write_results(dir: &Path, outcome: &runners::sim::Outcome) -> anyhow::Result<()> {
    if let Some(p) = &outcome.particles {
        write_atomic(&dir.join("particles.csv"), p)?;
    }
    if let Some(p) = &outcome.plans {
        write_atomic(&dir.join("plans.csv"), p)?;
    }
    if let Some(e) = &outcome.estimates {
        write_atomic(&dir.join("estimates.csv"), e)?;
    }
    if let Some(r) = &outcome.readings {
        write_atomic(&dir.join("readings.csv"), r)?;
    }
    if let Some((scores, tracks)) = &outcome.tracking {
        write_atomic(&dir.join("tracking.csv"), scores)?;
        write_atomic(&dir.join("tracks.csv"), tracks)?;
    }
    write_mpc_instances(dir, &outcome.mpc_instances)?;
    write_planner_instances(dir, &outcome.planner_instances)?;
    // Last: a summary.json present means the run's other files are complete.
    write_atomic(&dir.join("summary.json"), &(serde_json::to_string_pretty(&outcome.summary)? + "\n"))
}

/// Writes the views made from a finished run's files, when the scenario asks
/// for it: `replay.html` (`output.replay`) and `run.mcap` (`output.mcap`).
pub fn write_views(dir: &Path, scenario: &Scenario) -> anyhow::Result<()> {
    if scenario.output.replay {
        views::page::write_replay(dir, &dir.join("replay.html")).context("writing replay.html")?;
    }
    if scenario.output.mcap {
        views::recording::write_mcap(dir, &dir.join("run.mcap")).context("writing run.mcap")?;
    }
    Ok(())
}

/// Writes each recorded MPC instance to `dir/mpc/step-N.json` (`output.mpc_steps`).
pub fn write_mpc_instances(dir: &Path, instances: &[(u64, swarm_agent::problem::ProblemJson)]) -> anyhow::Result<()> {
    if instances.is_empty() {
        return Ok(());
    }
    let mpc = dir.join("mpc");
    std::fs::create_dir_all(&mpc).with_context(|| format!("creating {}", mpc.display()))?;
    for (step, p) in instances {
        write_atomic(&mpc.join(format!("step-{step}.json")), &(serde_json::to_string_pretty(p)? + "\n"))?;
    }
    Ok(())
}

/// Writes each recorded observer planning instance to `dir/planner/step-N-robot-K.json`
/// (`output.planner_steps`).
pub fn write_planner_instances(
    dir: &Path,
    instances: &[(u32, u64, swarm_agent::problem::PlanJson)],
) -> anyhow::Result<()> {
    if instances.is_empty() {
        return Ok(());
    }
    let planner = dir.join("planner");
    std::fs::create_dir_all(&planner).with_context(|| format!("creating {}", planner.display()))?;
    for (robot, step, p) in instances {
        let file = planner.join(format!("step-{step}-robot-{robot}.json"));
        write_atomic(&file, &(serde_json::to_string_pretty(p)? + "\n"))?;
    }
    Ok(())
}

/// Writes `text` to `path` through a temporary file and a rename, so a killed
/// process never leaves a truncated file behind.
pub fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    let name = path.file_name().map_or("out".into(), |n| n.to_string_lossy().to_string());
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// Removes the outputs of an earlier run from `dir`, so a new run never
/// mixes with stale files (e.g. an old particles.csv).
pub fn clear_outputs(dir: &Path) -> anyhow::Result<()> {
    for name in [
        "summary.json",
        "trajectory.csv",
        "particles.csv",
        "plans.csv",
        "estimates.csv",
        "tracking.csv",
        "tracks.csv",
        "readings.csv",
        "replay.html",
        "run.mcap",
        "scenario.toml",
        "provenance.json",
        "trajectories.svg",
        "distance.svg",
        "estimate_error.svg",
        "particles.svg",
    ] {
        match std::fs::remove_file(dir.join(name)) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("removing the old {}/{name}", dir.display())),
        }
    }
    for sub in ["mpc", "planner"] {
        match std::fs::remove_dir_all(dir.join(sub)) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(e).with_context(|| format!("removing the old {}/{sub}", dir.display())),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_temp_dir_is_removed_on_drop_also_when_its_user_panics() {
        let kept = std::panic::catch_unwind(|| {
            let d = TempDir::new("swarm-lib", "guard").unwrap();
            std::fs::write(d.join("file"), "x").unwrap();
            let path = d.to_path_buf();
            assert!(path.exists());
            std::panic::panic_any(path);
        })
        .unwrap_err();
        let path = kept.downcast_ref::<std::path::PathBuf>().unwrap();
        assert!(!path.exists(), "{} left behind", path.display());
    }

    #[test]
    fn provenance_says_whether_the_tree_was_dirty() {
        let p = provenance();
        assert!(p["dirty"].is_boolean() || p["dirty"].is_null(), "{p}");
        assert!(!p["revision"].as_str().unwrap().is_empty());
    }

    #[test]
    fn set_overrides_nested_fields_and_list_entries() {
        let sets = ["comm.drop_probability=0.3", "comm.delay_steps=3", "seed=9", "observers.1.start=[1.0, 2.0]"];
        let s = load_scenario_with(None, &sets.map(String::from)).unwrap();
        assert_eq!((s.comm.drop_probability, s.comm.delay_steps, s.seed), (0.3, 3, 9));
        assert_eq!(s.observers[1].start, [1.0, 2.0]);
        let e = load_scenario_with(None, &["comm.drop_probabilty=0.3".to_string()]).unwrap_err().to_string();
        assert!(e.contains("drop_probabilty"), "{e}");
        let e = load_scenario_with(None, &["comm.drop_probability=1.5".to_string()]).unwrap_err().to_string();
        assert!(e.contains("comm.drop_probability = 1.5"), "{e}");
        let e = load_scenario_with(None, &["observers.7.start=[0,0]".to_string()]).unwrap_err().to_string();
        assert!(e.contains("index 7"), "{e}");
    }
}
