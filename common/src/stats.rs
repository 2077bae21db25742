//! Small statistics both sides need: the standard normal quantile (the
//! chance-constrained MPC's margin) and the Wilson interval (calibration tables).

use crate::math::ln;
/// `Phi^-1(p)`, the standard normal quantile, for `p` in (0, 1); NaN outside.
/// Acklam's rational approximation: relative error below 1.2e-9, far finer
/// than any margin it sets needs.
pub fn normal_quantile(p: f64) -> f64 {
    if !(p > 0.0 && p < 1.0) {
        return f64::NAN;
    }
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] =
        [7.784_695_709_041_462e-3, 3.224_671_290_700_398e-1, 2.445_134_137_142_996, 3.754_408_661_907_416];
    let low = 0.024_25;
    if p < low {
        let q = (-2.0 * ln(p)).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p <= 1.0 - low {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    } else {
        let q = (-2.0 * ln(1.0 - p)).sqrt();
        -(((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    }
}

/// The Wilson score interval (95 %) of `k` successes in `n` trials:
/// `(rate, low, high)`; `None` when `n` is 0.
pub fn wilson(k: usize, n: usize) -> Option<(f64, f64, f64)> {
    if n == 0 {
        return None;
    }
    let z = 1.959_963_984_540_054;
    let (kf, nf) = (k as f64, n as f64);
    let p = kf / nf;
    let den = 1.0 + z * z / nf;
    let centre = (p + z * z / (2.0 * nf)) / den;
    let half = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / den;
    // At k = 0 (k = n) the bound is exactly 0 (1); rounding would leave it a
    // hair inside, so a clean rate would fall outside its own interval.
    let low = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let high = if k >= n { 1.0 } else { (centre + half).min(1.0) };
    Some((p, low, high))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_successes_and_all_successes_lie_inside_their_own_interval() {
        for n in [1, 3, 7, 20, 250, 2000] {
            let (p, low, _) = wilson(0, n).unwrap();
            assert_eq!((p, low), (0.0, 0.0), "0 of {n}");
            let (p, _, high) = wilson(n, n).unwrap();
            assert_eq!((p, high), (1.0, 1.0), "{n} of {n}");
        }
    }

    #[test]
    fn the_normal_quantile_matches_tabulated_values() {
        for (p, want) in [
            (0.5, 0.0),
            (0.975, 1.959_963_984_540_054),
            (0.99, 2.326_347_874_040_841),
            (1.0 - 0.0005, 3.290_526_731_491_926),
            (0.001, -3.090_232_306_167_813_5),
            (0.01, -2.326_347_874_040_841),
            (1e-6, -4.753_424_308_822_899),
            (0.8, 0.841_621_233_572_914_3),
        ] {
            let x = normal_quantile(p);
            assert!((x - want).abs() < 2e-9 * want.abs().max(1.0), "Phi^-1({p}) = {x}, not {want}");
        }
        assert!(normal_quantile(0.0).is_nan() && normal_quantile(1.0).is_nan() && normal_quantile(f64::NAN).is_nan());
    }

    #[test]
    fn wilson_interval_of_known_counts() {
        let (p, lo, hi) = wilson(10, 100).unwrap();
        assert!((p - 0.1).abs() < 1e-15);
        // Standard values for 10/100: 0.0552 to 0.1744.
        assert!((lo - 0.055_2).abs() < 1e-3 && (hi - 0.174_4).abs() < 1e-3, "{lo} {hi}");
        let (_, lo, hi) = wilson(0, 50).unwrap();
        // Standard value for 0/50: 0 to 0.0714.
        assert!(lo < 1e-12 && (hi - 0.071_4).abs() < 1e-3, "{lo} {hi}");
        assert!(wilson(0, 0).is_none());
    }
}
