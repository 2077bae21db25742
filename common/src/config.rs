//! Scenario configuration (TOML).
//!
//! Every field has a default; unknown fields are rejected; [`Scenario::validate`]
//! checks ranges and names the offending field by its dotted path.

pub use crate::comm::{Comm, JitterKind, LateFusion, LinkOverride, LinkParams};
use crate::messages::{MAX_HORIZON, MAX_ROBOTS};
use crate::sensor::{SensorKind, SensorModel};
use serde::{Deserialize, Serialize};

/// A u64 seed in TOML: an integer up to 2^63 - 1, or a string of digits for
/// any u64 (TOML integers are 64-bit signed). Written back the same way.
mod seed_serde {
    use serde::{Deserializer, Serializer, de};

    pub fn serialize<S: Serializer>(seed: &u64, s: S) -> Result<S::Ok, S::Error> {
        match i64::try_from(*seed) {
            Ok(v) => s.serialize_i64(v),
            Err(_) => s.serialize_str(&seed.to_string()),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
        struct Seed;
        impl de::Visitor<'_> for Seed {
            type Value = u64;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a non-negative integer seed (0 ..= 18446744073709551615; above 2^63 - 1 as a string)")
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<u64, E> {
                u64::try_from(v).map_err(|_| E::custom(format!("seed = {v}: seeds are non-negative integers")))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<u64, E> {
                Ok(v)
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<u64, E> {
                v.trim().parse().map_err(|_| {
                    E::custom(format!("seed = {v:?}: expected a non-negative integer up to 18446744073709551615"))
                })
            }
        }
        d.deserialize_any(Seed)
    }
}

/// Invalid scenario input.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML could not be parsed into a scenario.
    #[error("{0}")]
    Parse(String),
    /// One or more fields are out of range; one message per problem.
    #[error("invalid scenario:\n  {}", .0.join("\n  "))]
    Invalid(Vec<String>),
}

/// One simulated episode: robots, obstacle, sensing, estimation and planning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// Name used in output paths and summaries.
    pub name: String,
    /// Seed of every random stream of the run: any u64. TOML integers stop at
    /// 2^63 - 1, so larger seeds are written as a string (`seed = "18446744073709551615"`).
    #[serde(with = "seed_serde")]
    pub seed: u64,
    /// Time step, s.
    pub dt: f64,
    /// Episode length limit, steps.
    pub max_steps: u64,
    /// The episode ends when the main robot is this close to its goal, m.
    pub goal_tolerance: f64,
    /// The main robot (robot id 0).
    pub main: MainRobot,
    /// Observation robots (robot ids 1, 2, ...).
    pub observers: Vec<Observer>,
    /// The moving obstacle (ground truth).
    pub obstacle: Obstacle,
    /// The sensor every robot carries.
    pub sensor: Sensor,
    /// Every robot's particle filter.
    pub filter: Filter,
    /// Constraints and solver settings shared by every robot's MPC.
    pub mpc: Mpc,
    /// The observation robots' information-seeking planner.
    pub planner: Planner,
    /// Multi-process runtime settings.
    pub runtime: Runtime,
    /// Communication imperfections on the measurement broadcast.
    pub comm: Comm,
    /// Extra outputs.
    pub output: Output,
}

/// Extra outputs of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Output {
    /// Steps at which the main robot's particles are written to `particles.csv`
    /// (a 300-particle low-variance subsample; drawn as `particles.svg`, like the paper's Fig. 6).
    pub particle_steps: Vec<u64>,
}

/// Runtime settings: the lockstep barrier and what a robot's failure does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Runtime {
    /// How long a multi-process barrier waits for the slowest process, ms.
    /// Unset: [`Scenario::barrier_timeout`] scales it with the work per step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub barrier_timeout_ms: Option<u64>,
    /// What the loss of an observer (its process or thread ended, or it did
    /// not answer within the barrier timeout) does. The main robot's loss
    /// always ends the run.
    pub on_observer_failure: ObserverFailure,
    /// Robots made to fail on purpose (fault-injection tests): robot `robot`
    /// ends with an error on receiving the input of step `step`, before it
    /// broadcasts anything of that step.
    pub inject_failures: Vec<InjectedFailure>,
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
}

/// An observation robot: moves to maximise mutual information.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Observer {
    /// Initial position, m.
    pub start: [f64; 2],
    /// Initial velocity, m/s.
    pub velocity: [f64; 2],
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
    /// A reading that would leave fewer than this fraction of M effective
    /// particles is applied in stages, with resampling between (progressive
    /// correction); 0 disables it.
    pub tempering_threshold: f64,
}

/// MPC constraints (Eq. 2-3) and barrier-method settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mpc {
    /// Prediction horizon N, steps.
    pub horizon: usize,
    /// Safety distance D to the obstacle, m.
    pub safe_distance: f64,
    /// Robustness factor alpha (Table 1).
    pub alpha: f64,
    /// Speed limit, m/s.
    pub v_max: f64,
    /// Acceleration limit, m/s^2.
    pub a_max: f64,
    /// Cap on Newton iterations per solve phase (Phase I attempts share one cap, Phase II has one).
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

/// Information-seeking planner settings (Eq. 4-5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Planner {
    /// `independent` (the paper) or `joint` (account for the peers' plans).
    pub coordination: Coordination,
    /// Particles (low-variance subsample of the filter's) used in the MI estimate.
    pub mi_particles: usize,
    /// Cap on gradient iterations per plan.
    pub max_iterations: usize,
}

impl Default for Scenario {
    fn default() -> Self {
        Scenario {
            name: "scenario".into(),
            seed: 0,
            dt: 0.1,
            max_steps: 300,
            goal_tolerance: 1.0,
            main: MainRobot::default(),
            observers: Vec::new(),
            obstacle: Obstacle::default(),
            sensor: Sensor::default(),
            filter: Filter::default(),
            mpc: Mpc::default(),
            planner: Planner::default(),
            runtime: Runtime::default(),
            comm: Comm::default(),
            output: Output::default(),
        }
    }
}

impl Default for MainRobot {
    fn default() -> Self {
        MainRobot { start: [150.0, 0.0], velocity: [0.0, 0.0], goal: [0.0, 0.0] }
    }
}

impl Default for Observer {
    fn default() -> Self {
        Observer { start: [100.0, 40.0], velocity: [0.0, 0.0] }
    }
}

impl Default for Obstacle {
    fn default() -> Self {
        Obstacle { position: [75.0, -20.0], velocity: [0.0, 8.0], accel_noise: 0.5 }
    }
}

impl Default for Sensor {
    fn default() -> Self {
        Sensor { model: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 }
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

impl Default for Mpc {
    fn default() -> Self {
        Mpc {
            horizon: 20,
            safe_distance: 10.0,
            alpha: 1.0,
            v_max: 40.0,
            a_max: 40.0,
            max_newton_iterations: 200,
            gap_tolerance: 1e-6,
        }
    }
}

impl Default for Planner {
    fn default() -> Self {
        Planner { coordination: Coordination::Independent, mi_particles: 20, max_iterations: 15 }
    }
}

/// Most particle-history entries one robot may keep (16 bytes each: 320 MB).
const MAX_HISTORY_ENTRIES: u64 = 20_000_000;

/// Collects range problems, each naming its field path.
struct Check(Vec<String>);

impl Check {
    fn finite(&mut self, path: &str, v: f64) -> bool {
        if v.is_finite() {
            true
        } else {
            self.0.push(format!("{path} = {v}: expected a finite number"));
            false
        }
    }
    fn positive(&mut self, path: &str, v: f64) {
        if self.finite(path, v) && v <= 0.0 {
            self.0.push(format!("{path} = {v}: expected a number > 0"));
        }
    }
    fn non_negative(&mut self, path: &str, v: f64) {
        if self.finite(path, v) && v < 0.0 {
            self.0.push(format!("{path} = {v}: expected a number >= 0"));
        }
    }
    fn point(&mut self, path: &str, v: [f64; 2]) {
        for (i, x) in v.iter().enumerate() {
            self.finite(&format!("{path}[{i}]"), *x);
        }
    }
    fn int_range(&mut self, path: &str, v: usize, lo: usize, hi: usize) {
        if v < lo || v > hi {
            self.0.push(format!("{path} = {v}: expected an integer in {lo}..={hi}"));
        }
    }
}

impl Scenario {
    fn validate_comm(&self, c: &mut Check) {
        self.comm.check(self.robot_count(), &mut c.0);
        // Each robot keeps (max_lag_steps + 1) positions per particle (16 bytes each).
        let history = self.filter.particles as u64 * (self.comm.max_lag_steps + 1);
        if history > MAX_HISTORY_ENTRIES {
            c.0.push(format!(
                "comm.max_lag_steps = {} with filter.particles = {}: {history} history entries per robot, expected at most {MAX_HISTORY_ENTRIES} (lower either)",
                self.comm.max_lag_steps, self.filter.particles
            ));
        }
    }

    /// Parses a scenario from TOML text (without validating ranges).
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))
    }

    /// A short, stable hash (8 hex digits, FNV-1a over the resolved TOML) of
    /// everything but the seed: two scenarios with the same name and different
    /// settings get different fingerprints, used to keep their outputs apart.
    pub fn fingerprint(&self) -> String {
        let text = toml::to_string(&Scenario { seed: 0, ..self.clone() }).unwrap_or_default();
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        format!("{:08x}", (h >> 32) ^ (h & 0xffff_ffff))
    }

    /// How long a barrier waits for the slowest participant:
    /// `runtime.barrier_timeout_ms` when set, else 5 s plus 10 us per particle
    /// per robot (a step's filter and planner work grows with both, and on two
    /// cores every robot process may wait for a core; 10 us is about ten times
    /// what a particle costs a robot per step on this project's 2-core machine).
    pub fn barrier_timeout(&self) -> std::time::Duration {
        let auto = 5000 + (self.filter.particles as u64).saturating_mul(self.robot_count() as u64) / 100;
        std::time::Duration::from_millis(self.runtime.barrier_timeout_ms.unwrap_or(auto.min(3_600_000)))
    }

    /// Number of robots (main plus observers).
    pub fn robot_count(&self) -> usize {
        1 + self.observers.len()
    }

    /// The sensor model every robot uses.
    pub fn sensor_model(&self) -> SensorModel {
        SensorModel { kind: self.sensor.model, sigma_d: self.sensor.sigma_d, sigma_b: self.sensor.sigma_b }
    }

    /// Checks every range; returns all problems at once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut c = Check(Vec::new());
        if self.name.is_empty() || !self.name.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)) {
            c.0.push(format!("name = {:?}: expected a non-empty name of letters, digits, '-', '_' or '.'", self.name));
        }
        c.positive("dt", self.dt);
        for (i, &s) in self.output.particle_steps.iter().enumerate() {
            if s >= self.max_steps {
                c.0.push(format!(
                    "output.particle_steps[{i}] = {s}: expected a step below max_steps = {}",
                    self.max_steps
                ));
            }
        }
        if self.max_steps == 0 || self.max_steps > 1_000_000 {
            c.0.push(format!("max_steps = {}: expected an integer in 1..=1000000", self.max_steps));
        }
        c.positive("goal_tolerance", self.goal_tolerance);
        c.point("main.start", self.main.start);
        c.point("main.velocity", self.main.velocity);
        c.point("main.goal", self.main.goal);
        if self.robot_count() > MAX_ROBOTS {
            c.0.push(format!(
                "observers: {} observers make {} robots; the message capacity allows at most {MAX_ROBOTS} robots",
                self.observers.len(),
                self.robot_count()
            ));
        }
        for (i, o) in self.observers.iter().enumerate() {
            c.point(&format!("observers[{i}].start"), o.start);
            c.point(&format!("observers[{i}].velocity"), o.velocity);
        }
        c.point("obstacle.position", self.obstacle.position);
        c.point("obstacle.velocity", self.obstacle.velocity);
        c.non_negative("obstacle.accel_noise", self.obstacle.accel_noise);
        c.positive("sensor.sigma_d", self.sensor.sigma_d);
        c.positive("sensor.sigma_b", self.sensor.sigma_b);
        c.int_range("filter.particles", self.filter.particles, 10, 1_000_000);
        c.non_negative("filter.accel_noise", self.filter.accel_noise);
        c.positive("filter.init_velocity_std", self.filter.init_velocity_std);
        if c.finite("filter.resample_threshold", self.filter.resample_threshold)
            && !(0.0..=1.0).contains(&self.filter.resample_threshold)
        {
            c.0.push(format!(
                "filter.resample_threshold = {}: expected a number in 0..=1",
                self.filter.resample_threshold
            ));
        }
        if c.finite("filter.kernel_bandwidth", self.filter.kernel_bandwidth)
            && !(0.0..=3.0).contains(&self.filter.kernel_bandwidth)
        {
            c.0.push(format!(
                "filter.kernel_bandwidth = {}: expected a number in 0..=3 (a multiple of Silverman's rule)",
                self.filter.kernel_bandwidth
            ));
        }
        c.non_negative("filter.reseed_gate", self.filter.reseed_gate);
        if c.finite("filter.reseed_fraction", self.filter.reseed_fraction)
            && !(self.filter.reseed_fraction > 0.0 && self.filter.reseed_fraction <= 1.0)
        {
            c.0.push(format!("filter.reseed_fraction = {}: expected a number in (0, 1]", self.filter.reseed_fraction));
        }
        if c.finite("filter.tempering_threshold", self.filter.tempering_threshold)
            && !(0.0..1.0).contains(&self.filter.tempering_threshold)
        {
            c.0.push(format!(
                "filter.tempering_threshold = {}: expected a number in 0..1 (a fraction of the particles)",
                self.filter.tempering_threshold
            ));
        }
        c.int_range("mpc.horizon", self.mpc.horizon, 1, MAX_HORIZON);
        c.positive("mpc.safe_distance", self.mpc.safe_distance);
        c.non_negative("mpc.alpha", self.mpc.alpha);
        c.positive("mpc.v_max", self.mpc.v_max);
        c.positive("mpc.a_max", self.mpc.a_max);
        c.int_range("mpc.max_newton_iterations", self.mpc.max_newton_iterations, 1, 100_000);
        if c.finite("mpc.gap_tolerance", self.mpc.gap_tolerance) && !(1e-12..=1.0).contains(&self.mpc.gap_tolerance) {
            c.0.push(format!("mpc.gap_tolerance = {}: expected a number in 1e-12..=1", self.mpc.gap_tolerance));
        }
        c.int_range("planner.mi_particles", self.planner.mi_particles, 2, 2000);
        if self.planner.mi_particles > self.filter.particles {
            c.0.push(format!(
                "planner.mi_particles = {}: expected at most filter.particles = {}",
                self.planner.mi_particles, self.filter.particles
            ));
        }
        if let Some(ms) = self.runtime.barrier_timeout_ms.filter(|&ms| ms == 0 || ms > 3_600_000) {
            c.0.push(format!("runtime.barrier_timeout_ms = {ms}: expected an integer in 1..=3600000"));
        }
        for (i, f) in self.runtime.inject_failures.iter().enumerate() {
            if f.robot as usize >= self.robot_count() {
                c.0.push(format!(
                    "runtime.inject_failures[{i}].robot = {}: the scenario has robots 0..={}",
                    f.robot,
                    self.robot_count() - 1
                ));
            }
        }
        self.validate_comm(&mut c);
        c.int_range("planner.max_iterations", self.planner.max_iterations, 1, 10_000);
        if c.0.is_empty() { Ok(()) } else { Err(ConfigError::Invalid(c.0)) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_u64_seed_round_trips_through_toml() {
        for seed in [0, 7, i64::MAX as u64, i64::MAX as u64 + 1, u64::MAX] {
            let s = Scenario { seed, ..Scenario::default() };
            let text = toml::to_string(&s).unwrap();
            assert_eq!(Scenario::from_toml(&text).unwrap().seed, seed, "{text}");
        }
        assert_eq!(Scenario::from_toml("seed = \"18446744073709551615\"\n").unwrap().seed, u64::MAX);
        let e = Scenario::from_toml("seed = -1\n").unwrap_err().to_string();
        assert!(e.contains("non-negative"), "{e}");
        let e = Scenario::from_toml("seed = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("non-negative"), "{e}");
    }

    #[test]
    fn the_default_barrier_timeout_grows_with_the_work_per_step() {
        let mut s = Scenario::default();
        let small = s.barrier_timeout();
        assert!(small >= std::time::Duration::from_secs(5));
        s.filter.particles = 1_000_000;
        s.observers = vec![Default::default(); 2];
        // A step of 3 robots x 1e6 particles took ~1.5 s in-process on 2 cores; the
        // fixed 5 s timeout failed the multi-process run at step 0.
        assert!(s.barrier_timeout() >= std::time::Duration::from_secs(30), "{:?}", s.barrier_timeout());
        s.runtime.barrier_timeout_ms = Some(1234);
        assert_eq!(s.barrier_timeout(), std::time::Duration::from_millis(1234));
    }

    #[test]
    fn defaults_validate() {
        Scenario::default().validate().unwrap();
    }

    #[test]
    fn unknown_field_is_named() {
        let e = Scenario::from_toml("[mpc]\nhorizn = 3\n").unwrap_err().to_string();
        assert!(e.contains("horizn"), "{e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let e = Scenario::from_toml("dt = \"fast\"\n").unwrap_err().to_string();
        assert!(e.contains("dt"), "{e}");
    }

    #[test]
    fn out_of_range_values_name_their_path() {
        let mut s = Scenario::default();
        s.mpc.horizon = 0;
        s.dt = f64::NAN;
        s.observers = vec![Observer::default(); MAX_ROBOTS];
        s.observers[2].start[1] = f64::INFINITY;
        let e = s.validate().unwrap_err().to_string();
        for needle in ["mpc.horizon = 0", "dt = NaN", "observers[2].start[1]", "at most"] {
            assert!(e.contains(needle), "missing {needle:?} in {e}");
        }
    }
}
