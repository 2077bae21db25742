//! Information-seeking planning for observation robots (Eq. 4-5).
//!
//! Mutual information between the obstacle state and a future measurement is
//! estimated from particles with the zeroth-order approximation of Charrow,
//! Kumar and Michael: with `z_a` the noise-free measurement the robot would get
//! if the obstacle were at particle `a`,
//!
//! `I ~ -sum_a w_a log sum_b w_b exp(l_ab)`, `l_ab = log N(z_a; z_b, eta) - log N(z_b; z_b, eta)`.
//!
//! This is `H(z) - H(z | x)` with both entropies in the same zeroth-order
//! approximation, so it is 0 when every particle predicts the same
//! measurement and at most the entropy of the weights. Cost is O(M^2) per
//! evaluation, so the planner uses a low-variance subsample of the filter's
//! particles (20 by default, as the original implementation did).

use crate::filter::State;
use crate::mpc::{BarrierSettings, BarrierSolver, MpcProblem, MpcSolution, StageCost, solve_multi_start};
use std::cell::RefCell;
use swarm_common::map::Geometry;
use swarm_common::math::{cos, exp_nonpositive_lean, ln, ln_positive, sin};
use swarm_common::motion::ObstacleModel;
use swarm_common::sensor::{FieldOfView, SensorKind, SensorModel, Sight};
use swarm_common::{Mat2, Vec2};

/// Mutual-information estimate (nats) of one measurement taken at `sensor`,
/// and its gradient with respect to `sensor` (nats/m). `positions` are the
/// hypotheses with equal weights.
pub fn mutual_information(model: &SensorModel, sensor: Vec2, positions: &[Vec2]) -> (f64, Vec2) {
    mutual_information_with(model, sensor, positions, None)
}

/// The other robots' log-densities `sum_r l_ab(sensor_r)` for every pair
/// (row-major M x M), each under its own sensor model: their measurements are
/// independent of this robot's, so the joint log-density is the sum.
pub fn peer_log_densities(peers: &[(SensorModel, Vec2)], positions: &[Vec2]) -> Vec<f64> {
    let m = positions.len();
    let mut out = vec![0.0; m * m];
    for &(model, q) in peers {
        let sights: Vec<Sight> = positions.iter().map(|&x| Sight::new(q, x)).collect();
        for (a, (&xa, sa)) in positions.iter().zip(&sights).enumerate() {
            for (b, (&xb, sb)) in positions.iter().zip(&sights).enumerate() {
                out[a * m + b] += model.pair_log_density_with(xa, sa, xb, sb).0;
            }
        }
    }
    out
}

/// MI of this robot's measurement taken together with the peers'
/// (`peers`: [`peer_log_densities`]), minus nothing: the joint information of
/// all of them, whose gradient is this robot's contribution. `None` = alone.
pub fn mutual_information_with(
    model: &SensorModel,
    sensor: Vec2,
    positions: &[Vec2],
    peers: Option<&[f64]>,
) -> (f64, Vec2) {
    mi_estimate::<true>(model, sensor, positions, peers, &mut Scratch::default())
}

/// [`mutual_information_with`] without the gradient: the line search and the
/// candidate ranking only need values, and skipping the per-pair gradient
/// saves about a third of an evaluation.
pub fn mutual_information_value(model: &SensorModel, sensor: Vec2, positions: &[Vec2], peers: Option<&[f64]>) -> f64 {
    mi_estimate::<false>(model, sensor, positions, peers, &mut Scratch::default()).0
}

/// Buffers one MI evaluation needs, kept between evaluations of a plan so the
/// inner loops allocate nothing. Structure of arrays, so the pair loops vectorise.
#[derive(Debug, Default)]
struct Scratch {
    /// Hypothesis positions, m.
    xs: Vec<f64>,
    ys: Vec<f64>,
    /// Line of sight from the sensor to each hypothesis: unit vector, range (m), 1 / range.
    los_x: Vec<f64>,
    los_y: Vec<f64>,
    range: Vec<f64>,
    inv_range: Vec<f64>,
    /// One row's pair log-densities, their exponentials and their gradients.
    l: Vec<f64>,
    e: Vec<f64>,
    gx: Vec<f64>,
    gy: Vec<f64>,
    /// A row of zeros: the peers' log-densities when planning alone.
    zeros: Vec<f64>,
    /// Which hypotheses the map hides from the sensor.
    hidden: Vec<bool>,
}

impl Scratch {
    #[inline(always)]
    fn load(&mut self, sensor: Vec2, positions: &[Vec2]) {
        let m = positions.len();
        // Sized first and written by index, so the loop (a square root and a division per
        // hypothesis) runs in vector lanes; pushing element by element kept it scalar.
        for v in [
            &mut self.xs,
            &mut self.ys,
            &mut self.los_x,
            &mut self.los_y,
            &mut self.range,
            &mut self.inv_range,
            &mut self.zeros,
            &mut self.l,
            &mut self.e,
            &mut self.gx,
            &mut self.gy,
        ] {
            v.clear();
            v.resize(m, 0.0);
        }
        let columns = self.xs.iter_mut().zip(self.ys.iter_mut()).zip(self.los_x.iter_mut()).zip(self.los_y.iter_mut());
        let sights = columns.zip(self.range.iter_mut()).zip(self.inv_range.iter_mut());
        for ((((((x, y), lx), ly), r), inv), &p) in sights.zip(positions) {
            let s = Sight::new(sensor, p);
            (*x, *y, *lx, *ly, *r, *inv) = (p.x, p.y, s.los.x, s.los.y, s.range, s.inv_range);
        }
    }
}

/// The zeroth-order MI estimate and (with `GRAD`) its gradient. The pair
/// terms are [`SensorModel::pair_log_density_with`]'s, written out over
/// arrays so each row's loop vectorises, and their exponentials are the lean
/// ones (`math::exp_nonpositive_lean`, to 1e-11; a test checks the estimate and
/// its gradient against the pair terms with the exact exponential). Every pair
/// term is at most 0 and a hypothesis' own is 0 (the noise's quadratic form is
/// positive semidefinite), so each row's sum of exponentials is at least 1
/// without the usual shift by its largest term.
fn mi_estimate<const GRAD: bool>(
    model: &SensorModel,
    sensor: Vec2,
    positions: &[Vec2],
    peers: Option<&[f64]>,
    scratch: &mut Scratch,
) -> (f64, Vec2) {
    swarm_common::simd::wide(MiEstimate::<GRAD> { model, sensor, positions, peers, scratch })
}

/// [`mi_estimate`]'s loops, run through `simd::wide` (AVX2 where the CPU has it, the same bits).
struct MiEstimate<'a, const GRAD: bool> {
    model: &'a SensorModel,
    sensor: Vec2,
    positions: &'a [Vec2],
    peers: Option<&'a [f64]>,
    scratch: &'a mut Scratch,
}

impl<const GRAD: bool> swarm_common::simd::Kernel for MiEstimate<'_, GRAD> {
    type Output = (f64, Vec2);
    #[inline(always)]
    fn run(self) -> (f64, Vec2) {
        mi_estimate_in_lanes::<GRAD>(self.model, self.sensor, self.positions, self.peers, self.scratch)
    }
}

#[inline(always)]
fn mi_estimate_in_lanes<const GRAD: bool>(
    model: &SensorModel,
    sensor: Vec2,
    positions: &[Vec2],
    peers: Option<&[f64]>,
    scratch: &mut Scratch,
) -> (f64, Vec2) {
    let m = positions.len();
    let w = 1.0 / m as f64;
    scratch.load(sensor, positions);
    let Scratch { xs, ys, los_x, los_y, range, inv_range, zeros, l, e, gx, gy, .. } = scratch;
    let along_excess = 1.0 / (model.sigma_d * model.sigma_d) - 1.0 / (model.sigma_b * model.sigma_b);
    let inv_range_var = 1.0 / (model.sigma_d * model.sigma_d);
    let inv_across_var = 1.0 / (model.sigma_b * model.sigma_b);
    // MI = -w sum_a ln(w sum_a): the logarithm of the sums' product (each sum is in [1, M], so a
    // running product is safe until it passes 1e250), one ln per evaluation, not M.
    let (mut ln_sums, mut product) = (0.0, 1.0);
    let mut grad = Vec2::zeros();
    for a in 0..m {
        let peer_row = peers.map_or(&zeros[..], |p| &p[a * m..(a + 1) * m]);
        match model.kind {
            SensorKind::Position => {
                let (xa, ya) = (xs[a], ys[a]);
                let pair = |xb: f64, yb: f64, ex: f64, ey: f64, pb: f64| {
                    let (rx, ry) = (xa - xb, ya - yb);
                    let along = ex * rx + ey * ry;
                    let spread = (rx * rx + ry * ry) * inv_across_var;
                    (rx, ry, along, -0.5 * (spread + along_excess * along * along) + pb)
                };
                let geometry = xs.iter().zip(ys.iter()).zip(los_x.iter()).zip(los_y.iter());
                if GRAD {
                    let pairs = l.iter_mut().zip(gx.iter_mut()).zip(gy.iter_mut()).zip(peer_row);
                    for ((((lb, gxb), gyb), &pb), ((((&xb, &yb), &ex), &ey), &inv)) in
                        pairs.zip(geometry.zip(inv_range.iter()))
                    {
                        let (rx, ry, along, lp) = pair(xb, yb, ex, ey, pb);
                        *lb = lp;
                        let f = along_excess * along * inv;
                        *gxb = (rx - ex * along) * f;
                        *gyb = (ry - ey * along) * f;
                    }
                } else {
                    // Its own loop: with the gradients' arrays in the zip, unwritten, it ran scalar.
                    for ((lb, &pb), (((&xb, &yb), &ex), &ey)) in l.iter_mut().zip(peer_row).zip(geometry) {
                        *lb = pair(xb, yb, ex, ey, pb).3;
                    }
                }
            }
            SensorKind::Range => {
                let (ra, exa, eya) = (range[a], los_x[a], los_y[a]);
                if GRAD {
                    let pairs = l.iter_mut().zip(gx.iter_mut()).zip(gy.iter_mut()).zip(peer_row);
                    for ((((lb, gxb), gyb), &pb), ((&rb, &ex), &ey)) in
                        pairs.zip(range.iter().zip(los_x.iter()).zip(los_y.iter()))
                    {
                        let r = ra - rb;
                        *lb = -0.5 * r * r * inv_range_var + pb;
                        let f = -r * inv_range_var;
                        *gxb = (ex - exa) * f;
                        *gyb = (ey - eya) * f;
                    }
                } else {
                    for ((lb, &pb), &rb) in l.iter_mut().zip(peer_row).zip(range.iter()) {
                        let r = ra - rb;
                        *lb = -0.5 * r * r * inv_range_var + pb;
                    }
                }
            }
        }
        // The exponentials in a loop of their own (with the pair terms, the loop ran out of
        // registers). Terms below e^-40 cannot change a sum of at least 1 in f64. The lean
        // exponential: 1e-11 is far below what a plan can tell apart, and it has 27 operations
        // where the exact one has 38 (the loop was 60 % of a plan).
        for (eb, &lb) in e.iter_mut().zip(l.iter()) {
            *eb = if lb > -40.0 { exp_nonpositive_lean(lb) } else { 0.0 };
        }
        // The sum over b, and the softmax-weighted gradient.
        let (sum, g) = weighted_sums::<GRAD>(e, gx, gy);
        product *= sum;
        if product > 1e250 {
            ln_sums += ln_positive(product);
            product = 1.0;
        }
        if GRAD {
            grad -= g * (w / sum);
        }
    }
    let mi = -w * (ln_sums + ln_positive(product)) - ln_positive(w);
    (mi, grad)
}

/// `sum_b e_b` and (with `GRAD`) `sum_b e_b (gx_b, gy_b)`, in four running sums each so the
/// additions overlap (and vectorise) instead of waiting on one another; the same order always.
#[inline(always)]
fn weighted_sums<const GRAD: bool>(e: &[f64], gx: &[f64], gy: &[f64]) -> (f64, Vec2) {
    const LANES: usize = 4;
    let (mut s, mut sx, mut sy) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
    let chunks = e.chunks_exact(LANES).zip(gx.chunks_exact(LANES)).zip(gy.chunks_exact(LANES));
    for ((ec, xc), yc) in chunks {
        for i in 0..LANES {
            s[i] += ec[i];
            if GRAD {
                sx[i] += xc[i] * ec[i];
                sy[i] += yc[i] * ec[i];
            }
        }
    }
    let tail = e.len() - e.len() % LANES;
    for b in tail..e.len() {
        s[0] += e[b];
        if GRAD {
            sx[0] += gx[b] * e[b];
            sy[0] += gy[b] * e[b];
        }
    }
    let total = |v: [f64; LANES]| (v[0] + v[1]) + (v[2] + v[3]);
    (total(s), if GRAD { Vec2::new(total(sx), total(sy)) } else { Vec2::zeros() })
}

/// The MI of a reading that comes only when the obstacle is in view, as the
/// planner values it: `q I`, the MI of a reading of every hypothesis times the
/// fraction `q` in view (the chance that a reading comes at all). Each
/// hypothesis counts as in view by a smooth step over the last tenth of the
/// range, so the plan's cost stays differentiable as hypotheses pass the edge
/// (a hard edge made the barrier's line search backtrack to nothing). With
/// occlusion, a hypothesis behind a shape of `map` is out of view; that edge
/// is hard (its gradient is not followed: the line search sees the values).
/// Returns `q I`, its gradient, and `q` with its gradient.
fn mi_in_view<const GRAD: bool>(
    model: &SensorModel,
    fov: &FieldOfView,
    map: &Geometry,
    sensor: Vec2,
    positions: &[Vec2],
    peers: Option<&[f64]>,
    scratch: &mut Scratch,
) -> (f64, Vec2, (f64, Vec2)) {
    let band = 0.1 * fov.range_m;
    let (mut q, mut dq) = (0.0, Vec2::zeros());
    // Only the shapes near the sight lines are tested, hypothesis by hypothesis (with 20 walls,
    // the test of every shape took a third of a plan).
    let mut hidden = std::mem::take(&mut scratch.hidden);
    hidden.clear();
    hidden.resize(positions.len(), false);
    if fov.occlusion {
        for shape in map.in_the_way(sensor, positions) {
            shape.hides(sensor, positions, &mut hidden);
        }
    }
    for x in positions.iter().zip(&hidden).filter(|(_, h)| !**h).map(|(x, _)| x) {
        if fov.unlimited() {
            q += 1.0;
            continue;
        }
        let d = sensor - x;
        let r = d.norm();
        // 1 inside range - band, 0 beyond range, smoothstep between.
        let t = ((fov.range_m - r) / band).clamp(0.0, 1.0);
        q += t * t * (3.0 - 2.0 * t);
        if GRAD && t > 0.0 && t < 1.0 && r > 0.0 {
            dq -= d * (6.0 * t * (1.0 - t) / (band * r));
        }
    }
    scratch.hidden = hidden;
    let w = 1.0 / positions.len() as f64;
    let (q, dq) = (q * w, dq * w);
    if q == 0.0 {
        return (0.0, Vec2::zeros(), (q, dq));
    }
    let (mi, g) = mi_estimate::<GRAD>(model, sensor, positions, peers, scratch);
    if q == 1.0 {
        return (mi, g, (q, dq));
    }
    (q * mi, g * q + dq * mi, (q, dq))
}

/// The information a reading gives about whether a track exists, nats: the
/// mutual information between the track's existence (probability `r`) and
/// whether a sensor that detects it with probability `p_d` reads it,
/// `h(r p_d) - r h(p_d)` with `h` the binary entropy. Near 0 for a track
/// whose existence is settled either way.
pub fn existence_information(r: f64, p_d: f64) -> f64 {
    let h = |x: f64| if x <= 0.0 || x >= 1.0 { 0.0 } else { -x * ln(x) - (1.0 - x) * ln(1.0 - x) };
    (h(r * p_d) - r * h(p_d)).max(0.0)
}

/// The last MI evaluated at one horizon step: the barrier method asks for the
/// value and the gradient at the same point several times (the merit after a
/// step, the Newton system, Boyd's start), and each costs O(M^2).
#[derive(Debug, Clone, Copy)]
struct Memo {
    at: [u64; 2],
    value: f64,
    gradient: Option<Vec2>,
}

impl Memo {
    fn holds(&self, p: Vec2) -> bool {
        self.at == [p.x.to_bits(), p.y.to_bits()]
    }
}

/// One obstacle's terms of the information cost.
struct Target {
    /// `positions[k-1]`: hypotheses at horizon step k.
    positions: Vec<Vec<Vec2>>,
    /// `peers[k-1]`: the other robots' log-densities at step k (joint planning), if any.
    peers: Vec<Option<Vec<f64>>>,
    /// `memo[k-1]`: the last evaluation at step k.
    memo: Vec<Option<Memo>>,
    /// What its information counts for (`None`: 1, its MI as it is).
    weight: Option<f64>,
    /// A track's existence information per reading in view (nats,
    /// [`existence_information`]), counted at each horizon step times the
    /// fraction of its hypotheses in view; `None` for a labelled obstacle.
    existence: Option<f64>,
}

impl Target {
    /// The terms of hypotheses `positions[k-1]` and peers' log-densities `peers[k-1]` at each step k.
    fn new(positions: Vec<Vec<Vec2>>, peers: Vec<Option<Vec<f64>>>) -> Self {
        let n = positions.len();
        Target { positions, peers, memo: vec![None; n], weight: None, existence: None }
    }
}

/// Stage cost `-sum_j I_k^j(p_k)`: the MI of the reading of each obstacle j
/// (independent targets), its particles forecast k steps by the obstacle model.
struct InformationCost<'a> {
    model: &'a SensorModel,
    fov: FieldOfView,
    /// The map that hides hypotheses from the sensor (with `fov.occlusion`).
    map: &'a Geometry,
    targets: RefCell<Vec<Target>>,
    scratch: RefCell<Scratch>,
}

impl<'a> InformationCost<'a> {
    /// The cost of `targets` (one per obstacle) for a sensor `model` that reads what `fov` lets it
    /// past `map`.
    fn new(model: &'a SensorModel, fov: FieldOfView, map: &'a Geometry, targets: Vec<Target>) -> Self {
        InformationCost { model, fov, map, targets: RefCell::new(targets), scratch: RefCell::default() }
    }

    /// The summed MI at step k and position p, with the gradient when `GRAD`.
    /// Summed from the first target on (not from zero), so one obstacle gives
    /// its own MI's bits. With `AHEAD`, a term not yet known is evaluated with
    /// its gradient even when only the value is asked for: the line search asks
    /// for values at the point the next Newton step then wants the gradient of
    /// (and the value is the same bits either way).
    fn mi<const GRAD: bool, const AHEAD: bool>(&self, k: usize, p: Vec2) -> (f64, Option<Vec2>) {
        let mut targets = self.targets.borrow_mut();
        let scratch = &mut self.scratch.borrow_mut();
        let mut total: Option<(f64, Option<Vec2>)> = None;
        for t in targets.iter_mut() {
            let term = match t.memo[k - 1].filter(|m| m.holds(p) && (!GRAD || m.gradient.is_some())) {
                Some(hit) => (hit.value, hit.gradient),
                None => {
                    let (ps, peers) = (&t.positions[k - 1], t.peers[k - 1].as_deref());
                    let open = self.fov.unlimited() && (!self.fov.occlusion || self.map.is_empty());
                    let (value, g, view) = match (open, GRAD || AHEAD) {
                        (true, true) => {
                            let (v, g) = mi_estimate::<true>(self.model, p, ps, peers, scratch);
                            (v, g, (1.0, Vec2::zeros()))
                        }
                        (true, false) => {
                            let (v, g) = mi_estimate::<false>(self.model, p, ps, peers, scratch);
                            (v, g, (1.0, Vec2::zeros()))
                        }
                        (false, true) => mi_in_view::<true>(self.model, &self.fov, self.map, p, ps, peers, scratch),
                        (false, false) => mi_in_view::<false>(self.model, &self.fov, self.map, p, ps, peers, scratch),
                    };
                    // The weight is the MI's; the existence information (a track's) is added after it.
                    let (value, g) = match t.weight {
                        Some(w) => (w * value, g * w),
                        None => (value, g),
                    };
                    let (value, g) = match t.existence {
                        Some(e) => (value + e * view.0, g + view.1 * e),
                        None => (value, g),
                    };
                    let gradient = (GRAD || AHEAD).then_some(g);
                    t.memo[k - 1] = Some(Memo { at: [p.x.to_bits(), p.y.to_bits()], value, gradient });
                    (value, gradient)
                }
            };
            let term = (term.0, term.1.filter(|_| GRAD));
            total = Some(match total {
                None => term,
                Some((v, g)) => (v + term.0, g.zip(term.1).map(|(a, b)| a + b)),
            });
        }
        total.unwrap_or((0.0, GRAD.then(Vec2::zeros)))
    }
}

impl InformationCost<'_> {
    /// [`StageCost::value`] without the gradient ahead: for ranking the starts, most of
    /// which are never stepped from.
    fn value_alone(&self, k: usize, p: Vec2) -> f64 {
        -self.mi::<false, false>(k, p).0
    }
}

impl StageCost for InformationCost<'_> {
    fn value(&self, k: usize, p: Vec2) -> f64 {
        -self.mi::<false, true>(k, p).0
    }
    fn gradient(&self, k: usize, p: Vec2) -> (Vec2, Mat2) {
        let g = self.mi::<true, true>(k, p).1.unwrap_or_else(Vec2::zeros);
        // The MI Hessian is indefinite; a proximal term scaled to the gradient
        // makes one Newton step move a planned position about MI_STEP_LENGTH.
        let curvature = (g.norm() / MI_STEP_LENGTH).max(1e-9);
        (-g, Mat2::identity() * curvature)
    }
}

/// An observation robot's planner: maximises the summed MI of its future
/// measurements subject to the same constraints as the main robot.
#[derive(Debug, Clone)]
pub struct InformationPlanner {
    solver: BarrierSolver,
    model: SensorModel,
    fov: FieldOfView,
    mi_particles: usize,
    warm: Option<Vec<Vec2>>,
}

/// Horizon steps between the MI evaluations that rank the starting plans.
const RANK_STRIDE: usize = 4;

/// Length (m) one proximal Newton step moves a planned position, before the
/// barrier and the line search shorten it.
const MI_STEP_LENGTH: f64 = 10.0;

impl InformationPlanner {
    /// A planner using `mi_particles` hypotheses and at most `max_iterations` Newton steps,
    /// for a sensor `model` that reads what `fov` lets it.
    pub fn new(model: SensorModel, fov: FieldOfView, mi_particles: usize, max_iterations: usize) -> Self {
        Self::with_settings(model, fov, mi_particles, Self::settings_for(max_iterations))
    }

    /// The barrier method's settings of a planner capped at `max_iterations` Newton steps.
    pub fn settings_for(max_iterations: usize) -> BarrierSettings {
        BarrierSettings { max_newton_iterations: max_iterations, gap_tolerance: 1e-4, mu: 10.0, passing_classes: false }
    }

    /// [`InformationPlanner::new`] with the barrier method's `settings` given whole.
    pub fn with_settings(model: SensorModel, fov: FieldOfView, mi_particles: usize, settings: BarrierSettings) -> Self {
        InformationPlanner { solver: BarrierSolver::new(settings), model, fov, mi_particles, warm: None }
    }

    /// Particles used for MI (a subsample chosen by the caller).
    pub fn mi_particles(&self) -> usize {
        self.mi_particles
    }

    /// The sensor it plans for.
    pub fn model(&self) -> SensorModel {
        self.model
    }

    /// What that sensor reads.
    pub fn field_of_view(&self) -> FieldOfView {
        self.fov
    }

    /// Its barrier method's settings (the Newton cap is `planner.max_iterations`).
    pub fn settings(&self) -> BarrierSettings {
        self.solver.settings
    }

    /// The start the next plan is offered: the last plan shifted by one step, if any.
    pub fn warm_start(&self) -> Option<&[Vec2]> {
        self.warm.as_deref()
    }

    /// Offers `warm` as the next plan's start (an instance taken out of a run).
    pub fn set_warm_start(&mut self, warm: Option<Vec<Vec2>>) {
        self.warm = warm;
    }

    /// Plans from `targets`: for each obstacle seen, equally weighted
    /// hypotheses of its state. Starts from the best of the shifted previous
    /// plan and a fan of constant-heading manoeuvres, then climbs the summed
    /// MI with the barrier method, each obstacle's weighted by `weights[j]` when
    /// given. `peers[r]` is robot r's sensor and, at
    /// `[k-1]`, where it will measure at horizon step k (empty: plan alone).
    pub fn plan(
        &mut self,
        prob: &MpcProblem,
        targets: &[Vec<State>],
        weights: Option<&[f64]>,
        peers: &[(SensorModel, Vec<Vec2>)],
    ) -> MpcSolution {
        self.plan_tracks(prob, targets, weights, None, peers)
    }

    /// [`InformationPlanner::plan`] for tracks: each target's `existence[j]`
    /// information per reading in view (nats, [`existence_information`]) is
    /// counted at every horizon step as well, times the fraction of its
    /// hypotheses in view there.
    pub fn plan_tracks(
        &mut self,
        prob: &MpcProblem,
        targets: &[Vec<State>],
        weights: Option<&[f64]>,
        existence: Option<&[f64]>,
        peers: &[(SensorModel, Vec<Vec2>)],
    ) -> MpcSolution {
        let n = prob.horizon();
        let terms = targets
            .iter()
            .map(|hypotheses| {
                let positions: Vec<Vec<Vec2>> = (1..=n)
                    .map(|k| hypotheses.iter().map(|s| ObstacleModel::forecast_position(s, k, prob.dt)).collect())
                    .collect();
                let peer_terms = (1..=n)
                    .map(|k| {
                        let at: Vec<(SensorModel, Vec2)> = peers
                            .iter()
                            .filter_map(|(model, r)| r.get(k - 1).or(r.last()).map(|&q| (*model, q)))
                            .collect();
                        (!at.is_empty()).then(|| peer_log_densities(&at, &positions[k - 1]))
                    })
                    .collect();
                Target::new(positions, peer_terms)
            })
            .enumerate()
            .map(|(j, t)| Target {
                weight: weights.and_then(|w| w.get(j).copied()),
                existence: existence.and_then(|e| e.get(j).copied()),
                ..t
            })
            .collect();
        let cost = InformationCost::new(&self.model, self.fov, &prob.map, terms);
        let mut candidates: Vec<Vec<Vec2>> = Vec::new();
        if let Some(w) = &self.warm {
            candidates.push(w.clone());
        }
        for h in 0..8 {
            let th = h as f64 * std::f64::consts::FRAC_PI_4;
            candidates.push(prob.steer(Vec2::new(cos(th), sin(th)) * (0.9 * prob.v_max)));
        }
        candidates.push(prob.steer(Vec2::zeros()));
        // The starts are ranked by the MI at every RANK_STRIDE-th horizon step and the last: a
        // start only has to be good enough for the Newton iterations to take over, and ranking
        // at every step was 45 % of a plan's MI evaluations.
        let best = candidates
            .iter()
            .filter(|u| prob.max_violation(u) == 0.0)
            .map(|u| {
                let (ps, _) = prob.rollout(u);
                let f: f64 = (1..=ps.len())
                    .filter(|&k| k % RANK_STRIDE == 0 || k == ps.len())
                    .map(|k| cost.value_alone(k, ps[k - 1]))
                    .sum();
                (f, u)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, u)| u.clone());
        let sol = solve_multi_start(&self.solver, prob, &cost, best.as_deref().or(self.warm.as_deref()));
        self.warm = Some(crate::mpc::shift(&sol.controls));
        sol
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_common::math::exp_nonpositive;

    fn cloud_elongated_along_y() -> Vec<Vec2> {
        // Uncertain across the x axis (as seen by a sensor far out on +x).
        (0..20).map(|i| Vec2::new(0.3 * ((i % 3) as f64 - 1.0), (i as f64 - 9.5) * 1.5)).collect()
    }

    #[test]
    fn mi_is_higher_across_the_line_of_sight_than_along_it() {
        let model = SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 };
        let cloud = cloud_elongated_along_y();
        // Looking along y (the long axis) resolves it; looking along x does not.
        let (across, _) = mutual_information(&model, Vec2::new(0.0, 60.0), &cloud);
        let (along, _) = mutual_information(&model, Vec2::new(60.0, 0.0), &cloud);
        assert!(across > along + 0.5, "across {across} along {along}");
        assert!(along >= 0.0 && across <= ln(20.0f64) + 1e-9);
    }

    #[test]
    fn a_reading_tells_most_of_a_track_whose_existence_is_in_doubt() {
        // h(0.45) - 0.5 h(0.9), nats.
        let h = |x: f64| -x * ln(x) - (1.0 - x) * ln(1.0 - x);
        assert!((existence_information(0.5, 0.9) - (h(0.45) - 0.5 * h(0.9))).abs() < 1e-15);
        assert_eq!(existence_information(0.0, 0.9), 0.0);
        assert!(existence_information(0.999, 0.9) < 0.003, "a settled track tells little");
        assert!(existence_information(0.3, 0.9) > existence_information(0.9, 0.9));
        // A sensor that always detects resolves it fully: the existence's entropy h(r).
        assert!((existence_information(0.3, 1.0) - h(0.3)).abs() < 1e-15);
    }

    /// The MI and its gradient of `mi_in_view`, without the fraction in view.
    fn two((mi, g, _): (f64, Vec2, (f64, Vec2))) -> (f64, Vec2) {
        (mi, g)
    }

    #[test]
    fn mi_in_view_counts_only_what_the_sensor_sees() {
        let model = SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 };
        let cloud = cloud_elongated_along_y();
        let sensor = Vec2::new(0.0, 60.0);
        let mut scratch = Scratch::default();
        let all = mi_estimate::<true>(&model, sensor, &cloud, None, &mut scratch);
        // Everything in view: the unlimited estimate, bit for bit; nothing in view: no information.
        let open = Geometry::default();
        let wide = FieldOfView { range_m: 1000.0, occlusion: false };
        assert_eq!(two(mi_in_view::<true>(&model, &wide, &open, sensor, &cloud, None, &mut scratch)), all);
        let blind = FieldOfView { range_m: 5.0, occlusion: false };
        assert_eq!(
            two(mi_in_view::<true>(&model, &blind, &open, sensor, &cloud, None, &mut scratch)),
            (0.0, Vec2::zeros())
        );
        // Half in view: less than all of it, and its gradient is the value's.
        let half = FieldOfView { range_m: 60.0, occlusion: false };
        let (mi, g) = two(mi_in_view::<true>(&model, &half, &open, sensor, &cloud, None, &mut scratch));
        assert!(mi > 0.0 && mi < all.0, "{mi} {}", all.0);
        let h = 1e-6;
        for e in [Vec2::x(), Vec2::y()] {
            let f =
                |p: Vec2| two(mi_in_view::<false>(&model, &half, &open, p, &cloud, None, &mut Scratch::default())).0;
            let numeric = (f(sensor + e * h) - f(sensor - e * h)) / (2.0 * h);
            assert!((numeric - g.dot(&e)).abs() < 1e-5 * (1.0 + numeric.abs()), "{numeric} {}", g.dot(&e));
        }
        // Behind a wall, with occlusion: nothing; a wall hiding the far end of the cloud: a part.
        let shape = |x0: f64, x1: f64| swarm_common::map::Shape::wall(Vec2::new(x0, 30.0), Vec2::new(x1, 30.0), 0.0);
        let wall = Geometry { shapes: vec![shape(-5.0, 5.0).unwrap()], clearance: 1.0 };
        let sighted = FieldOfView { range_m: 0.0, occlusion: true };
        assert_eq!(
            two(mi_in_view::<true>(&model, &sighted, &wall, sensor, &cloud, None, &mut scratch)),
            (0.0, Vec2::zeros())
        );
        let blind_wall = FieldOfView { occlusion: false, ..sighted };
        assert_eq!(two(mi_in_view::<true>(&model, &blind_wall, &wall, sensor, &cloud, None, &mut scratch)), all);
        let part = Geometry { shapes: vec![shape(0.05, 5.0).unwrap()], ..wall };
        let (mi, _) = two(mi_in_view::<true>(&model, &sighted, &part, sensor, &cloud, None, &mut scratch));
        assert!(mi > 0.0 && mi < all.0, "{mi} {}", all.0);
    }

    #[test]
    fn value_only_mi_is_the_same_number_as_the_mi_with_its_gradient() {
        let cloud = cloud_elongated_along_y();
        for kind in [SensorKind::Position, SensorKind::Range] {
            let model = SensorModel { kind, sigma_d: 1.0, sigma_b: 10.0 };
            let peer = peer_log_densities(&[(model, Vec2::new(30.0, 30.0))], &cloud);
            for sensor in [Vec2::new(0.0, 60.0), Vec2::new(41.0, -7.0)] {
                for peers in [None, Some(peer.as_slice())] {
                    let with = mutual_information_with(&model, sensor, &cloud, peers).0;
                    assert_eq!(mutual_information_value(&model, sensor, &cloud, peers), with, "{kind:?} at {sensor}");
                }
            }
        }
    }

    /// The estimator written directly from [`SensorModel::pair_log_density_with`].
    fn mi_reference(model: &SensorModel, sensor: Vec2, positions: &[Vec2], peers: Option<&[f64]>) -> (f64, Vec2) {
        let m = positions.len();
        let w = 1.0 / m as f64;
        let sights: Vec<Sight> = positions.iter().map(|&x| Sight::new(sensor, x)).collect();
        let (mut mi, mut grad) = (0.0, Vec2::zeros());
        for a in 0..m {
            let ls: Vec<(f64, Vec2)> = (0..m)
                .map(|b| {
                    let (l, g) = model.pair_log_density_with(positions[a], &sights[a], positions[b], &sights[b]);
                    (l + peers.map_or(0.0, |p| p[a * m + b]), g)
                })
                .collect();
            let max = ls.iter().fold(f64::NEG_INFINITY, |m, l| m.max(l.0));
            let (mut sum, mut g) = (0.0, Vec2::zeros());
            for (l, gl) in ls.into_iter().filter(|(l, _)| l - max > -40.0) {
                let e = exp_nonpositive(l - max);
                sum += e;
                g += gl * e;
            }
            mi -= w * (ln(w * sum) + max);
            grad -= g * (w / sum);
        }
        (mi, grad)
    }

    #[test]
    fn the_array_kernel_gives_the_pair_terms_estimate_and_gradient() {
        let cloud = cloud_elongated_along_y();
        for kind in [SensorKind::Position, SensorKind::Range] {
            let model = SensorModel { kind, sigma_d: 1.0, sigma_b: 10.0 };
            let peer = peer_log_densities(&[(model, Vec2::new(30.0, 30.0)), (model, Vec2::new(-5.0, 40.0))], &cloud);
            for sensor in [Vec2::new(0.0, 60.0), Vec2::new(41.0, -7.0), Vec2::new(0.3, 1.5)] {
                for peers in [None, Some(peer.as_slice())] {
                    let (mi, g) = mutual_information_with(&model, sensor, &cloud, peers);
                    let (want, want_g) = mi_reference(&model, sensor, &cloud, peers);
                    // The kernel sums in another order (one ln of a product; four running sums),
                    // multiplies by reciprocals and takes the lean exponential (each term within
                    // 1e-11 of its own, so each row's sum, its log and its softmax weights are
                    // within 1e-11 and 2e-11): the same estimate to that.
                    assert!((mi - want).abs() < 1e-11 * want.abs().max(1.0), "{kind:?} at {sensor}: {mi} vs {want}");
                    let scale = want_g.norm().max(1e-3);
                    assert!((g - want_g).norm() < 2e-11 * scale, "{kind:?} at {sensor}: {g} vs {want_g}");
                }
            }
        }
    }

    #[test]
    fn range_mi_prefers_looking_along_the_spread() {
        let model = SensorModel { kind: SensorKind::Range, sigma_d: 1.0, sigma_b: 10.0 };
        let cloud = cloud_elongated_along_y();
        let (end_on, _) = mutual_information(&model, Vec2::new(0.0, 60.0), &cloud);
        let (side_on, _) = mutual_information(&model, Vec2::new(60.0, 0.0), &cloud);
        assert!(end_on > side_on, "{end_on} vs {side_on}");
    }

    #[test]
    fn joint_mi_rewards_a_view_the_peers_do_not_have() {
        let model = SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 };
        // A 5 x 4 grid 3 m apart: uncertain in both directions.
        let cloud: Vec<Vec2> =
            (0..20).map(|i| Vec2::new(((i % 5) as f64 - 2.0) * 3.0, ((i / 5) as f64 - 1.5) * 3.0)).collect();
        // A peer already looks along y.
        let peer = peer_log_densities(&[(model, Vec2::new(0.0, 60.0))], &cloud);
        let same = mutual_information_with(&model, Vec2::new(0.0, 60.0), &cloud, Some(&peer)).0;
        let other = mutual_information_with(&model, Vec2::new(60.0, 0.0), &cloud, Some(&peer)).0;
        assert!(other > same + 0.3, "joint MI: duplicate view {same}, complementary view {other}");
        // Alone, the two views are worth the same (the cloud is symmetric enough).
        let (a, b) = (
            mutual_information(&model, Vec2::new(0.0, 60.0), &cloud).0,
            mutual_information(&model, Vec2::new(60.0, 0.0), &cloud).0,
        );
        assert!((a - b).abs() < 0.5 * (other - same), "{a} vs {b}");
        // The gradient with peers still matches finite differences.
        let s = Vec2::new(30.0, 25.0);
        let (_, g) = mutual_information_with(&model, s, &cloud, Some(&peer));
        let h = 1e-5;
        for i in 0..2 {
            let mut e = Vec2::zeros();
            e[i] = h;
            let fd = (mutual_information_with(&model, s + e, &cloud, Some(&peer)).0
                - mutual_information_with(&model, s - e, &cloud, Some(&peer)).0)
                / (2.0 * h);
            assert!((fd - g[i]).abs() < 1e-6 + 1e-4 * fd.abs(), "{fd} vs {}", g[i]);
        }
    }

    #[test]
    fn mi_gradient_matches_finite_differences() {
        for kind in [SensorKind::Position, SensorKind::Range] {
            let model = SensorModel { kind, sigma_d: 1.0, sigma_b: 10.0 };
            let cloud = cloud_elongated_along_y();
            let s = Vec2::new(30.0, 25.0);
            let (_, g) = mutual_information(&model, s, &cloud);
            let h = 1e-5;
            for i in 0..2 {
                let mut e = Vec2::zeros();
                e[i] = h;
                let fd = (mutual_information(&model, s + e, &cloud).0 - mutual_information(&model, s - e, &cloud).0)
                    / (2.0 * h);
                assert!((fd - g[i]).abs() < 1e-6 + 1e-4 * fd.abs(), "{kind:?}: {fd} vs {}", g[i]);
            }
        }
    }

    #[test]
    fn planner_moves_towards_more_information_and_stays_feasible() {
        use crate::mpc::ObstaclePrediction;
        let model = SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 };
        let hyp: Vec<State> = cloud_elongated_along_y().iter().map(|p| [p.x, p.y, 0.0, 0.0]).collect();
        // Observer starts on the x axis (bad view) at 40 m.
        let prob = MpcProblem {
            horizon: 20,
            dt: 0.1,
            safe_distance: 10.0,
            margin: crate::mpc::Margin::Sigma { alpha: 1.0 },
            v_max: 40.0,
            a_max: 40.0,
            position: Vec2::new(40.0, 0.0),
            velocity: Vec2::zeros(),
            obstacle: (0..20)
                .map(|_| ObstaclePrediction { mean: Vec2::zeros(), cov: Mat2::identity() * 4.0 })
                .collect(),
            others: Vec::new(),
            map: Default::default(),
        };
        let mut planner = InformationPlanner::new(model, FieldOfView::default(), 20, 30);
        let sol = planner.plan(&prob, std::slice::from_ref(&hyp), None, &[]);
        assert_eq!(sol.max_violation, 0.0);
        let first = mutual_information(&model, prob.position, &cloud_elongated_along_y()).0;
        let last = mutual_information(&model, *sol.positions.last().unwrap(), &cloud_elongated_along_y()).0;
        assert!(last > first + 0.3, "MI {first} -> {last}");
    }
}
