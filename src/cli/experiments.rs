//! `swarm sweep` (and `sweep merge`), `swarm calibrate`, `swarm study`,
//! `swarm scale` and `swarm timing`: experiments over many runs.

use super::{InvalidInput, output_dir, parse_seed_range};
use crate::experiments::{calibrate, scale, shard, study, sweep};
use crate::runners::launch::{stop_flag_forceable, stop_requested};
use anyhow::Context;
use std::path::{Path, PathBuf};
use swarm_world::record::Summary;

/// The arguments of `swarm sweep`.
#[derive(clap::Args)]
pub struct SweepArgs {
    /// `merge`: combine the shards of a sweep run on a cluster.
    #[command(subcommand)]
    action: Option<SweepAction>,
    /// Scenario TOML files.
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Seeds as A..B (A included, B excluded) or A..=B (both included); any u64.
    #[arg(long, default_value = "0..20", allow_hyphen_values = true)]
    seeds: String,
    /// A grid axis KEY=V1,V2,... over a scenario field (repeatable: the cartesian product is run).
    #[arg(long, value_name = "KEY=V1,V2,...")]
    grid: Vec<String>,
    /// Run each episode with the multi-process runtime instead of in one process.
    #[arg(long)]
    multi_process: bool,
    /// Runs at a time, at least 1 (default: the machine's cores).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    jobs: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "runs/sweep")]
    out: PathBuf,
    /// Run only shard I of N: the runs whose index in the sweep's order (scenario, grid point,
    /// seed) is I modulo N; DIR gets them and a shard.json. Default: from a Slurm job array
    /// (SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT) or a Kubernetes Indexed Job
    /// (JOB_COMPLETION_INDEX, SWARM_SHARD_COUNT), else the whole sweep.
    #[arg(long, value_name = "I/N", value_parser = shard::Shard::parse)]
    shard: Option<shard::Shard>,
}

/// What `swarm sweep` can do besides running a sweep.
#[derive(clap::Subcommand, Debug)]
pub enum SweepAction {
    /// Check that shard directories (of `swarm sweep --shard I/N`) hold every run of one sweep,
    /// by one program, exactly once, and write runs.csv, summary.csv and summary.md of the whole
    /// sweep; otherwise exit 2 naming what is missing or duplicated.
    Merge {
        /// The shards' output directories.
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// Where to write the merged tables.
        #[arg(long)]
        out: PathBuf,
    },
}

/// Runs at a time: `jobs`, or the machine's cores.
fn jobs_or_cores(jobs: Option<usize>) -> usize {
    jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// `swarm sweep`, or `swarm sweep merge`.
pub fn sweep(a: SweepArgs) -> anyhow::Result<()> {
    if let Some(SweepAction::Merge { shards, out }) = a.action {
        return merge(&shards, &out);
    }
    // Ctrl-C lets the runs in progress finish and leaves the rest for the next invocation.
    stop_flag_forceable()?;
    let range = parse_seed_range(&a.seeds).map_err(InvalidInput)?;
    if range.end() - range.start() >= 10_000_000 {
        return Err(InvalidInput(format!("--seeds {:?}: at most 10000000 seeds per sweep", a.seeds)).into());
    }
    let seeds: Vec<u64> = range.collect();
    let out = a.out;
    output_dir("--out", &out)?;
    let (tasks, notes) = sweep::tasks(&a.scenarios, &a.grid, &seeds).map_err(|e| InvalidInput(e.to_string()))?;
    for n in &notes {
        eprintln!("note: {n}");
    }
    let shard = match a.shard {
        Some(s) => Some(s),
        None => {
            let s = shard::Shard::from_env(|k| std::env::var(k).ok()).map_err(InvalidInput)?;
            if let Some(s) = s {
                eprintln!("note: shard {}/{} of the sweep, from the scheduler's environment", s.index, s.count);
            }
            s
        }
    };
    let jobs = jobs_or_cores(a.jobs);
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let tasks = match shard {
        None => tasks,
        Some(shard) => {
            let (mine, file) = shard::select(&tasks, shard);
            // Before running: a shard killed mid-way still says what it is.
            shard::write_shard_file(&out, &file)?;
            mine
        }
    };
    let (results, kept) = sweep::run_all(&tasks, jobs, &out, a.multi_process);
    let tally = sweep::Tally::of(&results, kept);
    let (failed, not_run) = (tally.failed, tally.not_run);
    let runs: Vec<sweep::RunRow> = tasks.iter().map(sweep::RunRow::from).collect();
    let md = sweep::write_tables(&out, &runs, &results)?;
    print!("{md}");
    eprintln!("{}: {tally}", out.display());
    if stop_requested() {
        return Err(anyhow::anyhow!(
            "interrupted by a signal: {} of {} runs done; the same command runs the rest",
            tasks.len() - failed - not_run,
            tasks.len()
        ));
    }
    if failed > 0 {
        return Err(anyhow::anyhow!(
            "{failed} of {} runs failed (each is listed above, and in {}/runs.csv)",
            tasks.len(),
            out.display()
        ));
    }
    Ok(())
}

/// `swarm sweep merge`.
fn merge(shards: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    output_dir("--out", out)?;
    let merged = shard::merge(shards).map_err(|e| match e.downcast::<shard::MergeError>() {
        Ok(m) => anyhow::Error::new(InvalidInput(m.0)),
        Err(e) => e,
    })?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // Absolute, so summary.html links each run's replay page wherever --out is.
    let runs: Vec<sweep::RunRow> = merged
        .iter()
        .map(|(entry, dir, _)| sweep::RunRow {
            label: entry.label.clone(),
            dir: std::path::absolute(dir).unwrap_or_else(|_| dir.clone()).display().to_string(),
            point: entry.point.clone(),
            seed: entry.seed,
        })
        .collect();
    let results: Vec<anyhow::Result<Summary>> = merged.into_iter().map(|(_, _, s)| Ok(s)).collect();
    print!("{}", sweep::write_tables(out, &runs, &results)?);
    println!("{} runs merged into {}", runs.len(), out.display());
    Ok(())
}

/// Runs a study's tasks in this process (each run's robots on threads), `jobs` at a time
/// (default: the cores), under `out`; a failed run is `None` (its error already printed).
fn run_study_tasks(tasks: &[sweep::Task], jobs: Option<usize>, out: &Path) -> anyhow::Result<Vec<Option<Summary>>> {
    let jobs = jobs_or_cores(jobs);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    Ok(sweep::run_all(tasks, jobs, out, false).0.into_iter().map(|r| r.ok()).collect())
}

/// Writes `text` to `out/name`.
fn write_output(out: &Path, name: &str, text: &str) -> anyhow::Result<()> {
    std::fs::write(out.join(name), text).with_context(|| format!("writing {}/{name}", out.display()))
}

/// A study's exit: an interruption or failed runs (whose tables were still written) are errors.
fn study_outcome(results: &[Option<Summary>], out: &Path) -> anyhow::Result<()> {
    if stop_requested() {
        return Err(anyhow::anyhow!("interrupted by a signal: the same command runs the rest"));
    }
    let failed = results.iter().filter(|r| r.is_none()).count();
    if failed > 0 {
        return Err(anyhow::anyhow!("{failed} of {} runs failed (see {}/*/)", results.len(), out.display()));
    }
    Ok(())
}

/// The arguments of `swarm calibrate`.
#[derive(clap::Args)]
pub struct CalibrateArgs {
    /// Scenario TOML files.
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Requested risks (mpc.risk), each in (0, 0.5].
    #[arg(long, default_value = "0.2,0.1,0.05,0.01", value_delimiter = ',')]
    risks: Vec<f64>,
    /// alphas of the sigma tightening to compare with.
    #[arg(long, default_value = "0,0.5,1,1.5,2,2.5,3,3.5,4", value_delimiter = ',')]
    alphas: Vec<f64>,
    /// Seeds as A..B or A..=B.
    #[arg(long, default_value = "0..500", allow_hyphen_values = true)]
    seeds: String,
    /// Runs at a time, at least 1 (default: the machine's cores).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    jobs: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "runs/calibration")]
    out: PathBuf,
}

/// `swarm calibrate`.
pub fn calibrate(a: CalibrateArgs) -> anyhow::Result<()> {
    stop_flag_forceable()?;
    let seeds: Vec<u64> = parse_seed_range(&a.seeds).map_err(InvalidInput)?.collect();
    let out = a.out;
    output_dir("--out", &out)?;
    let tasks = calibrate::tasks(&a.scenarios, &a.risks, &a.alphas, &seeds).map_err(|e| InvalidInput(e.to_string()))?;
    let results = run_study_tasks(&tasks, a.jobs, &out)?;
    let points = calibrate::points(&tasks, &results);
    let md = calibrate::table(&points);
    write_output(&out, "calibration.md", &md)?;
    write_output(&out, "calibration.csv", &calibrate::csv(&points))?;
    crate::views::plot::write_reliability_figure(&calibrate::reliability_series(&points), &out.join("reliability.svg"))
        .context("drawing reliability.svg")?;
    print!("{md}");
    study_outcome(&results, &out)
}

/// The studies of `swarm study`.
#[derive(clap::Subcommand)]
pub enum StudyCommand {
    /// Run a scenario family (default: configs/comm/) over link loss x delay, bursty against
    /// i.i.d. loss at equal mean, distance-limited links, the main robot alone, joint planning
    /// and naive late fusion; write tables, heat maps and curves.
    #[command(
        after_help = "Writes DIR/study.md and DIR/study.csv (per scenario and point: margin-violation rate with its 95 % Wilson interval, path (m), estimation RMSE (m) over the episode and from the main robot's first fused peer reading on, NEES (2 = consistent), fraction of steps with the truth outside the 2-sigma ellipse (0.135 = consistent), each mean with its 95 % interval), DIR/heatmap-<scenario>.svg, DIR/curves-<scenario>.svg, and every run under DIR (resumable, as swarm sweep).\n\nBursts are Gilbert-Elliott: every message lost in the bad state, none in the good, the bad state's stationary share equal to the i.i.d. point's loss rate.\n\nExample: swarm study comm --seeds 0..100"
    )]
    Comm(CommArgs),
}

/// The arguments of `swarm study comm`.
#[derive(clap::Args)]
pub struct CommArgs {
    /// Scenario TOML files (default: configs/comm/range-main.toml, hetero.toml, range-all.toml).
    scenarios: Vec<PathBuf>,
    /// Seeds as A..B or A..=B.
    #[arg(long, default_value = "0..100", allow_hyphen_values = true)]
    seeds: String,
    /// Mean loss rates, each in 0..=1.
    #[arg(long, default_value = "0,0.2,0.5,0.8,0.95", value_delimiter = ',')]
    losses: Vec<f64>,
    /// Link delays, steps.
    #[arg(long, default_value = "0,2,5", value_delimiter = ',')]
    delays: Vec<u64>,
    /// Link ranges of the distance-limited series, m (empty: no such series).
    #[arg(long, default_value = "30,50,70,100", value_delimiter = ',')]
    ranges: Vec<f64>,
    /// Mean burst length, messages (at least 1).
    #[arg(long, default_value_t = 10.0)]
    burst_length: f64,
    /// Runs at a time, at least 1 (default: the machine's cores).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    jobs: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "runs/study-comm")]
    out: PathBuf,
}

/// `swarm study`.
pub fn study(command: StudyCommand) -> anyhow::Result<()> {
    let StudyCommand::Comm(a) = command;
    stop_flag_forceable()?;
    let seeds: Vec<u64> = parse_seed_range(&a.seeds).map_err(InvalidInput)?.collect();
    let grid = comm_grid(a.losses, a.delays, a.ranges, a.burst_length)?;
    let out = a.out;
    output_dir("--out", &out)?;
    let files: Vec<PathBuf> = if a.scenarios.is_empty() {
        let family: Vec<PathBuf> = study::DEFAULT_FAMILY.iter().map(PathBuf::from).collect();
        if let Some(missing) = family.iter().find(|f| !f.exists()) {
            return Err(InvalidInput(format!(
                "{}: not found; without scenario files the study runs the family in configs/comm/, relative to the working directory: run it from the repository root, or name the files",
                missing.display()
            ))
            .into());
        }
        family
    } else {
        a.scenarios
    };
    let (tasks, notes) = study::tasks(&files, &grid, &seeds).map_err(|e| InvalidInput(e.to_string()))?;
    for n in &notes {
        eprintln!("note: {n}");
    }
    let runs: Vec<sweep::Task> = tasks.iter().map(|t| t.task.clone()).collect();
    let results = run_study_tasks(&runs, a.jobs, &out)?;
    let points = study::points(&tasks, &results);
    let md = study::report(&points);
    write_output(&out, "study.md", &md)?;
    write_output(&out, "study.csv", &study::csv(&points))?;
    study::write_figures(&points, &out).context("drawing the study's figures")?;
    print!("{md}");
    study_outcome(&results, &out)
}

/// The communication study's grid from its flags, checked, sorted and without repeats.
fn comm_grid(
    mut losses: Vec<f64>,
    mut delays: Vec<u64>,
    mut ranges: Vec<f64>,
    burst_length: f64,
) -> Result<study::Grid, InvalidInput> {
    if !(burst_length.is_finite() && burst_length >= 1.0) {
        return Err(InvalidInput(format!("--burst-length {burst_length}: expected a number >= 1 (messages)")));
    }
    if let Some(l) = losses.iter().find(|l| !(0.0..=1.0).contains(*l)) {
        return Err(InvalidInput(format!("--losses {l}: expected loss rates in 0..=1")));
    }
    if let Some(r) = ranges.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
        return Err(InvalidInput(format!("--ranges {r}: expected ranges > 0, m")));
    }
    if !losses.contains(&0.0) || !delays.contains(&0) {
        return Err(InvalidInput(
            "--losses and --delays must include 0: every point is compared with the clean link".into(),
        ));
    }
    losses.sort_by(f64::total_cmp);
    losses.dedup();
    delays.sort_unstable();
    delays.dedup();
    ranges.sort_by(f64::total_cmp);
    ranges.dedup();
    Ok(study::Grid { losses, delays, ranges, burst_length })
}

/// The arguments of `swarm scale`.
#[derive(clap::Args)]
pub struct ScaleArgs {
    /// Swarm sizes (robots, main robot included), comma-separated, each 1..=128
    /// (default 1,4,8,16,32,64,128; with --obstacles, 7: plaza's swarm).
    #[arg(long, value_delimiter = ',')]
    robots: Vec<usize>,
    /// Instead of a series over swarm sizes, one over moving obstacles: each count, 1..=32,
    /// crossing the main robot's way in turn (1: case 4's own), at each --robots size.
    #[arg(long, value_delimiter = ',')]
    obstacles: Vec<usize>,
    /// Override a scenario field of the base (case 4), e.g. `--set max_steps=20` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Output directory.
    #[arg(long, default_value = "runs/scale")]
    out: PathBuf,
    /// Also run each size over Zenoh on loopback (its step and sync times against iceoryx2's).
    #[arg(long)]
    zenoh: bool,
}

/// `swarm scale`.
pub fn scale(a: ScaleArgs) -> anyhow::Result<()> {
    use swarm_common::messages::MAX_ROBOTS;
    if let Some(n) = a.robots.iter().find(|&&n| n == 0 || n > MAX_ROBOTS) {
        return Err(InvalidInput(format!("--robots {n}: expected sizes in 1..={MAX_ROBOTS}")).into());
    }
    use swarm_common::messages::MAX_OBSTACLES;
    if let Some(k) = a.obstacles.iter().find(|&&k| k == 0 || k > MAX_OBSTACLES) {
        return Err(InvalidInput(format!("--obstacles {k}: expected counts in 1..={MAX_OBSTACLES}")).into());
    }
    let robots = match (a.robots.is_empty(), a.obstacles.is_empty()) {
        (false, _) => a.robots,
        (true, true) => vec![1, 4, 8, 16, 32, 64, 128],
        (true, false) => vec![7],
    };
    let out = a.out;
    output_dir("--out", &out)?;
    let base = super::scenario(None, &a.sets)?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let modes = &scale::MODES[..if a.zenoh { 3 } else { 2 }];
    let points = scale::run(&base, &robots, &a.obstacles, &out, modes)?;
    let md = scale::table(&points);
    std::fs::write(out.join("scale.csv"), scale::csv(&points)).context("writing scale.csv")?;
    std::fs::write(out.join("scale.md"), &md).context("writing scale.md")?;
    let series = scale::series(&points);
    crate::views::plot::write_scale_figure(&series, scale::size_axis(&points), &out.join("scale.svg"))
        .context("drawing scale.svg")?;
    print!("{md}");
    Ok(())
}

/// The arguments of `swarm timing`.
#[derive(clap::Args)]
pub struct TimingArgs {
    /// Scenario TOML file (default: the built-in case 4).
    scenario: Option<PathBuf>,
    /// Runs per mode, at least 1.
    #[arg(long, default_value_t = 5, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    repeats: usize,
}

/// `swarm timing`: multi-process against in-process, alternating.
pub fn timing(a: TimingArgs) -> anyhow::Result<()> {
    let s = super::scenario(a.scenario.as_deref(), &[])?;
    let dir = crate::TempDir::new("swarm-timing", "runs").context("creating a scratch directory")?;
    let (mut multi, mut single) = (Vec::new(), Vec::new());
    for i in 0..a.repeats {
        let t = std::time::Instant::now();
        crate::runners::launch::run_multi_process(&s, &dir.join(format!("mp{i}")))?;
        multi.push(t.elapsed().as_secs_f64());
        let t = std::time::Instant::now();
        crate::runners::sim::run_to_dir(&s, &dir.join(format!("ip{i}")))?;
        single.push(t.elapsed().as_secs_f64());
    }
    drop(dir);
    let (m, p) = (swarm_world::record::Timing::of(&multi).median, swarm_world::record::Timing::of(&single).median);
    println!(
        "{} seed {}: multi-process median {m:.3} s, in-process median {p:.3} s, ratio {:.2} ({} runs each)",
        s.name,
        s.seed,
        m / p,
        multi.len()
    );
    Ok(())
}
