//! Motion models shared by the world (ground truth) and the agents (prediction).

use crate::{Mat2, Vec2};

/// Exact discretisation of a 2-D double integrator over `dt` seconds with
/// constant acceleration `u` (m/s^2). Returns the new (position, velocity).
// Inline across crates: the MPC's rollouts call it in their inner loop.
#[inline]
pub fn double_integrator(p: Vec2, v: Vec2, u: Vec2, dt: f64) -> (Vec2, Vec2) {
    (p + v * dt + u * (0.5 * dt * dt), v + u * dt)
}

/// Scales `x` down so that `|x| <= max`. Returns the result and whether it was clipped.
pub fn saturate(x: Vec2, max: f64) -> (Vec2, bool) {
    let n = x.norm();
    if n > max { (x * (max / n), true) } else { (x, false) }
}

/// The obstacle's motion model (Eq. 1): constant velocity driven by white
/// acceleration noise. The world moves the true obstacle with it (at the
/// true noise level); every robot's filter predicts, and its planners
/// forecast, with it (at the noise level the filter assumes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleModel {
    /// Standard deviation of the white acceleration noise, m/s^2.
    pub accel_std: f64,
}

impl ObstacleModel {
    /// One step of `dt` s from state `[px, py, vx, vy]` (m, m/s) under the
    /// acceleration `accel_std * noise`, `noise` two standard normal draws:
    /// the exact double-integrator step.
    pub fn propagate(&self, s: &[f64; 4], noise: [f64; 2], dt: f64) -> [f64; 4] {
        let u = Vec2::new(noise[0] * self.accel_std, noise[1] * self.accel_std);
        let (p, v) = double_integrator(Vec2::new(s[0], s[1]), Vec2::new(s[2], s[3]), u, dt);
        [p.x, p.y, v.x, v.y]
    }

    /// Forecast mean position of an obstacle in state `[px, py, vx, vy]`
    /// (m, m/s) `k` steps of `dt` s ahead, m.
    pub fn forecast_position(s: &[f64; 4], k: usize, dt: f64) -> Vec2 {
        let tau = k as f64 * dt;
        Vec2::new(s[0] + s[2] * tau, s[1] + s[3] * tau)
    }

    /// Forecast 2x2 position covariance (m^2) `k` steps of `dt` s ahead,
    /// given the 4x4 state covariance `[pp pv; vp vv]` in 2x2 blocks.
    ///
    /// This is the covariance of `p + k dt v + sum of noise` under this model:
    /// each step adds a (0.5 dt^2 for position, dt for velocity) kick, and the
    /// velocity kick at step j moves the position by dt * (k - 1 - j) more.
    pub fn forecast_cov(&self, pp: Mat2, pv: Mat2, vv: Mat2, k: usize, dt: f64) -> Mat2 {
        let tau = k as f64 * dt;
        let mean_part = pp + (pv + pv.transpose()) * tau + vv * (tau * tau);
        let mut q = 0.0;
        for j in 0..k {
            let lever = 0.5 * dt * dt + dt * dt * (k - 1 - j) as f64;
            q += lever * lever;
        }
        mean_part + Mat2::identity() * (q * self.accel_std * self.accel_std)
    }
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
        let z = Mat2::zeros();
        let c = ObstacleModel { accel_std: 0.0 }.forecast_cov(z, z, Mat2::identity(), 10, 0.1);
        assert!((c[(0, 0)] - 1.0).abs() < 1e-12);
    }
}
