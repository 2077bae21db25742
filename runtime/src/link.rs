//! The narrow interface between the step logic and whatever carries the
//! messages: blocking queues between threads of one process ([`MemoryBus`]),
//! iceoryx2 shared memory between processes ([`crate::ipc`]), or Zenoh
//! between hosts ([`crate::zenoh_link`]). Each implements these two traits and
//! nothing else changes. Simulated link faults are a layer above any transport
//! ([`FaultyLink`], whose model is in `swarm-common`).

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use swarm_common::comm::FaultyLink;
use swarm_common::messages::{Control, Plan, Readings, RobotInput, StepInput};

/// The world's side of a transport.
pub trait WorldLink {
    /// Transport failure.
    type Error: std::error::Error + Send + Sync + 'static;
    /// Start-up barrier: returns once every robot can receive.
    fn wait_for_robots(&mut self) -> Result<(), Self::Error>;
    /// Sends each robot its input of this step (index = robot id).
    fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), Self::Error>;
    /// Tells every robot the episode ended at `step`.
    fn end_episode(&mut self, step: u64) -> Result<(), Self::Error>;
    /// Barrier: every live robot's control for `step`, ordered by robot id,
    /// or the [`Stall`] that stopped it (controls already received are kept
    /// for the next call).
    fn gather_controls(&mut self, step: u64) -> Result<Gathered, Self::Error>;
    /// Drops `robots` from the swarm at `step`: their controls and
    /// measurements are no longer waited for, and every other robot is told
    /// ([`RobotInput::PeerLost`]) so its own waits stop expecting them.
    fn drop_robots(&mut self, step: u64, robots: &[u32]) -> Result<(), Self::Error>;
}

/// A world transport that can also wait by the wall clock (`runtime.clock = "wall"`).
pub trait DeadlineLink: WorldLink {
    /// Waits until every live robot's control for `step` has arrived or `deadline`
    /// passes, whichever is first. Returns every control of a live robot that arrived
    /// for `step` or an earlier one (late ones included), or the [`Stall`] of robots
    /// known to have ended (their process or host is gone).
    fn gather_controls_by(&mut self, step: u64, deadline: std::time::Instant) -> Result<Gathered, Self::Error>;
}

/// Why a robot known to have ended is lost, in every transport: one process's thread, a
/// robot's process (iceoryx2, Zenoh) or its host (Zenoh).
pub const ENDED: &str = "it ended (its thread, process or host went away)";

/// What a control barrier found.
#[derive(Debug, Clone, PartialEq)]
pub enum Gathered {
    /// Every live robot's control, ordered by robot id.
    All(Vec<Control>),
    /// Some robots did not answer.
    Stalled(Stall),
}

impl Gathered {
    /// The controls, or the stall as an error.
    pub fn all(self) -> Result<Vec<Control>, Stall> {
        match self {
            Gathered::All(c) => Ok(c),
            Gathered::Stalled(s) => Err(s),
        }
    }
}

/// Robots that did not send their control of a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Stall {
    /// The step.
    pub step: u64,
    /// Robots whose control is missing, ascending.
    pub missing: Vec<u32>,
    /// Those of them that did not broadcast their measurement of the step either.
    pub silent: Vec<u32>,
    /// Those of them known to have ended (their thread or process is gone).
    pub gone: Vec<u32>,
    /// What ended the wait, e.g. `barrier timed out after 5000 ms`.
    pub why: String,
}

impl Stall {
    /// The robots to blame: those known to have ended; else the missing ones
    /// that did not broadcast this step (the others are waiting for their
    /// measurement); else, when every missing robot broadcast, all of them
    /// (each stopped after broadcasting).
    pub fn lost(&self) -> Vec<u32> {
        [&self.gone, &self.silent, &self.missing].into_iter().find(|l| !l.is_empty()).cloned().unwrap_or_default()
    }
}

/// Names the robots known to have ended when there are any (the others were waiting for them),
/// else every robot whose control is missing.
impl std::fmt::Display for Stall {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.gone.as_slice() {
            [] => write!(f, "{} at step {} (controls): no message from {}", self.why, self.step, names(&self.missing)),
            gone => write!(f, "{}: {} at step {} (controls)", names(gone), self.why, self.step),
        }
    }
}

impl std::error::Error for Stall {}

fn names(ids: &[u32]) -> String {
    ids.iter().map(|i| format!("agent-{i}")).collect::<Vec<_>>().join(", ")
}

/// One robot's side of a transport.
pub trait RobotLink {
    /// Transport failure.
    type Error: std::error::Error + Send + Sync + 'static;
    /// Waits for the world's next message: this step's input or the end of the episode.
    fn next_input(&mut self) -> Result<RobotInput, Self::Error>;
    /// Broadcasts this robot's measurement to every robot.
    fn broadcast(&mut self, m: Readings) -> Result<(), Self::Error>;
    /// Barrier: every peer's broadcast of `step`, ordered by sender.
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, Self::Error>;
    /// Sends the control to the world and the plan to the peers.
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), Self::Error>;
    /// Every peer's plan made at `step`, ordered by robot. Called before this
    /// robot broadcasts at step + 1, when no peer can have planned step + 1 yet.
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, Self::Error>;
}

impl<L: RobotLink + ?Sized> RobotLink for &mut L {
    type Error = L::Error;
    fn next_input(&mut self) -> Result<RobotInput, L::Error> {
        (**self).next_input()
    }
    fn broadcast(&mut self, m: Readings) -> Result<(), L::Error> {
        (**self).broadcast(m)
    }
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, L::Error> {
        (**self).gather_measurements(step)
    }
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), L::Error> {
        (**self).send_control(c, p)
    }
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, L::Error> {
        (**self).peer_plans(step)
    }
}

/// A participant of the in-memory bus left before sending what another waits for.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The participant's end was dropped (its thread ended or failed).
    #[error("in-memory bus: {who} left before sending {what}")]
    Departed {
        /// `world` or `agent-<id>`.
        who: String,
        /// What was waited for.
        what: String,
    },
    /// A message for a robot id the bus does not have.
    #[error("in-memory bus: no robot {0}")]
    NoRobot(u32),
}

#[derive(Debug, Default)]
struct Queues {
    inputs: Vec<Vec<RobotInput>>,
    measurements: Vec<Vec<Readings>>,
    controls: Vec<Control>,
    /// The plans of the last two steps (a peer reads step t's while step t + 1's arrive).
    plans: Vec<Plan>,
    /// Ends dropped so far: robots by id, the world last.
    departed: Vec<bool>,
    /// The step each robot was dropped from the swarm at (by id). A peer's
    /// plans made before that step still count, however late a reader asks:
    /// the drop races with the reads, the plans' fate must not.
    lost: Vec<Option<u64>>,
    /// The last step each robot broadcast (by id).
    broadcast: Vec<Option<u64>>,
}

#[derive(Debug)]
struct Shared {
    q: Mutex<Queues>,
    changed: Condvar,
    robots: usize,
}

/// Single-process transport: the world and every robot on threads of their
/// own, exchanging the same message values as the iceoryx2 transport through
/// queues guarded by one mutex. Every wait blocks on a condition variable
/// (no spinning). The world's control barrier reports a robot that dropped
/// its end as a stall at once; a robot waiting for a departed peer waits for
/// the world's verdict (the peer dropped, or the world gone), so a failed
/// thread never leaves the others hanging.
/// Results do not depend on thread timing: every gather returns its messages
/// ordered by sender.
#[derive(Debug, Clone)]
pub struct MemoryBus(Arc<Shared>);

/// The world's end of a [`MemoryBus`].
#[derive(Debug)]
pub struct MemoryWorld(MemoryBus);

/// A robot's end of a [`MemoryBus`].
#[derive(Debug)]
pub struct MemoryRobot(MemoryBus, u32);

fn name(idx: usize, robots: usize) -> String {
    if idx == robots { "world".into() } else { format!("agent-{idx}") }
}

impl MemoryBus {
    /// A bus for `robots` robots.
    pub fn new(robots: usize) -> Self {
        let q = Queues {
            inputs: vec![Vec::new(); robots],
            measurements: vec![Vec::new(); robots],
            departed: vec![false; robots + 1],
            lost: vec![None; robots],
            broadcast: vec![None; robots],
            ..Queues::default()
        };
        MemoryBus(Arc::new(Shared { q: Mutex::new(q), changed: Condvar::new(), robots }))
    }
    /// The world's end.
    pub fn world(&self) -> MemoryWorld {
        MemoryWorld(self.clone())
    }
    /// Robot `id`'s end.
    pub fn robot(&self, id: u32) -> MemoryRobot {
        MemoryRobot(self.clone(), id)
    }

    fn lock(&self) -> MutexGuard<'_, Queues> {
        // A thread that panicked while holding the lock left the queues as they
        // were between two pushes; the others still see its departure.
        self.0.q.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn notify(&self) {
        self.0.changed.notify_all();
    }

    /// Blocks until `ready` returns `Some`, or fails when one of the
    /// participants `waited_for` returns (by index) has departed.
    fn wait<T>(&self, what: &str, mut ready: impl FnMut(&mut Queues) -> Result<T, Vec<usize>>) -> Result<T, BusError> {
        let mut q = self.lock();
        loop {
            match ready(&mut q) {
                Ok(v) => return Ok(v),
                Err(missing) => {
                    if let Some(&gone) = missing.iter().find(|&&i| q.departed[i]) {
                        return Err(BusError::Departed { who: name(gone, self.0.robots), what: what.into() });
                    }
                }
            }
            q = self.0.changed.wait(q).unwrap_or_else(|e| e.into_inner());
        }
    }

    fn depart(&self, idx: usize) {
        self.lock().departed[idx] = true;
        self.notify();
    }
}

impl Drop for MemoryWorld {
    fn drop(&mut self) {
        self.0.depart(self.0.0.robots);
    }
}

impl Drop for MemoryRobot {
    fn drop(&mut self) {
        self.0.depart(self.1 as usize);
    }
}

impl WorldLink for MemoryWorld {
    type Error = BusError;
    fn wait_for_robots(&mut self) -> Result<(), BusError> {
        Ok(())
    }
    fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), BusError> {
        {
            let mut q = self.0.lock();
            for i in inputs {
                q.inputs.get_mut(i.robot as usize).ok_or(BusError::NoRobot(i.robot))?.push(RobotInput::Step(*i));
            }
        }
        self.0.notify();
        Ok(())
    }
    fn end_episode(&mut self, step: u64) -> Result<(), BusError> {
        self.0.lock().inputs.iter_mut().for_each(|q| q.push(RobotInput::EndOfEpisode { step }));
        self.0.notify();
        Ok(())
    }
    fn gather_controls(&mut self, step: u64) -> Result<Gathered, BusError> {
        let n = self.0.0.robots;
        let mut q = self.0.lock();
        loop {
            q.controls.retain(|c| c.step >= step);
            let missing: Vec<u32> = (0..n)
                .filter(|&r| q.lost[r].is_none() && !q.controls.iter().any(|c| c.step == step && c.robot as usize == r))
                .map(|r| r as u32)
                .collect();
            if missing.is_empty() {
                let lost = q.lost.clone();
                let (mut got, rest): (Vec<Control>, Vec<Control>) =
                    q.controls.drain(..).partition(|c| c.step == step && lost[c.robot as usize].is_none());
                q.controls = rest;
                got.sort_by_key(|c| c.robot);
                return Ok(Gathered::All(got));
            }
            // A departed robot will never answer: no need to wait for a timeout.
            let gone: Vec<u32> = missing.iter().copied().filter(|&r| q.departed[r as usize]).collect();
            if !gone.is_empty() {
                let silent = missing.iter().copied().filter(|&r| q.broadcast[r as usize] != Some(step)).collect();
                // The same words for each robot, however many left together, in every transport.
                let why = ENDED.to_string();
                return Ok(Gathered::Stalled(Stall { step, missing, silent, gone, why }));
            }
            q = self.0.0.changed.wait(q).unwrap_or_else(|e| e.into_inner());
        }
    }
    fn drop_robots(&mut self, step: u64, robots: &[u32]) -> Result<(), BusError> {
        {
            let mut q = self.0.lock();
            for &r in robots {
                q.lost.get_mut(r as usize).ok_or(BusError::NoRobot(r))?.get_or_insert(step);
            }
            for (to, inputs) in q.inputs.iter_mut().enumerate() {
                inputs.extend(
                    robots.iter().filter(|&&r| r as usize != to).map(|&robot| RobotInput::PeerLost { step, robot }),
                );
            }
        }
        self.0.notify();
        Ok(())
    }
}

impl RobotLink for MemoryRobot {
    type Error = BusError;
    fn next_input(&mut self) -> Result<RobotInput, BusError> {
        let (id, world) = (self.1 as usize, self.0.0.robots);
        self.0.wait("an input", |q| {
            // The bus itself keeps track of lost peers: a PeerLost needs no action here.
            while q.inputs[id].first().is_some_and(|i| matches!(i, RobotInput::PeerLost { .. })) {
                q.inputs[id].remove(0);
            }
            if q.inputs[id].is_empty() { Err(vec![world]) } else { Ok(q.inputs[id].remove(0)) }
        })
    }
    fn broadcast(&mut self, m: Readings) -> Result<(), BusError> {
        {
            let mut q = self.0.lock();
            q.broadcast[self.1 as usize] = Some(m.step);
            for (to, queue) in q.measurements.iter_mut().enumerate() {
                if to as u32 != self.1 {
                    queue.push(m);
                }
            }
        }
        self.0.notify();
        Ok(())
    }
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, BusError> {
        let (me, n) = (self.1 as usize, self.0.0.robots);
        self.0.wait(&format!("its measurement of step {step}"), |q| {
            let mine = &mut q.measurements[me];
            mine.retain(|m| m.step >= step);
            let lost = &q.lost;
            let missing = (0..n).any(|r| {
                r != me && lost[r].is_none() && !mine.iter().any(|m| m.step == step && m.sender as usize == r)
            });
            if missing {
                // A peer that left is the world's to drop (or to end the run over): wait for its word.
                return Err(vec![n]);
            }
            let (mut got, rest): (Vec<Readings>, Vec<Readings>) = mine.drain(..).partition(|m| m.step == step);
            *mine = rest;
            got.sort_by_key(|m| m.sender);
            Ok(got)
        })
    }
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), BusError> {
        {
            let mut q = self.0.lock();
            q.controls.push(c);
            q.plans.retain(|x| x.robot != p.robot || x.step + 1 >= p.step);
            q.plans.push(p);
        }
        self.0.notify();
        Ok(())
    }
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, BusError> {
        let q = self.0.lock();
        let mut got: Vec<Plan> = q
            .plans
            .iter()
            .filter(|p| p.step == step && p.robot != self.1 && q.lost[p.robot as usize].is_none_or(|at| p.step < at))
            .copied()
            .collect();
        got.sort_by_key(|p| p.robot);
        Ok(got)
    }
}

impl<L: RobotLink> RobotLink for FaultyLink<L> {
    type Error = L::Error;
    fn next_input(&mut self) -> Result<RobotInput, L::Error> {
        let input = self.inner_mut().next_input()?;
        if let RobotInput::Step(s) = &input {
            self.moved_to(s.position);
        }
        Ok(input)
    }
    fn broadcast(&mut self, m: Readings) -> Result<(), L::Error> {
        self.inner_mut().broadcast(m)
    }
    /// The peers' messages due at `step` after the link faults: late ones of
    /// earlier steps included, lost ones and this step's delayed ones not.
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Readings>, L::Error> {
        let got = self.inner_mut().gather_measurements(step)?;
        Ok(self.receive(step, self.position(), &got))
    }
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), L::Error> {
        self.inner_mut().send_control(c, p)
    }
    /// The newest plan of each peer the links delivered by step + 1 (the
    /// plans of `step` when nothing was lost or delayed).
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, L::Error> {
        let got = self.inner_mut().peer_plans(step)?;
        Ok(self.receive_plans(step, self.previous_position(), &got))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A robot that answers every step: broadcasts, gathers (`check` sees the
    /// step and the peers' senders), sends a control.
    fn echo_robot(mut link: MemoryRobot, id: u32, check: impl Fn(u64, &[u32])) {
        while let RobotInput::Step(input) = link.next_input().unwrap() {
            link.broadcast(Readings { step: input.step, sender: id, ..Default::default() }).unwrap();
            let senders: Vec<u32> = link.gather_measurements(input.step).unwrap().iter().map(|m| m.sender).collect();
            check(input.step, &senders);
            let c = Control { step: input.step, robot: id, ..Default::default() };
            link.send_control(c, Plan { step: input.step, robot: id, ..Plan::default() }).unwrap();
        }
    }

    #[test]
    fn robots_on_threads_see_each_step_in_sender_order() {
        let n = 4;
        let bus = MemoryBus::new(n);
        std::thread::scope(|scope| {
            for id in 0..n as u32 {
                let link = bus.robot(id);
                scope.spawn(move || {
                    echo_robot(link, id, |_, senders| {
                        assert_eq!(senders, (0..n as u32).filter(|&r| r != id).collect::<Vec<_>>());
                    })
                });
            }
            let mut world = bus.world();
            for step in 0..30 {
                let inputs: Vec<StepInput> =
                    (0..n as u32).map(|robot| StepInput { step, robot, ..Default::default() }).collect();
                world.send_inputs(&inputs).unwrap();
                let c = world.gather_controls(step).unwrap().all().unwrap();
                assert_eq!(c.iter().map(|c| c.robot).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
            }
            world.end_episode(30).unwrap();
        });
    }

    #[test]
    fn a_departed_robot_stalls_the_world_naming_it_and_a_departed_world_fails_the_robots() {
        let bus = MemoryBus::new(2);
        let mut world = bus.world();
        let mut r0 = bus.robot(0);
        drop(bus.robot(1));
        world.send_inputs(&[StepInput::default(), StepInput { robot: 1, ..Default::default() }]).unwrap();
        assert!(matches!(r0.next_input().unwrap(), RobotInput::Step(_)));
        r0.broadcast(Readings::default()).unwrap();
        r0.send_control(Control::default(), Plan::default()).unwrap();
        let Gathered::Stalled(stall) = world.gather_controls(0).unwrap() else { panic!("no stall") };
        assert_eq!((stall.missing.clone(), stall.lost()), (vec![1], vec![1]));
        assert!(stall.to_string().contains("agent-1") && stall.to_string().contains("step 0"), "{stall}");
        drop(world);
        let e = r0.next_input().unwrap_err().to_string();
        assert!(e.contains("world"), "{e}");
    }

    #[test]
    fn a_dropped_robots_plans_from_before_its_drop_count_however_late_a_peer_reads_them() {
        let bus = MemoryBus::new(3);
        let mut world = bus.world();
        let (mut r0, mut r2) = (bus.robot(0), bus.robot(2));
        let plan = |step, robot| Plan { step, robot, ..Plan::default() };
        r2.send_control(Control { step: 4, robot: 2, ..Default::default() }, plan(4, 2)).unwrap();
        r2.send_control(Control { step: 5, robot: 2, ..Default::default() }, plan(5, 2)).unwrap();
        // Robot 2 is dropped at step 5 before robot 0 reads the plans of step 4
        // (in a run, robot 0 may read them before or after the drop: same answer).
        world.drop_robots(5, &[2]).unwrap();
        assert_eq!(r0.peer_plans(4).unwrap(), vec![plan(4, 2)], "made before the drop");
        assert_eq!(r0.peer_plans(5).unwrap(), vec![], "made at the drop step");
        // A second drop of the same robot does not move its step.
        world.drop_robots(6, &[2]).unwrap();
        assert_eq!(r0.peer_plans(4).unwrap(), vec![plan(4, 2)]);
    }

    #[test]
    fn a_dropped_robot_is_no_longer_waited_for() {
        let bus = MemoryBus::new(3);
        std::thread::scope(|scope| {
            for id in 0..2u32 {
                let link = bus.robot(id);
                scope.spawn(move || {
                    echo_robot(link, id, |step, senders| {
                        let expected = if step == 0 { 2 } else { 1 };
                        assert_eq!(senders.len(), expected, "step {step}: {senders:?}");
                    })
                });
            }
            let mut world = bus.world();
            let mut r2 = bus.robot(2);
            let inputs = |step: u64, n: u32| {
                (0..n).map(|robot| StepInput { step, robot, ..Default::default() }).collect::<Vec<_>>()
            };
            world.send_inputs(&inputs(0, 3)).unwrap();
            assert!(matches!(r2.next_input().unwrap(), RobotInput::Step(_)));
            r2.broadcast(Readings { step: 0, sender: 2, ..Default::default() }).unwrap();
            r2.send_control(Control { step: 0, robot: 2, ..Default::default() }, Plan::default()).unwrap();
            assert_eq!(world.gather_controls(0).unwrap().all().unwrap().len(), 3);
            // Robot 2 fails at step 1 before broadcasting: robots 0 and 1 wait for it until it is dropped.
            world.send_inputs(&inputs(1, 3)).unwrap();
            assert!(matches!(r2.next_input().unwrap(), RobotInput::Step(_)));
            drop(r2);
            let Gathered::Stalled(stall) = world.gather_controls(1).unwrap() else { panic!("no stall") };
            assert_eq!(stall.lost(), vec![2]);
            world.drop_robots(1, &[2]).unwrap();
            let c = world.gather_controls(1).unwrap().all().unwrap();
            assert_eq!(c.iter().map(|c| c.robot).collect::<Vec<_>>(), vec![0, 1]);
            for step in 2..5 {
                world.send_inputs(&inputs(step, 2)).unwrap();
                assert_eq!(world.gather_controls(step).unwrap().all().unwrap().len(), 2);
            }
            world.end_episode(5).unwrap();
        });
    }
}
