//! Shared vocabulary of the swarm simulator: the messages robots and the world
//! exchange, the scenario configuration, and the math both sides must agree on
//! (obstacle motion model, sensor model, seeded random streams, the link
//! fault model). The model only: no transport. `swarm-runtime` carries these
//! messages between threads, processes and hosts; with the `iceoryx2` feature
//! (which it enables) the messages derive iceoryx2's `ZeroCopySend`.

pub mod comm;
pub mod config;
pub mod map;
pub mod math;
pub mod messages;
pub mod motion;
pub mod rng;
pub mod sensor;
pub mod stats;
pub mod tracking;

/// A 2-D vector (m, m/s or m/s^2 depending on use).
pub type Vec2 = nalgebra::Vector2<f64>;
/// A 2x2 matrix (covariances in m^2).
pub type Mat2 = nalgebra::Matrix2<f64>;

/// CPU time this thread has used so far, us: a robot's compute cost that,
/// unlike wall time, does not grow when more processes than cores share the
/// machine. Reporting only, never used in a decision; 0 if the clock is unavailable.
pub fn thread_cpu_time_us() -> f64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID)
        .map_or(0.0, |t| t.tv_sec() as f64 * 1e6 + t.tv_nsec() as f64 / 1e3)
}
