//! A robot's side over Zenoh ([`ZenohRobot`]): it joins the world, holds
//! its liveliness token, and exchanges the step's messages.

use super::*;

/// An event a robot waits for.
pub(super) enum RobotEvent {
    /// Bytes on its `input/<id>` key.
    Input(Vec<u8>),
    /// Bytes on `meas/<id>` (a peer's reading).
    Readings(u32, Vec<u8>),
    /// Bytes on `plan/<id>` (a peer's plan).
    Plan(u32, Vec<u8>),
    /// The world's liveliness token went away: its process or host is gone.
    WorldGone,
}

/// Its messages sealed, one counter per key: readings and plans with the run's
/// secret (every robot of the run checks them), the rest with its own.
struct Seals {
    meas: Sealer,
    plan: Sealer,
    control: Sealer,
    report: Sealer,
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
    secret: Secret,
    seals: Seals,
    /// What the world's inputs are checked with.
    opener: Opener,
    /// The run's secret, and what each peer's readings and plans are checked with, by peer.
    run_secret: Secret,
    peer_openers: BTreeMap<(u32, bool), Opener>,
    rejections: Rejections,
    inputs: std::collections::VecDeque<RobotInput>,
    measurements: Vec<Readings>,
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
    /// The number of robots, the barrier timeout and whether this robot reads its
    /// peers' plans come from that scenario, through `terms_of`.
    pub fn join(
        endpoint: &Endpoint,
        id: u32,
        program: &JoinRequest,
        join_timeout: Duration,
        terms_of: impl FnOnce(&str) -> Result<(usize, Duration, bool), String>,
    ) -> Result<(Self, String), ZenohError> {
        let session = open_session("client", endpoint)?;
        let prefix = format!("swarm/{}", endpoint.key);
        let request = serde_json::to_vec(program).map_err(|e| ZenohError::Refused { id, why: e.to_string() })?;
        let (scenario, secret) = ask_to_join(&session, &prefix, &endpoint.locator, id, request, join_timeout)?;
        let (robots, timeout, wants_plans) = terms_of(&scenario).map_err(|why| ZenohError::Refused { id, why })?;
        let (tx, events) = channel();
        let mut subscribers = Vec::new();
        // Peers' plans only where they are read (joint planning): no one else checks them.
        let topics = [("input", 0u8), ("meas", 1), ("plan", 2)];
        for (topic, kind) in topics.into_iter().filter(|&(_, k)| k != 2 || wants_plans) {
            let t = tx.clone();
            let key = if kind == 0 { format!("{prefix}/input/{id}") } else { format!("{prefix}/{topic}/*") };
            let sub = session
                .declare_subscriber(key)
                .callback(move |s| {
                    let b = s.payload().to_bytes().to_vec();
                    let from = id_of(s.key_expr().as_str());
                    let _ = t.send(match (kind, from) {
                        (0, _) => RobotEvent::Input(b),
                        // Its own, heard back: not a peer's.
                        (_, Some(f)) if f == id => return,
                        (1, Some(f)) => RobotEvent::Readings(f, b),
                        (_, Some(f)) => RobotEvent::Plan(f, b),
                        (_, None) => return,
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
        // Hello, sealed with its secret: subscriptions and token are in place; the world may start.
        let mut control_seal = Sealer::new(secret.clone());
        let hello = Control { step: HELLO_STEP, robot: id, ..Control::default() };
        control
            .put(control_seal.seal(&format!("{prefix}/control/{id}"), hello.to_bytes()))
            .wait()
            .map_err(zerr("hello"))?;
        let run_secret = ask_for_run_secret(&session, &prefix, id, &secret, join_timeout)?;
        let sealer = |s: &Secret| Sealer::new(s.clone());
        let robot = ZenohRobot {
            prefix,
            id,
            events,
            _subscribers: subscribers,
            _token: token,
            meas,
            plan,
            control,
            seals: Seals {
                meas: sealer(&run_secret),
                plan: sealer(&run_secret),
                control: control_seal,
                report: sealer(&secret),
            },
            opener: Opener::new(secret.clone()),
            run_secret,
            peer_openers: BTreeMap::new(),
            secret,
            rejections: Rejections::default(),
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
        Ok((robot, scenario))
    }

    /// What this robot dropped (see [`Rejections`]), by key and reason.
    pub fn rejected(&self) -> BTreeMap<String, BTreeMap<String, u64>> {
        self.rejections.counts().clone()
    }

    fn put_control(&mut self, c: Control) -> zenoh::Result<()> {
        let bytes = self.seals.control.seal(&format!("{}/control/{}", self.prefix, self.id), c.to_bytes());
        self.control.put(bytes).wait()
    }

    /// Sends the end-of-episode report to the world and waits for its
    /// acknowledgement, sealed with this robot's secret (a stranger's "ok" is not one).
    pub fn report(&mut self, bytes: Vec<u8>, timeout: Duration) -> Result<(), ZenohError> {
        let key = format!("{}/report/{}", self.prefix, self.id);
        let sealed = self.seals.report.seal(&key, bytes);
        let counter = self.seals.report.last();
        let replies = self
            .session
            .get(&key)
            .payload(sealed)
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .wait()
            .map_err(zerr("report"))?;
        let ack = format!("{key}/ack");
        while let Ok(r) = replies.recv() {
            if let Ok(sample) = r.result()
                && self.secret.open(&ack, &sample.payload().to_bytes()).is_ok_and(|(c, m)| c == counter && m.is_empty())
            {
                return Ok(());
            }
        }
        Err(ZenohError::Timeout(format!("the world did not acknowledge the report within {} s", timeout.as_secs())))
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
                return Err(ZenohError::Timeout(format!("no {what} within {} ms", self.wait_for().as_millis())));
            }
            Err(RecvTimeoutError::Disconnected) => return Err(ZenohError::Gone("the Zenoh session closed".into())),
        };
        match e {
            RobotEvent::Input(b) => {
                let key = format!("{}/input/{}", self.prefix, self.id);
                let input =
                    self.opener.open(&key, &b).and_then(|m| RobotInput::from_bytes(m).ok_or(Rejected::Malformed));
                match input {
                    Ok(RobotInput::PeerLost { step, robot }) => {
                        self.peers.retain(|&p| p != robot);
                        self.lost.insert(robot, step);
                    }
                    Ok(i) => self.inputs.push_back(i),
                    Err(why) => self.rejections.note(&format!("input/{}", self.id), why),
                }
            }
            RobotEvent::Readings(from, b) => {
                match self.open_peer("meas", from, &b).and_then(|m| Readings::from_bytes(&m).ok_or(Rejected::Malformed))
                {
                    Ok(m) if m.sender == from => self.measurements.push(m),
                    Ok(_) => self.rejections.note(&format!("meas/{from}"), Rejected::Malformed),
                    Err(why) => self.rejections.note(&format!("meas/{from}"), why),
                }
            }
            RobotEvent::Plan(from, b) => {
                match self.open_peer("plan", from, &b).and_then(|p| Plan::from_bytes(&p).ok_or(Rejected::Malformed)) {
                    Ok(p) if p.robot == from => self.plans.push(p),
                    Ok(_) => self.rejections.note(&format!("plan/{from}"), Rejected::Malformed),
                    Err(why) => self.rejections.note(&format!("plan/{from}"), why),
                }
            }
            RobotEvent::WorldGone => {
                return Err(ZenohError::Gone("the world's process or host went away".into()));
            }
        }
        Ok(())
    }

    /// A peer's reading or plan on `topic/from`, if a robot of the run sealed it and it is new there.
    fn open_peer(&mut self, topic: &str, from: u32, bytes: &[u8]) -> Result<Vec<u8>, Rejected> {
        let key = format!("{}/{topic}/{from}", self.prefix);
        let secret = &self.run_secret;
        let o = self.peer_openers.entry((from, topic == "plan")).or_insert_with(|| Opener::new(secret.clone()));
        o.open(&key, bytes).map(<[u8]>::to_vec)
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
                "the world ended the episode at step {at} while it waited for the {what} of step {step}"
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

    fn broadcast(&mut self, m: Readings) -> Result<(), ZenohError> {
        let bytes = self.seals.meas.seal(&format!("{}/meas/{}", self.prefix, self.id), m.to_bytes());
        self.meas.put(bytes).wait().map_err(zerr("broadcast"))
    }

    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, ZenohError> {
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
        let sent = |m: &Readings| m.sender != self.id && self.lost.get(&m.sender).is_none_or(|&at| step <= at);
        let mut got: Vec<Readings> = self.measurements.iter().filter(|m| m.step == step && sent(m)).copied().collect();
        got.sort_by_key(|m| m.sender);
        got.dedup_by_key(|m| m.sender);
        self.measurements.retain(|m| m.step > step);
        Ok(got)
    }

    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), ZenohError> {
        let plan = self.seals.plan.seal(&format!("{}/plan/{}", self.prefix, self.id), p.to_bytes());
        self.plan.put(plan).wait().map_err(zerr("send plan"))?;
        self.put_control(c).map_err(zerr("send control"))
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

/// Asks the world at `locator` to let robot `id` join: the scenario and this
/// robot's secret. Every answer is heard (a stranger may answer too: more than
/// one welcome is refused, since which one is the world cannot be told); a
/// query no one answered yet, or an id held by a joiner that has not said
/// hello, is asked again a second later, until `join_timeout`.
fn ask_to_join(
    session: &Session,
    prefix: &str,
    locator: &str,
    id: u32,
    request: Vec<u8>,
    join_timeout: Duration,
) -> Result<(String, Secret), ZenohError> {
    let deadline = Instant::now() + join_timeout;
    let mut last_refusal = None;
    loop {
        let asked = Instant::now();
        let replies = session
            .get(format!("{prefix}/join/{id}"))
            .payload(request.clone())
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(Duration::from_secs(5))
            .wait()
            .map_err(zerr("join query"))?;
        let (mut welcomes, mut refusals) = (Vec::new(), Vec::new());
        while let Ok(reply) = replies.recv() {
            match reply.into_result() {
                Ok(sample) => welcomes.push(sample.payload().to_bytes().to_vec()),
                Err(e) => {
                    let bytes = e.payload().to_bytes();
                    refusals.push(serde_json::from_slice::<JoinRefusal>(&bytes).unwrap_or_else(|_| JoinRefusal {
                        why: String::from_utf8_lossy(&bytes).into_owned(),
                        retry: false,
                    }));
                }
            }
        }
        welcomes.dedup();
        match welcomes.as_slice() {
            [one] => {
                let reply: JoinReply = serde_json::from_slice(one).map_err(|e| ZenohError::Refused {
                    id,
                    why: format!("the world's welcome is not understood: {e}"),
                })?;
                let secret = Secret::from_hex(&reply.secret)
                    .ok_or_else(|| ZenohError::Refused { id, why: "the world's welcome has no secret".into() })?;
                return Ok((reply.scenario, secret));
            }
            [_, _, ..] => {
                return Err(ZenohError::Refused {
                    id,
                    why: format!(
                        "{} processes answered the join on {prefix}/join/{id}: another process answers for this run's key (start the run with --auth)",
                        welcomes.len()
                    ),
                });
            }
            [] => {}
        }
        if let Some(r) = refusals.iter().find(|r| !r.retry) {
            return Err(ZenohError::Refused { id, why: r.why.clone() });
        }
        if Instant::now() >= deadline {
            return Err(match last_refusal.or(refusals.pop()) {
                Some(r) => ZenohError::Refused { id, why: r.why },
                None => ZenohError::Timeout(format!(
                    "no world answered at {locator} within {} s (is it running, and listening there?)",
                    join_timeout.as_secs()
                )),
            });
        }
        if let Some(r) = refusals.pop() {
            tracing::info!("robot {id}: {}", r.why);
            last_refusal = Some(r);
        }
        std::thread::sleep(Duration::from_secs(1).saturating_sub(asked.elapsed()));
    }
}

/// Asks the world, once this robot's hello is out, for the run's secret, which
/// every robot of the run seals its readings and plans with. The request is
/// sealed with this robot's own secret, and so is the answer: a stranger can
/// neither ask for it nor hand out another. Asked again a few times should the
/// world not yet have seen the hello.
fn ask_for_run_secret(
    session: &Session,
    prefix: &str,
    id: u32,
    secret: &Secret,
    join_timeout: Duration,
) -> Result<Secret, ZenohError> {
    let key = format!("{prefix}/group/{id}");
    let mut seal = Sealer::new(secret.clone());
    for _ in 0..5 {
        let replies = session
            .get(&key)
            .payload(seal.seal(&key, Vec::new()))
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(join_timeout)
            .wait()
            .map_err(zerr("asking for the run's secret"))?;
        let counter = seal.last();
        while let Ok(r) = replies.recv() {
            if let Ok(sample) = r.result()
                && let Ok((c, hex)) = secret.open(&format!("{key}/reply"), &sample.payload().to_bytes())
                && c == counter
                && let Some(run) = std::str::from_utf8(hex).ok().and_then(Secret::from_hex)
            {
                return Ok(run);
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Err(ZenohError::Refused { id, why: "the world did not hand out the run's secret after its hello".into() })
}
