//! Simulated communication imperfections on the measurement broadcast: the
//! link parameters of a scenario, the fault model of one link, and
//! [`FaultyLink`], the layer that applies them above any transport (its
//! `RobotLink` implementation is in `swarm-runtime`, beside the transports).
//!
//! Every directed link (sender -> receiver) has a [`LinkModel`] drawing from
//! its own seeded stream, so faults never shift sensor-noise or filter
//! randomness, and the same seed gives the same fault pattern. Delays are in
//! simulation steps, never wall time. The model is applied at the receiver,
//! over whatever transport carries the messages, so it behaves identically in
//! one process or many.
//!
//! A link parameter is declared once, in `link_parameters!`'s list below:
//! the list generates the `[comm]` field, the per-link override field, the
//! merge and the range check.

use crate::math::ln;
use crate::messages::{MAX_ROBOTS, Plan, Readings};
use crate::rng::{Purpose, stream};
#[cfg(feature = "iceoryx2")]
use iceoryx2::prelude::ZeroCopySend;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Random extra delay of a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum JitterKind {
    /// No extra delay.
    #[default]
    None,
    /// Uniform on 0..=jitter_steps extra steps.
    Uniform,
    /// Geometric with mean jitter_steps extra steps (can reorder messages).
    Geometric,
}

impl std::fmt::Display for JitterKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            JitterKind::None => "none",
            JitterKind::Uniform => "uniform",
            JitterKind::Geometric => "geometric",
        })
    }
}

/// How a robot fuses a measurement that arrives after the step it was taken at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LateFusion {
    /// Weight particles by their state at the step the measurement was taken.
    #[default]
    AtMeasurementTime,
    /// Treat it as a measurement of the current step (the naive baseline).
    AsCurrent,
}

/// Range checks of link parameters: `Err` says what was expected.
mod check {
    pub fn probability(v: &f64) -> Result<(), &'static str> {
        if !v.is_finite() {
            Err("expected a finite number")
        } else if !(0.0..=1.0).contains(v) {
            Err("expected a probability in 0..=1")
        } else {
            Ok(())
        }
    }
    pub fn non_negative(v: &f64) -> Result<(), &'static str> {
        if !v.is_finite() {
            Err("expected a finite number")
        } else if *v < 0.0 {
            Err("expected a number >= 0")
        } else {
            Ok(())
        }
    }
    pub fn steps(v: &f64) -> Result<(), &'static str> {
        non_negative(v)?;
        if *v > 10_000.0 { Err("expected at most 10000") } else { Ok(()) }
    }
    pub fn whole_steps(v: &u64) -> Result<(), &'static str> {
        if *v > 10_000 { Err("expected at most 10000") } else { Ok(()) }
    }
    pub fn any<T>(_: &T) -> Result<(), &'static str> {
        Ok(())
    }
}

/// Declares every link parameter once: `doc, name: type = default, check`.
/// Generates [`LinkParams`], [`LinkOverride`], [`Comm`] with its defaults,
/// the merge of an override and the range checks.
macro_rules! link_parameters {
    ($( $(#[doc = $doc:expr])* $name:ident : $ty:ty = $default:expr, $check:path; )*) => {
        /// Fault parameters of one directed link.
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct LinkParams {
            $( $(#[doc = $doc])* pub $name: $ty, )*
        }

        impl Default for LinkParams {
            fn default() -> Self {
                LinkParams { $( $name: $default, )* }
            }
        }

        /// A per-link override: only the fields given replace the `[comm]` defaults.
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
        #[serde(deny_unknown_fields, default)]
        pub struct LinkOverride {
            /// Sender robot id.
            pub from: u32,
            /// Receiver robot id.
            pub to: u32,
            $( $(#[doc = $doc])* pub $name: Option<$ty>, )*
        }

        impl LinkOverride {
            /// Replaces the fields this override gives.
            fn apply(&self, p: &mut LinkParams) {
                $( if let Some(v) = &self.$name { p.$name = v.clone(); } )*
            }
            /// Range problems of the fields given, each named `{at}{field}`.
            fn check(&self, at: &str, problems: &mut Vec<String>) {
                $( if let Some(v) = &self.$name {
                    if let Err(why) = $check(v) {
                        problems.push(format!("{at}{} = {v}: {why}", stringify!($name)));
                    }
                } )*
            }
        }

        /// Communication imperfections: defaults for every link plus per-link overrides.
        ///
        /// The link fields repeat [`LinkParams`] instead of flattening it because
        /// serde cannot combine `flatten` with `deny_unknown_fields`, and unknown
        /// fields must stay errors; the macro keeps the copies in one place.
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct Comm {
            $( $(#[doc = $doc])* pub $name: $ty, )*
            /// Measurements older than this many steps when they arrive are discarded.
            pub max_lag_steps: u64,
            /// How late measurements are fused.
            pub late_fusion: LateFusion,
            /// Per-link overrides.
            pub links: Vec<LinkOverride>,
        }

        impl Default for Comm {
            fn default() -> Self {
                let d = LinkParams::default();
                Comm {
                    $( $name: d.$name, )*
                    max_lag_steps: 10,
                    late_fusion: LateFusion::AtMeasurementTime,
                    links: Vec::new(),
                }
            }
        }

        impl Comm {
            /// The parameters every link has unless overridden.
            pub fn defaults(&self) -> LinkParams {
                LinkParams { $( $name: self.$name.clone(), )* }
            }
            fn check_defaults(&self, problems: &mut Vec<String>) {
                $( if let Err(why) = $check(&self.$name) {
                    problems.push(format!("comm.{} = {}: {why}", stringify!($name), self.$name));
                } )*
            }
        }
    };
}

link_parameters! {
    /// Probability a message is lost (Bernoulli; the good state's loss when `burst`).
    drop_probability: f64 = 0.0, check::probability;
    /// Fixed delay, steps.
    delay_steps: u64 = 0, check::whole_steps;
    /// Random extra delay.
    jitter: JitterKind = JitterKind::None, check::any;
    /// Jitter size, steps: the maximum (uniform) or the mean (geometric).
    jitter_steps: f64 = 0.0, check::steps;
    /// Gilbert-Elliott bursts: a two-state channel, switched once per message.
    burst: bool = false, check::any;
    /// Probability of moving from the good to the bad state.
    burst_enter: f64 = 0.05, check::probability;
    /// Probability of moving from the bad back to the good state.
    burst_exit: f64 = 0.3, check::probability;
    /// Loss probability in the bad state.
    burst_loss: f64 = 1.0, check::probability;
    /// Messages between robots farther apart than this are lost, m (0 = no limit).
    range_m: f64 = 0.0, check::non_negative;
    /// Loss probability added per 100 m of sender-receiver distance.
    loss_per_100m: f64 = 0.0, check::non_negative;
    /// Probability a delivered message arrives a second time, one step after
    /// the first copy (a retransmission whose acknowledgement was lost). The
    /// receiver must fuse it once.
    duplicate_probability: f64 = 0.0, check::probability;
}

impl Comm {
    /// Parameters of link `from -> to`: the defaults with any override applied.
    pub fn link_params(&self, from: u32, to: u32) -> LinkParams {
        let mut p = self.defaults();
        for o in self.links.iter().filter(|o| o.from == from && o.to == to) {
            o.apply(&mut p);
        }
        p
    }

    /// Range problems of `[comm]` in a scenario of `robots` robots, each naming its field path.
    pub fn check(&self, robots: usize, problems: &mut Vec<String>) {
        self.check_defaults(problems);
        if self.max_lag_steps > 1000 {
            problems.push(format!("comm.max_lag_steps = {}: expected at most 1000", self.max_lag_steps));
        }
        let n = robots as u32;
        for (i, o) in self.links.iter().enumerate() {
            let at = format!("comm.links[{i}].");
            if o.from >= n || o.to >= n || o.from == o.to {
                problems.push(format!("{at}from/to = {}/{}: expected two different robot ids below {n}", o.from, o.to));
            }
            o.check(&at, problems);
        }
    }
}

/// Cumulative delivery counters of one incoming link, kept by the receiver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct LinkCounters {
    /// Messages the sender broadcast to this receiver.
    pub sent: u32,
    /// Messages fused (on time or late within the lag window).
    pub delivered: u32,
    /// Messages lost on the link.
    pub dropped: u32,
    /// Delivered messages that arrived after the step they were taken at.
    pub delayed: u32,
    /// Messages that arrived beyond the lag window and were discarded.
    pub too_late: u32,
    /// Second copies of delivered messages that arrived (not counted as delivered).
    pub duplicated: u32,
    /// Sum of the delivered messages' delays, steps.
    pub delay_sum: u64,
    /// Plans the sender published that this receiver read (joint planning only).
    #[serde(default)]
    pub plans_sent: u32,
    /// Of those, plans that arrived (possibly late, possibly superseded by a newer one).
    #[serde(default)]
    pub plans_delivered: u32,
    /// Of those, plans lost on the link.
    #[serde(default)]
    pub plans_dropped: u32,
    /// Padding (keeps the layout explicit).
    #[serde(default, skip)]
    pub reserved: u32,
}

/// Fault model of one directed link.
#[derive(Debug, Clone)]
pub struct LinkModel {
    params: LinkParams,
    rng: ChaCha8Rng,
    /// Duplicates draw from a stream of their own, so enabling them never
    /// shifts the loss and delay draws.
    duplicate_rng: ChaCha8Rng,
    /// Gilbert-Elliott channel state: true while in the bad (bursty) state.
    bad: bool,
}

/// Stream id of the link `from -> to`. Links among the first 16 robots (the
/// old capacity) keep their ids, so their fault draws did not change when the
/// capacity grew; every other link has an id above those.
fn link_index(from: u32, to: u32) -> u64 {
    const OLD: u64 = 16;
    let (from, to) = (u64::from(from), u64::from(to));
    if from < OLD && to < OLD { from * OLD + to } else { OLD * OLD + from * MAX_ROBOTS as u64 + to }
}

/// Added to a link's stream id for its duplicate draws.
const DUPLICATE_STREAMS: u64 = 1 << 40;
/// Added to a link's stream id for the draws of the plans it carries (joint
/// planning), so sharing plans never shifts the measurements' faults.
const PLAN_STREAMS: u64 = 2 << 40;

impl LinkModel {
    /// The model of link `from -> to` of a run with `seed`.
    pub fn new(params: LinkParams, seed: u64, from: u32, to: u32) -> Self {
        Self::with_stream(params, seed, link_index(from, to))
    }

    /// The model of link `from -> to` for the plans it carries: the same
    /// parameters, streams of its own.
    pub fn for_plans(params: LinkParams, seed: u64, from: u32, to: u32) -> Self {
        Self::with_stream(params, seed, PLAN_STREAMS + link_index(from, to))
    }

    fn with_stream(params: LinkParams, seed: u64, id: u64) -> Self {
        let mut rng = stream(seed, Purpose::LinkFaults, id);
        // A bursty channel starts in its stationary state (bad with probability enter / (enter +
        // exit)), not always good: started good, every link delivered the first, most valuable
        // readings, and bursts looked kinder than i.i.d. loss of the same mean. One draw, only
        // for bursty links.
        let bad = params.burst && {
            let share = params.burst_enter / (params.burst_enter + params.burst_exit);
            rng.random::<f64>() < if share.is_finite() { share } else { 0.0 }
        };
        LinkModel { params, rng, duplicate_rng: stream(seed, Purpose::LinkFaults, DUPLICATE_STREAMS + id), bad }
    }

    /// Whether a delivered message arrives a second time. One draw per
    /// delivered message, from the duplicate stream.
    pub fn duplicates(&mut self) -> bool {
        self.duplicate_rng.random::<f64>() < self.params.duplicate_probability
    }

    /// Decides the fate of one message sent over `distance_m` metres:
    /// `None` when lost, otherwise its delay in steps. Always draws the same
    /// number of random numbers, so one outcome never shifts the next draws.
    pub fn transmit(&mut self, distance_m: f64) -> Option<u64> {
        let p = &self.params;
        let (u_state, u_loss, u_delay): (f64, f64, f64) = (self.rng.random(), self.rng.random(), self.rng.random());
        if p.burst {
            self.bad = if self.bad { u_state >= p.burst_exit } else { u_state < p.burst_enter };
        }
        let mut loss = if p.burst && self.bad { p.burst_loss } else { p.drop_probability };
        loss = (loss + p.loss_per_100m * distance_m / 100.0).min(1.0);
        if (p.range_m > 0.0 && distance_m > p.range_m) || u_loss < loss {
            return None;
        }
        let extra = match p.jitter {
            JitterKind::None => 0,
            // Uniform on 0..=jitter_steps.
            JitterKind::Uniform => (u_delay * (p.jitter_steps.floor() + 1.0)).floor() as u64,
            // Geometric with mean jitter_steps: P(k) = q (1-q)^k, q = 1 / (1 + mean).
            JitterKind::Geometric => {
                let q = 1.0 / (1.0 + p.jitter_steps);
                if q >= 1.0 { 0 } else { (ln(1.0 - u_delay) / ln(1.0 - q)).floor() as u64 }
            }
        };
        Some(p.delay_steps.saturating_add(extra))
    }
}

/// Fault injection as a layer over any robot transport: the peers' broadcasts
/// the transport delivers pass through each incoming link's [`LinkModel`],
/// delayed messages are held until their delivery step, and the per-link
/// counters are kept here, reported once at the end of the episode
/// ([`FaultyLink::counters`]). The peers' plans (joint planning) pass through
/// the same links, with draws of their own; a robot keeps the newest plan
/// delivered from each peer. The robot above it sees only what a real,
/// imperfect network would hand it.
#[derive(Debug)]
pub struct FaultyLink<L> {
    inner: L,
    me: u32,
    links: Vec<LinkModel>,
    /// Messages in flight: (delivery step, whether a second copy, message).
    queue: Vec<(u64, bool, Readings)>,
    max_lag: u64,
    counters: Vec<LinkCounters>,
    /// Where this robot is this step (the receiver's end of every link), m.
    position: [f64; 2],
    /// Where this robot was the step before (the receiver's end when the
    /// previous step's plans are read), m.
    previous_position: [f64; 2],
    /// The plan side of every incoming link, indexed by sender.
    plan_links: Vec<LinkModel>,
    /// Plans in flight: (step at which they are read, plan).
    plan_queue: Vec<(u64, Plan)>,
    /// The newest plan delivered from each sender.
    latest_plans: Vec<Option<Plan>>,
    /// The fate of every incoming measurement, when asked for ([`FaultyLink::log_events`]).
    events: Option<Vec<LinkEvent>>,
}

/// What became of one measurement on one link (the replay page draws them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkEvent {
    /// The step at which it happened: when it was sent (lost) or arrived (the others).
    pub step: u64,
    /// Sender.
    pub from: u32,
    /// Receiver.
    pub to: u32,
    /// The step the measurement was taken at.
    pub taken: u64,
    /// What happened.
    pub fate: Fate,
}

/// The fate of a measurement on a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Fused at the step it was taken.
    OnTime,
    /// Fused later, within the lag window.
    Delayed,
    /// Lost on the link.
    Dropped,
    /// Arrived beyond the lag window and discarded.
    TooLate,
}

impl<L> FaultyLink<L> {
    /// The fault layer of robot `me` in a run of `robots` robots, over `inner`.
    pub fn new(inner: L, comm: &Comm, seed: u64, me: u32, robots: usize) -> Self {
        let links = (0..robots as u32).map(|from| LinkModel::new(comm.link_params(from, me), seed, from, me)).collect();
        let plan_links =
            (0..robots as u32).map(|from| LinkModel::for_plans(comm.link_params(from, me), seed, from, me)).collect();
        FaultyLink {
            inner,
            me,
            links,
            queue: Vec::new(),
            max_lag: comm.max_lag_steps,
            counters: vec![LinkCounters::default(); robots],
            position: [0.0; 2],
            previous_position: [0.0; 2],
            plan_links,
            plan_queue: Vec::new(),
            latest_plans: vec![None; robots],
            events: None,
        }
    }

    /// Keeps a log of every incoming measurement's fate from now on ([`FaultyLink::events`]).
    pub fn log_events(&mut self) {
        self.events.get_or_insert_with(Vec::new);
    }

    /// The fates logged so far (empty unless [`FaultyLink::log_events`] was called).
    pub fn events(&self) -> &[LinkEvent] {
        self.events.as_deref().unwrap_or(&[])
    }

    /// Cumulative counters of every incoming link, indexed by sender.
    pub fn counters(&self) -> &[LinkCounters] {
        &self.counters
    }

    /// The transport below (the layer's `RobotLink` implementation in `swarm-runtime` reads through it).
    pub fn inner_mut(&mut self) -> &mut L {
        &mut self.inner
    }

    /// The robot is at `position` this step, m: the receiver's end of this
    /// step's measurement links, and of the plan links read at the next step.
    pub fn moved_to(&mut self, position: [f64; 2]) {
        self.previous_position = self.position;
        self.position = position;
    }

    /// Where the robot is this step, m ([`FaultyLink::moved_to`]).
    pub fn position(&self) -> [f64; 2] {
        self.position
    }

    /// Where the robot was the step before, m: the receiver's end when that step's plans are read.
    pub fn previous_position(&self) -> [f64; 2] {
        self.previous_position
    }

    /// Offers this step's broadcasts (the receiver is at `position`) and returns
    /// every message due now, ordered by (step taken, sender). Messages older
    /// than the lag window are discarded and counted as too late.
    pub fn receive(&mut self, step: u64, position: [f64; 2], broadcasts: &[Readings]) -> Vec<Readings> {
        let mut sorted: Vec<&Readings> = broadcasts.iter().filter(|m| m.sender != self.me).collect();
        sorted.sort_by_key(|m| m.sender);
        for m in sorted {
            let from = m.sender as usize;
            if from >= self.links.len() {
                continue;
            }
            let d =
                ((m.sensor_position[0] - position[0]).powi(2) + (m.sensor_position[1] - position[1]).powi(2)).sqrt();
            self.counters[from].sent += 1;
            match self.links[from].transmit(d) {
                None => {
                    self.counters[from].dropped += 1;
                    if let Some(log) = &mut self.events {
                        log.push(LinkEvent { step, from: m.sender, to: self.me, taken: m.step, fate: Fate::Dropped });
                    }
                }
                Some(delay) => {
                    let at = m.step.saturating_add(delay);
                    self.queue.push((at, false, *m));
                    if self.links[from].duplicates() {
                        self.queue.push((at.saturating_add(1), true, *m));
                    }
                }
            }
        }
        let mut due = Vec::new();
        let (max_lag, me) = (self.max_lag, self.me);
        let counters = &mut self.counters;
        let events = &mut self.events;
        self.queue.retain(|(at, copy, m)| {
            if *at > step {
                return true;
            }
            let c = &mut counters[m.sender as usize];
            let lag = step - m.step;
            let fate = if *copy {
                // A late copy is lost silently: its original was counted already.
                if lag <= max_lag {
                    c.duplicated += 1;
                    due.push(*m);
                }
                None
            } else if lag > max_lag {
                c.too_late += 1;
                Some(Fate::TooLate)
            } else {
                c.delivered += 1;
                c.delay_sum += lag;
                if lag > 0 {
                    c.delayed += 1;
                }
                due.push(*m);
                Some(if lag > 0 { Fate::Delayed } else { Fate::OnTime })
            };
            if let (Some(fate), Some(log)) = (fate, events.as_mut()) {
                log.push(LinkEvent { step, from: m.sender, to: me, taken: m.step, fate });
            }
            false
        });
        due.sort_by_key(|m| (m.step, m.sender));
        due
    }

    /// Offers the peers' plans made at `step` (read at step + 1; the receiver
    /// was at `position` when they were sent) and returns the newest plan delivered so far from each
    /// peer, ordered by robot. A plan delayed by d steps is read at step + 1 + d.
    pub fn receive_plans(&mut self, step: u64, position: [f64; 2], plans: &[Plan]) -> Vec<Plan> {
        let mut sorted: Vec<&Plan> = plans.iter().filter(|p| p.robot != self.me).collect();
        sorted.sort_by_key(|p| p.robot);
        // Every live peer publishes a plan every step (the transports drop a lost peer's): a
        // peer without one has left the swarm, and its last and in-flight plans go with it.
        let live: Vec<bool> =
            (0..self.latest_plans.len()).map(|r| sorted.iter().any(|p| p.robot as usize == r)).collect();
        for (r, slot) in self.latest_plans.iter_mut().enumerate() {
            if !live[r] {
                *slot = None;
            }
        }
        self.plan_queue.retain(|(_, p)| live.get(p.robot as usize).copied().unwrap_or(false));
        for p in sorted {
            let Some(link) = self.plan_links.get_mut(p.robot as usize) else { continue };
            let d = ((p.origin[0] - position[0]).powi(2) + (p.origin[1] - position[1]).powi(2)).sqrt();
            let c = &mut self.counters[p.robot as usize];
            c.plans_sent += 1;
            match link.transmit(d) {
                Some(delay) => self.plan_queue.push((p.step.saturating_add(delay), *p)),
                None => c.plans_dropped += 1,
            }
        }
        let latest = &mut self.latest_plans;
        let counters = &mut self.counters;
        self.plan_queue.retain(|(at, p)| {
            if *at > step {
                return true;
            }
            counters[p.robot as usize].plans_delivered += 1;
            let slot = &mut latest[p.robot as usize];
            if slot.is_none_or(|q| q.step < p.step) {
                *slot = Some(*p);
            }
            false
        });
        latest.iter().flatten().copied().collect()
    }
}

/// The fate of every measurement of a run on every link, replayed offline
/// from what the run recorded: `positions[step][robot]` is where each robot
/// was (`None` once it left the swarm). Every live robot broadcasts every step,
/// and the link models are deterministic, so this is exactly what the robots'
/// own links did. Ordered by receiver, then step.
pub fn replay_link_events(comm: &Comm, seed: u64, positions: &[Vec<Option<[f64; 2]>>]) -> Vec<LinkEvent> {
    let robots = positions.first().map_or(0, Vec::len);
    let mut events = Vec::new();
    for me in 0..robots as u32 {
        let mut link = FaultyLink::new((), comm, seed, me, robots);
        link.log_events();
        for (step, at) in positions.iter().enumerate() {
            let Some(here) = at.get(me as usize).copied().flatten() else { continue };
            let broadcasts: Vec<Readings> = at
                .iter()
                .enumerate()
                .filter_map(|(r, p)| {
                    let p = (*p)?;
                    Some(Readings { step: step as u64, sender: r as u32, sensor_position: p, ..Readings::default() })
                })
                .collect();
            link.receive(step as u64, here, &broadcasts);
        }
        events.extend_from_slice(link.events());
    }
    events
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> LinkParams {
        LinkParams::default()
    }

    fn run(p: LinkParams, n: usize, distance: f64) -> Vec<Option<u64>> {
        let mut l = LinkModel::new(p, 42, 1, 0);
        (0..n).map(|_| l.transmit(distance)).collect()
    }

    /// Five standard errors of a proportion: generous enough never to flake, tight enough to catch a wrong model.
    fn tol(p: f64, n: usize) -> f64 {
        5.0 * (p * (1.0 - p) / n as f64).sqrt()
    }

    #[test]
    fn ideal_link_delivers_everything_at_once() {
        assert!(run(params(), 1000, 50.0).iter().all(|o| *o == Some(0)));
    }

    #[test]
    fn bernoulli_loss_matches_its_probability() {
        let n = 20000;
        for p in [0.2, 0.5, 0.8] {
            let lost =
                run(LinkParams { drop_probability: p, ..params() }, n, 10.0).iter().filter(|o| o.is_none()).count();
            let rate = lost as f64 / n as f64;
            assert!((rate - p).abs() < tol(p, n), "p {p}: measured {rate}");
        }
    }

    #[test]
    fn gilbert_elliott_matches_stationary_loss_and_burst_length() {
        let n = 50000;
        let (enter, exit, loss_bad) = (0.05, 0.25, 0.9);
        let p = LinkParams { burst: true, burst_enter: enter, burst_exit: exit, burst_loss: loss_bad, ..params() };
        let out = run(p, n, 0.0);
        // Stationary bad fraction enter / (enter + exit); loss only in the bad state.
        let expected = enter / (enter + exit) * loss_bad;
        let rate = out.iter().filter(|o| o.is_none()).count() as f64 / n as f64;
        // Bursts are correlated, so allow a wider margin than for independent draws.
        assert!((rate - expected).abs() < 3.0 * tol(expected, n), "{rate} vs {expected}");
        // Losses come in runs: mean run length well above the independent-loss value 1 / (1 - rate).
        let mut runs = Vec::new();
        let mut cur = 0;
        for o in &out {
            if o.is_none() {
                cur += 1;
            } else if cur > 0 {
                runs.push(cur);
                cur = 0;
            }
        }
        let mean_run = runs.iter().sum::<usize>() as f64 / runs.len() as f64;
        assert!(mean_run > 2.0 / (1.0 - rate), "mean loss run {mean_run}");
    }

    #[test]
    fn a_bursty_link_starts_in_its_stationary_state() {
        // enter 0.4, exit 0.1: bad 80 % of the time, from the first message on.
        let p = LinkParams { burst: true, burst_enter: 0.4, burst_exit: 0.1, burst_loss: 1.0, ..params() };
        let n = 4000;
        let lost_first =
            (0..n as u64).filter(|&seed| LinkModel::new(p.clone(), seed, 1, 0).transmit(0.0).is_none()).count();
        let rate = lost_first as f64 / n as f64;
        // The first message is lost with the stationary probability 0.8 (after one switch from
        // the stationary state, still 0.8), not 0.4 as a link started good would give.
        assert!((rate - 0.8).abs() < tol(0.8, n), "first message lost in {rate} of links");
    }

    #[test]
    fn distance_loss_and_range_cutoff() {
        let n = 20000;
        let p = LinkParams { loss_per_100m: 0.5, range_m: 150.0, ..params() };
        let near = run(p.clone(), n, 20.0).iter().filter(|o| o.is_none()).count() as f64 / n as f64;
        let far = run(p.clone(), n, 100.0).iter().filter(|o| o.is_none()).count() as f64 / n as f64;
        assert!((near - 0.1).abs() < tol(0.1, n) && (far - 0.5).abs() < tol(0.5, n), "{near} {far}");
        assert!(run(p, 100, 151.0).iter().all(|o| o.is_none()));
    }

    #[test]
    fn delay_models_match_their_parameters() {
        let n = 20000;
        let fixed = run(LinkParams { delay_steps: 3, ..params() }, 100, 0.0);
        assert!(fixed.iter().all(|o| *o == Some(3)));
        let uni =
            run(LinkParams { delay_steps: 1, jitter: JitterKind::Uniform, jitter_steps: 4.0, ..params() }, n, 0.0);
        let d: Vec<f64> = uni.iter().map(|o| o.unwrap() as f64).collect();
        let mean = d.iter().sum::<f64>() / n as f64;
        // 1 + U{0..4}: mean 3, variance 2.
        assert!((mean - 3.0).abs() < 5.0 * (2.0 / n as f64).sqrt(), "{mean}");
        assert!(d.iter().all(|&x| (1.0..=5.0).contains(&x)));
        let geo = run(LinkParams { jitter: JitterKind::Geometric, jitter_steps: 2.0, ..params() }, n, 0.0);
        let g: Vec<f64> = geo.iter().map(|o| o.unwrap() as f64).collect();
        let mean = g.iter().sum::<f64>() / n as f64;
        // Geometric with mean 2: variance m (1 + m) = 6.
        assert!((mean - 2.0).abs() < 5.0 * (6.0 / n as f64).sqrt(), "{mean}");
    }

    #[test]
    fn same_seed_same_faults_other_link_other_faults() {
        let p = LinkParams { drop_probability: 0.5, jitter: JitterKind::Uniform, jitter_steps: 3.0, ..params() };
        let a = run(p.clone(), 500, 0.0);
        assert_eq!(a, run(p.clone(), 500, 0.0));
        let mut other = LinkModel::new(p, 42, 2, 0);
        let b: Vec<_> = (0..500).map(|_| other.transmit(0.0)).collect();
        assert_ne!(a, b);
    }

    #[test]
    fn plans_are_delayed_and_lost_by_the_links_and_the_newest_is_kept() {
        let mut comm = Comm::default();
        comm.links.push(LinkOverride { from: 1, to: 0, delay_steps: Some(2), ..Default::default() });
        comm.links.push(LinkOverride { from: 2, to: 0, drop_probability: Some(1.0), ..Default::default() });
        let mut inbox = FaultyLink::new((), &comm, 0, 0, 4);
        let plan = |step, robot| Plan { step, robot, len: 3, ..Plan::default() };
        let got: Vec<Vec<(u32, u64)>> = (0..5)
            .map(|step| {
                let sent = [plan(step, 1), plan(step, 2), plan(step, 3)];
                inbox.receive_plans(step, [0.0; 2], &sent).iter().map(|p| (p.robot, p.step)).collect()
            })
            .collect();
        // Robot 3's link is ideal: its plan of step t is read at t + 1. Robot 1's arrives two
        // steps late, robot 2's never.
        assert_eq!(got[0], vec![(3, 0)]);
        assert_eq!(got[1], vec![(3, 1)]);
        assert_eq!(got[2], vec![(1, 0), (3, 2)]);
        assert_eq!(got[4], vec![(1, 2), (3, 4)]);
        let c = inbox.counters();
        // Robot 1: 5 sent, those of steps 0..=2 arrived; robot 2: all lost; robot 3: all arrived.
        assert_eq!(
            [1, 2, 3].map(|r| (c[r].plans_sent, c[r].plans_delivered, c[r].plans_dropped)),
            [(5, 3, 0), (5, 0, 5), (5, 5, 0)]
        );
        // Robot 1 leaves the swarm: its last plan and those still in flight are forgotten.
        let after: Vec<u32> =
            inbox.receive_plans(5, [0.0; 2], &[plan(5, 2), plan(5, 3)]).iter().map(|p| p.robot).collect();
        assert_eq!(after, vec![3]);
        // Plans draw from streams of their own: the measurements' faults are unchanged.
        let p = LinkParams { drop_probability: 0.5, ..params() };
        let mut a = LinkModel::new(p.clone(), 7, 1, 0);
        let mut b = LinkModel::new(p.clone(), 7, 1, 0);
        let mut plans = LinkModel::for_plans(p, 7, 1, 0);
        let (mut same, n) = (0, 2000);
        for _ in 0..n {
            let x = a.transmit(0.0);
            same += usize::from(plans.transmit(0.0) == x);
            assert_eq!(x, b.transmit(0.0));
        }
        assert!(same < n * 6 / 10, "plan draws repeat the measurement draws: {same} of {n}");
    }

    #[test]
    fn duplicated_messages_arrive_again_one_step_later_and_are_counted_apart() {
        let comm = Comm { duplicate_probability: 1.0, ..Comm::default() };
        let mut link = FaultyLink::new((), &comm, 0, 0, 2);
        let m = |step| Readings { step, sender: 1, ..Default::default() };
        let got: Vec<Vec<u64>> =
            (0..3).map(|step| link.receive(step, [0.0; 2], &[m(step)]).iter().map(|x| x.step).collect()).collect();
        assert_eq!(got, vec![vec![0], vec![0, 1], vec![1, 2]]);
        let c = link.counters()[1];
        assert_eq!((c.sent, c.delivered, c.duplicated, c.delayed), (3, 3, 2, 0));
        // Half the messages duplicated, drawn apart from the loss draws.
        let half = Comm { duplicate_probability: 0.5, drop_probability: 0.3, ..Comm::default() };
        let mut a = LinkModel::new(half.link_params(1, 0), 7, 1, 0);
        let mut b = LinkModel::new(Comm { drop_probability: 0.3, ..Comm::default() }.link_params(1, 0), 7, 1, 0);
        let (mut dups, n) = (0, 20000);
        for _ in 0..n {
            assert_eq!(a.transmit(0.0), b.transmit(0.0), "duplicates shifted the loss draws");
            dups += usize::from(a.duplicates());
        }
        assert!((dups as f64 / n as f64 - 0.5).abs() < tol(0.5, n), "{dups}");
    }

    #[test]
    fn faulty_link_delays_reorders_and_discards_too_late() {
        let mut comm = Comm { max_lag_steps: 2, ..Comm::default() };
        comm.links.push(LinkOverride { from: 1, to: 0, delay_steps: Some(3), ..Default::default() });
        comm.links.push(LinkOverride { from: 2, to: 0, delay_steps: Some(1), ..Default::default() });
        let mut inbox = FaultyLink::new((), &comm, 0, 0, 3);
        let m = |step, sender| Readings { step, sender, ..Default::default() };
        let mut got = Vec::new();
        for step in 0..6 {
            let due = inbox.receive(step, [0.0, 0.0], &[m(step, 0), m(step, 1), m(step, 2)]);
            got.push(due.iter().map(|x| (x.step, x.sender)).collect::<Vec<_>>());
        }
        // Link 2 -> 0 arrives one step late; link 1 -> 0 three steps late = beyond the lag window.
        assert_eq!(got[0], vec![]);
        assert_eq!(got[1], vec![(0, 2)]);
        assert_eq!(got[5], vec![(4, 2)]);
        let c = inbox.counters();
        assert_eq!((c[1].sent, c[1].delivered, c[1].too_late), (6, 0, 3));
        assert_eq!((c[2].sent, c[2].delivered, c[2].delayed, c[2].delay_sum), (6, 5, 5, 5));
        assert_eq!(c[0].sent, 0, "own measurements bypass the inbox");
    }
}
