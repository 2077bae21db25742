//! iceoryx2 transport between the world process and the robot processes, and
//! the lockstep barrier that holds them on the same step.
//!
//! Services of one run (all under the run's own prefix and root, so runs and
//! tests never see each other):
//!
//! | service | pattern | publishers -> subscribers |
//! |---|---|---|
//! | `swarm/input/<id>` | pub-sub [`RobotInput`] | world -> robot `id` |
//! | `swarm/measurement` | pub-sub [`Readings`] | every robot -> world |
//! | `swarm/measurements` | pub-sub `[Readings]` with a [`MeasurementSet`] header | world -> every robot: the step's broadcasts, one zero-copy sample |
//! | `swarm/control` | pub-sub [`Control`] | every robot -> world |
//! | `swarm/plan` | pub-sub [`Plan`] | every robot -> the peers that plan jointly |
//! | `swarm/wake/robots`, `swarm/wake/world` | event | "something was published for you" |
//!
//! A broadcast goes through the world, as over Zenoh: the world forwards the
//! step's measurements once every live robot's has arrived. Each robot then
//! receives one sample from one connection instead of N from N (iceoryx2's
//! subscriber scans its connections on every receive, so N robots reading N
//! publishers each cost O(N^3) per step), and the run has O(N) connections
//! to set up instead of O(N^2).
//!
//! The world holds the lockstep: [`LockstepBarrier`] waits until every
//! expected robot's message for the current step has arrived (the hellos at
//! start-up, the controls of each step), and a robot waits for the step's set.
//! No wait spins: each blocks on the wake-up event with a timeout and re-polls
//! the subscriber after every wake-up (a notification sent before the listener
//! existed is lost, so the subscriber is the source of truth). A robot that
//! does not arrive within the timeout makes the barrier fail, naming it.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use swarm_common::messages::{Control, MeasurementSet, Plan, Readings, RobotInput, StepInput};

mod lockstep;
mod runs;

pub use lockstep::LockstepBarrier;
use lockstep::{POLL_CAP, Processes};
pub use runs::{RunId, remove_stale_runs};

/// Transport failures.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {what}: {detail}")]
    Iceoryx {
        /// What was attempted.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A robot heard nothing from the world in time.
    #[error("agent-{robot}: no input from the world for step {step} within {timeout_ms} ms")]
    NoInput {
        /// The waiting robot.
        robot: u32,
        /// The step it waited for.
        step: u64,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// A robot did not get the step's measurement set from the world in time.
    #[error(
        "agent-{robot}: the world forwarded no measurements of step {step} within {timeout_ms} ms (the timeout is runtime.barrier_timeout_ms: raise it if steps are this slow)"
    )]
    NoMeasurements {
        /// The waiting robot.
        robot: u32,
        /// The step it waited for.
        step: u64,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// The process was asked to stop (SIGINT/SIGTERM).
    #[error("interrupted at step {0}")]
    Interrupted(u64),
    /// A participant did not arrive at the barrier in time.
    #[error("barrier timed out after {timeout_ms} ms at step {step} ({phase}): no message from {} (the timeout is runtime.barrier_timeout_ms: raise it if steps are this slow)", missing_names(.missing))]
    Timeout {
        /// Step the barrier was held at.
        step: u64,
        /// Which synchronisation point.
        phase: &'static str,
        /// Participants that did not arrive (robot ids).
        missing: Vec<u32>,
        /// The timeout, ms.
        timeout_ms: u64,
    },
    /// Robots whose process ended while the world waited for them.
    #[error("{}: {}", missing_names(.0), crate::link::ENDED)]
    Ended(Vec<u32>),
}

fn missing_names(ids: &[u32]) -> String {
    ids.iter().map(|i| format!("agent-{i}")).collect::<Vec<_>>().join(", ")
}

fn ice<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> IpcError {
    let what = what.into();
    move |e| IpcError::Iceoryx { what, detail: format!("{e:?}") }
}

type Svc = ipc::Service;

/// Capacities of one run's services, from its robot count: a 4-robot run
/// does not pay for the largest swarm.
#[derive(Debug, Clone, Copy)]
struct Capacity {
    robots: usize,
}

impl Capacity {
    /// Every robot and the world.
    fn nodes(self) -> usize {
        self.robots + 1
    }
    /// (publishers, subscribers, buffer) of `swarm/input/<id>`: a step, the
    /// peers lost at it and the end of the episode may queue up.
    fn input(self) -> (usize, usize, usize) {
        (1, 1, self.robots + 8)
    }
    /// `swarm/control`: the hellos before the first input, then one per step.
    fn control(self) -> (usize, usize, usize) {
        (self.robots, 1, 8)
    }
    /// `swarm/measurement`: every robot to the world, one per step.
    fn measurement(self) -> (usize, usize, usize) {
        (self.robots, 1, 4)
    }
    /// `swarm/measurements`: the world to every robot, one set per step (a
    /// robot reads step t's before the world can send step t + 1's).
    fn measurement_sets(self) -> (usize, usize, usize) {
        (1, self.robots, 4)
    }
    /// `swarm/plan`: read by the peers one step later.
    fn plan(self) -> (usize, usize, usize) {
        (self.robots, self.robots, 4)
    }
}

/// Opens (or creates) service `name` with `open`. Creation can race between
/// processes, so a failure is retried a few times.
fn open_service<F, E: std::fmt::Debug>(
    node: &Node<Svc>,
    name: &str,
    open: impl Fn(iceoryx2::service::builder::Builder<Svc>) -> Result<F, E>,
) -> Result<F, IpcError> {
    let sname = ServiceName::new(name).map_err(ice(format!("service name {name}")))?;
    let mut last = None;
    for _ in 0..50 {
        match open(node.service_builder(&sname)) {
            Ok(f) => return Ok(f),
            Err(e) => last = Some(format!("{e:?}")),
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Err(IpcError::Iceoryx { what: format!("open service {name}"), detail: last.unwrap_or_default() })
}

/// A pub-sub builder with the run's capacities. `buffer`: samples a subscriber
/// holds per publisher (each connection carries about one message per step, so
/// a few suffice at any swarm size). (iceoryx2 opens sized and slice payloads
/// through separate impls, so each caller opens its own.)
fn with_capacities<T: std::fmt::Debug + IceoryxSend + ?Sized, H: std::fmt::Debug + ZeroCopySend>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<T, H, Svc>,
    cap: Capacity,
    (publishers, subscribers, buffer): (usize, usize, usize),
) -> iceoryx2::service::builder::publish_subscribe::Builder<T, H, Svc> {
    b.max_publishers(publishers)
        .max_subscribers(subscribers)
        .max_nodes(cap.nodes())
        .subscriber_max_buffer_size(buffer)
        .history_size(0)
}

/// Opens (or creates) a pub-sub service with the run's capacities.
fn pubsub<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
    node: &Node<Svc>,
    name: &str,
    cap: Capacity,
    sizes: (usize, usize, usize),
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, T, ()>, IpcError> {
    open_service(node, name, |b| with_capacities(b.publish_subscribe::<T>(), cap, sizes).open_or_create())
}

/// The service of the steps' measurement sets (`swarm/measurements`): slices of
/// at most one measurement per robot.
type SetService = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [Readings], MeasurementSet>;

fn measurement_sets(node: &Node<Svc>, cap: Capacity) -> Result<SetService, IpcError> {
    open_service(node, "swarm/measurements", |b| {
        with_capacities(
            b.publish_subscribe::<[Readings]>().user_header::<MeasurementSet>(),
            cap,
            cap.measurement_sets(),
        )
        .open_or_create()
    })
}

fn event(
    node: &Node<Svc>,
    name: &str,
    cap: Capacity,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, IpcError> {
    open_service(node, name, |b| {
        b.event().max_notifiers(cap.nodes()).max_listeners(cap.nodes()).max_nodes(cap.nodes()).open_or_create()
    })
}

/// The world process's ports.
pub struct WorldPorts {
    _node: Node<Svc>,
    inputs: Vec<Publisher<Svc, RobotInput, ()>>,
    controls: Subscriber<Svc, Control, ()>,
    /// The robots' broadcasts, forwarded to every robot once all are out;
    /// in a stall they tell who went silent.
    measurements: Subscriber<Svc, Readings, ()>,
    /// Forwards each step's broadcasts to every robot.
    sets: Publisher<Svc, [Readings], MeasurementSet>,
    /// The step whose broadcasts are being collected.
    collecting: u64,
    /// Its broadcasts so far, by sender (live robots, and those dropped at it).
    received: BTreeMap<u32, Readings>,
    /// Broadcasts of later steps, read while collecting an earlier one.
    early: Vec<Readings>,
    /// The last step whose set was forwarded.
    forwarded: Option<u64>,
    wake_robots: Notifier<Svc>,
    listener: Listener<Svc>,
    barrier: LockstepBarrier,
    robots: Vec<u32>,
    pending: Vec<Control>,
    processes: Processes,
}

/// One robot process's ports.
pub struct RobotPorts {
    _node: Node<Svc>,
    id: u32,
    input: Subscriber<Svc, RobotInput, ()>,
    meas_pub: Publisher<Svc, Readings, ()>,
    /// The steps' measurement sets, forwarded by the world.
    sets: Subscriber<Svc, [Readings], MeasurementSet>,
    control: Publisher<Svc, Control, ()>,
    plan: Publisher<Svc, Plan, ()>,
    /// The peers' plans, for a robot that plans jointly (no connections otherwise).
    plans: Option<Subscriber<Svc, Plan, ()>>,
    wake_world: Notifier<Svc>,
    listener: Listener<Svc>,
    barrier: LockstepBarrier,
    peers: Vec<u32>,
    /// The step whose input this robot waits for next.
    next_step: u64,
    /// Whether an input has arrived (until then the robot says hello).
    greeted: bool,
    /// World messages read while gathering measurements, for `next_input`.
    early: std::collections::VecDeque<RobotInput>,
}

fn node(config: &Config, name: &str) -> Result<Node<Svc>, IpcError> {
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(ice("node name"))?)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(ice("create node"))
}

impl WorldPorts {
    /// Opens the world's side for `robots` robots.
    pub fn open(run: &RunId, robots: usize, barrier: LockstepBarrier) -> Result<Self, IpcError> {
        let config = run.config()?;
        let node = node(&config, "world")?;
        let cap = Capacity { robots };
        let n = robots;
        let mut inputs = Vec::new();
        for i in 0..n {
            let f = pubsub::<RobotInput>(&node, &format!("swarm/input/{i}"), cap, cap.input())?;
            inputs.push(f.publisher_builder().create().map_err(ice("input publisher"))?);
        }
        let controls = pubsub::<Control>(&node, "swarm/control", cap, cap.control())?
            .subscriber_builder()
            .create()
            .map_err(ice("control subscriber"))?;
        let measurements = pubsub::<Readings>(&node, "swarm/measurement", cap, cap.measurement())?
            .subscriber_builder()
            .create()
            .map_err(ice("measurement subscriber"))?;
        let sets = measurement_sets(&node, cap)?
            .publisher_builder()
            .initial_max_slice_len(n)
            .create()
            .map_err(ice("measurement set publisher"))?;
        let wake_robots =
            event(&node, "swarm/wake/robots", cap)?.notifier_builder().create().map_err(ice("notifier"))?;
        let listener = event(&node, "swarm/wake/world", cap)?.listener_builder().create().map_err(ice("listener"))?;
        Ok(WorldPorts {
            _node: node,
            inputs,
            controls,
            measurements,
            sets,
            collecting: 0,
            received: BTreeMap::new(),
            early: Vec::new(),
            forwarded: None,
            wake_robots,
            listener,
            barrier,
            robots: (0..n as u32).collect(),
            pending: Vec::new(),
            processes: Processes::default(),
        })
    }

    /// Start-up barrier: waits for every robot's hello, so no step-0 message is lost.
    pub fn wait_for_robots(&mut self) -> Result<(), IpcError> {
        let hello = swarm_common::messages::HELLO_STEP;
        let mut pending = Vec::new();
        let barrier = self.barrier.clone();
        let hellos = barrier.gather(
            &self.controls,
            &self.listener,
            &self.robots,
            hello,
            "start-up",
            |c| (c.step, c.robot),
            &mut pending,
            &mut |_| Vec::new(),
        )?;
        for h in hellos {
            self.processes.note(h.robot, h.iterations);
        }
        Ok(())
    }

    /// Sends each robot its input and wakes the robots.
    pub fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), IpcError> {
        for i in inputs {
            let p = self.inputs.get(i.robot as usize).ok_or_else(|| IpcError::Iceoryx {
                what: "send input".into(),
                detail: format!("no robot {}", i.robot),
            })?;
            p.send_copy(RobotInput::Step(*i)).map_err(ice("send input"))?;
        }
        self.wake_robots.notify().map_err(ice("notify robots"))?;
        Ok(())
    }

    /// Tells every robot the episode ended at `step`.
    pub fn end_episode(&mut self, step: u64) -> Result<(), IpcError> {
        for p in &self.inputs {
            p.send_copy(RobotInput::EndOfEpisode { step }).map_err(ice("send end of episode"))?;
        }
        self.wake_robots.notify().map_err(ice("notify robots"))?;
        Ok(())
    }

    /// Reads the robots' broadcasts: keeps the live robots' broadcasts of the
    /// step being collected (and of later ones).
    fn note_broadcasts(&mut self) -> Result<(), IpcError> {
        while let Some(sample) = self.measurements.receive().map_err(ice("receive measurement"))? {
            let m = *sample.payload();
            if !self.robots.contains(&m.sender) {
                continue;
            }
            if m.step == self.collecting {
                self.received.insert(m.sender, m);
            } else if m.step > self.collecting {
                self.early.push(m);
            }
        }
        Ok(())
    }

    /// Starts collecting the broadcasts of `step` (a no-op if it already has).
    fn collect(&mut self, step: u64) {
        if step != self.collecting {
            self.collecting = step;
            self.received.clear();
            for m in std::mem::take(&mut self.early) {
                if m.step == step {
                    self.received.insert(m.sender, m);
                } else if m.step > step {
                    self.early.push(m);
                }
            }
        }
    }

    /// Waits until every live robot has broadcast its measurement of `step`,
    /// then forwards them to every robot, ordered by sender, as one sample,
    /// and wakes the robots. Returns false at `deadline` (a robot is silent).
    fn forward_measurements(&mut self, step: u64, deadline: Instant) -> Result<bool, IpcError> {
        self.collect(step);
        loop {
            self.note_broadcasts()?;
            if self.forwarded == Some(step) {
                return Ok(true);
            }
            if self.robots.iter().all(|r| self.received.contains_key(r)) {
                let set: Vec<Readings> = self.received.values().copied().collect();
                let mut sample = self.sets.loan_slice_uninit(set.len()).map_err(ice("loan measurement set"))?;
                *sample.user_header_mut() = MeasurementSet { step };
                sample.write_from_fn(|i| set[i]).send().map_err(ice("send measurement set"))?;
                self.forwarded = Some(step);
                self.wake_robots.notify().map_err(ice("notify robots"))?;
                return Ok(true);
            }
            if self.barrier.aborted() {
                return Err(IpcError::Interrupted(step));
            }
            let silent: Vec<u32> = self.robots.iter().copied().filter(|r| !self.received.contains_key(r)).collect();
            let ended = self.processes.ended(&silent);
            if !ended.is_empty() {
                // Read once more: one that broadcast and then ended is the control barrier's to judge.
                self.note_broadcasts()?;
                let ended: Vec<u32> = ended.into_iter().filter(|r| !self.received.contains_key(r)).collect();
                if !ended.is_empty() {
                    return Err(IpcError::Ended(ended));
                }
                continue;
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(false);
            }
            self.listener.timed_wait(|_| {}, (deadline - now).min(POLL_CAP)).map_err(ice("wait"))?;
        }
    }

    /// Barrier: every live robot's control for `step`, ordered by robot id,
    /// or the stall (a timeout) that stopped it. First forwards the step's
    /// measurements once all are out; the barrier timeout covers both.
    pub fn gather_controls(&mut self, step: u64) -> Result<crate::link::Gathered, IpcError> {
        use crate::link::{Gathered, Stall};
        let deadline = Instant::now() + self.barrier.timeout;
        let r = match self.forward_measurements(step, deadline) {
            Ok(_) => {
                let remaining = deadline.saturating_duration_since(Instant::now());
                let barrier = LockstepBarrier { timeout: remaining, ..self.barrier.clone() };
                let processes = &mut self.processes;
                barrier.gather(
                    &self.controls,
                    &self.listener,
                    &self.robots,
                    step,
                    "controls",
                    |c| (c.step, c.robot),
                    &mut self.pending,
                    &mut |missing| processes.ended(missing),
                )
            }
            Err(e) => Err(e),
        };
        match r {
            Ok(c) => Ok(Gathered::All(c)),
            Err(IpcError::Ended(gone)) => {
                let forwarded = self.forwarded == Some(step);
                let silent = gone.iter().copied().filter(|r| !forwarded && !self.received.contains_key(r)).collect();
                Ok(Gathered::Stalled(Stall {
                    step,
                    missing: gone.clone(),
                    silent,
                    gone,
                    why: crate::link::ENDED.to_string(),
                }))
            }
            Err(IpcError::Timeout { missing, .. }) => {
                // Judged on what had come when forwarding gave up: a broadcast that comes later
                // is no longer used once its sender is dropped, so every mode blames the same robots.
                let timeout_ms = self.barrier.timeout.as_millis();
                let forwarded = self.forwarded == Some(step);
                let silent = missing.iter().copied().filter(|r| !forwarded && !self.received.contains_key(r)).collect();
                Ok(Gathered::Stalled(Stall {
                    step,
                    missing,
                    silent,
                    gone: Vec::new(),
                    why: format!(
                        "no control within the barrier timeout of {timeout_ms} ms (runtime.barrier_timeout_ms: raise it if steps are this slow)"
                    ),
                }))
            }
            Err(e) => Err(e),
        }
    }

    /// Drops `robots` at `step` and tells every other robot.
    pub fn drop_robots(&mut self, step: u64, robots: &[u32]) -> Result<(), IpcError> {
        self.robots.retain(|r| !robots.contains(r));
        for &to in &self.robots {
            for &robot in robots {
                self.inputs[to as usize]
                    .send_copy(RobotInput::PeerLost { step, robot })
                    .map_err(ice("send peer lost"))?;
            }
        }
        self.wake_robots.notify().map_err(ice("notify robots"))?;
        Ok(())
    }
}

impl RobotPorts {
    /// Opens robot `id`'s side in a run of `robots` robots; `peer_plans`: it
    /// reads its peers' plans ([`RobotPorts::peer_plans`]).
    pub fn open(
        run: &RunId,
        id: u32,
        robots: usize,
        peer_plans: bool,
        barrier: LockstepBarrier,
    ) -> Result<Self, IpcError> {
        let config = run.config()?;
        let node = node(&config, &format!("agent-{id}"))?;
        let cap = Capacity { robots };
        let input = pubsub::<RobotInput>(&node, &format!("swarm/input/{id}"), cap, cap.input())?
            .subscriber_builder()
            .create()
            .map_err(ice("input subscriber"))?;
        let meas_pub = pubsub::<Readings>(&node, "swarm/measurement", cap, cap.measurement())?
            .publisher_builder()
            .create()
            .map_err(ice("measurement publisher"))?;
        let sets =
            measurement_sets(&node, cap)?.subscriber_builder().create().map_err(ice("measurement set subscriber"))?;
        let control = pubsub::<Control>(&node, "swarm/control", cap, cap.control())?
            .publisher_builder()
            .create()
            .map_err(ice("control publisher"))?;
        let plan_service = pubsub::<Plan>(&node, "swarm/plan", cap, cap.plan())?;
        let plans = match peer_plans {
            true => Some(plan_service.subscriber_builder().create().map_err(ice("plan subscriber"))?),
            false => None,
        };
        let plan = plan_service.publisher_builder().create().map_err(ice("plan publisher"))?;
        let robots_ev = event(&node, "swarm/wake/robots", cap)?;
        let listener = robots_ev.listener_builder().create().map_err(ice("listener"))?;
        let wake_world = event(&node, "swarm/wake/world", cap)?.notifier_builder().create().map_err(ice("notifier"))?;
        Ok(RobotPorts {
            _node: node,
            id,
            input,
            meas_pub,
            sets,
            control,
            plan,
            plans,
            wake_world,
            listener,
            barrier,
            peers: (0..robots as u32).filter(|&i| i != id).collect(),
            next_step: 0,
            greeted: false,
            early: std::collections::VecDeque::new(),
        })
    }

    /// Waits for the world's next message, saying hello to the world until
    /// the first one arrives (so the world knows this robot can receive).
    pub fn next_input(&mut self) -> Result<RobotInput, IpcError> {
        let deadline = Instant::now() + self.barrier.timeout;
        let hello = Control {
            step: swarm_common::messages::HELLO_STEP,
            robot: self.id,
            iterations: std::process::id(),
            ..Control::default()
        };
        let mut last_hello: Option<Instant> = None;
        loop {
            if !self.greeted && last_hello.is_none_or(|t| t.elapsed() >= Duration::from_millis(100)) {
                self.control.send_copy(hello).map_err(ice("send hello"))?;
                self.wake_world.notify().map_err(ice("notify world"))?;
                last_hello = Some(Instant::now());
            }
            let next = match self.early.pop_front() {
                Some(i) => Some(i),
                None => self.input.receive().map_err(ice("receive input"))?.map(|s| *s.payload()),
            };
            if let Some(input) = next {
                self.greeted = true;
                if let RobotInput::PeerLost { robot, .. } = input {
                    self.peers.retain(|&p| p != robot);
                    continue;
                }
                if let RobotInput::Step(i) = &input {
                    self.next_step = i.step + 1;
                }
                return Ok(input);
            }
            if self.barrier.aborted() {
                return Err(IpcError::Interrupted(self.next_step));
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(IpcError::NoInput {
                    robot: self.id,
                    step: self.next_step,
                    timeout_ms: self.barrier.timeout.as_millis() as u64,
                });
            }
            self.listener.timed_wait(|_| {}, (deadline - now).min(POLL_CAP)).map_err(ice("wait"))?;
        }
    }

    /// This robot's id.
    pub fn id(&self) -> u32 {
        self.id
    }

    /// Broadcasts this robot's measurement to every robot, through the
    /// world, which forwards the step's set once every live robot's is out
    /// ([`WorldPorts::gather_controls`]): a step costs O(N) wake-ups, not one
    /// per robot per broadcast.
    pub fn broadcast(&mut self, m: Readings) -> Result<(), IpcError> {
        self.meas_pub.send_copy(m).map_err(ice("send measurement"))?;
        self.wake_world.notify().map_err(ice("notify world"))?;
        Ok(())
    }

    /// Barrier: every peer's measurement of `step`, ordered by sender, as
    /// the world forwards them: those of every live peer, and of a peer the
    /// world drops at this step if it came (it was broadcast before the peer
    /// was lost, as in one process).
    pub fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, IpcError> {
        // Alone (from the start, or every peer lost before this step): nothing to wait for.
        if self.peers.is_empty() {
            return Ok(Vec::new());
        }
        let deadline = Instant::now() + self.barrier.timeout;
        loop {
            // Peers the world dropped, and any world message for next_input.
            while let Some(s) = self.input.receive().map_err(ice("receive input"))? {
                match *s.payload() {
                    RobotInput::PeerLost { robot, .. } => self.peers.retain(|&p| p != robot),
                    other => self.early.push_back(other),
                }
            }
            // An end of the episode here means the world failed: this robot keeps waiting (the
            // launcher stops it), so the run's error is the world's, naming the robot to blame.
            while let Some(sample) = self.sets.receive().map_err(ice("receive measurement set"))? {
                // Older sets are stale; a newer one cannot come before this robot's control.
                if sample.user_header().step == step {
                    return Ok(sample.payload().iter().filter(|m| m.sender != self.id).copied().collect());
                }
            }
            if self.barrier.aborted() {
                return Err(IpcError::Interrupted(step));
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(IpcError::NoMeasurements {
                    robot: self.id,
                    step,
                    timeout_ms: self.barrier.timeout.as_millis() as u64,
                });
            }
            self.listener.timed_wait(|_| {}, (deadline - now).min(POLL_CAP)).map_err(ice("wait"))?;
        }
    }

    /// Every peer's plan of `step` received so far (plans of a step are all
    /// published before the world releases the next step), ordered by robot.
    pub fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, IpcError> {
        let mut got: BTreeMap<u32, Plan> = BTreeMap::new();
        let Some(plans) = &self.plans else { return Ok(Vec::new()) };
        while let Some(sample) = plans.receive().map_err(ice("receive plan"))? {
            let p = *sample.payload();
            // A dropped peer's plans are ignored, however late they arrive.
            if p.step == step && p.robot != self.id && self.peers.contains(&p.robot) {
                got.insert(p.robot, p);
            }
        }
        Ok(got.into_values().collect())
    }

    /// Sends the control to the world and the plan to whoever listens.
    pub fn send_control(&mut self, c: Control, p: Plan) -> Result<(), IpcError> {
        self.plan.send_copy(p).map_err(ice("send plan"))?;
        self.control.send_copy(c).map_err(ice("send control"))?;
        self.wake_world.notify().map_err(ice("notify world"))?;
        Ok(())
    }
}

impl crate::link::WorldLink for WorldPorts {
    type Error = IpcError;
    fn wait_for_robots(&mut self) -> Result<(), IpcError> {
        WorldPorts::wait_for_robots(self)
    }
    fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), IpcError> {
        WorldPorts::send_inputs(self, inputs)
    }
    fn end_episode(&mut self, step: u64) -> Result<(), IpcError> {
        WorldPorts::end_episode(self, step)
    }
    fn gather_controls(&mut self, step: u64) -> Result<crate::link::Gathered, IpcError> {
        WorldPorts::gather_controls(self, step)
    }
    fn drop_robots(&mut self, step: u64, robots: &[u32]) -> Result<(), IpcError> {
        WorldPorts::drop_robots(self, step, robots)
    }
}

impl crate::link::RobotLink for RobotPorts {
    type Error = IpcError;
    fn next_input(&mut self) -> Result<RobotInput, IpcError> {
        RobotPorts::next_input(self)
    }
    fn broadcast(&mut self, m: Readings) -> Result<(), IpcError> {
        RobotPorts::broadcast(self, m)
    }
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, IpcError> {
        RobotPorts::gather_measurements(self, step)
    }
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), IpcError> {
        RobotPorts::send_control(self, c, p)
    }
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, IpcError> {
        RobotPorts::peer_plans(self, step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn barrier(ms: u64) -> LockstepBarrier {
        LockstepBarrier { timeout: Duration::from_millis(ms), abort: None }
    }

    /// Robots 0..n answer every input with a control, except robot `silent` at step `from` on.
    fn spawn_robots(run: &RunId, n: usize, silent: Option<(u32, u64)>) -> Vec<std::thread::JoinHandle<()>> {
        (0..n as u32)
            .map(|id| {
                let run = run.clone();
                std::thread::spawn(move || {
                    let mut p = RobotPorts::open(&run, id, n, false, barrier(1500)).unwrap();
                    while let Ok(RobotInput::Step(input)) = p.next_input() {
                        if silent.is_some_and(|(s, from)| s == id && input.step >= from) {
                            return;
                        }
                        p.broadcast(Readings { step: input.step, sender: id, ..Default::default() }).unwrap();
                        let peers = p.gather_measurements(input.step).unwrap();
                        if silent.is_none() {
                            assert_eq!(peers.len(), n - 1);
                        }
                        assert!(peers.windows(2).all(|w| w[0].sender < w[1].sender), "peers sorted by sender");
                        p.send_control(Control { step: input.step, robot: id, ..Default::default() }, Plan::default())
                            .unwrap();
                    }
                })
            })
            .collect()
    }

    fn inputs(n: usize, step: u64) -> Vec<StepInput> {
        (0..n as u32).map(|robot| StepInput { step, robot, ..Default::default() }).collect()
    }

    #[test]
    fn barrier_holds_everyone_on_the_same_step_in_robot_order() {
        let run = RunId::unique();
        let n = 3;
        let mut w = WorldPorts::open(&run, n, barrier(5000)).unwrap();
        let robots = spawn_robots(&run, n, None);
        w.wait_for_robots().unwrap();
        for step in 0..20 {
            w.send_inputs(&inputs(n, step)).unwrap();
            let c = w.gather_controls(step).unwrap().all().unwrap();
            assert_eq!(c.iter().map(|c| (c.step, c.robot)).collect::<Vec<_>>(), vec![(step, 0), (step, 1), (step, 2)]);
        }
        w.end_episode(20).unwrap();
        robots.into_iter().for_each(|r| r.join().unwrap());
        drop(w);
        run.remove_all();
        assert!(run.leftovers().is_empty(), "{:?}", run.leftovers());
    }

    #[test]
    fn a_missing_participant_fails_the_barrier_naming_it_and_the_step() {
        let run = RunId::unique();
        let n = 2;
        let mut w = WorldPorts::open(&run, n, barrier(300)).unwrap();
        let robots = spawn_robots(&run, n, Some((1, 2)));
        w.wait_for_robots().unwrap();
        for step in 0..2 {
            w.send_inputs(&inputs(n, step)).unwrap();
            w.gather_controls(step).unwrap().all().unwrap();
        }
        w.send_inputs(&inputs(n, 2)).unwrap();
        let started = Instant::now();
        let e = w.gather_controls(2).unwrap().all().unwrap_err().to_string();
        assert!(started.elapsed() >= Duration::from_millis(300));
        // Robot 1 never broadcasts, so the world forwards no set: robot 0 waits for it and
        // times out too, and the world sees neither control.
        assert!(e.contains("step 2") && e.contains("agent-1") && e.contains("runtime.barrier_timeout_ms"), "{e}");
        drop(w);
        robots.into_iter().for_each(|r| {
            let _ = r.join();
        });
        run.remove_all();
    }

    #[test]
    fn a_silent_robot_is_named_in_the_stall_and_once_dropped_no_longer_waited_for() {
        let run = RunId::unique();
        let n = 3;
        let mut w = WorldPorts::open(&run, n, barrier(400)).unwrap();
        let robots = spawn_robots(&run, n, Some((2, 3)));
        w.wait_for_robots().unwrap();
        for step in 0..3 {
            w.send_inputs(&inputs(n, step)).unwrap();
            w.gather_controls(step).unwrap().all().unwrap();
        }
        w.send_inputs(&inputs(n, 3)).unwrap();
        let crate::link::Gathered::Stalled(stall) = w.gather_controls(3).unwrap() else { panic!("no stall") };
        // Robots 0 and 1 wait for the set, which waits for robot 2's measurement; robot 2 never broadcast.
        assert_eq!((stall.missing.clone(), stall.silent.clone(), stall.lost()), (vec![0, 1, 2], vec![2], vec![2]));
        w.drop_robots(3, &[2]).unwrap();
        let c = w.gather_controls(3).unwrap().all().unwrap();
        assert_eq!(c.iter().map(|c| c.robot).collect::<Vec<_>>(), vec![0, 1]);
        for step in 4..8 {
            w.send_inputs(&inputs(2, step)).unwrap();
            assert_eq!(w.gather_controls(step).unwrap().all().unwrap().len(), 2);
        }
        w.end_episode(8).unwrap();
        robots.into_iter().for_each(|r| r.join().unwrap());
        drop(w);
        run.remove_all();
    }
}
