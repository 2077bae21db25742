//! Ground truth of the simulation: robot dynamics, the obstacle's motion and
//! sensor noise, plus the episode record (trajectory and summary statistics).
//!
//! [`World`] consumes and produces only message values, so it runs unchanged
//! in the single-process simulator and in its own OS process.

pub mod episode;
pub mod record;

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use swarm_common::Vec2;
use swarm_common::config::Scenario;
use swarm_common::messages::{Control, MAIN_ROBOT, Measurement, StepInput};
use swarm_common::motion::{ObstacleModel, double_integrator, saturate};
use swarm_common::rng::{Purpose, stream};
use swarm_common::sensor::SensorModel;

/// Errors in driving the world.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WorldError {
    /// A control for the wrong step or robot, or one missing.
    #[error("expected a control from robot {robot} for step {step}, got {got}")]
    BadControl {
        /// Robot whose control was expected.
        robot: u32,
        /// Current step.
        step: u64,
        /// What arrived instead.
        got: String,
    },
}

/// True state of one robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotTruth {
    /// Position, m.
    pub position: Vec2,
    /// Velocity, m/s.
    pub velocity: Vec2,
}

/// The simulated world.
#[derive(Debug, Clone)]
pub struct World {
    dt: f64,
    v_max: f64,
    a_max: f64,
    step: u64,
    robots: Vec<RobotTruth>,
    obstacle: RobotTruth,
    /// The obstacle's true motion.
    obstacle_model: ObstacleModel,
    /// Each robot's sensor, by robot id.
    sensors: Vec<SensorModel>,
    sensor_rngs: Vec<ChaCha8Rng>,
    obstacle_rng: ChaCha8Rng,
    /// Times a commanded acceleration or a resulting speed was clipped.
    pub saturations: u64,
    /// Robots dropped from the swarm (by id): they stop where they are.
    lost: Vec<bool>,
}

impl World {
    /// The initial world of `scenario`.
    pub fn new(s: &Scenario) -> Self {
        let v = |a: [f64; 2]| Vec2::new(a[0], a[1]);
        let mut robots = vec![RobotTruth { position: v(s.main.start), velocity: v(s.main.velocity) }];
        robots.extend(s.observers.iter().map(|o| RobotTruth { position: v(o.start), velocity: v(o.velocity) }));
        World {
            dt: s.dt,
            v_max: s.mpc.v_max,
            a_max: s.mpc.a_max,
            step: 0,
            sensor_rngs: (0..robots.len()).map(|i| stream(s.seed, Purpose::SensorNoise, i as u64)).collect(),
            robots,
            obstacle: RobotTruth { position: v(s.obstacle.position), velocity: v(s.obstacle.velocity) },
            obstacle_model: ObstacleModel { accel_std: s.obstacle.accel_noise },
            sensors: s.sensors(),
            obstacle_rng: stream(s.seed, Purpose::ObstacleMotion, 0),
            saturations: 0,
            lost: vec![false; 1 + s.observers.len()],
        }
    }

    /// Current step.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// True robot states (index = robot id).
    pub fn robots(&self) -> &[RobotTruth] {
        &self.robots
    }

    /// True obstacle state.
    pub fn obstacle(&self) -> RobotTruth {
        self.obstacle
    }

    /// Drops `robot` from the swarm: from now on it stands still where it is,
    /// gets no input and sends no control.
    pub fn lose(&mut self, robot: u32) {
        if let Some(l) = self.lost.get_mut(robot as usize) {
            *l = true;
            self.robots[robot as usize].velocity = Vec2::zeros();
        }
    }

    /// Whether `robot` was dropped.
    pub fn is_lost(&self, robot: u32) -> bool {
        self.lost.get(robot as usize).copied().unwrap_or(false)
    }

    /// Each live robot's own state and own noisy measurement for the current
    /// step. A lost robot's noise is still drawn (and discarded), so losing
    /// one robot never shifts another's stream.
    pub fn step_inputs(&mut self) -> Vec<StepInput> {
        let step = self.step;
        let target = self.obstacle.position;
        self.robots
            .iter()
            .zip(self.sensor_rngs.iter_mut())
            .zip(&self.sensors)
            .enumerate()
            .map(|(i, ((r, rng), sensor))| {
                let a: f64 = rng.sample(StandardNormal);
                let b: f64 = rng.sample(StandardNormal);
                StepInput {
                    step,
                    robot: i as u32,
                    reserved: 0,
                    position: [r.position.x, r.position.y],
                    velocity: [r.velocity.x, r.velocity.y],
                    measurement: Measurement {
                        step,
                        sender: i as u32,
                        kind: sensor.kind.code(),
                        sensor_position: [r.position.x, r.position.y],
                        value: sensor.sample(r.position, target, a, b),
                    },
                }
            })
            .filter(|i| !self.lost[i.robot as usize])
            .collect()
    }

    /// Applies one control per live robot (ordered by robot id), saturating
    /// them to the limits, moves the obstacle, and advances to the next step.
    pub fn apply(&mut self, controls: &[Control]) -> Result<(), WorldError> {
        let mut given = controls.iter();
        for (i, r) in self.robots.iter_mut().enumerate() {
            if self.lost[i] {
                continue;
            }
            let next = given.next();
            let c =
                next.filter(|c| c.robot == i as u32 && c.step == self.step).ok_or_else(|| WorldError::BadControl {
                    robot: i as u32,
                    step: self.step,
                    got: next.map_or("nothing".into(), |c| format!("robot {} step {}", c.robot, c.step)),
                })?;
            let (u, clipped_u) = saturate(Vec2::new(c.accel[0], c.accel[1]), self.a_max);
            let u = if u.x.is_finite() && u.y.is_finite() { u } else { Vec2::zeros() };
            let (p, v) = double_integrator(r.position, r.velocity, u, self.dt);
            let (v, clipped_v) = saturate(v, self.v_max);
            self.saturations += u64::from(clipped_u) + u64::from(clipped_v);
            *r = RobotTruth { position: p, velocity: v };
        }
        let noise = [self.obstacle_rng.sample(StandardNormal), self.obstacle_rng.sample(StandardNormal)];
        let (p, v) = (self.obstacle.position, self.obstacle.velocity);
        let o = self.obstacle_model.propagate(&[p.x, p.y, v.x, v.y], noise, self.dt);
        self.obstacle = RobotTruth { position: Vec2::new(o[0], o[1]), velocity: Vec2::new(o[2], o[3]) };
        self.step += 1;
        Ok(())
    }

    /// Whether the episode is over: the main robot is within `goal_tolerance`
    /// of its goal, or the step limit is reached.
    pub fn episode_over(&self, s: &Scenario) -> bool {
        let goal = Vec2::new(s.main.goal[0], s.main.goal[1]);
        (self.robots[MAIN_ROBOT as usize].position - goal).norm() <= s.goal_tolerance || self.step >= s.max_steps
    }

    /// Distance from the main robot to the obstacle, m.
    pub fn main_distance(&self) -> f64 {
        (self.robots[MAIN_ROBOT as usize].position - self.obstacle.position).norm()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn control(step: u64, robot: u32, a: [f64; 2]) -> Control {
        Control { step, robot, accel: a, ..Control::default() }
    }

    #[test]
    fn robots_follow_the_double_integrator_and_limits_are_enforced() {
        let mut s = Scenario::default();
        s.obstacle.accel_noise = 0.0;
        let mut w = World::new(&s);
        w.step_inputs();
        w.apply(&[control(0, 0, [-10.0, 0.0])]).unwrap();
        let r = w.robots()[0];
        assert!((r.position - Vec2::new(150.0 - 0.05, 0.0)).norm() < 1e-12);
        assert!((r.velocity - Vec2::new(-1.0, 0.0)).norm() < 1e-12);
        assert_eq!(w.saturations, 0);
        // Over-limit accelerations are clipped and counted; speed never exceeds v_max.
        for step in 1..40 {
            w.step_inputs();
            w.apply(&[control(step, 0, [-400.0, 0.0])]).unwrap();
            assert!(w.robots()[0].velocity.norm() <= 40.0 + 1e-9);
        }
        assert!(w.saturations >= 39);
        // The obstacle moves at constant velocity without noise.
        assert!((w.obstacle().position - Vec2::new(75.0, -20.0 + 8.0 * 4.0)).norm() < 1e-9);
    }

    #[test]
    fn wrong_control_is_an_error_naming_robot_and_step() {
        let mut w = World::new(&Scenario::default());
        let e = w.apply(&[control(3, 0, [0.0, 0.0])]).unwrap_err();
        assert!(e.to_string().contains("robot 0 for step 0"), "{e}");
    }

    #[test]
    fn measurements_are_seeded_per_robot() {
        let mut s = Scenario::default();
        s.observers.push(Default::default());
        let a = World::new(&s).step_inputs();
        let b = World::new(&s).step_inputs();
        assert_eq!(a, b);
        s.seed = 1;
        let c = World::new(&s).step_inputs();
        assert_ne!(a[0].measurement.value, c[0].measurement.value);
        // Removing the observer leaves the main robot's noise unchanged.
        s.seed = 0;
        s.observers.clear();
        assert_eq!(World::new(&s).step_inputs()[0], a[0]);
    }
}
