//! The per-step logic of one robot (paper Fig. 2): sense, broadcast, fuse, plan.

use crate::filter::{Estimate, ParticleFilter, Reading};
use crate::info::InformationPlanner;
use crate::mpc::{BarrierSettings, Margin, MpcProblem, MpcSolution, ObstaclePrediction, OtherObstacle, RobustMpc};
use crate::problem::{PlanJson, ProblemJson};
use crate::readings::ReadingRecord;
use crate::tracker::{MultiTargetTracker, Scan};
use swarm_common::Vec2;
use swarm_common::config::{Coordination, LateFusion, PlannerKind, Scenario, StepSelection, TargetWeighting};
use swarm_common::messages::{
    Control, MAIN_ROBOT, MAX_OBSTACLES, Measurement, ObstacleEstimate, Plan, Readings, StepInput, UNLABELLED,
};
use swarm_common::motion::ObstacleModel;
use swarm_common::rng::{Purpose, per_obstacle, stream};
use swarm_common::sensor::{Detection, FieldOfView, SensorKind, SensorModel};

/// What the robot plans with.
#[derive(Debug, Clone)]
enum Planner {
    /// The main robot: robust MPC towards its goal.
    Main { mpc: RobustMpc, goal: Vec2 },
    /// An observation robot: information seeking.
    Observer(InformationPlanner),
    /// An observation robot with a fixed policy (`planner.kind`), at the cruise velocity (m/s).
    Policy { kind: PlannerKind, cruise: [f64; 2] },
}

/// One robot's estimator and planner, driven step by step with messages.
#[derive(Debug, Clone)]
pub struct Robot {
    id: u32,
    dt: f64,
    /// Every robot's sensor by robot id: a peer's reading is weighed with the
    /// noise of the sensor that took it.
    sensors: Vec<SensorModel>,
    /// One filter per obstacle, by obstacle id (uninitialised until first seen;
    /// none when the robot tracks).
    filters: Vec<ParticleFilter>,
    /// The tracker of unlabelled readings, when some sensor's readings name no
    /// obstacle ([`Scenario::tracks`]); then `filters` is empty.
    tracker: Option<MultiTargetTracker>,
    /// With `output.readings` (a tracking robot): every reading it fused, as
    /// `readings.csv` rows without their source.
    readings_log: Option<Vec<String>>,
    /// What every robot's sensor detects and can see, by robot id (a scan is
    /// weighed by its sender's).
    detections: Vec<Detection>,
    fields_of_view: Vec<FieldOfView>,
    /// Safety distance D from each obstacle, m.
    safe_distances: Vec<f64>,
    /// The static map every plan keeps clear of.
    map: std::sync::Arc<swarm_common::map::Geometry>,
    /// The obstacle's motion as this robot's filter assumes it.
    obstacle_model: ObstacleModel,
    planner: Planner,
    mpc: swarm_common::config::Mpc,
    input: Option<StepInput>,
    late_fusion: LateFusion,
    /// Oldest measurement the filter can still fuse at its time, steps.
    max_lag: u64,
    /// (step, sender, obstacle) of the peer measurements fused within the lag
    /// window: a network may deliver one twice, the filter must see it once.
    fused_recently: Vec<(u64, u32, u32)>,
    particle_steps: Vec<u64>,
    snapshots: Vec<(u64, Vec<[f64; 2]>)>,
    /// Steps whose MPC instance is recorded (main robot only).
    mpc_steps: StepSelection,
    mpc_instances: Vec<(u64, ProblemJson)>,
    /// Steps whose planning instance is recorded (observers only).
    planner_steps: StepSelection,
    planner_instances: Vec<(u64, PlanJson)>,
    planner_settings: swarm_common::config::Planner,
    /// The newest plan delivered from each peer (joint information planning).
    peer_plans: Vec<Plan>,
}

/// The fraction of `hypotheses` whose forecast comes within `reach` (m) of the main robot's
/// planned position `main[k-1]` at some horizon step k (time step `dt`, s), at least 0.05.
fn threat(hypotheses: &[crate::filter::State], main: &[Vec2], reach: f64, dt: f64) -> f64 {
    let near = hypotheses
        .iter()
        .filter(|s| {
            main.iter().enumerate().any(|(i, p)| (ObstacleModel::forecast_position(s, i + 1, dt) - p).norm() <= reach)
        })
        .count();
    (near as f64 / hypotheses.len().max(1) as f64).max(0.05)
}

/// A tentative track this likely to exist is one an observer seeks information about.
const SOUGHT_EXISTENCE: f64 = 0.5;

/// Particles kept per snapshot for `particles.csv`.
const SNAPSHOT_PARTICLES: usize = 300;

impl Robot {
    /// Robot `id` of `scenario` (0 = main, 1.. = observers).
    pub fn new(scenario: &Scenario, id: u32) -> Self {
        let f = &scenario.filter;
        // History long enough for the scenario's late-measurement window; one stream per obstacle.
        // A policy observer keeps no estimate, so it gets no filters.
        let policy = id != MAIN_ROBOT && scenario.planner_kind_of(id).is_some_and(|k| k != PlannerKind::Mi);
        let tracks = scenario.tracks();
        let map = std::sync::Arc::new(swarm_common::map::Geometry::of(&scenario.map));
        let tracker = (tracks && !policy).then(|| {
            MultiTargetTracker::new(
                scenario.tracker,
                scenario.filter,
                scenario.comm.max_lag_steps as usize,
                scenario.seed,
                id,
                map.clone(),
            )
        });
        let filters = (0..if policy || tracks { 0 } else { scenario.obstacle_list().len() as u64 })
            .map(|j| {
                ParticleFilter::new(
                    scenario.filter,
                    scenario.comm.max_lag_steps as usize,
                    stream(scenario.seed, Purpose::Filter, per_obstacle(id as u64, j)),
                )
            })
            .collect();
        let planner = if id == MAIN_ROBOT {
            let settings = BarrierSettings {
                max_newton_iterations: scenario.mpc.max_newton_iterations,
                gap_tolerance: scenario.mpc.gap_tolerance,
                // The barrier's growth factor is the solver's default, as in `swarm mpc` files.
                ..BarrierSettings::default()
            };
            let g = scenario.main.goal;
            Planner::Main { mpc: RobustMpc::new(settings), goal: Vec2::new(g[0], g[1]) }
        } else if let Some(kind) = scenario.planner_kind_of(id).filter(|&k| k != PlannerKind::Mi) {
            Planner::Policy { kind, cruise: scenario.cruise_velocity_of(id) }
        } else {
            Planner::Observer(InformationPlanner::new(
                scenario.sensor_of(id).unwrap_or_else(|| scenario.sensor_model()),
                scenario.field_of_view(id).unwrap_or_default(),
                scenario.planner.mi_particles,
                scenario.planner.max_iterations,
            ))
        };
        Robot {
            id,
            dt: scenario.dt,
            sensors: scenario.sensors(),
            safe_distances: (0..scenario.obstacle_list().len()).map(|j| scenario.safe_distance_of(j)).collect(),
            map,
            filters,
            readings_log: (tracks && !policy && scenario.output.readings).then(Vec::new),
            tracker,
            detections: scenario.detections(),
            fields_of_view: scenario.fields_of_view(),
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
            planner_steps: if id == MAIN_ROBOT {
                StepSelection::default()
            } else {
                scenario.output.planner_steps.clone()
            },
            planner_instances: Vec::new(),
            planner_settings: scenario.planner.clone(),
            peer_plans: Vec::new(),
        }
    }

    /// The MPC instances recorded so far (`output.mpc_steps`): step and the
    /// `swarm mpc` input that reproduces that step's control.
    pub fn mpc_instances(&self) -> &[(u64, ProblemJson)] {
        &self.mpc_instances
    }

    /// The readings this robot fused so far (`output.readings`, a tracking
    /// robot): `readings.csv` rows without their source, in the order fused.
    pub fn readings_log(&self) -> &[String] {
        self.readings_log.as_deref().unwrap_or(&[])
    }

    /// The planning instances recorded so far (`output.planner_steps`, an
    /// observer): step and the `swarm plan` input that reproduces that step's control.
    pub fn planner_instances(&self) -> &[(u64, PlanJson)] {
        &self.planner_instances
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
        Self::reads_peer_plans(&self.planner_settings, self.id) && !matches!(self.planner, Planner::Policy { .. })
    }

    /// Whether robot `id` of `scenario` plans with its peers' plans (so its
    /// transport must deliver them).
    pub fn wants_peer_plans_in(scenario: &Scenario, id: u32) -> bool {
        Self::reads_peer_plans(&scenario.planner, id) && scenario.planner_kind_of(id) == Some(PlannerKind::Mi)
    }

    fn reads_peer_plans(planner: &swarm_common::config::Planner, id: u32) -> bool {
        id != MAIN_ROBOT
            && (planner.coordination == Coordination::Joint || planner.target_weighting == TargetWeighting::Risk)
    }

    /// The newest plan the network delivered from each peer (usually the
    /// previous step's), for joint information planning.
    pub fn set_peer_plans(&mut self, plans: Vec<Plan>) {
        self.peer_plans = plans;
    }

    /// Phase 1 of a step: takes the world's input and returns the
    /// readings to broadcast to every other robot.
    pub fn take_input(&mut self, input: &StepInput) -> Readings {
        self.input = Some(*input);
        input.readings
    }

    /// Phase 2 of a step: fuses the own readings and the peers' that the
    /// network delivered now (ordered by step taken and sender, whatever order
    /// they arrived in), each into the filter of the obstacle it names, then
    /// plans. Returns the control for the world and the plan for the peers. A
    /// peer reading is fused once even if it arrives twice; one from the
    /// future, from beyond the lag window, from this robot, of an obstacle the
    /// scenario does not have or of a sensor kind its sender does not carry is
    /// ignored (anything from another process is untrusted).
    pub fn act(&mut self, received: &[Readings]) -> (Control, Plan) {
        let input = self.input.take().expect("act() called before take_input()");
        if let Planner::Policy { kind, cruise } = self.planner {
            return self.act_policy(&input, kind, cruise);
        }
        let filter_started = swarm_common::thread_cpu_time_us();
        let (fused, estimates, safe) = if self.tracker.is_some() {
            self.fuse_scans(&input, received)
        } else {
            let (fused, estimates) = self.fuse_labelled(&input, received);
            (fused, estimates, self.safe_distances.clone())
        };
        let mut filter_us = swarm_common::thread_cpu_time_us() - filter_started;
        let (prob, order) = self.problem(&input, &estimates, &safe);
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
                // The obstacles' hypotheses in the problem's order (the passing-class one first), and
                // the distance that makes each a threat. A tracking robot seeks information about
                // its confirmed tracks and the tentative ones likely to exist, each weighed by its
                // existence probability (a track that may not exist is worth less to look at).
                let p_d = self.detections[self.id as usize].probability.min(crate::tracker::MAX_BELIEVED_DETECTION);
                let (hyp, reach, existence): (Vec<_>, Vec<f64>, Option<Vec<f64>>) = match &self.tracker {
                    None => (
                        order.iter().map(|&j| self.filters[j].subsample(p.mi_particles())).collect(),
                        order.iter().map(|&j| self.safe_distances[j]).collect(),
                        None,
                    ),
                    Some(t) => {
                        let d = self.safe_distances.iter().copied().fold(0.0, f64::max);
                        let sought: Vec<_> =
                            t.tracks().iter().filter(|t| t.confirmed || t.existence >= SOUGHT_EXISTENCE).collect();
                        (
                            sought.iter().map(|t| t.filter().subsample(p.mi_particles())).collect(),
                            vec![d; sought.len()],
                            Some(sought.iter().map(|t| t.existence).collect()),
                        )
                    }
                };
                // A plan made at step p covers steps p+1..; horizon step k of this step s is its
                // entry s - p - 1 + k, so the plan is used from entry s - p on (1 when it is the
                // previous step's; more when the link delivered it late or the newer ones were lost).
                let now = input.step;
                // Each peer measures with its own sensor.
                // The main robot's plan from now on, when the weighting reads it.
                let weights = (self.planner_settings.target_weighting == TargetWeighting::Risk)
                    .then(|| {
                        let q = self.peer_plans.iter().find(|q| q.robot == MAIN_ROBOT && q.step < now)?;
                        let from = usize::try_from(now - q.step).ok()?;
                        let main: Vec<Vec2> =
                            q.positions.get(from..q.len as usize)?.iter().map(|x| Vec2::new(x[0], x[1])).collect();
                        (!main.is_empty()).then(|| {
                            reach
                                .iter()
                                .zip(&hyp)
                                .map(|(d, h)| threat(h, &main, 3.0 * d, self.dt))
                                .collect::<Vec<f64>>()
                        })
                    })
                    .flatten();
                // What a reading tells of whether each track exists, for this robot's sensor.
                let existence_info: Option<Vec<f64>> =
                    existence.as_ref().map(|r| r.iter().map(|&r| crate::info::existence_information(r, p_d)).collect());
                let weights = match (weights, existence) {
                    (Some(w), Some(r)) => Some(w.iter().zip(&r).map(|(w, r)| w * r).collect()),
                    (w, r) => w.or(r),
                };
                let joint = self.planner_settings.coordination == Coordination::Joint;
                let peers: Vec<(SensorModel, Vec<Vec2>)> = self
                    .peer_plans
                    .iter()
                    .filter(|q| joint && q.step < now)
                    .filter_map(|q| {
                        let model = *self.sensors.get(q.robot as usize)?;
                        let from = usize::try_from(now - q.step).ok()?;
                        let ps = q.positions.get(from..q.len as usize).filter(|ps| !ps.is_empty())?;
                        Some((model, ps.iter().map(|x| Vec2::new(x[0], x[1])).collect()))
                    })
                    .collect();
                if self.planner_steps.contains(now) {
                    let instance = PlanJson::of(p, &prob, &hyp, weights.as_deref(), existence_info.as_deref(), &peers);
                    self.planner_instances.push((now, instance));
                }
                p.plan_tracks(&prob, &hyp, weights.as_deref(), existence_info.as_deref(), &peers)
            }
            Planner::Policy { .. } => unreachable!("a policy observer acts in act_policy"),
        };
        let solve_us = swarm_common::thread_cpu_time_us() - started;
        let resample_started = swarm_common::thread_cpu_time_us();
        for filter in self.filters.iter_mut().filter(|f| f.is_initialized()) {
            filter.resample_if_needed();
        }
        if let Some(t) = &mut self.tracker {
            t.resample_if_needed();
        }
        filter_us += swarm_common::thread_cpu_time_us() - resample_started;
        let reported = |e: &Option<Estimate>| {
            e.as_ref().map_or(ObstacleEstimate::default(), |e| ObstacleEstimate {
                mean: e.mean,
                cov: [e.cov[(0, 0)], e.cov[(0, 1)], e.cov[(1, 1)]],
                seen: 1,
                reserved: 0,
            })
        };
        let mut more = [ObstacleEstimate::default(); MAX_OBSTACLES - 1];
        // Labelled: obstacle 0 in the first fields, the others by id in `estimates`. Tracking: no
        // obstacle 0, the confirmed tracks in `estimates` with 1 + their id in `seen`.
        let (first, count) = match &self.tracker {
            None => {
                for (dst, e) in more.iter_mut().zip(&estimates[1..]) {
                    *dst = reported(e);
                }
                (estimates[0], estimates.len() - 1)
            }
            Some(t) => {
                for ((dst, e), track) in more.iter_mut().zip(&estimates).zip(t.confirmed()) {
                    *dst = ObstacleEstimate { seen: 1 + track.id, ..reported(e) };
                }
                (None, estimates.len().min(MAX_OBSTACLES - 1))
            }
        };
        let (first_unknown, first) = (u32::from(first.is_none()), reported(&first));
        let control = Control {
            step: input.step,
            robot: self.id,
            status: sol.status.code(),
            accel: sol.controls.first().map_or([0.0; 2], |u| [u.x, u.y]),
            estimate_mean: first.mean,
            estimate_cov: first.cov,
            more: count as u32,
            first_unknown,
            estimates: more,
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

    /// Fuses the own readings and the peers' into the filter of the obstacle
    /// each names ([`Robot::act`]); returns how many it fused and each
    /// obstacle's estimate by id (`None`: never seen).
    fn fuse_labelled(&mut self, input: &StepInput, received: &[Readings]) -> (u32, Vec<Option<Estimate>>) {
        let mut fused = 0;
        // Every reading of the step is fused in one pass per obstacle: the own one, then the peers'.
        let mut readings: Vec<Vec<Reading>> = vec![Vec::new(); self.filters.len()];
        let mut seen_now = vec![false; self.filters.len()];
        for own in input.readings.measurements() {
            let j = own.obstacle as usize;
            let Some(model) = self.model_of(&own).filter(|_| j < self.filters.len() && !seen_now[j]) else { continue };
            seen_now[j] = true;
            let filter = &mut self.filters[j];
            if filter.is_initialized() {
                filter.predict(self.dt);
                readings[j].push(Reading { z: own, model, lag: 0 });
            } else {
                filter.initialize(&own, &model);
            }
            fused += 1;
        }
        // A filter the robot's own sensor missed this step still moves on in time.
        for (filter, _) in self.filters.iter_mut().zip(&seen_now).filter(|(f, seen)| !**seen && f.is_initialized()) {
            filter.predict(self.dt);
        }
        let oldest = input.step.saturating_sub(self.max_lag);
        self.fused_recently.retain(|&(step, _, _)| step >= oldest);
        for m in received.iter().flat_map(|r| r.measurements()) {
            let finite = m.value.iter().chain(&m.sensor_position).all(|x| x.is_finite());
            let j = m.obstacle as usize;
            let fresh =
                finite && m.step <= input.step && m.step >= oldest && m.sender != self.id && j < self.filters.len();
            let key = (m.step, m.sender, m.obstacle);
            let Some(model) = self.model_of(&m).filter(|_| fresh && !self.fused_recently.contains(&key)) else {
                tracing::debug!(robot = self.id, step = m.step, sender = m.sender, "measurement ignored");
                continue;
            };
            self.fused_recently.push(key);
            let lag = match self.late_fusion {
                LateFusion::AtMeasurementTime => (input.step - m.step) as usize,
                LateFusion::AsCurrent => 0,
            };
            if !self.filters[j].is_initialized() {
                // An obstacle the robot has not seen itself: a peer's reading starts its estimate,
                // brought forward to now when it is late.
                self.filters[j].initialize(&m, &model);
                for _ in 0..lag {
                    self.filters[j].predict(self.dt);
                }
                fused += 1;
                continue;
            }
            readings[j].push(Reading { z: m, model, lag });
            fused += 1;
        }
        for (filter, readings) in self.filters.iter_mut().zip(&readings).filter(|(f, _)| f.is_initialized()) {
            filter.fuse(readings);
        }
        // Each seen obstacle's estimate, by id (`None`: never seen).
        let estimates: Vec<Option<Estimate>> =
            self.filters.iter().map(|f| f.is_initialized().then(|| f.estimate())).collect();
        if self.particle_steps.contains(&input.step) && self.filters[0].is_initialized() {
            let f = &self.filters[0];
            let ps = f.subsample(SNAPSHOT_PARTICLES.min(f.particles().len()));
            self.snapshots.push((input.step, ps.iter().map(|p| [p[0], p[1]]).collect()));
        }
        (fused, estimates)
    }

    /// Fuses the own scan and the peers' into the tracker, one scan at a time
    /// ordered by step taken and sender; returns how many readings it fused,
    /// the confirmed tracks' estimates (in order of birth) and the distance to
    /// keep from each: the largest D of any obstacle, since an unlabelled
    /// track may be any of them. The same checks as [`Robot::act`]'s keep
    /// out what is untrusted; a scan is fused once even if it arrives twice.
    fn fuse_scans(&mut self, input: &StepInput, received: &[Readings]) -> (u32, Vec<Option<Estimate>>, Vec<f64>) {
        let oldest = input.step.saturating_sub(self.max_lag);
        self.fused_recently.retain(|&(step, _, _)| step >= oldest);
        let mut scans: Vec<(u64, u32, Readings)> = vec![(input.step, self.id, input.readings)];
        for r in received {
            let key = (r.step, r.sender, UNLABELLED);
            let known =
                self.sensors.get(r.sender as usize).is_some_and(|m| SensorKind::from_code(r.kind) == Some(m.kind));
            let fresh = r.step <= input.step && r.step >= oldest && r.sender != self.id;
            if !known
                || !fresh
                || !r.sensor_position.iter().all(|x| x.is_finite())
                || self.fused_recently.contains(&key)
            {
                tracing::debug!(robot = self.id, step = r.step, sender = r.sender, "scan ignored");
                continue;
            }
            self.fused_recently.push(key);
            scans.push((r.step, r.sender, *r));
        }
        scans.sort_by_key(|(step, sender, _)| (*step, *sender));
        let tracker = self.tracker.as_mut().expect("fuse_scans needs a tracker");
        tracker.predict(self.dt);
        let mut fused = 0;
        for (step, sender, r) in &scans {
            let k = *sender as usize;
            let kept: Vec<(usize, Measurement)> =
                r.measurements().enumerate().filter(|(_, m)| m.value.iter().all(|x| x.is_finite())).collect();
            if let Some(log) = &mut self.readings_log {
                let record = |reading| ReadingRecord {
                    robot: self.id,
                    step: input.step,
                    taken: *step,
                    sender: *sender,
                    kind: r.kind,
                    sensor: r.sensor_position,
                    reading,
                };
                if kept.is_empty() {
                    log.push(record(None).row());
                }
                log.extend(kept.iter().map(|(i, m)| record(Some((*i as u32, m.value))).row()));
            }
            let scan = Scan {
                readings: kept.into_iter().map(|(_, m)| m).collect(),
                sensor: r.sensor(),
                model: self.sensors[k],
                detection: self.detections[k],
                fov: self.fields_of_view[k],
                lag: match self.late_fusion {
                    LateFusion::AtMeasurementTime => (input.step - step) as usize,
                    LateFusion::AsCurrent => 0,
                },
            };
            fused += tracker.update(&scan, self.dt) as u32;
        }
        tracker.manage();
        let estimates: Vec<Option<Estimate>> = tracker.confirmed().map(|t| Some(t.estimate())).collect();
        let d = self.safe_distances.iter().copied().fold(0.0, f64::max);
        let safe = vec![d; estimates.len()];
        (fused, estimates, safe)
    }

    /// A policy observer's step ([`PlannerKind`]): the acceleration of its
    /// policy from its own state alone, no estimate (every obstacle unknown),
    /// nothing fused, and an empty plan. Written as plain IEEE arithmetic
    /// (one subtraction and one division per axis), so a robot outside this
    /// program gets the same bits (docs/protocol.md).
    fn act_policy(&self, input: &StepInput, kind: PlannerKind, cruise: [f64; 2]) -> (Control, Plan) {
        let v = input.velocity;
        let accel = match kind {
            PlannerKind::ConstantHeading => [(cruise[0] - v[0]) / self.dt, (cruise[1] - v[1]) / self.dt],
            // `Mi` never gets here.
            PlannerKind::Hold | PlannerKind::Mi => [-v[0] / self.dt, -v[1] / self.dt],
        };
        let control = Control {
            step: input.step,
            robot: self.id,
            accel,
            more: (self.safe_distances.len() - 1) as u32,
            first_unknown: 1,
            ..Control::default()
        };
        let plan = Plan { step: input.step, robot: self.id, len: 0, origin: input.position, ..Plan::default() };
        (control, plan)
    }

    /// The sensor model that took `m`: its sender's, as the scenario gives
    /// it. `None` for a sender the scenario does not have or a kind other
    /// than that sensor's.
    fn model_of(&self, m: &Measurement) -> Option<SensorModel> {
        let model = *self.sensors.get(m.sender as usize)?;
        (SensorKind::from_code(m.kind) == Some(model.kind)).then_some(model)
    }

    /// The MPC instance for this step: own state and each seen obstacle's
    /// forecast from its estimate pushed through the motion model with process
    /// noise, with the obstacle ids in the instance's order. The passing-class
    /// obstacle (the instance's `obstacle`) is the one the previous plan, shifted,
    /// comes nearest to within its D (from the current position when there is
    /// none); the lowest id wins a tie.
    fn problem(&self, input: &StepInput, estimates: &[Option<Estimate>], safe: &[f64]) -> (MpcProblem, Vec<usize>) {
        let forecast = |e: &Estimate| -> Vec<ObstaclePrediction> {
            let (pp, pv, vv) = e.blocks();
            (1..=self.mpc.horizon)
                .map(|k| ObstaclePrediction {
                    mean: ObstacleModel::forecast_position(&e.mean, k, self.dt),
                    cov: self.obstacle_model.forecast_cov(pp, pv, vv, k, self.dt),
                })
                .collect()
        };
        let position = Vec2::new(input.position[0], input.position[1]);
        let velocity = Vec2::new(input.velocity[0], input.velocity[1]);
        let mut forecasts: Vec<(usize, Vec<ObstaclePrediction>)> =
            estimates.iter().enumerate().filter_map(|(j, e)| Some((j, forecast(e.as_ref()?)))).collect();
        if forecasts.len() > 1 {
            let warm = match &self.planner {
                Planner::Main { mpc, .. } => mpc.warm_start().map(<[Vec2]>::to_vec),
                Planner::Observer(_) | Planner::Policy { .. } => None,
            };
            let path: Vec<Vec2> = match warm.filter(|w| w.len() == self.mpc.horizon) {
                Some(w) => crate::mpc::rollout_from(position, velocity, &w, self.dt).0,
                None => vec![position; self.mpc.horizon],
            };
            let nearest = |(j, f): &(usize, Vec<ObstaclePrediction>)| {
                path.iter().zip(f).map(|(p, o)| (p - o.mean).norm() - safe[*j]).fold(f64::INFINITY, f64::min)
            };
            let first = (0..forecasts.len())
                .min_by(|&a, &b| nearest(&forecasts[a]).total_cmp(&nearest(&forecasts[b])).then(a.cmp(&b)))
                .unwrap_or(0);
            forecasts.swap(0, first);
            forecasts[1..].sort_by_key(|(j, _)| *j);
        }
        let order: Vec<usize> = forecasts.iter().map(|(j, _)| *j).collect();
        let mut forecasts = forecasts.into_iter();
        // No obstacle seen yet: nothing to keep away from (D unused).
        let (first, obstacle) = forecasts.next().unwrap_or((0, Vec::new()));
        let prob = MpcProblem {
            horizon: self.mpc.horizon,
            dt: self.dt,
            safe_distance: safe.get(first).copied().unwrap_or(self.mpc.safe_distance),
            margin: Margin::of(&self.mpc),
            v_max: self.mpc.v_max,
            a_max: self.mpc.a_max,
            position,
            velocity,
            obstacle,
            others: forecasts.map(|(j, forecast)| OtherObstacle { safe_distance: safe[j], forecast }).collect(),
            map: self.map.clone(),
        };
        (prob, order)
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
            readings: Readings::of(0, id, 0, pos, &[Measurement { value: [75.0, -20.0], ..Default::default() }]),
            ..Default::default()
        };
        r.take_input(&input);
        (r, input)
    }

    fn peer(step: u64, sender: u32) -> Readings {
        peer_of(step, sender, 0, [75.5, -19.0])
    }

    fn peer_of(step: u64, sender: u32, kind: u32, value: [f64; 2]) -> Readings {
        Readings::of(step, sender, kind, [110.0, -60.0], &[Measurement { value, ..Default::default() }])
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
    fn a_policy_observer_brakes_or_cruises_from_its_own_state_and_keeps_no_estimate() {
        let mut s = Scenario::default();
        s.filter.particles = 200;
        s.planner.coordination = Coordination::Joint;
        s.planner.cruise_velocity = [1.0, -2.0];
        let hold = Observer { start: [110.0, 50.0], planner: Some(PlannerKind::Hold), ..Observer::default() };
        let cruise =
            Observer { planner: Some(PlannerKind::ConstantHeading), cruise_velocity: Some([0.5, 3.0]), ..hold.clone() };
        s.observers = vec![hold.clone(), cruise, Observer { planner: None, ..hold }];
        s.planner.kind = PlannerKind::ConstantHeading;
        assert_eq!(s.planner_kind_of(0), None);
        assert_eq!(s.planner_kind_of(1), Some(PlannerKind::Hold));
        assert_eq!(s.planner_kind_of(3), Some(PlannerKind::ConstantHeading), "the run's kind");
        assert_eq!(s.cruise_velocity_of(1), [1.0, -2.0]);
        for id in 1..=3 {
            let mut r = Robot::new(&s, id);
            assert!(!r.wants_peer_plans() && !Robot::wants_peer_plans_in(&s, id), "a policy reads no plans");
            let position = [110.0, 50.0];
            let reading =
                Readings::of(4, id, 0, position, &[Measurement { value: [75.0, -20.0], ..Default::default() }]);
            let input = StepInput {
                step: 4,
                robot: id,
                position,
                velocity: [0.4, -0.8],
                readings: reading,
                ..Default::default()
            };
            r.take_input(&input);
            let (c, p) = r.act(&[peer(4, 0)]);
            let v = input.velocity;
            let expected = match id {
                1 => [-v[0] / s.dt, -v[1] / s.dt],
                2 => [(0.5 - v[0]) / s.dt, (3.0 - v[1]) / s.dt],
                _ => [(1.0 - v[0]) / s.dt, (-2.0 - v[1]) / s.dt],
            };
            assert_eq!(c.accel, expected, "robot {id}");
            assert_eq!((c.first_unknown, c.fused, c.status, c.iterations), (1, 0, 0, 0));
            assert_eq!((p.len, p.origin, p.step), (0, position, 4));
        }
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
            let own = [Measurement { value: [75.0, -20.0], ..Default::default() }];
            r.take_input(&StepInput {
                step: 0,
                robot: 0,
                position: s.main.start,
                readings: Readings::of(0, 0, 0, s.main.start, &own),
                ..Default::default()
            });
            r.act(&[peer(0, 1)]).0
        };
        let (same, precise) = (estimate(None), estimate(Some(1.0)));
        assert_eq!((same.fused, precise.fused), (2, 2));
        assert_ne!(same.estimate_mean, precise.estimate_mean, "the peer's own noise must be used");
        // A range reading from a peer that carries a position sensor is not believed.
        let (mut r, _) = robot(0, Coordination::Independent);
        let (c, _) = r.act(&[peer_of(0, 1, SensorKind::Range.code(), [60.0, 0.0])]);
        assert_eq!(c.fused, 1);
    }

    #[test]
    fn an_obstacle_the_robot_cannot_see_is_estimated_from_a_peers_reading_once_it_comes() {
        let mut s = Scenario::default();
        s.filter.particles = 200;
        s.obstacles =
            vec![s.obstacle.clone(), swarm_common::config::Obstacle { position: [0.0, 80.0], ..Default::default() }];
        s.observers = vec![Observer { start: [110.0, 50.0], ..Observer::default() }];
        let mut r = Robot::new(&s, 0);
        let own = [Measurement { value: [75.0, -20.0], ..Default::default() }];
        let input = StepInput {
            position: s.main.start,
            readings: Readings::of(0, 0, 0, s.main.start, &own),
            ..Default::default()
        };
        r.take_input(&input);
        let (c, _) = r.act(&[]);
        assert_eq!((c.fused, c.more, c.estimates[0].seen, c.first_unknown), (1, 1, 0, 0), "obstacle 1 not known yet");
        let peer = Readings::of(
            1,
            1,
            0,
            [110.0, 50.0],
            &[Measurement { value: [0.5, 79.0], obstacle: 1, ..Default::default() }],
        );
        r.take_input(&StepInput { step: 1, ..input });
        let (c, _) = r.act(&[peer]);
        assert_eq!((c.fused, c.estimates[0].seen), (2, 1));
        assert!((c.estimates[0].mean[1] - 79.0).abs() < 15.0, "{:?}", c.estimates[0].mean);
    }

    #[test]
    fn the_threat_of_an_obstacle_is_the_share_of_its_hypotheses_near_the_main_plan() {
        let main: Vec<Vec2> = (1..=20).map(|k| Vec2::new(150.0 - 4.0 * k as f64, 0.0)).collect();
        // Ten hypotheses crossing the path as the robot passes, ten far away.
        let mut hyp: Vec<crate::filter::State> = (0..10).map(|i| [110.0 + i as f64, -8.0, 0.0, 8.0]).collect();
        hyp.extend((0..10).map(|i| [0.0, 200.0 + i as f64, 0.0, 0.0]));
        assert_eq!(threat(&hyp, &main, 30.0, 0.1), 0.5);
        assert_eq!(threat(&hyp[10..], &main, 30.0, 0.1), 0.05, "never zero");
        assert_eq!(threat(&hyp[..10], &main, 30.0, 0.1), 1.0);
    }

    #[test]
    fn untrusted_measurements_are_ignored() {
        let (mut r, _) = robot(0, Coordination::Independent);
        let future = peer(5, 1);
        let own_id = peer(0, 0);
        let unknown_kind = peer_of(0, 2, 99, [75.5, -19.0]);
        let not_a_number = peer_of(0, 1, 0, [f64::NAN, 0.0]);
        let mut unknown_obstacle = peer(0, 2);
        unknown_obstacle.sightings[0].obstacle = 7;
        let mut overlong = peer(0, 2);
        overlong.count = u32::MAX;
        let (c, _) = r.act(&[future, own_id, unknown_kind, not_a_number, unknown_obstacle]);
        assert!(c.estimate_mean.iter().all(|x| x.is_finite()));
        assert_eq!(c.fused, 1, "only the own reading is fused");
        // A count beyond the message's capacity reads the capacity, no more.
        let (mut r, _) = robot(0, Coordination::Independent);
        assert_eq!(overlong.measurements().count(), MAX_OBSTACLES);
        let (c, _) = r.act(&[overlong]);
        assert_eq!(c.fused, 2, "the peer's one real reading of obstacle 0, once");
    }
}
