//! `swarm`: run, inspect and debug cooperative robot swarm scenarios.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

#[derive(Parser)]
#[command(
    name = "swarm",
    version,
    about = "Information-seeking robot swarm simulator (robust MPC + particle filters)",
    after_help = "Units everywhere: m, m/s, m/s^2, s; time steps are dt = 0.1 s unless the scenario says otherwise.\nExit codes: 0 success, 2 invalid input (the message names the field), 1 runtime failure.\nScenario reference (every field, unit and default): README.md, section \"Scenario reference\"."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one episode; print a one-line summary; write DIR/summary.json and DIR/trajectory.csv.
    #[command(
        after_help = "By default one world process and one process per robot run in lockstep over iceoryx2;\n--in-process runs the same step logic in this process (byte-identical trajectory.csv).\nDIR also gets scenario.toml (resolved), provenance.json, SVG figures and, for multi-process runs, logs/.\nThe summary line gives path length (m), true minimum distance to the obstacle (m), the main robot's\nestimation RMSE (m) and its median MPC solve time (us). A collision is a result: exit code 0."
    )]
    Run {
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
    },
    /// Solve one main-robot MPC instance given as JSON; print the solution as JSON.
    Mpc {
        /// Problem file: {"dt", "horizon", "safe_distance", "alpha", "v_max", "a_max",
        /// "goal", "position", "velocity", "obstacle": [{"mean", "cov"}...], "warm_start"?}.
        #[arg(long)]
        problem: PathBuf,
    },
    /// Run scenarios over a range of seeds (single-process runs, JOBS at a
    /// time); write every run under DIR and a table to DIR/summary.md.
    #[command(
        after_help = "Writes DIR/<scenario>[-<grid point>]-seed<N>/ per run, DIR/runs.csv (one row per run, every summary field),\nDIR/summary.csv and DIR/summary.md (per scenario and grid point: n, margin-violation rate, goal rate, and\nmean with 95% confidence interval of path length (m), time to goal (s), min distance (m), estimation RMSE (m),\nestimation NEES (2 = consistent filter), MPC solve time (us)). Resumable: runs whose directory already holds complete outputs of the same resolved\nscenario are not run again, so an interrupted sweep (Ctrl-C: the runs in progress finish, a second Ctrl-C stops at once) finishes the rest when started again.\nExample: swarm sweep configs/case4.toml --seeds 0..10 --grid comm.drop_probability=0,0.5 --grid comm.delay_steps=0,5"
    )]
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Sweep {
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
        #[arg(long, value_name = "I/N", value_parser = swarm::shard::Shard::parse)]
        shard: Option<swarm::shard::Shard>,
    },
    /// Measure whether `mpc.tightening = "chance"` delivers the collision risk it is asked for:
    /// each scenario at each --risks with the chance constraint and at each --alphas with the
    /// paper's sigma tightening, over the same seeds.
    #[command(
        after_help = "Writes DIR/calibration.md and .csv (per scenario and requested risk: the measured margin-violation\nrate with its 95% Wilson interval, the mean path, and the sigma tightening's alpha of equal measured rate\nwith its path), DIR/reliability.svg, and every run under DIR (resumable, as swarm sweep).\nExample: swarm calibrate configs/case2.toml configs/case3.toml configs/case4.toml --seeds 0..500"
    )]
    Calibrate {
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
    },
    /// Studies over a scenario family: `swarm study comm` (what imperfect links do to safety).
    Study {
        #[command(subcommand)]
        study: StudyCommand,
    },
    /// Time SCENARIO multi-process against --in-process in one invocation
    /// (alternating, REPEATS each); print median wall times and their ratio.
    Timing {
        /// Scenario TOML file (default: the built-in case 4).
        scenario: Option<PathBuf>,
        /// Runs per mode, at least 1.
        #[arg(long, default_value_t = 5, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
        repeats: usize,
    },
    /// Measure how a step's cost grows with the swarm: case 4 with N - 1 observers on a ring,
    /// N = each of --robots, in both modes; write DIR/scale.csv, DIR/scale.md and DIR/scale.svg.
    Scale {
        /// Swarm sizes (robots, main robot included), comma-separated, each 1..=128.
        #[arg(long, default_value = "1,4,8,16,32,64,128", value_delimiter = ',')]
        robots: Vec<usize>,
        /// Override a scenario field of the base (case 4), e.g. `--set max_steps=20` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Output directory.
        #[arg(long, default_value = "runs/scale")]
        out: PathBuf,
        /// Also run each size over Zenoh on loopback (its step and sync times against iceoryx2's).
        #[arg(long)]
        zenoh: bool,
    },
    /// Draw SVG figures (trajectories, distance, estimate error) of one or more run directories,
    /// and each run's replay page (replay.html).
    Plot {
        /// Run directories (each with trajectory.csv and summary.json); several are overlaid.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// Where to write the SVGs (default: the run directory; required for several runs).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Rerun a run directory from its recorded scenario.toml and check the outputs are identical;
    /// exit 1 naming the first step and field that differ.
    Replay {
        /// A run directory written by `swarm run` or `swarm sweep`.
        run: PathBuf,
    },
    /// The world of a run: over Zenoh (`--transport zenoh`) it listens for robots on other hosts
    /// and writes the run directory; with iceoryx2 it is the world process that `swarm run` starts.
    #[command(
        after_help = "Over Zenoh: swarm world SCENARIO --transport zenoh --listen tcp/ADDR:PORT [--key KEY] [--out DIR]\nprints the key and the command that starts each robot (swarm agent --id K --transport zenoh\n--connect tcp/ADDR:PORT --key KEY); robots get the resolved scenario when they join. Exit 1 naming the\nrobot and the step if one disappears; partial outputs are kept, marked incomplete. TLS: --listen
quic/HOST:PORT --tls-cert PEM --tls-key PEM (QUIC, TLS 1.3 over UDP); robots add --tls-ca PEM."
    )]
    World {
        /// Scenario TOML file (Zenoh; default: the built-in case 4).
        scenario_file: Option<PathBuf>,
        /// How robots are reached.
        #[arg(long, value_enum, default_value_t = Transport::Iceoryx2)]
        transport: Transport,
        /// Zenoh endpoint to listen on (loopback by default; e.g. tcp/0.0.0.0:7447 for other hosts).
        #[arg(long, default_value = "tcp/127.0.0.1:7447")]
        listen: String,
        /// The run's key, which every robot must give (default: a new one, printed).
        #[arg(long)]
        key: Option<String>,
        /// The world's TLS certificate chain (PEM), for a `quic/HOST:PORT` --listen (TLS 1.3).
        #[arg(long, value_name = "PEM")]
        tls_cert: Option<PathBuf>,
        /// The world's TLS private key (PEM), for a `quic/HOST:PORT` --listen.
        #[arg(long, value_name = "PEM")]
        tls_key: Option<PathBuf>,
        /// Seed (overrides the scenario's).
        #[arg(long, allow_hyphen_values = true, value_parser = parse_seed)]
        seed: Option<u64>,
        /// Override a scenario field, as for `swarm run`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        #[command(flatten)]
        proc: ProcArgs,
        /// Where to write the run (Zenoh default: runs/<scenario>-seed<N>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the number of steps done to LOGS/progress after every step.
        #[arg(long, hide = true)]
        progress: bool,
    },
    /// One robot of a run: over Zenoh (`--transport zenoh --connect tcp/ADDR:PORT --key KEY`) it
    /// joins the world there; with iceoryx2 it is a robot process that `swarm run` starts.
    Agent {
        /// Robot id (0 = main robot).
        #[arg(long)]
        id: u32,
        /// How the world is reached.
        #[arg(long, value_enum, default_value_t = Transport::Iceoryx2)]
        transport: Transport,
        /// The world's Zenoh endpoint, e.g. tcp/10.0.0.5:7447.
        #[arg(long)]
        connect: Option<String>,
        /// The run's key (the world prints it).
        #[arg(long)]
        key: Option<String>,
        /// The authority (PEM) that signed the world's certificate, for a `quic/HOST:PORT` --connect.
        #[arg(long, value_name = "PEM")]
        tls_ca: Option<PathBuf>,
        /// Also write this robot's whole log (`info`, or `RUST_LOG`) to FILE, without colour (Zenoh).
        #[arg(long, value_name = "FILE")]
        log: Option<PathBuf>,
        /// (tests) Claim to run this program version when joining.
        #[arg(long, hide = true)]
        claim_version: Option<String>,
        #[command(flatten)]
        proc: ProcArgs,
    },
    /// Remove what multi-process runs whose launcher died left behind; print what was removed.
    ///
    /// Shared memory /dev/shm/swarm<pid>x* and iceoryx2 directories /dev/shm/swarm<pid>x*/ (or <tmp>/swarm<pid>x*/) of runs whose
    /// launcher is no longer alive; runs still alive are left alone. Every multi-process run does
    /// this too before it starts.
    Clean,
    /// Check scenario files; exit 0 when all are valid, 2 with one line per problem otherwise.
    Validate {
        /// Scenario TOML files.
        #[arg(required = true)]
        scenarios: Vec<PathBuf>,
    },
}

/// The studies of `swarm study`.
#[derive(Subcommand)]
enum StudyCommand {
    /// Run a scenario family (default: configs/comm/) over link loss x delay, bursty against
    /// i.i.d. loss at equal mean, distance-limited links, the main robot alone, joint planning
    /// and naive late fusion; write tables, heat maps and curves.
    #[command(
        after_help = "Writes DIR/study.md and DIR/study.csv (per scenario and point: margin-violation rate with its 95 % Wilson interval, path (m), estimation RMSE (m) over the episode and from the main robot's first fused peer reading on, NEES (2 = consistent), fraction of steps with the truth outside the 2-sigma ellipse (0.135 = consistent), each mean with its 95 % interval), DIR/heatmap-<scenario>.svg, DIR/curves-<scenario>.svg, and every run under DIR (resumable, as swarm sweep).\n\nBursts are Gilbert-Elliott: every message lost in the bad state, none in the good, the bad state's stationary share equal to the i.i.d. point's loss rate.\n\nExample: swarm study comm --seeds 0..100"
    )]
    Comm {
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
    },
}

/// Runs a study's tasks in this process (each run's robots on threads), `jobs` at a time
/// (default: the cores), under `out`; a failed run is `None` (its error already printed).
fn run_study_tasks(
    tasks: &[swarm::sweep::Task],
    jobs: Option<usize>,
    out: &std::path::Path,
) -> anyhow::Result<Vec<Option<swarm_world::record::Summary>>> {
    let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    Ok(swarm::sweep::run_all(tasks, jobs, out, false).0.into_iter().map(|r| r.ok()).collect())
}

/// Writes `text` to `out/name`.
fn write_output(out: &std::path::Path, name: &str, text: &str) -> anyhow::Result<()> {
    std::fs::write(out.join(name), text).with_context(|| format!("writing {}/{name}", out.display()))
}

/// A study's exit: an interruption or failed runs (whose tables were still written) are errors.
fn study_outcome(results: &[Option<swarm_world::record::Summary>], out: &std::path::Path) -> anyhow::Result<()> {
    if swarm::launch::stop_requested() {
        return Err(anyhow::anyhow!("interrupted by a signal: the same command runs the rest"));
    }
    let failed = results.iter().filter(|r| r.is_none()).count();
    if failed > 0 {
        return Err(anyhow::anyhow!("{failed} of {} runs failed (see {}/*/)", results.len(), out.display()));
    }
    Ok(())
}

/// What every process of a multi-process run is told.
/// The transports a run can use between its processes.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum Transport {
    /// iceoryx2 shared memory: every process on this host.
    Iceoryx2,
    /// Zenoh over TCP: processes on any hosts.
    Zenoh,
}

/// The iceoryx2 process arguments `swarm run` gives its world and robots (internal).
#[derive(clap::Args)]
struct ProcArgs {
    /// The resolved scenario.
    #[arg(long, hide = true)]
    scenario: Option<PathBuf>,
    /// iceoryx2 prefix of the run.
    #[arg(long, hide = true)]
    prefix: Option<String>,
    /// iceoryx2 root directory of the run.
    #[arg(long, hide = true)]
    root: Option<String>,
    /// Directory for this process's log file.
    #[arg(long, hide = true)]
    logs: Option<PathBuf>,
    /// Pid of the launcher: this process stops when it dies.
    #[arg(long, hide = true)]
    launcher_pid: Option<u32>,
}

impl ProcArgs {
    fn setup(
        &self,
        name: &str,
    ) -> anyhow::Result<(swarm_common::config::Scenario, swarm_runtime::ipc::RunId, swarm_runtime::ipc::LockstepBarrier)>
    {
        let need = |present: bool, flag: &str| {
            if present {
                Ok(())
            } else {
                Err(InvalidInput(format!("{flag} is required with --transport iceoryx2 (swarm run gives it)")))
            }
        };
        need(self.scenario.is_some(), "--scenario")?;
        need(self.prefix.is_some(), "--prefix")?;
        need(self.root.is_some(), "--root")?;
        need(self.logs.is_some(), "--logs")?;
        need(self.launcher_pid.is_some(), "--launcher-pid")?;
        let (scenario, prefix, root, logs, launcher_pid) = (
            self.scenario.clone().unwrap_or_default(),
            self.prefix.clone().unwrap_or_default(),
            self.root.clone().unwrap_or_default(),
            self.logs.clone().unwrap_or_default(),
            self.launcher_pid.unwrap_or_default(),
        );
        // Die with the launcher: its death sends SIGTERM, which sets the stop flag the
        // barrier waits check (the world then writes what it has, `complete: false`).
        // The signal comes when the launcher *thread* that spawned this process ends;
        // that thread supervises its children until they are reaped (`run_multi_process`,
        // also on a sweep's worker threads), so only the launcher's death sends it.
        let stop = swarm::launch::stop_flag()?;
        nix::sys::prctl::set_pdeathsig(nix::sys::signal::Signal::SIGTERM).context("setting the parent-death signal")?;
        // The launcher may have died before the call above.
        if std::os::unix::process::parent_id() != launcher_pid {
            anyhow::bail!("the launcher (pid {launcher_pid}) is gone");
        }
        let file = std::fs::File::create(logs.join(format!("{name}.log")))
            .with_context(|| format!("creating {}/{name}.log", logs.display()))?;
        tracing_subscriber::fmt()
            .with_ansi(false)
            .with_writer(std::sync::Mutex::new(file))
            // The fmt builder's own filter (INFO by default) would cap what RUST_LOG asks for.
            .with_max_level(tracing::Level::TRACE)
            .finish()
            .with(log_filter())
            .init();
        let s = swarm::load_scenario(Some(&scenario)).map_err(|e| InvalidInput(e.to_string()))?;
        let run = swarm_runtime::ipc::RunId { prefix, root };
        // The world judges who stalled; a robot waits twice as long, so the
        // world's verdict (a dropped peer, or the end of the run) reaches it first.
        let timeout = if name == "world" { s.barrier_timeout() } else { 2 * s.barrier_timeout() };
        let barrier = swarm_runtime::ipc::LockstepBarrier { timeout, abort: Some(stop) };
        Ok((s, run, barrier))
    }
}

/// Says on stderr which `--set` overrides cannot change the run (the run goes on).
fn warn_inert(s: &swarm_common::config::Scenario, sets: &[String]) {
    for set in sets {
        if let Some(why) = s.inert_setting(set.split_once('=').map_or(set.as_str(), |(k, _)| k)) {
            eprintln!("warning: {why}");
        }
    }
}

/// `--seed`: any u64, with a message that says so (clap's own would suggest `-- -1` for a negative one).
fn parse_seed(v: &str) -> Result<u64, String> {
    v.trim().parse::<u64>().map_err(|_| format!("{v:?}: seeds are non-negative integers in 0..={}", u64::MAX))
}

/// `--seeds A..B` (B excluded) or `A..=B` (B included), non-empty.
fn parse_seed_range(v: &str) -> Result<std::ops::RangeInclusive<u64>, String> {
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
fn output_dir(flag: &str, path: &std::path::Path) -> Result<(), InvalidInput> {
    if path.exists() && !path.is_dir() {
        return Err(InvalidInput(format!("{flag} {}: exists and is not a directory", path.display())));
    }
    Ok(())
}

/// The log filter: `RUST_LOG` as comma-separated `target=level` directives
/// (e.g. `info` or `swarm_agent=debug,info`), `info` when unset or unreadable.
/// A TLS file given on the command line: it must exist (its path as text, for Zenoh's configuration).
fn tls_file(flag: &str, path: Option<PathBuf>) -> Result<Option<String>, InvalidInput> {
    match path {
        None => Ok(None),
        Some(p) if p.is_file() => Ok(Some(p.display().to_string())),
        Some(p) => Err(InvalidInput(format!("{flag} {}: no such file", p.display()))),
    }
}

/// Tracing to stderr (warnings by default; `RUST_LOG` sets the level), in colour only on a
/// terminal: the Zenoh world and robots are started by hand, so what they say goes to their
/// terminal. With `file`, also the whole log (`info`, or `RUST_LOG`) into it, without colour.
fn init_stderr_log(file: Option<&std::path::Path>) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    use tracing_subscriber::Layer;
    let filter = std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| tracing_subscriber::filter::Targets::new().with_default(tracing::Level::WARN));
    let terminal = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_filter(filter);
    let file = match file {
        Some(path) => {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            }
            let f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
            let layer = tracing_subscriber::fmt::layer()
                .with_writer(std::sync::Mutex::new(f))
                .with_ansi(false)
                .with_filter(log_filter());
            Some(layer)
        }
        None => None,
    };
    tracing_subscriber::registry().with(terminal).with(file).init();
    Ok(())
}

fn log_filter() -> tracing_subscriber::filter::Targets {
    std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| tracing_subscriber::filter::Targets::new().with_default(tracing::Level::INFO))
}

/// What `swarm sweep` can do besides running a sweep.
#[derive(Subcommand, Debug)]
enum SweepAction {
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

/// Invalid input (exit code 2), as opposed to a runtime failure (exit code 1).
#[derive(Debug)]
struct InvalidInput(String);

impl std::fmt::Display for InvalidInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for InvalidInput {}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<InvalidInput>().is_some() { ExitCode::from(2) } else { ExitCode::from(1) }
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Run { scenario, seed, out, in_process, sets, mcap, transport } => {
            let load = |sets: &[String]| {
                let mut s =
                    swarm::load_scenario_with(scenario.as_deref(), sets).map_err(|e| InvalidInput(e.to_string()))?;
                if let Some(seed) = seed {
                    s.seed = seed;
                }
                Ok::<_, InvalidInput>(s)
            };
            let mut s = load(&sets)?;
            warn_inert(&s, &sets);
            let changed = !sets.is_empty() && load(&[])?.fingerprint() != s.fingerprint();
            let dir = match out {
                Some(dir) => dir,
                // A run that --set changed gets its own directory: it must not overwrite the baseline.
                None if changed => PathBuf::from(format!("runs/{}-{}-seed{}", s.name, s.fingerprint(), s.seed)),
                None => PathBuf::from(format!("runs/{}-seed{}", s.name, s.seed)),
            };
            output_dir("--out", &dir)?;
            // After naming the directory: a recording more is the same run.
            s.output.mcap |= mcap;
            // Figures and the replay page name what this run changed.
            if changed && s.output.label.is_empty() {
                s.output.label = sets.join(" ");
            }
            // A step counter on a terminal (hidden otherwise); cleared before the summary line.
            let bar = indicatif::ProgressBar::new(s.max_steps);
            bar.set_style(
                indicatif::ProgressStyle::with_template("step {pos}/{len} (at most), {elapsed} elapsed")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let shown = (!bar.is_hidden()).then_some(&bar);
            let outcome = if in_process {
                swarm::sim::run_to_dir_reporting(&s, &dir, &mut |step| bar.set_position(step))
            } else if transport == Transport::Zenoh {
                swarm::net::run_local(&s, &dir)
            } else {
                swarm::launch::run_multi_process_reporting(&s, &dir, shown)
            };
            bar.finish_and_clear();
            let outcome = outcome?;
            // Over Zenoh the world process drew them, as a world started by hand does.
            if in_process || transport != Transport::Zenoh {
                swarm::plot::write_figures(std::slice::from_ref(&dir), &dir).context("drawing the run's figures")?;
            }
            let m = &outcome.summary;
            println!(
                "{} seed {}: {} in {} steps, path {:.1} m, min distance {:.2} m{}, estimate RMSE {:.2} m, MPC median {:.0} us -> {}",
                m.scenario,
                m.seed,
                if m.reached_goal { "reached goal" } else { "did not reach goal" },
                m.steps,
                m.path_length_m,
                m.min_distance_m,
                if m.margin_violated {
                    format!(" (MARGIN VIOLATED: {} < D = {} m)", m.min_distance_m, s.mpc.safe_distance)
                } else {
                    String::new()
                },
                m.estimation_rmse_m,
                m.mpc_solve_us.median,
                dir.display()
            );
            Ok(())
        }
        Command::Mpc { problem } => {
            let text = std::fs::read_to_string(&problem)
                .map_err(|e| InvalidInput(format!("cannot read {}: {e}", problem.display())))?;
            let p: swarm_agent::problem::ProblemJson =
                serde_json::from_str(&text).map_err(|e| InvalidInput(format!("{}: {e}", problem.display())))?;
            p.validate().map_err(|errs| InvalidInput(format!("{}:\n  {}", problem.display(), errs.join("\n  "))))?;
            println!("{}", serde_json::to_string(&p.solve()).context("encoding the solution")?);
            Ok(())
        }
        Command::Sweep { action: Some(SweepAction::Merge { shards, out }), .. } => {
            output_dir("--out", &out)?;
            let merged = swarm::shard::merge(&shards).map_err(|e| match e.downcast::<swarm::shard::MergeError>() {
                Ok(m) => anyhow::Error::new(InvalidInput(m.0)),
                Err(e) => e,
            })?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            // Absolute, so summary.html links each run's replay page wherever --out is.
            let runs: Vec<swarm::sweep::RunRow> = merged
                .iter()
                .map(|(entry, dir, _)| swarm::sweep::RunRow {
                    label: entry.label.clone(),
                    dir: std::path::absolute(dir).unwrap_or_else(|_| dir.clone()).display().to_string(),
                    point: entry.point.clone(),
                    seed: entry.seed,
                })
                .collect();
            let results: Vec<anyhow::Result<swarm_world::record::Summary>> =
                merged.into_iter().map(|(_, _, s)| Ok(s)).collect();
            print!("{}", swarm::sweep::write_tables(&out, &runs, &results)?);
            println!("{} runs merged into {}", runs.len(), out.display());
            Ok(())
        }
        Command::Sweep { action: None, scenarios, seeds, grid, multi_process, jobs, out, shard } => {
            // Ctrl-C lets the runs in progress finish and leaves the rest for the next invocation.
            swarm::launch::stop_flag_forceable()?;
            let range = parse_seed_range(&seeds).map_err(InvalidInput)?;
            if range.end() - range.start() >= 10_000_000 {
                return Err(InvalidInput(format!("--seeds {seeds:?}: at most 10000000 seeds per sweep")).into());
            }
            let seeds: Vec<u64> = range.collect();
            output_dir("--out", &out)?;
            let (tasks, notes) =
                swarm::sweep::tasks(&scenarios, &grid, &seeds).map_err(|e| InvalidInput(e.to_string()))?;
            for n in &notes {
                eprintln!("note: {n}");
            }
            let shard = match shard {
                Some(s) => Some(s),
                None => {
                    let s = swarm::shard::Shard::from_env(|k| std::env::var(k).ok()).map_err(InvalidInput)?;
                    if let Some(s) = s {
                        eprintln!("note: shard {}/{} of the sweep, from the scheduler's environment", s.index, s.count);
                    }
                    s
                }
            };
            let jobs = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let tasks = match shard {
                None => tasks,
                Some(shard) => {
                    let (mine, file) = swarm::shard::select(&tasks, shard);
                    // Before running: a shard killed mid-way still says what it is.
                    swarm::shard::write_shard_file(&out, &file)?;
                    mine
                }
            };
            let (results, kept) = swarm::sweep::run_all(&tasks, jobs, &out, multi_process);
            let tally = swarm::sweep::Tally::of(&results, kept);
            let (failed, not_run) = (tally.failed, tally.not_run);
            let runs: Vec<swarm::sweep::RunRow> = tasks.iter().map(swarm::sweep::RunRow::from).collect();
            let md = swarm::sweep::write_tables(&out, &runs, &results)?;
            print!("{md}");
            eprintln!("{}: {tally}", out.display());
            if swarm::launch::stop_requested() {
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
        Command::Calibrate { scenarios, risks, alphas, seeds, jobs, out } => {
            swarm::launch::stop_flag_forceable()?;
            let range = parse_seed_range(&seeds).map_err(InvalidInput)?;
            let seeds: Vec<u64> = range.collect();
            output_dir("--out", &out)?;
            let tasks = swarm::calibrate::tasks(&scenarios, &risks, &alphas, &seeds)
                .map_err(|e| InvalidInput(e.to_string()))?;
            let results = run_study_tasks(&tasks, jobs, &out)?;
            let points = swarm::calibrate::points(&tasks, &results);
            let md = swarm::calibrate::table(&points);
            write_output(&out, "calibration.md", &md)?;
            write_output(&out, "calibration.csv", &swarm::calibrate::csv(&points))?;
            let mut names: Vec<&str> = Vec::new();
            for p in &points {
                if !names.contains(&p.scenario.as_str()) {
                    names.push(&p.scenario);
                }
            }
            let series: Vec<swarm::plot::ReliabilitySeries> = names
                .iter()
                .map(|&name| {
                    let pts = points
                        .iter()
                        .filter(|p| p.scenario == name)
                        .filter_map(|p| {
                            let (rate, lo, hi) = p.rate();
                            Some((p.risk?, rate, lo, hi))
                        })
                        .collect();
                    (name, pts)
                })
                .collect();
            swarm::plot::write_reliability_figure(&series, &out.join("reliability.svg"))
                .context("drawing reliability.svg")?;
            print!("{md}");
            study_outcome(&results, &out)
        }
        Command::Study {
            study: StudyCommand::Comm { scenarios, seeds, losses, delays, ranges, burst_length, jobs, out },
        } => {
            swarm::launch::stop_flag_forceable()?;
            let seeds: Vec<u64> = parse_seed_range(&seeds).map_err(InvalidInput)?.collect();
            if !(burst_length.is_finite() && burst_length >= 1.0) {
                return Err(
                    InvalidInput(format!("--burst-length {burst_length}: expected a number >= 1 (messages)")).into()
                );
            }
            if let Some(l) = losses.iter().find(|l| !(0.0..=1.0).contains(*l)) {
                return Err(InvalidInput(format!("--losses {l}: expected loss rates in 0..=1")).into());
            }
            if let Some(r) = ranges.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
                return Err(InvalidInput(format!("--ranges {r}: expected ranges > 0, m")).into());
            }
            if !losses.contains(&0.0) || !delays.contains(&0) {
                return Err(InvalidInput(
                    "--losses and --delays must include 0: every point is compared with the clean link".into(),
                )
                .into());
            }
            output_dir("--out", &out)?;
            let files: Vec<PathBuf> = if scenarios.is_empty() {
                let family: Vec<PathBuf> = swarm::study::DEFAULT_FAMILY.iter().map(PathBuf::from).collect();
                if let Some(missing) = family.iter().find(|f| !f.exists()) {
                    return Err(InvalidInput(format!(
                        "{}: not found; without scenario files the study runs the family in configs/comm/, relative to the working directory: run it from the repository root, or name the files",
                        missing.display()
                    ))
                    .into());
                }
                family
            } else {
                scenarios
            };
            let (mut losses, mut delays, mut ranges) = (losses, delays, ranges);
            losses.sort_by(f64::total_cmp);
            losses.dedup();
            delays.sort_unstable();
            delays.dedup();
            ranges.sort_by(f64::total_cmp);
            ranges.dedup();
            let grid = swarm::study::Grid { losses, delays, ranges, burst_length };
            let (tasks, notes) = swarm::study::tasks(&files, &grid, &seeds).map_err(|e| InvalidInput(e.to_string()))?;
            for n in &notes {
                eprintln!("note: {n}");
            }
            let runs: Vec<swarm::sweep::Task> = tasks.iter().map(|t| t.task.clone()).collect();
            let results = run_study_tasks(&runs, jobs, &out)?;
            let points = swarm::study::points(&tasks, &results);
            let md = swarm::study::report(&points);
            write_output(&out, "study.md", &md)?;
            write_output(&out, "study.csv", &swarm::study::csv(&points))?;
            swarm::study::write_figures(&points, &out).context("drawing the study's figures")?;
            print!("{md}");
            study_outcome(&results, &out)
        }
        Command::Replay { run } => match swarm::replay::not_replayable(&run) {
            Some(why) => Err(InvalidInput(why).into()),
            None => match swarm::replay::replay(&run)? {
                None => {
                    println!("{}: replay identical", run.display());
                    Ok(())
                }
                Some(d) => Err(anyhow::anyhow!("{}: replay differs: {d}", run.display())),
            },
        },
        Command::Scale { robots, sets, out, zenoh } => {
            if let Some(n) = robots.iter().find(|&&n| n == 0 || n > swarm_common::messages::MAX_ROBOTS) {
                return Err(InvalidInput(format!(
                    "--robots {n}: expected sizes in 1..={}",
                    swarm_common::messages::MAX_ROBOTS
                ))
                .into());
            }
            output_dir("--out", &out)?;
            let base = swarm::load_scenario_with(None, &sets).map_err(|e| InvalidInput(e.to_string()))?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let modes = &swarm::scale::MODES[..if zenoh { 3 } else { 2 }];
            let points = swarm::scale::run(&base, &robots, &out, modes)?;
            let md = swarm::scale::table(&points);
            std::fs::write(out.join("scale.csv"), swarm::scale::csv(&points)).context("writing scale.csv")?;
            std::fs::write(out.join("scale.md"), &md).context("writing scale.md")?;
            let series = swarm::scale::series(&points);
            swarm::plot::write_scale_figure(&series, &out.join("scale.svg")).context("drawing scale.svg")?;
            print!("{md}");
            Ok(())
        }
        Command::Plot { runs, out } => {
            for r in &runs {
                if !r.join("trajectory.csv").is_file() {
                    return Err(
                        InvalidInput(format!("{}: not a run directory (no trajectory.csv)", r.display())).into()
                    );
                }
            }
            // An overlay is a figure of its own: it must not overwrite a run's figures with others' lines.
            let out = match (out, &runs[..]) {
                (Some(out), _) => out,
                (None, [one]) => one.clone(),
                (None, _) => {
                    return Err(InvalidInput(format!(
                        "{} runs overlaid need --out DIR: by default the figures go into the run directory, which holds one run's own",
                        runs.len()
                    ))
                    .into());
                }
            };
            output_dir("--out", &out)?;
            for f in swarm::plot::write_figures(&runs, &out)? {
                println!("{}", f.display());
            }
            // One run's replay page, into --out; an overlay leaves the runs' own pages as they are.
            if let [run] = &runs[..]
                && run.join("scenario.toml").is_file()
            {
                let page = out.join("replay.html");
                swarm::page::write_replay(run, &page)?;
                println!("{}", page.display());
            }
            Ok(())
        }
        Command::Timing { scenario, repeats } => {
            let s = swarm::load_scenario(scenario.as_deref()).map_err(|e| InvalidInput(e.to_string()))?;
            let dir = swarm::TempDir::new("swarm-timing", "runs").context("creating a scratch directory")?;
            let (mut multi, mut single) = (Vec::new(), Vec::new());
            for i in 0..repeats {
                let t = std::time::Instant::now();
                swarm::launch::run_multi_process(&s, &dir.join(format!("mp{i}")))?;
                multi.push(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                swarm::sim::run_to_dir(&s, &dir.join(format!("ip{i}")))?;
                single.push(t.elapsed().as_secs_f64());
            }
            drop(dir);
            let (m, p) =
                (swarm_world::record::Timing::of(&multi).median, swarm_world::record::Timing::of(&single).median);
            println!(
                "{} seed {}: multi-process median {m:.3} s, in-process median {p:.3} s, ratio {:.2} ({} runs each)",
                s.name,
                s.seed,
                m / p,
                multi.len()
            );
            Ok(())
        }
        Command::World {
            transport: Transport::Zenoh,
            scenario_file,
            listen,
            key,
            tls_cert,
            tls_key,
            seed,
            sets,
            out,
            ..
        } => {
            let mut s =
                swarm::load_scenario_with(scenario_file.as_deref(), &sets).map_err(|e| InvalidInput(e.to_string()))?;
            warn_inert(&s, &sets);
            if let Some(seed) = seed {
                s.seed = seed;
            }
            let key = key.unwrap_or_else(swarm::net::new_key);
            if !swarm_runtime::zenoh_link::valid_key(&key) {
                return Err(InvalidInput(format!("--key {key:?}: expected 1 to 64 letters, digits, '-' or '_'")).into());
            }
            let out = out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-seed{}", s.name, s.seed)));
            output_dir("--out", &out)?;
            init_stderr_log(Some(&out.join("logs").join("world.log")))?;
            let tls = swarm_runtime::zenoh_link::Tls {
                certificate: tls_file("--tls-cert", tls_cert)?,
                private_key: tls_file("--tls-key", tls_key)?,
                root_ca: None,
            };
            let endpoint = swarm_runtime::zenoh_link::Endpoint { locator: listen, key, tls };
            if let Some(why) = endpoint.unsupported() {
                return Err(InvalidInput(format!("--listen {why}")).into());
            }
            if endpoint.is_tls() != (endpoint.tls.certificate.is_some() && endpoint.tls.private_key.is_some()) {
                return Err(InvalidInput(format!(
                    "--listen {}: a quic/ endpoint (TLS) needs --tls-cert and --tls-key, and they need a quic/ endpoint",
                    endpoint.locator
                ))
                .into());
            }
            let o = swarm::net::run_world(&s, &endpoint, &out, &mut |line| eprintln!("{line}"))?;
            swarm::plot::write_figures(std::slice::from_ref(&out), &out).context("drawing the run's figures")?;
            let m = &o.summary;
            println!(
                "{} seed {}: {} steps, path {:.1} m, min distance {:.2} m, estimate RMSE {:.2} m -> {}",
                m.scenario,
                m.seed,
                m.steps,
                m.path_length_m,
                m.min_distance_m,
                m.estimation_rmse_m,
                out.display()
            );
            Ok(())
        }
        Command::Agent { transport: Transport::Zenoh, id, connect, key, tls_ca, claim_version, log, .. } => {
            init_stderr_log(log.as_deref())?;
            let locator = connect.ok_or_else(|| {
                InvalidInput("--connect tcp/ADDR:PORT is required with --transport zenoh (the world's --listen)".into())
            })?;
            let key = key.ok_or_else(|| {
                InvalidInput("--key is required with --transport zenoh (the world prints the run's key)".into())
            })?;
            let mut program = swarm::net::program();
            if let Some(v) = claim_version {
                program.version = v;
            }
            let tls = swarm_runtime::zenoh_link::Tls { root_ca: tls_file("--tls-ca", tls_ca)?, ..Default::default() };
            let endpoint = swarm_runtime::zenoh_link::Endpoint { locator, key, tls };
            if let Some(why) = endpoint.unsupported() {
                return Err(InvalidInput(format!("--connect {why}")).into());
            }
            if endpoint.is_tls() != endpoint.tls.root_ca.is_some() {
                return Err(InvalidInput(format!(
                    "--connect {}: a quic/ endpoint (TLS) needs --tls-ca, and --tls-ca needs a quic/ endpoint",
                    endpoint.locator
                ))
                .into());
            }
            match swarm::net::run_agent(&endpoint, id, &program) {
                Ok(steps) => {
                    tracing::info!(robot = id, steps, "done");
                    println!("agent-{id}: episode over after {steps} steps; the world has its report");
                    Ok(())
                }
                Err(swarm::net::AgentFailure::Refused(why)) => Err(InvalidInput(why).into()),
                Err(swarm::net::AgentFailure::Failed(e)) => Err(e),
            }
        }
        Command::World { proc, out, progress, .. } => {
            let out = out.ok_or_else(|| InvalidInput("--out is required".into()))?;
            let (s, run, barrier) = proc.setup("world")?;
            let started = std::time::Instant::now();
            let mut ports = swarm_runtime::ipc::WorldPorts::open(&run, s.robot_count(), barrier)?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let mut trajectory = swarm::PendingFile::create(&out.join("trajectory.csv"))?;
            let logs = proc.logs.clone().unwrap_or_default();
            let progress_file = logs.join("progress");
            let mut on_step = |step: u64| {
                if progress {
                    // Best effort: a display only.
                    let _ = std::fs::write(&progress_file, step.to_string());
                }
            };
            let r = swarm_runtime::world_loop::run_reporting(&s, &mut ports, trajectory.writer(), &mut on_step);
            let mut summary = r.summary;
            summary.wall_s = started.elapsed().as_secs_f64();
            let outcome = swarm::sim::Outcome { summary, particles: None, mpc_instances: Vec::new(), plans: None };
            swarm::write_outputs(&out, &s, &outcome, trajectory)?;
            match r.error {
                Some(e) => {
                    tracing::error!("{e}");
                    Err(anyhow::anyhow!("{e}"))
                }
                None => Ok(()),
            }
        }
        Command::Agent { proc, id, .. } => {
            let (s, run, barrier) = proc.setup(&format!("agent-{id}"))?;
            if id as usize >= s.robot_count() {
                return Err(InvalidInput(format!("--id {id}: the scenario has {} robots", s.robot_count())).into());
            }
            let peer_plans = swarm_agent::Robot::wants_peer_plans_in(&s, id);
            let mut ports = swarm_runtime::ipc::RobotPorts::open(&run, id, s.robot_count(), peer_plans, barrier)?;
            match swarm_runtime::robot_loop::run(&s, id, &mut ports) {
                Ok(done) => {
                    tracing::info!(robot = id, steps = done.steps, "done");
                    // The main robot writes its particle snapshots next to the run's other outputs.
                    let logs = proc.logs.clone().unwrap_or_default();
                    if let Some(dir) = logs.parent() {
                        if let Some(csv) = done.robot.particles_csv() {
                            swarm::write_atomic(&dir.join("particles.csv"), &csv)?;
                        }
                        swarm::write_mpc_instances(dir, done.robot.mpc_instances())?;
                    }
                    // Its links' counters, once, for the launcher to put into summary.json.
                    // Indexed by sender: the launcher merges every robot's into summary.json.
                    let report = serde_json::to_string(&done.links)?;
                    swarm::write_atomic(&logs.join(format!("links-agent-{id}.json")), &report)?;
                    if s.output.replay {
                        let plans = swarm_world::record::plan_rows(&done.plans);
                        swarm::write_atomic(&logs.join(format!("plans-agent-{id}.csv")), &plans)?;
                    }
                    Ok(())
                }
                Err(e) => {
                    tracing::error!(robot = id, "{e}");
                    Err(e.into())
                }
            }
        }
        Command::Clean => {
            let removed = swarm_runtime::ipc::remove_stale_runs();
            if removed.is_empty() {
                println!("nothing to clean");
            }
            for p in &removed {
                println!("removed {p}");
            }
            Ok(())
        }
        Command::Validate { scenarios } => {
            let mut problems = Vec::new();
            for path in &scenarios {
                if let Err(e) = swarm::load_scenario(Some(path)) {
                    problems.push(e.to_string());
                }
            }
            if problems.is_empty() {
                println!("{} scenario(s) valid", scenarios.len());
                Ok(())
            } else {
                Err(InvalidInput(problems.join("\n")).into())
            }
        }
    }
}
