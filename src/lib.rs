//! The swarm simulator's user-facing layer: scenario loading, the
//! single-process runner, and run outputs.

pub mod launch;
pub mod mpc_cli;
pub mod sim;
pub mod sweep;

use anyhow::Context;
use std::path::Path;
use swarm_common::config::{ConfigError, Scenario};

/// The embedded default scenario (case 4 of the paper).
pub const DEFAULT_SCENARIO: &str = include_str!("../configs/case4.toml");

/// Loads and validates a scenario file, or the embedded default when `path` is None.
pub fn load_scenario(path: Option<&Path>) -> Result<Scenario, ScenarioError> {
    let (text, origin) = match path {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|e| ScenarioError::Read(p.display().to_string(), e))?,
            p.display().to_string(),
        ),
        None => (DEFAULT_SCENARIO.to_string(), "built-in default (case4)".to_string()),
    };
    let s = Scenario::from_toml(&text).map_err(|e| ScenarioError::Config(origin.clone(), e))?;
    s.validate().map_err(|e| ScenarioError::Config(origin, e))?;
    Ok(s)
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
}

/// Writes `summary.json` and `trajectory.csv` into `dir`.
pub fn write_outputs(dir: &Path, outcome: &sim::Outcome) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating output directory {}", dir.display()))?;
    let json = serde_json::to_string_pretty(&outcome.summary)? + "\n";
    std::fs::write(dir.join("summary.json"), json)
        .with_context(|| format!("writing {}/summary.json", dir.display()))?;
    std::fs::write(dir.join("trajectory.csv"), &outcome.trajectory)
        .with_context(|| format!("writing {}/trajectory.csv", dir.display()))?;
    Ok(())
}
