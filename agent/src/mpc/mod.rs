//! Model predictive control with the paper's constraint set (Eq. 2-3), solved
//! by an interior-point barrier method (Boyd & Vandenberghe, section 11.3).
//!
//! Decision variables are the accelerations `u_0..u_{N-1}`; positions and
//! velocities follow from the exact double-integrator discretisation, so every
//! position `p_k` is affine in `u`. Constraints for k = 1..N:
//!
//! * collision: `D^2 - |p_k - o_k|^2 + alpha * 2 sqrt((p_k - o_k)^T C_k (p_k - o_k)) <= 0`
//!   (the paper's sigma tightening), or with the chance tightening
//!   `D + z s_k - |p_k - o_k| <= 0` ([`Margin`]);
//! * speed: `|v_k| <= v_max`, acceleration: `|u_{k-1}| <= a_max`;
//! * with a map, each step's segment `p_{k-1} p_k` at least the clearance
//!   from every wall and polygon, by half-planes (`walls`).
//!
//! Internally each constraint is normalised (`/D^2`, squared norms over the
//! squared limit) so Phase I's single slack compares like with like. The
//! Newton system uses a Gauss-Newton Hessian of the barrier (the concave
//! `-|d|^2` curvature is dropped), which keeps it positive definite, and is
//! solved stage by stage by a Riccati recursion on the double integrator, in
//! O(N). Iteration caps only: no wall clock decides anything.
//!
//! The measurements behind the tuned constants and heuristics, and the
//! earlier attempts they replaced, are in `docs/mpc-notes.md`.
//!
//! The code is laid out by concern:
//!
//! * `problem`: the instance ([`MpcProblem`], [`ObstaclePrediction`],
//!   [`Margin`]), the stage cost ([`StageCost`], [`GoalCost`]) and the rollout;
//! * `constraints`: the stage constraints ([`StageConstraint`],
//!   [`ObstacleCollision`]) and the half-planes that keep a start in one
//!   passing class;
//! * `settings`: [`BarrierSettings`] and [`SolveStatus`]; `solution`: [`MpcSolution`];
//! * `barrier`: [`BarrierSolver`] and its one-start solve ([`BarrierSolver::solve_from`]);
//! * `phases`: Phase I, Phase II and the soft fallback, centering, merit and line search;
//! * `newton`: the Newton system and its Riccati solution;
//! * `walls`: the map's half-planes and the rounds that re-take them at the plan;
//! * `robust`: the main robot's MPC ([`RobustMpc`]): passing sides
//!   ([`PassingSide`]), the encounter with the obstacle, and the multi-start
//!   over starts and passing classes ([`solve_multi_start`]).

mod barrier;
mod constraints;
mod newton;
mod phases;
mod problem;
mod robust;
mod settings;
mod solution;
#[cfg(test)]
mod testing;
mod walls;

pub use barrier::BarrierSolver;
pub use constraints::{ObstacleCollision, StageConstraint};
pub use problem::{GoalCost, Margin, MpcProblem, ObstaclePrediction, OtherObstacle, StageCost, rollout_from, shift};
pub use robust::{PassingSide, RobustMpc, solve_multi_start};
pub use settings::{BarrierSettings, SolveStatus};
pub use solution::MpcSolution;
