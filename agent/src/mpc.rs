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
//! * speed: `|v_k| <= v_max`, acceleration: `|u_{k-1}| <= a_max`.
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

use nalgebra::DVector;
use serde::Serialize;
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
    /// Obstacle forecast for k = 1..N; its length is the horizon N.
    pub obstacle: Vec<ObstaclePrediction>,
}

impl MpcProblem {
    /// Horizon N, steps.
    pub fn horizon(&self) -> usize {
        self.obstacle.len()
    }

    /// Positions and velocities for k = 1..N under controls `u` (index k-1).
    pub fn rollout(&self, u: &[Vec2]) -> (Vec<Vec2>, Vec<Vec2>) {
        rollout_from(self.position, self.velocity, u, self.dt)
    }

    /// The per-step constraints on the planned positions: for now the
    /// collision constraint with the one obstacle.
    pub fn stage_constraints(&self) -> Vec<Box<dyn StageConstraint + '_>> {
        vec![Box::new(ObstacleCollision::of(self))]
    }

    /// Largest violation of any constraint in problem units (each stage
    /// constraint in its own, m^2 for the collision constraint; m/s for speed,
    /// m/s^2 for acceleration); 0 when feasible.
    pub fn max_violation(&self, u: &[Vec2]) -> f64 {
        let (ps, vs) = self.rollout(u);
        let constraints = self.stage_constraints();
        let mut worst: f64 = 0.0;
        for k in 1..=u.len() {
            for c in &constraints {
                worst = worst.max(c.value(k, ps[k - 1]));
            }
            worst = worst.max(vs[k - 1].norm() - self.v_max);
            worst = worst.max(u[k - 1].norm() - self.a_max);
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

/// A constraint `g_k(p_k) <= 0` on each planned position, k = 1..N.
///
/// The barrier sees it in dimensionless forms, so Phase I's single slack
/// compares different constraints like with like: in Phase II as
/// [`Self::normalised`], in Phase I and the soft fallback as
/// [`Self::shortfall`], which must grow monotonically with the violation (a
/// form that peaks and falls off inside the forbidden region would let Phase I
/// and the fallback pull a plan into it).
pub trait StageConstraint {
    /// `g_k(p)` at horizon step k (1-based) in the constraint's own units;
    /// feasible when <= 0. [`MpcProblem::max_violation`] reports it.
    fn value(&self, k: usize, p: Vec2) -> f64;
    /// `g_k(p)` made dimensionless, with the sign of [`Self::value`].
    fn normalised(&self, k: usize, p: Vec2) -> f64;
    /// Gradient of [`Self::normalised`] with respect to `p`, 1/m, and a
    /// positive semidefinite part of its Hessian, 1/m^2, for the
    /// Gauss-Newton barrier Hessian.
    fn normalised_gradient(&self, k: usize, p: Vec2) -> (Vec2, Mat2);
    /// The violation as a dimensionless shortfall: `<= 0` exactly where
    /// [`Self::value`] is, growing monotonically the deeper `p` lies in the
    /// forbidden region.
    fn shortfall(&self, k: usize, p: Vec2) -> f64;
    /// Gradient of [`Self::shortfall`] with respect to `p`, 1/m (Gauss-Newton:
    /// the barrier's outer-product term carries the curvature).
    fn shortfall_gradient(&self, k: usize, p: Vec2) -> Vec2;
    /// [`Self::normalised`] and [`Self::normalised_gradient`] together, for
    /// constraints where the two share work.
    fn normalised_with_gradient(&self, k: usize, p: Vec2) -> (f64, Vec2, Mat2) {
        let (g, h) = self.normalised_gradient(k, p);
        (self.normalised(k, p), g, h)
    }
    /// [`Self::shortfall`] and [`Self::shortfall_gradient`] together.
    fn shortfall_with_gradient(&self, k: usize, p: Vec2) -> (f64, Vec2) {
        (self.shortfall(k, p), self.shortfall_gradient(k, p))
    }
}

/// The robust collision constraint with one obstacle. With the sigma margin
/// (Eq. 3): `g_k = D^2 - |d|^2 + 2 alpha sqrt(d^T C_k d) <= 0`, m^2, with
/// `d = p_k - o_k`; normalised by `D^2`.
///
/// Its shortfall is the distance the robust constraint requires along the
/// line to the obstacle minus the actual one, `psi = r* - r`, m, with
/// `r* = alpha s + sqrt(alpha^2 s^2 + D^2)`, `s = sqrt(d^T C d) / |d|`,
/// normalised by `D`. `g` itself peaks at `r = alpha s` and falls closer in,
/// so minimising or relaxing `g` can pull a plan into the obstacle.
///
/// With the chance margin the constraint is its own shortfall:
/// `g_k = D + z s - r <= 0`, m, normalised by `D`.
#[derive(Debug, Clone, Copy)]
pub struct ObstacleCollision<'a> {
    /// Obstacle forecast for k = 1..N.
    pub obstacle: &'a [ObstaclePrediction],
    /// Safety distance D, m.
    pub safe_distance: f64,
    /// Sigma margin: alpha. Chance margin: 0 (unused).
    pub alpha: f64,
    /// Chance margin: the quantile `z = Phi^-1(1 - risk / N)`; sigma margin: `None`.
    pub chance_z: Option<f64>,
}

impl<'a> ObstacleCollision<'a> {
    /// The collision constraint of `prob` with its obstacle.
    pub fn of(prob: &'a MpcProblem) -> Self {
        let (alpha, chance_z) = match prob.margin {
            Margin::Sigma { alpha } => (alpha, None),
            Margin::Chance { risk } => {
                (0.0, Some(swarm_common::stats::normal_quantile(1.0 - risk / prob.horizon().max(1) as f64)))
            }
        };
        ObstacleCollision { obstacle: &prob.obstacle, safe_distance: prob.safe_distance, alpha, chance_z }
    }

    /// The line from step k's forecast mean to `p`: `d`, `r = |d|` (m), the
    /// forecast's standard deviation along it `s = sqrt(d^T C d) / r` (m) and
    /// its gradient with respect to `p` (dimensionless).
    fn spread_along(&self, k: usize, p: Vec2) -> (Vec2, f64, f64, Vec2) {
        let o = &self.obstacle[k - 1];
        let d = away(p, o.mean);
        let r = d.norm();
        let cd = o.cov * d;
        let q = d.dot(&cd).max(0.0);
        let sigma = q.sqrt() / r;
        let dsigma = if q > 1e-18 { cd / (q.sqrt() * r) - d * (sigma / (r * r)) } else { Vec2::zeros() };
        (d, r, sigma, dsigma)
    }

    /// The chance constraint `D + z s - r`, m, and its gradient, dimensionless.
    fn chance(&self, z: f64, k: usize, p: Vec2) -> (f64, Vec2) {
        let (d, r, sigma, dsigma) = self.spread_along(k, p);
        (self.safe_distance + z * sigma - r, dsigma * z - d / r)
    }

    /// The sigma margin's `g_k` (m^2, the same number as [`StageConstraint::value`]),
    /// its gradient with respect to the robot position, m, and the PSD part of
    /// its Hessian (the uncertainty term), dimensionless, from one `C d`.
    fn value_gradient(&self, k: usize, p: Vec2) -> (f64, Vec2, Mat2) {
        let o = &self.obstacle[k - 1];
        let d = p - o.mean;
        let cd = o.cov * d;
        let q = d.dot(&cd);
        let value = self.safe_distance.powi(2) - d.norm_squared() + 2.0 * self.alpha * q.max(0.0).sqrt();
        let mut g = -d * 2.0;
        let mut h = Mat2::zeros();
        if self.alpha > 0.0 && q > 1e-18 {
            let sq = q.sqrt();
            g += cd * (2.0 * self.alpha / sq);
            h = (o.cov / sq - cd * cd.transpose() / (sq * q)) * (2.0 * self.alpha);
        }
        (value, g, h)
    }

    /// The shortfall `psi_k`, m.
    fn distance_shortfall(&self, k: usize, p: Vec2) -> f64 {
        let o = &self.obstacle[k - 1];
        let d = away(p, o.mean);
        let r = d.norm();
        let sigma = d.dot(&(o.cov * d)).max(0.0).sqrt() / r;
        let a = self.alpha;
        a * sigma + (a * a * sigma * sigma + self.safe_distance.powi(2)).sqrt() - r
    }

    /// Gradient of `psi_k` with respect to the robot position, dimensionless.
    fn distance_shortfall_gradient(&self, k: usize, p: Vec2) -> Vec2 {
        let (d, r, sigma, dsigma) = self.spread_along(k, p);
        let a = self.alpha;
        let root = (a * a * sigma * sigma + self.safe_distance.powi(2)).sqrt();
        let dreq = a + a * a * sigma / root;
        dsigma * dreq - d / r
    }
}

impl StageConstraint for ObstacleCollision<'_> {
    fn value(&self, k: usize, p: Vec2) -> f64 {
        if let Some(z) = self.chance_z {
            return self.chance(z, k, p).0;
        }
        let o = &self.obstacle[k - 1];
        let d = p - o.mean;
        let s = d.dot(&(o.cov * d)).max(0.0).sqrt();
        self.safe_distance.powi(2) - d.norm_squared() + 2.0 * self.alpha * s
    }
    fn normalised(&self, k: usize, p: Vec2) -> f64 {
        if self.chance_z.is_some() {
            return self.value(k, p) / self.safe_distance;
        }
        self.value(k, p) / self.safe_distance.powi(2)
    }
    fn normalised_gradient(&self, k: usize, p: Vec2) -> (Vec2, Mat2) {
        if let Some(z) = self.chance_z {
            // Gauss-Newton: the barrier's g g^T / f^2 term carries the curvature.
            return (self.chance(z, k, p).1 / self.safe_distance, Mat2::zeros());
        }
        let (_, g, h) = self.value_gradient(k, p);
        let d2 = self.safe_distance.powi(2);
        (g / d2, h / d2)
    }
    fn shortfall(&self, k: usize, p: Vec2) -> f64 {
        if let Some(z) = self.chance_z {
            return self.chance(z, k, p).0 / self.safe_distance;
        }
        self.distance_shortfall(k, p) / self.safe_distance
    }
    fn shortfall_gradient(&self, k: usize, p: Vec2) -> Vec2 {
        if let Some(z) = self.chance_z {
            return self.chance(z, k, p).1 / self.safe_distance;
        }
        self.distance_shortfall_gradient(k, p) / self.safe_distance
    }
    fn normalised_with_gradient(&self, k: usize, p: Vec2) -> (f64, Vec2, Mat2) {
        if let Some(z) = self.chance_z {
            let (v, g) = self.chance(z, k, p);
            return (v / self.safe_distance, g / self.safe_distance, Mat2::zeros());
        }
        let (value, g, h) = self.value_gradient(k, p);
        let d2 = self.safe_distance.powi(2);
        (value / d2, g / d2, h / d2)
    }
    fn shortfall_with_gradient(&self, k: usize, p: Vec2) -> (f64, Vec2) {
        if let Some(z) = self.chance_z {
            let (v, g) = self.chance(z, k, p);
            return (v / self.safe_distance, g / self.safe_distance);
        }
        // The same numbers as `shortfall` and `shortfall_gradient`, from one spread.
        let (d, r, sigma, dsigma) = self.spread_along(k, p);
        let a = self.alpha;
        let root = (a * a * sigma * sigma + self.safe_distance.powi(2)).sqrt();
        let value = a * sigma + root - r;
        let dreq = a + a * a * sigma / root;
        (value / self.safe_distance, (dsigma * dreq - d / r) / self.safe_distance)
    }
}

/// Which side of the obstacle a plan passes on, at the step where its
/// collision constraint is tightest. Plans in different classes cannot be
/// reached from each other through feasible plans (the robot would have to
/// pass through the obstacle), so the barrier method keeps a start's class and
/// the solver starts once in each class when the obstacle conflicts with the plan.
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
struct Encounter {
    offsets: Vec<Vec2>,
    tightest: usize,
    nominal: Vec2,
    /// The obstacle's forecast velocity at the tightest step, m/s.
    v_obstacle: Vec2,
}

impl Encounter {
    fn of(prob: &MpcProblem, ps: &[Vec2]) -> Option<Self> {
        Self::within(prob, ps, CONFLICT)
    }

    /// As [`Self::of`], for a plan whose tightest normalised constraint is
    /// above `-slack`.
    fn within(prob: &MpcProblem, ps: &[Vec2], slack: f64) -> Option<Self> {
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
    fn left(&self) -> Vec2 {
        Vec2::new(-self.nominal.y, self.nominal.x)
    }

    /// The class: whether the plan goes anticlockwise around the obstacle
    /// (the angle the offsets sweep is positive; where it is zero, the side of
    /// the nominal motion the tightest step lies on).
    fn anticlockwise(&self) -> bool {
        let swept: f64 = self.offsets.windows(2).map(|w| w[0].perp(&w[1]).atan2(w[0].dot(&w[1]))).sum();
        if swept != 0.0 { swept > 0.0 } else { self.left().dot(&self.offsets[self.tightest - 1]) < 0.0 }
    }

    /// The class named for users: front/behind when the obstacle crosses the
    /// robot's nominal path (its velocity has a component across it), else
    /// the side of the obstacle the robot passes on.
    fn side(&self) -> PassingSide {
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

/// Half-planes on the planned positions, used only to find a start in one
/// passing class (Phase II drops them, and its barrier keeps the class): at
/// step k (1-based) with a plane `(mean, normal, offset)`, the robot lies at
/// least `offset` (m) from `mean` along the unit `normal`; a step without one
/// is unconstrained (a constant -1). Scaled by `scale` (m).
struct HalfPlanes {
    planes: Vec<Option<(Vec2, Vec2, f64)>>,
    scale: f64,
}

impl HalfPlanes {
    /// The corridor of `e`'s own class: along `e`'s offsets.
    fn corridor_along(prob: &MpcProblem, e: &Encounter) -> Self {
        Self::corridor(prob, e.offsets.iter().copied(), e.left())
    }

    /// The corridor of the class other than `e`'s: `e`'s offsets mirrored
    /// across the line of the nominal relative motion through the obstacle.
    fn corridor_opposite(prob: &MpcProblem, e: &Encounter) -> Self {
        let left = e.left();
        Self::corridor(prob, e.offsets.iter().map(|r| r - left * (2.0 * left.dot(r))), left)
    }

    /// A corridor: at every step a half-plane facing the offset (`fallback`
    /// where it is zero), at the distance the tightening needs along the
    /// forecast's widest spread. Each lies inside the region the collision
    /// constraint allows, so the corridor is a convex inner approximation of
    /// one class: Phase I on it alone is convex.
    fn corridor(prob: &MpcProblem, offsets: impl Iterator<Item = Vec2>, fallback: Vec2) -> Self {
        let d = prob.safe_distance;
        let z = ObstacleCollision::of(prob);
        let planes = offsets
            .zip(&prob.obstacle)
            .map(|(r, o)| {
                let normal = if r.norm() > 1e-9 { r.normalize() } else { fallback };
                let spread = o.cov.symmetric_eigenvalues().max().max(0.0).sqrt();
                let radius = match z.chance_z {
                    Some(z) => d + z * spread,
                    None => z.alpha * spread + (z.alpha * z.alpha * spread * spread + d * d).sqrt(),
                };
                Some((o.mean, normal, radius))
            })
            .collect();
        HalfPlanes { planes, scale: d }
    }

    /// The end-of-horizon hints for the class other than `e`'s, used with the
    /// collision constraint itself when the corridor is too narrow: by the end
    /// of the horizon the robot has drawn level with the obstacle along the
    /// nominal relative motion, on the other side of it, D beyond the mean.
    fn end_hints(prob: &MpcProblem, e: &Encounter) -> [Self; 2] {
        let n = e.offsets.len();
        let mean = prob.obstacle[n - 1].mean;
        let side = if e.anticlockwise() { e.left() } else { -e.left() };
        let at_end = |normal: Vec2, offset: f64| {
            let mut planes = vec![None; n];
            planes[n - 1] = Some((mean, normal, offset));
            HalfPlanes { planes, scale: prob.safe_distance }
        };
        [at_end(side, prob.safe_distance), at_end(e.nominal, 0.0)]
    }
}

impl StageConstraint for HalfPlanes {
    fn value(&self, k: usize, p: Vec2) -> f64 {
        match self.planes[k - 1] {
            Some((mean, normal, offset)) => offset - normal.dot(&(p - mean)),
            None => -self.scale,
        }
    }
    fn normalised(&self, k: usize, p: Vec2) -> f64 {
        self.value(k, p) / self.scale
    }
    fn normalised_gradient(&self, k: usize, p: Vec2) -> (Vec2, Mat2) {
        (self.shortfall_gradient(k, p), Mat2::zeros())
    }
    fn shortfall(&self, k: usize, p: Vec2) -> f64 {
        self.normalised(k, p)
    }
    fn shortfall_gradient(&self, k: usize, _p: Vec2) -> Vec2 {
        self.planes[k - 1].map_or(Vec2::zeros(), |(_, normal, _)| -normal / self.scale)
    }
}

/// How a solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveStatus {
    /// Converged: duality-gap bound below tolerance, strictly feasible.
    Optimal,
    /// Feasible, but the Newton iteration cap was reached.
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
    /// Whether a conflict with the obstacle is solved once in each passing
    /// class ([`PassingSide`]), the cheaper kept (the previous plan's side
    /// unless the other is `SIDE_SWITCH_MARGIN` cheaper), and a trimmed warm
    /// start repaired on its own side: the main robot's MPC. The observers'
    /// planner ranks its own starts and leaves it off.
    pub passing_classes: bool,
}

impl Default for BarrierSettings {
    fn default() -> Self {
        BarrierSettings { max_newton_iterations: 400, gap_tolerance: 1e-6, mu: 10.0, passing_classes: true }
    }
}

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
    /// [`MpcProblem::max_violation`].
    pub max_violation: f64,
    /// Newton iterations used, Phase I and II together.
    pub iterations: usize,
    /// The side of the obstacle the plan passes on.
    pub passing: PassingSide,
    /// Barrier parameter t at the end, 1 / cost units.
    pub t: f64,
    /// Dual estimates `1 / (t * -f_i)` of the normalised (dimensionless)
    /// constraints, in cost units, ordered: the stage constraints (each
    /// k = 1..N, in the order of [`MpcProblem::stage_constraints`]), speed
    /// k = 1..N, acceleration j = 0..N-1.
    pub multipliers: Vec<f64>,
}

/// Which problem the Newton iterations centre.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase<'a> {
    /// Phase I: minimise the slack `s` subject to the stage constraints'
    /// shortfalls `<= w_k s`.
    Feasibility,
    /// Phase II of a feasible solve: minimise the stage cost subject to the
    /// problem's own stage constraints `g_k <= 0`.
    Exact,
    /// The soft fallback: minimise the stage cost subject to the shortfalls
    /// `<= relax[i]`, indexed like [`Constraints::stage`].
    Relaxed(&'a [f64]),
}

impl Phase<'_> {
    /// Stage constraint `c` at step k and `p` as the phase measures it,
    /// dimensionless: as a shortfall, which grows monotonically with the
    /// violation, in Phase I and the fallback.
    fn value(self, c: &dyn StageConstraint, k: usize, p: Vec2) -> f64 {
        match self {
            Phase::Feasibility | Phase::Relaxed(_) => c.shortfall(k, p),
            Phase::Exact => c.normalised(k, p),
        }
    }

    /// [`Self::value`], its gradient with respect to the robot position,
    /// 1/m, and the PSD part of its Hessian used in the Gauss-Newton barrier
    /// Hessian, 1/m^2, in one pass.
    fn value_gradient(self, c: &dyn StageConstraint, k: usize, p: Vec2) -> (f64, Vec2, Mat2) {
        match self {
            Phase::Feasibility | Phase::Relaxed(_) => {
                let (v, g) = c.shortfall_with_gradient(k, p);
                (v, g, Mat2::zeros())
            }
            Phase::Exact => c.normalised_with_gradient(k, p),
        }
    }

    /// How far stage-constraint value `i` (indexed like [`Constraints::stage`],
    /// horizon `n`) is shifted: the weighted slack `w_k s` in Phase I,
    /// `relax[i]` in the fallback, 0 otherwise.
    fn shift(self, s: f64, i: usize, n: usize) -> f64 {
        match self {
            Phase::Feasibility => s * slack_weight(i % n + 1, n),
            Phase::Exact => 0.0,
            Phase::Relaxed(relax) => relax[i],
        }
    }
}

/// Normalised constraint values at a point.
struct Constraints {
    /// The stage constraints as the phase measures them, minus the phase's
    /// shift: constraint by constraint (in the order of
    /// [`MpcProblem::stage_constraints`]), each for k = 1..N.
    stage: Vec<f64>,
    /// Speed, k = 1..N.
    spd: Vec<f64>,
    /// Acceleration, j = 0..N-1.
    acc: Vec<f64>,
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
struct Linearisation {
    /// Positions p_1..p_N, m.
    ps: Vec<Vec2>,
    /// Velocities v_1..v_N, m/s.
    vs: Vec<Vec2>,
    /// Constraint values as the phase measures them.
    c: Constraints,
    /// Gradient and Hessian part ([`Phase::value_gradient`]) of each stage
    /// constraint, indexed like [`Constraints::stage`].
    stage_grad: Vec<(Vec2, Mat2)>,
}

/// Buffers the line search reuses from trial to trial.
#[derive(Default)]
struct Scratch {
    /// Positions and velocities of the point the merit was last evaluated at.
    ps: Vec<Vec2>,
    vs: Vec<Vec2>,
    /// The trial controls.
    trial: Vec<Vec2>,
}

/// One solve's data: the problem, the stage cost to minimise and the
/// problem's stage constraints.
struct Instance<'a> {
    prob: &'a MpcProblem,
    cost: &'a dyn StageCost,
    constraints: Vec<Box<dyn StageConstraint + 'a>>,
}

impl<'a> Instance<'a> {
    fn new(prob: &'a MpcProblem, cost: &'a dyn StageCost) -> Self {
        Instance { prob, cost, constraints: prob.stage_constraints() }
    }

    /// The instance with `extra` added to its stage constraints.
    fn with(prob: &'a MpcProblem, cost: &'a dyn StageCost, extra: impl IntoIterator<Item = HalfPlanes>) -> Self {
        let mut inst = Self::new(prob, cost);
        inst.constraints.extend(extra.into_iter().map(|h| Box::new(h) as Box<dyn StageConstraint>));
        inst
    }

    /// The instance whose only stage constraint is a corridor.
    fn in_corridor(prob: &'a MpcProblem, cost: &'a dyn StageCost, corridor: HalfPlanes) -> Self {
        Instance { prob, cost, constraints: vec![Box::new(corridor)] }
    }
}

/// The interior-point barrier solver shared by the main robot's robust MPC and
/// the observers' information-seeking MPC.
#[derive(Debug, Clone)]
pub struct BarrierSolver {
    /// Caps and tolerances.
    pub settings: BarrierSettings,
}

/// Upper bound on a Newton step's length fraction, to stay strictly inside.
const STEP_FRACTION: f64 = 0.99;
/// The barrier starts at t >= t_final / T0_RANGE: rounds below that only
/// trace the central path far from the solution, which the warm start
/// already is not.
const T0_RANGE: f64 = 1e12;
/// One Phase I attempt (from the warm start or a swerve) may use
/// 1/PHASE_ONE_SHARE of the iteration cap.
const PHASE_ONE_SHARE: usize = 5;
/// Blend factors towards braking tried, in order, to pull a warm start off the speed limit.
const BLEND_STEPS: [f64; 5] = [0.1, 0.2, 0.4, 0.7, 1.0];
/// Speeds a blended warm start must stay below, as a fraction of the limit.
const WARM_SPEED_FRACTION: f64 = 0.995;
/// Speed and acceleration a warm start on the limits is trimmed to, as a
/// fraction of the limit: on the limits the barrier method crawls.
const TRIM_FRACTION: f64 = 0.99;
/// Newton decrement (lambda^2 / 2, dimensionless) at which the last centering stops.
const NEWTON_EPS: f64 = 1e-6;
/// Newton decrement (lambda^2 / 2) at which an intermediate centering stops:
/// intermediate points only need to be near the central path (Boyd &
/// Vandenberghe 11.3.3); the duality-gap certificate comes from the last,
/// tight centering.
const NEWTON_EPS_INTERMEDIATE: f64 = 1.0;

impl BarrierSolver {
    /// A solver with the given settings.
    pub fn new(settings: BarrierSettings) -> Self {
        BarrierSolver { settings }
    }

    /// Effective speed limit, m/s: a start above the limit is tolerated, not made infeasible.
    fn speed_limit(prob: &MpcProblem) -> f64 {
        prob.v_max.max(prob.velocity.norm() * (1.0 + 1e-9) + 1e-9)
    }

    /// The constraint values at `(u, s)` as `phase` measures them, in the
    /// order of [`Constraints`]: the stage constraints, speed, acceleration.
    fn values<'x>(
        inst: &'x Instance,
        phase: Phase<'x>,
        s: f64,
        u: &'x [Vec2],
        ps: &'x [Vec2],
        vs: &'x [Vec2],
    ) -> (impl Iterator<Item = f64> + 'x, impl Iterator<Item = f64> + 'x, impl Iterator<Item = f64> + 'x) {
        let vl2 = Self::speed_limit(inst.prob).powi(2);
        let al2 = inst.prob.a_max.powi(2);
        let n = ps.len();
        let stage = inst.constraints.iter().enumerate().flat_map(move |(j, c)| {
            (1..=n).map(move |k| phase.value(c.as_ref(), k, ps[k - 1]) - phase.shift(s, j * n + k - 1, n))
        });
        let spd = vs.iter().map(move |v| (v.norm_squared() - vl2) / vl2);
        let acc = u.iter().map(move |a| (a.norm_squared() - al2) / al2);
        (stage, spd, acc)
    }

    fn constraints(&self, inst: &Instance, phase: Phase, s: f64, u: &[Vec2], ps: &[Vec2], vs: &[Vec2]) -> Constraints {
        let (stage, spd, acc) = Self::values(inst, phase, s, u, ps, vs);
        Constraints { stage: stage.collect(), spd: spd.collect(), acc: acc.collect() }
    }

    /// The rollout, constraints and stage gradients of `phase` at `(u, s)`.
    fn linearise(&self, inst: &Instance, phase: Phase, u: &[Vec2], s: f64) -> Linearisation {
        let (ps, vs) = inst.prob.rollout(u);
        let n = ps.len();
        let count = inst.constraints.len() * n;
        let (mut stage, mut stage_grad) = (Vec::with_capacity(count), Vec::with_capacity(count));
        for con in &inst.constraints {
            for (i, &p) in ps.iter().enumerate() {
                let (v, g, h) = phase.value_gradient(con.as_ref(), i + 1, p);
                stage.push(v - phase.shift(s, stage.len(), n));
                stage_grad.push((g, h));
            }
        }
        let (_, spd, acc) = Self::values(inst, phase, s, u, &ps, &vs);
        let c = Constraints { stage, spd: spd.collect(), acc: acc.collect() };
        Linearisation { ps, vs, c, stage_grad }
    }

    /// Whether `u` strictly satisfies every constraint.
    fn strictly_feasible(&self, inst: &Instance, u: &[Vec2]) -> bool {
        let (ps, vs) = inst.prob.rollout(u);
        self.constraints(inst, Phase::Exact, 0.0, u, &ps, &vs).all_strict()
    }

    /// A start that strictly satisfies the speed and acceleration limits: the
    /// warm start clipped inside the acceleration limit if it keeps the speed
    /// limit, otherwise a braking sequence.
    fn initial_controls(prob: &MpcProblem, warm: Option<&[Vec2]>) -> Vec<Vec2> {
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
            let mut v = prob.velocity;
            let brake: Vec<Vec2> = (0..n)
                .map(|_| {
                    let s = v.norm();
                    let b = if s > 0.0 {
                        -v * ((0.9 * prob.a_max * prob.dt / s).min(0.5) / prob.dt)
                    } else {
                        Vec2::zeros()
                    };
                    v += b * prob.dt;
                    b
                })
                .collect();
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

    /// Barrier merit `t * objective - sum log(-f)`, or `None` outside the domain.
    /// `scratch` holds the rollout, so the line search allocates nothing.
    fn merit(&self, inst: &Instance, phase: Phase, u: &[Vec2], s: f64, t: f64, scratch: &mut Scratch) -> Option<f64> {
        let prob = inst.prob;
        let Scratch { ps, vs, .. } = scratch;
        rollout_into(prob.position, prob.velocity, u, prob.dt, ps, vs);
        let (stage, spd, acc) = Self::values(inst, phase, s, u, ps, vs);
        // sum ln(-f) as the logs of products of four (a quarter of the logs, which dominated the
        // merit); four factors within 1e+-60 cannot leave the range of f64, others go alone.
        let (mut sum, mut product, mut factors) = (0.0, 1.0, 0);
        for f in stage.chain(spd).chain(acc) {
            // Written to catch NaN too.
            if f.is_nan() || f >= 0.0 {
                return None;
            }
            if !(1e-60..=1e60).contains(&-f) {
                sum += (-f).ln();
                continue;
            }
            product *= -f;
            factors += 1;
            if factors == 4 {
                sum += product.ln();
                (product, factors) = (1.0, 0);
            }
        }
        sum += product.ln();
        let obj = match phase {
            Phase::Feasibility => s,
            Phase::Exact | Phase::Relaxed(_) => objective(inst.cost, ps),
        };
        Some(t * obj - sum)
    }

    /// A start that accelerates along the unit vector `dir` at 0.9 a_max,
    /// blended towards braking wherever that would break the speed limit, so
    /// it strictly satisfies the speed and acceleration limits.
    fn steering_controls(prob: &MpcProblem, dir: Vec2) -> Vec<Vec2> {
        let vl = Self::speed_limit(prob) * 0.995;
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
            let away = prob.position - prob.obstacle[0].mean;
            if away.norm() > 1e-9 { away.normalize() } else { Vec2::x() }
        };
        let left = Vec2::new(-heading.y, heading.x);
        [Self::steering_controls(prob, left), Self::steering_controls(prob, -left)]
    }

    /// A strictly feasible point from `u` (Phase I over the whole horizon when
    /// `u` is not one), or the least violation Phase I reached.
    fn feasible_point(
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

    /// Solves one instance; `warm` is the previous solution shifted by one step.
    ///
    /// The start is the warm start trimmed inside the limits. When that
    /// collides, Phase I makes it feasible: with `passing_classes`, when the
    /// previous plan met the obstacle but does not collide with the new
    /// forecast, first in the corridor of its own passing class; then from it
    /// and (when the previous plan itself collides, or Phase I failed) from
    /// full swerves to either side. With
    /// [`BarrierSettings::passing_classes`], when the best optimum (or the least
    /// violating point) meets the obstacle and no start ended in the other
    /// passing class ([`PassingSide`]), Phase I also runs in that class's
    /// corridor, then its end-of-horizon hints (`HalfPlanes`), and the cheapest optimum
    /// wins. One iteration cap covers the whole solve. When no start reaches
    /// feasibility, the status is `Infeasible` (or `IterationLimit` when the
    /// cap stopped Phase I before it showed that) and the controls minimise the
    /// cost with no collision shortfall larger than at the least violating
    /// point Phase I reached, step by step.
    pub fn solve(&self, prob: &MpcProblem, cost: &dyn StageCost, warm: Option<&[Vec2]>) -> MpcSolution {
        let inst = Instance::new(prob, cost);
        let budget = self.settings.max_newton_iterations;
        let mut iterations = 0;
        let mut start = Self::initial_controls(prob, warm);
        let start_feasible = self.strictly_feasible(&inst, &start);
        // A warm start that met the obstacle has chosen a side. Trimmed inside the limits it may
        // collide; Phase I in its own class's corridor (convex) repairs it without moving it across.
        // When there is no previous plan, or it collides with the new forecast (the estimate
        // moved), the side to pass the obstacle on is open: Phase I from the start and from full
        // swerves to either side, and with `passing_classes` a start in the other class. Otherwise
        // the side stands: switching sides from step to step as the estimate wavers made paths
        // longer. When only the trim off the limits made the start collide, the swerves are tried
        // only if Phase I fails (they cost much solve time for little gain).
        let reopen = warm.is_none_or(|w| {
            let (ps, _) = prob.rollout(w);
            w.len() != prob.horizon()
                || inst.constraints.iter().any(|c| (1..=ps.len()).any(|k| c.value(k, ps[k - 1]) >= 0.0))
        });
        let classes = self.settings.passing_classes;
        let warm_side = warm.filter(|_| classes && !reopen).and_then(|w| Encounter::of(prob, &prob.rollout(w).0));
        if !start_feasible && let Some(e) = &warm_side {
            start = self.repaired_in_class(&inst, start, e, &mut iterations);
        }
        let mut feasible = Vec::new();
        let mut least = (Vec::new(), f64::INFINITY);
        // Whether some failed Phase I converged to a positive least violation.
        let mut shown_any = false;
        if self.strictly_feasible(&inst, &start) {
            feasible.push(start);
        } else {
            match self.phase_one(&inst, &mut start, &mut iterations) {
                Ok(()) => feasible.push(start),
                Err((worst, shown)) => {
                    least = (start, worst);
                    shown_any |= shown;
                }
            }
            if reopen || feasible.is_empty() {
                for start in Self::swerve_starts(prob) {
                    match self.feasible_point(&inst, start, &mut iterations) {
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
            let sol = self.phase_two(&inst, u, iterations, cap, Phase::Exact, None);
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
            let corridor = Instance::in_corridor(prob, cost, HalfPlanes::corridor_opposite(prob, &e));
            let mut found = self.feasible_point(&corridor, Self::steering_controls(prob, side), &mut iterations);
            if found.is_err() && iterations < budget {
                let hinted = Instance::with(prob, cost, HalfPlanes::end_hints(prob, &e));
                found = self.feasible_point(&hinted, Self::steering_controls(prob, side), &mut iterations);
            }
            match found {
                // Phase II needs a strict start: the corridor's half-planes only approximate the margin.
                Ok(u) if self.strictly_feasible(&inst, &u) => {
                    let sol = self.phase_two(&inst, u, iterations, budget, Phase::Exact, None);
                    iterations = sol.iterations;
                    if best.as_ref().is_none_or(|b| judged(&sol) < judged(b)) {
                        best = Some(sol);
                    }
                }
                Ok(u) | Err((u, _, _)) => {
                    // Phase I held to one side says nothing about the problem itself, but its
                    // point may still violate it least.
                    let worst = self.least_slack(&inst, &u);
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
        // No start reaches feasibility: soft-constraint fallback from the least violating point
        // found. Each step's shortfall may not exceed that point's own (just past it, so the point
        // is strictly inside): steps it keeps stay kept, and a far step's violation (the forecast
        // spread grows with k) licenses none at the near ones.
        let (u, _) = least;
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
        let status = if shown_any { SolveStatus::Infeasible } else { SolveStatus::IterationLimit };
        self.phase_two(&inst, u, iterations, budget, Phase::Relaxed(&relax), Some(status))
    }

    /// `start` (the warm start trimmed inside the limits, no longer strictly
    /// feasible) made feasible by Phase I in the corridor along the warm
    /// start's own passing class `side` (convex, so it cannot cross to the other
    /// side); `start` itself when that fails.
    fn repaired_in_class(
        &self,
        inst: &Instance,
        start: Vec<Vec2>,
        side: &Encounter,
        iterations: &mut usize,
    ) -> Vec<Vec2> {
        let corridor = Instance::in_corridor(inst.prob, inst.cost, HalfPlanes::corridor_along(inst.prob, side));
        let mut u = start.clone();
        if self.phase_one(&corridor, &mut u, iterations).is_ok() && self.strictly_feasible(inst, &u) {
            u
        } else {
            start
        }
    }

    /// The least Phase I slack at `u`: the largest stage shortfall over its
    /// step's weight, dimensionless; negative when every stage constraint holds.
    fn least_slack(&self, inst: &Instance, u: &[Vec2]) -> f64 {
        let n = inst.prob.horizon();
        let (ps, vs) = inst.prob.rollout(u);
        let stage = self.constraints(inst, Phase::Feasibility, 0.0, u, &ps, &vs).stage;
        stage.iter().enumerate().map(|(i, &f)| f / slack_weight(i % n + 1, n)).fold(f64::NEG_INFINITY, f64::max)
    }

    /// Phase I: minimises the largest normalised violation of the
    /// collision constraints until one point satisfies them all. `Err` carries
    /// the least violation reached, and whether it is known to be the least
    /// (false: the iteration cap or a failed Newton step stopped it first).
    fn phase_one(&self, inst: &Instance, u: &mut [Vec2], iterations: &mut usize) -> Result<(), (f64, bool)> {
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

    /// Phase II, the barrier method proper, from a strictly feasible `u`.
    /// `iterations` counts the Newton iterations already used; Phase II stops
    /// when the count reaches `cap`. `fallback`: the status to report instead
    /// of the converged one (the relaxed problem of an infeasible instance).
    fn phase_two(
        &self,
        inst: &Instance,
        mut u: Vec<Vec2>,
        mut iterations: usize,
        cap: usize,
        phase: Phase,
        fallback: Option<SolveStatus>,
    ) -> MpcSolution {
        let (prob, cost) = (inst.prob, inst.cost);
        let (ps, vs) = prob.rollout(&u);
        let c = self.constraints(inst, phase, 0.0, &u, &ps, &vs);
        let m = c.count() as f64;
        let mut t = self.initial_t(inst, &u, phase, m);
        let mut s = 0.0;
        let mut converged = false;
        let mut scale = objective(cost, &prob.rollout(&u).0).abs().max(1.0);
        while iterations < cap {
            let last_round = m / t < self.settings.gap_tolerance * scale;
            let eps = if last_round { NEWTON_EPS } else { NEWTON_EPS_INTERMEDIATE };
            let centred = self.center(inst, phase, &mut u, &mut s, t, eps, &mut iterations, cap, false);
            scale = objective(cost, &prob.rollout(&u).0).abs().max(1.0);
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
        }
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
    fn gradient_split(&self, inst: &Instance, phase: Phase, u: &[Vec2], s: f64) -> (DVector<f64>, DVector<f64>) {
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
            let ds = if matches!(phase, Phase::Feasibility) { step[2 * n] } else { 0.0 };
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
                let ds_term = if matches!(phase, Phase::Feasibility) { ds * slack_weight(k, n) } else { 0.0 };
                limit(c.stage[j * n + k - 1], g.dot(&dps[k - 1]) - ds_term);
            }
            limit(c.spd[k - 1], 2.0 * vs[k - 1].dot(&dvs[k - 1]) / vl2);
            limit(c.acc[k - 1], 2.0 * u[k - 1].dot(&du[k - 1]) / al2);
        }
        alpha.max(1e-12)
    }

    /// Gradient and Gauss-Newton Hessian of `t * objective + barrier` with
    /// respect to `(u, [s])`, kept stage by stage ([`NewtonSystem`]); the
    /// gradient is also assembled in u through the affine map u -> (p, v).
    fn newton_system(&self, inst: &Instance, phase: Phase, lin: &Linearisation, u: &[Vec2], t: f64) -> NewtonSystem {
        let (prob, cost) = (inst.prob, inst.cost);
        let n = u.len();
        let dt = prob.dt;
        let Linearisation { ps, vs, c, stage_grad } = lin;
        let vl2 = Self::speed_limit(prob).powi(2);
        let al2 = prob.a_max.powi(2);
        let one = matches!(phase, Phase::Feasibility);

        // Per-step gradients/Hessians in position (gp, wp) and velocity (gv, wv)
        // space, and the position/slack cross term, at index k = 1..N.
        let mut gp = vec![Vec2::zeros(); n + 1];
        let mut wp = vec![Mat2::zeros(); n + 1];
        let mut gv = vec![Vec2::zeros(); n + 1];
        let mut wv = vec![Mat2::zeros(); n + 1];
        let mut xp = vec![Vec2::zeros(); if one { n + 1 } else { 0 }];
        let (mut gs, mut hss) = (if one { t } else { 0.0 }, 0.0);
        for k in 1..=n {
            let p = ps[k - 1];
            if !one {
                let (g, h) = cost.gradient(k, p);
                gp[k] += g * t;
                wp[k] += h * t;
            }
            for j in 0..inst.constraints.len() {
                let (g, hs) = stage_grad[j * n + k - 1];
                let fneg = -c.stage[j * n + k - 1];
                gp[k] += g / fneg;
                wp[k] += g * g.transpose() / (fneg * fneg) + hs / fneg;
                if one {
                    let w = slack_weight(k, n);
                    gs -= w / fneg;
                    hss += w * w / (fneg * fneg);
                    xp[k] -= g * (w / (fneg * fneg));
                }
            }
            let v = vs[k - 1];
            let fneg = -c.spd[k - 1];
            let g = v * (2.0 / vl2);
            gv[k] += g / fneg;
            wv[k] += g * g.transpose() / (fneg * fneg) + Mat2::identity() * (2.0 / vl2 / fneg);
        }
        // The acceleration constraints act on the controls directly.
        let mut gu = Vec::with_capacity(n);
        let mut wu = Vec::with_capacity(n);
        for (j, uj) in u.iter().enumerate() {
            let fneg = -c.acc[j];
            let ga = uj * (2.0 / al2);
            gu.push(ga / fneg);
            wu.push(ga * ga.transpose() / (fneg * fneg) + Mat2::identity() * (2.0 / al2 / fneg));
        }
        let nvar = 2 * n + usize::from(one);
        let mut grad = DVector::zeros(nvar);
        // Suffix sums over k > j of gp, k*gp, gv.
        let (mut t0, mut t1, mut tv) = (Vec2::zeros(), Vec2::zeros(), Vec2::zeros());
        for j in (0..n).rev() {
            let k = j + 1;
            t0 += gp[k];
            t1 += gp[k] * k as f64;
            tv += gv[k];
            let a = j as f64 + 0.5;
            let g = (t1 - t0 * a) * (dt * dt) + tv * dt + gu[j];
            grad[2 * j] = g.x;
            grad[2 * j + 1] = g.y;
        }
        // Phase I: the slack's row, d^2 / (du_j ds) = sum_{k > j} dt^2 (k - j - 0.5) xp[k].
        let slack = one.then(|| {
            grad[2 * n] = gs;
            let (mut x0, mut x1) = (Vec2::zeros(), Vec2::zeros());
            let mut border = vec![Vec2::zeros(); n];
            for j in (0..n).rev() {
                let k = j + 1;
                x0 += xp[k];
                x1 += xp[k] * k as f64;
                border[j] = (x1 - x0 * (j as f64 + 0.5)) * (dt * dt);
            }
            SlackRow { position: xp, border, corner: hss }
        });
        NewtonSystem { dt, wp, wv, gp, gv, wu, gu, slack, grad }
    }
}

/// Positions and velocities for k = 1..N from position `p` (m) and velocity
/// `v` (m/s) under controls `u` (m/s^2, index k-1), time step `dt` (s). From
/// zero it is the linear part of the dynamics: a step direction's effect.
fn rollout_from(p: Vec2, v: Vec2, u: &[Vec2], dt: f64) -> (Vec<Vec2>, Vec<Vec2>) {
    let (mut ps, mut vs) = (Vec::with_capacity(u.len()), Vec::with_capacity(u.len()));
    rollout_into(p, v, u, dt, &mut ps, &mut vs);
    (ps, vs)
}

/// [`rollout_from`] into `ps` and `vs` (cleared first).
fn rollout_into(mut p: Vec2, mut v: Vec2, u: &[Vec2], dt: f64, ps: &mut Vec<Vec2>, vs: &mut Vec<Vec2>) {
    ps.clear();
    vs.clear();
    for &uj in u {
        (p, v) = swarm_common::motion::double_integrator(p, v, uj, dt);
        ps.push(p);
        vs.push(v);
    }
}

/// Objective `sum_k phi_k(p_k)`, in the stage cost's units.
fn objective(cost: &dyn StageCost, ps: &[Vec2]) -> f64 {
    ps.iter().enumerate().map(|(i, &p)| cost.value(i + 1, p)).sum()
}

/// Weight `w_k = (k / n)^5` (dimensionless) of Phase I's slack at step k
/// (1-based) of `n`. Phase I minimises the largest shortfall over `w_k`, so
/// when no plan keeps the whole horizon clear, the near steps, which the robot
/// is about to commit to and which the forecast knows best, keep the margin
/// first; a far step's violation is re-planned many times before it happens.
fn slack_weight(k: usize, n: usize) -> f64 {
    (k as f64 / n as f64).powi(5)
}

/// `p - o`, nudged off zero so a direction exists.
fn away(p: Vec2, o: Vec2) -> Vec2 {
    let d = p - o;
    if d.norm() > 1e-9 { d } else { Vec2::new(1e-9, 0.0) }
}

/// The Newton system stage by stage. The Gauss-Newton Hessian of
/// `t * objective + barrier` in the controls is `J^T W J + R`: `J` the
/// linear part of the affine map from the controls to the positions and
/// velocities, `W` block diagonal per step, `R` block diagonal per control.
/// So the Newton step is
/// an unconstrained linear-quadratic control problem on the double
/// integrator, solved by a Riccati recursion in O(N) 2x2-block operations
/// ([`Riccati`]) where a Cholesky of the dense u-space matrix took O(N^3).
struct NewtonSystem {
    /// Time step, s.
    dt: f64,
    /// Position and velocity Hessian blocks per step k = 1..N (index k; 0 unused).
    wp: Vec<Mat2>,
    wv: Vec<Mat2>,
    /// Position and velocity gradients per step k = 1..N (index k; 0 unused).
    gp: Vec<Vec2>,
    gv: Vec<Vec2>,
    /// Hessian blocks and gradients of the acceleration constraints per control j = 0..N-1.
    wu: Vec<Mat2>,
    gu: Vec<Vec2>,
    /// Phase I only: the slack's coupling.
    slack: Option<SlackRow>,
    /// Gradient with respect to `(u, [s])`: u_j at 2j, 2j+1, then the slack.
    grad: DVector<f64>,
}

/// Phase I's slack row of the Newton matrix.
struct SlackRow {
    /// d^2 / (dp_k ds) per step k = 1..N (index k; 0 unused).
    position: Vec<Vec2>,
    /// The same mapped to the controls: d^2 / (du_j ds), j = 0..N-1.
    border: Vec<Vec2>,
    /// d^2 / ds^2.
    corner: f64,
}

impl NewtonSystem {
    fn horizon(&self) -> usize {
        self.wu.len()
    }

    /// Largest diagonal entry of the u-space matrix (and the slack's), to scale the ridge.
    fn max_diagonal(&self) -> f64 {
        let n = self.horizon();
        let dt2 = self.dt * self.dt;
        let mut worst = self.slack.as_ref().map_or(0.0, |s| s.corner.abs());
        for j in 0..n {
            // Position k moves by dt^2 (k - j - 0.5) and velocity k by dt per unit u_j.
            let mut d = self.wu[j];
            for k in j + 1..=n {
                let c = dt2 * (k as f64 - j as f64 - 0.5);
                d += self.wp[k] * (c * c) + self.wv[k] * dt2;
            }
            worst = worst.max(d[(0, 0)].abs()).max(d[(1, 1)].abs());
        }
        worst
    }
}

/// The Riccati factorisation of a [`NewtonSystem`] (with `ridge I` added to
/// every control block, as to the u-space matrix). With the cost-to-go at
/// step j+1 `x^T P x / 2 + p^T x` in the state `x = (p, v)` and
/// `P = [P11 P12; P12^T P22]`, the control block is `Hu = R_j + B^T P B`
/// and the feedback `Z = Hu^-1 G` with `G = B^T P A`; per control the factor
/// stores `Hu^-1` (a 2x2 inverse: one division on the recursion's critical
/// path, where a Cholesky had two square roots and three divisions), `G` and
/// `Z`, each split into its position and velocity halves.
struct Riccati {
    dt: f64,
    hu_inv: Vec<Mat2>,
    g: Vec<(Mat2, Mat2)>,
    z: Vec<(Mat2, Mat2)>,
}

impl Riccati {
    /// `None` when some control block is not positive definite (or not finite).
    fn new(sys: &NewtonSystem, ridge: f64) -> Option<Self> {
        let n = sys.horizon();
        let dt = sys.dt;
        // x_{j+1} = A x_j + B u_j with A = [I dt I; 0 I], B = [b1 I; b2 I].
        let (b1, b2) = (0.5 * dt * dt, dt);
        let (mut p11, mut p12, mut p22) = (sys.wp[n], Mat2::zeros(), sys.wv[n]);
        let mut hu_inv = vec![Mat2::zeros(); n];
        let mut g = vec![(Mat2::zeros(), Mat2::zeros()); n];
        let mut z = vec![(Mat2::zeros(), Mat2::zeros()); n];
        // The symmetric part of a 2x2 matrix: P is symmetric, rounding aside.
        let sym = |m: Mat2| (m + m.transpose()) * 0.5;
        for j in (0..n).rev() {
            // P B = [U; V].
            let upper = p11 * b1 + p12 * b2;
            let lower = p12.transpose() * b1 + p22 * b2;
            let hu = sym(sys.wu[j] + Mat2::identity() * ridge + upper * b1 + lower * b2);
            let (a, b, c) = (hu[(0, 0)], hu[(1, 0)], hu[(1, 1)]);
            let det = a * c - b * b;
            // Positive definite: a > 0 and det > 0; an overflowed det would make the inverse zero.
            // Written to catch NaN too.
            if a.is_nan() || a <= 0.0 || det.is_nan() || det <= 0.0 || !det.is_finite() {
                return None;
            }
            let inv = Mat2::new(c, -b, -b, a) / det;
            // G = B^T P A = [U^T, dt U^T + V^T].
            let g1 = upper.transpose();
            let g2 = g1 * dt + lower.transpose();
            let (z1, z2) = (inv * g1, inv * g2);
            if j > 0 {
                // P_j = Q_j + A^T P A - G^T Hu^-1 G.
                let m12 = p11 * dt + p12;
                let m22 = p11 * (dt * dt) + (p12 + p12.transpose()) * dt + p22;
                p22 = sym(sys.wv[j] + m22 - g2.transpose() * z2);
                p12 = m12 - g1.transpose() * z2;
                p11 = sym(sys.wp[j] + p11 - g1.transpose() * z1);
            }
            hu_inv[j] = inv;
            g[j] = (g1, g2);
            z[j] = (z1, z2);
        }
        Some(Riccati { dt, hu_inv, g, z })
    }

    /// The controls minimising `du^T H du / 2 + g^T du` where `g` is the
    /// u-gradient of the per-step linear terms: `qp` on position k, `qv` on
    /// velocity k (index k = 1..N, 0 unused; `qv` may be empty for zero) and
    /// `r` on control j (empty for zero); that is `du = -H^-1 g`.
    fn solve(&self, qp: &[Vec2], qv: &[Vec2], r: &[Vec2]) -> Vec<Vec2> {
        let n = self.hu_inv.len();
        let dt = self.dt;
        let (b1, b2) = (0.5 * dt * dt, dt);
        let at = |v: &[Vec2], i: usize| v.get(i).copied().unwrap_or_else(Vec2::zeros);
        // Backward: the linear part of the cost-to-go, p = (pp, pv); w_j = Hu^-1 (r_j + B^T p).
        let (mut pp, mut pv) = (qp[n], at(qv, n));
        let mut w = vec![Vec2::zeros(); n];
        for j in (0..n).rev() {
            let wj = self.hu_inv[j] * (at(r, j) + pp * b1 + pv * b2);
            w[j] = wj;
            if j > 0 {
                let (g1, g2) = &self.g[j];
                let next_pv = at(qv, j) + pp * dt + pv - g2.transpose() * wj;
                pp = qp[j] + pp - g1.transpose() * wj;
                pv = next_pv;
            }
        }
        // Forward from x_0 = 0: u_j = -(Z x_j + w_j).
        let (mut xp, mut xv) = (Vec2::zeros(), Vec2::zeros());
        let mut du = Vec::with_capacity(n);
        for ((z1, z2), wj) in self.z.iter().zip(&w) {
            let uj = -(z1 * xp + z2 * xv + wj);
            xp += xv * dt + uj * b1;
            xv += uj * b2;
            du.push(uj);
        }
        du
    }
}

/// Solves the Newton system `H x = -g` (the slack's row by block elimination
/// in Phase I), adding a small ridge if the factorisation fails.
fn solve_newton(sys: &NewtonSystem) -> Option<DVector<f64>> {
    let n = sys.horizon();
    let mut scale = None;
    let mut ridge = 0.0;
    for _ in 0..8 {
        let step = Riccati::new(sys, ridge).and_then(|ric| {
            let mut du = ric.solve(&sys.gp, &sys.gv, &sys.gu);
            let mut out = Vec::with_capacity(sys.grad.len());
            if let Some(slack) = &sys.slack {
                // [H b; b^T c] [du; ds] = [-g_u; -g_s]: eliminate du. H xb = b.
                let xb: Vec<Vec2> = ric.solve(&slack.position, &[], &[]).into_iter().map(|x| -x).collect();
                let bxa: f64 = slack.border.iter().zip(&du).map(|(b, x)| b.dot(x)).sum();
                let bxb: f64 = slack.border.iter().zip(&xb).map(|(b, x)| b.dot(x)).sum();
                let schur = slack.corner + ridge - bxb;
                if schur.is_nan() || schur <= 0.0 {
                    return None;
                }
                let ds = (-sys.grad[2 * n] - bxa) / schur;
                for (x, b) in du.iter_mut().zip(&xb) {
                    *x -= b * ds;
                }
                out.extend(du.iter().flat_map(|x| [x.x, x.y]));
                out.push(ds);
            } else {
                out.extend(du.iter().flat_map(|x| [x.x, x.y]));
            }
            Some(DVector::from_vec(out)).filter(|x| x.iter().all(|v| v.is_finite()))
        });
        if step.is_some() {
            return step;
        }
        let scale = *scale.get_or_insert_with(|| sys.max_diagonal().max(1e-300));
        ridge = if ridge == 0.0 { scale * 1e-12 } else { ridge * 100.0 };
    }
    None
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
        let sol = self.solver.solve(prob, &GoalCost { goal }, self.warm.as_deref());
        self.warm = Some(shift(&sol.controls));
        sol
    }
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

    /// The paper's geometry with a given obstacle forecast.
    fn problem(alpha: f64, obstacle_at: Vec2, obstacle_v: Vec2, cov: f64) -> MpcProblem {
        let n = 20;
        let dt = 0.1;
        MpcProblem {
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
        }
    }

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
            let inst = Instance::new(&prob, &goal);
            let u: Vec<Vec2> = (0..prob.horizon()).map(|k| Vec2::new(2.0 + 0.1 * k as f64, 0.3)).collect();
            let relax = vec![0.5; prob.horizon()];
            for (phase, s) in [(Phase::Exact, 0.0), (Phase::Feasibility, 3.0), (Phase::Relaxed(&relax), 0.0)] {
                let (ps, vs) = prob.rollout(&u);
                let c = solver.constraints(&inst, phase, s, &u, &ps, &vs);
                assert!(c.all_strict(), "{phase:?}: the test point must be strictly inside");
                let logs: f64 = c.stage.iter().chain(&c.spd).chain(&c.acc).map(|f| (-f).ln()).sum();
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
        let sol = BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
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
    fn a_warm_start_on_the_speed_limit_is_trimmed_inside_it_and_keeps_its_swerve() {
        // At full speed, swerving left at the acceleration limit: every step of the plan
        // would end above the speed limit.
        let mut prob = problem(1.0, Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0), 4.0);
        prob.velocity = Vec2::new(-40.0, 0.0);
        let n = prob.horizon();
        // Each step turns the velocity at the acceleration limit, keeping the speed at the limit.
        let turn = 2.0 * (prob.a_max * prob.dt / (2.0 * prob.v_max)).asin();
        let rotation = nalgebra::Rotation2::new(turn);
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

    /// A Newton system of horizon `n` with positive semidefinite step blocks,
    /// positive definite control blocks and (with `slack`) a slack row, and its
    /// dense matrix `[H b; b^T c]` and right-hand side assembled through the
    /// explicit map from the controls to the positions and velocities.
    fn test_system(n: usize, slack: bool) -> (NewtonSystem, nalgebra::DMatrix<f64>, DVector<f64>) {
        let dt = 0.1;
        let f = |i: usize, j: usize| (((i * 37 + j * 11) % 13) as f64 - 6.0) / 4.0;
        let psd = |i: usize| {
            let m = Mat2::new(f(i, 1), f(i, 2), f(i, 3), f(i, 4));
            m * m.transpose()
        };
        let vec2 = |i: usize, j: usize| Vec2::new(f(i, j), f(i, j + 1));
        let mut wp = vec![Mat2::zeros(); n + 1];
        let mut wv = vec![Mat2::zeros(); n + 1];
        let mut gp = vec![Vec2::zeros(); n + 1];
        let mut gv = vec![Vec2::zeros(); n + 1];
        let mut xp = vec![Vec2::zeros(); n + 1];
        for k in 1..=n {
            wp[k] = psd(k) * 1e3;
            wv[k] = psd(k + 50) * 10.0;
            gp[k] = vec2(k, 5);
            gv[k] = vec2(k, 7);
            xp[k] = vec2(k, 9);
        }
        let wu: Vec<Mat2> = (0..n).map(|j| psd(j + 100) + Mat2::identity() * 0.5).collect();
        let gu: Vec<Vec2> = (0..n).map(|j| vec2(j, 11)).collect();
        let dim = 2 * n + usize::from(slack);
        // Rows 4(k-1).. of J: position k, then velocity k, per unit control j.
        let mut jac = nalgebra::DMatrix::zeros(4 * n, 2 * n);
        for k in 1..=n {
            for j in 0..k {
                for d in 0..2 {
                    jac[(4 * (k - 1) + d, 2 * j + d)] = dt * dt * (k as f64 - j as f64 - 0.5);
                    jac[(4 * (k - 1) + 2 + d, 2 * j + d)] = dt;
                }
            }
        }
        let mut w = nalgebra::DMatrix::zeros(4 * n, 4 * n);
        let mut q = DVector::zeros(4 * n);
        let mut qx = DVector::zeros(4 * n);
        for k in 1..=n {
            w.view_mut((4 * (k - 1), 4 * (k - 1)), (2, 2)).copy_from(&wp[k]);
            w.view_mut((4 * (k - 1) + 2, 4 * (k - 1) + 2), (2, 2)).copy_from(&wv[k]);
            q.rows_mut(4 * (k - 1), 2).copy_from(&gp[k]);
            q.rows_mut(4 * (k - 1) + 2, 2).copy_from(&gv[k]);
            qx.rows_mut(4 * (k - 1), 2).copy_from(&xp[k]);
        }
        let mut dense = nalgebra::DMatrix::zeros(dim, dim);
        let h = jac.transpose() * &w * &jac;
        dense.view_mut((0, 0), (2 * n, 2 * n)).copy_from(&h);
        let mut rhs = DVector::zeros(dim);
        rhs.rows_mut(0, 2 * n).copy_from(&(jac.transpose() * &q));
        for j in 0..n {
            let blk = dense.fixed_view::<2, 2>(2 * j, 2 * j) + wu[j];
            dense.fixed_view_mut::<2, 2>(2 * j, 2 * j).copy_from(&blk);
            rhs[2 * j] += gu[j].x;
            rhs[2 * j + 1] += gu[j].y;
        }
        let mut border = vec![Vec2::zeros(); n];
        let slack = slack.then(|| {
            let b = jac.transpose() * &qx;
            for j in 0..n {
                border[j] = Vec2::new(b[2 * j], b[2 * j + 1]);
            }
            // Large enough to keep the bordered matrix positive definite.
            let corner = 1.0 + b.norm_squared() * 100.0;
            dense.view_mut((2 * n, 0), (1, 2 * n)).copy_from(&b.transpose());
            dense.view_mut((0, 2 * n), (2 * n, 1)).copy_from(&b);
            dense[(2 * n, 2 * n)] = corner;
            rhs[2 * n] = 0.3;
            SlackRow { position: xp, border, corner }
        });
        let sys = NewtonSystem { dt, wp, wv, gp, gv, wu, gu, slack, grad: rhs.clone() };
        (sys, dense, rhs)
    }

    #[test]
    fn the_riccati_newton_step_matches_a_dense_solve_with_and_without_the_slack_row() {
        for slack in [false, true] {
            let (sys, dense, rhs) = test_system(7, slack);
            let x = solve_newton(&sys).expect("positive definite");
            let want = dense.clone().cholesky().expect("positive definite").solve(&(-&rhs));
            let err = (&x - &want).amax() / want.amax();
            assert!(err < 1e-9, "slack {slack}: relative error {err}: {x} vs {want}");
        }
    }

    #[test]
    fn a_ridge_rescues_a_singular_newton_matrix() {
        // Rank one: [1 1; 1 1], with no position or velocity terms. The plain factorisation
        // fails; the ridge gives a finite step.
        let (mut sys, _, _) = test_system(1, false);
        (sys.wp[1], sys.wv[1], sys.wu[0]) = (Mat2::zeros(), Mat2::zeros(), Mat2::new(1.0, 1.0, 1.0, 1.0));
        assert!(Riccati::new(&sys, 0.0).is_none());
        let x = solve_newton(&sys).expect("ridge");
        assert!(x.iter().all(|v| v.is_finite()));
    }

    fn kkt_residual(prob: &MpcProblem, sol: &MpcSolution, goal: Vec2) -> f64 {
        // Stationarity of the Lagrangian in u: grad f0 + sum lambda_i grad f_i
        // (normalised constraints), relative to |grad f0|.
        let solver = BarrierSolver::new(BarrierSettings::default());
        let cost = GoalCost { goal };
        let (g_obj, g_bar) = solver.gradient_split(&Instance::new(prob, &cost), Phase::Exact, &sol.controls, 0.0);
        // g_bar = sum grad f_i / (-f_i) = t * sum lambda_i grad f_i.
        let r = &g_obj + &g_bar / sol.t;
        r.norm() / g_obj.norm().max(1.0)
    }

    #[test]
    fn the_fused_value_and_gradient_are_bit_for_bit_the_separate_ones() {
        let bits = |v: Vec2| [v.x.to_bits(), v.y.to_bits()];
        let mat = |m: Mat2| m.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for margin in [Margin::Sigma { alpha: 1.5 }, Margin::Sigma { alpha: 0.0 }, Margin::Chance { risk: 0.1 }] {
            let mut prob = problem(1.0, Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0), 2.0);
            prob.margin = margin;
            // A zero covariance at step 2 (q below the threshold).
            prob.obstacle[1].cov = Mat2::zeros();
            let c = ObstacleCollision::of(&prob);
            let mean = prob.obstacle[0].mean;
            for (k, p) in
                [(1, Vec2::new(80.0, -15.0)), (1, mean), (2, Vec2::new(60.0, -30.0)), (7, Vec2::new(76.0, -5.0))]
            {
                let (v, g, h) = c.normalised_with_gradient(k, p);
                let (g2, h2) = c.normalised_gradient(k, p);
                assert_eq!(v.to_bits(), c.normalised(k, p).to_bits(), "{margin:?} k {k}: normalised");
                assert_eq!((bits(g), mat(h)), (bits(g2), mat(h2)), "{margin:?} k {k}: normalised gradient");
                let (v, g) = c.shortfall_with_gradient(k, p);
                assert_eq!(v.to_bits(), c.shortfall(k, p).to_bits(), "{margin:?} k {k}: shortfall");
                assert_eq!(bits(g), bits(c.shortfall_gradient(k, p)), "{margin:?} k {k}: shortfall gradient");
            }
        }
    }

    #[test]
    fn shortfall_has_the_constraints_sign_grows_as_the_robot_closes_in_and_has_the_right_gradient() {
        let mut prob = problem(3.0, Vec2::new(0.0, 0.0), Vec2::zeros(), 0.0);
        prob.obstacle[0].cov = Mat2::new(2.0, 0.7, 0.7, 9.0);
        let collision = ObstacleCollision::of(&prob);
        let dir = Vec2::new(0.6, 0.8);
        let mut last = f64::NEG_INFINITY;
        for i in (1..400).rev() {
            let p = dir * (i as f64 * 0.1);
            let (psi, g) = (collision.shortfall(1, p), collision.value(1, p));
            assert_eq!(psi <= 0.0, g <= 0.0, "sign at r = {}: psi {psi}, g {g}", i as f64 * 0.1);
            // Monotone: closer is always worse (g is not: it peaks at r = alpha sigma).
            assert!(psi > last, "psi not increasing as r falls to {}", i as f64 * 0.1);
            last = psi;
        }
        for p in [Vec2::new(3.0, -4.0), Vec2::new(-12.0, 7.0), Vec2::new(0.5, 0.2)] {
            let h = 1e-6;
            let psi = |p| collision.shortfall(1, p);
            let g = collision.shortfall_gradient(1, p);
            let fd = Vec2::new(
                (psi(p + Vec2::x() * h) - psi(p - Vec2::x() * h)) / (2.0 * h),
                (psi(p + Vec2::y() * h) - psi(p - Vec2::y() * h)) / (2.0 * h),
            );
            assert!((g - fd).norm() < 1e-6, "at {p}: {g} vs {fd}");
            // And the Phase II form's gradient, up to its neglected (concave) curvature.
            let (g, _) = collision.normalised_gradient(1, p);
            let fd = Vec2::new(
                (collision.normalised(1, p + Vec2::x() * h) - collision.normalised(1, p - Vec2::x() * h)) / (2.0 * h),
                (collision.normalised(1, p + Vec2::y() * h) - collision.normalised(1, p - Vec2::y() * h)) / (2.0 * h),
            );
            assert!((g - fd).norm() < 1e-6, "at {p}: {g} vs {fd}");
        }
    }

    #[test]
    fn unconstrained_solution_heads_straight_for_the_goal() {
        // Obstacle far away: the constraint is inactive.
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        let sol = BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
        assert_eq!(sol.status, SolveStatus::Optimal);
        assert_eq!(sol.max_violation, 0.0);
        // Full acceleration towards the goal, then speed-limited.
        assert!(sol.controls[0].x < -35.0 && sol.controls[0].y.abs() < 1e-3, "{:?}", sol.controls[0]);
        assert!(kkt_residual(&prob, &sol, Vec2::zeros()) < 1e-3);
    }

    #[test]
    fn optimal_solution_is_feasible_and_stationary_with_active_collision_constraint() {
        let prob = problem(1.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
        let sol = BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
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
            let sol =
                BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
            assert_eq!(sol.status, SolveStatus::Optimal);
            let dmin = (0..20).map(|k| (sol.positions[k] - prob.obstacle[k].mean).norm()).fold(f64::INFINITY, f64::min);
            assert!(dmin >= 10.0 - 1e-6 && dmin > prev, "alpha {alpha}: {dmin}");
            prev = dmin;
        }
    }

    #[test]
    fn a_chance_constrained_plan_keeps_the_collision_risk_it_was_given() {
        use rand::RngExt;
        use rand_distr::StandardNormal;
        let mut rng = swarm_common::rng::stream(3, swarm_common::rng::Purpose::Filter, 0);
        let mut prev_dmin = 0.0;
        for risk in [0.2, 0.05, 0.01] {
            let mut prob = problem(0.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
            prob.margin = Margin::Chance { risk };
            let sol =
                BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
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
    fn the_iteration_cap_covers_the_whole_solve_from_an_infeasible_start() {
        // A warm start that flies straight into the obstacle: Phase I from it and from both
        // swerves, then Phase II from every feasible one, all inside one cap.
        let prob = problem(1.0, Vec2::new(110.0, -3.0), Vec2::new(0.0, 2.0), 4.0);
        let into = vec![Vec2::zeros(); 20];
        assert!(prob.max_violation(&into) > 0.0, "the start collides");
        let goal = GoalCost { goal: Vec2::zeros() };
        for cap in [3, 12, 40, 200] {
            let settings = BarrierSettings { max_newton_iterations: cap, ..BarrierSettings::default() };
            let sol = BarrierSolver::new(settings).solve(&prob, &goal, Some(&into));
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
    fn a_phase_one_stopped_by_the_cap_reports_the_iteration_limit_not_infeasibility() {
        // The obstacle on the robot: infeasible, which the default cap shows.
        let mut prob = problem(1.0, Vec2::new(150.0, 1.0), Vec2::zeros(), 1.0);
        prob.velocity = Vec2::zeros();
        let goal = GoalCost { goal: Vec2::zeros() };
        let shown = BarrierSolver::new(BarrierSettings::default()).solve(&prob, &goal, None);
        assert_eq!(shown.status, SolveStatus::Infeasible);
        // Two iterations cannot show it: the cap stopped Phase I, and that is what is reported.
        let settings = BarrierSettings { max_newton_iterations: 2, ..BarrierSettings::default() };
        let cut = BarrierSolver::new(settings).solve(&prob, &goal, None);
        assert_eq!(cut.status, SolveStatus::IterationLimit);
        assert!(cut.iterations <= 2 && cut.max_violation > 0.0, "{} iterations", cut.iterations);
    }

    #[test]
    fn infeasible_instance_reports_status_and_least_violation() {
        // Obstacle sitting on the robot: no control can get 10 m away in one step.
        let mut prob = problem(1.0, Vec2::new(150.0, 1.0), Vec2::zeros(), 1.0);
        prob.velocity = Vec2::zeros();
        let sol = BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
        assert_eq!(sol.status, SolveStatus::Infeasible);
        assert!(sol.max_violation > 0.0);
        // The least violation: fleeing at full acceleration beats standing still.
        let still = prob.max_violation(&vec![Vec2::zeros(); 20]);
        assert!(sol.max_violation < still, "{} vs {still}", sol.max_violation);
        // The hard limits still hold.
        assert!(sol.controls.iter().all(|u| u.norm() <= 40.0 + 1e-9));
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
            serde_json::from_str(include_str!("../../tests/data/front-cheaper-warm-on-limits.json")).unwrap();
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
        let repaired = solver.repaired_in_class(&inst, start, &side, &mut 0);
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
        let sol = solver.solve(&prob, &goal, Some(&warm));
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
    fn infeasible_warm_start_is_repaired_by_phase_one() {
        let prob = problem(1.0, Vec2::new(110.0, 0.0), Vec2::zeros(), 4.0);
        // Warm start that drives straight through the obstacle.
        let warm = vec![Vec2::new(-10.0, 0.0); 20];
        let sol =
            BarrierSolver::new(BarrierSettings::default()).solve(&prob, &GoalCost { goal: Vec2::zeros() }, Some(&warm));
        assert_ne!(sol.status, SolveStatus::Infeasible);
        assert_eq!(sol.max_violation, 0.0);
    }

    #[test]
    fn iteration_cap_is_honoured() {
        let prob = problem(1.0, Vec2::new(0.0, 500.0), Vec2::zeros(), 4.0);
        let settings = BarrierSettings { max_newton_iterations: 3, ..Default::default() };
        let sol = BarrierSolver::new(settings).solve(&prob, &GoalCost { goal: Vec2::zeros() }, None);
        assert!(sol.iterations <= 3);
        assert_eq!(sol.status, SolveStatus::IterationLimit);
    }
}
