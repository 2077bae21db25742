//! Elementary functions that give the same bits on every machine.
//!
//! The C library's `exp`, `log`, `pow`, `sin`, `cos`, `atan2`, `asin` and a
//! few more are not one function in glibc: it picks one of several builds of
//! each (with and without FMA and AVX2) when the process starts, by the CPU's
//! features. The builds round differently in the last bit, and a run's
//! feedback loops (filter, MPC, plans) carry one bit to different
//! trajectories. Measured: with the FMA and AVX2 builds masked
//! (`GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA`, what a CPU without them
//! gets), 454 of the identity corpus's 912 files came out different from the
//! same binary's on this machine (`docs/determinism.md`). So the model never
//! calls `f64::exp` and its kin (`clippy.toml` forbids them): the functions
//! here are the `libm` crate's (FreeBSD's msun in Rust, plain IEEE arithmetic,
//! no run-time dispatch), and the same on every x86-64 and any other target.
//! `sqrt`, `mul_add`, `floor` and the like are correctly rounded everywhere
//! and stay as they are.
//!
//! For the inner loops that evaluate them millions of times per run there is
//! also [`exp_nonpositive`]: a call per element cannot vectorise, and this one
//! is the same additions and multiplications on every x86-64 (Rust never fuses
//! them into FMAs on its own), branch-free, and inlined into its caller's loop.

/// e^x.
#[inline]
pub fn exp(x: f64) -> f64 {
    libm::exp(x)
}

/// The natural logarithm of `x`.
#[inline]
pub fn ln(x: f64) -> f64 {
    libm::log(x)
}

/// `x` to the power `y`.
#[inline]
pub fn powf(x: f64, y: f64) -> f64 {
    libm::pow(x, y)
}

/// The sine of `x` (radians).
#[inline]
pub fn sin(x: f64) -> f64 {
    libm::sin(x)
}

/// The cosine of `x` (radians).
#[inline]
pub fn cos(x: f64) -> f64 {
    libm::cos(x)
}

/// The sine and the cosine of `x` (radians), the same bits as [`sin`] and [`cos`].
#[inline]
pub fn sin_cos(x: f64) -> (f64, f64) {
    (sin(x), cos(x))
}

/// The angle of the point `(x, y)` from the x axis, in (-pi, pi] (radians).
#[inline]
pub fn atan2(y: f64, x: f64) -> f64 {
    libm::atan2(y, x)
}

/// The arcsine of `x` (radians).
#[inline]
pub fn asin(x: f64) -> f64 {
    libm::asin(x)
}

/// The base-10 logarithm of `x`.
#[inline]
pub fn log10(x: f64) -> f64 {
    libm::log10(x)
}

/// The base-2 logarithm of `x`.
#[inline]
pub fn log2(x: f64) -> f64 {
    libm::log2(x)
}

/// The cube root of `x`.
#[inline]
pub fn cbrt(x: f64) -> f64 {
    libm::cbrt(x)
}

/// `sqrt(x^2 + y^2)` without undue overflow or underflow.
#[inline]
pub fn hypot(x: f64, y: f64) -> f64 {
    libm::hypot(x, y)
}

// ln 2 split in two (fdlibm's): k * LN2_HI is exact for |k| < 2^11.
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;

/// `c[0] + c[1] x + ... + c[11] x^11` by Estrin's scheme (pairs, then pairs of pairs), `x2` =
/// `x * x`: a chain of dependent operations five deep, not eleven.
#[inline(always)]
fn estrin_11(c: &[f64; 12], x: f64, x2: f64) -> f64 {
    let (x4, pair) = (x2 * x2, |i: usize| c[i] + c[i + 1] * x);
    (pair(0) + pair(2) * x2) + (pair(4) + pair(6) * x2) * x4 + (pair(8) + pair(10) * x2) * (x4 * x4)
}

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
    // 1 / i! for i = 2..=13.
    const C: [f64; 12] = inverse_factorials();
    let (t, k) = exp_reduction(x);
    let r = (x.max(-708.0) - k * LN2_HI) - k * LN2_LO;
    let r2 = r * r;
    // e^r = 1 + (r + r^2 P(r)), the 1 added last so its rounding is the one that counts.
    let p = 1.0 + (r + r2 * estrin_11(&C, r, r2));
    p * two_to_the(t)
}

/// `e^x` for `x <= 0` to a relative 1e-11 (a test checks it over [-708, 0] against
/// `f64::exp`): [`exp_nonpositive`] with the Taylor series cut at `r^9` (the first term left
/// out, `r^10 / 10!`, is 7e-12 at `|r| = ln 2 / 2`, 1e-11 of `e^r` there) and `k ln 2`
/// taken in one product (its rounding, below 1e-13 of `r`, is far inside that). 1 at 0 exactly; values below -708
/// are taken as -708. Eleven fewer operations than [`exp_nonpositive`]'s 38: for the
/// observers' mutual-information kernel, whose 400 exponentials per evaluation were 60 % of a
/// plan and whose sums need nowhere near an ulp (a plan's information agrees to 9 digits;
/// docs/per-step-cost.md).
#[inline(always)]
pub fn exp_nonpositive_lean(x: f64) -> f64 {
    // 1 / i! for i = 2..=9.
    const C: [f64; 8] = inverse_factorials();
    let (t, k) = exp_reduction(x);
    let r = x.max(-708.0) - k * std::f64::consts::LN_2;
    let (r2, pair) = (r * r, |i: usize| C[i] + C[i + 1] * r);
    let tail = (pair(0) + pair(2) * r2) + (pair(4) + pair(6) * r2) * (r2 * r2);
    let p = 1.0 + (r + r2 * tail);
    p * two_to_the(t)
}

/// `1 / i!` for i = 2..N+2 (each i! exact in f64 for the N used here).
const fn inverse_factorials<const N: usize>() -> [f64; N] {
    let (mut c, mut i, mut factorial) = ([0.0; N], 0, 1.0);
    while i < N {
        factorial *= (i + 2) as f64;
        c[i] = 1.0 / factorial;
        i += 1;
    }
    c
}

/// 1.5 * 2^52: adding it rounds to the nearest integer, held in the low mantissa bits.
const ROUND_SHIFT: f64 = 6_755_399_441_055_744.0;

/// The exponentials' range reduction: `x` taken as at least -708, `k` the integer nearest
/// `x / ln 2` and `t` the float holding it in its low mantissa bits ([`two_to_the`]).
#[inline(always)]
fn exp_reduction(x: f64) -> (f64, f64) {
    let t = x.max(-708.0) * std::f64::consts::LOG2_E + ROUND_SHIFT;
    (t, t - ROUND_SHIFT)
}

/// `2^k` from the integer k in `t`'s low bits ([`exp_reduction`]; k + 1023 in 2..=1023 here).
#[inline(always)]
fn two_to_the(t: f64) -> f64 {
    f64::from_bits(t.to_bits().wrapping_add(1023) << 52)
}

/// The natural logarithm of `x` for `x > 0` (subnormal too) and +inf; -inf at 0. Within about
/// an ulp (a test checks it against [`ln`] over 1e-310..1e300), branch-free and table-free, so a
/// loop of it vectorises and a call inlines: `x = 2^k m` with `m` in [sqrt(1/2), sqrt(2)),
/// `ln m = f - f^2 / 2 + s (f^2 / 2 + R(s^2))` with `f = m - 1`, `s = f / (2 + f)` and `R` the
/// series of `2 atanh(s) - 2 s` to `s^24` (the first term left out is below 1e-18 of `ln m`),
/// and `k ln 2` split in two as in [`exp_nonpositive`]. Negative and NaN arguments give NaN.
#[inline(always)]
pub fn ln_positive(x: f64) -> f64 {
    // 2^54, to bring a subnormal into the normal range first.
    const TWO54: f64 = 18_014_398_509_481_984.0;
    // The bits of sqrt(1/2) rounded down in the mantissa's top: subtracting them splits x so
    // that m falls in [sqrt(1/2), sqrt(2)).
    const OFF: u64 = 0x3fe6_a09e_0000_0000;
    // 2 / (2 i + 1) for i = 1..=12.
    const C: [f64; 12] = {
        let (mut c, mut i) = ([0.0; 12], 0);
        while i < 12 {
            c[i] = 2.0 / (2 * i + 3) as f64;
            i += 1;
        }
        c
    };
    let tiny = x < f64::MIN_POSITIVE;
    let y = if tiny { x * TWO54 } else { x };
    let bits = y.to_bits();
    let ix = bits.wrapping_sub(OFF);
    let k = ((ix as i64) >> 52) as f64 - if tiny { 54.0 } else { 0.0 };
    let m = f64::from_bits(bits.wrapping_sub(ix & 0xfff0_0000_0000_0000));
    let f = m - 1.0;
    let s = f / (2.0 + f);
    let z = s * s;
    let r = z * estrin_11(&C, z, z * z);
    let hfsq = 0.5 * f * f;
    let v = k * LN2_HI - ((hfsq - (s * (hfsq + r) + k * LN2_LO)) - f);
    if x > 0.0 && x < f64::INFINITY {
        v
    } else if x == 0.0 {
        f64::NEG_INFINITY
    } else if x == f64::INFINITY {
        x
    } else {
        f64::NAN
    }
}

/// [`exp_nonpositive`] where `x >= -708`, and 0 below (for -inf and NaN too): for
/// normalising log-weights, where a particle of weight 0 (log -inf) must keep 0. Below -708
/// the C library's and `libm`'s `e^x` are subnormal or 0, beneath any weight that matters
/// beside the largest (1). Branch-free, so a loop of it vectorises.
#[inline(always)]
pub fn exp_nonpositive_or_zero(x: f64) -> f64 {
    if x >= -708.0 { exp_nonpositive(x) } else { 0.0 }
}

/// The largest of `start` and the finite or infinite values of `v` (NaNs are
/// skipped, as `f64::max` skips them), with four running maxima so the loop
/// vectorises. It equals `v.iter().fold(start, f64::max)` except that between
/// a 0 and a -0 it returns whichever its lanes' fixed order meets first (the
/// same on every CPU; `f64::max` leaves that choice open).
pub fn largest(start: f64, v: &[f64]) -> f64 {
    crate::simd::wide(Largest(start, v))
}

struct Largest<'a>(f64, &'a [f64]);

impl crate::simd::Kernel for Largest<'_> {
    type Output = f64;
    #[inline(always)]
    fn run(self) -> f64 {
        largest_in_lanes(self.0, self.1)
    }
}

#[inline(always)]
fn largest_in_lanes(start: f64, v: &[f64]) -> f64 {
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
    #[allow(clippy::disallowed_methods)] // the C library's exp is the yardstick here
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
        assert_eq!(exp_nonpositive_or_zero(-3.5), exp_nonpositive(-3.5));
        assert_eq!(exp_nonpositive_or_zero(-708.0), exp_nonpositive(-708.0));
        assert_eq!(exp_nonpositive_or_zero(-708.5), 0.0);
        assert_eq!(exp_nonpositive_or_zero(f64::NEG_INFINITY), 0.0);
        assert_eq!(exp_nonpositive_or_zero(f64::NAN), 0.0);
        assert!(exp_nonpositive(f64::NEG_INFINITY) < 1e-307);
    }

    #[test]
    #[allow(clippy::disallowed_methods)] // the C library's exp is the yardstick here
    fn the_lean_exp_is_within_1e_11_of_the_c_library() {
        assert_eq!(exp_nonpositive_lean(0.0), 1.0);
        assert_eq!(exp_nonpositive_lean(-0.0), 1.0);
        let mut worst: f64 = 0.0;
        let mut x = 0.0;
        while x > -708.0 {
            let (a, b) = (exp_nonpositive_lean(x), x.exp());
            worst = worst.max((a - b).abs() / b);
            x -= if x > -40.0 { 1e-4 } else { 0.0137 };
        }
        assert!(worst < 1e-11, "relative error {worst:e}");
        // Not exact to the last bit: the lean exponential is a different function.
        assert!(worst > 1e-14, "relative error {worst:e}: as exact as exp_nonpositive?");
        assert!(exp_nonpositive_lean(-1e9) > 0.0 && exp_nonpositive_lean(-1e9) < 1e-307);
    }

    #[test]
    fn ln_positive_is_within_about_an_ulp_of_libms() {
        assert_eq!(ln_positive(1.0), 0.0);
        assert_eq!(ln_positive(0.0), f64::NEG_INFINITY);
        assert_eq!(ln_positive(f64::INFINITY), f64::INFINITY);
        assert!(ln_positive(-1.0).is_nan() && ln_positive(f64::NAN).is_nan());
        let mut worst: f64 = 0.0;
        // Geometric steps over 1e-310..1e300 (subnormals included), and fine ones round 1.
        let mut x = 1e-310;
        while x < 1e300 {
            let (a, b) = (ln_positive(x), ln(x));
            worst = worst.max((a - b).abs() / b.abs().max(1e-300));
            x *= 1.000_37;
        }
        for i in 1..200_000 {
            let x = 0.6 + i as f64 * 4e-6;
            let (a, b) = (ln_positive(x), ln(x));
            assert!((a - b).abs() <= 2.5e-16 * b.abs() + 1e-300, "ln {x}: {a} against {b}");
        }
        assert!(worst < 2.5e-16, "relative error {worst:e}");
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
