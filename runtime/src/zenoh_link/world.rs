//! The world's side over Zenoh ([`ZenohWorld`]): the router robots connect
//! to, the join queryable that judges each robot, and the lockstep.

use super::*;

/// The world's view of who joined (shared with Zenoh's callback threads).
#[derive(Debug)]
pub(super) struct Joins {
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
pub(super) enum WorldEvent {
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
pub(super) fn judge(j: &mut Joins, key: &str, payload: Vec<u8>) -> Result<String, String> {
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

#[cfg(test)]
mod tests {
    use super::*;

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
