//! `swarm run` (one episode, in any runner), `swarm mpc` (one MPC instance),
//! `swarm validate` and `swarm clean`.

use super::{InvalidInput, Transport, output_dir, parse_seed, scenario, warn_inert};
use anyhow::Context;
use std::path::PathBuf;

/// The arguments of `swarm run`.
#[derive(clap::Args)]
pub struct RunArgs {
    /// Scenario TOML file (default: the built-in case 4).
    scenario: Option<PathBuf>,
    /// Seed of every random stream (overrides the scenario's `seed`): any integer in 0..=2^64-1.
    #[arg(long, allow_hyphen_values = true, value_parser = parse_seed)]
    seed: Option<u64>,
    /// Output directory (default: runs/<scenario>-seed<N>, or runs/<scenario>-<fingerprint>-seed<N>
    /// when --set changes the scenario, so an overridden run never overwrites the baseline).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Run the world and all robots in this process.
    #[arg(long)]
    in_process: bool,
    /// Override a scenario field by its dotted path, e.g. `--set comm.drop_probability=0.3`
    /// (repeatable; validated like the file).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Also write DIR/run.mcap, the run as a robotics recording for Foxglove or Rerun
    /// (`output.mcap = true`).
    #[arg(long)]
    mcap: bool,
    /// Between the processes: iceoryx2 shared memory, or Zenoh over loopback TCP (as between hosts).
    #[arg(long, value_enum, default_value_t = Transport::Iceoryx2, conflicts_with = "in_process")]
    transport: Transport,
    /// With --transport zenoh: every session authenticates with the run key as its password
    /// (Zenoh's user/password authentication), so no other process can connect.
    #[arg(long)]
    auth: bool,
    /// With --transport zenoh: observers that this run does not start (e.g. `2,3`). A line
    /// says how to start each (`--id K --connect ENDPOINT --key KEY`), any program that
    /// speaks the protocol in docs/protocol.md, such as the Python robot in python/.
    #[arg(long, value_delimiter = ',', value_name = "IDS")]
    external_robots: Vec<u32>,
}

/// `swarm run`: one episode; prints a one-line summary.
pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let load = |sets: &[String]| {
        let mut s = scenario(a.scenario.as_deref(), sets)?;
        if let Some(seed) = a.seed {
            s.seed = seed;
        }
        Ok::<_, InvalidInput>(s)
    };
    let mut s = load(&a.sets)?;
    warn_inert(&s, &a.sets);
    let changed = !a.sets.is_empty() && load(&[])?.fingerprint() != s.fingerprint();
    let dir = match a.out {
        Some(dir) => dir,
        // A run that --set changed gets its own directory: it must not overwrite the baseline.
        None if changed => PathBuf::from(format!("runs/{}-{}-seed{}", s.name, s.fingerprint(), s.seed)),
        None => PathBuf::from(format!("runs/{}-seed{}", s.name, s.seed)),
    };
    output_dir("--out", &dir)?;
    // After naming the directory: a recording more is the same run.
    s.output.mcap |= a.mcap;
    // Figures and the replay page name what this run changed.
    if changed && s.output.label.is_empty() {
        s.output.label = a.sets.join(" ");
    }
    // A step counter on a terminal (hidden otherwise); cleared before the summary line.
    let bar = indicatif::ProgressBar::new(s.max_steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template("step {pos}/{len} (at most), {elapsed} elapsed")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let shown = (!bar.is_hidden()).then_some(&bar);
    let zenoh = a.transport == Transport::Zenoh;
    if a.auth && !zenoh {
        return Err(
            InvalidInput("--auth: only a run with --transport zenoh has sessions to authenticate".into()).into()
        );
    }
    if !a.external_robots.is_empty() && !zenoh {
        return Err(InvalidInput(
            "--external-robots: only a run with --transport zenoh can take robots of another program".into(),
        )
        .into());
    }
    super::check_external(&s, &a.external_robots)?;
    let outcome = if a.in_process {
        crate::runners::sim::run_to_dir_reporting(&s, &dir, &mut |step| bar.set_position(step))
    } else if zenoh {
        crate::runners::net::run_local(&s, &dir, a.auth, &a.external_robots)
    } else {
        crate::runners::launch::run_multi_process_reporting(&s, &dir, shown)
    };
    bar.finish_and_clear();
    let outcome = outcome?;
    // Over Zenoh the world process drew them, as a world started by hand does.
    if a.in_process || !zenoh {
        crate::views::plot::write_figures(std::slice::from_ref(&dir), &dir).context("drawing the run's figures")?;
    }
    let m = &outcome.summary;
    println!(
        "{} seed {}: {} in {} steps, path {:.1} m, min distance {:.2} m{}{}, estimate RMSE {:.2} m, MPC median {:.0} us -> {}",
        m.scenario,
        m.seed,
        if m.reached_goal { "reached goal" } else { "did not reach goal" },
        m.steps,
        m.path_length_m,
        m.min_distance_m,
        if m.margin_violated && !m.obstacles.is_empty() {
            let each: Vec<String> = m
                .obstacles
                .iter()
                .filter(|o| o.margin_violated)
                .map(|o| format!("obstacle {}: {} < D = {} m", o.obstacle, o.min_distance_m, o.safe_distance_m))
                .collect();
            format!(" (MARGIN VIOLATED: {})", each.join(", "))
        } else if m.margin_violated {
            format!(" (MARGIN VIOLATED: {} < D = {} m)", m.min_distance_m, s.safe_distance_of(0))
        } else {
            String::new()
        },
        match (m.min_wall_clearance_m, m.wall_contacts) {
            (Some(_), Some(n)) if n > 0 => format!(", WALL CONTACT at {n} steps"),
            (Some(c), _) if c < s.map.clearance =>
                format!(", wall clearance {c:.2} m (BELOW map.clearance = {} m)", s.map.clearance),
            (Some(c), _) => format!(", wall clearance {c:.2} m"),
            _ => String::new(),
        },
        m.estimation_rmse_m,
        m.mpc_solve_us.median,
        dir.display()
    );
    Ok(())
}

/// The arguments of `swarm mpc`.
#[derive(clap::Args)]
pub struct MpcArgs {
    /// Problem file: {"dt", "horizon", "safe_distance", "alpha", "v_max", "a_max",
    /// "goal", "position", "velocity", "obstacle": [{"mean", "cov"}...], "warm_start"?}.
    #[arg(long)]
    problem: PathBuf,
}

/// `swarm mpc`: solves one main-robot MPC instance and prints the solution as JSON.
pub fn mpc(a: MpcArgs) -> anyhow::Result<()> {
    let p = read_instance(&a.problem, swarm_agent::problem::ProblemJson::validate)?;
    println!("{}", serde_json::to_string(&p.solve()).context("encoding the solution")?);
    Ok(())
}

/// The instance in `path`, parsed and checked by `validate`; any fault is bad input naming the file.
fn read_instance<T: serde::de::DeserializeOwned>(
    path: &std::path::Path,
    validate: fn(&T) -> Result<(), Vec<String>>,
) -> anyhow::Result<T> {
    let text =
        std::fs::read_to_string(path).map_err(|e| InvalidInput(format!("cannot read {}: {e}", path.display())))?;
    let p: T = serde_json::from_str(&text).map_err(|e| InvalidInput(format!("{}: {e}", path.display())))?;
    validate(&p).map_err(|errs| InvalidInput(format!("{}:\n  {}", path.display(), errs.join("\n  "))))?;
    Ok(p)
}

/// The arguments of `swarm plan`.
#[derive(clap::Args)]
pub struct PlanArgs {
    /// Problem file: {"problem": a `swarm mpc` problem (its goal unused), "sensor", "field_of_view"?,
    /// "hypotheses": [[[x, y, vx, vy]...] per obstacle], "weights"?, "peers"?}, as
    /// DIR/planner/step-N-robot-K.json of a run with `output.planner_steps`.
    #[arg(long)]
    problem: PathBuf,
    /// Solve it this many times (the same plan each time) and report the median `solve_us`.
    #[arg(long, default_value_t = 1, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=10_000))]
    repeats: usize,
}

/// `swarm plan`: solves one observer's planning instance and prints the plan as JSON.
pub fn plan(a: PlanArgs) -> anyhow::Result<()> {
    let p = read_instance(&a.problem, swarm_agent::problem::PlanJson::validate)?;
    let mut sol = p.solve();
    let mut times: Vec<f64> = std::iter::once(sol.solve_us).chain((1..a.repeats).map(|_| p.solve().solve_us)).collect();
    times.sort_by(f64::total_cmp);
    sol.solve_us = times[times.len() / 2];
    println!("{}", serde_json::to_string(&sol).context("encoding the plan")?);
    Ok(())
}

/// The arguments of `swarm track`.
#[derive(clap::Args)]
pub struct TrackArgs {
    /// The run's scenario (its `scenario.toml`: the tracker's settings, the sensors and the seed).
    scenario: PathBuf,
    /// `readings.csv` of a run with `output.readings`.
    #[arg(long)]
    readings: PathBuf,
    /// The robot whose tracker to rerun.
    #[arg(long)]
    robot: u32,
    /// Override a field by its dotted path, as `swarm run --set` does (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Write the tracks here instead of to stdout.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `swarm track`: reruns one robot's tracker on a recorded `readings.csv` and
/// writes its confirmed tracks per step, as the run's `tracks.csv` has them.
pub fn track(a: TrackArgs) -> anyhow::Result<()> {
    use swarm_agent::readings::{ReadingRecord, rerun_tracker};
    let s = scenario(Some(&a.scenario), &a.sets)?;
    if !s.tracks() {
        return Err(InvalidInput(format!(
            "{}: its readings are labelled (no sensor has labelled = false): there is no tracker to rerun",
            a.scenario.display()
        ))
        .into());
    }
    if a.robot as usize >= s.robot_count() {
        return Err(InvalidInput(format!(
            "--robot {}: expected a robot of the scenario, 0..={}",
            a.robot,
            s.robot_count() - 1
        ))
        .into());
    }
    let text = std::fs::read_to_string(&a.readings)
        .map_err(|e| InvalidInput(format!("--readings {}: {e}", a.readings.display())))?;
    let mut lines = text.lines();
    let header = swarm_agent::readings::READINGS_HEADER.trim_end();
    if lines.next() != Some(header) {
        return Err(InvalidInput(format!("--readings {}: expected the header {header:?}", a.readings.display())).into());
    }
    let records = lines
        .enumerate()
        .map(|(i, l)| {
            ReadingRecord::parse(l)
                .map_err(|e| InvalidInput(format!("--readings {} line {}: {e}", a.readings.display(), i + 2)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    if !records.iter().any(|r| r.robot == a.robot) {
        return Err(InvalidInput(format!(
            "--robot {}: {} has no reading of that robot (it has robots {:?})",
            a.robot,
            a.readings.display(),
            records.iter().map(|r| r.robot).collect::<std::collections::BTreeSet<_>>()
        ))
        .into());
    }
    let rows = rerun_tracker(&s, a.robot, &records)
        .map_err(|e| InvalidInput(format!("--readings {}: {e}", a.readings.display())))?;
    let csv = String::from(swarm_world::record::TRACKS_HEADER) + &rows;
    match &a.out {
        Some(p) => crate::write_atomic(p, &csv)?,
        None => print!("{csv}"),
    }
    Ok(())
}

/// The arguments of `swarm validate`.
#[derive(clap::Args)]
pub struct ValidateArgs {
    /// Scenario TOML files.
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Override a field by its dotted path before validating, as `swarm run --set` does
    /// (repeatable; applied to every file).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

/// `swarm validate`: every problem of every file, one line each.
pub fn validate(a: ValidateArgs) -> anyhow::Result<()> {
    let problems: Vec<String> = a
        .scenarios
        .iter()
        .filter_map(|path| crate::load_scenario_with(Some(path), &a.sets).err().map(|e| e.to_string()))
        .collect();
    if problems.is_empty() {
        println!("{} scenario(s) valid", a.scenarios.len());
        Ok(())
    } else {
        Err(InvalidInput(problems.join("\n")).into())
    }
}

/// `swarm clean`: removes what multi-process runs whose launcher died left behind.
pub fn clean() -> anyhow::Result<()> {
    let removed = swarm_runtime::ipc::remove_stale_runs();
    if removed.is_empty() {
        println!("nothing to clean");
    }
    for p in &removed {
        println!("removed {p}");
    }
    Ok(())
}
