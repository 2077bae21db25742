//! The scenario's sections ([`Scenario`](super::Scenario)'s tables): the
//! robots, the obstacle, sensing, the filter, the MPC with the one definition
//! of each of its settings' default and range, the planner, output and runtime.

use super::*;
use crate::math::{cos, sin};

/// Extra outputs of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Output {
    /// Write `replay.html` (the interactive replay page) and the robots'
    /// plans it draws (`plans.csv`). On by default; studies of many runs turn it off.
    pub replay: bool,
    /// Write `run.mcap`, the run as a robotics recording (Foxglove's schemas; `swarm run --mcap`).
    pub mcap: bool,
    /// Steps at which the main robot's particles are written to `particles.csv`
    /// (a 300-particle low-variance subsample; drawn as `particles.svg`, like the paper's Fig. 6).
    pub particle_steps: Vec<u64>,
    /// Steps whose main-robot MPC instance is written to `mpc/step-N.json`
    /// (the exact `swarm mpc` input, warm start included): a list, or `"all"`.
    #[serde(skip_serializing_if = "StepSelection::is_empty")]
    pub mpc_steps: StepSelection,
    /// Steps whose observers' planning instances are written to
    /// `planner/step-N-robot-K.json` (the exact `swarm plan` input, warm start
    /// included): a list, or `"all"`.
    #[serde(skip_serializing_if = "StepSelection::is_empty")]
    pub planner_steps: StepSelection,
    /// What tells this run apart in figure legends and page titles, e.g.
    /// `comm.drop_probability=0.3`. `swarm run --set` and sweep grid points fill it in with
    /// their overrides when it is empty; it changes nothing else.
    #[serde(skip_serializing_if = "String::is_empty")]
    pub label: String,
    /// Score every robot's estimates as a tracker's (`tracking.csv`, `tracks.csv` and
    /// `summary.json` `tracking`: OSPA, GOSPA, false and missed tracks) also when the
    /// readings are labelled, each seen obstacle's estimate as a track of that id. Always
    /// on when the robots track.
    #[serde(skip_serializing_if = "is_false")]
    pub tracking: bool,
    /// Write `readings.csv`: every reading every tracking robot fused, in the order it fused
    /// them, with its true source (an obstacle id, or `clutter`). `swarm track` reruns a
    /// robot's tracker on it.
    #[serde(skip_serializing_if = "is_false")]
    pub readings: bool,
}

impl Default for Output {
    fn default() -> Self {
        Output {
            replay: true,
            mcap: false,
            particle_steps: Vec::new(),
            mpc_steps: StepSelection::default(),
            planner_steps: StepSelection::default(),
            label: String::new(),
            tracking: false,
            readings: false,
        }
    }
}

/// Some steps of an episode, or all of them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StepSelection {
    /// Every step.
    All,
    /// These steps (none by default).
    Steps(Vec<u64>),
}

impl Default for StepSelection {
    fn default() -> Self {
        StepSelection::Steps(Vec::new())
    }
}

impl StepSelection {
    /// Whether `step` is selected.
    pub fn contains(&self, step: u64) -> bool {
        match self {
            StepSelection::All => true,
            StepSelection::Steps(s) => s.contains(&step),
        }
    }
    /// Whether no step is selected.
    pub fn is_empty(&self) -> bool {
        matches!(self, StepSelection::Steps(s) if s.is_empty())
    }
}

impl Serialize for StepSelection {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        match self {
            StepSelection::All => ser.serialize_str("all"),
            StepSelection::Steps(s) => s.serialize(ser),
        }
    }
}

impl<'de> Deserialize<'de> for StepSelection {
    fn deserialize<D: serde::Deserializer<'de>>(de: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl<'de> serde::de::Visitor<'de> for Visitor {
            type Value = StepSelection;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a list of steps or \"all\"")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<StepSelection, E> {
                match v {
                    "all" => Ok(StepSelection::All),
                    other => Err(E::invalid_value(serde::de::Unexpected::Str(other), &self)),
                }
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<StepSelection, A::Error> {
                let mut steps = Vec::new();
                while let Some(s) = seq.next_element::<u64>()? {
                    steps.push(s);
                }
                Ok(StepSelection::Steps(steps))
            }
        }
        de.deserialize_any(Visitor)
    }
}

/// Runtime settings: the lockstep barrier and what a robot's failure does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Runtime {
    /// How long a multi-process barrier waits for the slowest process, ms.
    /// Unset: [`Scenario::barrier_timeout`] scales it with the work per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub barrier_timeout_ms: Option<u64>,
    /// What the loss of an observer (its process or thread ended, or, in a
    /// multi-process run, it did not answer within the barrier timeout; an
    /// in-process thread that hangs without ending is not detected) does. The main robot's loss
    /// always ends the run.
    pub on_observer_failure: ObserverFailure,
    /// Robots made to fail on purpose (fault-injection tests): robot `robot`
    /// ends with an error on receiving the input of step `step`, before it
    /// broadcasts anything of that step.
    pub inject_failures: Vec<InjectedFailure>,
    /// `lockstep` (every step waits for every robot) or `wall` (the world
    /// advances every `dt` of wall time; Zenoh runs only).
    #[serde(skip_serializing_if = "is_lockstep")]
    pub clock: Clock,
}

/// What paces the world.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// A step ends when every live robot's control of it has arrived: deterministic.
    #[default]
    Lockstep,
    /// A step ends `dt` of wall time after it started. Each robot's newest control
    /// by then is applied; a robot whose control of the step has not arrived keeps
    /// its newest earlier one (a deadline miss, counted). For real robots and slow
    /// policies; not deterministic, unless every robot meets every deadline.
    Wall,
}

fn is_lockstep(c: &Clock) -> bool {
    *c == Clock::Lockstep
}

/// What the loss of an observer does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ObserverFailure {
    /// The run fails (exit code 1), keeping what was recorded (marked incomplete).
    #[default]
    Abort,
    /// The observer is dropped from the barrier at the step it was lost; the
    /// rest of the swarm goes on. The summary lists the lost robots.
    Continue,
}

/// A robot made to fail at a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InjectedFailure {
    /// Robot id (0 = main robot).
    pub robot: u32,
    /// Step at whose input it fails.
    pub step: u64,
}

/// The main robot: drives from `start` to `goal` with robust MPC.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MainRobot {
    /// Initial position, m.
    pub start: [f64; 2],
    /// Initial velocity, m/s.
    pub velocity: [f64; 2],
    /// Goal position, m.
    pub goal: [f64; 2],
    /// This robot's sensor where it differs from `[sensor]` (only the fields given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor: Option<SensorOverride>,
}

/// An observation robot: moves to maximise mutual information.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Observer {
    /// Initial position, m.
    pub start: [f64; 2],
    /// Initial velocity, m/s.
    pub velocity: [f64; 2],
    /// This robot's sensor where it differs from `[sensor]` (only the fields given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor: Option<SensorOverride>,
    /// This robot's planner where it differs from `planner.kind`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub planner: Option<PlannerKind>,
    /// This robot's cruise velocity where it differs from `planner.cruise_velocity`, m/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cruise_velocity: Option<[f64; 2]>,
}

/// K observers placed by a named rule, so a large swarm needs no list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SwarmLayout {
    /// How many observers to generate.
    pub observers: usize,
    /// The placement rule.
    pub layout: Layout,
    /// Centre of the `ring` and of the `random` box, m.
    pub center: [f64; 2],
    /// Radius of the `ring`, m.
    pub radius: f64,
    /// Ends of the `line` (observers evenly spaced from `start` to `end`, both included), m.
    pub start: [f64; 2],
    /// See `start`, m.
    pub end: [f64; 2],
    /// Half-widths of the `random` box around `center`, m.
    pub half_size: [f64; 2],
    /// Seed of the `random` layout (its own: the run's seed does not move the robots).
    pub layout_seed: u64,
    /// The generated observers' sensor where it differs from `[sensor]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sensor: Option<SensorOverride>,
}

/// Placement rules of [`SwarmLayout`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// Evenly on a circle, the first at the top (`center + (0, radius)`), counter-clockwise.
    #[default]
    Ring,
    /// Evenly on a segment.
    Line,
    /// Uniformly in a box.
    Random,
}

impl Default for SwarmLayout {
    fn default() -> Self {
        // Around case 4's crossing point: the obstacle crosses the main robot's path near x = 75.
        SwarmLayout {
            observers: 0,
            layout: Layout::Ring,
            center: [75.0, 0.0],
            radius: 45.0,
            start: [0.0, 40.0],
            end: [150.0, 40.0],
            half_size: [75.0, 50.0],
            layout_seed: 0,
            sensor: None,
        }
    }
}

impl SwarmLayout {
    /// The generated observers' start positions, m.
    pub fn positions(&self) -> Vec<[f64; 2]> {
        let k = self.observers;
        match self.layout {
            Layout::Ring => (0..k)
                .map(|i| {
                    let a = std::f64::consts::FRAC_PI_2 + std::f64::consts::TAU * i as f64 / k as f64;
                    [self.center[0] + self.radius * cos(a), self.center[1] + self.radius * sin(a)]
                })
                .collect(),
            Layout::Line => (0..k)
                .map(|i| {
                    let f = if k > 1 { i as f64 / (k - 1) as f64 } else { 0.5 };
                    [
                        self.start[0] + f * (self.end[0] - self.start[0]),
                        self.start[1] + f * (self.end[1] - self.start[1]),
                    ]
                })
                .collect(),
            Layout::Random => {
                use rand::RngExt;
                let mut rng = crate::rng::stream(self.layout_seed, crate::rng::Purpose::SwarmLayout, 0);
                (0..k)
                    .map(|_| {
                        let (u, v): (f64, f64) = (rng.random(), rng.random());
                        [
                            self.center[0] + (2.0 * u - 1.0) * self.half_size[0],
                            self.center[1] + (2.0 * v - 1.0) * self.half_size[1],
                        ]
                    })
                    .collect()
            }
        }
    }
}

/// The obstacle: constant velocity plus Gaussian acceleration noise (Eq. 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Obstacle {
    /// Initial position, m.
    pub position: [f64; 2],
    /// Initial velocity, m/s.
    pub velocity: [f64; 2],
    /// Standard deviation of the white acceleration noise, m/s^2.
    pub accel_noise: f64,
    /// Safety distance D kept from this obstacle, m (default `mpc.safe_distance`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub safe_distance: Option<f64>,
}

/// The static map every robot knows: walls and convex polygons that robots
/// may not enter and, with `sensor.occlusion`, that block sight. Moving
/// obstacles are not blocked by it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Map {
    /// Distance every robot keeps from every wall and polygon, m.
    pub clearance: f64,
    /// Wall segments.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub walls: Vec<Wall>,
    /// Convex polygons.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub polygons: Vec<Polygon>,
}

impl Map {
    /// Whether the map has no walls or polygons (an open plane).
    pub fn is_empty(&self) -> bool {
        self.walls.is_empty() && self.polygons.is_empty()
    }
}

impl Default for Map {
    fn default() -> Self {
        Map { clearance: 1.0, walls: Vec::new(), polygons: Vec::new() }
    }
}

/// A straight wall of `[[map.walls]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Wall {
    /// One end of its centre line, m.
    pub from: [f64; 2],
    /// The other end, m.
    pub to: [f64; 2],
    /// Thickness across the centre line, m (0: a line).
    pub thickness: f64,
}

/// A convex polygon of `[[map.polygons]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Polygon {
    /// Its corners in order (either way round), m.
    pub points: Vec<[f64; 2]>,
}

/// Sensor noise (Table 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sensor {
    /// `position` (noisy obstacle position) or `range` (distance only).
    pub model: SensorKind,
    /// Noise std along the line of sight (and of the range), m.
    pub sigma_d: f64,
    /// Noise std across the line of sight, m (position model only).
    pub sigma_b: f64,
    /// Farthest obstacle the sensor reads, m (0: unlimited). An obstacle beyond
    /// it gives no reading; robots plan with this (none beyond it, none from it).
    #[serde(skip_serializing_if = "is_zero")]
    pub range_m: f64,
    /// Whether the map's walls and polygons block the sensor's line of sight:
    /// an obstacle hidden behind one gives no reading.
    #[serde(skip_serializing_if = "is_false")]
    pub occlusion: bool,
    /// Whether each reading names the obstacle it saw. With `false` a
    /// reading carries no id, and every robot tracks an unknown number of
    /// obstacles (`[tracker]`).
    #[serde(skip_serializing_if = "is_true")]
    pub labelled: bool,
    /// p_D: the probability that an obstacle in range and in sight is read, in (0, 1].
    #[serde(skip_serializing_if = "is_one")]
    pub detection_probability: f64,
    /// Mean number of false readings per scan (Poisson), spread uniformly
    /// over the disc of `range_m` around the sensor (200 m when unlimited).
    /// Needs `labelled = false`: a false reading names no obstacle.
    #[serde(skip_serializing_if = "is_zero")]
    pub clutter_rate: f64,
}

fn is_true(v: &bool) -> bool {
    *v
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

fn is_false(v: &bool) -> bool {
    !*v
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// One robot's sensor where it differs from `[sensor]`: each field given
/// replaces the scenario's, the others are the scenario's (a heterogeneous
/// swarm, the paper's motivation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct SensorOverride {
    /// `position` or `range`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<SensorKind>,
    /// Noise std along the line of sight (and of the range), m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sigma_d: Option<f64>,
    /// Noise std across the line of sight, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sigma_b: Option<f64>,
    /// Farthest obstacle read, m (0: unlimited).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range_m: Option<f64>,
    /// Whether the map blocks the line of sight.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub occlusion: Option<bool>,
    /// Whether readings name their obstacle.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub labelled: Option<bool>,
    /// p_D, in (0, 1].
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detection_probability: Option<f64>,
    /// Mean false readings per scan.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub clutter_rate: Option<f64>,
}

impl SensorOverride {
    /// `base` with the fields given here replaced.
    pub fn apply(&self, base: SensorModel) -> SensorModel {
        SensorModel {
            kind: self.model.unwrap_or(base.kind),
            sigma_d: self.sigma_d.unwrap_or(base.sigma_d),
            sigma_b: self.sigma_b.unwrap_or(base.sigma_b),
        }
    }
}

/// Particle filter settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Filter {
    /// Number of particles M.
    pub particles: usize,
    /// Acceleration noise std the filter assumes for the obstacle, m/s^2.
    pub accel_noise: f64,
    /// Std of the prior velocity around zero, m/s.
    pub init_velocity_std: f64,
    /// Resample when the effective sample size drops below this fraction of M.
    pub resample_threshold: f64,
    /// Bandwidth of the regularisation kernel applied after resampling, as a
    /// multiple of Silverman's rule for the particle count (0 = off).
    pub kernel_bandwidth: f64,
    /// Divergence gate, sigma: a measurement farther than this (Mahalanobis
    /// distance under the sensor noise) from every particle means the filter
    /// has lost the obstacle, and part of the set is re-drawn around the
    /// measurement. 0 disables it.
    pub reseed_gate: f64,
    /// Fraction of the particles re-drawn when the divergence gate trips.
    pub reseed_fraction: f64,
    /// A step's readings (fused together) that would leave fewer than this
    /// fraction of M effective particles are applied in stages, with
    /// resampling between (progressive correction); 0 disables it.
    pub tempering_threshold: f64,
}

/// How the collision constraint is tightened by the uncertainty of the
/// obstacle forecast.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Tightening {
    /// The paper's: a margin of `mpc.alpha` standard deviations of the
    /// linearised constraint, `D^2 - |d|^2 + 2 alpha sqrt(d^T C d) <= 0`.
    #[default]
    Sigma,
    /// A chance constraint: the probability of coming within D of the
    /// obstacle at some step of the horizon is at most `mpc.risk`
    /// (`docs/chance-constraint.md`).
    Chance,
}

/// MPC constraints (Eq. 2-3) and barrier-method settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mpc {
    /// Prediction horizon N, steps.
    pub horizon: usize,
    /// Safety distance D to the obstacle, m.
    pub safe_distance: f64,
    /// How the collision constraint is tightened by the forecast's uncertainty.
    pub tightening: Tightening,
    /// Robustness factor alpha (Table 1), with `tightening = "sigma"`.
    pub alpha: f64,
    /// With `tightening = "chance"`: the accepted probability that the
    /// obstacle, distributed as the filter's forecast, comes within D of the
    /// plan at some step of the horizon (allocated over its N steps).
    pub risk: f64,
    /// Speed limit, m/s.
    pub v_max: f64,
    /// Acceleration limit, m/s^2.
    pub a_max: f64,
    /// Cap on Newton iterations per solve: Phase I and Phase II together,
    /// across every start (each Phase I attempt gets at most a fifth of it,
    /// each feasible start's Phase II an equal share of what is left, one more
    /// share kept for the other passing class when the plan meets the obstacle).
    pub max_newton_iterations: usize,
    /// Stop when the barrier's duality-gap bound m/t is below this fraction of the cost.
    pub gap_tolerance: f64,
}

/// Whether observers account for the other robots' measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Coordination {
    /// Each observer maximises the MI of its own measurements (the paper).
    #[default]
    Independent,
    /// Each observer maximises the MI of its measurements jointly with the
    /// measurements every other robot will take along its last published
    /// plan, so observers do not duplicate each other's views.
    Joint,
}

/// How an observer weighs the information about each obstacle (several obstacles).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TargetWeighting {
    /// Every known obstacle's information counts the same.
    #[default]
    Uniform,
    /// Each obstacle's information is weighted by how much it threatens the
    /// main robot's plan: the fraction of its hypotheses whose forecast comes
    /// within 3 D of the main robot's latest plan (at least 0.05). The
    /// observers then read the main robot's plans, over the same links.
    Risk,
}

/// What an observer decides its acceleration with. The policies beside the
/// paper's planner are simple enough to write again in any language, so a
/// robot outside this program (`swarm run --external-robots`) running the
/// same policy gives the same run, byte for byte: the protocol's conformance
/// test. A policy observer senses and broadcasts as every robot does but keeps
/// no estimate (it needs none), and publishes an empty plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlannerKind {
    /// Information seeking (Eq. 4-5, the paper).
    #[default]
    Mi,
    /// Brakes to a stop and stays there: a = -v / dt (the world clips it to `mpc.a_max`).
    Hold,
    /// Accelerates to the cruise velocity c and keeps it: a = (c - v) / dt (clipped likewise).
    ConstantHeading,
}

impl PlannerKind {
    /// The name in a scenario file.
    pub fn name(self) -> &'static str {
        match self {
            PlannerKind::Mi => "mi",
            PlannerKind::Hold => "hold",
            PlannerKind::ConstantHeading => "constant_heading",
        }
    }
}

/// Information-seeking planner settings (Eq. 4-5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Planner {
    /// `mi` (the paper), `hold` or `constant_heading`: every observer's, unless
    /// its `[[observers]]` entry says otherwise.
    #[serde(skip_serializing_if = "is_mi")]
    pub kind: PlannerKind,
    /// The velocity a `constant_heading` observer keeps, m/s.
    #[serde(skip_serializing_if = "is_still")]
    pub cruise_velocity: [f64; 2],
    /// `independent` (the paper) or `joint` (account for the peers' plans).
    pub coordination: Coordination,
    /// Particles (low-variance subsample of the filter's) used in the MI estimate.
    pub mi_particles: usize,
    /// Cap on gradient iterations per plan.
    pub max_iterations: usize,
    /// `uniform` or `risk`: how each obstacle's information is weighted.
    #[serde(skip_serializing_if = "is_uniform")]
    pub target_weighting: TargetWeighting,
}

fn is_mi(k: &PlannerKind) -> bool {
    *k == PlannerKind::Mi
}

fn is_still(v: &[f64; 2]) -> bool {
    *v == [0.0; 2]
}

fn is_uniform(w: &TargetWeighting) -> bool {
    *w == TargetWeighting::Uniform
}

impl Default for MainRobot {
    fn default() -> Self {
        MainRobot { start: [150.0, 0.0], velocity: [0.0, 0.0], goal: [0.0, 0.0], sensor: None }
    }
}

impl Default for Observer {
    fn default() -> Self {
        Observer { start: [100.0, 40.0], velocity: [0.0, 0.0], sensor: None, planner: None, cruise_velocity: None }
    }
}

impl Default for Obstacle {
    fn default() -> Self {
        Obstacle { position: [75.0, -20.0], velocity: [0.0, 8.0], accel_noise: 0.5, safe_distance: None }
    }
}

impl Default for Sensor {
    fn default() -> Self {
        Sensor {
            model: SensorKind::Position,
            sigma_d: 1.0,
            sigma_b: 10.0,
            range_m: 0.0,
            occlusion: false,
            labelled: true,
            detection_probability: 1.0,
            clutter_rate: 0.0,
        }
    }
}

impl Default for Filter {
    fn default() -> Self {
        Filter {
            particles: 2000,
            accel_noise: 3.0,
            init_velocity_std: 10.0,
            resample_threshold: 0.5,
            kernel_bandwidth: 1.0,
            reseed_gate: 5.0,
            reseed_fraction: 0.25,
            tempering_threshold: 0.1,
        }
    }
}

/// The range a real-valued setting must lie in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RealRange {
    /// A finite number > 0.
    Positive,
    /// A finite number >= 0.
    NonNegative,
    /// A probability in (0, 0.5].
    Risk,
    /// A number in `lo..=hi`; `expected` says so in messages ("a number in ...").
    Within {
        /// Least value allowed.
        lo: f64,
        /// Largest value allowed.
        hi: f64,
        /// The range as messages name it.
        expected: &'static str,
    },
}

impl RealRange {
    /// Whether `v` lies in the range (never for NaN or an infinity).
    pub fn contains(self, v: f64) -> bool {
        match self {
            RealRange::Positive => v.is_finite() && v > 0.0,
            RealRange::NonNegative => v.is_finite() && v >= 0.0,
            RealRange::Risk => v > 0.0 && v <= 0.5,
            RealRange::Within { lo, hi, .. } => (lo..=hi).contains(&v),
        }
    }

    /// What a finite value outside the range should be, as the scenario
    /// check says it (after "expected"): e.g. "a number > 0".
    pub fn expected(self) -> &'static str {
        match self {
            RealRange::Positive => "a number > 0",
            RealRange::NonNegative => "a number >= 0",
            RealRange::Risk => "a probability in (0, 0.5]",
            RealRange::Within { expected, .. } => expected,
        }
    }

    /// What any value outside the range should be, finite or not, as the
    /// checks that give one message per field say it (`swarm mpc`'s problem
    /// files): e.g. "a finite number > 0".
    pub fn expected_finite(self) -> &'static str {
        match self {
            RealRange::Positive => "a finite number > 0",
            RealRange::NonNegative => "a finite number >= 0",
            RealRange::Risk | RealRange::Within { .. } => self.expected(),
        }
    }
}

/// A real-valued setting: its default and its range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealSetting {
    /// The value when none is given.
    pub default: f64,
    /// The values allowed.
    pub range: RealRange,
}

/// An integer setting: its default and its bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntSetting {
    /// The value when none is given.
    pub default: usize,
    /// Least value allowed.
    pub min: usize,
    /// Largest value allowed.
    pub max: usize,
}

impl IntSetting {
    /// Whether `v` lies in `min..=max`.
    pub fn contains(self, v: usize) -> bool {
        (self.min..=self.max).contains(&v)
    }
}

/// The one definition of each `[mpc]` setting's default and range: the
/// scenario's defaults and check ([`Scenario::validate`]), `swarm mpc`'s
/// problem files and the barrier solver's defaults (`BarrierSettings`) all use
/// these. Units as in the fields of [`Mpc`].
impl Mpc {
    /// `horizon`, steps: at most what a plan message carries.
    pub const HORIZON: IntSetting = IntSetting { default: 20, min: 1, max: MAX_HORIZON };
    /// `safe_distance`, m.
    pub const SAFE_DISTANCE: RealSetting = RealSetting { default: 10.0, range: RealRange::Positive };
    /// `alpha`, dimensionless.
    pub const ALPHA: RealSetting = RealSetting { default: 1.0, range: RealRange::NonNegative };
    /// `risk`, a probability over the horizon.
    pub const RISK: RealSetting = RealSetting { default: 0.05, range: RealRange::Risk };
    /// `v_max`, m/s.
    pub const V_MAX: RealSetting = RealSetting { default: 40.0, range: RealRange::Positive };
    /// `a_max`, m/s^2.
    pub const A_MAX: RealSetting = RealSetting { default: 40.0, range: RealRange::Positive };
    /// `max_newton_iterations`, Newton iterations per solve.
    pub const MAX_NEWTON_ITERATIONS: IntSetting = IntSetting { default: 400, min: 1, max: 100_000 };
    /// `gap_tolerance`, relative (a fraction of the cost): above 1 it stops at
    /// once, below 1e-12 f64 rounding cannot reach it.
    pub const GAP_TOLERANCE: RealSetting = RealSetting {
        default: 1e-6,
        range: RealRange::Within { lo: 1e-12, hi: 1.0, expected: "a number in 1e-12..=1" },
    };
}

impl Default for Mpc {
    fn default() -> Self {
        Mpc {
            horizon: Mpc::HORIZON.default,
            safe_distance: Mpc::SAFE_DISTANCE.default,
            tightening: Tightening::Sigma,
            alpha: Mpc::ALPHA.default,
            risk: Mpc::RISK.default,
            v_max: Mpc::V_MAX.default,
            a_max: Mpc::A_MAX.default,
            max_newton_iterations: Mpc::MAX_NEWTON_ITERATIONS.default,
            gap_tolerance: Mpc::GAP_TOLERANCE.default,
        }
    }
}

impl Default for Planner {
    fn default() -> Self {
        Planner {
            kind: PlannerKind::Mi,
            cruise_velocity: [0.0; 2],
            coordination: Coordination::Independent,
            mi_particles: 20,
            max_iterations: 15,
            target_weighting: TargetWeighting::Uniform,
        }
    }
}

/// The tracker every robot runs when some sensor's readings are unlabelled
/// (`sensor.labelled = false`): tracks with an existence probability, born
/// from readings no track explains, confirmed, and deleted
/// (`docs/tracking.md`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Tracker {
    /// Existence probability of a track born from a reading that no track explains, in (0, 1).
    pub birth_existence: f64,
    /// A reading starts a track only when it is no existing track's with at least this
    /// probability, in (0, 1]: a reading that may be a new track's second sighting starts none.
    pub birth_unexplained: f64,
    /// A track is confirmed (planned around, reported) once its existence reaches this, in (0, 1).
    pub confirm_existence: f64,
    /// A track is deleted once its existence falls below this, in (0, birth_existence).
    pub delete_existence: f64,
    /// A reading farther than this many sigma from a track's predicted reading
    /// (Mahalanobis distance under the track's spread plus the sensor noise) is not its.
    pub gate: f64,
    /// A track whose position standard deviation grows beyond this is deleted, m.
    pub max_position_std: f64,
    /// Most tracks one robot keeps; a reading that would start one more starts none.
    pub max_tracks: usize,
    /// Particles of a tentative track (at most `filter.particles`); a confirmed track
    /// has `filter.particles`. Most tentative tracks are false readings' and live a scan.
    pub birth_particles: usize,
    /// Belief-propagation sweeps per scan for the association probabilities (a cap).
    pub association_iterations: usize,
}

impl Default for Tracker {
    fn default() -> Self {
        Tracker {
            birth_existence: 0.1,
            birth_unexplained: 0.5,
            confirm_existence: 0.9,
            delete_existence: 0.02,
            gate: 5.0,
            max_position_std: 40.0,
            max_tracks: 64,
            birth_particles: 200,
            association_iterations: 50,
        }
    }
}

impl Tracker {
    /// Whether every field has its default (the section is then not written).
    pub fn is_default(&self) -> bool {
        *self == Tracker::default()
    }
}
