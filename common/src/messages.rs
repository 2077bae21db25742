//! Message values exchanged between the world and the robots.
//!
//! Fixed-size `#[repr(C)]` `Copy` types, so the same values travel through
//! shared memory between processes and through plain queues in one process.
//! Every message carries the step it belongs to and its sender.

use crate::Vec2;
#[cfg(feature = "iceoryx2")]
use iceoryx2::prelude::ZeroCopySend;

/// Most robots (main plus observers) a scenario may have. No message is
/// sized by it: the transport's capacities follow each run's robot count.
pub const MAX_ROBOTS: usize = 128;
/// Most moving obstacles a scenario may have (ids 0..MAX_OBSTACLES).
pub const MAX_OBSTACLES: usize = 32;
/// Longest MPC horizon a plan message can carry, steps.
pub const MAX_HORIZON: usize = 64;

/// Robot id of the main robot; observers are 1, 2, ...
pub const MAIN_ROBOT: u32 = 0;

/// The obstacle id an unlabelled reading carries (`sensor.labelled = false`): it names none.
pub const UNLABELLED: u32 = u32::MAX;

/// One sensor reading of one obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct Measurement {
    /// Step at which the measurement was taken.
    pub step: u64,
    /// Robot that took it.
    pub sender: u32,
    /// Sensor model code ([`crate::sensor::SensorKind::code`]).
    pub kind: u32,
    /// Where the sensor was when measuring, m.
    pub sensor_position: [f64; 2],
    /// Measured value: obstacle position `[x, y]` (m), or `[range, 0]` (m).
    pub value: [f64; 2],
    /// The obstacle it is a reading of (labelled readings), 0..; [`UNLABELLED`] when it names none.
    pub obstacle: u32,
    /// Padding (keeps the layout explicit).
    pub reserved: u32,
}

impl Measurement {
    /// Sensor position as a vector, m.
    pub fn sensor(&self) -> Vec2 {
        Vec2::new(self.sensor_position[0], self.sensor_position[1])
    }
}

/// One obstacle's reading inside [`Readings`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct Sighting {
    /// The obstacle seen, 0.. ([`UNLABELLED`] when the reading names none)
    pub obstacle: u32,
    /// Padding (keeps the layout explicit).
    pub reserved: u32,
    /// Measured value: obstacle position `[x, y]` (m), or `[range, 0]` (m).
    pub value: [f64; 2],
}

/// Every reading one robot took at one step: what it broadcasts to its
/// peers, as one message (a link drops or delays them together).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct Readings {
    /// Step at which the readings were taken.
    pub step: u64,
    /// Robot that took them.
    pub sender: u32,
    /// Sensor model code ([`crate::sensor::SensorKind::code`]).
    pub kind: u32,
    /// Where the sensor was when measuring, m.
    pub sensor_position: [f64; 2],
    /// Number of valid entries in `sightings` (an untrusted peer's may be
    /// anything: [`Readings::measurements`] reads at most `MAX_OBSTACLES`).
    pub count: u32,
    /// Padding (keeps the layout explicit).
    pub reserved: u32,
    /// The readings, one per obstacle seen, by obstacle id.
    pub sightings: [Sighting; MAX_OBSTACLES],
}

impl Default for Readings {
    fn default() -> Self {
        Readings {
            step: 0,
            sender: 0,
            kind: 0,
            sensor_position: [0.0; 2],
            count: 0,
            reserved: 0,
            sightings: [Sighting::default(); MAX_OBSTACLES],
        }
    }
}

impl Readings {
    /// The readings of `measurements` (one sender's, one step's; at most
    /// [`MAX_OBSTACLES`] are kept), taken by `sender` at `step` from `sensor_position`.
    pub fn of(step: u64, sender: u32, kind: u32, sensor_position: [f64; 2], measurements: &[Measurement]) -> Self {
        let mut r = Readings { step, sender, kind, sensor_position, ..Readings::default() };
        for (dst, m) in r.sightings.iter_mut().zip(measurements) {
            *dst = Sighting { obstacle: m.obstacle, reserved: 0, value: m.value };
        }
        r.count = measurements.len().min(MAX_OBSTACLES) as u32;
        r
    }

    /// The valid sightings.
    pub fn sightings(&self) -> &[Sighting] {
        &self.sightings[..(self.count as usize).min(MAX_OBSTACLES)]
    }

    /// Each sighting as a [`Measurement`].
    pub fn measurements(&self) -> impl Iterator<Item = Measurement> + '_ {
        self.sightings().iter().map(|s| Measurement {
            step: self.step,
            sender: self.sender,
            kind: self.kind,
            sensor_position: self.sensor_position,
            value: s.value,
            obstacle: s.obstacle,
            reserved: 0,
        })
    }

    /// Sensor position as a vector, m.
    pub fn sensor(&self) -> Vec2 {
        Vec2::new(self.sensor_position[0], self.sensor_position[1])
    }
}

/// Header of the step's broadcast set, which the world forwards to every
/// robot over iceoryx2 as one slice of [`Readings`], ordered by sender.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct MeasurementSet {
    /// The step the measurements belong to.
    pub step: u64,
}

/// What the world tells one robot at the start of a step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct StepInput {
    /// Current step.
    pub step: u64,
    /// Recipient robot.
    pub robot: u32,
    /// Padding (keeps the layout explicit).
    pub reserved: u32,
    /// The robot's true position, m.
    pub position: [f64; 2],
    /// The robot's true velocity, m/s.
    pub velocity: [f64; 2],
    /// The robot's own readings of this step (one per obstacle it sees).
    pub readings: Readings,
}

/// What the world sends a robot: the input of a step, or the end of the episode.
// A fixed-size value in shared memory: the variants cannot point elsewhere (no boxing).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub enum RobotInput {
    /// Sense, fuse and plan this step.
    Step(StepInput),
    /// The episode is over at `step`: stop.
    EndOfEpisode {
        /// The step the episode ended at.
        step: u64,
    },
    /// Robot `robot` was dropped from the swarm at `step`: expect nothing more
    /// from it, from this step's measurement on. Consumed by the transport.
    PeerLost {
        /// The step it was lost at.
        step: u64,
        /// The lost robot.
        robot: u32,
    },
}

/// Solver outcome codes carried in [`Control::status`].
pub mod status {
    /// Converged to the requested tolerance.
    pub const OPTIMAL: u32 = 0;
    /// Feasible, but the iteration cap was reached first.
    pub const ITERATION_LIMIT: u32 = 1;
    /// No feasible point found: soft-constraint fallback (least violation).
    pub const INFEASIBLE: u32 = 2;
}

/// The side of the obstacle the main robot's plan passes on, carried in
/// [`Control::passing`] (the agent's `PassingSide`).
pub mod passing {
    /// No conflict: the collision constraint is slack (and every observer).
    pub const NONE: u32 = 0;
    /// Ahead of a crossing obstacle.
    pub const FRONT: u32 = 1;
    /// Behind a crossing obstacle.
    pub const BEHIND: u32 = 2;
    /// Left of the robot's motion relative to a still or along-path obstacle.
    pub const LEFT: u32 = 3;
    /// Right of it.
    pub const RIGHT: u32 = 4;

    /// The name written to `trajectory.csv` for a code.
    pub fn name(code: u32) -> &'static str {
        match code {
            FRONT => "front",
            BEHIND => "behind",
            LEFT => "left",
            RIGHT => "right",
            _ => "none",
        }
    }
}

pub use crate::comm::LinkCounters;

/// A robot's decision for one step, with the estimate it was based on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct Control {
    /// Step the control applies to.
    pub step: u64,
    /// Robot that sends it.
    pub robot: u32,
    /// Solver status ([`status`]).
    pub status: u32,
    /// Commanded acceleration, m/s^2.
    pub accel: [f64; 2],
    /// Obstacle 0's estimate `[px, py, vx, vy]` (m, m/s) after this step's update.
    pub estimate_mean: [f64; 4],
    /// Obstacle 0's position covariance `[cxx, cxy, cyy]`, m^2.
    pub estimate_cov: [f64; 3],
    /// Number of valid entries in `estimates`: the scenario's obstacles
    /// beyond the first (0 with one obstacle).
    pub more: u32,
    /// 1 while the robot knows nothing of obstacle 0 (its fields above are then zeros), else 0.
    pub first_unknown: u32,
    /// Obstacles 1.. estimates (obstacle 0's are the fields above).
    pub estimates: [ObstacleEstimate; MAX_OBSTACLES - 1],
    /// Newton/gradient iterations the planner used.
    pub iterations: u32,
    /// Measurements fused this step (own and peers').
    pub fused: u32,
    /// The side the plan passes the obstacle on ([`passing`]; main robot only).
    pub passing: u32,
    /// Planner time, CPU microseconds of the robot's thread (reporting only, never used in decisions).
    pub solve_us: f64,
    /// Filter time of the step (predict, fuse, resample), CPU microseconds (reporting only).
    pub filter_us: f64,
}

/// A robot's estimate of one obstacle, as reported in [`Control`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct ObstacleEstimate {
    /// `[px, py, vx, vy]`, m and m/s (zeros while unseen).
    pub mean: [f64; 4],
    /// Position covariance `[cxx, cxy, cyy]`, m^2.
    pub cov: [f64; 3],
    /// 1 once the robot has seen the obstacle (it has an estimate), else 0.
    /// A tracking robot (unlabelled readings) sends its confirmed tracks in
    /// these slots, with 1 + the track's id here.
    pub seen: u32,
    /// Padding (keeps the layout explicit).
    pub reserved: u32,
}

/// A robot's planned positions over the horizon, for logging and for peers.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "iceoryx2", derive(ZeroCopySend))]
#[repr(C)]
pub struct Plan {
    /// Step the plan was made at.
    pub step: u64,
    /// Robot that made it.
    pub robot: u32,
    /// Number of valid entries in `positions`.
    pub len: u32,
    /// Where the robot was when it planned, m (the sender's end of the link
    /// for distance-limited links).
    pub origin: [f64; 2],
    /// Planned positions for steps `step+1 ..= step+len`, m.
    pub positions: [[f64; 2]; MAX_HORIZON],
}

impl Default for Plan {
    fn default() -> Self {
        Plan { step: 0, robot: 0, len: 0, origin: [0.0; 2], positions: [[0.0; 2]; MAX_HORIZON] }
    }
}

/// Step value of the start-up handshake a robot sends on the control service. Over iceoryx2
/// a hello carries the robot's process id in [`Control::iterations`], so the world notices at
/// once when that process ends.
pub const HELLO_STEP: u64 = u64::MAX;
