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
pub mod simd;
pub mod stats;
pub mod tracking;

/// A 2-D vector (m, m/s or m/s^2 depending on use).
pub type Vec2 = nalgebra::Vector2<f64>;
/// A 2x2 matrix (covariances in m^2).
pub type Mat2 = nalgebra::Matrix2<f64>;

/// A multiply-rotate hash of `bytes`, 8-byte little-endian words at a time
/// (the rest byte by byte): a fingerprint of a file's contents, not a
/// cryptographic one. It is here, and not beside its use in the `swarm`
/// program, because this crate builds at full optimisation: hashing the 45 MB
/// executable for a run's provenance took about 0.1 s at the program's
/// opt-level 1, most of a short run's start.
pub fn content_hash(bytes: &[u8]) -> u64 {
    let mut h: u64 = bytes.len() as u64;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        let x = u64::from_le_bytes(w.try_into().unwrap_or([0; 8]));
        h = (h.rotate_left(23) ^ x).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
    for &b in words.remainder() {
        h = (h.rotate_left(23) ^ u64::from(b)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
    h
}

/// CPU time this thread has used so far, us: a robot's compute cost that,
/// unlike wall time, does not grow when more processes than cores share the
/// machine. Reporting only, never used in a decision; 0 if the clock is unavailable.
pub fn thread_cpu_time_us() -> f64 {
    nix::time::clock_gettime(nix::time::ClockId::CLOCK_THREAD_CPUTIME_ID)
        .map_or(0.0, |t| t.tv_sec() as f64 * 1e6 + t.tv_nsec() as f64 / 1e3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_content_hash_is_the_one_runs_were_fingerprinted_with() {
        // Values of the same function before it moved here (a resumed sweep compares them).
        let data: Vec<u8> = (0..1003u32).map(|i| ((i * 37 + 11) % 251) as u8).collect();
        assert_eq!(content_hash(&data), 0x8b3f_ce1c_47b7_4098);
        assert_eq!(content_hash(b""), 0);
        assert_eq!(content_hash(b"swarm"), 0xaf1f_5a5d_ca45_4b5c);
        let mut changed = data.clone();
        changed[500] ^= 1;
        assert_ne!(content_hash(&changed), content_hash(&data));
    }
}
