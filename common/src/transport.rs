//! The narrow interface between the step logic and whatever carries the
//! messages: iceoryx2 shared memory between processes ([`crate::ipc`]), or
//! plain queues inside one process ([`MemoryBus`]). A further backend (e.g.
//! Zenoh between hosts) implements these two traits and nothing else changes.

use crate::messages::{Control, Measurement, Plan, StepInput};
use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;

/// The world's side of a transport.
pub trait WorldLink {
    /// Transport failure.
    type Error: std::error::Error + Send + Sync + 'static;
    /// Start-up barrier: returns once every robot can receive.
    fn wait_for_robots(&mut self) -> Result<(), Self::Error>;
    /// Sends each robot its input of this step (index = robot id).
    fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), Self::Error>;
    /// Barrier: every robot's control for `step`, ordered by robot id.
    fn gather_controls(&mut self, step: u64) -> Result<Vec<Control>, Self::Error>;
}

/// One robot's side of a transport.
pub trait RobotLink {
    /// Transport failure.
    type Error: std::error::Error + Send + Sync + 'static;
    /// This step's input (`first`: the robot has not received one yet).
    fn next_input(&mut self, first: bool) -> Result<StepInput, Self::Error>;
    /// Broadcasts this robot's measurement to every robot.
    fn broadcast(&mut self, m: Measurement) -> Result<(), Self::Error>;
    /// Barrier: every peer's broadcast of `step`, ordered by sender.
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Measurement>, Self::Error>;
    /// Sends the control to the world and the plan to the peers.
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), Self::Error>;
    /// Every peer's plan made at `step`, ordered by robot. Called before this
    /// robot broadcasts at step + 1, when no peer can have planned step + 1 yet.
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, Self::Error>;
}

/// A message the in-memory bus expected but did not hold: the caller broke
/// the fixed step order.
#[derive(Debug, thiserror::Error)]
#[error("in-memory bus: {0}")]
pub struct OutOfOrder(String);

#[derive(Debug, Default)]
struct Queues {
    inputs: Vec<VecDeque<StepInput>>,
    measurements: Vec<VecDeque<Measurement>>,
    controls: VecDeque<Control>,
    plans: Vec<Plan>,
}

/// Single-process transport: queues shared by the world and the robots,
/// which must be driven in the fixed step order (inputs, every broadcast,
/// every control, gather). Never blocks.
#[derive(Debug, Clone)]
pub struct MemoryBus {
    q: Rc<RefCell<Queues>>,
    robots: usize,
}

/// The world's end of a [`MemoryBus`].
#[derive(Debug)]
pub struct MemoryWorld(MemoryBus);

/// A robot's end of a [`MemoryBus`].
#[derive(Debug)]
pub struct MemoryRobot(MemoryBus, u32);

impl MemoryBus {
    /// A bus for `robots` robots.
    pub fn new(robots: usize) -> Self {
        let q = Queues {
            inputs: vec![VecDeque::new(); robots],
            measurements: vec![VecDeque::new(); robots],
            ..Queues::default()
        };
        MemoryBus { q: Rc::new(RefCell::new(q)), robots }
    }
    /// The world's end.
    pub fn world(&self) -> MemoryWorld {
        MemoryWorld(self.clone())
    }
    /// Robot `id`'s end.
    pub fn robot(&self, id: u32) -> MemoryRobot {
        MemoryRobot(self.clone(), id)
    }
}

impl WorldLink for MemoryWorld {
    type Error = OutOfOrder;
    fn wait_for_robots(&mut self) -> Result<(), OutOfOrder> {
        Ok(())
    }
    fn send_inputs(&mut self, inputs: &[StepInput]) -> Result<(), OutOfOrder> {
        let mut q = self.0.q.borrow_mut();
        for i in inputs {
            q.inputs.get_mut(i.robot as usize).ok_or(OutOfOrder(format!("no robot {}", i.robot)))?.push_back(*i);
        }
        Ok(())
    }
    fn gather_controls(&mut self, step: u64) -> Result<Vec<Control>, OutOfOrder> {
        let mut q = self.0.q.borrow_mut();
        let mut got: Vec<Control> = q.controls.drain(..).filter(|c| c.step == step).collect();
        got.sort_by_key(|c| c.robot);
        if got.len() != self.0.robots {
            return Err(OutOfOrder(format!("{} of {} controls for step {step}", got.len(), self.0.robots)));
        }
        Ok(got)
    }
}

impl RobotLink for MemoryRobot {
    type Error = OutOfOrder;
    fn next_input(&mut self, _first: bool) -> Result<StepInput, OutOfOrder> {
        let id = self.1;
        self.0.q.borrow_mut().inputs[id as usize].pop_front().ok_or(OutOfOrder(format!("no input for robot {id}")))
    }
    fn broadcast(&mut self, m: Measurement) -> Result<(), OutOfOrder> {
        let mut q = self.0.q.borrow_mut();
        for (to, queue) in q.measurements.iter_mut().enumerate() {
            if to as u32 != self.1 {
                queue.push_back(m);
            }
        }
        Ok(())
    }
    fn gather_measurements(&mut self, step: u64) -> Result<Vec<Measurement>, OutOfOrder> {
        let mut q = self.0.q.borrow_mut();
        let mut got: Vec<Measurement> = q.measurements[self.1 as usize].drain(..).filter(|m| m.step == step).collect();
        got.sort_by_key(|m| m.sender);
        if got.len() + 1 != self.0.robots {
            return Err(OutOfOrder(format!("robot {} got {} peer measurements for step {step}", self.1, got.len())));
        }
        Ok(got)
    }
    fn send_control(&mut self, c: Control, p: Plan) -> Result<(), OutOfOrder> {
        let mut q = self.0.q.borrow_mut();
        q.controls.push_back(c);
        // Plans are published for peers and loggers; one process needs only the latest.
        q.plans.retain(|x| x.robot != p.robot);
        q.plans.push(p);
        Ok(())
    }
    fn peer_plans(&mut self, step: u64) -> Result<Vec<Plan>, OutOfOrder> {
        let q = self.0.q.borrow();
        let mut got: Vec<Plan> = q.plans.iter().filter(|p| p.step == step && p.robot != self.1).copied().collect();
        got.sort_by_key(|p| p.robot);
        Ok(got)
    }
}
