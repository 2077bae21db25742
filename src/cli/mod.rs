//! The command line's rooms: the arguments and the handler of every command,
//! grouped as running one episode ([`run`]), the world and robot processes
//! ([`processes`]), experiments over many runs ([`experiments`]) and views of
//! finished runs ([`views`]). `main.rs` names the commands and dispatches.

pub mod experiments;
pub mod processes;
pub mod run;
pub mod views;

use std::path::{Path, PathBuf};
use swarm_common::config::Scenario;

/// Invalid input (exit code 2), as opposed to a runtime failure (exit code 1).
#[derive(Debug)]
pub struct InvalidInput(pub String);

impl std::fmt::Display for InvalidInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for InvalidInput {}

/// The transports a run can use between its processes.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transport {
    /// iceoryx2 shared memory: every process on this host.
    Iceoryx2,
    /// Zenoh over TCP: processes on any hosts.
    Zenoh,
}

/// `--external-robots`: observers of `s`, each once. (The main robot's estimate
/// and plan make the run's results, so it is always this program's.)
pub fn check_external(s: &Scenario, ids: &[u32]) -> Result<(), InvalidInput> {
    for (i, &id) in ids.iter().enumerate() {
        if id == 0 || id as usize >= s.robot_count() {
            return Err(InvalidInput(format!(
                "--external-robots {id}: expected an observer's id, 1..={} (robot 0, the main robot, is always built in)",
                s.robot_count() - 1
            )));
        }
        if ids[..i].contains(&id) {
            return Err(InvalidInput(format!("--external-robots {id}: given twice")));
        }
    }
    Ok(())
}

/// Says on stderr which `--set` overrides cannot change the run (the run goes on).
pub fn warn_inert(s: &Scenario, sets: &[String]) {
    for set in sets {
        if let Some(why) = s.inert_setting(set.split_once('=').map_or(set.as_str(), |(k, _)| k)) {
            eprintln!("warning: {why}");
        }
    }
}

/// `--seed`: any u64, with a message that says so (clap's own would suggest `-- -1` for a negative one).
pub fn parse_seed(v: &str) -> Result<u64, String> {
    v.trim().parse::<u64>().map_err(|_| format!("{v:?}: seeds are non-negative integers in 0..={}", u64::MAX))
}

/// `--seeds A..B` (B excluded) or `A..=B` (B included), non-empty.
pub fn parse_seed_range(v: &str) -> Result<std::ops::RangeInclusive<u64>, String> {
    let bad =
        |why: &str| format!("--seeds {v:?}: {why}; expected A..B (B excluded) or A..=B with seeds in 0..={}", u64::MAX);
    let (a, b, inclusive) = match (v.split_once("..="), v.split_once("..")) {
        (Some((a, b)), _) => (a, b, true),
        (None, Some((a, b))) => (a, b, false),
        _ => return Err(bad("no '..'")),
    };
    let a = parse_seed(a).map_err(|e| bad(&e))?;
    let b = parse_seed(b).map_err(|e| bad(&e))?;
    let last = if inclusive { Some(b) } else { b.checked_sub(1) };
    match last {
        Some(last) if a <= last => Ok(a..=last),
        _ => Err(bad(if a > b { "the range is reversed" } else { "the range is empty" })),
    }
}

/// `path` as an output directory: absent (it will be created) or a directory.
pub fn output_dir(flag: &str, path: &Path) -> Result<(), InvalidInput> {
    if path.exists() && !path.is_dir() {
        return Err(InvalidInput(format!("{flag} {}: exists and is not a directory", path.display())));
    }
    Ok(())
}

/// A TLS file given on the command line: it must exist (its path as text, for Zenoh's configuration).
pub fn tls_file(flag: &str, path: Option<PathBuf>) -> Result<Option<String>, InvalidInput> {
    match path {
        None => Ok(None),
        Some(p) if p.is_file() => Ok(Some(p.display().to_string())),
        Some(p) => Err(InvalidInput(format!("{flag} {}: no such file", p.display()))),
    }
}

/// Loads a scenario given on the command line (the default when `path` is None) with its `--set`
/// overrides; a bad file or override is invalid input.
pub fn scenario(path: Option<&Path>, sets: &[String]) -> Result<Scenario, InvalidInput> {
    crate::load_scenario_with(path, sets).map_err(|e| InvalidInput(e.to_string()))
}
