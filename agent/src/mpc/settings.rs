//! The barrier solver's caps and tolerances, and how a solve ended.

use serde::Serialize;
use swarm_common::config::Mpc;

/// Solver caps and tolerances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BarrierSettings {
    /// Cap on Newton iterations for the whole solve, every start's Phase I and
    /// Phase II together: each Phase I attempt may use a fifth of it (rounded
    /// up), each feasible start's Phase II an equal share of what is left, one
    /// more share kept for the other passing class when the side is open and
    /// the start collided.
    pub max_newton_iterations: usize,
    /// Stop when the duality-gap bound m / t is below this fraction of
    /// `max(1, |objective|)` (relative, so it suits m^2 costs and nats alike).
    pub gap_tolerance: f64,
    /// Factor t grows by per outer round, dimensionless.
    pub mu: f64,
    /// Whether [`solve_multi_start`](super::solve_multi_start) solves a
    /// conflict with the obstacle once in each passing class
    /// ([`PassingSide`](super::PassingSide)), the cheaper kept (the previous
    /// plan's side unless the other is `SIDE_SWITCH_MARGIN` cheaper), and
    /// repairs a trimmed warm start on its own side: the main robot's MPC. The
    /// observers' planner ranks its own starts and leaves it off. The barrier
    /// method's one-start solve ([`BarrierSolver::solve_from`](super::BarrierSolver::solve_from))
    /// does not read it.
    pub passing_classes: bool,
}

impl Default for BarrierSettings {
    fn default() -> Self {
        // The caps a scenario's `[mpc]` section defaults to: one definition, in swarm-common.
        BarrierSettings {
            max_newton_iterations: Mpc::MAX_NEWTON_ITERATIONS.default,
            gap_tolerance: Mpc::GAP_TOLERANCE.default,
            mu: 10.0,
            passing_classes: true,
        }
    }
}

/// How a solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveStatus {
    /// Converged: duality-gap bound below tolerance, strictly feasible.
    Optimal,
    /// The Newton iteration cap was reached. Feasible when the solution's
    /// `max_violation` is 0; otherwise the cap stopped Phase I before it
    /// showed whether any plan keeps the constraints, and the controls are the
    /// soft-constraint fallback's (as for `Infeasible`).
    IterationLimit,
    /// No strictly feasible point was found. The returned controls minimise
    /// the cost with the collision constraints relaxed to the least violation
    /// Phase I reached (soft-constraint fallback).
    Infeasible,
}

impl SolveStatus {
    /// Message code ([`swarm_common::messages::status`]).
    pub fn code(self) -> u32 {
        use swarm_common::messages::status;
        match self {
            SolveStatus::Optimal => status::OPTIMAL,
            SolveStatus::IterationLimit => status::ITERATION_LIMIT,
            SolveStatus::Infeasible => status::INFEASIBLE,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_common::messages::status;

    #[test]
    fn the_default_caps_are_the_scenarios() {
        let (ours, scenario) = (BarrierSettings::default(), Mpc::default());
        assert_eq!(ours.max_newton_iterations, scenario.max_newton_iterations);
        assert_eq!(ours.gap_tolerance.to_bits(), scenario.gap_tolerance.to_bits());
        assert_eq!((ours.max_newton_iterations, ours.gap_tolerance), (400, 1e-6));
    }

    #[test]
    fn each_status_has_its_own_message_code() {
        let codes = [SolveStatus::Optimal, SolveStatus::IterationLimit, SolveStatus::Infeasible].map(SolveStatus::code);
        assert_eq!(codes, [status::OPTIMAL, status::ITERATION_LIMIT, status::INFEASIBLE]);
        assert!(codes[0] != codes[1] && codes[1] != codes[2] && codes[0] != codes[2], "{codes:?}");
    }
}
