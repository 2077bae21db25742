//! The world's side over Zenoh ([`ZenohWorld`]): the router robots connect
//! to, the join queryable that judges each robot, and the lockstep.

use super::*;

/// How long a robot id's slot is held for a joiner that has not yet said
/// hello (sealed with the secret its join reply gave it). A join query alone
/// proves nothing: without a hello in this time the slot is released.
pub const JOIN_GRACE: Duration = Duration::from_secs(5);

/// The world's view of who joined (shared with Zenoh's callback threads).
#[derive(Debug)]
pub(super) struct Joins {
    key: String,
    robots: usize,
    program: JoinRequest,
    scenario: String,
    slots: Vec<Slot>,
    /// Refusals and released slots, for the run's notes.
    refused: Vec<String>,
    /// Set when every robot said hello: later joins are refused.
    started: bool,
    grace: Duration,
    /// The ids a robot outside this program may take (any program that speaks [`PROTOCOL`]).
    external: Vec<bool>,
}

/// A robot id's place in the run.
#[derive(Debug, Clone)]
pub(super) enum Slot {
    /// No one joined as this id.
    Free,
    /// A join was answered at `since` with `secret`; no hello yet.
    Held { since: Instant, secret: Secret },
    /// The joiner said hello with its secret.
    Confirmed { secret: Secret },
}

impl Slot {
    fn secret(&self) -> Option<&Secret> {
        match self {
            Slot::Free => None,
            Slot::Held { secret, .. } | Slot::Confirmed { secret } => Some(secret),
        }
    }
}

/// An event the world waits for.
pub(super) enum WorldEvent {
    Control(u32, Vec<u8>),
    Broadcast(u32, Vec<u8>),
    Alive(u32, bool),
    Report(u32, zenoh::query::Query),
    /// A robot that said hello asks for the run's secret.
    Group(u32, zenoh::query::Query),
    /// Bytes on an external robot's `plan/<id>` (kept for the replay page).
    Plan(u32, Vec<u8>),
}

/// The world's ports: a Zenoh router session.
pub struct ZenohWorld {
    session: Session,
    prefix: String,
    inputs: Vec<zenoh::pubsub::Publisher<'static>>,
    events: Receiver<WorldEvent>,
    /// What the world's subscribers and queryables send their events to (for ones declared later).
    tx: Sender<WorldEvent>,
    _control: zenoh::pubsub::Subscriber<()>,
    _measurements: zenoh::pubsub::Subscriber<()>,
    _group: zenoh::query::Queryable<()>,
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
    /// What each robot's messages are checked with, by key; what its inputs are sealed with.
    openers: BTreeMap<String, Opener>,
    /// What the robots seal their readings and plans with, handed to each robot that said hello.
    run_secret: Secret,
    sealers: Vec<Option<Sealer>>,
    rejections: Rejections,
    /// How long a step may take (the barrier timeout).
    timeout: Duration,
    /// How long robots may take to join.
    join_timeout: Duration,
    /// The robots served as external ones, by id ([`ZenohWorld::serve_externally`]).
    external: BTreeMap<u32, External>,
    /// Readings heard, by (step, sender), while an external robot's delivery may need them.
    heard: BTreeMap<(u64, u32), Readings>,
    /// The step each robot was dropped from the swarm at.
    lost_at: BTreeMap<u32, u64>,
    /// When each robot's input of its current step was published (timing only).
    sent_at: Vec<Option<(u64, Instant)>>,
    /// Per robot, input to reading of each step, us (timing only, never a decision).
    turnaround: Vec<Vec<f64>>,
}

/// What the world does for an external robot that this program's robots do
/// themselves: its incoming links' faults, and the delivery of what they let through.
struct External {
    link: swarm_common::comm::FaultyLink<()>,
    /// Its plans, when the scenario records them (`output.replay`), and their subscriber.
    plans: Option<(Vec<Plan>, zenoh::pubsub::Subscriber<()>)>,
    publisher: zenoh::pubsub::Publisher<'static>,
    sealer: Option<Sealer>,
    /// The step whose readings it is owed, and where it was then (m).
    owed: Option<(u64, [f64; 2])>,
}

impl ZenohWorld {
    /// Serves robots `ids` as external ones: any program that speaks [`PROTOCOL`]
    /// may join as one, and the world applies its incoming links' faults (`comm`,
    /// from the run's `seed`, exactly as a robot of this program would) and sends
    /// it what they deliver on `peers/<id>` ([`crate::wire::Delivery`]). With
    /// `record_plans` (`output.replay`) it keeps their plans, which they do not report.
    /// Call before robots join.
    pub fn serve_externally(
        &mut self,
        ids: &[u32],
        comm: &swarm_common::comm::Comm,
        seed: u64,
        record_plans: bool,
    ) -> Result<(), ZenohError> {
        let robots = self.alive.len();
        for &id in ids {
            let publisher = self
                .session
                .declare_publisher(format!("{}/peers/{id}", self.prefix))
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(zerr("peers publisher"))?;
            let link = swarm_common::comm::FaultyLink::new((), comm, seed, id, robots);
            // An external robot keeps no record of its plans: the world does, for the replay page.
            let plans = match record_plans {
                true => Some((
                    Vec::new(),
                    forward_by_id(&self.session, format!("{}/plan/{id}", self.prefix), &self.tx, WorldEvent::Plan)?,
                )),
                false => None,
            };
            self.external.insert(id, External { link, plans, publisher, sealer: None, owed: None });
            if let Ok(mut j) = self.joins.lock()
                && let Some(e) = j.external.get_mut(id as usize)
            {
                *e = true;
            }
        }
        Ok(())
    }

    /// The stall of step `step` when some of the `missing` robots' liveliness tokens are
    /// gone (they will never answer), in the same words as every other transport's.
    fn gone(&self, step: u64, missing: &[u32]) -> Option<Stall> {
        let gone: Vec<u32> = missing.iter().copied().filter(|&r| !self.alive[r as usize]).collect();
        (!gone.is_empty()).then(|| Stall {
            step,
            missing: missing.to_vec(),
            silent: Vec::new(),
            why: crate::link::ENDED.to_string(),
            gone,
        })
    }

    /// Per robot, the wall time from its input of a step to its reading of that step, us
    /// (timing only; see `Summary::reading_turnaround_us`).
    pub fn turnarounds(&self) -> &[Vec<f64>] {
        &self.turnaround
    }

    /// External robot `id`'s plans, in step order (`output.replay`; `None` for another robot).
    pub fn external_plans(&self, id: u32) -> Option<&[Plan]> {
        self.external.get(&id).and_then(|e| e.plans.as_ref()).map(|(p, _)| p.as_slice())
    }

    /// External robot `id`'s incoming links' counters, indexed by sender (what its own report cannot know).
    pub fn external_links(&self, id: u32) -> Option<Vec<swarm_common::messages::LinkCounters>> {
        self.external.get(&id).map(|e| e.link.counters().to_vec())
    }

    /// Sends every external robot the readings it is owed, once every robot
    /// that broadcasts to it this step has been heard.
    fn deliver(&mut self) -> Result<(), ZenohError> {
        let ids: Vec<u32> = self.external.keys().copied().collect();
        for id in ids {
            let Some((step, position)) = self.external[&id].owed else { continue };
            let waiting = self.robots.iter().any(|&r| r != id && !self.heard.contains_key(&(step, r)));
            if waiting {
                continue;
            }
            // A robot dropped at this step counts if its broadcast came, as for this program's robots.
            let lost_at = &self.lost_at;
            let broadcasts: Vec<Readings> = self
                .heard
                .range((step, 0)..=(step, u32::MAX))
                .map(|(_, m)| *m)
                .filter(|m| m.sender != id && lost_at.get(&m.sender).is_none_or(|&at| step <= at))
                .collect();
            let Some(secret) = self.secret_of(id) else { continue };
            let key = format!("{}/peers/{id}", self.prefix);
            let e = self.external.get_mut(&id).expect("listed above");
            e.owed = None;
            let readings = e.link.receive(step, position, &broadcasts);
            if !e.sealer.as_ref().is_some_and(|s| s.is_for(&secret)) {
                e.sealer = Some(Sealer::new(secret));
            }
            let bytes = crate::wire::Delivery { step, readings }.to_bytes();
            let sealed = e.sealer.as_mut().expect("set above").seal(&key, bytes);
            e.publisher.put(sealed).wait().map_err(zerr("send peers' readings"))?;
        }
        let oldest = self.external.values().filter_map(|e| e.owed.map(|(s, _)| s)).min();
        match oldest {
            Some(s) => self.heard.retain(|&(step, _), _| step >= s),
            None => self.heard.clear(),
        }
        Ok(())
    }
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
        let session = open_session("router", endpoint)?;
        let prefix = format!("swarm/{}", endpoint.key);
        let (tx, events) = channel();
        let joins = Arc::new(Mutex::new(Joins {
            key: endpoint.key.clone(),
            robots,
            program,
            scenario,
            slots: vec![Slot::Free; robots],
            refused: Vec::new(),
            started: false,
            grace: JOIN_GRACE,
            external: vec![false; robots],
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
                    Ok(reply) => q.reply(q.key_expr().clone(), encode_json(&reply)).wait(),
                    Err(no) => {
                        if no.retry {
                            tracing::info!("asked a robot to join again: {}", no.why);
                        } else {
                            tracing::warn!("refused a robot: {}", no.why);
                            j.refused.push(no.why.clone());
                        }
                        q.reply_err(encode_json(&no)).wait()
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
        // Checked and answered by the world's thread, which holds the robots' secrets.
        let group = forward_queries_by_id(&session, format!("{prefix}/group/*"), &tx, WorldEvent::Group)?;
        let report = forward_queries_by_id(&session, format!("{prefix}/report/*"), &tx, WorldEvent::Report)?;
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
            _group: group,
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
            openers: BTreeMap::new(),
            sealers: vec![None; robots],
            run_secret: Secret::fresh()
                .map_err(|e| ZenohError::Zenoh { what: "a secret".into(), detail: e.to_string() })?,
            rejections: Rejections::default(),
            timeout,
            join_timeout,
            tx,
            external: BTreeMap::new(),
            heard: BTreeMap::new(),
            lost_at: BTreeMap::new(),
            sent_at: vec![None; robots],
            turnaround: vec![Vec::new(); robots],
        })
    }

    /// The messages dropped so far (see [`Rejections`]), by key and reason.
    pub fn rejected(&self) -> BTreeMap<String, BTreeMap<String, u64>> {
        self.rejections.counts().clone()
    }

    /// The message of `bytes` on `topic/id`, if robot `id`'s joiner sealed it and it is new;
    /// otherwise dropped and counted.
    fn open_message(&mut self, topic: &str, id: u32, bytes: &[u8]) -> Option<Vec<u8>> {
        let key = format!("{}/{topic}/{id}", self.prefix);
        let secret = self.secret_of(id);
        let opened = match secret {
            None => Err(Rejected::NotJoined),
            Some(secret) => {
                // A new joiner of this id (a released slot given again) starts a new count.
                let o = self.openers.entry(key.clone()).or_insert_with(|| Opener::new(secret.clone()));
                if !o.is_for(&secret) {
                    *o = Opener::new(secret);
                }
                o.open(&key, bytes).map(<[u8]>::to_vec)
            }
        };
        opened.map_err(|why| self.rejections.note(&format!("{topic}/{id}"), why)).ok()
    }

    /// Sends `input` to robot `to`, sealed with its secret (nothing if no one joined as `to`).
    fn send(&mut self, to: u32, input: RobotInput) -> Result<(), ZenohError> {
        let secret = self.secret_of(to);
        let Some(secret) = secret else { return Ok(()) };
        let sealer = &mut self.sealers[to as usize];
        if !sealer.as_ref().is_some_and(|s| s.is_for(&secret)) {
            *sealer = Some(Sealer::new(secret));
        }
        let key = format!("{}/input/{to}", self.prefix);
        let bytes = sealer.as_mut().expect("set above").seal(&key, input.to_bytes());
        self.inputs[to as usize].put(bytes).wait().map_err(zerr("send input"))
    }

    /// A reading on `meas/id`, if a robot of this run sealed it with the run's secret and it is new.
    fn open_reading(&mut self, id: u32, bytes: &[u8]) -> Option<Readings> {
        let key = format!("{}/meas/{id}", self.prefix);
        let secret = self.run_secret.clone();
        let o = self.openers.entry(key.clone()).or_insert_with(|| Opener::new(secret));
        let opened = o.open(&key, bytes).and_then(|m| match Readings::from_bytes(m) {
            Some(m) if m.sender == id => Ok(m),
            _ => Err(Rejected::Malformed),
        });
        opened.map_err(|why| self.rejections.note(&format!("meas/{id}"), why)).ok()
    }

    /// The secret of whoever holds robot `id`'s slot (none if no one joined as `id`).
    fn secret_of(&self, id: u32) -> Option<Secret> {
        self.joins.lock().ok().and_then(|j| j.slots.get(id as usize).and_then(Slot::secret).cloned())
    }

    /// The reasons robots were refused so far.
    pub fn refused(&self) -> Vec<String> {
        self.joins.lock().map(|j| j.refused.clone()).unwrap_or_default()
    }

    fn handle(&mut self, e: WorldEvent) {
        match e {
            WorldEvent::Control(id, bytes) => {
                let Some(m) = self.open_message("control", id, &bytes) else { return };
                match Control::from_bytes(&m) {
                    // Only robots of this run, as they joined.
                    Some(c) if c.robot == id => {
                        if c.step == HELLO_STEP
                            && let Ok(mut j) = self.joins.lock()
                            && let Some(slot) = j.slots.get_mut(id as usize)
                            && let Slot::Held { secret, .. } = slot
                        {
                            *slot = Slot::Confirmed { secret: secret.clone() };
                        }
                        self.pending.push(c);
                    }
                    _ => self.rejections.note(&format!("control/{id}"), Rejected::Malformed),
                }
            }
            WorldEvent::Broadcast(id, bytes) => {
                if let Some(m) = self.open_reading(id, &bytes)
                    && let Some(slot) = self.broadcast.get_mut(id as usize)
                {
                    *slot = Some(slot.map_or(m.step, |s| s.max(m.step)));
                    if let Some((step, at)) = self.sent_at[id as usize]
                        && step == m.step
                    {
                        self.turnaround[id as usize].push(at.elapsed().as_secs_f64() * 1e6);
                        self.sent_at[id as usize] = None;
                    }
                    // Only what an owed delivery may still need (the first copy: a second is a replay).
                    let owed = self.external.values().filter_map(|e| e.owed.map(|(s, _)| s)).min();
                    if owed.is_some_and(|s| m.step >= s) {
                        self.heard.entry((m.step, id)).or_insert(m);
                    }
                }
            }
            WorldEvent::Plan(id, bytes) => {
                let key = format!("{}/plan/{id}", self.prefix);
                let secret = self.run_secret.clone();
                let o = self.openers.entry(key.clone()).or_insert_with(|| Opener::new(secret));
                let opened = o.open(&key, &bytes).and_then(|m| match Plan::from_bytes(m) {
                    Some(p) if p.robot == id => Ok(p),
                    _ => Err(Rejected::Malformed),
                });
                match (opened, self.external.get_mut(&id).and_then(|e| e.plans.as_mut())) {
                    (Ok(p), Some((plans, _))) if plans.last().is_none_or(|q| q.step < p.step) => plans.push(p),
                    (Ok(_), _) => {}
                    (Err(why), _) => self.rejections.note(&format!("plan/{id}"), why),
                }
            }
            WorldEvent::Group(id, q) => {
                let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                let key = format!("{}/group/{id}", self.prefix);
                let asked = self.open_message("group", id, &bytes).map(|_| self.openers[&key].last());
                // Only to the robot that said hello with its own secret (its hello came first, on the same session).
                let secret = self.joins.lock().ok().and_then(|j| match j.slots.get(id as usize) {
                    Some(Slot::Confirmed { secret }) => Some(secret.clone()),
                    _ => None,
                });
                match (asked, secret) {
                    (Some(Some(counter)), Some(secret)) => {
                        let reply =
                            secret.seal(&format!("{key}/reply"), counter, self.run_secret.to_hex().into_bytes());
                        let _ = q.reply(q.key_expr().clone(), reply).wait();
                    }
                    (Some(_), None) => {
                        self.rejections.note(&format!("group/{id}"), Rejected::NotJoined);
                        let _ = q.reply_err("rejected").wait();
                    }
                    _ => {
                        let _ = q.reply_err("rejected").wait();
                    }
                }
            }
            WorldEvent::Alive(id, up) => {
                if let Some(a) = self.alive.get_mut(id as usize) {
                    *a = up;
                    self.alive_seen[id as usize] |= up;
                }
                if !up && let Ok(mut j) = self.joins.lock() {
                    // Its id may join again only once it is gone (a duplicate is refused while it lives).
                    if let Some(slot) = j.slots.get_mut(id as usize) {
                        *slot = Slot::Free;
                    }
                }
            }
            WorldEvent::Report(id, q) => {
                let bytes = q.payload().map(|p| p.to_bytes().to_vec()).unwrap_or_default();
                let (counter, report) = match self.open_report(id, &bytes) {
                    Some(r) => r,
                    None => {
                        let _ = q.reply_err("rejected").wait();
                        return;
                    }
                };
                self.reports.insert(id, report);
                // The acknowledgement is sealed too: a stranger cannot tell a robot its report arrived.
                let secret = self.secret_of(id);
                if let Some(secret) = secret {
                    let ack = secret.seal(&format!("{}/report/{id}/ack", self.prefix), counter, Vec::new());
                    let _ = q.reply(q.key_expr().clone(), ack).wait();
                }
            }
        }
    }

    /// A report's counter and bytes, if robot `id`'s joiner sealed it.
    fn open_report(&mut self, id: u32, bytes: &[u8]) -> Option<(u64, Vec<u8>)> {
        let key = format!("{}/report/{id}", self.prefix);
        let secret = self.secret_of(id);
        let opened = match secret {
            None => Err(Rejected::NotJoined),
            Some(s) => s.open(&key, bytes).and_then(|(c, m)| match self.reports.contains_key(&id) {
                true => Err(Rejected::Replayed),
                false => Ok((c, m.to_vec())),
            }),
        };
        opened.map_err(|why| self.rejections.note(&format!("report/{id}"), why)).ok()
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

/// A queryable on `key` (`.../<id>` keys) that hands each query, with its robot id, to `tx` as `event`.
fn forward_queries_by_id(
    session: &Session,
    key: String,
    tx: &Sender<WorldEvent>,
    event: fn(u32, zenoh::query::Query) -> WorldEvent,
) -> Result<zenoh::query::Queryable<()>, ZenohError> {
    let t = tx.clone();
    session
        .declare_queryable(key.clone())
        .callback(move |q| {
            if let Some(id) = id_of(q.key_expr().as_str()) {
                let _ = t.send(event(id, q));
            }
        })
        .wait()
        .map_err(zerr(format!("queryable {key}")))
}

/// What a robot that joins is told: the scenario and its secret.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JoinReply {
    /// The resolved scenario (TOML).
    pub scenario: String,
    /// The robot's secret for this run, 64 hex digits (see [`Secret`]).
    pub secret: String,
    /// The protocol the world speaks ([`PROTOCOL`]).
    #[serde(default)]
    pub protocol: u32,
    /// Whether the world serves this robot as an external one: it receives its peers'
    /// readings on `peers/<id>`, after the link faults, instead of reading `meas/*` itself.
    #[serde(default)]
    pub external: bool,
}

/// Why a join was refused, and whether asking again later may succeed.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JoinRefusal {
    /// What is wrong.
    pub why: String,
    /// Whether the robot should ask again (its id is held by a joiner that has not said hello).
    pub retry: bool,
}

fn no(why: String) -> JoinRefusal {
    JoinRefusal { why, retry: false }
}

fn encode_json<T: serde::Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("a plain struct encodes")
}

/// The world's answer to a join query on `key`: the scenario and a fresh
/// secret, or why not. The answer never tells a stranger what would pass
/// (the world's program version or revision).
pub(super) fn judge(j: &mut Joins, key: &str, payload: Vec<u8>) -> Result<JoinReply, JoinRefusal> {
    let parts: Vec<&str> = key.split('/').collect();
    let (Some(run_key), Some(id)) = (parts.get(1), parts.get(3)) else { return Err(no(format!("bad join key {key}"))) };
    if *run_key != j.key {
        return Err(no(format!("wrong key {run_key:?} for this run (ask the world's operator for --key)")));
    }
    let Some(id) = id.bytes().all(|b| b.is_ascii_digit()).then(|| id.parse::<usize>().ok()).flatten() else {
        return Err(no(format!("robot id {id:?} is not a number")));
    };
    if j.started {
        return Err(no(format!("robot {id}: the run has already started")));
    }
    if id >= j.robots {
        return Err(no(format!(
            "robot id {id} is out of range: the scenario has {} robots (0..={})",
            j.robots,
            j.robots - 1
        )));
    }
    let req: JoinRequest = serde_json::from_slice(&payload)
        .map_err(|e| no(format!("robot {id}'s join request is not understood: {e}")))?;
    if req.protocol != PROTOCOL {
        return Err(no(format!(
            "robot {id} speaks swarm protocol {}; this world speaks protocol {PROTOCOL} (docs/protocol.md)",
            req.protocol
        )));
    }
    // A built-in robot must be this very build (its filter and planner make the run);
    // an external one only has to speak the protocol.
    if !j.external[id] && req != j.program {
        let external: Vec<String> =
            j.external.iter().enumerate().filter(|(_, e)| **e).map(|(i, _)| i.to_string()).collect();
        return Err(no(match external.is_empty() {
            true => format!(
                "robot {id} runs swarm {} ({}), another build than the world's: run the same build of swarm on every host",
                req.version, req.revision
            ),
            false => format!(
                "robot {id} runs {} ({}), another build than the world's, and {id} is a built-in robot of this run: a robot of another program may join only as one of the external robots {}",
                req.version,
                req.revision,
                external.join(",")
            ),
        }));
    }
    match &j.slots[id] {
        Slot::Confirmed { .. } => return Err(no(format!("robot id {id} has already joined (a duplicate id)"))),
        Slot::Held { since, .. } if since.elapsed() < j.grace => {
            return Err(JoinRefusal {
                why: format!("robot id {id} is being joined by another process; ask again in a moment"),
                retry: true,
            });
        }
        Slot::Held { .. } => {
            let note = format!(
                "released robot {id}'s slot: whoever asked for it sent no hello within {} s",
                j.grace.as_secs()
            );
            tracing::warn!("{note}");
            j.refused.push(note);
        }
        Slot::Free => {}
    }
    let secret = Secret::fresh().map_err(|e| no(format!("the world could not make a secret: {e}")))?;
    let reply = JoinReply {
        scenario: j.scenario.clone(),
        secret: secret.to_hex(),
        protocol: PROTOCOL,
        external: j.external[id],
    };
    j.slots[id] = Slot::Held { since: Instant::now(), secret };
    Ok(reply)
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
            if let Some(e) = self.external.get_mut(&i.robot) {
                e.owed = Some((i.step, i.position));
            }
        }
        for i in inputs {
            if let Some(t) = self.sent_at.get_mut(i.robot as usize) {
                *t = Some((i.step, Instant::now()));
            }
            self.send(i.robot, RobotInput::Step(*i))?;
        }
        Ok(())
    }

    fn end_episode(&mut self, step: u64) -> Result<(), ZenohError> {
        for r in self.robots.clone() {
            self.send(r, RobotInput::EndOfEpisode { step })?;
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
            if let Some(stall) = self.gone(step, &missing) {
                return Ok(Gathered::Stalled(stall));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            match self.events.recv_timeout(left) {
                Ok(e) => {
                    self.handle(e);
                    if !self.external.is_empty() {
                        self.deliver()?;
                    }
                }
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
        for &r in robots {
            self.lost_at.insert(r, step);
            if let Some(e) = self.external.get_mut(&r) {
                e.owed = None;
            }
        }
        if !self.external.is_empty() {
            self.deliver()?;
        }
        for to in self.robots.clone() {
            for &robot in robots {
                self.send(to, RobotInput::PeerLost { step, robot })?;
            }
        }
        Ok(())
    }
}

impl crate::link::DeadlineLink for ZenohWorld {
    fn gather_controls_by(&mut self, step: u64, deadline: Instant) -> Result<Gathered, ZenohError> {
        loop {
            let have = |r: &u32, p: &[Control]| p.iter().any(|c| c.robot == *r && c.step == step);
            let missing: Vec<u32> = self.robots.iter().copied().filter(|r| !have(r, &self.pending)).collect();
            if missing.is_empty() {
                break;
            }
            if let Some(stall) = self.gone(step, &missing) {
                return Ok(Gathered::Stalled(stall));
            }
            match self.events.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(e) => {
                    self.handle(e);
                    if !self.external.is_empty() {
                        self.deliver()?;
                    }
                }
                Err(RecvTimeoutError::Timeout) => break,
                Err(RecvTimeoutError::Disconnected) => return Err(ZenohError::Gone("the Zenoh session closed".into())),
            }
        }
        // Every control of a live robot for this step or an earlier one (late), in arrival order.
        let (got, later): (Vec<Control>, Vec<Control>) = std::mem::take(&mut self.pending)
            .into_iter()
            .filter(|c| c.step != HELLO_STEP)
            .partition(|c| c.step <= step);
        self.pending = later;
        Ok(Gathered::All(got.into_iter().filter(|c| self.robots.contains(&c.robot)).collect()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_world_refuses_wrong_keys_ids_versions_and_duplicates() {
        let program = JoinRequest::new("9.9.9", "rev-abc");
        let mut j = Joins {
            key: "k".into(),
            robots: 3,
            program: program.clone(),
            scenario: "toml".into(),
            slots: vec![Slot::Free; 3],
            refused: Vec::new(),
            started: false,
            grace: Duration::from_millis(200),
            external: vec![false; 3],
        };
        let req = |p: &JoinRequest| serde_json::to_vec(p).unwrap();
        let why = |r: Result<JoinReply, JoinRefusal>| r.unwrap_err().why;
        assert!(why(judge(&mut j, "swarm/other/join/0", req(&program))).contains("wrong key"));
        assert!(why(judge(&mut j, "swarm/k/join/3", req(&program))).contains("out of range"));
        // Another build is refused without being told which one would pass.
        let old = JoinRequest::new("0", "x");
        let refusal = why(judge(&mut j, "swarm/k/join/1", req(&old)));
        assert!(
            refusal.contains("runs swarm 0 (x)") && !refusal.contains("9.9.9") && !refusal.contains("rev-abc"),
            "{refusal}"
        );
        let first = judge(&mut j, "swarm/k/join/1", req(&program)).unwrap();
        assert_eq!(first.scenario, "toml");
        assert!(Secret::from_hex(&first.secret).is_some());
        // Held for the first joiner: ask again; once it said hello, a duplicate.
        let held = judge(&mut j, "swarm/k/join/1", req(&program)).unwrap_err();
        assert!(held.retry && held.why.contains("being joined"), "{held:?}");
        let secret = j.slots[1].secret().unwrap().clone();
        j.slots[1] = Slot::Confirmed { secret };
        let dup = judge(&mut j, "swarm/k/join/1", req(&program)).unwrap_err();
        assert!(!dup.retry && dup.why.contains("already joined"), "{dup:?}");
        assert!(why(judge(&mut j, "swarm/k/join/+2", req(&program))).contains("not a number"));
        // A join with no hello behind it holds its slot only for the grace period, then a new joiner gets a new secret.
        let squat = judge(&mut j, "swarm/k/join/2", req(&program)).unwrap();
        assert!(judge(&mut j, "swarm/k/join/2", req(&program)).unwrap_err().retry);
        std::thread::sleep(Duration::from_millis(250));
        let real = judge(&mut j, "swarm/k/join/2", req(&program)).unwrap();
        assert_ne!(real.secret, squat.secret);
        assert!(j.refused.iter().any(|r| r.contains("released robot 2's slot")), "{:?}", j.refused);
        // Another protocol is refused by name; an external id takes any program that speaks this one.
        let python = JoinRequest::new("swarm-robot 0.1.0", "python");
        let refusal = why(judge(&mut j, "swarm/k/join/0", req(&JoinRequest { protocol: 9, ..python.clone() })));
        assert!(refusal.contains("protocol 9") && refusal.contains(&format!("protocol {PROTOCOL}")), "{refusal}");
        assert!(why(judge(&mut j, "swarm/k/join/0", req(&python))).contains("another build"));
        j.external[0] = true;
        let refusal = why(judge(&mut j, "swarm/k/join/1", req(&python)));
        assert!(refusal.contains("built-in robot") && refusal.contains("external robots 0"), "{refusal}");
        let welcome = judge(&mut j, "swarm/k/join/0", req(&python)).unwrap();
        assert!(welcome.external && welcome.protocol == PROTOCOL);
        j.started = true;
        assert!(why(judge(&mut j, "swarm/k/join/0", req(&program))).contains("already started"));
    }
}
