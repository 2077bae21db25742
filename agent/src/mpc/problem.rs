//! The MPC instance: the robot's state and limits, the obstacle forecast, the
//! stage cost and the double-integrator rollout.

use super::constraints::{ObstacleCollision, StageConstraint};
use std::sync::Arc;
use swarm_common::map::Geometry;
use swarm_common::{Mat2, Vec2};

/// Predicted obstacle position distribution at one horizon step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstaclePrediction {
    /// Mean position, m.
    pub mean: Vec2,
    /// Position covariance, m^2.
    pub cov: Mat2,
}

/// How the collision constraint is tightened by the obstacle forecast's
/// uncertainty (the scenario's `mpc.tightening`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Margin {
    /// The paper's (Eq. 3): `D^2 - |d|^2 + 2 alpha sqrt(d^T C_k d) <= 0`,
    /// alpha standard deviations of the linearised constraint.
    Sigma {
        /// Robustness factor alpha, dimensionless.
        alpha: f64,
    },
    /// A chance constraint: `D + z s_k - |d| <= 0`, with `s_k` the forecast's
    /// standard deviation along the line from the obstacle to the plan and
    /// `z = Phi^-1(1 - risk / N)`. Each step's collision probability is then
    /// at most `risk / N` (a half-space bound), so the horizon's is at most
    /// `risk` (Boole); `docs/chance-constraint.md` derives it.
    Chance {
        /// Accepted collision probability over the horizon, in (0, 0.5].
        risk: f64,
    },
}

impl Margin {
    /// The margin a scenario's `[mpc]` section asks for.
    pub fn of(mpc: &swarm_common::config::Mpc) -> Self {
        match mpc.tightening {
            swarm_common::config::Tightening::Sigma => Margin::Sigma { alpha: mpc.alpha },
            swarm_common::config::Tightening::Chance => Margin::Chance { risk: mpc.risk },
        }
    }
}

/// One MPC instance: the robot's state, its limits and the obstacle forecast.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcProblem {
    /// Time step, s.
    pub dt: f64,
    /// Safety distance D, m.
    pub safe_distance: f64,
    /// How the collision constraint is tightened by the forecast's uncertainty.
    pub margin: Margin,
    /// Speed limit, m/s.
    pub v_max: f64,
    /// Acceleration limit, m/s^2.
    pub a_max: f64,
    /// Current position, m.
    pub position: Vec2,
    /// Current velocity, m/s.
    pub velocity: Vec2,
    /// Horizon N, steps.
    pub horizon: usize,
    /// Obstacle forecast for k = 1..N (N entries), or none when no obstacle is
    /// known. With several obstacles, the one the passing-class search works on.
    pub obstacle: Vec<ObstaclePrediction>,
    /// Every further obstacle, each with its forecast (k = 1..N) and its own D:
    /// a collision constraint each, keeping the passing side its start gives it.
    pub others: Vec<OtherObstacle>,
    /// The static map and the clearance kept from it (empty: an open plane).
    /// Exact, so not tightened; the solver keeps the plan in half-planes of
    /// it (`walls`).
    pub map: Arc<Geometry>,
}

/// An obstacle of [`MpcProblem::others`].
#[derive(Debug, Clone, PartialEq)]
pub struct OtherObstacle {
    /// Safety distance D from it, m.
    pub safe_distance: f64,
    /// Forecast for k = 1..N.
    pub forecast: Vec<ObstaclePrediction>,
}

impl MpcProblem {
    /// Horizon N, steps.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Controls that steer the velocity towards `target` (m/s) at up to
    /// 0.9 `a_max`, one per horizon step: a start for a plan that heads somewhere.
    pub fn steer(&self, target: Vec2) -> Vec<Vec2> {
        let mut v = self.velocity;
        (0..self.horizon())
            .map(|_| {
                let u = swarm_common::motion::saturate((target - v) / self.dt, 0.9 * self.a_max).0;
                v += u * self.dt;
                u
            })
            .collect()
    }

    /// Positions and velocities for k = 1..N under controls `u` (index k-1).
    pub fn rollout(&self, u: &[Vec2]) -> (Vec<Vec2>, Vec<Vec2>) {
        rollout_from(self.position, self.velocity, u, self.dt)
    }

    /// The per-step constraints on the planned positions: the collision
    /// constraint with each obstacle, `obstacle`'s first.
    pub fn stage_constraints(&self) -> Vec<Box<dyn StageConstraint + '_>> {
        let mut cs: Vec<Box<dyn StageConstraint + '_>> = Vec::new();
        if !self.obstacle.is_empty() {
            cs.push(Box::new(ObstacleCollision::of(self)));
        }
        cs.extend((0..self.others.len()).map(|i| Box::new(ObstacleCollision::of_other(self, i)) as Box<_>));
        cs
    }

    /// Obstacles in the instance (`obstacle` and `others`).
    pub fn obstacle_count(&self) -> usize {
        usize::from(!self.obstacle.is_empty()) + self.others.len()
    }

    /// Largest violation of any constraint in problem units (each stage
    /// constraint in its own, m^2 for the collision constraint; m for the
    /// map's clearance; m/s for speed, m/s^2 for acceleration); 0 when feasible.
    pub fn max_violation(&self, u: &[Vec2]) -> f64 {
        let (ps, vs) = self.rollout(u);
        let mut worst: f64 = 0.0;
        // The largest value is the same whichever order the values come in.
        let mut values = Vec::with_capacity(ps.len());
        for c in &self.stage_constraints() {
            values.clear();
            c.value_along(&ps, &mut values);
            worst = values.iter().fold(worst, |w, &v| w.max(v));
        }
        for k in 1..=u.len() {
            worst = worst.max(vs[k - 1].norm() - self.v_max);
            worst = worst.max(u[k - 1].norm() - self.a_max);
        }
        worst.max(self.map_violation(&ps))
    }

    /// How far the planned positions `ps` (p_1..p_N, m) come inside the
    /// map's clearance, m: the largest shortfall over the steps' segments, 0
    /// when none has one (and with no map).
    pub fn map_violation(&self, ps: &[Vec2]) -> f64 {
        let mut worst: f64 = 0.0;
        if self.map.is_empty() {
            return worst;
        }
        for k in 1..=ps.len() {
            // The step's segment: a plan may not pass a wall between two steps. The first
            // starts where the robot is, which the plan cannot move: it is held to the
            // clearance or to where the robot already is, whichever is less.
            let from = if k == 1 { self.position } else { ps[k - 2] };
            let clearance = self.map.clearance;
            let need = if k == 1 { clearance.min(self.map.distance_below(from, clearance)) } else { clearance };
            // A distance of at least `need` adds no violation: the shapes that far off are not
            // looked at (with no clearance to keep, every distance is needed).
            let d = if need > 0.0 {
                self.map.segment_distance_below(from, ps[k - 1], need)
            } else {
                self.map.segment_distance(from, ps[k - 1])
            };
            // Meeting the map is a violation even with no clearance to keep.
            worst = worst.max(if d <= 0.0 { (need - d).max(f64::MIN_POSITIVE) } else { need - d });
        }
        worst
    }
}

/// A stage cost `sum_k phi_k(p_k)` of planned positions.
pub trait StageCost {
    /// `phi_k(p)` at horizon step k (1-based), in the cost's own units
    /// (m^2 for [`GoalCost`], nats for the observers' information cost).
    fn value(&self, k: usize, p: Vec2) -> f64;
    /// Gradient of `phi_k` (cost units per m) and a positive semidefinite
    /// Hessian approximation (cost units per m^2).
    fn gradient(&self, k: usize, p: Vec2) -> (Vec2, Mat2);
}

/// The main robot's cost (Eq. 2): squared distance to the goal, m^2.
#[derive(Debug, Clone, Copy)]
pub struct GoalCost {
    /// Goal position, m.
    pub goal: Vec2,
}

impl StageCost for GoalCost {
    fn value(&self, _k: usize, p: Vec2) -> f64 {
        (p - self.goal).norm_squared()
    }
    fn gradient(&self, _k: usize, p: Vec2) -> (Vec2, Mat2) {
        ((p - self.goal) * 2.0, Mat2::identity() * 2.0)
    }
}

/// Positions and velocities for k = 1..N from position `p` (m) and velocity
/// `v` (m/s) under controls `u` (m/s^2, index k-1), time step `dt` (s). From
/// zero it is the linear part of the dynamics: a step direction's effect.
pub fn rollout_from(p: Vec2, v: Vec2, u: &[Vec2], dt: f64) -> (Vec<Vec2>, Vec<Vec2>) {
    let (mut ps, mut vs) = (Vec::with_capacity(u.len()), Vec::with_capacity(u.len()));
    rollout_into(p, v, u, dt, &mut ps, &mut vs);
    (ps, vs)
}

/// [`rollout_from`] into `ps` and `vs` (cleared first).
pub(super) fn rollout_into(mut p: Vec2, mut v: Vec2, u: &[Vec2], dt: f64, ps: &mut Vec<Vec2>, vs: &mut Vec<Vec2>) {
    ps.clear();
    vs.clear();
    for &uj in u {
        (p, v) = swarm_common::motion::double_integrator(p, v, uj, dt);
        ps.push(p);
        vs.push(v);
    }
}

/// Objective `sum_k phi_k(p_k)`, in the stage cost's units.
pub(super) fn objective(cost: &dyn StageCost, ps: &[Vec2]) -> f64 {
    ps.iter().enumerate().map(|(i, &p)| cost.value(i + 1, p)).sum()
}

/// The previous plan advanced by one step, the last control repeated.
pub fn shift(u: &[Vec2]) -> Vec<Vec2> {
    let mut w: Vec<Vec2> = u.iter().skip(1).cloned().collect();
    if let Some(&last) = u.last() {
        w.push(last);
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::testing::problem;

    #[test]
    fn the_rollout_is_affine_in_the_controls_and_from_zero_its_linear_part() {
        let prob = problem(1.0, Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0), 4.0);
        let u: Vec<Vec2> = (0..prob.horizon()).map(|j| Vec2::new(3.0 - j as f64, 0.5 * j as f64)).collect();
        let (ps, vs) = prob.rollout(&u);
        let (p0, v0) = prob.rollout(&vec![Vec2::zeros(); u.len()]);
        let (dp, dv) = rollout_from(Vec2::zeros(), Vec2::zeros(), &u, prob.dt);
        for k in 0..u.len() {
            assert!((ps[k] - (p0[k] + dp[k])).norm() < 1e-9 && (vs[k] - (v0[k] + dv[k])).norm() < 1e-9, "k = {k}");
        }
    }

    #[test]
    fn shift_advances_the_plan_one_step_and_repeats_the_last_control() {
        let u = [Vec2::new(1.0, 0.0), Vec2::new(2.0, 0.0), Vec2::new(3.0, 1.0)];
        assert_eq!(shift(&u), vec![u[1], u[2], u[2]]);
        assert!(shift(&[]).is_empty());
    }

    #[test]
    fn max_violation_is_zero_when_feasible_and_the_worst_excess_otherwise() {
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        assert_eq!(prob.max_violation(&vec![Vec2::zeros(); prob.horizon()]), 0.0);
        // Accelerating along the motion at 45 m/s^2: 5 over the limit, and the speed soon above it.
        let fast = vec![Vec2::new(-45.0, 0.0); prob.horizon()];
        let (_, vs) = prob.rollout(&fast);
        let over = vs.iter().map(|v| v.norm() - prob.v_max).fold(5.0, f64::max);
        assert_eq!(prob.max_violation(&fast), over);
    }
}
