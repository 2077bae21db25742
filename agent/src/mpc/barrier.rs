//! The interior-point barrier solver and its start: the offered controls
//! trimmed inside the limits.

use super::phases::{Instance, Phase};
use super::problem::{MpcProblem, StageCost};
use super::settings::BarrierSettings;
use super::solution::MpcSolution;
use swarm_common::Vec2;

/// The interior-point barrier solver shared by the main robot's robust MPC and
/// the observers' information-seeking MPC.
#[derive(Debug, Clone)]
pub struct BarrierSolver {
    /// Caps and tolerances.
    pub settings: BarrierSettings,
}

/// Blend factors towards braking tried, in order, to pull a warm start off the speed limit.
const BLEND_STEPS: [f64; 5] = [0.1, 0.2, 0.4, 0.7, 1.0];

/// Speeds a blended warm start must stay below, as a fraction of the limit.
const WARM_SPEED_FRACTION: f64 = 0.995;

/// Speed and acceleration a warm start on the limits is trimmed to, as a
/// fraction of the limit: on the limits the barrier method crawls.
pub(super) const TRIM_FRACTION: f64 = 0.99;

impl BarrierSolver {
    /// A solver with the given settings.
    pub fn new(settings: BarrierSettings) -> Self {
        BarrierSolver { settings }
    }

    /// Solves one instance from one start: `start` (e.g. the previous plan
    /// shifted by one step; braking when `None`) trimmed inside the limits,
    /// made strictly feasible by Phase I if it is not (which may use a fifth of
    /// the iteration cap), then Phase II under the rest of the cap. When Phase I
    /// fails, the controls minimise the cost with no collision shortfall larger
    /// than at the least violating point it reached, with status `Infeasible`
    /// (or `IterationLimit` when the cap stopped Phase I before it showed that).
    /// A map's half-planes are taken once, along the start. The main robot's
    /// MPC tries several starts, and further rounds of half-planes, around this:
    /// [`solve_multi_start`](super::solve_multi_start).
    pub fn solve_from(&self, prob: &MpcProblem, cost: &dyn StageCost, start: Option<&[Vec2]>) -> MpcSolution {
        let start = Self::initial_controls(prob, start);
        let walls = super::walls::planes(prob, &prob.rollout(&start).0, f64::INFINITY).planes;
        let inst = Instance::new(prob, cost).and(&walls);
        let mut iterations = 0;
        match self.feasible_point(&inst, start, &mut iterations) {
            Ok(u) => self.phase_two(&inst, u, iterations, self.settings.max_newton_iterations, Phase::Exact, None),
            Err((u, _, shown)) => self.relaxed(&inst, u, iterations, shown, &walls),
        }
    }

    /// Effective speed limit, m/s: a start above the limit is tolerated, not made infeasible.
    pub(super) fn speed_limit(prob: &MpcProblem) -> f64 {
        prob.v_max.max(prob.velocity.norm() * (1.0 + 1e-9) + 1e-9)
    }

    /// A start that strictly satisfies the speed and acceleration limits: the
    /// warm start clipped inside the acceleration limit if it keeps the speed
    /// limit, otherwise a braking sequence.
    pub(super) fn initial_controls(prob: &MpcProblem, warm: Option<&[Vec2]>) -> Vec<Vec2> {
        let n = prob.horizon();
        // A shifted optimal plan lies on the limits; start just inside them.
        let amax = prob.a_max * TRIM_FRACTION;
        let mut u: Vec<Vec2> = match warm {
            Some(w) if w.len() == n && w.iter().all(|x| x.x.is_finite() && x.y.is_finite()) => {
                w.iter().map(|&x| swarm_common::motion::saturate(x, amax).0).collect()
            }
            _ => vec![Vec2::zeros(); n],
        };
        let vl = Self::speed_limit(prob);
        let (_, vs) = prob.rollout(&u);
        // On the speed limit the barrier method crawls, but a braking start would lose the side
        // of the obstacle the plan had chosen: trim the plan just inside the limit, or, where the
        // limits do not allow that, blend it with braking just enough to clear the limit
        // (velocities are affine in u, so the blend's speeds are below the blend of the two speeds).
        if vs.iter().any(|v| v.norm() >= vl * 0.999) {
            if let Some(trimmed) = Self::trim_speed(prob, &u, vl) {
                return trimmed;
            }
            let brake = Self::braking(prob);
            for theta in BLEND_STEPS {
                let blend: Vec<Vec2> = u.iter().zip(&brake).map(|(w, b)| w * (1.0 - theta) + b * theta).collect();
                let (_, vs) = prob.rollout(&blend);
                if theta == 1.0 || vs.iter().all(|v| v.norm() < vl * WARM_SPEED_FRACTION) {
                    u = blend;
                    break;
                }
            }
        }
        u
    }

    /// Braking inside the acceleration limit: each step takes off at most
    /// half the velocity, so the speed falls geometrically and stays strictly
    /// inside the limits.
    pub(super) fn braking(prob: &MpcProblem) -> Vec<Vec2> {
        let mut v = prob.velocity;
        (0..prob.horizon())
            .map(|_| {
                let s = v.norm();
                let b =
                    if s > 0.0 { -v * ((0.9 * prob.a_max * prob.dt / s).min(0.5) / prob.dt) } else { Vec2::zeros() };
                v += b * prob.dt;
                b
            })
            .collect()
    }

    /// The plan with each step's velocity scaled back to `TRIM_FRACTION` of
    /// the speed limit where it is above that, so the lateral acceleration,
    /// and with it the side the plan passes the obstacle on, is kept; `None`
    /// when the trimmed controls cannot keep both limits. (Blending with
    /// braking instead moved starts onto the other side.)
    fn trim_speed(prob: &MpcProblem, u: &[Vec2], vl: f64) -> Option<Vec<Vec2>> {
        let target = vl * TRIM_FRACTION;
        let amax = prob.a_max * TRIM_FRACTION;
        let mut v = prob.velocity;
        let mut out = Vec::with_capacity(u.len());
        for &uj in u {
            let next = v + uj * prob.dt;
            let speed = next.norm();
            let uj = if speed > target { (next * (target / speed) - v) / prob.dt } else { uj };
            let uj = swarm_common::motion::saturate(uj, amax).0;
            v += uj * prob.dt;
            if v.norm() >= vl * WARM_SPEED_FRACTION {
                return None;
            }
            out.push(uj);
        }
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::testing::problem;
    use crate::mpc::{GoalCost, SolveStatus, solve_multi_start};
    use swarm_common::math::asin;

    #[test]
    fn one_start_that_never_meets_the_obstacle_is_solved_as_the_multi_start_solves_it() {
        // Nothing to choose between: the multi-start runs Phase II from the one start, bit for bit.
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        let goal = GoalCost { goal: Vec2::zeros() };
        let solver = BarrierSolver::new(BarrierSettings::default());
        let sol = solver.solve_from(&prob, &goal, None);
        assert_eq!(sol.status, SolveStatus::Optimal);
        assert_eq!(sol, solve_multi_start(&solver, &prob, &goal, None));
    }

    #[test]
    fn one_colliding_start_is_repaired_by_phase_one_or_falls_back_to_the_least_violation() {
        let goal = GoalCost { goal: Vec2::zeros() };
        let solver = BarrierSolver::new(BarrierSettings::default());
        // A start straight through a still obstacle 40 m ahead: Phase I moves it to one side.
        let prob = problem(1.0, Vec2::new(110.0, 0.0), Vec2::zeros(), 4.0);
        let sol = solver.solve_from(&prob, &goal, Some(&vec![Vec2::new(-10.0, 0.0); 20]));
        assert_eq!((sol.status, sol.max_violation), (SolveStatus::Optimal, 0.0));
        // The obstacle on the robot: no start can keep D, and Phase I shows it.
        let mut prob = problem(1.0, Vec2::new(150.0, 1.0), Vec2::zeros(), 1.0);
        prob.velocity = Vec2::zeros();
        let sol = solver.solve_from(&prob, &goal, None);
        assert_eq!(sol.status, SolveStatus::Infeasible);
        assert!(sol.max_violation > 0.0 && sol.iterations <= solver.settings.max_newton_iterations);
    }

    #[test]
    fn a_warm_start_on_the_speed_limit_is_trimmed_inside_it_and_keeps_its_swerve() {
        // At full speed, swerving left at the acceleration limit: every step of the plan
        // would end above the speed limit.
        let mut prob = problem(1.0, Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0), 4.0);
        prob.velocity = Vec2::new(-40.0, 0.0);
        let n = prob.horizon();
        // Each step turns the velocity at the acceleration limit, keeping the speed at the limit.
        let turn = 2.0 * asin(prob.a_max * prob.dt / (2.0 * prob.v_max));
        let (s, c) = swarm_common::math::sin_cos(turn);
        let rotation = nalgebra::Matrix2::new(c, -s, s, c);
        let mut v = prob.velocity;
        let warm: Vec<Vec2> = (0..n)
            .map(|_| {
                let next = rotation * v;
                let u = (next - v) / prob.dt;
                v = next;
                u
            })
            .collect();
        let (ps, vs) = prob.rollout(&warm);
        assert!(vs.iter().all(|v| (v.norm() - prob.v_max).abs() < 1e-9));
        let start = BarrierSolver::initial_controls(&prob, Some(&warm));
        let (ts, tvs) = prob.rollout(&start);
        for k in 0..n {
            assert!(tvs[k].norm() < prob.v_max * WARM_SPEED_FRACTION, "speed at k = {}", k + 1);
            assert!(start[k].norm() < prob.a_max, "acceleration at k = {k}");
            // The side stands: the start stays within 1 m of the plan it came from over the
            // whole 2 s horizon.
            assert!((ts[k] - ps[k]).norm() < 1.0, "k = {}: {} m off the plan", k + 1, (ts[k] - ps[k]).norm());
        }
    }
}
