//! A robot's side over Zenoh ([`ZenohRobot`]): it joins the world, holds
//! its liveliness token, and exchanges the step's messages.

use super::*;

/// An event a robot waits for.
pub(super) enum RobotEvent {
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
