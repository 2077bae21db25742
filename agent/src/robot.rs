//! The per-step logic of one robot (paper Fig. 2): sense, broadcast, fuse, plan.

use crate::filter::{Estimate, ParticleFilter, Reading};
use crate::info::InformationPlanner;
use crate::mpc::{BarrierSettings, Margin, MpcProblem, MpcSolution, ObstaclePrediction, RobustMpc};
use crate::problem::ProblemJson;
use swarm_common::Vec2;
use swarm_common::config::{Coordination, LateFusion, Scenario, StepSelection};
use swarm_common::messages::{Control, MAIN_ROBOT, Measurement, Plan, StepInput};
use swarm_common::motion::ObstacleModel;
use swarm_common::rng::{Purpose, stream};
use swarm_common::sensor::{SensorKind, SensorModel};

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
    /// Every robot's sensor by robot id: a peer's reading is weighed with the
    /// noise of the sensor that took it.
    sensors: Vec<SensorModel>,
    filter: ParticleFilter,
    /// The obstacle's motion as this robot's filter assumes it.
    obstacle_model: ObstacleModel,
    planner: Planner,
    mpc: swarm_common::config::Mpc,
    input: Option<StepInput>,
    late_fusion: LateFusion,
    /// Oldest measurement the filter can still fuse at its time, steps.
    max_lag: u64,
    /// (step, sender) of the peer measurements fused within the lag window:
    /// a network may deliver one twice, the filter must see it once.
    fused_recently: Vec<(u64, u32)>,
    particle_steps: Vec<u64>,
    snapshots: Vec<(u64, Vec<[f64; 2]>)>,
    /// Steps whose MPC instance is recorded (main robot only).
    mpc_steps: StepSelection,
    mpc_instances: Vec<(u64, ProblemJson)>,
    coordination: Coordination,
    /// The newest plan delivered from each peer (joint information planning).
    peer_plans: Vec<Plan>,
}

/// Particles kept per snapshot for `particles.csv`.
const SNAPSHOT_PARTICLES: usize = 300;

impl Robot {
    /// Robot `id` of `scenario` (0 = main, 1.. = observers).
    pub fn new(scenario: &Scenario, id: u32) -> Self {
        let f = &scenario.filter;
        // History long enough for the scenario's late-measurement window.
        let filter = ParticleFilter::new(
            scenario.filter,
            scenario.comm.max_lag_steps as usize,
            stream(scenario.seed, Purpose::Filter, id as u64),
        );
        let planner = if id == MAIN_ROBOT {
            let settings = BarrierSettings {
                max_newton_iterations: scenario.mpc.max_newton_iterations,
                gap_tolerance: scenario.mpc.gap_tolerance,
                // The barrier's growth factor is the solver's default, as in `swarm mpc` files.
                ..BarrierSettings::default()
            };
            let g = scenario.main.goal;
            Planner::Main { mpc: RobustMpc::new(settings), goal: Vec2::new(g[0], g[1]) }
        } else {
            Planner::Observer(InformationPlanner::new(
                scenario.sensor_of(id).unwrap_or_else(|| scenario.sensor_model()),
                scenario.planner.mi_particles,
                scenario.planner.max_iterations,
            ))
        };
        Robot {
            id,
            dt: scenario.dt,
            sensors: scenario.sensors(),
            filter,
            obstacle_model: ObstacleModel { accel_std: f.accel_noise },
            planner,
            mpc: scenario.mpc.clone(),
            input: None,
            late_fusion: scenario.comm.late_fusion,
            max_lag: scenario.comm.max_lag_steps,
            fused_recently: Vec::new(),
            particle_steps: if id == MAIN_ROBOT { scenario.output.particle_steps.clone() } else { Vec::new() },
            snapshots: Vec::new(),
            mpc_steps: if id == MAIN_ROBOT { scenario.output.mpc_steps.clone() } else { StepSelection::default() },
            mpc_instances: Vec::new(),
            coordination: scenario.planner.coordination,
            peer_plans: Vec::new(),
        }
    }

    /// The MPC instances recorded so far (`output.mpc_steps`): step and the
    /// `swarm mpc` input that reproduces that step's control.
    pub fn mpc_instances(&self) -> &[(u64, ProblemJson)] {
        &self.mpc_instances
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
    /// [`Robot::set_peer_plans`] each step before [`Robot::take_input`] if so).
    pub fn wants_peer_plans(&self) -> bool {
        Self::reads_peer_plans(self.coordination, self.id)
    }

    /// Whether robot `id` of `scenario` plans with its peers' plans (so its
    /// transport must deliver them).
    pub fn wants_peer_plans_in(scenario: &Scenario, id: u32) -> bool {
        Self::reads_peer_plans(scenario.planner.coordination, id)
    }

    fn reads_peer_plans(coordination: Coordination, id: u32) -> bool {
        coordination == Coordination::Joint && id != MAIN_ROBOT
    }

    /// The newest plan the network delivered from each peer (usually the
    /// previous step's), for joint information planning.
    pub fn set_peer_plans(&mut self, plans: Vec<Plan>) {
        self.peer_plans = plans;
    }

    /// Phase 1 of a step: takes the world's input and returns the
    /// measurement to broadcast to every other robot.
    pub fn take_input(&mut self, input: &StepInput) -> Measurement {
        self.input = Some(*input);
        input.measurement
    }

    /// Phase 2 of a step: fuses the own measurement and the peers' that the
    /// network delivered now (ordered by step taken and sender, whatever order
    /// they arrived in), then plans. Returns the control for the world and
    /// the plan for the peers. A peer measurement is fused once even if it
    /// arrives twice; one from the future, from beyond the lag window, from
    /// this robot or of a sensor kind its sender does not carry is ignored (anything from
    /// another process is untrusted).
    pub fn act(&mut self, received: &[Measurement]) -> (Control, Plan) {
        let input = self.input.take().expect("act() called before take_input()");
        let filter_started = swarm_common::thread_cpu_time_us();
        let own = input.measurement;
        let mut fused = 0;
        // Every reading of the step is fused in one pass: the own one, then the peers'.
        let mut readings: Vec<Reading> = Vec::with_capacity(received.len() + 1);
        if let Some(model) = self.model_of(&own) {
            if self.filter.is_initialized() {
                self.filter.predict(self.dt);
                readings.push(Reading { z: own, model, lag: 0 });
            } else {
                self.filter.initialize(&own, &model);
            }
            fused += 1;
        }
        let oldest = input.step.saturating_sub(self.max_lag);
        self.fused_recently.retain(|&(step, _)| step >= oldest);
        for m in received {
            let finite = m.value.iter().chain(&m.sensor_position).all(|x| x.is_finite());
            let fresh = finite && m.step <= input.step && m.step >= oldest && m.sender != self.id;
            let key = (m.step, m.sender);
            let Some(model) = self.model_of(m).filter(|_| fresh && !self.fused_recently.contains(&key)) else {
                tracing::debug!(robot = self.id, step = m.step, sender = m.sender, "measurement ignored");
                continue;
            };
            if !self.filter.is_initialized() {
                continue;
            }
            self.fused_recently.push(key);
            let lag = match self.late_fusion {
                LateFusion::AtMeasurementTime => (input.step - m.step) as usize,
                LateFusion::AsCurrent => 0,
            };
            readings.push(Reading { z: *m, model, lag });
            fused += 1;
        }
        self.filter.fuse(&readings);
        let estimate = self.filter.estimate();
        if self.particle_steps.contains(&input.step) {
            let ps = self.filter.subsample(SNAPSHOT_PARTICLES.min(self.filter.particles().len()));
            self.snapshots.push((input.step, ps.iter().map(|p| [p[0], p[1]]).collect()));
        }
        let mut filter_us = swarm_common::thread_cpu_time_us() - filter_started;
        let prob = self.problem(&input, &estimate);
        let started = swarm_common::thread_cpu_time_us();
        let sol: MpcSolution = match &mut self.planner {
            Planner::Main { mpc, goal } => {
                if self.mpc_steps.contains(input.step) {
                    let instance = ProblemJson::of(&prob, *goal, mpc.warm_start(), mpc.settings());
                    self.mpc_instances.push((input.step, instance));
                }
                mpc.plan(&prob, *goal)
            }
            Planner::Observer(p) => {
                let hyp = self.filter.subsample(p.mi_particles());
                // A plan made at step p covers steps p+1..; horizon step k of this step s is its
                // entry s - p - 1 + k, so the plan is used from entry s - p on (1 when it is the
                // previous step's; more when the link delivered it late or the newer ones were lost).
                let now = input.step;
                // Each peer measures with its own sensor.
                let peers: Vec<(SensorModel, Vec<Vec2>)> = self
                    .peer_plans
                    .iter()
                    .filter(|q| q.step < now)
                    .filter_map(|q| {
                        let model = *self.sensors.get(q.robot as usize)?;
                        let from = usize::try_from(now - q.step).ok()?;
                        let ps = q.positions.get(from..q.len as usize).filter(|ps| !ps.is_empty())?;
                        Some((model, ps.iter().map(|x| Vec2::new(x[0], x[1])).collect()))
                    })
                    .collect();
                p.plan(&prob, &hyp, &peers)
            }
        };
        let solve_us = swarm_common::thread_cpu_time_us() - started;
        let resample_started = swarm_common::thread_cpu_time_us();
        self.filter.resample_if_needed();
        filter_us += swarm_common::thread_cpu_time_us() - resample_started;
        let c = &estimate.cov;
        let control = Control {
            step: input.step,
            robot: self.id,
            status: sol.status.code(),
            accel: sol.controls.first().map_or([0.0; 2], |u| [u.x, u.y]),
            estimate_mean: estimate.mean,
            estimate_cov: [c[(0, 0)], c[(0, 1)], c[(1, 1)]],
            iterations: sol.iterations as u32,
            fused,
            // The observers keep their distance but seek no side: only the main robot's counts.
            passing: if self.id == MAIN_ROBOT { sol.passing.code() } else { swarm_common::messages::passing::NONE },
            solve_us,
            filter_us,
        };
        let mut plan = Plan {
            step: input.step,
            robot: self.id,
            len: sol.positions.len() as u32,
            origin: input.position,
            ..Plan::default()
        };
        for (dst, p) in plan.positions.iter_mut().zip(&sol.positions) {
            *dst = [p.x, p.y];
        }
        (control, plan)
    }

    /// The sensor model that took `m`: its sender's, as the scenario gives
    /// it. `None` for a sender the scenario does not have or a kind other
    /// than that sensor's.
    fn model_of(&self, m: &Measurement) -> Option<SensorModel> {
        let model = *self.sensors.get(m.sender as usize)?;
        (SensorKind::from_code(m.kind) == Some(model.kind)).then_some(model)
    }

    /// The MPC instance for this step: own state and the obstacle forecast
    /// from the estimate pushed through the motion model with process noise.
    fn problem(&self, input: &StepInput, e: &Estimate) -> MpcProblem {
        let (pp, pv, vv) = e.blocks();
        let obstacle = (1..=self.mpc.horizon)
            .map(|k| ObstaclePrediction {
                mean: ObstacleModel::forecast_position(&e.mean, k, self.dt),
                cov: self.obstacle_model.forecast_cov(pp, pv, vv, k, self.dt),
            })
            .collect();
        MpcProblem {
            dt: self.dt,
            safe_distance: self.mpc.safe_distance,
            margin: Margin::of(&self.mpc),
            v_max: self.mpc.v_max,
            a_max: self.mpc.a_max,
            position: Vec2::new(input.position[0], input.position[1]),
            velocity: Vec2::new(input.velocity[0], input.velocity[1]),
            obstacle,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_common::config::Observer;
    use swarm_common::messages::MAX_HORIZON;

    /// Case 4's geometry with a small filter: robot `id` after its step-0 input.
    fn robot(id: u32, coordination: Coordination) -> (Robot, StepInput) {
        let mut s = Scenario::default();
        s.filter.particles = 200;
        s.planner.coordination = coordination;
        s.observers = vec![Observer { start: [110.0, 50.0], ..Observer::default() }; 2];
        let mut r = Robot::new(&s, id);
        let pos = if id == 0 { s.main.start } else { s.observers[id as usize - 1].start };
        let input = StepInput {
            step: 0,
            robot: id,
            position: pos,
            measurement: Measurement { step: 0, sender: id, kind: 0, sensor_position: pos, value: [75.0, -20.0] },
            ..Default::default()
        };
        r.take_input(&input);
        (r, input)
    }

    fn peer(step: u64, sender: u32) -> Measurement {
        Measurement { step, sender, kind: 0, sensor_position: [110.0, -60.0], value: [75.5, -19.0] }
    }

    #[test]
    fn a_peer_plan_with_an_out_of_range_length_is_ignored_not_a_panic() {
        let (mut r, _) = robot(1, Coordination::Joint);
        let bad = Plan { step: 0, robot: 2, len: MAX_HORIZON as u32 + 100, ..Plan::default() };
        r.set_peer_plans(vec![bad, Plan { len: u32::MAX, ..bad }]);
        let (c, _) = r.act(&[peer(0, 2)]);
        assert_eq!(c.fused, 2);
    }

    #[test]
    fn a_measurement_delivered_twice_is_fused_once() {
        let (mut once, _) = robot(0, Coordination::Independent);
        let (mut twice, _) = robot(0, Coordination::Independent);
        let (a, _) = once.act(&[peer(0, 1)]);
        let (b, _) = twice.act(&[peer(0, 1), peer(0, 1)]);
        assert_eq!((a.fused, b.fused), (2, 2));
        assert_eq!(a.estimate_mean, b.estimate_mean, "the copy must not move the estimate");
    }

    #[test]
    fn a_peer_reading_is_weighed_with_the_noise_of_the_sensor_that_took_it() {
        let estimate = |peer_sigma_b: Option<f64>| {
            let mut s = Scenario::default();
            s.filter.particles = 200;
            s.observers = vec![Observer { start: [110.0, -60.0], ..Observer::default() }; 2];
            s.observers[0].sensor =
                peer_sigma_b.map(|b| swarm_common::config::SensorOverride { sigma_b: Some(b), ..Default::default() });
            let mut r = Robot::new(&s, 0);
            let own = Measurement { step: 0, sender: 0, kind: 0, sensor_position: s.main.start, value: [75.0, -20.0] };
            r.take_input(&StepInput {
                step: 0,
                robot: 0,
                position: s.main.start,
                measurement: own,
                ..Default::default()
            });
            r.act(&[peer(0, 1)]).0
        };
        let (same, precise) = (estimate(None), estimate(Some(1.0)));
        assert_eq!((same.fused, precise.fused), (2, 2));
        assert_ne!(same.estimate_mean, precise.estimate_mean, "the peer's own noise must be used");
        // A range reading from a peer that carries a position sensor is not believed.
        let (mut r, _) = robot(0, Coordination::Independent);
        let (c, _) = r.act(&[Measurement { kind: SensorKind::Range.code(), value: [60.0, 0.0], ..peer(0, 1) }]);
        assert_eq!(c.fused, 1);
    }

    #[test]
    fn untrusted_measurements_are_ignored() {
        let (mut r, _) = robot(0, Coordination::Independent);
        let future = peer(5, 1);
        let own_id = peer(0, 0);
        let unknown_kind = Measurement { kind: 99, ..peer(0, 2) };
        let not_a_number = Measurement { value: [f64::NAN, 0.0], ..peer(0, 1) };
        let (c, _) = r.act(&[future, own_id, unknown_kind, not_a_number]);
        assert!(c.estimate_mean.iter().all(|x| x.is_finite()));
        assert_eq!(c.fused, 1, "only the own reading is fused");
    }
}
