//! Seeded random streams.
//!
//! Every consumer of randomness draws from its own ChaCha8 stream derived from
//! the scenario seed, a purpose and a robot id, so enabling one source of
//! randomness never shifts another's draws.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;

/// What a random stream is used for. Each purpose gets disjoint streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// Sensor noise of one robot's measurements (world side).
    SensorNoise = 1,
    /// Process noise of the obstacle's motion (world side).
    ObstacleMotion = 2,
    /// One robot's particle filter (agent side).
    Filter = 3,
    /// Faults injected on one directed communication link.
    LinkFaults = 4,
    /// One robot's planner (candidate sampling).
    Planner = 5,
    /// The `random` layout of generated observers (`[swarm]`).
    SwarmLayout = 6,
    /// Whether one robot's sensor detects one obstacle in view (world side, `sensor.detection_probability`).
    Detection = 7,
    /// The false readings of one robot's sensor (world side, `sensor.clutter_rate`).
    Clutter = 8,
    /// One track of one robot's tracker (agent side, unlabelled readings).
    Tracks = 9,
}

/// Returns the generator for `purpose` of entity `id` (robot id, or link index).
pub fn stream(seed: u64, purpose: Purpose, id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // 64-bit stream id: purpose in the high bits, entity in the low bits.
    rng.set_stream(((purpose as u64) << 48) | (id & 0xFFFF_FFFF_FFFF));
    rng
}

/// The entity of robot `robot`'s stream about obstacle `obstacle` (its readings
/// of it, its filter of it): the robot's own id for obstacle 0, so one-obstacle
/// runs keep their streams and adding an obstacle never shifts another's draws.
pub fn per_obstacle(robot: u64, obstacle: u64) -> u64 {
    robot | (obstacle << 16)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, Purpose::Filter, 1).random();
        let b: u64 = stream(7, Purpose::Filter, 1).random();
        let c: u64 = stream(7, Purpose::Filter, 2).random();
        let d: u64 = stream(7, Purpose::SensorNoise, 1).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }
}
