//! `swarm`: run, inspect and debug cooperative robot swarm scenarios. The
//! commands are named here; their arguments and handlers live in
//! [`swarm::cli`], one module per room.

use clap::{Parser, Subcommand};
use std::process::ExitCode;
use swarm::cli::{InvalidInput, experiments, processes, run, views};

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
    Run(run::RunArgs),
    /// Solve one main-robot MPC instance given as JSON; print the solution as JSON.
    Mpc(run::MpcArgs),
    /// Solve one observer's planning instance given as JSON (`output.planner_steps` writes them);
    /// print the plan as JSON, its cost minus the summed mutual information (nats).
    Plan(run::PlanArgs),
    /// Rerun one robot's tracker on a run's readings.csv (`output.readings`); write its confirmed
    /// tracks per step as the run's tracks.csv has them, bit for bit.
    Track(run::TrackArgs),
    /// Run scenarios over a range of seeds (single-process runs, JOBS at a
    /// time); write every run under DIR and a table to DIR/summary.md.
    #[command(
        after_help = "Writes DIR/<scenario>[-<grid point>]-seed<N>/ per run, DIR/runs.csv (one row per run, every summary field),\nDIR/summary.csv and DIR/summary.md (per scenario and grid point: n, margin-violation rate, goal rate, and\nmean with 95% confidence interval of path length (m), time to goal (s), min distance (m), estimation RMSE (m),\nestimation NEES (2 = consistent filter), MPC solve time (us)). Resumable: runs whose directory already holds complete outputs of the same resolved\nscenario are not run again, so an interrupted sweep (Ctrl-C: the runs in progress finish, a second Ctrl-C stops at once) finishes the rest when started again.\nExample: swarm sweep configs/case4.toml --seeds 0..10 --grid comm.drop_probability=0,0.5 --grid comm.delay_steps=0,5"
    )]
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Sweep(experiments::SweepArgs),
    /// Measure whether `mpc.tightening = "chance"` delivers the collision risk it is asked for:
    /// each scenario at each --risks with the chance constraint and at each --alphas with the
    /// paper's sigma tightening, over the same seeds.
    #[command(
        after_help = "Writes DIR/calibration.md and .csv (per scenario and requested risk: the measured margin-violation\nrate with its 95% Wilson interval, the mean path, and the sigma tightening's alpha of equal measured rate\nwith its path), DIR/reliability.svg, and every run under DIR (resumable, as swarm sweep).\nExample: swarm calibrate configs/case2.toml configs/case3.toml configs/case4.toml --seeds 0..500"
    )]
    Calibrate(experiments::CalibrateArgs),
    /// Studies over a scenario family: `swarm study comm` (what imperfect links do to safety).
    Study {
        #[command(subcommand)]
        study: experiments::StudyCommand,
    },
    /// Time SCENARIO multi-process against --in-process in one invocation
    /// (alternating, REPEATS each); print median wall times and their ratio.
    Timing(experiments::TimingArgs),
    /// Measure how a step's cost grows with the swarm: case 4 with N - 1 observers on a ring,
    /// N = each of --robots, in both modes (with --obstacles, with K moving obstacles, K = each
    /// of them); write DIR/scale.csv, DIR/scale.md and DIR/scale.svg.
    Scale(experiments::ScaleArgs),
    /// Draw SVG figures (trajectories, distance, estimate error) of one or more run directories,
    /// and each run's replay page (replay.html).
    Plot(views::PlotArgs),
    /// Rerun a run directory from its recorded scenario.toml and check the outputs are identical;
    /// exit 1 naming the first step and field that differ.
    Replay(views::ReplayArgs),
    /// The world of a run: over Zenoh (`--transport zenoh`) it listens for robots on other hosts
    /// and writes the run directory; with iceoryx2 it is the world process that `swarm run` starts.
    #[command(
        after_help = "Over Zenoh: swarm world SCENARIO --transport zenoh --listen tcp/ADDR:PORT [--key KEY] [--out DIR]\nprints the key and the command that starts each robot (swarm agent --id K --transport zenoh\n--connect tcp/ADDR:PORT --key KEY); robots get the resolved scenario when they join. Exit 1 naming the\nrobot and the step if one disappears; partial outputs are kept, marked incomplete. TLS: --listen
quic/HOST:PORT --tls-cert PEM --tls-key PEM (QUIC, TLS 1.3 over UDP); robots add --tls-ca PEM."
    )]
    World(processes::WorldArgs),
    /// One robot of a run: over Zenoh (`--transport zenoh --connect tcp/ADDR:PORT --key KEY`) it
    /// joins the world there; with iceoryx2 it is a robot process that `swarm run` starts.
    Agent(processes::AgentArgs),
    /// Remove what multi-process runs whose launcher died left behind; print what was removed.
    ///
    /// Shared memory /dev/shm/swarm<pid>x* and iceoryx2 directories /dev/shm/swarm<pid>x*/ (or <tmp>/swarm<pid>x*/) of runs whose
    /// launcher is no longer alive; runs still alive are left alone. Every multi-process run does
    /// this too before it starts.
    Clean,
    /// Check scenario files; exit 0 when all are valid, 2 with one line per problem otherwise.
    Validate(run::ValidateArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(a) => run::run(a),
        Command::Mpc(a) => run::mpc(a),
        Command::Plan(a) => run::plan(a),
        Command::Track(a) => run::track(a),
        Command::Sweep(a) => experiments::sweep(a),
        Command::Calibrate(a) => experiments::calibrate(a),
        Command::Study { study } => experiments::study(study),
        Command::Timing(a) => experiments::timing(a),
        Command::Scale(a) => experiments::scale(a),
        Command::Plot(a) => views::plot(a),
        Command::Replay(a) => views::replay(a),
        Command::World(a) => processes::world(a),
        Command::Agent(a) => processes::agent(a),
        Command::Clean => run::clean(),
        Command::Validate(a) => run::validate(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            if e.downcast_ref::<InvalidInput>().is_some() { ExitCode::from(2) } else { ExitCode::from(1) }
        }
    }
}
