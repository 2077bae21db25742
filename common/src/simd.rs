//! The inner loops in wider vector lanes where the CPU has them, with the
//! same bits as without.
//!
//! The release build targets every x86-64, whose vectors are SSE2's two
//! lanes of f64. Most x86-64 CPUs in use have AVX2 (four lanes), and the
//! loops that take most of a step (the filter's likelihoods over its
//! particles, the observers' mutual-information kernel) run up to 1.7x faster
//! compiled for it. [`wide`] runs a loop in code compiled for `pulp`'s V3
//! target (AVX, AVX2, FMA, BMI1/2, LZCNT, SSE4.2; the `pulp` crate checks the
//! CPU once and keeps the `unsafe` of calling such code out of this
//! workspace) when the CPU has it, and as it is otherwise.
//!
//! This is run-time CPU detection, which the determinism rule allows only
//! because both paths give the same bits: each lane performs the same IEEE
//! operations in the same order as the two-lane or scalar code (additions,
//! multiplications, divisions, square roots and comparisons are correctly
//! rounded at any width), and Rust never fuses a multiplication and an
//! addition into an FMA on its own, though the V3 target has FMA (the model
//! never calls `mul_add`, which would be correctly rounded either way). Reductions keep
//! their written order: the compiler does not reassociate floating-point sums,
//! so loops that sum keep their explicit running lanes. The elementary
//! functions are `libm`'s or [`crate::math`]'s, plain arithmetic too.
//!
//! `SWARM_VECTOR=baseline` in the environment turns the wide path off (read
//! at the first use in each process): `tests/determinism.rs` runs scenarios
//! both ways and compares every output but the provenance and the timings
//! byte for byte.

/// The environment variable that turns the wide path off (`baseline`).
pub const ENV: &str = "SWARM_VECTOR";

/// The path, chosen at the first use in the process and kept.
#[cfg(target_arch = "x86_64")]
fn arch() -> pulp::Arch {
    static ARCH: std::sync::OnceLock<pulp::Arch> = std::sync::OnceLock::new();
    *ARCH.get_or_init(|| if baseline_requested() { pulp::Arch::Scalar } else { pulp::Arch::new() })
}

/// Whether `SWARM_VECTOR=baseline` is set. Any other value is ignored, with a warning (the
/// results are the same bits either way: this only chooses the code that computes them).
#[cfg(target_arch = "x86_64")]
fn baseline_requested() -> bool {
    match std::env::var_os(ENV) {
        None => false,
        Some(v) if v == "baseline" => true,
        Some(v) => {
            tracing::warn!("{ENV}={}: expected `baseline` (or unset); the wide path stays on", v.to_string_lossy());
            false
        }
    }
}

/// Whether [`wide`] runs its kernels in AVX2 code in this process.
pub fn is_wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        !matches!(arch(), pulp::Arch::Scalar)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A loop to run through [`wide`]: its arguments as the fields of a value, and
/// the loop in [`Kernel::run`], which must be `#[inline(always)]` (as must what it
/// calls), since only what is inlined into the wide entry point is compiled for
/// AVX2. (A closure cannot be marked so, and in our build a closure called from
/// both the wide and the baseline path was inlined into neither: both ran the
/// baseline code.)
pub trait Kernel {
    /// What the loop returns.
    type Output;
    /// Runs the loop.
    fn run(self) -> Self::Output;
}

#[cfg(target_arch = "x86_64")]
struct Lanes<K>(K);

#[cfg(target_arch = "x86_64")]
impl<K: Kernel> pulp::WithSimd for Lanes<K> {
    type Output = K::Output;
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> K::Output {
        self.0.run()
    }
}

/// Runs `kernel` in code compiled for AVX2 where the CPU has it (see the
/// module's documentation), and as it is otherwise: the same result, bit for bit.
#[inline(always)]
pub fn wide<K: Kernel>(kernel: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        arch().dispatch(Lanes(kernel))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        kernel.run()
    }
}

/// Runs `kernel` as the baseline build compiles it, whatever the CPU has: the
/// yardstick the tests compare [`wide`] with.
#[inline(always)]
pub fn baseline<K: Kernel>(kernel: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        pulp::Arch::Scalar.dispatch(Lanes(kernel))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        kernel.run()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{exp_nonpositive, exp_nonpositive_or_zero, largest, ln_positive};

    /// The kernels' kind of loop: the inlined exponential and logarithm, a division and a
    /// square root per element, and sums in four running lanes.
    struct Test<'a>(&'a [f64], &'a [f64], &'a mut [f64]);

    impl Kernel for Test<'_> {
        type Output = (f64, f64);
        #[inline(always)]
        fn run(self) -> (f64, f64) {
            kernel(self.0, self.1, self.2)
        }
    }

    #[inline(always)]
    fn kernel(xs: &[f64], ys: &[f64], out: &mut [f64]) -> (f64, f64) {
        let mut s = [0.0; 4];
        for ((o, &x), &y) in out.iter_mut().zip(xs).zip(ys) {
            let d = (x * x + y * y).sqrt();
            let l = -0.5 * (x - y) * (x - y) / (1.0 + d);
            *o = exp_nonpositive_or_zero(l) + ln_positive(1.0 + d) * exp_nonpositive(-d);
        }
        for c in out.chunks_exact(4) {
            for k in 0..4 {
                s[k] += c[k];
            }
        }
        ((s[0] + s[1]) + (s[2] + s[3]), largest(f64::NEG_INFINITY, out))
    }

    #[test]
    fn the_wide_path_gives_the_baseline_bits() {
        let n = 1003;
        let xs: Vec<f64> = (0..n).map(|i| ((i * 7919) % 1000) as f64 * 0.037 - 18.0).collect();
        let ys: Vec<f64> = (0..n).map(|i| ((i * 104_729) % 997) as f64 * 0.041 - 20.0).collect();
        let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
        let wide_sums = wide(Test(&xs, &ys, &mut a));
        let base_sums = baseline(Test(&xs, &ys, &mut b));
        assert_eq!(wide_sums.0.to_bits(), base_sums.0.to_bits());
        assert_eq!(wide_sums.1.to_bits(), base_sums.1.to_bits());
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
        // Say which path ran, so a CI log shows whether the comparison meant anything here.
        println!("wide path in use: {}", is_wide());
    }
}
