//! The stage constraints on the planned positions: the robust collision
//! constraint with the obstacle, and the half-planes: the corridors and hints
//! that find a start in one passing class, and the map's (`walls`).

use super::problem::{Margin, MpcProblem, ObstaclePrediction};
use super::robust::Encounter;
use swarm_common::{Mat2, Vec2};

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
    /// [`Self::value`] at every step k = 1..=ps.len() (`ps[k-1]`), appended
    /// to `out`, as [`Self::normalised_along`].
    fn value_along(&self, ps: &[Vec2], out: &mut Vec<f64>) {
        out.extend(ps.iter().enumerate().map(|(i, &p)| self.value(i + 1, p)));
    }
    /// [`Self::normalised`] at every step k = 1..=ps.len() (`ps[k-1]`),
    /// appended to `out`. One call per constraint where the barrier made one
    /// per step: each implementation's loop is its own, with the per-step
    /// arithmetic inlined (the same bits).
    fn normalised_along(&self, ps: &[Vec2], out: &mut Vec<f64>) {
        out.extend(ps.iter().enumerate().map(|(i, &p)| self.normalised(i + 1, p)));
    }
    /// [`Self::shortfall`] along `ps`, as [`Self::normalised_along`].
    fn shortfall_along(&self, ps: &[Vec2], out: &mut Vec<f64>) {
        out.extend(ps.iter().enumerate().map(|(i, &p)| self.shortfall(i + 1, p)));
    }
    /// [`Self::normalised_with_gradient`] along `ps`: the values appended to
    /// `values`, the gradients and Hessian parts to `gradients`.
    fn normalised_with_gradient_along(&self, ps: &[Vec2], values: &mut Vec<f64>, gradients: &mut Vec<(Vec2, Mat2)>) {
        for (i, &p) in ps.iter().enumerate() {
            let (v, g, h) = self.normalised_with_gradient(i + 1, p);
            values.push(v);
            gradients.push((g, h));
        }
    }
    /// [`Self::shortfall_with_gradient`] along `ps`, with a zero Hessian part
    /// (Gauss-Newton), as [`Self::normalised_with_gradient_along`].
    fn shortfall_with_gradient_along(&self, ps: &[Vec2], values: &mut Vec<f64>, gradients: &mut Vec<(Vec2, Mat2)>) {
        for (i, &p) in ps.iter().enumerate() {
            let (v, g) = self.shortfall_with_gradient(i + 1, p);
            values.push(v);
            gradients.push((g, Mat2::zeros()));
        }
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
    /// The collision constraint of `prob` with its (passing-class) obstacle.
    #[inline]
    pub fn of(prob: &'a MpcProblem) -> Self {
        let (alpha, chance_z) = Self::margin(prob);
        ObstacleCollision { obstacle: &prob.obstacle, safe_distance: prob.safe_distance, alpha, chance_z }
    }

    /// The collision constraint of `prob` with `prob.others[i]`.
    #[inline]
    pub fn of_other(prob: &'a MpcProblem, i: usize) -> Self {
        let (alpha, chance_z) = Self::margin(prob);
        let o = &prob.others[i];
        ObstacleCollision { obstacle: &o.forecast, safe_distance: o.safe_distance, alpha, chance_z }
    }

    /// alpha, and the chance margin's quantile: the risk is split evenly over
    /// the N steps and the K obstacles (Boole), `z = Phi^-1(1 - risk / (N K))`.
    #[inline]
    fn margin(prob: &MpcProblem) -> (f64, Option<f64>) {
        match prob.margin {
            Margin::Sigma { alpha } => (alpha, None),
            Margin::Chance { risk } => {
                let shares = (prob.horizon() * prob.obstacle_count()).max(1);
                (0.0, Some(swarm_common::stats::normal_quantile(1.0 - risk / shares as f64)))
            }
        }
    }

    /// The line from step k's forecast mean to `p`: `d`, `r = |d|` (m), the
    /// forecast's standard deviation along it `s = sqrt(d^T C d) / r` (m) and
    /// its gradient with respect to `p` (dimensionless).
    #[inline]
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
    #[inline]
    fn chance(&self, z: f64, k: usize, p: Vec2) -> (f64, Vec2) {
        let (d, r, sigma, dsigma) = self.spread_along(k, p);
        (self.safe_distance + z * sigma - r, dsigma * z - d / r)
    }

    /// The sigma margin's `g_k` (m^2, the same number as [`StageConstraint::value`]),
    /// its gradient with respect to the robot position, m, and the PSD part of
    /// its Hessian (the uncertainty term), dimensionless, from one `C d`.
    #[inline]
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
    #[inline]
    fn distance_shortfall(&self, k: usize, p: Vec2) -> f64 {
        let o = &self.obstacle[k - 1];
        let d = away(p, o.mean);
        let r = d.norm();
        let sigma = d.dot(&(o.cov * d)).max(0.0).sqrt() / r;
        let a = self.alpha;
        a * sigma + (a * a * sigma * sigma + self.safe_distance.powi(2)).sqrt() - r
    }

    /// Gradient of `psi_k` with respect to the robot position, dimensionless.
    #[inline]
    fn distance_shortfall_gradient(&self, k: usize, p: Vec2) -> Vec2 {
        let (d, r, sigma, dsigma) = self.spread_along(k, p);
        let a = self.alpha;
        let root = (a * a * sigma * sigma + self.safe_distance.powi(2)).sqrt();
        let dreq = a + a * a * sigma / root;
        dsigma * dreq - d / r
    }
}

impl StageConstraint for ObstacleCollision<'_> {
    #[inline]
    fn value(&self, k: usize, p: Vec2) -> f64 {
        if let Some(z) = self.chance_z {
            return self.chance(z, k, p).0;
        }
        let o = &self.obstacle[k - 1];
        let d = p - o.mean;
        let s = d.dot(&(o.cov * d)).max(0.0).sqrt();
        self.safe_distance.powi(2) - d.norm_squared() + 2.0 * self.alpha * s
    }
    #[inline]
    fn normalised(&self, k: usize, p: Vec2) -> f64 {
        if self.chance_z.is_some() {
            return self.value(k, p) / self.safe_distance;
        }
        self.value(k, p) / self.safe_distance.powi(2)
    }
    #[inline]
    fn normalised_gradient(&self, k: usize, p: Vec2) -> (Vec2, Mat2) {
        if let Some(z) = self.chance_z {
            // Gauss-Newton: the barrier's g g^T / f^2 term carries the curvature.
            return (self.chance(z, k, p).1 / self.safe_distance, Mat2::zeros());
        }
        let (_, g, h) = self.value_gradient(k, p);
        let d2 = self.safe_distance.powi(2);
        (g / d2, h / d2)
    }
    #[inline]
    fn shortfall(&self, k: usize, p: Vec2) -> f64 {
        if let Some(z) = self.chance_z {
            return self.chance(z, k, p).0 / self.safe_distance;
        }
        self.distance_shortfall(k, p) / self.safe_distance
    }
    #[inline]
    fn shortfall_gradient(&self, k: usize, p: Vec2) -> Vec2 {
        if let Some(z) = self.chance_z {
            return self.chance(z, k, p).1 / self.safe_distance;
        }
        self.distance_shortfall_gradient(k, p) / self.safe_distance
    }
    #[inline]
    fn normalised_with_gradient(&self, k: usize, p: Vec2) -> (f64, Vec2, Mat2) {
        if let Some(z) = self.chance_z {
            let (v, g) = self.chance(z, k, p);
            return (v / self.safe_distance, g / self.safe_distance, Mat2::zeros());
        }
        let (value, g, h) = self.value_gradient(k, p);
        let d2 = self.safe_distance.powi(2);
        (value / d2, g / d2, h / d2)
    }
    #[inline]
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

/// Half-planes on the planned positions, used only to find a start in one
/// passing class (Phase II drops them, and its barrier keeps the class): at
/// step k (1-based) with a plane `(mean, normal, offset)`, the robot lies at
/// least `offset` (m) from `mean` along the unit `normal`; a step without one
/// is unconstrained (a constant -1). Scaled by `scale` (m).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct HalfPlanes {
    planes: Vec<Option<(Vec2, Vec2, f64)>>,
    scale: f64,
}

impl HalfPlanes {
    /// At step k (1-based) the plane `planes[k-1]`, as `(point, normal, offset)`, scaled by `scale` (m).
    pub(super) fn new(planes: Vec<Option<(Vec2, Vec2, f64)>>, scale: f64) -> Self {
        HalfPlanes { planes, scale }
    }

    /// The corridor of `e`'s own class: along `e`'s offsets.
    pub(super) fn corridor_along(prob: &MpcProblem, e: &Encounter) -> Self {
        Self::corridor(prob, e.offsets.iter().copied(), e.left())
    }

    /// The corridor of the class other than `e`'s: `e`'s offsets mirrored
    /// across the line of the nominal relative motion through the obstacle.
    pub(super) fn corridor_opposite(prob: &MpcProblem, e: &Encounter) -> Self {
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
    pub(super) fn end_hints(prob: &MpcProblem, e: &Encounter) -> [Self; 2] {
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

/// `p - o`, nudged off zero so a direction exists.
fn away(p: Vec2, o: Vec2) -> Vec2 {
    let d = p - o;
    if d.norm() > 1e-9 { d } else { Vec2::new(1e-9, 0.0) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::testing::problem;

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
            // Along a whole plan, each step's bits as the step's own.
            let ps: Vec<Vec2> =
                (0..prob.horizon()).map(|i| Vec2::new(80.0 - 3.0 * i as f64, -15.0 + i as f64)).collect();
            let (mut values, mut shortfalls, mut raw) = (Vec::new(), Vec::new(), Vec::new());
            c.normalised_along(&ps, &mut values);
            c.value_along(&ps, &mut raw);
            c.shortfall_along(&ps, &mut shortfalls);
            let (mut fused, mut gradients) = (Vec::new(), Vec::new());
            c.normalised_with_gradient_along(&ps, &mut fused, &mut gradients);
            let (mut fused_shortfalls, mut shortfall_gradients) = (Vec::new(), Vec::new());
            c.shortfall_with_gradient_along(&ps, &mut fused_shortfalls, &mut shortfall_gradients);
            for (i, &p) in ps.iter().enumerate() {
                let k = i + 1;
                assert_eq!(raw[i].to_bits(), c.value(k, p).to_bits(), "{margin:?} k {k}: value along");
                let (v, g, h) = c.normalised_with_gradient(k, p);
                assert_eq!([values[i], fused[i]].map(f64::to_bits), [v.to_bits(); 2], "{margin:?} k {k}: along");
                assert_eq!((bits(gradients[i].0), mat(gradients[i].1)), (bits(g), mat(h)), "{margin:?} k {k}");
                let (v, g) = c.shortfall_with_gradient(k, p);
                assert_eq!(
                    [shortfalls[i], fused_shortfalls[i]].map(f64::to_bits),
                    [v.to_bits(); 2],
                    "{margin:?} k {k}"
                );
                assert_eq!(
                    (bits(shortfall_gradients[i].0), mat(shortfall_gradients[i].1)),
                    (bits(g), mat(Mat2::zeros()))
                );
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
}
