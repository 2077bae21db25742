//! `swarm world` and `swarm agent`: over Zenoh a world and robots started by
//! hand on any hosts; over iceoryx2 the processes that `swarm run` starts
//! (their hidden arguments, the parent-death signal and their log files).

use super::{InvalidInput, Transport, output_dir, parse_seed, scenario, tls_file, warn_inert};
use anyhow::Context;
use std::path::{Path, PathBuf};
use swarm_common::config::Scenario;
use swarm_runtime::ipc::{LockstepBarrier, RunId};
use swarm_runtime::zenoh_link::{Endpoint, Tls};
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;

/// The iceoryx2 process arguments `swarm run` gives its world and robots (internal).
#[derive(clap::Args)]
pub struct ProcArgs {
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
    fn setup(&self, name: &str) -> anyhow::Result<(Scenario, RunId, LockstepBarrier)> {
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
        let stop = crate::runners::launch::stop_flag()?;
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
        let s = crate::load_scenario(Some(&scenario)).map_err(|e| InvalidInput(e.to_string()))?;
        let run = RunId { prefix, root };
        // The world judges who stalled; a robot waits twice as long, so the
        // world's verdict (a dropped peer, or the end of the run) reaches it first.
        let timeout = if name == "world" { s.barrier_timeout() } else { 2 * s.barrier_timeout() };
        let barrier = LockstepBarrier { timeout, abort: Some(stop) };
        Ok((s, run, barrier))
    }
}

/// Tracing to stderr (warnings by default; `RUST_LOG` sets the level), in colour only on a
/// terminal: the Zenoh world and robots are started by hand, so what they say goes to their
/// terminal. With `file`, also the whole log (`info`, or `RUST_LOG`) into it, without colour.
fn init_stderr_log(file: Option<&Path>) -> anyhow::Result<()> {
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

/// The log filter: `RUST_LOG` as comma-separated `target=level` directives
/// (e.g. `info` or `swarm_agent=debug,info`), `info` when unset or unreadable.
fn log_filter() -> tracing_subscriber::filter::Targets {
    std::env::var("RUST_LOG")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| tracing_subscriber::filter::Targets::new().with_default(tracing::Level::INFO))
}

/// The arguments of `swarm world`.
#[derive(clap::Args)]
pub struct WorldArgs {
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
    /// Refuse any Zenoh session that does not give the key as its password (Zenoh's
    /// user/password authentication): a stranger cannot even connect. Robots need --auth too.
    #[arg(long)]
    auth: bool,
    /// Observers that may be any program speaking the protocol (docs/protocol.md), e.g. `2,3`.
    #[arg(long, value_delimiter = ',', value_name = "IDS")]
    external_robots: Vec<u32>,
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
}

/// `swarm world`.
pub fn world(a: WorldArgs) -> anyhow::Result<()> {
    match a.transport {
        Transport::Zenoh => zenoh_world(a),
        Transport::Iceoryx2 => {
            if !a.external_robots.is_empty() {
                return Err(InvalidInput(
                    "--external-robots: only a --transport zenoh world takes robots of another program".into(),
                )
                .into());
            }
            let out = a.out.ok_or_else(|| InvalidInput("--out is required".into()))?;
            let (s, run, barrier) = a.proc.setup("world")?;
            crate::runners::lockstep_only(&s, "a world over iceoryx2")?;
            let logs = a.proc.logs.clone().unwrap_or_default();
            crate::runners::launch::world_process(&s, &run, barrier, &out, &logs, a.progress)
        }
    }
}

fn zenoh_world(a: WorldArgs) -> anyhow::Result<()> {
    let mut s = scenario(a.scenario_file.as_deref(), &a.sets)?;
    warn_inert(&s, &a.sets);
    if let Some(seed) = a.seed {
        s.seed = seed;
    }
    let key = a.key.unwrap_or_else(crate::runners::net::new_key);
    if !swarm_runtime::zenoh_link::valid_key(&key) {
        return Err(InvalidInput(format!("--key {key:?}: expected 1 to 64 letters, digits, '-' or '_'")).into());
    }
    let out = a.out.unwrap_or_else(|| PathBuf::from(format!("runs/{}-seed{}", s.name, s.seed)));
    output_dir("--out", &out)?;
    init_stderr_log(Some(&out.join("logs").join("world.log")))?;
    let tls = Tls {
        certificate: tls_file("--tls-cert", a.tls_cert)?,
        private_key: tls_file("--tls-key", a.tls_key)?,
        root_ca: None,
    };
    let endpoint = Endpoint { locator: a.listen, key, tls, auth: a.auth };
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
    super::check_external(&s, &a.external_robots)?;
    let o = crate::runners::net::run_world(&s, &endpoint, &a.external_robots, &out, &mut |line| eprintln!("{line}"))?;
    crate::views::plot::write_figures(std::slice::from_ref(&out), &out).context("drawing the run's figures")?;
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

/// The arguments of `swarm agent`.
#[derive(clap::Args)]
pub struct AgentArgs {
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
    /// Authenticate to the world with the key as the password (a world started with --auth).
    #[arg(long)]
    auth: bool,
    /// Also write this robot's whole log (`info`, or `RUST_LOG`) to FILE, without colour (Zenoh).
    #[arg(long, value_name = "FILE")]
    log: Option<PathBuf>,
    /// (tests) Claim to run this program version when joining.
    #[arg(long, hide = true)]
    claim_version: Option<String>,
    #[command(flatten)]
    proc: ProcArgs,
}

/// `swarm agent`.
pub fn agent(a: AgentArgs) -> anyhow::Result<()> {
    match a.transport {
        Transport::Zenoh => zenoh_agent(a),
        Transport::Iceoryx2 => {
            let id = a.id;
            let (s, run, barrier) = a.proc.setup(&format!("agent-{id}"))?;
            if id as usize >= s.robot_count() {
                return Err(InvalidInput(format!("--id {id}: the scenario has {} robots", s.robot_count())).into());
            }
            let logs = a.proc.logs.clone().unwrap_or_default();
            crate::runners::launch::agent_process(&s, id, &run, barrier, &logs)
        }
    }
}

fn zenoh_agent(a: AgentArgs) -> anyhow::Result<()> {
    let id = a.id;
    init_stderr_log(a.log.as_deref())?;
    let locator = a.connect.ok_or_else(|| {
        InvalidInput("--connect tcp/ADDR:PORT is required with --transport zenoh (the world's --listen)".into())
    })?;
    let key = a.key.ok_or_else(|| {
        InvalidInput("--key is required with --transport zenoh (the world prints the run's key)".into())
    })?;
    let mut program = crate::runners::net::program();
    if let Some(v) = a.claim_version {
        program.version = v;
    }
    let tls = Tls { root_ca: tls_file("--tls-ca", a.tls_ca)?, ..Default::default() };
    let endpoint = Endpoint { locator, key, tls, auth: a.auth };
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
    match crate::runners::net::run_agent(&endpoint, id, &program) {
        Ok(steps) => {
            tracing::info!(robot = id, steps, "done");
            println!("agent-{id}: episode over after {steps} steps; the world has its report");
            Ok(())
        }
        Err(crate::runners::net::AgentFailure::Refused(why)) => Err(InvalidInput(why).into()),
        Err(crate::runners::net::AgentFailure::Failed(e)) => Err(e),
    }
}
