//! The per-step logic of one robot (paper Fig. 2): sense, broadcast, fuse, plan.

use crate::filter::{Estimate, FilterSettings, ParticleFilter};
use crate::info::InformationPlanner;
use crate::mpc::{BarrierSettings, MpcProblem, MpcSolution, ObstaclePrediction, RobustMpc};
use std::time::Instant;
use swarm_common::Vec2;
use swarm_common::comm::Inbox;
use swarm_common::config::{Coordination, LateFusion, Scenario};
use swarm_common::messages::{Control, MAIN_ROBOT, Measurement, Plan, StepInput, status};
use swarm_common::motion::propagate_position_cov;
use swarm_common::rng::{Purpose, stream};
use swarm_common::sensor::SensorModel;

/// What the robot plans with.
#[derive(Debug, Clone)]
enum Planner {
    /// The main robot: robust MPC towards its goal.
    Main { mpc: RobustMpc, goal: Vec2 },
    /// An observation robot: information seeking.
    Observer(InformationPlanner),
}

/// One robot's estimator and planner, driven step by step with messages.
#[derive(Debug, Clone)]
pub struct Robot {
    id: u32,
    dt: f64,
    sensor: SensorModel,
    filter: ParticleFilter,
    filter_accel_noise: f64,
    planner: Planner,
    mpc: swarm_common::config::Mpc,
    input: Option<StepInput>,
    inbox: Inbox,
    late_fusion: LateFusion,
    particle_steps: Vec<u64>,
    snapshots: Vec<(u64, Vec<[f64; 2]>)>,
    coordination: Coordination,
    /// The peers' plans of the previous step (joint information planning).
    peer_plans: Vec<Plan>,
}

/// Particles kept per snapshot for `particles.csv`.
const SNAPSHOT_PARTICLES: usize = 300;

impl Robot {
    /// Robot `id` of `scenario` (0 = main, 1.. = observers).
    pub fn new(scenario: &Scenario, id: u32) -> Self {
        let f = &scenario.filter;
        let filter = ParticleFilter::new(
            FilterSettings::from_scenario(scenario),
            stream(scenario.seed, Purpose::Filter, id as u64),
        );
        let planner = if id == MAIN_ROBOT {
            let settings = BarrierSettings {
                max_newton_iterations: scenario.mpc.max_newton_iterations,
                gap_tolerance: scenario.mpc.gap_tolerance,
                mu: 10.0,
            };
            let g = scenario.main.goal;
            Planner::Main { mpc: RobustMpc::new(settings), goal: Vec2::new(g[0], g[1]) }
        } else {
            Planner::Observer(InformationPlanner::new(
                scenario.sensor_model(),
                scenario.planner.mi_particles,
                scenario.planner.max_iterations,
            ))
        };
        Robot {
            id,
            dt: scenario.dt,
            sensor: scenario.sensor_model(),
            filter,
            filter_accel_noise: f.accel_noise,
            planner,
            mpc: scenario.mpc.clone(),
            input: None,
            inbox: Inbox::new(&scenario.comm, scenario.seed, id, scenario.robot_count()),
            late_fusion: scenario.comm.late_fusion,
            particle_steps: if id == MAIN_ROBOT { scenario.output.particle_steps.clone() } else { Vec::new() },
            snapshots: Vec::new(),
            coordination: scenario.planner.coordination,
            peer_plans: Vec::new(),
        }
    }

    /// `particles.csv` (step, px, py) of the particle snapshots taken so far, if any.
    pub fn particles_csv(&self) -> Option<String> {
        if self.snapshots.is_empty() {
            return None;
        }
        let mut csv = String::from("step,px,py\n");
        for (step, ps) in &self.snapshots {
            for p in ps {
                csv.push_str(&format!("{step},{},{}\n", p[0], p[1]));
            }
        }
        Some(csv)
    }

    /// This robot's id.
    pub fn id(&self) -> u32 {
        self.id
    }

    /// Whether this robot plans with its peers' plans (call
    /// [`Robot::set_peer_plans`] each step before [`Robot::sense`] if so).
    pub fn wants_peer_plans(&self) -> bool {
        self.coordination == Coordination::Joint && self.id != MAIN_ROBOT
    }

    /// The peers' plans of the previous step, for joint information planning.
    pub fn set_peer_plans(&mut self, plans: Vec<Plan>) {
        self.peer_plans = plans;
    }

    /// Phase 1 of a step: takes the world's input and returns the
    /// measurement to broadcast to every other robot.
    pub fn sense(&mut self, input: &StepInput) -> Measurement {
        self.input = Some(*input);
        input.measurement
    }

    /// Phase 2 of a step: passes the peers' broadcasts of this step through
    /// the simulated links, fuses the own measurement and every peer
    /// measurement due now (ordered by step taken and sender, whatever order
    /// they arrived in), then plans. Returns the control for the world and
    /// the plan for the peers.
    pub fn act(&mut self, received: &[Measurement]) -> (Control, Plan) {
        let input = self.input.take().expect("act() called before sense()");
        let peers = self.inbox.receive(input.step, input.position, received);
        let own = input.measurement;
        if self.filter.is_initialized() {
            self.filter.predict(self.dt);
            self.filter.update(&own, &self.sensor);
        } else {
            self.filter.initialize(&own, &self.sensor);
        }
        for m in &peers {
            let lag = match self.late_fusion {
                LateFusion::AtMeasurementTime => (input.step - m.step) as usize,
                LateFusion::AsCurrent => 0,
            };
            self.filter.update_lagged(m, &self.sensor, lag);
        }
        let estimate = self.filter.estimate();
        if self.particle_steps.contains(&input.step) {
            let ps = self.filter.subsample(SNAPSHOT_PARTICLES.min(self.filter.particles().len()));
            self.snapshots.push((input.step, ps.iter().map(|p| [p[0], p[1]]).collect()));
        }
        let prob = self.problem(&input, &estimate);
        let started = Instant::now();
        let sol: MpcSolution = match &mut self.planner {
            Planner::Main { mpc, goal } => mpc.plan(&prob, *goal),
            Planner::Observer(p) => {
                let hyp = self.filter.subsample(p.mi_particles());
                // A plan made at step t-1 covers steps t..; horizon step k of this plan is its entry k.
                let peers: Vec<Vec<Vec2>> = self
                    .peer_plans
                    .iter()
                    .filter(|q| q.len > 1)
                    .map(|q| q.positions[1..q.len as usize].iter().map(|x| Vec2::new(x[0], x[1])).collect())
                    .collect();
                p.plan(&prob, &hyp, &peers)
            }
        };
        let solve_us = started.elapsed().as_secs_f64() * 1e6;
        self.filter.resample_if_needed();
        let c = &estimate.cov;
        let control = Control {
            step: input.step,
            robot: self.id,
            status: if sol.controls.is_empty() { status::NONE } else { sol.status.code() },
            accel: sol.controls.first().map_or([0.0; 2], |u| [u.x, u.y]),
            estimate_mean: estimate.mean,
            estimate_cov: [c[(0, 0)], c[(0, 1)], c[(1, 1)]],
            iterations: sol.iterations as u32,
            fused: 1 + peers.len() as u32,
            solve_us,
            links: self.inbox.counters(),
        };
        let mut plan = Plan { step: input.step, robot: self.id, len: sol.positions.len() as u32, ..Plan::default() };
        for (dst, p) in plan.positions.iter_mut().zip(&sol.positions) {
            *dst = [p.x, p.y];
        }
        (control, plan)
    }

    /// The MPC instance for this step: own state and the obstacle forecast
    /// from the estimate pushed through the motion model with process noise.
    fn problem(&self, input: &StepInput, e: &Estimate) -> MpcProblem {
        let (pp, pv, vv) = e.blocks();
        let obstacle = (1..=self.mpc.horizon)
            .map(|k| ObstaclePrediction {
                mean: e.position() + e.velocity() * (k as f64 * self.dt),
                cov: propagate_position_cov(pp, pv, vv, k, self.dt, self.filter_accel_noise),
            })
            .collect();
        MpcProblem {
            dt: self.dt,
            safe_distance: self.mpc.safe_distance,
            alpha: self.mpc.alpha,
            v_max: self.mpc.v_max,
            a_max: self.mpc.a_max,
            position: Vec2::new(input.position[0], input.position[1]),
            velocity: Vec2::new(input.velocity[0], input.velocity[1]),
            obstacle,
        }
    }
}
