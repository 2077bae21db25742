//! Test helpers shared by the MPC modules' unit tests.

use super::phases::{Instance, Phase};
use super::{
    BarrierSettings, BarrierSolver, GoalCost, Margin, MpcProblem, MpcSolution, ObstaclePrediction, solve_multi_start,
};
use swarm_common::{Mat2, Vec2};

/// The paper's geometry with a given obstacle forecast.
pub(super) fn problem(alpha: f64, obstacle_at: Vec2, obstacle_v: Vec2, cov: f64) -> MpcProblem {
    let n = 20;
    let dt = 0.1;
    MpcProblem {
        horizon: n,
        dt,
        safe_distance: 10.0,
        margin: Margin::Sigma { alpha },
        v_max: 40.0,
        a_max: 40.0,
        position: Vec2::new(150.0, 0.0),
        velocity: Vec2::new(-30.0, 0.0),
        obstacle: (1..=n)
            .map(|k| ObstaclePrediction {
                mean: obstacle_at + obstacle_v * (k as f64 * dt),
                cov: Mat2::identity() * (cov + 0.5 * k as f64),
            })
            .collect(),
        others: Vec::new(),
        map: Default::default(),
    }
}

/// The main robot's plan towards `goal` from a cold start, with the default settings.
pub(super) fn solve_towards(prob: &MpcProblem, goal: Vec2) -> MpcSolution {
    solve_multi_start(&BarrierSolver::new(BarrierSettings::default()), prob, &GoalCost { goal }, None)
}

/// The stationarity residual of `sol`'s Lagrangian (goal cost towards `goal`)
/// in the controls, relative to the objective's gradient, dimensionless.
pub(super) fn kkt_residual(prob: &MpcProblem, sol: &MpcSolution, goal: Vec2) -> f64 {
    // Stationarity of the Lagrangian in u: grad f0 + sum lambda_i grad f_i
    // (normalised constraints), relative to |grad f0|.
    let solver = BarrierSolver::new(BarrierSettings::default());
    let cost = GoalCost { goal };
    let (g_obj, g_bar) = solver.gradient_split(&Instance::new(prob, &cost), Phase::Exact, &sol.controls, 0.0);
    // g_bar = sum grad f_i / (-f_i) = t * sum lambda_i grad f_i.
    let r = &g_obj + &g_bar / sol.t;
    r.norm() / g_obj.norm().max(1.0)
}
