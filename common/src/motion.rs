//! Motion models shared by the world (ground truth) and the agents (prediction).

use crate::Vec2;

/// Exact discretisation of a 2-D double integrator over `dt` seconds with
/// constant acceleration `u` (m/s^2). Returns the new (position, velocity).
pub fn double_integrator(p: Vec2, v: Vec2, u: Vec2, dt: f64) -> (Vec2, Vec2) {
    (p + v * dt + u * (0.5 * dt * dt), v + u * dt)
}

/// Scales `x` down so that `|x| <= max`. Returns the result and whether it was clipped.
pub fn saturate(x: Vec2, max: f64) -> (Vec2, bool) {
    let n = x.norm();
    if n > max { (x * (max / n), true) } else { (x, false) }
}

/// Propagates a constant-velocity obstacle's 2x2 position covariance `k`
/// steps ahead, given the 4x4 state covariance `[pp pv; vp vv]` (blocks of 2x2)
/// and white acceleration noise of standard deviation `accel_std` (m/s^2).
///
/// This is the covariance of `p + k dt v + sum of noise` under the same model
/// the particle filter predicts with.
pub fn propagate_position_cov(
    pp: crate::Mat2,
    pv: crate::Mat2,
    vv: crate::Mat2,
    k: usize,
    dt: f64,
    accel_std: f64,
) -> crate::Mat2 {
    let tau = k as f64 * dt;
    let mean_part = pp + (pv + pv.transpose()) * tau + vv * (tau * tau);
    // Sum over j < k of the position noise each step contributes, carried forward:
    // each step adds a (0.5 dt^2 for position, dt for velocity) kick; the
    // velocity kick at step j moves the position by dt * (k - 1 - j) more.
    let mut q = 0.0;
    for j in 0..k {
        let lever = 0.5 * dt * dt + dt * dt * (k - 1 - j) as f64;
        q += lever * lever;
    }
    mean_part + crate::Mat2::identity() * (q * accel_std * accel_std)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn double_integrator_matches_closed_form() {
        let (p, v) = double_integrator(Vec2::new(1.0, 2.0), Vec2::new(3.0, -1.0), Vec2::new(2.0, 4.0), 0.5);
        assert!((p - Vec2::new(1.0 + 1.5 + 0.25, 2.0 - 0.5 + 0.5)).norm() < 1e-12);
        assert!((v - Vec2::new(4.0, 1.0)).norm() < 1e-12);
    }

    #[test]
    fn repeated_steps_equal_one_long_step_without_input_change() {
        let (mut p, mut v) = (Vec2::zeros(), Vec2::new(1.0, 0.0));
        let u = Vec2::new(0.0, 2.0);
        for _ in 0..10 {
            (p, v) = double_integrator(p, v, u, 0.1);
        }
        let (p1, v1) = double_integrator(Vec2::zeros(), Vec2::new(1.0, 0.0), u, 1.0);
        assert!((p - p1).norm() < 1e-12 && (v - v1).norm() < 1e-12);
    }

    #[test]
    fn saturate_clips_only_when_needed() {
        let (x, c) = saturate(Vec2::new(3.0, 4.0), 10.0);
        assert!(!c && x == Vec2::new(3.0, 4.0));
        let (x, c) = saturate(Vec2::new(30.0, 40.0), 10.0);
        assert!(c && (x.norm() - 10.0).abs() < 1e-12);
    }

    #[test]
    fn propagated_covariance_grows_with_velocity_uncertainty() {
        let z = crate::Mat2::zeros();
        let c = propagate_position_cov(z, z, crate::Mat2::identity(), 10, 0.1, 0.0);
        assert!((c[(0, 0)] - 1.0).abs() < 1e-12);
    }
}
