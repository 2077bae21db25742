//! The barrier method's phases: Phase I (feasibility), Phase II and the soft
//! fallback, each a sequence of centerings (damped Newton iterations on the
//! barrier merit with a backtracking line search).

use super::barrier::BarrierSolver;
use super::constraints::{HalfPlanes, StageConstraint};
use super::newton::solve_newton;
use super::problem::{MpcProblem, StageCost, objective, rollout_from, rollout_into};
use super::robust::{Encounter, PassingSide};
use super::settings::SolveStatus;
use super::solution::MpcSolution;
use nalgebra::DVector;
use swarm_common::math::ln_positive;
use swarm_common::{Mat2, Vec2};

/// Which problem the Newton iterations centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Phase<'a> {
    /// Phase I: minimise the slack `s` subject to the stage constraints'
    /// shortfalls `<= w_k s`.
    Feasibility,
    /// Phase I with the cost in it: minimise `s + w * cost` (`w` in 1/cost
    /// units) subject to the shortfalls `<= w_k s`, so that the way to
    /// feasibility leads towards cheap plans ([`BarrierSolver::cost_aware_phase_one`]).
    CostAware(f64),
    /// Phase II of a feasible solve: minimise the stage cost subject to the
    /// problem's own stage constraints `g_k <= 0`.
    Exact,
    /// The soft fallback: minimise the stage cost subject to the shortfalls
    /// `<= relax[i]`, indexed like [`Constraints::stage`].
    Relaxed(&'a [f64]),
}

impl Phase<'_> {
    /// Whether the phase has Phase I's slack `s` among its variables.
    pub(super) fn has_slack(self) -> bool {
        matches!(self, Phase::Feasibility | Phase::CostAware(_))
    }

    /// The weight of the stage cost in the phase's objective (none in plain Phase I).
    pub(super) fn cost_weight(self) -> Option<f64> {
        match self {
            Phase::Feasibility => None,
            Phase::CostAware(w) => Some(w),
            Phase::Exact | Phase::Relaxed(_) => Some(1.0),
        }
    }

    /// Stage constraint `c` as the phase measures it at every step along `ps`
    /// (k = 1..=ps.len()), dimensionless, appended to `out`: as a shortfall,
    /// which grows monotonically with the violation, in Phase I and the fallback.
    fn values_along(self, c: &dyn StageConstraint, ps: &[Vec2], out: &mut Vec<f64>) {
        match self {
            Phase::Feasibility | Phase::CostAware(_) | Phase::Relaxed(_) => c.shortfall_along(ps, out),
            Phase::Exact => c.normalised_along(ps, out),
        }
    }

    /// [`Self::values_along`], appended to `values`, and its gradients with
    /// respect to the robot position, 1/m, with the PSD part of its Hessian used
    /// in the Gauss-Newton barrier Hessian, 1/m^2, appended to `gradients`.
    fn value_gradients_along(
        self,
        c: &dyn StageConstraint,
        ps: &[Vec2],
        values: &mut Vec<f64>,
        gradients: &mut Vec<(Vec2, Mat2)>,
    ) {
        match self {
            Phase::Feasibility | Phase::CostAware(_) | Phase::Relaxed(_) => {
                c.shortfall_with_gradient_along(ps, values, gradients)
            }
            Phase::Exact => c.normalised_with_gradient_along(ps, values, gradients),
        }
    }

    /// How far stage-constraint value `i` (indexed like [`Constraints::stage`],
    /// horizon `n`) is shifted: the weighted slack `w_k s` in Phase I,
    /// `relax[i]` in the fallback, 0 otherwise.
    fn shift(self, s: f64, i: usize, n: usize, soft: usize) -> f64 {
        match self {
            Phase::Feasibility | Phase::CostAware(_) if i / n >= soft => 0.0,
            Phase::Feasibility | Phase::CostAware(_) => s * slack_weight(i % n + 1, n),
            Phase::Exact => 0.0,
            Phase::Relaxed(relax) => relax[i],
        }
    }
}

/// Normalised constraint values at a point.
pub(super) struct Constraints {
    /// The stage constraints as the phase measures them, minus the phase's
    /// shift: constraint by constraint (in the order of
    /// [`MpcProblem::stage_constraints`]), each for k = 1..N.
    pub(super) stage: Vec<f64>,
    /// Speed, k = 1..N.
    pub(super) spd: Vec<f64>,
    /// Acceleration, j = 0..N-1.
    pub(super) acc: Vec<f64>,
}

impl Constraints {
    fn all_strict(&self) -> bool {
        self.stage.iter().chain(&self.spd).chain(&self.acc).all(|&f| f < 0.0)
    }
    fn count(&self) -> usize {
        self.stage.len() + self.spd.len() + self.acc.len()
    }
}

/// What a Newton step's system and its step bound both need at one point:
/// the rollout, the constraint values and the stage constraints' gradients.
pub(super) struct Linearisation {
    /// Positions p_1..p_N, m.
    pub(super) ps: Vec<Vec2>,
    /// Velocities v_1..v_N, m/s.
    pub(super) vs: Vec<Vec2>,
    /// Constraint values as the phase measures them.
    pub(super) c: Constraints,
    /// Gradient and Hessian part ([`Phase::value_gradients_along`]) of each stage
    /// constraint, indexed like [`Constraints::stage`].
    pub(super) stage_grad: Vec<(Vec2, Mat2)>,
}

/// Buffers the line search reuses from trial to trial.
#[derive(Default)]
struct Scratch {
    /// Positions and velocities of the point the merit was last evaluated at.
    ps: Vec<Vec2>,
    vs: Vec<Vec2>,
    /// The trial controls.
    trial: Vec<Vec2>,
    /// The stage constraints' values at the point.
    stage: Vec<f64>,
}

/// One solve's data: the problem, the stage cost to minimise and the
/// problem's stage constraints.
pub(super) struct Instance<'a> {
    pub(super) prob: &'a MpcProblem,
    pub(super) cost: &'a dyn StageCost,
    pub(super) constraints: Vec<Box<dyn StageConstraint + 'a>>,
    /// How many of the stage constraints, from the first, Phase I's slack
    /// relaxes; the rest it holds ([`Self::holding`]). All, unless held.
    pub(super) soft: usize,
}

impl<'a> Instance<'a> {
    pub(super) fn new(prob: &'a MpcProblem, cost: &'a dyn StageCost) -> Self {
        Instance { prob, cost, constraints: prob.stage_constraints(), soft: usize::MAX }
    }

    /// The instance with `extra` added to its stage constraints.
    pub(super) fn with(
        prob: &'a MpcProblem,
        cost: &'a dyn StageCost,
        extra: impl IntoIterator<Item = HalfPlanes>,
    ) -> Self {
        let mut inst = Self::new(prob, cost);
        inst.constraints.extend(extra.into_iter().map(|h| Box::new(h) as Box<dyn StageConstraint>));
        inst
    }

    /// The instance whose only stage constraint is a corridor.
    pub(super) fn in_corridor(prob: &'a MpcProblem, cost: &'a dyn StageCost, corridor: HalfPlanes) -> Self {
        Instance { prob, cost, constraints: vec![Box::new(corridor)], soft: usize::MAX }
    }

    /// The instance whose only stage constraints are the map's half-planes `walls`.
    pub(super) fn in_map(prob: &'a MpcProblem, cost: &'a dyn StageCost, walls: &[HalfPlanes]) -> Self {
        Instance { prob, cost, constraints: Vec::new(), soft: usize::MAX }.and(walls)
    }

    /// The instance with its last `hard` stage constraints held by Phase I:
    /// it takes no slack on them, so a start strictly inside them stays so.
    pub(super) fn holding(mut self, hard: usize) -> Self {
        self.soft = self.constraints.len().saturating_sub(hard);
        self
    }

    /// Phase I's slack weight of stage constraint `j` at step k (1-based) of
    /// `n`: [`slack_weight`], or 0 for a held one.
    pub(super) fn slack_weight(&self, j: usize, k: usize, n: usize) -> f64 {
        if j < self.soft { slack_weight(k, n) } else { 0.0 }
    }

    /// The instance with the map's half-planes `walls` added (`walls::planes`).
    pub(super) fn and(mut self, walls: &[HalfPlanes]) -> Self {
        self.constraints.extend(walls.iter().map(|w| Box::new(w.clone()) as Box<dyn StageConstraint>));
        self
    }
}

/// [`MpcSolution::central`]'s duality gap m/t, relative to the cost: a tenth
/// (chosen on `tools/ipopt_compare.py --crowd --seed 1` from 0.3, 0.1, 0.03
/// and 0.01; docs/obstacles.md).
pub(super) const CENTRAL_GAP: f64 = 0.1;

/// Upper bound on a Newton step's length fraction, to stay strictly inside.
const STEP_FRACTION: f64 = 0.99;

/// The barrier starts at t >= t_final / T0_RANGE: rounds below that only
/// trace the central path far from the solution, which the warm start
/// already is not.
const T0_RANGE: f64 = 1e12;

/// One Phase I attempt (from the warm start or a swerve) may use
/// 1/PHASE_ONE_SHARE of the iteration cap.
const PHASE_ONE_SHARE: usize = 5;

/// Weight of the cost against the largest shortfall in
/// [`BarrierSolver::cost_aware_phase_one`], in units of the start's cost.
/// Chosen on the 300 instances of `tools/ipopt_compare.py --crowd` (seed 1)
/// from 1 and 10 (10: 47 worse than IPOPT, 1: 53); docs/obstacles.md.
const COST_AWARE_WEIGHT: f64 = 10.0;

/// Newton decrement (lambda^2 / 2, dimensionless) at which the last centering stops.
const NEWTON_EPS: f64 = 1e-6;

/// Newton decrement (lambda^2 / 2) at which an intermediate centering stops:
/// intermediate points only need to be near the central path (Boyd &
/// Vandenberghe 11.3.3); the duality-gap certificate comes from the last,
/// tight centering.
const NEWTON_EPS_INTERMEDIATE: f64 = 1.0;

/// Weight `w_k = (k / n)^5` (dimensionless) of Phase I's slack at step k
/// (1-based) of `n`. Phase I minimises the largest shortfall over `w_k`, so
/// when no plan keeps the whole horizon clear, the near steps, which the robot
/// is about to commit to and which the forecast knows best, keep the margin
/// first; a far step's violation is re-planned many times before it happens.
pub(super) fn slack_weight(k: usize, n: usize) -> f64 {
    (k as f64 / n as f64).powi(5)
}

impl BarrierSolver {
    /// The stage constraints' values at the positions `ps` as `phase` measures
    /// them, minus its shift (slack `s`), in the order of [`Constraints::stage`],
    /// into `out` (cleared first).
    fn stage_values(inst: &Instance, phase: Phase, s: f64, ps: &[Vec2], out: &mut Vec<f64>) {
        out.clear();
        let n = ps.len();
        for c in &inst.constraints {
            let from = out.len();
            phase.values_along(c.as_ref(), ps, out);
            for (i, v) in out.iter_mut().enumerate().skip(from) {
                *v -= phase.shift(s, i, n, inst.soft);
            }
        }
    }

    /// The speed and acceleration constraints' values at `(u, vs)`, in the
    /// order of [`Constraints`].
    fn limit_values<'x>(
        prob: &MpcProblem,
        u: &'x [Vec2],
        vs: &'x [Vec2],
    ) -> (impl Iterator<Item = f64> + 'x, impl Iterator<Item = f64> + 'x) {
        let vl2 = Self::speed_limit(prob).powi(2);
        let al2 = prob.a_max.powi(2);
        let spd = vs.iter().map(move |v| (v.norm_squared() - vl2) / vl2);
        let acc = u.iter().map(move |a| (a.norm_squared() - al2) / al2);
        (spd, acc)
    }

    fn constraints(&self, inst: &Instance, phase: Phase, s: f64, u: &[Vec2], ps: &[Vec2], vs: &[Vec2]) -> Constraints {
        let mut stage = Vec::with_capacity(inst.constraints.len() * ps.len());
        Self::stage_values(inst, phase, s, ps, &mut stage);
        let (spd, acc) = Self::limit_values(inst.prob, u, vs);
        Constraints { stage, spd: spd.collect(), acc: acc.collect() }
    }

    /// The rollout, constraints and stage gradients of `phase` at `(u, s)`.
    fn linearise(&self, inst: &Instance, phase: Phase, u: &[Vec2], s: f64) -> Linearisation {
        let (ps, vs) = inst.prob.rollout(u);
        let n = ps.len();
        let count = inst.constraints.len() * n;
        let (mut stage, mut stage_grad) = (Vec::with_capacity(count), Vec::with_capacity(count));
        for con in &inst.constraints {
            let from = stage.len();
            phase.value_gradients_along(con.as_ref(), &ps, &mut stage, &mut stage_grad);
            for (i, v) in stage.iter_mut().enumerate().skip(from) {
                *v -= phase.shift(s, i, n, inst.soft);
            }
        }
        let (spd, acc) = Self::limit_values(inst.prob, u, &vs);
        let c = Constraints { stage, spd: spd.collect(), acc: acc.collect() };
        Linearisation { ps, vs, c, stage_grad }
    }

    /// Whether `u` strictly satisfies every constraint.
    pub(super) fn strictly_feasible(&self, inst: &Instance, u: &[Vec2]) -> bool {
        let (ps, vs) = inst.prob.rollout(u);
        self.constraints(inst, Phase::Exact, 0.0, u, &ps, &vs).all_strict()
    }

    /// Barrier merit `t * objective - sum log(-f)`, or `None` outside the domain.
    /// `scratch` holds the rollout, so the line search allocates nothing.
    fn merit(&self, inst: &Instance, phase: Phase, u: &[Vec2], s: f64, t: f64, scratch: &mut Scratch) -> Option<f64> {
        let prob = inst.prob;
        let Scratch { ps, vs, stage, .. } = scratch;
        rollout_into(prob.position, prob.velocity, u, prob.dt, ps, vs);
        Self::stage_values(inst, phase, s, ps, stage);
        let (spd, acc) = Self::limit_values(prob, u, vs);
        // sum ln(-f) as the logs of products of four (a quarter of the logs, which dominated the
        // merit); four factors within 1e+-60 cannot leave the range of f64, others go alone.
        let (mut sum, mut product, mut factors) = (0.0, 1.0, 0);
        for f in stage.iter().copied().chain(spd).chain(acc) {
            // Written to catch NaN too.
            if f.is_nan() || f >= 0.0 {
                return None;
            }
            if !(1e-60..=1e60).contains(&-f) {
                sum += ln_positive(-f);
                continue;
            }
            product *= -f;
            factors += 1;
            if factors == 4 {
                sum += ln_positive(product);
                (product, factors) = (1.0, 0);
            }
        }
        sum += ln_positive(product);
        let obj = match phase {
            Phase::Feasibility => s,
            Phase::CostAware(w) => s + w * objective(inst.cost, ps),
            Phase::Exact | Phase::Relaxed(_) => objective(inst.cost, ps),
        };
        Some(t * obj - sum)
    }

    /// A strictly feasible point from `u` (Phase I over the whole horizon when
    /// `u` is not one), or the least violation Phase I reached.
    pub(super) fn feasible_point(
        &self,
        inst: &Instance,
        mut u: Vec<Vec2>,
        iterations: &mut usize,
    ) -> Result<Vec<Vec2>, (Vec<Vec2>, f64, bool)> {
        if self.strictly_feasible(inst, &u) {
            return Ok(u);
        }
        match self.phase_one(inst, &mut u, iterations) {
            Ok(()) => Ok(u),
            Err((worst, shown)) => Err((u, worst, shown)),
        }
    }

    /// The least Phase I slack at `u`: the largest stage shortfall over its
    /// step's weight, dimensionless; negative when every stage constraint holds.
    pub(super) fn least_slack(&self, inst: &Instance, u: &[Vec2]) -> f64 {
        let n = inst.prob.horizon();
        let (ps, vs) = inst.prob.rollout(u);
        let stage = self.constraints(inst, Phase::Feasibility, 0.0, u, &ps, &vs).stage;
        // A held constraint takes no slack: not counted (Phase I keeps it strictly).
        let soft = inst.soft.saturating_mul(n).min(stage.len());
        stage[..soft].iter().enumerate().map(|(i, &f)| f / slack_weight(i % n + 1, n)).fold(f64::NEG_INFINITY, f64::max)
    }

    /// Phase I: minimises the largest normalised violation of the
    /// collision constraints until one point satisfies them all. `Err` carries
    /// the least violation reached, and whether it is known to be the least
    /// (false: the iteration cap or a failed Newton step stopped it first).
    pub(super) fn phase_one(&self, inst: &Instance, u: &mut [Vec2], iterations: &mut usize) -> Result<(), (f64, bool)> {
        let n = inst.prob.horizon();
        // The least s with every shortfall psi_k / D <= w_k s.
        let worst_at = |u: &[Vec2]| self.least_slack(inst, u);
        let mut s = worst_at(u) + 0.1;
        // Constraint count: the stage constraints, speed and acceleration at each step.
        let m = ((inst.constraints.len() + 2) * n) as f64;
        let mut t = 1.0;
        // Each attempt gets a share of the budget, so the swerve starts can
        // still be tried when this one proves infeasible; none goes past the solve's cap.
        let budget = self.settings.max_newton_iterations;
        let cap = (*iterations + budget.div_ceil(PHASE_ONE_SHARE)).min(budget);
        // Whether a centred round has shown this start's least violation to be positive: on the
        // central path the least slack is at least s - m/t >= worst - m/t, so worst > m/t means
        // infeasible (as far as a local method can tell), not merely unfinished when the cap
        // stopped it.
        let mut shown = false;
        loop {
            let done = self.center(inst, Phase::Feasibility, u, &mut s, t, NEWTON_EPS, iterations, cap, true);
            let worst = worst_at(u);
            if worst < 0.0 {
                return Ok(());
            }
            shown |= done && worst > m / t;
            // The least violation is known to 0.1 % of D^2: enough to call it infeasible.
            if !done || m / t < 1e-3 || *iterations >= cap {
                return Err((worst, shown));
            }
            t *= self.settings.mu;
        }
    }

    /// Phase I with the cost in it, from `u`: the centres of `s + w J(u)`
    /// (`w = COST_AWARE_WEIGHT / J(u0)`) for growing t from the constraint
    /// count m, where the barrier weighs about one unit of the objective,
    /// until a point satisfies every stage constraint. Plain Phase I minimises
    /// the largest shortfall alone and may reach feasibility anywhere (a full
    /// swerve, the far side of a crowd); with the cost in it, the way out of
    /// the obstacles leads where plans are cheap, as an infeasible-start
    /// interior-point method's (IPOPT's) does. Centred at the end of the path
    /// with a shortfall left, the cost's weight is cut tenfold. Under a share
    /// of the cap as [`Self::phase_one`]; whether a feasible point was reached.
    pub(super) fn cost_aware_phase_one(&self, inst: &Instance, u: &mut [Vec2], iterations: &mut usize) -> bool {
        let n = inst.prob.horizon();
        let m = ((inst.constraints.len() + 2) * n) as f64;
        let scale = objective(inst.cost, &inst.prob.rollout(u).0).abs().max(1.0);
        let mut w = COST_AWARE_WEIGHT / scale;
        let mut s = self.least_slack(inst, u) + 0.1;
        let budget = self.settings.max_newton_iterations;
        let cap = (*iterations + budget.div_ceil(PHASE_ONE_SHARE)).min(budget);
        let mut t = m;
        loop {
            let done = self.center(inst, Phase::CostAware(w), u, &mut s, t, NEWTON_EPS, iterations, cap, true);
            if self.least_slack(inst, u) < 0.0 {
                return true;
            }
            if !done || *iterations >= cap {
                return false;
            }
            if m / t < 1e-3 {
                w *= 0.1;
                if w * scale < 1e-6 {
                    return false;
                }
            } else {
                t *= self.settings.mu;
            }
        }
    }

    /// [`Self::phase_one`] again and again (each a share of the solve's cap)
    /// until it succeeds, stalls or `iterations` reaches `cap`.
    fn phase_one_until(&self, inst: &Instance, u: &mut [Vec2], iterations: &mut usize, cap: usize) {
        while *iterations < cap {
            let before = *iterations;
            if self.phase_one(inst, u, iterations).is_ok() || *iterations == before {
                break;
            }
        }
    }

    /// Phase II, the barrier method proper, from a strictly feasible `u`.
    /// `iterations` counts the Newton iterations already used; Phase II stops
    /// when the count reaches `cap`. `fallback`: the status to report instead
    /// of the converged one (the relaxed problem of an infeasible instance).
    pub(super) fn phase_two(
        &self,
        inst: &Instance,
        u: Vec<Vec2>,
        iterations: usize,
        cap: usize,
        phase: Phase,
        fallback: Option<SolveStatus>,
    ) -> MpcSolution {
        self.phase_two_from(inst, u, None, iterations, cap, phase, fallback)
    }

    /// [`Self::phase_two`] from the barrier parameter `t0` (`None`: Boyd's
    /// heuristic, [`Self::initial_t`]): for a point of a nearby instance's
    /// central path at that t ([`MpcSolution::central`]).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn phase_two_from(
        &self,
        inst: &Instance,
        mut u: Vec<Vec2>,
        t0: Option<f64>,
        mut iterations: usize,
        cap: usize,
        phase: Phase,
        fallback: Option<SolveStatus>,
    ) -> MpcSolution {
        let (prob, cost) = (inst.prob, inst.cost);
        let (ps, vs) = prob.rollout(&u);
        let c = self.constraints(inst, phase, 0.0, &u, &ps, &vs);
        let m = c.count() as f64;
        let mut t = match t0 {
            Some(t) if t.is_finite() && t > 0.0 => t,
            _ => self.initial_t(inst, &u, phase, m),
        };
        let mut s = 0.0;
        let mut converged = false;
        let mut central = None;
        let mut scale = objective(cost, &prob.rollout(&u).0).abs().max(1.0);
        while iterations < cap {
            let last_round = m / t < self.settings.gap_tolerance * scale;
            let eps = if last_round { NEWTON_EPS } else { NEWTON_EPS_INTERMEDIATE };
            let centred = self.center(inst, phase, &mut u, &mut s, t, eps, &mut iterations, cap, false);
            scale = objective(cost, &prob.rollout(&u).0).abs().max(1.0);
            if centred && central.is_none() && m / t < CENTRAL_GAP * scale {
                central = Some((u.clone(), t));
            }
            if centred && m / t < self.settings.gap_tolerance * scale {
                converged = true;
                break;
            }
            if !centred || !(t * self.settings.mu).is_finite() {
                // No Newton step possible (or t would overflow): stop with what we have.
                break;
            }
            t *= self.settings.mu;
        }
        let status = if let Some(status) = fallback {
            status
        } else if converged {
            SolveStatus::Optimal
        } else {
            SolveStatus::IterationLimit
        };
        let (ps, vs) = prob.rollout(&u);
        let c = self.constraints(inst, phase, 0.0, &u, &ps, &vs);
        let multipliers = c.stage.iter().chain(&c.spd).chain(&c.acc).map(|&f| 1.0 / (t * -f)).collect();
        MpcSolution {
            status,
            cost: objective(cost, &ps),
            max_violation: prob.max_violation(&u),
            passing: Encounter::of(prob, &ps).map_or(PassingSide::None, |e| e.side()),
            controls: u,
            positions: ps,
            iterations,
            t,
            multipliers,
            central,
        }
    }

    /// The soft-constraint fallback when no start reaches feasibility: Phase II,
    /// under the solve's iteration cap, of the problem relaxed to the least
    /// violating point `u` found, reported as `Infeasible` when `shown` (some
    /// start's Phase I converged to a positive least violation), else as
    /// `IterationLimit`. `iterations`: the Newton iterations already used.
    /// The map's half-planes `walls` (also in `inst`) are not relaxed: `u` is
    /// first held off them ([`Self::off_the_map`]).
    pub(super) fn relaxed(
        &self,
        inst: &Instance,
        u: Vec<Vec2>,
        iterations: usize,
        shown: bool,
        walls: &[HalfPlanes],
    ) -> MpcSolution {
        let prob = inst.prob;
        let (u, repair) = self.off_the_map(prob, inst.cost, walls, u);
        // Each step's shortfall may not exceed that point's own (just past it, so the point is
        // strictly inside): steps it keeps stay kept, and a far step's violation (the forecast
        // spread grows with k) licenses none at the near ones.
        let (ps, _) = prob.rollout(&u);
        let n = ps.len();
        let mut relax = Vec::with_capacity(inst.constraints.len() * n);
        for c in &inst.constraints {
            for k in 1..=n {
                let v = c.shortfall(k, ps[k - 1]);
                relax.push(if v < 0.0 { 0.0 } else { v + 1e-6 + 1e-3 * v });
            }
        }
        // Infeasible when some start's Phase I converged to a positive least violation; when the
        // cap stopped it first, the iteration limit is what is known.
        let status = if shown { SolveStatus::Infeasible } else { SolveStatus::IterationLimit };
        let budget = self.settings.max_newton_iterations;
        let mut sol = self.phase_two(inst, u, iterations, budget, Phase::Relaxed(&relax), Some(status));
        sol.iterations += repair;
        sol
    }

    /// `u` held off the map before the soft fallback relaxes the rest: when
    /// some step's segment breaks one of the map's half-planes `walls`, Phase I
    /// on those half-planes alone from `u`, then from braking, under an
    /// iteration cap of their own (the solve's); the Newton iterations used.
    /// The map is exact and a step into it is a contact the world stops, where
    /// an obstacle's margin is a forecast: the fallback relaxes each constraint
    /// only to its shortfall at its start, so a start clear of the map keeps
    /// it. Clear of the map, the point is taken back towards the obstacles'
    /// least violation by Phase I with the map held (a second cap). (With the
    /// solve's cap spent on the obstacles, an observer fleeing
    /// one ran into a wall; Phase I from its least violating point, at the
    /// acceleration limit, stalled.)
    pub(super) fn off_the_map(
        &self,
        prob: &MpcProblem,
        cost: &dyn StageCost,
        walls: &[HalfPlanes],
        u: Vec<Vec2>,
    ) -> (Vec<Vec2>, usize) {
        if walls.is_empty() {
            return (u, 0);
        }
        let map = Instance::in_map(prob, cost, walls);
        if self.least_slack(&map, &u) < 0.0 {
            return (u, 0);
        }
        let budget = self.settings.max_newton_iterations;
        let mut used = 0;
        let mut least = (f64::INFINITY, u.clone());
        for mut start in [u, BarrierSolver::braking(prob)] {
            if self.least_slack(&map, &start) >= 0.0 {
                let cap = used + budget.div_ceil(2);
                self.phase_one_until(&map, &mut start, &mut used, cap);
            }
            let slack = self.least_slack(&map, &start);
            if slack < 0.0 {
                // Clear of the map, but it may have given up on the obstacles what the least
                // violating point kept: Phase I again with the map held.
                let held = Instance::new(prob, cost).and(walls).holding(walls.len());
                let cap = used + budget;
                self.phase_one_until(&held, &mut start, &mut used, cap);
                return (start, used);
            }
            if slack < least.0 {
                least = (slack, start);
            }
        }
        (least.1, used)
    }

    /// Boyd's heuristic: the t that best balances the objective's and the
    /// barrier's gradients at the start, clamped to a sane range.
    fn initial_t(&self, inst: &Instance, u: &[Vec2], phase: Phase, m: f64) -> f64 {
        let (g_obj, g_bar) = self.gradient_split(inst, phase, u, 0.0);
        let gg = g_obj.dot(&g_obj);
        let t = if gg > 0.0 { -g_obj.dot(&g_bar) / gg } else { 1.0 };
        let scale = objective(inst.cost, &inst.prob.rollout(u).0).abs().max(1.0);
        let upper = m / (self.settings.gap_tolerance * scale);
        let upper = if upper.is_finite() && upper > 0.0 { upper } else { 1.0 };
        let lower = upper / T0_RANGE;
        if t.is_finite() && t > 0.0 { t.clamp(lower, upper) } else { lower }
    }

    /// Gradients (with respect to u) of the objective and of the barrier, separately.
    pub(super) fn gradient_split(
        &self,
        inst: &Instance,
        phase: Phase,
        u: &[Vec2],
        s: f64,
    ) -> (DVector<f64>, DVector<f64>) {
        let lin = self.linearise(inst, phase, u, s);
        let obj = self.newton_system(inst, phase, &lin, u, 1.0).grad;
        let bar = self.newton_system(inst, phase, &lin, u, 0.0).grad;
        (obj - &bar, bar)
    }

    /// Newton iterations on `t * objective + barrier` until the Newton
    /// decrement is small, counting them in `iterations` and stopping when it
    /// reaches `cap`. Returns whether it centred (false when the cap hit or no
    /// progress is possible). In Phase I, returns early once every collision
    /// constraint is strictly satisfied when `stop_when_feasible`.
    #[allow(clippy::too_many_arguments)]
    fn center(
        &self,
        inst: &Instance,
        phase: Phase,
        u: &mut [Vec2],
        s: &mut f64,
        t: f64,
        eps: f64,
        iterations: &mut usize,
        cap: usize,
        stop_when_feasible: bool,
    ) -> bool {
        let n = u.len();
        let mut current: Option<f64> = None;
        let mut scratch = Scratch::default();
        loop {
            if *iterations >= cap {
                return false;
            }
            if stop_when_feasible && *s < 0.0 {
                return true;
            }
            let lin = self.linearise(inst, phase, u, *s);
            let sys = self.newton_system(inst, phase, &lin, u, t);
            let grad = &sys.grad;
            let step = match solve_newton(&sys) {
                Some(x) => x,
                None => return false,
            };
            *iterations += 1;
            let decrement = -grad.dot(&step);
            if decrement / 2.0 <= eps {
                return true;
            }
            let du: Vec<Vec2> = (0..n).map(|j| Vec2::new(step[2 * j], step[2 * j + 1])).collect();
            let ds = if phase.has_slack() { step[2 * n] } else { 0.0 };
            // The merit at the current point is known from the last accepted step.
            let f0 = match current.or_else(|| self.merit(inst, phase, u, *s, t, &mut scratch)) {
                Some(f) => f,
                None => return false,
            };
            let mut alpha = self.max_step(inst, phase, &lin, u, &du, ds);
            let mut accepted = false;
            let mut trial = std::mem::take(&mut scratch.trial);
            for _ in 0..60 {
                trial.clear();
                trial.extend(u.iter().zip(&du).map(|(a, b)| a + b * alpha));
                let ts = *s + ds * alpha;
                if let Some(f) = self.merit(inst, phase, &trial, ts, t, &mut scratch)
                    && f <= f0 - 0.25 * alpha * decrement
                {
                    u.copy_from_slice(&trial);
                    *s = ts;
                    current = Some(f);
                    // A decrease lost in rounding: as centred as floating point allows.
                    accepted = f0 - f > 1e-13 * f0.abs();
                    break;
                }
                alpha *= 0.5;
            }
            scratch.trial = trial;
            if !accepted {
                // No decrease possible at machine precision: as centred as it gets.
                return true;
            }
        }
    }

    /// Longest step (<= 1) keeping every linearised constraint strictly feasible.
    fn max_step(&self, inst: &Instance, phase: Phase, lin: &Linearisation, u: &[Vec2], du: &[Vec2], ds: f64) -> f64 {
        let prob = inst.prob;
        let Linearisation { vs, c, stage_grad, .. } = lin;
        // Direction of positions and velocities (linear part of the dynamics).
        let (dps, dvs) = rollout_from(Vec2::zeros(), Vec2::zeros(), du, prob.dt);
        let vl2 = Self::speed_limit(prob).powi(2);
        let al2 = prob.a_max.powi(2);
        let mut alpha: f64 = 1.0;
        let mut limit = |f: f64, df: f64| {
            if df > 0.0 {
                alpha = alpha.min(STEP_FRACTION * -f / df);
            }
        };
        let n = u.len();
        for k in 1..=n {
            for j in 0..inst.constraints.len() {
                let (g, _) = stage_grad[j * n + k - 1];
                let ds_term = if phase.has_slack() { ds * inst.slack_weight(j, k, n) } else { 0.0 };
                limit(c.stage[j * n + k - 1], g.dot(&dps[k - 1]) - ds_term);
            }
            limit(c.spd[k - 1], 2.0 * vs[k - 1].dot(&dvs[k - 1]) / vl2);
            limit(c.acc[k - 1], 2.0 * u[k - 1].dot(&du[k - 1]) / al2);
        }
        alpha.max(1e-12)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::testing::{kkt_residual, problem, solve_towards};
    use crate::mpc::{BarrierSettings, GoalCost, Margin, ObstacleCollision, solve_multi_start};
    use swarm_common::math::ln;

    #[test]
    fn the_merit_is_t_times_the_objective_minus_the_sum_of_the_logs() {
        // A near and a far obstacle (normalised stage values down to about -2500), in every phase:
        // the logs taken of products of four must sum like the logs of the values.
        let goal = GoalCost { goal: Vec2::zeros() };
        let solver = BarrierSolver::new(BarrierSettings::default());
        for obstacle_at in [Vec2::new(75.0, -20.0), Vec2::new(400.0, 300.0)] {
            let mut prob = problem(1.0, obstacle_at, Vec2::new(0.0, 8.0), 1.0);
            // 3 x 19 values: the last product has one factor.
            prob.obstacle.truncate(19);
            prob.horizon = 19;
            let inst = Instance::new(&prob, &goal);
            let u: Vec<Vec2> = (0..prob.horizon()).map(|k| Vec2::new(2.0 + 0.1 * k as f64, 0.3)).collect();
            let relax = vec![0.5; prob.horizon()];
            for (phase, s) in [(Phase::Exact, 0.0), (Phase::Feasibility, 3.0), (Phase::Relaxed(&relax), 0.0)] {
                let (ps, vs) = prob.rollout(&u);
                let c = solver.constraints(&inst, phase, s, &u, &ps, &vs);
                assert!(c.all_strict(), "{phase:?}: the test point must be strictly inside");
                let logs: f64 = c.stage.iter().chain(&c.spd).chain(&c.acc).map(|f| ln(-f)).sum();
                let obj = if matches!(phase, Phase::Feasibility) { s } else { objective(&goal, &ps) };
                let want = 7.0 * obj - logs;
                let got = solver.merit(&inst, phase, &u, s, 7.0, &mut Scratch::default()).expect("inside");
                assert!((got - want).abs() <= 1e-12 * want.abs().max(1.0), "{phase:?}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn when_only_the_far_steps_cannot_be_kept_the_fallback_keeps_the_near_ones() {
        // Head-on at 40 m/s, the obstacle 90 m ahead, its forecast spread growing with the
        // square of the lead time: at alpha = 3, step 10 needs the robot 86 m away and step 20
        // 170 m, which no control reaches, while steps 1-5 (up to 45 m) are easily kept.
        let mut prob = problem(3.0, Vec2::new(60.0, 0.0), Vec2::zeros(), 1.0);
        prob.velocity = Vec2::new(-40.0, 0.0);
        for (k, o) in prob.obstacle.iter_mut().enumerate() {
            o.cov = Mat2::identity() * (1.0 + 2.0 * ((k + 1) as f64).powi(2));
        }
        let sol = solve_towards(&prob, Vec2::zeros());
        assert_eq!(sol.status, SolveStatus::Infeasible);
        let collision = ObstacleCollision::of(&prob);
        let kept = (1..=prob.horizon()).take_while(|&k| collision.shortfall(k, sol.positions[k - 1]) <= 0.0).count();
        assert!(kept >= 5, "only the first {kept} steps keep the margin");
        // And whatever the far steps miss, the plan never comes within D of the forecast mean.
        for (k, p) in sol.positions.iter().enumerate() {
            let r = (p - prob.obstacle[k].mean).norm();
            assert!(r > prob.safe_distance, "k = {}: {r} m from the mean", k + 1);
        }
    }

    #[test]
    fn unconstrained_solution_heads_straight_for_the_goal() {
        // Obstacle far away: the constraint is inactive.
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        let sol = solve_towards(&prob, Vec2::zeros());
        assert_eq!(sol.status, SolveStatus::Optimal);
        assert_eq!(sol.max_violation, 0.0);
        // Full acceleration towards the goal, then speed-limited.
        assert!(sol.controls[0].x < -35.0 && sol.controls[0].y.abs() < 1e-3, "{:?}", sol.controls[0]);
        assert!(kkt_residual(&prob, &sol, Vec2::zeros()) < 1e-3);
    }

    #[test]
    fn optimal_solution_is_feasible_and_stationary_with_active_collision_constraint() {
        let prob = problem(1.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
        let sol = solve_towards(&prob, Vec2::zeros());
        assert_eq!(sol.status, SolveStatus::Optimal, "{sol:?}");
        assert_eq!(sol.max_violation, 0.0);
        // The constraint must actually bind somewhere.
        let collision = ObstacleCollision::of(&prob);
        let tightest = (1..=20).map(|k| collision.value(k, sol.positions[k - 1])).fold(f64::NEG_INFINITY, f64::max);
        assert!(tightest > -1.0, "collision constraint not active: {tightest}");
        // Complementary slackness: every lambda_i * f_i = -1/t, and the gap m/t is small.
        assert!(sol.multipliers.iter().all(|&l| l > 0.0));
        assert!(60.0 / sol.t <= 1e-6 * sol.cost);
        assert!(kkt_residual(&prob, &sol, Vec2::zeros()) < 1e-3, "{}", kkt_residual(&prob, &sol, Vec2::zeros()));
    }

    #[test]
    fn larger_alpha_keeps_more_distance() {
        let mut prev = 0.0;
        for alpha in [0.0, 1.0, 2.0] {
            let prob = problem(alpha, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
            let sol = solve_towards(&prob, Vec2::zeros());
            assert_eq!(sol.status, SolveStatus::Optimal);
            let dmin = (0..20).map(|k| (sol.positions[k] - prob.obstacle[k].mean).norm()).fold(f64::INFINITY, f64::min);
            assert!(dmin >= 10.0 - 1e-6 && dmin > prev, "alpha {alpha}: {dmin}");
            prev = dmin;
        }
    }

    #[test]
    fn a_chance_constrained_plan_keeps_the_collision_risk_it_was_given() {
        use rand::RngExt;
        use swarm_common::rng::StandardNormal;
        let mut rng = swarm_common::rng::stream(3, swarm_common::rng::Purpose::Filter, 0);
        let mut prev_dmin = 0.0;
        for risk in [0.2, 0.05, 0.01] {
            let mut prob = problem(0.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
            prob.margin = Margin::Chance { risk };
            let sol = solve_towards(&prob, Vec2::zeros());
            assert_eq!(sol.status, SolveStatus::Optimal, "risk {risk}");
            // Sample the forecast: the fraction of obstacle positions within D of the plan, per
            // step, summed over the horizon, must stay below the requested risk.
            let samples = 20_000;
            let mut total = 0.0;
            for (k, o) in prob.obstacle.iter().enumerate() {
                let l = o.cov.cholesky().unwrap().l();
                let hits = (0..samples)
                    .filter(|_| {
                        let n = Vec2::new(rng.sample(StandardNormal), rng.sample(StandardNormal));
                        (sol.positions[k] - (o.mean + l * n)).norm() < prob.safe_distance
                    })
                    .count();
                total += hits as f64 / samples as f64;
            }
            assert!(total <= risk, "risk {risk}: sampled collision probability over the horizon {total}");
            let dmin = (0..20).map(|k| (sol.positions[k] - prob.obstacle[k].mean).norm()).fold(f64::INFINITY, f64::min);
            assert!(dmin > prev_dmin, "a smaller risk keeps more distance: {dmin} after {prev_dmin}");
            prev_dmin = dmin;
            // The bound is not vacuous: at the largest risk some step comes close to its share.
            if risk == 0.2 {
                assert!(total > 0.002, "risk 0.2 plan is far more cautious than asked: {total}");
            }
        }
    }

    #[test]
    fn a_phase_one_stopped_by_the_cap_reports_the_iteration_limit_not_infeasibility() {
        // The obstacle on the robot: infeasible, which the default cap shows.
        let mut prob = problem(1.0, Vec2::new(150.0, 1.0), Vec2::zeros(), 1.0);
        prob.velocity = Vec2::zeros();
        let goal = GoalCost { goal: Vec2::zeros() };
        let shown = solve_multi_start(&BarrierSolver::new(BarrierSettings::default()), &prob, &goal, None);
        assert_eq!(shown.status, SolveStatus::Infeasible);
        // Two iterations cannot show it: the cap stopped Phase I, and that is what is reported.
        let settings = BarrierSettings { max_newton_iterations: 2, ..BarrierSettings::default() };
        let cut = solve_multi_start(&BarrierSolver::new(settings), &prob, &goal, None);
        assert_eq!(cut.status, SolveStatus::IterationLimit);
        assert!(cut.iterations <= 2 && cut.max_violation > 0.0, "{} iterations", cut.iterations);
    }

    #[test]
    fn infeasible_instance_reports_status_and_least_violation() {
        // Obstacle sitting on the robot: no control can get 10 m away in one step.
        let mut prob = problem(1.0, Vec2::new(150.0, 1.0), Vec2::zeros(), 1.0);
        prob.velocity = Vec2::zeros();
        let sol = solve_towards(&prob, Vec2::zeros());
        assert_eq!(sol.status, SolveStatus::Infeasible);
        assert!(sol.max_violation > 0.0);
        // The least violation: fleeing at full acceleration beats standing still.
        let still = prob.max_violation(&vec![Vec2::zeros(); 20]);
        assert!(sol.max_violation < still, "{} vs {still}", sol.max_violation);
        // The hard limits still hold.
        assert!(sol.controls.iter().all(|u| u.norm() <= 40.0 + 1e-9));
    }
}
