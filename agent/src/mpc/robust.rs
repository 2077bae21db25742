//! The main robot's robust MPC: passing sides, encounters with the obstacle
//! and the multi-start over them around the barrier method.

use super::barrier::BarrierSolver;
use super::constraints::{HalfPlanes, ObstacleCollision, StageConstraint};
use super::phases::{Instance, Phase};
use super::problem::{GoalCost, MpcProblem, StageCost, shift};
use super::settings::{BarrierSettings, SolveStatus};
use super::solution::MpcSolution;
use super::walls;
use serde::Serialize;
use swarm_common::Vec2;
use swarm_common::math::{atan2, sin_cos};

/// Which side of the obstacle a plan passes on, at the step where its
/// collision constraint is tightest. Plans in different classes cannot be
/// reached from each other through feasible plans (the robot would have to
/// pass through the obstacle), so the barrier method keeps a start's class and
/// [`solve_multi_start`] starts once in each class when the obstacle conflicts with the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PassingSide {
    /// The constraint is slack everywhere (tightest normalised value below
    /// `-CONFLICT`): no side is chosen.
    None,
    /// A crossing obstacle: the robot is ahead of the obstacle along the
    /// obstacle's motion.
    Front,
    /// A crossing obstacle: the robot is behind it.
    Behind,
    /// An obstacle that is (nearly) still or moves along the robot's path: the
    /// robot is to the left of its motion relative to the obstacle.
    Left,
    /// As [`Self::Left`], to the right.
    Right,
}

impl PassingSide {
    /// The code carried in `Control::passing` and written to `trajectory.csv`.
    pub fn code(self) -> u32 {
        use swarm_common::messages::passing;
        match self {
            PassingSide::None => passing::NONE,
            PassingSide::Front => passing::FRONT,
            PassingSide::Behind => passing::BEHIND,
            PassingSide::Left => passing::LEFT,
            PassingSide::Right => passing::RIGHT,
        }
    }
}

/// A plan on the other side of the obstacle than the previous plan replaces
/// it only when it is cheaper by this fraction. Switching sides whenever the
/// other was cheaper at all made the robot waver between them as the estimate
/// moved (case 2 seed 15 drove at the obstacle, the side changing at most
/// steps, and passed 4 m from it); `docs/mpc-notes.md` has the margins tried.
const SIDE_SWITCH_MARGIN: f64 = 0.1;

/// A normalised collision constraint above `-CONFLICT` (dimensionless, a
/// fraction of D^2 or D) counts as a conflict between plan and obstacle.
const CONFLICT: f64 = 0.05;

/// Where a plan meets the obstacle, in the obstacle's frame: the robot's
/// offsets `r_k = p_k - o_k` from the forecast means (m), the step k (1-based)
/// whose collision constraint is tightest, and the direction the robot would
/// move relative to the obstacle without control (unit). `None` when the
/// constraint is slack everywhere.
pub(super) struct Encounter {
    pub(super) offsets: Vec<Vec2>,
    pub(super) tightest: usize,
    pub(super) nominal: Vec2,
    /// The obstacle's forecast velocity at the tightest step, m/s.
    pub(super) v_obstacle: Vec2,
}

impl Encounter {
    pub(super) fn of(prob: &MpcProblem, ps: &[Vec2]) -> Option<Self> {
        Self::within(prob, ps, CONFLICT)
    }

    /// As [`Self::of`], for a plan whose tightest normalised constraint is
    /// above `-slack`.
    pub(super) fn within(prob: &MpcProblem, ps: &[Vec2], slack: f64) -> Option<Self> {
        if prob.obstacle.is_empty() {
            return None;
        }
        let c = ObstacleCollision::of(prob);
        let (k, worst) = (1..=ps.len())
            .map(|k| (k, c.normalised(k, ps[k - 1])))
            .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
        if k == 0 || worst < -slack {
            return None;
        }
        let o = &prob.obstacle;
        let n = o.len();
        let velocity = |k: usize| match n {
            1 => Vec2::zeros(),
            _ if k == 1 => (o[1].mean - o[0].mean) / prob.dt,
            _ => (o[k - 1].mean - o[k - 2].mean) / prob.dt,
        };
        let mean_velocity =
            if n > 1 { (o[n - 1].mean - o[0].mean) / ((n - 1) as f64 * prob.dt) } else { Vec2::zeros() };
        let rel = prob.velocity - mean_velocity;
        let nominal = if rel.norm() > 1e-9 { rel.normalize() } else { Vec2::x() };
        Some(Encounter {
            offsets: ps.iter().zip(o).map(|(p, o)| p - o.mean).collect(),
            tightest: k,
            nominal,
            v_obstacle: velocity(k),
        })
    }

    /// Unit normal to the left of the nominal relative motion.
    pub(super) fn left(&self) -> Vec2 {
        Vec2::new(-self.nominal.y, self.nominal.x)
    }

    /// The class: whether the plan goes anticlockwise around the obstacle
    /// (the angle the offsets sweep is positive; where it is zero, the side of
    /// the nominal motion the tightest step lies on).
    pub(super) fn anticlockwise(&self) -> bool {
        let swept: f64 = self.offsets.windows(2).map(|w| atan2(w[0].perp(&w[1]), w[0].dot(&w[1]))).sum();
        if swept != 0.0 { swept > 0.0 } else { self.left().dot(&self.offsets[self.tightest - 1]) < 0.0 }
    }

    /// The class named for users: front/behind when the obstacle crosses the
    /// robot's nominal path (its velocity has a component across it), else
    /// the side of the obstacle the robot passes on.
    pub(super) fn side(&self) -> PassingSide {
        let v = self.v_obstacle;
        if v.norm() > 0.1 && v.dot(&self.left()).abs() > 0.1 * v.norm() {
            if self.offsets[self.tightest - 1].dot(&v) > 0.0 { PassingSide::Front } else { PassingSide::Behind }
        } else if self.anticlockwise() {
            // Anticlockwise around it, the obstacle is on the robot's left: the robot passes on its right.
            PassingSide::Right
        } else {
            PassingSide::Left
        }
    }
}

/// Solves the robust MPC from several starts and keeps the best local optimum.
///
/// First a search from the previous plan `warm` (or from constant velocity),
/// which tries passing classes, swerves and rounds of half-planes of its own.
/// The main robot ([`BarrierSettings::passing_classes`]) among several
/// obstacles or in a map, when it has no previous plan, also searches from
/// `HEADING_STARTS`: heading towards where the cost falls (for [`GoalCost`],
/// the goal) at 0.9 `v_max`, and 45 degrees to either side. The cheapest
/// feasible plan wins (the least violating when none is); ties keep the
/// earlier. On 1000 held-out random crowds (`tools/ipopt_compare.py --crowd
/// --seed 2`) a constant-velocity start left 4 instances that IPOPT solves
/// called infeasible, and each of them was feasible from most of these
/// headings (`docs/obstacles.md`).
pub fn solve_multi_start(
    solver: &BarrierSolver,
    prob: &MpcProblem,
    cost: &dyn StageCost,
    warm: Option<&[Vec2]>,
) -> MpcSolution {
    let sol = search(solver, prob, cost, warm);
    let crowd = !prob.others.is_empty() || !prob.map.is_empty();
    // With a previous plan its classes stand, as in `search`: run from the headings also when
    // that search kept no obstacle, they lengthened the corridor's path by 0.6 m (140 seeds).
    if !solver.settings.passing_classes || !crowd || warm.is_some() {
        return feasible_when_the_start_was(solver, prob, cost, warm, sol);
    }
    let (downhill, _) = cost.gradient(1, prob.position);
    let norm = downhill.norm();
    if !(norm > 0.0 && norm.is_finite()) {
        return sol;
    }
    let ahead = -downhill / norm * (0.9 * prob.v_max);
    let mut best = sol;
    let mut iterations = best.iterations;
    for turn in HEADING_STARTS {
        let (s, c) = sin_cos(turn.to_radians());
        let heading = Vec2::new(c * ahead.x - s * ahead.y, s * ahead.x + c * ahead.y);
        let other = search(solver, prob, cost, Some(&prob.steer(heading)));
        iterations += other.iterations;
        let better = if other.max_violation == 0.0 {
            best.max_violation > 0.0 || other.cost < best.cost
        } else {
            best.max_violation > 0.0 && other.max_violation < best.max_violation
        };
        if better {
            best = other;
        }
    }
    best.iterations = iterations;
    best
}

/// `sol`, or the start the search began from (the previous plan `warm`, shifted: trimmed inside
/// the limits, or as it is, or with its last step braking) when that start keeps every
/// constraint and `sol` does not. A local method started from a feasible plan should never end
/// infeasible; a solve cut short by its iteration cap can. An observer's planner (15 Newton
/// iterations) in the corridor went from a plan that stopped short of the cross wall to ones that
/// ran through it (Phase I stopped by the cap in the corner, its point kept by the soft
/// fallback), and a few steps later the observer met the wall (seed 120 with
/// `sensor.occlusion = false`; `tests/data/plan/corridor-observer-corner.json`). Returned as
/// `IterationLimit` with the start's own rollout, cost and multipliers, its iterations those the
/// search spent. (A feasible plan costlier than the
/// start is kept: comparing costs took 5 to 13 % of an observer's plan, and
/// `a_feasible_warm_start_is_never_left_for_a_costlier_plan` holds without it.)
fn feasible_when_the_start_was(
    solver: &BarrierSolver,
    prob: &MpcProblem,
    cost: &dyn StageCost,
    warm: Option<&[Vec2]>,
    sol: MpcSolution,
) -> MpcSolution {
    let Some(warm) = warm else { return sol };
    if sol.max_violation == 0.0 {
        return sol;
    }
    let trimmed = BarrierSolver::initial_controls(prob, Some(warm));
    // The start as the search took it (trimmed inside the limits), else the plan itself: a plan
    // that brakes at the acceleration limit towards a wall runs into its clearance once trimmed.
    // The shift repeats the last control, which can carry a plan that stopped at a wall's
    // clearance into it at the new last step: then it ends braking instead.
    let braking_last = |mut u: Vec<Vec2>| {
        let n = u.len();
        let before = if n >= 2 { prob.rollout(&u).1[n - 2] } else { prob.velocity };
        if let Some(last) = u.last_mut() {
            *last = swarm_common::motion::saturate(-before / prob.dt, prob.a_max).0;
        }
        u
    };
    let untrimmed = (warm.len() == prob.horizon()).then(|| warm.to_vec());
    let candidates = [Some(trimmed), untrimmed.clone(), untrimmed.map(braking_last)];
    let Some(start) = candidates.into_iter().flatten().find(|u| prob.max_violation(u) == 0.0) else {
        return sol;
    };
    let planes = walls::planes(prob, &prob.rollout(&start).0, f64::INFINITY).planes;
    let inst = Instance::new(prob, cost).and(&planes);
    // No Newton step: the cap is the iterations already spent.
    let mut kept = solver.phase_two(&inst, start, sol.iterations, sol.iterations, Phase::Exact, None);
    kept.status = SolveStatus::IterationLimit;
    kept
}

/// The turns (degrees) from the downhill heading of [`solve_multi_start`]'s
/// extra starts.
const HEADING_STARTS: [f64; 3] = [0.0, 45.0, -45.0];

/// [`solve_multi_start`]'s search from one start, which tries several more of
/// its own and keeps the best: the main robot's MPC, and the observers'
/// planner with [`BarrierSettings::passing_classes`] off; `warm` is the
/// previous solution shifted by one step. The barrier method
/// itself ([`BarrierSolver::solve_from`]) solves one start.
///
/// The start is the warm start trimmed inside the limits. When that
/// collides, Phase I makes it feasible: with `passing_classes`, when the
/// previous plan met the obstacle but does not collide with the new
/// forecast, first in the corridor of its own passing class; then from it
/// and (when the previous plan itself collides, or Phase I failed) from
/// full swerves to either side; with [`BarrierSettings::passing_classes`]
/// and more than one obstacle or a map, also by Phase I with the cost in it
/// (`BarrierSolver::cost_aware_phase_one`) from the same start, whose way
/// out of a crowd leads where plans are cheap. With
/// [`BarrierSettings::passing_classes`], when the best optimum (or the least
/// violating point) meets the obstacle and no start ended in the other
/// passing class ([`PassingSide`]), Phase I also runs in that class's
/// corridor, then its end-of-horizon hints (`HalfPlanes`), and the cheapest optimum
/// wins. One iteration cap covers the whole solve. When no start reaches
/// feasibility, the status is `Infeasible` (or `IterationLimit` when the
/// cap stopped Phase I before it showed that) and the controls minimise the
/// cost with no collision shortfall larger than at the least violating
/// point Phase I reached, step by step.
///
/// With a map, the walls are half-planes taken at the start's rollout
/// (`walls`); once solved, up to `walls::ROUNDS - 1` more rounds take them
/// at the plan and continue Phase II from it, within the same cap; a round
/// that ends costlier is not taken, and one whose half-planes are those the
/// plan was solved with ends them (it would retrace Phase II's way to it). Each solve and round first takes only the
/// shapes within `walls::NEAR_M` of the reference, and is done again with
/// every reachable one when its plan comes within `walls::NEAR_M / 2` beyond
/// the clearance of a shape left out. When no start kept the obstacles, the
/// main robot's search ([`BarrierSettings::passing_classes`]) solves once
/// more with the half-planes taken along the least violating plan.
fn search(solver: &BarrierSolver, prob: &MpcProblem, cost: &dyn StageCost, warm: Option<&[Vec2]>) -> MpcSolution {
    if prob.map.is_empty() {
        return solve_classes(solver, prob, cost, warm, &[]);
    }
    let budget = solver.settings.max_newton_iterations;
    let start = BarrierSolver::initial_controls(prob, warm);
    let reference = prob.rollout(&start).0;
    // The shapes near the start first; all it could reach when the plan came near one left out
    // (a second solve, under a cap of its own).
    let near = walls::planes(prob, &reference, walls::NEAR_M);
    let mut sol = solve_classes(solver, prob, cost, warm, &near.planes);
    let kept_off = near.keeps_off_the_rest(prob, &sol.positions, walls::NEAR_M / 2.0);
    // The half-planes `sol` was solved with.
    let mut solved_with = near.planes;
    let mut again = 0;
    if !kept_off {
        again = sol.iterations;
        solved_with = walls::planes(prob, &reference, f64::INFINITY).planes;
        sol = solve_classes(solver, prob, cost, warm, &solved_with);
    }
    // A start that runs into a shape holds the plan on the near side of it, by the plane of its
    // face: the ways round either end are tried from starts of their own, and the cheapest
    // feasible plan goes on (each under a cap of its own).
    for start in walls::round_the_ends(prob, &reference) {
        let planes = walls::planes(prob, &prob.rollout(&start).0, f64::INFINITY).planes;
        let mut other = solve_classes(solver, prob, cost, Some(&start), &planes);
        let better = other.max_violation == 0.0 && (sol.max_violation > 0.0 || other.cost < sol.cost);
        if better {
            std::mem::swap(&mut sol, &mut other);
            solved_with = planes;
        }
        again += other.iterations;
    }
    // No start kept the obstacles under the half-planes taken along the start: those along the
    // least violating plan may leave open a way the start's closed (a start that ran along a
    // wall's face). One more solve from it, under a cap of its own (the main robot's search).
    if sol.max_violation > 0.0 && solver.settings.passing_classes {
        let planes = walls::planes(prob, &sol.positions, f64::INFINITY).planes;
        let mut other = solve_classes(solver, prob, cost, Some(&sol.controls), &planes);
        if other.max_violation < sol.max_violation {
            std::mem::swap(&mut sol, &mut other);
            solved_with = planes;
        }
        again += other.iterations;
    }
    'rounds: for _ in 1..walls::ROUNDS {
        if sol.status == SolveStatus::Infeasible || sol.iterations >= budget {
            break;
        }
        let mut round = None;
        let mut used = sol.iterations;
        for within in [walls::NEAR_M, f64::INFINITY] {
            let planes = walls::planes(prob, &sol.positions, within);
            // The half-planes the plan was solved with, and it keeps off the rest: Phase II
            // would only retrace its own way from its central point to it. Settled.
            if sol.status == SolveStatus::Optimal
                && planes.planes == solved_with
                && planes.keeps_off_the_rest(prob, &sol.positions, walls::NEAR_M / 2.0)
            {
                break 'rounds;
            }
            let inst = Instance::new(prob, cost).and(&planes.planes);
            // Strictly inside by construction; rounding could put it on a plane.
            if !solver.strictly_feasible(&inst, &sol.controls) {
                break;
            }
            // On from the last solve's central point (strictly inside the new planes too, when it
            // is at all), not from its end on the limits.
            let (from, t0) = match &sol.central {
                Some((u, t)) if solver.strictly_feasible(&inst, u) => (u.clone(), Some(*t)),
                _ => (sol.controls.clone(), None),
            };
            let next = solver.phase_two_from(&inst, from, t0, used, budget, Phase::Exact, None);
            used = next.iterations;
            if planes.keeps_off_the_rest(prob, &next.positions, walls::NEAR_M / 2.0) {
                round = Some((next, planes.planes));
                break;
            }
        }
        let Some((mut next, planes)) = round else {
            sol.iterations = used;
            break;
        };
        // Both plans keep the map; a round cut short by the cap (or a worse local optimum of
        // the collision constraints) does not replace a cheaper plan.
        if next.cost > sol.cost {
            sol.iterations = next.iterations;
            break;
        }
        let moved = next.positions.iter().zip(&sol.positions).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max);
        std::mem::swap(&mut sol, &mut next);
        solved_with = planes;
        if moved < walls::SETTLED_M {
            break;
        }
    }
    sol.iterations += again;
    sol
}

/// [`solve_multi_start`] with the map's half-planes fixed at `walls`.
fn solve_classes(
    solver: &BarrierSolver,
    prob: &MpcProblem,
    cost: &dyn StageCost,
    warm: Option<&[Vec2]>,
    walls: &[HalfPlanes],
) -> MpcSolution {
    let inst = Instance::new(prob, cost).and(walls);
    let budget = solver.settings.max_newton_iterations;
    let mut iterations = 0;
    let mut start = BarrierSolver::initial_controls(prob, warm);
    let start_feasible = solver.strictly_feasible(&inst, &start);
    // A warm start that met the obstacle has chosen a side. Trimmed inside the limits it may
    // collide; Phase I in its own class's corridor (convex) repairs it without moving it across.
    // When there is no previous plan, or it collides with the new forecast (the estimate
    // moved), the side to pass the obstacle on is open: Phase I from the start and from full
    // swerves to either side, and with `passing_classes` a start in the other class. Otherwise
    // the side stands: switching sides from step to step as the estimate wavers made paths
    // longer. When only the trim off the limits made the start collide, the swerves are tried
    // only if Phase I fails (they cost much solve time for little gain).
    // Only the obstacles reopen the side: the map's half-planes, taken along the warm start
    // itself, say nothing about a changed forecast.
    let reopen = warm.is_none_or(|w| {
        let (ps, _) = prob.rollout(w);
        w.len() != prob.horizon()
            || inst.constraints[..prob.obstacle_count()].iter().any(|c| {
                let mut values = Vec::with_capacity(ps.len());
                c.value_along(&ps, &mut values);
                values.iter().any(|&v| v >= 0.0)
            })
    });
    let classes = solver.settings.passing_classes;
    let warm_side = warm.filter(|_| classes && !reopen).and_then(|w| Encounter::of(prob, &prob.rollout(w).0));
    if !start_feasible && let Some(e) = &warm_side {
        start = repaired_in_class(solver, &inst, start, e, walls, &mut iterations);
    }
    let mut feasible = Vec::new();
    let mut least = (Vec::new(), f64::INFINITY);
    // Whether some failed Phase I converged to a positive least violation.
    let mut shown_any = false;
    if solver.strictly_feasible(&inst, &start) {
        feasible.push(start);
    } else {
        match solver.phase_one(&inst, &mut start, &mut iterations) {
            Ok(()) => feasible.push(start),
            Err((worst, shown)) => {
                least = (start, worst);
                shown_any |= shown;
            }
        }
        // With more than one obstacle or a map the cheap way out of a conflict is rarely a
        // full swerve: Phase I with the cost in it, from the same start.
        if classes && (reopen || feasible.is_empty()) && (!prob.others.is_empty() || !walls.is_empty()) {
            let mut u = BarrierSolver::initial_controls(prob, warm);
            if solver.cost_aware_phase_one(&inst, &mut u, &mut iterations) {
                feasible.push(u);
            }
        }
        if reopen || feasible.is_empty() {
            for start in swerve_starts(prob) {
                match solver.feasible_point(&inst, start, &mut iterations) {
                    Ok(u) => feasible.push(u),
                    Err((u, worst, shown)) => {
                        shown_any |= shown;
                        // Ties keep the earlier start: the warm start first.
                        if worst < least.1 {
                            least = (u, worst);
                        }
                    }
                }
            }
        }
    }
    // A start that met the obstacle may need the other passing class: keep a share for it.
    let conflict = classes && reopen && !start_feasible;
    // The side the previous plan passed on, if it met the obstacle: a plan on the other side
    // must be cheaper by SIDE_SWITCH_MARGIN to replace it.
    let kept_side = warm
        .filter(|w| classes && w.len() == prob.horizon())
        .and_then(|w| Encounter::of(prob, &prob.rollout(w).0))
        .map(|e| e.anticlockwise());
    let judged = |sol: &MpcSolution| {
        let side = Encounter::within(prob, &sol.positions, f64::INFINITY).map(|e| e.anticlockwise());
        match (kept_side, side) {
            (Some(k), Some(s)) if k != s => sol.cost * (1.0 + SIDE_SWITCH_MARGIN),
            _ => sol.cost,
        }
    };
    let mut best: Option<MpcSolution> = None;
    let mut sides: Vec<Option<bool>> = Vec::new();
    let starts = feasible.len() + usize::from(conflict);
    for (i, u) in feasible.into_iter().enumerate() {
        // One cap for the whole solve: each start's Phase II gets an equal share of what is left.
        let cap = iterations + budget.saturating_sub(iterations) / (starts - i);
        let sol = solver.phase_two(&inst, u, iterations, cap, Phase::Exact, None);
        iterations = sol.iterations;
        sides.push(Encounter::of(prob, &sol.positions).map(|e| e.anticlockwise()));
        if best.as_ref().is_none_or(|b| judged(&sol) < judged(b)) {
            best = Some(sol);
        }
    }
    // The other passing class, unless some start already ended there: a corridor mirrored from
    // the best plan (or the least violating point), then the end-of-horizon hints.
    let reference = match &best {
        Some(b) => Encounter::of(prob, &b.positions),
        None => Encounter::of(prob, &prob.rollout(&least.0).0),
    };
    if let Some(e) = reference
        && classes
        && reopen
        && iterations < budget
        && !sides.contains(&Some(!e.anticlockwise()))
    {
        let side = if e.anticlockwise() { e.left() } else { -e.left() };
        let corridor = Instance::in_corridor(prob, cost, HalfPlanes::corridor_opposite(prob, &e)).and(walls);
        let mut found = solver.feasible_point(&corridor, steering_controls(prob, side), &mut iterations);
        if found.is_err() && iterations < budget {
            let hinted = Instance::with(prob, cost, HalfPlanes::end_hints(prob, &e)).and(walls);
            found = solver.feasible_point(&hinted, steering_controls(prob, side), &mut iterations);
        }
        // The corridor knows only the passing-class obstacle: its point may run into another.
        // Phase I on the whole instance held in the corridor repairs that within the class.
        if let Ok(u) = &found
            && !prob.others.is_empty()
            && iterations < budget
            && !solver.strictly_feasible(&inst, u)
        {
            let held = Instance::with(prob, cost, [HalfPlanes::corridor_opposite(prob, &e)]).and(walls);
            found = solver.feasible_point(&held, u.clone(), &mut iterations);
        }
        match found {
            // Phase II needs a strict start: the corridor's half-planes only approximate the margin.
            Ok(u) if solver.strictly_feasible(&inst, &u) => {
                let sol = solver.phase_two(&inst, u, iterations, budget, Phase::Exact, None);
                iterations = sol.iterations;
                if best.as_ref().is_none_or(|b| judged(&sol) < judged(b)) {
                    best = Some(sol);
                }
            }
            Ok(u) | Err((u, _, _)) => {
                // Phase I held to one side says nothing about the problem itself, but its
                // point may still violate it least.
                let worst = solver.least_slack(&inst, &u);
                if worst < least.1 {
                    least = (u, worst);
                }
            }
        }
    }
    if let Some(mut best) = best {
        best.iterations = iterations;
        return best;
    }
    // No start reaches feasibility: the soft-constraint fallback from the least violating point found.
    let (u, _) = least;
    solver.relaxed(&inst, u, iterations, shown_any, walls)
}

/// `start` (the warm start trimmed inside the limits, no longer strictly
/// feasible) made feasible by Phase I in the corridor along the warm
/// start's own passing class `side` (convex, so it cannot cross to the other
/// side); `start` itself when that fails.
fn repaired_in_class(
    solver: &BarrierSolver,
    inst: &Instance,
    start: Vec<Vec2>,
    side: &Encounter,
    walls: &[HalfPlanes],
    iterations: &mut usize,
) -> Vec<Vec2> {
    let corridor = Instance::in_corridor(inst.prob, inst.cost, HalfPlanes::corridor_along(inst.prob, side)).and(walls);
    let mut u = start.clone();
    if solver.phase_one(&corridor, &mut u, iterations).is_ok() && solver.strictly_feasible(inst, &u) {
        u
    } else {
        start
    }
}

/// A start that accelerates along the unit vector `dir` at 0.9 a_max,
/// blended towards braking wherever that would break the speed limit, so
/// it strictly satisfies the speed and acceleration limits.
pub(super) fn steering_controls(prob: &MpcProblem, dir: Vec2) -> Vec<Vec2> {
    let vl = BarrierSolver::speed_limit(prob) * 0.995;
    let a = 0.9 * prob.a_max;
    let mut v = prob.velocity;
    (0..prob.horizon())
        .map(|_| {
            let s = v.norm();
            let brake = if s > 0.0 { -v * (a / s) } else { Vec2::zeros() };
            let mut uj = dir * a;
            for theta in [0.25, 0.5, 0.75, 1.0] {
                if (v + uj * prob.dt).norm() < vl {
                    break;
                }
                uj = dir * (a * (1.0 - theta)) + brake * theta;
            }
            v += uj * prob.dt;
            uj
        })
        .collect()
}

/// Alternative starts for when Phase I from the warm start fails: full
/// lateral swerves to either side of the current motion. The keep-out
/// constraint is not convex, so Phase I from the warm start can stall in
/// a local minimum on the wrong side of the obstacle (e.g. after the
/// estimate jumped across the planned path) while passing on the other
/// side is feasible.
fn swerve_starts(prob: &MpcProblem) -> [Vec<Vec2>; 2] {
    let heading = if prob.velocity.norm() > 1e-9 {
        prob.velocity.normalize()
    } else {
        let away = prob.obstacle.first().map_or(Vec2::zeros(), |o| prob.position - o.mean);
        if away.norm() > 1e-9 { away.normalize() } else { Vec2::x() }
    };
    let left = Vec2::new(-heading.y, heading.x);
    [steering_controls(prob, left), steering_controls(prob, -left)]
}

/// The main robot's robust MPC (Eq. 2-3) with its warm start.
#[derive(Debug, Clone)]
pub struct RobustMpc {
    solver: BarrierSolver,
    warm: Option<Vec<Vec2>>,
}

impl RobustMpc {
    /// A controller with the given solver settings.
    pub fn new(settings: BarrierSettings) -> Self {
        RobustMpc { solver: BarrierSolver::new(settings), warm: None }
    }

    /// The start the next [`RobustMpc::plan`] is offered (the previous plan, shifted).
    pub fn warm_start(&self) -> Option<&[Vec2]> {
        self.warm.as_deref()
    }

    /// The solver's caps and tolerances.
    pub fn settings(&self) -> BarrierSettings {
        self.solver.settings
    }

    /// Solves for the current state and forecast, warm-started from the last
    /// solution shifted by one step; remembers the result for next time.
    pub fn plan(&mut self, prob: &MpcProblem, goal: Vec2) -> MpcSolution {
        let sol = solve_multi_start(&self.solver, prob, &GoalCost { goal }, self.warm.as_deref());
        self.warm = Some(shift(&sol.controls));
        sol
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::SolveStatus;
    use crate::mpc::testing::{problem, solve_towards};
    use crate::mpc::{Margin, ObstaclePrediction};
    use swarm_common::Mat2;

    #[test]
    fn the_iteration_cap_covers_the_whole_solve_from_an_infeasible_start() {
        // A warm start that flies straight into the obstacle: Phase I from it and from both
        // swerves, then Phase II from every feasible one, all inside one cap.
        let prob = problem(1.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
        let into = vec![Vec2::zeros(); 20];
        assert!(prob.max_violation(&into) > 0.0, "the start collides");
        let goal = GoalCost { goal: Vec2::zeros() };
        for cap in [3, 12, 40, 200] {
            let settings = BarrierSettings { max_newton_iterations: cap, ..BarrierSettings::default() };
            let sol = solve_multi_start(&BarrierSolver::new(settings), &prob, &goal, Some(&into));
            assert!(sol.iterations <= cap, "cap {cap}: {} Newton iterations", sol.iterations);
            if cap == 200 {
                assert_eq!(sol.status, SolveStatus::Optimal);
            }
            if cap == 3 {
                assert_ne!(sol.status, SolveStatus::Optimal, "3 iterations cannot reach the optimum");
            }
        }
    }

    #[test]
    fn every_obstacle_is_kept_at_its_own_distance() {
        use crate::mpc::OtherObstacle;
        let mut prob = problem(1.0, Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0), 1.0);
        // A still obstacle on the straight path beyond the crossing one, 6 m from it.
        let still = (1..=prob.horizon())
            .map(|_| ObstaclePrediction { mean: Vec2::new(100.0, 1.0), cov: Mat2::identity() * 0.5 })
            .collect();
        prob.others.push(OtherObstacle { safe_distance: 6.0, forecast: still });
        for margin in [Margin::Sigma { alpha: 1.0 }, Margin::Chance { risk: 0.05 }] {
            prob.margin = margin;
            let sol = solve_towards(&prob, Vec2::zeros());
            assert_eq!(sol.status, SolveStatus::Optimal, "{margin:?}");
            assert_eq!(prob.max_violation(&sol.controls), 0.0);
            let nearest = |f: &[ObstaclePrediction]| {
                sol.positions.iter().zip(f).map(|(p, o)| (p - o.mean).norm()).fold(f64::INFINITY, f64::min)
            };
            assert!(nearest(&prob.others[0].forecast) >= 6.0, "{margin:?}");
            assert!(nearest(&prob.obstacle) >= 10.0, "{margin:?}");
        }
        // The risk is split over steps and obstacles: two obstacles tighten each one's margin.
        prob.margin = Margin::Chance { risk: 0.05 };
        let two = ObstacleCollision::of(&prob).chance_z.unwrap();
        prob.others.clear();
        let one = ObstacleCollision::of(&prob).chance_z.unwrap();
        assert!(two > one, "{two} {one}");
    }

    #[test]
    fn passing_classes_name_the_side_of_a_crossing_or_a_still_obstacle() {
        // The robot runs along y = y0 at 50 m/s; the crossing obstacle is at y = -8 when the
        // robot reaches its path (x = 75, t = 1.5 s).
        let crossing = problem(1.0, Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0), 4.0);
        let still = problem(1.0, Vec2::new(75.0, 0.0), Vec2::zeros(), 4.0);
        let side = |prob: &MpcProblem, y0: f64| {
            let ps: Vec<Vec2> = (1..=20).map(|k| Vec2::new(150.0 - 5.0 * k as f64, y0)).collect();
            Encounter::of(prob, &ps).map(|e| e.side())
        };
        assert_eq!(side(&crossing, 3.0), Some(PassingSide::Front));
        assert_eq!(side(&crossing, -19.0), Some(PassingSide::Behind));
        assert_eq!(side(&crossing, 60.0), None, "68 m clear is no conflict");
        // Moving towards -x, +y is the robot's right.
        assert_eq!(side(&still, 12.0), Some(PassingSide::Right));
        assert_eq!(side(&still, -12.0), Some(PassingSide::Left));
    }

    #[test]
    fn a_warm_start_on_the_limits_is_made_feasible_on_its_own_side() {
        // IPOPT's plan for `front-cheaper-than-behind.json`: in front of the obstacle, at the
        // acceleration and speed limits. Trimmed inside them it collides.
        let file: crate::problem::ProblemJson =
            serde_json::from_str(include_str!("../../../tests/data/front-cheaper-warm-on-limits.json")).unwrap();
        let prob = file.problem();
        let warm: Vec<Vec2> = file.warm_start.iter().flatten().map(|u| Vec2::new(u[0], u[1])).collect();
        let goal = GoalCost { goal: Vec2::new(file.goal[0], file.goal[1]) };
        let solver = BarrierSolver::new(BarrierSettings::default());
        let inst = Instance::new(&prob, &goal);
        let side = Encounter::of(&prob, &prob.rollout(&warm).0).expect("the plan meets the obstacle");
        assert_eq!(side.side(), PassingSide::Front);
        let start = BarrierSolver::initial_controls(&prob, Some(&warm));
        assert!(!solver.strictly_feasible(&inst, &start), "the trimmed start should collide");
        let class_of = |u: &[Vec2]| Encounter::within(&prob, &prob.rollout(u).0, f64::INFINITY).unwrap().side();
        // Phase I on the problem itself repairs it behind the obstacle.
        let mut alone = start.clone();
        assert!(solver.phase_one(&inst, &mut alone, &mut 0).is_ok());
        assert_eq!(class_of(&alone), PassingSide::Behind);
        let repaired = repaired_in_class(&solver, &inst, start, &side, &[], &mut 0);
        assert!(solver.strictly_feasible(&inst, &repaired));
        assert_eq!(class_of(&repaired), PassingSide::Front);
        let sol = solver.phase_two(&inst, repaired, 0, 400, Phase::Exact, None);
        assert_eq!((sol.status, sol.passing), (SolveStatus::Optimal, PassingSide::Front));
    }

    #[test]
    fn a_warm_start_on_the_blocked_side_is_rescued_by_a_swerve_to_the_other() {
        // Cruising at the speed limit towards an obstacle 35 m ahead and 6 m below the path,
        // drifting up at 4 m/s, with a warm start that swerves down (the side the robot had
        // chosen before the estimate moved). Phase I from that start stalls on the blocked side,
        // since moving the plan up first brings it closer to the obstacle; passing above is feasible.
        let mut prob = problem(1.0, Vec2::new(65.0, -6.0), Vec2::new(0.0, 4.0), 0.5);
        prob.position = Vec2::new(100.0, 0.0);
        prob.velocity = Vec2::new(-40.0, 0.0);
        let goal = GoalCost { goal: Vec2::zeros() };
        let warm: Vec<Vec2> = (0..20).map(|j| if j < 6 { Vec2::new(5.0, -35.0) } else { Vec2::zeros() }).collect();
        let solver = BarrierSolver::new(BarrierSettings::default());
        let inst = Instance::new(&prob, &goal);
        let start = BarrierSolver::initial_controls(&prob, Some(&warm));
        assert!(!solver.strictly_feasible(&inst, &start), "the warm start should be infeasible");
        let sol = solve_multi_start(&solver, &prob, &goal, Some(&warm));
        assert_eq!(sol.status, SolveStatus::Optimal, "{sol:?}");
        assert_eq!(sol.max_violation, 0.0);
        for (p, o) in sol.positions.iter().zip(&prob.obstacle) {
            assert!((p.x - o.mean.x).abs() > 10.0 || p.y > o.mean.y, "should pass above: {p:?} vs {:?}", o.mean);
        }
        // Phase I from the start alone either stalls, reaches the blocked side by braking hard
        // (then passing above must be cheaper), or finds the way above itself.
        if let Ok(u) = solver.feasible_point(&inst, start, &mut 0) {
            let alone = solver.phase_two(&inst, u, 0, 400, Phase::Exact, None);
            let below = alone
                .positions
                .iter()
                .zip(&prob.obstacle)
                .any(|(p, o)| (p.x - o.mean.x).abs() <= 10.0 && p.y < o.mean.y);
            assert!(
                !below || sol.cost < alone.cost,
                "above ({}) should be cheaper than below ({})",
                sol.cost,
                alone.cost
            );
            assert!(
                sol.cost <= alone.cost * (1.0 + 1e-9),
                "the solve ({}) should be no dearer than one start ({})",
                sol.cost,
                alone.cost
            );
        }
    }

    #[test]
    fn a_feasible_warm_start_is_never_left_for_a_costlier_plan() {
        // Crossing and still obstacles ahead of the robot, each warm-started from the cold plan of
        // the same instance with the obstacle 6 or 9 m higher or lower: a feasible plan, often on
        // the other side from the cold answer. The solve may keep it or find better; never worse.
        let goal = GoalCost { goal: Vec2::zeros() };
        let solver = BarrierSolver::new(BarrierSettings::default());
        let cost_of = |prob: &MpcProblem, u: &[Vec2]| -> f64 {
            prob.rollout(u).0.iter().enumerate().map(|(k, &p)| goal.value(k + 1, p)).sum()
        };
        let (mut tried, mut other_side, mut worse) = (0, 0, Vec::new());
        for x in [80.0, 90.0, 100.0, 110.0, 120.0] {
            for y in [-8.0, -3.0, 0.0, 3.0, 8.0] {
                for vy in [-6.0, 0.0, 6.0] {
                    let prob = problem(1.0, Vec2::new(x, y), Vec2::new(0.0, vy), 2.0);
                    let cold = solve_multi_start(&solver, &prob, &goal, None);
                    for dy in [-9.0, -6.0, 6.0, 9.0] {
                        let moved = problem(1.0, Vec2::new(x, y + dy), Vec2::new(0.0, vy), 2.0);
                        let warm = solve_multi_start(&solver, &moved, &goal, None).controls;
                        if prob.max_violation(&warm) > 0.0 {
                            continue;
                        }
                        tried += 1;
                        let sol = solve_multi_start(&solver, &prob, &goal, Some(&warm));
                        let warm_side =
                            Encounter::of(&prob, &prob.rollout(&warm).0).map_or(PassingSide::None, |e| e.side());
                        other_side += usize::from(warm_side != cold.passing);
                        let offered = cost_of(&prob, &warm);
                        if sol.cost > offered * (1.0 + 1e-9) {
                            worse.push(format!("({x}, {y}) vy {vy} dy {dy}: {} > offered {offered}", sol.cost));
                        }
                    }
                }
            }
        }
        assert!(tried >= 60 && other_side >= 20, "tried {tried}, other side {other_side}");
        assert!(worse.is_empty(), "{} of {tried} costlier than the warm start:\n{}", worse.len(), worse.join("\n"));
    }

    #[test]
    fn a_capped_solve_from_a_plan_that_keeps_the_map_keeps_it_too() {
        // The corridor's corner (`tests/data/plan/corridor-observer-corner.json` in closed loop):
        // a robot running along the side wall towards the cross wall, its goal beyond it. Each instance is
        // solved cold with the full cap, the robot moved one step along that plan, and the next
        // instance solved from the shifted plan with the observers' cap of 15 Newton iterations:
        // when that plan keeps the map, so must the solve (without the check against the start,
        // 5 of these 7 ran through a wall).
        use swarm_common::map::{Geometry, Shape};
        let shapes = vec![
            Shape::wall(Vec2::new(-10.0, 30.0), Vec2::new(160.0, 30.0), 0.5).unwrap(),
            Shape::wall(Vec2::new(75.0, 6.0), Vec2::new(75.0, 30.0), 0.5).unwrap(),
        ];
        let map = std::sync::Arc::new(Geometry { shapes, clearance: 1.0 });
        let goal = GoalCost { goal: Vec2::new(0.0, 28.0) };
        let full = BarrierSolver::new(BarrierSettings { passing_classes: false, ..BarrierSettings::default() });
        let capped = BarrierSolver::new(BarrierSettings {
            max_newton_iterations: 15,
            gap_tolerance: 1e-4,
            mu: 10.0,
            passing_classes: false,
        });
        let (mut tried, mut failures) = (0, Vec::new());
        for x in [82.0, 86.0, 90.0, 95.0] {
            for (y, speed) in [(27.0, 20.0), (28.2, 27.0), (28.5, 34.0), (28.7, 38.0)] {
                let prob = MpcProblem {
                    position: Vec2::new(x, y),
                    velocity: Vec2::new(-speed, 0.0),
                    obstacle: problem(1.0, Vec2::new(0.0, -500.0), Vec2::zeros(), 1.0).obstacle,
                    map: map.clone(),
                    ..problem(1.0, Vec2::zeros(), Vec2::zeros(), 1.0)
                };
                let first = solve_multi_start(&full, &prob, &goal, None);
                if first.max_violation > 0.0 {
                    continue;
                }
                let (p, v) =
                    swarm_common::motion::double_integrator(prob.position, prob.velocity, first.controls[0], prob.dt);
                let next = MpcProblem { position: p, velocity: v, ..prob.clone() };
                let warm = shift(&first.controls);
                // The shifted plan, ending at rest where one step's braking allows: where even that
                // leaves the clearance, no plan of the next instance may keep the map.
                let mut kept = warm.clone();
                let before = next.rollout(&kept).1[kept.len() - 2];
                kept[warm.len() - 1] = swarm_common::motion::saturate(-before / next.dt, next.a_max).0;
                if next.max_violation(&kept) > 0.0 {
                    continue;
                }
                tried += 1;
                let sol = solve_multi_start(&capped, &next, &goal, Some(&warm));
                if sol.max_violation > 0.0 {
                    failures.push(format!("({x}, {y}) at {speed} m/s: violation {}", sol.max_violation));
                }
            }
        }
        assert!(tried >= 6, "tried {tried}");
        assert!(failures.is_empty(), "{} of {tried}:\n{}", failures.len(), failures.join("\n"));
    }

    #[test]
    fn infeasible_warm_start_is_repaired_by_phase_one() {
        let prob = problem(1.0, Vec2::new(110.0, 0.0), Vec2::zeros(), 4.0);
        // Warm start that drives straight through the obstacle.
        let warm = vec![Vec2::new(-10.0, 0.0); 20];
        let sol = solve_multi_start(
            &BarrierSolver::new(BarrierSettings::default()),
            &prob,
            &GoalCost { goal: Vec2::zeros() },
            Some(&warm),
        );
        assert_ne!(sol.status, SolveStatus::Infeasible);
        assert_eq!(sol.max_violation, 0.0);
    }

    #[test]
    fn iteration_cap_is_honoured() {
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        let settings = BarrierSettings { max_newton_iterations: 3, ..Default::default() };
        let sol = solve_multi_start(&BarrierSolver::new(settings), &prob, &GoalCost { goal: Vec2::zeros() }, None);
        assert!(sol.iterations <= 3);
        assert_eq!(sol.status, SolveStatus::IterationLimit);
    }
}
