//! A solve's result with its certificate.

use super::robust::PassingSide;
use super::settings::SolveStatus;
use swarm_common::Vec2;

/// A solution with its certificate.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcSolution {
    /// How the solve ended.
    pub status: SolveStatus,
    /// Accelerations u_0..u_{N-1}, m/s^2.
    pub controls: Vec<Vec2>,
    /// Positions p_1..p_N, m.
    pub positions: Vec<Vec2>,
    /// Objective value at the solution, in the stage cost's units.
    pub cost: f64,
    /// Largest constraint violation in problem units (0 when feasible); see
    /// [`MpcProblem::max_violation`](super::MpcProblem::max_violation).
    pub max_violation: f64,
    /// Newton iterations used, Phase I and II together.
    pub iterations: usize,
    /// The side of the obstacle the plan passes on.
    pub passing: PassingSide,
    /// Barrier parameter t at the end, 1 / cost units.
    pub t: f64,
    /// Dual estimates `1 / (t * -f_i)` of the normalised (dimensionless)
    /// constraints, in cost units, ordered: the stage constraints (each
    /// k = 1..N, in the order of [`MpcProblem::stage_constraints`](super::MpcProblem::stage_constraints)), speed
    /// k = 1..N, acceleration j = 0..N-1.
    pub multipliers: Vec<f64>,
    /// A point of the central path on the way (controls, m/s^2, and its t,
    /// 1 / cost units): the first centred one whose duality gap m/t was below
    /// a tenth of the cost. A nearby instance (the map's half-planes taken
    /// again at the plan) is solved on from it: from the end point, 1e-8
    /// inside the acceleration or speed limit, the barrier's Newton steps
    /// crept off the limit a few per cent a step, and a round of the map took
    /// 200 of them.
    pub central: Option<(Vec<Vec2>, f64)>,
}

#[cfg(test)]
mod tests {
    use crate::mpc::testing::problem;
    use crate::mpc::{BarrierSettings, BarrierSolver, GoalCost};
    use swarm_common::Vec2;

    #[test]
    fn a_solution_carries_one_positive_multiplier_per_constraint_and_its_own_rollout() {
        // Obstacle far away: optimal, every constraint strictly satisfied.
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        let sol =
            BarrierSolver::new(BarrierSettings::default()).solve_from(&prob, &GoalCost { goal: Vec2::zeros() }, None);
        let n = prob.horizon();
        // The collision constraint, speed and acceleration, each k = 1..N.
        assert_eq!(sol.multipliers.len(), 3 * n);
        assert!(sol.multipliers.iter().all(|&l| l > 0.0 && l.is_finite()));
        assert_eq!(sol.positions, prob.rollout(&sol.controls).0);
        assert_eq!(sol.max_violation, prob.max_violation(&sol.controls));
    }
}
