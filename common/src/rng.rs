//! Seeded random streams.
//!
//! Every consumer of randomness draws from its own ChaCha8 stream derived from
//! the scenario seed, a purpose and a robot id, so enabling one source of
//! randomness never shifts another's draws.

use crate::math::{exp, ln};
use rand::distr::{Distribution, Open01};
use rand::{Rng, RngExt};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use std::sync::OnceLock;

/// What a random stream is used for. Each purpose gets disjoint streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// Sensor noise of one robot's measurements (world side).
    SensorNoise = 1,
    /// Process noise of the obstacle's motion (world side).
    ObstacleMotion = 2,
    /// One robot's particle filter (agent side).
    Filter = 3,
    /// Faults injected on one directed communication link.
    LinkFaults = 4,
    /// One robot's planner (candidate sampling).
    Planner = 5,
    /// The `random` layout of generated observers (`[swarm]`).
    SwarmLayout = 6,
    /// Whether one robot's sensor detects one obstacle in view (world side, `sensor.detection_probability`).
    Detection = 7,
    /// The false readings of one robot's sensor (world side, `sensor.clutter_rate`).
    Clutter = 8,
    /// One track of one robot's tracker (agent side, unlabelled readings).
    Tracks = 9,
}

/// Returns the generator for `purpose` of entity `id` (robot id, or link index).
pub fn stream(seed: u64, purpose: Purpose, id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // 64-bit stream id: purpose in the high bits, entity in the low bits.
    rng.set_stream(((purpose as u64) << 48) | (id & 0xFFFF_FFFF_FFFF));
    rng
}

/// The entity of robot `robot`'s stream about obstacle `obstacle` (its readings
/// of it, its filter of it): the robot's own id for obstacle 0, so one-obstacle
/// runs keep their streams and adding an obstacle never shifts another's draws.
pub fn per_obstacle(robot: u64, obstacle: u64) -> u64 {
    robot | (obstacle << 16)
}

/// The standard normal distribution N(0, 1), by the ZIGNOR ziggurat (Doornik 2005; 256
/// layers). It replaces `rand_distr::StandardNormal`, whose rare tail draws (about 1 in 4000)
/// take the C library's `ln`, which differs between CPUs in the last bit
/// ([`crate::math`]): this one's tables and tail use [`crate::math`]'s, so a stream gives the
/// same samples on every machine.
#[derive(Debug, Clone, Copy, Default)]
pub struct StandardNormal;

/// The ziggurat's layers: `x[i]` its edges (x[0] the base layer's equivalent width, x[1] = R,
/// down to x[256] = 0) and `f[i] = e^(-x[i]^2 / 2)`.
struct Ziggurat {
    x: [f64; 257],
    f: [f64; 257],
}

/// The start of the tail, R, and each layer's area, V, of the 256-layer ziggurat (Marsaglia
/// and Tsang 2000).
const ZIG_R: f64 = 3.654_152_885_361_009;
const ZIG_V: f64 = 4.928_673_233_974_655e-3;

fn ziggurat() -> &'static Ziggurat {
    static TABLES: OnceLock<Ziggurat> = OnceLock::new();
    TABLES.get_or_init(|| {
        let pdf = |x: f64| exp(-0.5 * x * x);
        let mut x = [0.0; 257];
        x[0] = ZIG_V / pdf(ZIG_R);
        x[1] = ZIG_R;
        for i in 2..256 {
            // Each layer's area is V: x[i-1] (f(x[i]) - f(x[i-1])) = V.
            x[i] = (-2.0 * ln(ZIG_V / x[i - 1] + pdf(x[i - 1]))).sqrt();
        }
        x[256] = 0.0;
        let f = std::array::from_fn(|i| pdf(x[i]));
        Ziggurat { x, f }
    })
}

impl Distribution<f64> for StandardNormal {
    fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> f64 {
        let z = ziggurat();
        loop {
            let bits = rng.next_u64();
            // The low 8 bits pick the layer; the high 52 a sign and a fraction, u in [-1, 1).
            let i = (bits & 0xff) as usize;
            let u = f64::from_bits(0x4000_0000_0000_0000 | (bits >> 12)) - 3.0;
            let x = u * z.x[i];
            if x.abs() < z.x[i + 1] {
                return x;
            }
            if i == 0 {
                // The tail beyond R (Marsaglia 1964).
                loop {
                    let a = ln(rng.sample::<f64, _>(Open01)) / ZIG_R;
                    let b = ln(rng.sample::<f64, _>(Open01));
                    if -2.0 * b >= a * a {
                        return if u < 0.0 { a - ZIG_R } else { ZIG_R - a };
                    }
                }
            }
            if z.f[i + 1] + (z.f[i] - z.f[i + 1]) * rng.random::<f64>() < exp(-0.5 * x * x) {
                return x;
            }
        }
    }
}

/// The Poisson distribution of mean `lambda` (at most about 700), by counting uniforms until
/// their product falls below `e^-lambda` (Knuth): `lambda + 1` draws on average, which is few
/// at the clutter rates the sensor allows ([`crate::sensor::MAX_CLUTTER_RATE`]). It replaces
/// `rand_distr::Poisson`, whose `e^-lambda` and large-mean method are the C library's.
#[derive(Debug, Clone, Copy)]
pub struct Poisson {
    limit: f64,
}

impl Poisson {
    /// The distribution of mean `lambda`; `None` unless `0 <= lambda <= 700`.
    pub fn new(lambda: f64) -> Option<Self> {
        (0.0..=700.0).contains(&lambda).then(|| Poisson { limit: exp(-lambda) })
    }
}

impl Distribution<u64> for Poisson {
    fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> u64 {
        let mut k = 0;
        let mut product: f64 = rng.random();
        while product > self.limit {
            k += 1;
            product *= rng.random::<f64>();
        }
        k
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, Purpose::Filter, 1).random();
        let b: u64 = stream(7, Purpose::Filter, 1).random();
        let c: u64 = stream(7, Purpose::Filter, 2).random();
        let d: u64 = stream(7, Purpose::SensorNoise, 1).random();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }

    #[test]
    fn the_ziggurat_tables_are_finite_and_fall_to_zero() {
        let z = ziggurat();
        assert!(z.x.windows(2).all(|w| w[0] > w[1]), "edges decrease");
        assert!(z.x[255] > 0.0 && z.x[255] < 0.3, "x[255] = {}", z.x[255]);
        assert!(z.f.iter().all(|f| f.is_finite()) && z.f[256] == 1.0);
        // The top layer's area (x[255] (1 - f[255])) is V as well, to the tables' rounding.
        assert!((z.x[255] * (1.0 - z.f[255]) - ZIG_V).abs() < 1e-9 * ZIG_V * 1e3, "top layer");
    }

    #[test]
    fn standard_normal_samples_have_the_moments_and_tails_of_n01() {
        let mut rng = stream(3, Purpose::Filter, 0);
        let n = 400_000;
        let v: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mean = v.iter().sum::<f64>() / n as f64;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
        let kurt = v.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        // Standard errors: mean 1/sqrt(n) = 0.0016, variance sqrt(2/n) = 0.0022, kurtosis sqrt(24/n) = 0.008.
        assert!(mean.abs() < 0.008, "mean {mean}");
        assert!((var - 1.0).abs() < 0.011, "variance {var}");
        assert!((kurt - 3.0).abs() < 0.05, "kurtosis {kurt}");
        // P(|Z| > 1) = 0.3173, P(|Z| > 2) = 0.0455, P(|Z| > R) = 2.58e-4 (the tail's own draws).
        for (at, p) in [(1.0, 0.317_310_5), (2.0, 0.045_500_26), (ZIG_R, 2.580_6e-4)] {
            let share = v.iter().filter(|x| x.abs() > at).count() as f64 / n as f64;
            let se = (p * (1.0 - p) / n as f64).sqrt();
            assert!((share - p).abs() < 5.0 * se, "P(|Z| > {at}) = {share}, expected {p}");
        }
    }

    #[test]
    fn standard_normal_samples_are_distributed_as_rand_distrs() {
        // Two-sample Kolmogorov-Smirnov: the largest gap between the empirical distribution
        // functions, against its 1 % critical value 1.63 sqrt(2 / n).
        let n = 200_000;
        let mut rng = stream(5, Purpose::Filter, 0);
        let mut ours: Vec<f64> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut theirs: Vec<f64> = (0..n).map(|_| rng.sample(rand_distr::StandardNormal)).collect();
        ours.sort_by(f64::total_cmp);
        theirs.sort_by(f64::total_cmp);
        let (mut i, mut j, mut gap) = (0, 0, 0.0_f64);
        while i < n && j < n {
            if ours[i] <= theirs[j] {
                i += 1
            } else {
                j += 1
            }
            gap = gap.max((i as f64 - j as f64).abs() / n as f64);
        }
        assert!(gap < 1.63 * (2.0 / n as f64).sqrt(), "KS distance {gap}");
    }

    #[test]
    fn poisson_samples_have_the_mean_and_variance_of_their_rate() {
        assert!(Poisson::new(-0.1).is_none() && Poisson::new(f64::NAN).is_none());
        let mut rng = stream(4, Purpose::Clutter, 0);
        assert_eq!(Poisson::new(0.0).unwrap().sample(&mut rng), 0);
        for lambda in [0.5, 2.0, 8.0] {
            let p = Poisson::new(lambda).unwrap();
            let n = 100_000;
            let v: Vec<f64> = (0..n).map(|_| p.sample(&mut rng) as f64).collect();
            let mean = v.iter().sum::<f64>() / n as f64;
            let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n as f64;
            assert!((mean - lambda).abs() < 5.0 * (lambda / n as f64).sqrt(), "lambda {lambda}: mean {mean}");
            assert!((var - lambda).abs() < 0.05 * lambda, "lambda {lambda}: variance {var}");
        }
    }
}
