//! Multi-target evaluation: the optimal assignment between two sets of points
//! and the OSPA and GOSPA distances built on it. These are the yardsticks of
//! multi-target tracking: a set of estimated obstacles against the true set,
//! counting misplaced, missed and false ones in one number (m).
//!
//! - OSPA (Schuhmacher, Vo and Vo 2008): for |X| = m <= |Y| = n,
//!   `( (min_pi sum_i min(d(x_i, y_pi(i)), c)^p + c^p (n - m)) / n )^(1/p)`.
//! - GOSPA with alpha = 2 (Rahmathullah, Garcia-Fernandez and Svensson 2017):
//!   `( min_pi sum_i min(d, c)^p + c^p / 2 (n - m) )^(1/p)`, which splits into
//!   localisation (pairs nearer than c), missed and false targets.

use crate::Vec2;
use crate::math::powf;

/// The assignment of each row of the `rows x cols` cost matrix `cost` (row-major,
/// `rows <= cols`) to a distinct column that minimises the summed cost: the
/// column of each row. The Hungarian method with potentials (Kuhn-Munkres, in
/// Jonker and Volgenant's shortest-augmenting-path form), O(rows^2 cols);
/// deterministic (ties go to the lowest column). Costs must be finite.
///
/// # Panics
/// If `rows > cols` or `cost.len() != rows * cols`.
pub fn assign(cost: &[f64], rows: usize, cols: usize) -> Vec<usize> {
    assert!(rows <= cols, "assign: {rows} rows, more than the {cols} columns");
    assert_eq!(cost.len(), rows * cols, "assign: the matrix is not {rows} x {cols}");
    let at = |i: usize, j: usize| cost[(i - 1) * cols + (j - 1)];
    // 1-based potentials u (rows), v (columns); owner[j]: the row holding column j (0: none).
    let (mut u, mut v) = (vec![0.0; rows + 1], vec![0.0; cols + 1]);
    let (mut owner, mut way) = (vec![0usize; cols + 1], vec![0usize; cols + 1]);
    for i in 1..=rows {
        owner[0] = i;
        let mut j0 = 0;
        let mut least = vec![f64::INFINITY; cols + 1];
        let mut used = vec![false; cols + 1];
        loop {
            used[j0] = true;
            let i0 = owner[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=cols {
                if used[j] {
                    continue;
                }
                let reduced = at(i0, j) - u[i0] - v[j];
                if reduced < least[j] {
                    least[j] = reduced;
                    way[j] = j0;
                }
                if least[j] < delta {
                    delta = least[j];
                    j1 = j;
                }
            }
            for j in 0..=cols {
                if used[j] {
                    u[owner[j]] += delta;
                    v[j] -= delta;
                } else {
                    least[j] -= delta;
                }
            }
            j0 = j1;
            if owner[j0] == 0 {
                break;
            }
        }
        // Augment along the path back to the root.
        loop {
            let j1 = way[j0];
            owner[j0] = owner[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut of_row = vec![0; rows];
    for j in 1..=cols {
        if owner[j] != 0 {
            of_row[owner[j] - 1] = j - 1;
        }
    }
    of_row
}

/// The best assignment of the smaller of `x`, `y` into the larger, with costs
/// `min(d, c)^p`: (summed cost, |smaller|, |larger|, the pairs' distances).
fn matched(x: &[Vec2], y: &[Vec2], c: f64, p: f64) -> (f64, usize, usize, Vec<f64>) {
    let (small, large) = if x.len() <= y.len() { (x, y) } else { (y, x) };
    let (m, n) = (small.len(), large.len());
    let d: Vec<f64> = small.iter().flat_map(|a| large.iter().map(move |b| (a - b).norm())).collect();
    let cost: Vec<f64> = d.iter().map(|&d| powf(d.min(c), p)).collect();
    let pairs: Vec<f64> = assign(&cost, m, n).iter().enumerate().map(|(i, &j)| d[i * n + j]).collect();
    let sum = pairs.iter().map(|&d| powf(d.min(c), p)).sum();
    (sum, m, n, pairs)
}

/// The OSPA distance between the point sets `x` and `y` with cut-off `c` (m) and
/// order `p` (>= 1), m: 0 for two empty sets, `c` when one is empty.
pub fn ospa(x: &[Vec2], y: &[Vec2], c: f64, p: f64) -> f64 {
    if x.is_empty() && y.is_empty() {
        return 0.0;
    }
    let (sum, m, n, _) = matched(x, y, c, p);
    powf((sum + powf(c, p) * (n - m) as f64) / n as f64, 1.0 / p)
}

/// A GOSPA distance and its parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gospa {
    /// The distance, m: `(localisation + missed + false)^(1/p)` of the parts below.
    pub distance: f64,
    /// Summed `d^p` of the pairs nearer than `c`, m^p.
    pub localisation: f64,
    /// True targets left unassigned (or farther than `c` from theirs).
    pub missed: usize,
    /// Estimates left unassigned (or farther than `c` from theirs).
    pub false_targets: usize,
}

/// The GOSPA distance (alpha = 2) between the estimates `estimates` and the true
/// targets `truth`, with cut-off `c` (m) and order `p` (>= 1).
pub fn gospa(estimates: &[Vec2], truth: &[Vec2], c: f64, p: f64) -> Gospa {
    if estimates.is_empty() && truth.is_empty() {
        return Gospa { distance: 0.0, localisation: 0.0, missed: 0, false_targets: 0 };
    }
    let (_, _, _, pairs) = matched(estimates, truth, c, p);
    let near: Vec<f64> = pairs.iter().copied().filter(|&d| d < c).collect();
    let localisation: f64 = near.iter().map(|&d| powf(d, p)).sum();
    let missed = truth.len() - near.len();
    let false_targets = estimates.len() - near.len();
    let distance = powf(localisation + powf(c, p) / 2.0 * (missed + false_targets) as f64, 1.0 / p);
    Gospa { distance, localisation, missed, false_targets }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn v(x: f64, y: f64) -> Vec2 {
        Vec2::new(x, y)
    }

    /// Every injection of the rows into the columns, by brute force: the least summed cost.
    fn brute(cost: &[f64], rows: usize, cols: usize) -> f64 {
        fn go(cost: &[f64], cols: usize, i: usize, rows: usize, used: &mut Vec<bool>) -> f64 {
            if i == rows {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..cols {
                if !used[j] {
                    used[j] = true;
                    best = best.min(cost[i * cols + j] + go(cost, cols, i + 1, rows, used));
                    used[j] = false;
                }
            }
            best
        }
        go(cost, cols, 0, rows, &mut vec![false; cols])
    }

    proptest! {
        #[test]
        fn the_assignment_is_optimal_and_injective(
            rows in 0usize..5,
            extra in 0usize..3,
            seed in proptest::collection::vec(0.0f64..100.0, 35),
        ) {
            let cols = rows + extra;
            let cost: Vec<f64> = seed[..rows * cols].to_vec();
            let a = assign(&cost, rows, cols);
            let mut seen = a.clone();
            seen.sort_unstable();
            seen.dedup();
            prop_assert_eq!(seen.len(), rows);
            prop_assert!(a.iter().all(|&j| j < cols));
            let sum: f64 = a.iter().enumerate().map(|(i, &j)| cost[i * cols + j]).sum();
            prop_assert!((sum - brute(&cost, rows, cols)).abs() < 1e-9, "{} vs {}", sum, brute(&cost, rows, cols));
        }

        #[test]
        fn ospa_and_gospa_are_metrics(
            a in proptest::collection::vec((-30.0f64..30.0, -30.0f64..30.0), 0..4),
            b in proptest::collection::vec((-30.0f64..30.0, -30.0f64..30.0), 0..4),
            z in proptest::collection::vec((-30.0f64..30.0, -30.0f64..30.0), 0..4),
            p in prop_oneof![Just(1.0), Just(2.0)],
        ) {
            let set = |s: &[(f64, f64)]| s.iter().map(|&(x, y)| v(x, y)).collect::<Vec<_>>();
            let (x, y, w) = (set(&a), set(&b), set(&z));
            let c = 10.0;
            for d in [|x: &[Vec2], y: &[Vec2], p| ospa(x, y, 10.0, p), |x: &[Vec2], y: &[Vec2], p| gospa(x, y, 10.0, p).distance] {
                prop_assert!(d(&x, &x, p).abs() < 1e-12);
                prop_assert!((d(&x, &y, p) - d(&y, &x, p)).abs() < 1e-9);
                prop_assert!(d(&x, &y, p) <= d(&x, &w, p) + d(&w, &y, p) + 1e-9);
                prop_assert!(d(&x, &y, p) >= 0.0);
            }
            prop_assert!(ospa(&x, &y, c, p) <= c + 1e-12);
        }
    }

    #[test]
    fn known_distances() {
        let (c, origin) = (10.0, [v(0.0, 0.0)]);
        assert_eq!(ospa(&[], &[], c, 1.0), 0.0);
        assert_eq!(ospa(&origin, &[], c, 2.0), c);
        assert!((ospa(&origin, &[v(3.0, 4.0)], c, 1.0) - 5.0).abs() < 1e-12);
        // One found exactly, one missed: the cardinality error is half the cut-off (p = 1).
        let two = [v(0.0, 0.0), v(100.0, 0.0)];
        assert!((ospa(&origin, &two, c, 1.0) - 5.0).abs() < 1e-12);
        assert!((ospa(&origin, &two, c, 2.0) - 50f64.sqrt()).abs() < 1e-12);
        // Distances beyond c count as c.
        assert!((ospa(&origin, &[v(40.0, 0.0)], c, 1.0) - c).abs() < 1e-12);
        // The assignment is the best one, not the nearest-first greedy one.
        let x = [v(0.0, 0.0), v(4.0, 0.0)];
        let y = [v(2.0, 0.0), v(6.5, 0.0)];
        assert!((ospa(&x, &y, c, 1.0) - (2.0 + 2.5) / 2.0).abs() < 1e-12);

        let g = gospa(&[v(3.0, 4.0)], &origin, c, 1.0);
        assert_eq!((g.missed, g.false_targets), (0, 0));
        assert!((g.distance - 5.0).abs() < 1e-12 && (g.localisation - 5.0).abs() < 1e-12);
        // Too far apart to be a pair: one missed and one false target, c/2 each (p = 1).
        let g = gospa(&[v(20.0, 0.0)], &origin, c, 1.0);
        assert_eq!((g.missed, g.false_targets, g.localisation), (1, 1, 0.0));
        assert!((g.distance - c).abs() < 1e-12);
        let g = gospa(&[], &two, c, 2.0);
        assert_eq!((g.missed, g.false_targets), (2, 0));
        assert!((g.distance - (2.0 * 100.0 / 2.0f64).sqrt()).abs() < 1e-12);
    }
}
