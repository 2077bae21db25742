//! Elementary functions written out in plain IEEE arithmetic, for the inner
//! loops that evaluate them millions of times per run.
//!
//! Two reasons not to call the C library's `exp` there. It is a call per
//! element, so a loop over an array of them cannot vectorise. And glibc picks
//! one of several builds of it (with and without FMA) when the process
//! starts, by the CPU's features, so its last bit may differ between
//! machines. The function here is the same additions and multiplications on
//! every x86-64 (Rust never fuses them into FMAs on its own), branch-free, and
//! inlined into its caller's loop.

/// `e^x` for `x <= 0`, within about an ulp (relative error below 2.5e-16 over
/// [-708, 0]; a test checks it against `f64::exp`). 1 at 0 exactly; values
/// below -708 are taken as -708 (e^-708 ~ 3e-308, the least normal range).
/// Branch-free and table-free, so a loop of it vectorises: `x = k ln 2 + r`
/// with `|r| <= ln 2 / 2`, `e^x = 2^k e^r`, and `e^r` from its Taylor series
/// to `r^13` (the first term left out, `r^14 / 14!`, is below 5e-18),
/// its tail evaluated by Estrin's scheme (pairs, then pairs of pairs) so its
/// chain of dependent operations is five deep, not thirteen.
#[inline(always)]
pub fn exp_nonpositive(x: f64) -> f64 {
    // ln 2 split in two (fdlibm's): k * LN2_HI is exact for |k| < 2^11.
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // 1.5 * 2^52: adding it rounds to the nearest integer k, held in the low mantissa bits.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    // 1 / i! for i = 2..=13.
    const C: [f64; 12] = [
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5_040.0,
        1.0 / 40_320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
        1.0 / 6_227_020_800.0,
    ];
    let x = x.max(-708.0);
    let t = x * std::f64::consts::LOG2_E + SHIFT;
    let k = t - SHIFT;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let r2 = r * r;
    let (r4, pair) = (r2 * r2, |i: usize| C[i] + C[i + 1] * r);
    // e^r = 1 + (r + r^2 P(r)), the 1 added last so its rounding is the one that counts.
    let tail = (pair(0) + pair(2) * r2) + (pair(4) + pair(6) * r2) * r4 + (pair(8) + pair(10) * r2) * (r4 * r4);
    let p = 1.0 + (r + r2 * tail);
    // 2^k from the integer in t's low bits (k + 1023 in 2..=1023 here).
    p * f64::from_bits(t.to_bits().wrapping_add(1023) << 52)
}

/// The largest of `start` and the finite or infinite values of `v` (NaNs are
/// skipped, as `f64::max` skips them), with four running maxima so the loop
/// vectorises. It equals `v.iter().fold(start, f64::max)` except that between
/// a 0 and a -0 it may return either.
pub fn largest(start: f64, v: &[f64]) -> f64 {
    let max = |a: f64, b: f64| if b > a { b } else { a };
    let mut lanes = [start; 4];
    let mut chunks = v.chunks_exact(4);
    for c in &mut chunks {
        for k in 0..4 {
            lanes[k] = max(lanes[k], c[k]);
        }
    }
    let tail = chunks.remainder().iter().fold(start, |m, &x| max(m, x));
    lanes.into_iter().fold(tail, max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_nonpositive_is_within_about_an_ulp_of_the_c_library() {
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-0.0), 1.0);
        let mut worst: f64 = 0.0;
        let mut x = 0.0;
        // Every 1e-4 over [-40, 0] (where the planner uses it), then coarser to the end of the range.
        while x > -708.0 {
            let (a, b) = (exp_nonpositive(x), x.exp());
            worst = worst.max((a - b).abs() / b);
            x -= if x > -40.0 { 1e-4 } else { 0.0137 };
        }
        assert!(worst < 2.5e-16, "relative error {worst:e}");

        assert!(exp_nonpositive(-1e9) > 0.0 && exp_nonpositive(-1e9) < 1e-307);
        assert!(exp_nonpositive(f64::NEG_INFINITY) < 1e-307);
    }

    proptest::proptest! {
        #[test]
        fn largest_is_the_fold_of_f64_max(
            v in proptest::collection::vec(proptest::prop_oneof![-1e6..1e6f64, proptest::strategy::Just(f64::NAN),
                proptest::strategy::Just(f64::NEG_INFINITY)], 0..19),
            start in proptest::prop_oneof![-1e6..1e6f64, proptest::strategy::Just(f64::NEG_INFINITY)],
        ) {
            let want = v.iter().copied().fold(start, f64::max);
            proptest::prop_assert_eq!(largest(start, &v), want);
        }
    }
}
