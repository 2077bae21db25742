//! Zenoh transport between hosts: the world process is a Zenoh router that
//! listens on an explicit endpoint; each robot process is a Zenoh client
//! that connects to it. Multicast scouting and gossip are off, so two runs
//! never see each other; every key of a run starts with `swarm/<key>/`, the
//! run's key.
//!
//! | key | pattern | what |
//! |---|---|---|
//! | `swarm/<key>/join/<id>` | query (world's queryable) | a robot asks to join with its program version; the reply is the resolved scenario (TOML), or why it is refused |
//! | `swarm/<key>/alive/<id>` | liveliness token | held by robot `id` while its process lives: its loss is seen at once |
//! | `swarm/<key>/input/<id>` | pub-sub | world -> robot `id`: [`RobotInput`] |
//! | `swarm/<key>/meas/<id>` | pub-sub | robot `id` -> every robot: its [`Measurement`] |
//! | `swarm/<key>/plan/<id>` | pub-sub | robot `id` -> every robot: its [`Plan`] |
//! | `swarm/<key>/control/<id>` | pub-sub | robot `id` -> world: its [`Control`] (a hello first) |
//! | `swarm/<key>/report/<id>` | query (world's queryable) | robot `id`'s end-of-episode report, acknowledged |
//!
//! Messages travel as [`crate::wire`] bytes, reliably and in order (the
//! publishers block rather than drop). Every wait blocks on a channel with a
//! timeout; nothing spins. The lockstep is the same as over iceoryx2: the
//! world releases a step when every live robot's control of the previous one
//! has arrived, and a robot fuses a step when every live peer's measurement
//! of it has arrived, so the trajectory is byte-identical to one process.

use crate::link::{Gathered, RobotLink, Stall, WorldLink};
use crate::wire::Wire;
use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use swarm_common::messages::{Control, HELLO_STEP, Measurement, Plan, RobotInput, StepInput};
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

/// Zenoh transport failures.
#[derive(Debug, thiserror::Error)]
pub enum ZenohError {
    /// A Zenoh call failed.
    #[error("zenoh {what}: {detail}")]
    Zenoh {
        /// What was attempted.
        what: String,
        /// Zenoh's error.
        detail: String,
    },
    /// The world refused this robot.
    #[error("the world refused robot {id}: {why}")]
    Refused {
        /// The robot.
        id: u32,
        /// The world's reason.
        why: String,
    },
    /// Nothing arrived in time.
    #[error("{0}")]
    Timeout(String),
    /// A robot's process or host went away.
    #[error("{0}")]
    Gone(String),
    /// A message that is not one of ours.
    #[error("malformed {what} on {key}")]
    Malformed {
        /// Which message.
        what: &'static str,
        /// Its key.
        key: String,
    },
}

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> ZenohError {
    let what = what.into();
    move |e| ZenohError::Zenoh { what, detail: e.to_string() }
}

/// Where the world listens and robots connect, and the run's key.
#[derive(Debug, Clone)]
pub struct Endpoint {
    /// A Zenoh locator, e.g. `tcp/127.0.0.1:7447`, or `quic/host:7447` with [`Endpoint::tls`].
    pub locator: String,
    /// The run's key: only robots that give it may join.
    pub key: String,
    /// TLS files, for a `quic/` locator.
    pub tls: Tls,
}

/// The PEM files of a link secured by TLS 1.3 (Zenoh's QUIC link): the world's
/// certificate and private key (it listens), or the certificate authority a
/// robot checks the world's certificate against. (Zenoh 1.10's `tls/` link is
/// not used: it reads and writes one rustls stream from two tasks through an
/// `UnsafeCell`, eclipse-zenoh/zenoh#2557, and here dropped links a few seconds
/// into most runs. QUIC's send and receive streams are separate objects.)
#[derive(Debug, Clone, Default)]
pub struct Tls {
    /// The world's certificate chain (PEM).
    pub certificate: Option<String>,
    /// The world's private key (PEM).
    pub private_key: Option<String>,
    /// The authority that signed the world's certificate (PEM), for robots.
    pub root_ca: Option<String>,
}

impl Endpoint {
    /// Whether the locator asks for TLS (a `quic/` link).
    pub fn is_tls(&self) -> bool {
        self.locator.starts_with("quic/")
    }

    /// Why this endpoint's locator cannot be used, if it cannot: only `tcp/`
    /// and `quic/` links are built in.
    pub fn unsupported(&self) -> Option<String> {
        let l = &self.locator;
        if l.starts_with("tcp/") || l.starts_with("quic/") {
            return None;
        }
        Some(match l.starts_with("tls/") {
            true => format!(
                "{l}: Zenoh's tls/ link is not built in (Zenoh 1.10's TLS link drops links under load, eclipse-zenoh/zenoh#2557); use quic/{} with the same certificate files: TLS 1.3 over UDP",
                &l[4..]
            ),
            false => format!("{l}: expected tcp/HOST:PORT, or quic/HOST:PORT for TLS"),
        })
    }
}

/// A run key must be a plain word: letters, digits, `-` and `_` (it is part of every key expression).
pub fn valid_key(key: &str) -> bool {
    !key.is_empty() && key.len() <= 64 && key.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// A Zenoh configuration with explicit endpoints only: no multicast scouting, no gossip.
fn config(mode: &str, listen: Option<&str>, connect: Option<&str>, tls: &Tls) -> Result<zenoh::Config, ZenohError> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).map_err(zerr(format!("config {k}")));
    set(&mut c, "mode", format!("{mode:?}"))?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "listen/endpoints", serde_list(listen))?;
    set(&mut c, "connect/endpoints", serde_list(connect))?;
    if connect.is_some() {
        // A robot may start before the world listens: keep trying for a while (ms).
        set(&mut c, "connect/timeout_ms", "30000".into())?;
    }
    // The admin space and timestamps are not needed.
    set(&mut c, "adminspace/enabled", "false".into())?;
    for (key, file) in [
        ("listen_certificate", &tls.certificate),
        ("listen_private_key", &tls.private_key),
        ("root_ca_certificate", &tls.root_ca),
    ] {
        if let Some(f) = file {
            set(&mut c, &format!("transport/link/tls/{key}"), format!("{f:?}"))?;
        }
    }
    Ok(c)
}

/// A QUIC locator with one stream per link. With a stream per priority (Zenoh's
/// `multistream=auto`), a key's declaration and the data that uses it can
/// arrive out of order ("Route data with unknown scope"), and no robot joins.
fn one_stream(e: &str) -> String {
    match e.starts_with("quic/") && !e.contains("multistream=") {
        true => format!("{e}{}multistream=0", if e.contains('?') { '&' } else { '?' }),
        false => e.to_string(),
    }
}

fn serde_list(e: Option<&str>) -> String {
    match e.map(one_stream) {
        Some(e) => format!("[{e:?}]"),
        None => "[]".into(),
    }
}

/// A subscriber on `key` (`.../<id>` keys) that hands each sample's robot id and bytes to `tx` as `event`.
fn forward_by_id(
    session: &Session,
    key: String,
    tx: &Sender<WorldEvent>,
    event: fn(u32, Vec<u8>) -> WorldEvent,
) -> Result<zenoh::pubsub::Subscriber<()>, ZenohError> {
    let t = tx.clone();
    session
        .declare_subscriber(key.clone())
        .callback(move |s| {
            if let Some(id) = id_of(s.key_expr().as_str()) {
                let _ = t.send(event(id, s.payload().to_bytes().to_vec()));
            }
        })
        .wait()
        .map_err(zerr(format!("subscriber {key}")))
}

/// The robot id at the end of a key expression `.../<id>`.
fn id_of(key: &str) -> Option<u32> {
    key.rsplit('/').next()?.parse().ok()
}

/// What a robot says when it asks to join.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JoinRequest {
    /// Its program version (e.g. `0.1.0`).
    pub version: String,
    /// Its source revision (a git hash, or `unknown`).
    pub revision: String,
}

/// The world's view of who joined (shared with Zenoh's callback threads).
#[derive(Debug)]
struct Joins {
    key: String,
    robots: usize,
    program: JoinRequest,
    scenario: String,
    joined: Vec<bool>,
    refused: Vec<String>,
    /// Set when every robot said hello: later joins are refused.
    started: bool,
}

/// An event the world waits for.
enum WorldEvent {
    Control(u32, Vec<u8>),
    Broadcast(u32, Vec<u8>),
    Alive(u32, bool),
    Report(u32, Vec<u8>),
}

/// The world's ports: a Zenoh router session.
pub struct ZenohWorld {
    session: Session,
    prefix: String,
    inputs: Vec<zenoh::pubsub::Publisher<'static>>,
    events: Receiver<WorldEvent>,
    _control: zenoh::pubsub::Subscriber<()>,
    _measurements: zenoh::pubsub::Subscriber<()>,
    _alive: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
    _join: zenoh::query::Queryable<()>,
    _report: zenoh::query::Queryable<()>,
    joins: Arc<Mutex<Joins>>,
    robots: Vec<u32>,
    alive: Vec<bool>,
    /// Whether each robot's token was ever seen (a hello can arrive before its token does).
    alive_seen: Vec<bool>,
    pending: Vec<Control>,
    /// The last step each robot broadcast a measurement of (by id): who went silent in a stall.
    broadcast: Vec<Option<u64>>,
    reports: BTreeMap<u32, Vec<u8>>,
    /// How long a step may take (the barrier timeout).
    timeout: Duration,
    /// How long robots may take to join.
    join_timeout: Duration,
}

impl ZenohWorld {
    /// Opens the world's router on `endpoint` for a run of `robots` robots
    /// whose resolved scenario is `scenario` (sent to each robot as it joins);
    /// robots of another `program` are refused.
    pub fn open(
        endpoint: &Endpoint,
        robots: usize,
        scenario: String,
        program: JoinRequest,
        timeout: Duration,
        join_timeout: Duration,
    ) -> Result<Self, ZenohError> {
        let session = zenoh::open(config("router", Some(&endpoint.locator), None, &endpoint.tls)?)
            .wait()
            .map_err(zerr(format!("listening on {}", endpoint.locator)))?;
        let prefix = format!("swarm/{}", endpoint.key);
        let (tx, events) = channel();
        let joins = Arc::new(Mutex::new(Joins {
            key: endpoint.key.clone(),
            robots,
            program,
            scenario,
            joined: vec![false; robots],
            refused: Vec::new(),
            started: false,
        }));
        // Subscribers first: a robot that joins and says hello at once is heard.
        let control = forward_by_id(&session, format!("{prefix}/control/*"), &tx, WorldEvent::Control)?;
        let measurements = forward_by_id(&session, format!("{prefix}/meas/*"), &tx, WorldEvent::Broadcast)?;
        let j = joins.clone();
        // Any key: a robot with a wrong one is told so, not left waiting.
        let join = session
            .declare_queryable("swarm/*/join/*")
            .callback(move |q| {
                let key = q.key_expr().as_str().to_string();
                let mut j = j.lock().expect("join state poisoned");
                let verdict = judge(&mut j, &key, q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default());
                let r = match verdict {
                    Ok(toml) => q.reply(q.key_expr().clone(), toml).wait(),
                    Err(why) => {
                        tracing::warn!("refused a robot: {why}");
                        j.refused.push(why.clone());
                        q.reply_err(why).wait()
                    }
                };
                if let Err(e) = r {
                    tracing::warn!("answering {key}: {e}");
                }
            })
            .wait()
            .map_err(zerr("join queryable"))?;
        let t = tx.clone();
        let alive = session
            .liveliness()
            .declare_subscriber(format!("{prefix}/alive/*"))
            .history(true)
            .callback(move |s| {
                if let Some(id) = id_of(s.key_expr().as_str()) {
                    let _ = t.send(WorldEvent::Alive(id, s.kind() == SampleKind::Put));
                }
            })
            .wait()
            .map_err(zerr("liveliness subscriber"))?;
        let t: Sender<WorldEvent> = tx;
        let report = session
            .declare_queryable(format!("{prefix}/report/*"))
            .callback(move |q| {
                if let Some(id) = id_of(q.key_expr().as_str()) {
                    let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                    let _ = t.send(WorldEvent::Report(id, bytes));
                    let _ = q.reply(q.key_expr().clone(), "ok").wait();
                }
            })
            .wait()
            .map_err(zerr("report queryable"))?;
        // Robots watch this token: a world that ends or vanishes stops them at once.
        let token =
            session.liveliness().declare_token(format!("{prefix}/alive/world")).wait().map_err(zerr("world token"))?;
        let mut inputs = Vec::with_capacity(robots);
        for id in 0..robots {
            inputs.push(
                session
                    .declare_publisher(format!("{prefix}/input/{id}"))
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .map_err(zerr("input publisher"))?,
            );
        }
        Ok(ZenohWorld {
            session,
            prefix,
            inputs,
            events,
            _control: control,
            _measurements: measurements,
            _alive: alive,
            _token: token,
            _join: join,
            _report: report,
            joins,
            robots: (0..robots as u32).collect(),
            alive: vec![false; robots],
            alive_seen: vec![false; robots],
            pending: Vec::new(),
            broadcast: vec![None; robots],
            reports: BTreeMap::new(),
            timeout,
            join_timeout,
        })
    }

    /// The reasons robots were refused so far.
    pub fn refused(&self) -> Vec<String> {
        self.joins.lock().map(|j| j.refused.clone()).unwrap_or_default()
    }

    fn handle(&mut self, e: WorldEvent) {
        match e {
            WorldEvent::Control(id, bytes) => match Control::from_bytes(&bytes) {
                // Only robots of this run, as they say they are.
                Some(c) if c.robot == id && (id as usize) < self.alive.len() => self.pending.push(c),
                _ => tracing::warn!("ignored a malformed control on {}/control/{id}", self.prefix),
            },
            WorldEvent::Broadcast(id, bytes) => {
                if let (Some(m), Some(slot)) = (Measurement::from_bytes(&bytes), self.broadcast.get_mut(id as usize)) {
                    *slot = Some(slot.map_or(m.step, |s| s.max(m.step)));
                }
            }
            WorldEvent::Alive(id, up) => {
                if let Some(a) = self.alive.get_mut(id as usize) {
                    *a = up;
                    self.alive_seen[id as usize] |= up;
                }
                if !up && let Ok(mut j) = self.joins.lock() {
                    // Its id may join again only once it is gone (a duplicate is refused while it lives).
                    if let Some(slot) = j.joined.get_mut(id as usize) {
                        *slot = false;
                    }
                }
            }
            WorldEvent::Report(id, bytes) => {
                self.reports.insert(id, bytes);
            }
        }
    }

    /// Waits for the end-of-episode report of every live robot (at most `timeout`)
    /// and returns them by robot id.
    pub fn collect_reports(&mut self, timeout: Duration) -> BTreeMap<u32, Vec<u8>> {
        let deadline = Instant::now() + timeout;
        // Robots whose process is gone will not report: not waited for.
        while self.robots.iter().any(|&r| !self.reports.contains_key(&r) && self.alive[r as usize]) {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.events.recv_timeout(left) {
                Ok(e) => self.handle(e),
                Err(_) => break,
            }
        }
        std::mem::take(&mut self.reports)
    }

    /// Waits (at most `timeout`) until every live robot has left, its liveliness
    /// token gone. Robots leave once their report is acknowledged; closing the
    /// world's session before could drop an acknowledgement still in flight
    /// (a QUIC link discards what it has not sent when it closes).
    pub fn wait_for_robots_to_leave(&mut self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while self.robots.iter().any(|&r| self.alive[r as usize]) {
            match self.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(e) => self.handle(e),
                Err(_) => break,
            }
        }
    }

    /// Closes the session.
    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}

/// The world's answer to a join query on `key`: the scenario, or why not.
fn judge(j: &mut Joins, key: &str, payload: Vec<u8>) -> Result<String, String> {
    let parts: Vec<&str> = key.split('/').collect();
    let (Some(run_key), Some(id)) = (parts.get(1), parts.get(3)) else { return Err(format!("bad join key {key}")) };
    if *run_key != j.key {
        return Err(format!("wrong key {run_key:?} for this run (ask the world's operator for --key)"));
    }
    let Some(id) = id.bytes().all(|b| b.is_ascii_digit()).then(|| id.parse::<usize>().ok()).flatten() else {
        return Err(format!("robot id {id:?} is not a number"));
    };
    if j.started {
        return Err(format!("robot {id}: the run has already started"));
    }
    if id >= j.robots {
        return Err(format!(
            "robot id {id} is out of range: the scenario has {} robots (0..={})",
            j.robots,
            j.robots - 1
        ));
    }
    let req: JoinRequest =
        serde_json::from_slice(&payload).map_err(|e| format!("robot {id}'s join request is not understood: {e}"))?;
    if req != j.program {
        return Err(format!(
            "robot {id} runs swarm {} ({}) but the world runs {} ({})",
            req.version, req.revision, j.program.version, j.program.revision
        ));
    }
    if j.joined[id] {
        return Err(format!("robot id {id} has already joined (a duplicate id)"));
    }
    j.joined[id] = true;
    Ok(j.scenario.clone())
}

impl WorldLink for ZenohWorld {
    type Error = ZenohError;

    fn wait_for_robots(&mut self) -> Result<(), ZenohError> {
        let deadline = Instant::now() + self.join_timeout;
        let mut hello = vec![false; self.robots.len()];
        while hello.iter().any(|h| !h) {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.events.recv_timeout(left) {
                Ok(e) => self.handle(e),
                Err(_) => {
                    let missing: Vec<String> =
                        hello.iter().enumerate().filter(|(_, h)| !**h).map(|(i, _)| format!("agent-{i}")).collect();
                    return Err(ZenohError::Timeout(format!(
                        "{} did not join within {} s",
                        missing.join(", "),
                        self.join_timeout.as_secs()
                    )));
                }
            }
            for c in std::mem::take(&mut self.pending) {
                if c.step == HELLO_STEP {
                    hello[c.robot as usize] = true;
                } else {
                    self.pending.push(c);
                }
            }
            // A robot that said hello and then went away will never take a step.
            if let Some(r) = (0..hello.len()).find(|&r| hello[r] && !self.alive[r] && self.alive_seen[r]) {
                return Err(ZenohError::Gone(format!("agent-{r} joined and went away before the run started")));
            }
        }
        if let Ok(mut j) = self.joins.lock() {
            j.started = true;
        }
        Ok(())
    }

    fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), ZenohError> {
        for i in inputs {
            self.inputs[i.robot as usize].put(RobotInput::Step(*i).to_bytes()).wait().map_err(zerr("send input"))?;
        }
        Ok(())
    }

    fn end_episode(&mut self, step: u64) -> Result<(), ZenohError> {
        for &r in &self.robots {
            self.inputs[r as usize]
                .put(RobotInput::EndOfEpisode { step }.to_bytes())
                .wait()
                .map_err(zerr("send end"))?;
        }
        Ok(())
    }

    fn gather_controls(&mut self, step: u64) -> Result<Gathered, ZenohError> {
        let deadline = Instant::now() + self.timeout;
        loop {
            let have = |r: &u32, p: &[Control]| p.iter().any(|c| c.robot == *r && c.step == step);
            let missing: Vec<u32> = self.robots.iter().copied().filter(|r| !have(r, &self.pending)).collect();
            if missing.is_empty() {
                let mut got: Vec<Control> = Vec::with_capacity(self.robots.len());
                for &r in &self.robots {
                    if let Some(i) = self.pending.iter().position(|c| c.robot == r && c.step == step) {
                        got.push(self.pending.swap_remove(i));
                    }
                }
                self.pending.retain(|c| c.step > step);
                return Ok(Gathered::All(got));
            }
            // A robot whose liveliness token is gone will never answer: say so now.
            let gone: Vec<u32> = missing.iter().copied().filter(|&r| !self.alive[r as usize]).collect();
            if !gone.is_empty() {
                // Its liveliness token is gone: the same words as every other transport's.
                return Ok(Gathered::Stalled(Stall {
                    step,
                    missing,
                    silent: Vec::new(),
                    why: crate::link::ENDED.to_string(),
                    gone,
                }));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.events.recv_timeout(left) {
                Ok(e) => self.handle(e),
                Err(_) => {
                    let silent =
                        missing.iter().copied().filter(|&r| self.broadcast[r as usize] != Some(step)).collect();
                    return Ok(Gathered::Stalled(Stall {
                        step,
                        missing,
                        silent,
                        gone: Vec::new(),
                        why: format!(
                            "no control within the barrier timeout of {} ms (runtime.barrier_timeout_ms: raise it if steps are this slow)",
                            self.timeout.as_millis()
                        ),
                    }));
                }
            }
        }
    }

    fn drop_robots(&mut self, step: u64, robots: &[u32]) -> Result<(), ZenohError> {
        self.robots.retain(|r| !robots.contains(r));
        for &to in &self.robots {
            for &robot in robots {
                self.inputs[to as usize]
                    .put(RobotInput::PeerLost { step, robot }.to_bytes())
                    .wait()
                    .map_err(zerr("send peer lost"))?;
            }
        }
        Ok(())
    }
}

/// An event a robot waits for.
enum RobotEvent {
    Input(Vec<u8>),
    Measurement(Vec<u8>),
    Plan(Vec<u8>),
    /// The world's liveliness token went away: its process or host is gone.
    WorldGone,
}

/// One robot's ports: a Zenoh client session connected to the world.
pub struct ZenohRobot {
    session: Session,
    prefix: String,
    id: u32,
    events: Receiver<RobotEvent>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _token: zenoh::liveliness::LivelinessToken,
    meas: zenoh::pubsub::Publisher<'static>,
    plan: zenoh::pubsub::Publisher<'static>,
    control: zenoh::pubsub::Publisher<'static>,
    inputs: std::collections::VecDeque<RobotInput>,
    measurements: Vec<Measurement>,
    plans: Vec<Plan>,
    /// Live peers (not this robot), and the step from which each lost one is ignored.
    peers: Vec<u32>,
    lost: BTreeMap<u32, u64>,
    timeout: Duration,
    join_timeout: Duration,
    /// Whether the first input arrived.
    started: bool,
    _world: zenoh::pubsub::Subscriber<()>,
}

impl ZenohRobot {
    /// Connects robot `id` to the world at `endpoint`, asks to join as a robot
    /// of `program`, and returns its ports with the scenario the world sent.
    /// The barrier timeout comes from that scenario, through `timeout_of`.
    pub fn join(
        endpoint: &Endpoint,
        id: u32,
        program: &JoinRequest,
        join_timeout: Duration,
        timeout_of: impl FnOnce(&str) -> Result<(usize, Duration), String>,
    ) -> Result<(Self, String), ZenohError> {
        let session = zenoh::open(config("client", None, Some(&endpoint.locator), &endpoint.tls)?)
            .wait()
            .map_err(zerr(format!("connecting to the world at {}", endpoint.locator)))?;
        let prefix = format!("swarm/{}", endpoint.key);
        let request = serde_json::to_vec(program).map_err(|e| ZenohError::Refused { id, why: e.to_string() })?;
        // Until the world's join queryable is known here (it is declared to this session shortly
        // after it connects), a query finds no one and ends at once: ask again, a second apart.
        let deadline = Instant::now() + join_timeout;
        let scenario = loop {
            let asked = Instant::now();
            let replies = session
                .get(format!("{prefix}/join/{id}"))
                .payload(request.clone())
                .timeout(Duration::from_secs(5))
                .wait()
                .map_err(zerr("join query"))?;
            match replies.recv() {
                Ok(reply) => match reply.into_result() {
                    Ok(sample) => {
                        break sample
                            .payload()
                            .try_to_string()
                            .map(|s| s.to_string())
                            .map_err(|e| ZenohError::Refused { id, why: format!("the scenario is not text: {e}") })?;
                    }
                    Err(e) => {
                        let why =
                            e.payload().try_to_string().map(|s| s.to_string()).unwrap_or_else(|_| "no reason".into());
                        return Err(ZenohError::Refused { id, why });
                    }
                },
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_secs(1).saturating_sub(asked.elapsed()));
                }
                Err(_) => {
                    return Err(ZenohError::Timeout(format!(
                        "no world answered at {} within {} s (is it running, and listening there?)",
                        endpoint.locator,
                        join_timeout.as_secs()
                    )));
                }
            }
        };
        let (robots, timeout) = timeout_of(&scenario).map_err(|why| ZenohError::Refused { id, why })?;
        let (tx, events) = channel();
        let mut subscribers = Vec::new();
        for (topic, kind) in [("input", 0u8), ("meas", 1), ("plan", 2)] {
            let t = tx.clone();
            let key = if kind == 0 { format!("{prefix}/input/{id}") } else { format!("{prefix}/{topic}/*") };
            let sub = session
                .declare_subscriber(key)
                .callback(move |s| {
                    let b = s.payload().to_bytes().to_vec();
                    let _ = t.send(match kind {
                        0 => RobotEvent::Input(b),
                        1 => RobotEvent::Measurement(b),
                        _ => RobotEvent::Plan(b),
                    });
                })
                .wait()
                .map_err(zerr(format!("{topic} subscriber")))?;
            subscribers.push(sub);
        }
        let t = tx.clone();
        let world = session
            .liveliness()
            .declare_subscriber(format!("{prefix}/alive/world"))
            .callback(move |s| {
                if s.kind() == SampleKind::Delete {
                    let _ = t.send(RobotEvent::WorldGone);
                }
            })
            .wait()
            .map_err(zerr("world liveliness subscriber"))?;
        let token = session
            .liveliness()
            .declare_token(format!("{prefix}/alive/{id}"))
            .wait()
            .map_err(zerr("liveliness token"))?;
        let publisher = |topic: &str| {
            session
                .declare_publisher(format!("{prefix}/{topic}/{id}"))
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(zerr(format!("{topic} publisher")))
        };
        let (meas, plan, control) = (publisher("meas")?, publisher("plan")?, publisher("control")?);
        let robot = ZenohRobot {
            prefix,
            id,
            events,
            _subscribers: subscribers,
            _token: token,
            meas,
            plan,
            control,
            inputs: Default::default(),
            measurements: Vec::new(),
            plans: Vec::new(),
            peers: (0..robots as u32).filter(|&r| r != id).collect(),
            lost: BTreeMap::new(),
            timeout,
            join_timeout,
            started: false,
            _world: world,
            session,
        };
        // Hello: subscriptions and token are in place; the world may start.
        robot
            .control
            .put(Control { step: HELLO_STEP, robot: id, ..Control::default() }.to_bytes())
            .wait()
            .map_err(zerr("hello"))?;
        Ok((robot, scenario))
    }

    /// Sends the end-of-episode report to the world and waits for its acknowledgement.
    pub fn report(&self, bytes: Vec<u8>, timeout: Duration) -> Result<(), ZenohError> {
        let replies = self
            .session
            .get(format!("{}/report/{}", self.prefix, self.id))
            .payload(bytes)
            .timeout(timeout)
            .wait()
            .map_err(zerr("report"))?;
        match replies.recv() {
            Ok(r) if r.result().is_ok() => Ok(()),
            _ => Err(ZenohError::Timeout(format!("the world did not acknowledge robot {}'s report", self.id))),
        }
    }

    /// Closes the session (the liveliness token goes with it).
    pub fn close(self) {
        let _ = self.session.close().wait();
    }

    /// Takes one event within the step timeout, sorting it into the queues.
    /// Takes one event before `deadline`, sorting it into the queues. `what` names the wait.
    fn pump(&mut self, what: &str, deadline: Instant) -> Result<(), ZenohError> {
        let e = match self.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
            Ok(e) => e,
            Err(RecvTimeoutError::Timeout) => {
                return Err(ZenohError::Timeout(format!(
                    "agent-{}: no {what} within {} ms",
                    self.id,
                    self.wait_for().as_millis()
                )));
            }
            Err(RecvTimeoutError::Disconnected) => return Err(ZenohError::Gone("the Zenoh session closed".into())),
        };
        let key = |t: &str| format!("{}/{t}", self.prefix);
        match e {
            RobotEvent::Input(b) => {
                let i = RobotInput::from_bytes(&b)
                    .ok_or_else(|| ZenohError::Malformed { what: "input", key: key("input") })?;
                if let RobotInput::PeerLost { step, robot } = i {
                    self.peers.retain(|&p| p != robot);
                    self.lost.insert(robot, step);
                } else {
                    self.inputs.push_back(i);
                }
            }
            RobotEvent::Measurement(b) => {
                let m = Measurement::from_bytes(&b)
                    .ok_or_else(|| ZenohError::Malformed { what: "measurement", key: key("meas") })?;
                self.measurements.push(m);
            }
            RobotEvent::Plan(b) => {
                let p = Plan::from_bytes(&b).ok_or_else(|| ZenohError::Malformed { what: "plan", key: key("plan") })?;
                self.plans.push(p);
            }
            RobotEvent::WorldGone => {
                return Err(ZenohError::Gone(format!("agent-{}: the world's process or host went away", self.id)));
            }
        }
        Ok(())
    }

    /// How long a wait may last: the barrier timeout, or until the run starts the join timeout
    /// too (the world waits that long for every robot to join).
    fn wait_for(&self) -> Duration {
        if self.started { self.timeout } else { self.timeout.max(self.join_timeout) }
    }

    /// The episode ended (the world gave up) while this robot waited for peers.
    fn ended_early(&self, what: &str, step: u64) -> Result<(), ZenohError> {
        match self.inputs.iter().find(|i| matches!(i, RobotInput::EndOfEpisode { .. })) {
            Some(RobotInput::EndOfEpisode { step: at }) => Err(ZenohError::Gone(format!(
                "agent-{}: the world ended the episode at step {at} while it waited for the {what} of step {step}",
                self.id
            ))),
            _ => Ok(()),
        }
    }

    fn is_live_peer(&self, sender: u32, step: u64) -> bool {
        sender != self.id && self.lost.get(&sender).is_none_or(|&at| step < at)
    }
}

impl RobotLink for ZenohRobot {
    type Error = ZenohError;

    fn next_input(&mut self) -> Result<RobotInput, ZenohError> {
        let deadline = Instant::now() + self.wait_for();
        loop {
            if let Some(i) = self.inputs.pop_front() {
                self.started = true;
                return Ok(i);
            }
            self.pump("input from the world", deadline)?;
        }
    }

    fn broadcast(&mut self, m: Measurement) -> Result<(), ZenohError> {
        self.meas.put(m.to_bytes()).wait().map_err(zerr("broadcast"))
    }

    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Measurement>, ZenohError> {
        let deadline = Instant::now() + self.wait_for();
        loop {
            let missing =
                self.peers.iter().any(|&p| !self.measurements.iter().any(|m| m.sender == p && m.step == step));
            if !missing {
                break;
            }
            self.ended_early("peer measurements", step)?;
            self.pump(&format!("peer measurement of step {step}"), deadline)?;
        }
        // Plans older than the previous step's are never asked for (and never, without joint planning).
        self.plans.retain(|p| p.step + 1 >= step);
        // A peer dropped at this step counts if its broadcast came, as in one process and over
        // iceoryx2 (it broadcast before it was lost).
        let sent = |m: &Measurement| m.sender != self.id && self.lost.get(&m.sender).is_none_or(|&at| step <= at);
        let mut got: Vec<Measurement> =
            self.measurements.iter().filter(|m| m.step == step && sent(m)).copied().collect();
        got.sort_by_key(|m| m.sender);
        got.dedup_by_key(|m| m.sender);
        self.measurements.retain(|m| m.step > step);
        Ok(got)
    }

    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), ZenohError> {
        self.plan.put(p.to_bytes()).wait().map_err(zerr("send plan"))?;
        self.control.put(c.to_bytes()).wait().map_err(zerr("send control"))
    }

    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, ZenohError> {
        // Every live peer publishes a plan every step: wait for all of them, so what a robot
        // plans with never depends on the network's timing.
        let deadline = Instant::now() + self.wait_for();
        loop {
            let missing = self.peers.iter().any(|&p| !self.plans.iter().any(|q| q.robot == p && q.step == step));
            if !missing {
                break;
            }
            self.ended_early("peer plans", step)?;
            self.pump(&format!("peer plan of step {step}"), deadline)?;
        }
        let mut got: Vec<Plan> =
            self.plans.iter().filter(|p| p.step == step && self.is_live_peer(p.robot, step)).copied().collect();
        got.sort_by_key(|p| p.robot);
        got.dedup_by_key(|p| p.robot);
        self.plans.retain(|p| p.step > step);
        Ok(got)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_plain_words() {
        assert!(valid_key("a1-B_2"));
        for bad in ["", "a/b", "a*", "a b", "$x", &"k".repeat(65)] {
            assert!(!valid_key(bad), "{bad:?}");
        }
    }

    #[test]
    fn the_world_refuses_wrong_keys_ids_versions_and_duplicates() {
        let program = JoinRequest { version: "1".into(), revision: "r".into() };
        let mut j = Joins {
            key: "k".into(),
            robots: 3,
            program: program.clone(),
            scenario: "toml".into(),
            joined: vec![false; 3],
            refused: Vec::new(),
            started: false,
        };
        let req = |p: &JoinRequest| serde_json::to_vec(p).unwrap();
        assert!(judge(&mut j, "swarm/other/join/0", req(&program)).unwrap_err().contains("wrong key"));
        assert!(judge(&mut j, "swarm/k/join/3", req(&program)).unwrap_err().contains("out of range"));
        let old = JoinRequest { version: "0".into(), revision: "r".into() };
        assert!(judge(&mut j, "swarm/k/join/1", req(&old)).unwrap_err().contains("runs swarm 0"));
        assert_eq!(judge(&mut j, "swarm/k/join/1", req(&program)), Ok("toml".into()));
        assert!(judge(&mut j, "swarm/k/join/1", req(&program)).unwrap_err().contains("already joined"));
        assert!(judge(&mut j, "swarm/k/join/+2", req(&program)).unwrap_err().contains("not a number"));
        j.started = true;
        assert!(judge(&mut j, "swarm/k/join/2", req(&program)).unwrap_err().contains("already started"));
    }
}
