//! The Newton system of the barrier merit, stage by stage, and its solution
//! by a Riccati recursion on the double integrator.

use super::barrier::BarrierSolver;
use super::phases::{Instance, Linearisation, Phase};
use nalgebra::DVector;
use swarm_common::{Mat2, Vec2};

impl BarrierSolver {
    /// Gradient and Gauss-Newton Hessian of `t * objective + barrier` with
    /// respect to `(u, [s])`, kept stage by stage ([`NewtonSystem`]); the
    /// gradient is also assembled in u through the affine map u -> (p, v).
    pub(super) fn newton_system(
        &self,
        inst: &Instance,
        phase: Phase,
        lin: &Linearisation,
        u: &[Vec2],
        t: f64,
    ) -> NewtonSystem {
        let (prob, cost) = (inst.prob, inst.cost);
        let n = u.len();
        let dt = prob.dt;
        let Linearisation { ps, vs, c, stage_grad } = lin;
        let vl2 = Self::speed_limit(prob).powi(2);
        let al2 = prob.a_max.powi(2);
        let one = phase.has_slack();
        let cost_weight = phase.cost_weight();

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
            if let Some(w) = cost_weight {
                // w = 1 outside Phase I: the same bits as `g * t`.
                let (g, h) = cost.gradient(k, p);
                gp[k] += g * (t * w);
                wp[k] += h * (t * w);
            }
            for j in 0..inst.constraints.len() {
                let (g, hs) = stage_grad[j * n + k - 1];
                let fneg = -c.stage[j * n + k - 1];
                gp[k] += g / fneg;
                wp[k] += g * g.transpose() / (fneg * fneg) + hs / fneg;
                if one {
                    let w = inst.slack_weight(j, k, n);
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

/// The Newton system stage by stage. The Gauss-Newton Hessian of
/// `t * objective + barrier` in the controls is `J^T W J + R`: `J` the
/// linear part of the affine map from the controls to the positions and
/// velocities, `W` block diagonal per step, `R` block diagonal per control.
/// So the Newton step is
/// an unconstrained linear-quadratic control problem on the double
/// integrator, solved by a Riccati recursion in O(N) 2x2-block operations
/// ([`Riccati`]) where a Cholesky of the dense u-space matrix took O(N^3).
pub(super) struct NewtonSystem {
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
    pub(super) grad: DVector<f64>,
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
pub(super) fn solve_newton(sys: &NewtonSystem) -> Option<DVector<f64>> {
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
