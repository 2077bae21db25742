//! Sensor models (paper Eq. 1 and Table 2).
//!
//! The world samples measurements from them; the agents evaluate their
//! likelihood in the particle filter and predict them in the information planner.

use crate::Vec2;
use crate::map::Geometry;
use crate::math::{cos, ln, sin};
use crate::rng::StandardNormal;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which quantity a sensor measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SensorKind {
    /// The obstacle's position, with noise `sigma_d` along the line of sight
    /// and `sigma_b` across it (Table 2: an ellipse approximating a range sensor).
    #[default]
    Position,
    /// Only the distance to the obstacle, `|Pr - Po| + eta` (Eq. 1).
    Range,
}

impl SensorKind {
    /// Code carried in messages.
    pub const fn code(self) -> u32 {
        match self {
            SensorKind::Position => 0,
            SensorKind::Range => 1,
        }
    }
    /// Inverse of [`SensorKind::code`].
    pub const fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(SensorKind::Position),
            1 => Some(SensorKind::Range),
            _ => None,
        }
    }
}

/// A sensor model with its noise parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorModel {
    /// What is measured.
    pub kind: SensorKind,
    /// Noise standard deviation along the line of sight (and of the range), m.
    pub sigma_d: f64,
    /// Noise standard deviation across the line of sight, m.
    pub sigma_b: f64,
}

/// Which obstacles a sensor reads at all, wherever its noise model applies.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldOfView {
    /// Farthest obstacle read, m (0: unlimited).
    pub range_m: f64,
    /// Whether the map blocks the line of sight.
    pub occlusion: bool,
}

impl FieldOfView {
    /// Whether a sensor at `sensor` reads an obstacle at `target` (both m):
    /// within range and, with occlusion, no shape of `map` in between.
    pub fn sees(&self, map: &Geometry, sensor: Vec2, target: Vec2) -> bool {
        (self.range_m == 0.0 || (target - sensor).norm() <= self.range_m) && !self.hidden(map, sensor, target)
    }

    /// Whether `map` hides `target` from `sensor` (never without occlusion).
    pub fn hidden(&self, map: &Geometry, sensor: Vec2, target: Vec2) -> bool {
        self.occlusion && map.blocks(sensor, target)
    }

    /// Whether every obstacle in sight is read, however far.
    pub fn unlimited(&self) -> bool {
        self.range_m == 0.0
    }
}

/// Farthest a sensor with unlimited range spreads its false readings, m: the
/// field [`Detection::clutter_rate`] covers when `range_m = 0`.
pub const UNLIMITED_CLUTTER_RADIUS: f64 = 200.0;

/// Most false readings a scan may carry on average ([`Detection::clutter_rate`]).
pub const MAX_CLUTTER_RATE: f64 = 8.0;

/// What a sensor detects: whether its readings name their obstacle, how
/// often it detects an obstacle in view, and how many false readings it makes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Whether each reading carries the id of the obstacle it saw.
    pub labelled: bool,
    /// p_D: the probability that an obstacle in range and in sight is read at a step.
    pub probability: f64,
    /// Mean of the Poisson number of false readings per scan, spread
    /// uniformly over the sensor's field ([`Detection::clutter_radius`]).
    pub clutter_rate: f64,
}

impl Default for Detection {
    fn default() -> Self {
        Detection { labelled: true, probability: 1.0, clutter_rate: 0.0 }
    }
}

impl Detection {
    /// The radius of the disc around the sensor that false readings fall in,
    /// m: the sensor's range, or [`UNLIMITED_CLUTTER_RADIUS`] without one.
    pub fn clutter_radius(fov: &FieldOfView) -> f64 {
        if fov.unlimited() { UNLIMITED_CLUTTER_RADIUS } else { fov.range_m }
    }

    /// The size of the sensor's field in its measurement space: the disc's
    /// area for a position sensor (m^2), its radius for a range sensor (m).
    pub fn field_size(kind: SensorKind, fov: &FieldOfView) -> f64 {
        let r = Self::clutter_radius(fov);
        match kind {
            SensorKind::Position => std::f64::consts::PI * r * r,
            SensorKind::Range => r,
        }
    }

    /// One false reading drawn uniformly over the field (two uniform draws).
    pub fn draw_clutter(kind: SensorKind, fov: &FieldOfView, sensor: Vec2, rng: &mut ChaCha8Rng) -> [f64; 2] {
        let r = Self::clutter_radius(fov);
        let (u, v): (f64, f64) = (rng.random(), rng.random());
        match kind {
            SensorKind::Position => {
                let (rho, theta) = (r * u.sqrt(), std::f64::consts::TAU * v);
                [sensor.x + rho * cos(theta), sensor.y + rho * sin(theta)]
            }
            SensorKind::Range => [r * u, 0.0],
        }
    }
}

/// Most noise draws [`SensorModel::draw_prior`] makes for one prior point (a
/// cap, so a reading at the sensor itself still gives a point).
pub const PRIOR_DRAWS: usize = 32;

/// Below this distance (m) the line of sight is taken as the x axis.
const MIN_RANGE: f64 = 1e-9;

/// Unit vector from `sensor` towards `target` (x axis when they coincide).
pub fn line_of_sight(sensor: Vec2, target: Vec2) -> Vec2 {
    let d = target - sensor;
    let n = d.norm();
    if n < MIN_RANGE { Vec2::new(1.0, 0.0) } else { d / n }
}

impl SensorModel {
    /// Noise-free measurement of an obstacle at `target` from `sensor`.
    /// Position sensors return `[x, y]`; range sensors return `[range, 0]`.
    pub fn predict(&self, sensor: Vec2, target: Vec2) -> [f64; 2] {
        match self.kind {
            SensorKind::Position => [target.x, target.y],
            SensorKind::Range => [(target - sensor).norm(), 0.0],
        }
    }

    /// Draws a noisy measurement given two standard normal samples.
    pub fn sample(&self, sensor: Vec2, target: Vec2, n_along: f64, n_across: f64) -> [f64; 2] {
        match self.kind {
            SensorKind::Position => {
                let e = line_of_sight(sensor, target);
                let perp = Vec2::new(-e.y, e.x);
                let z = target + e * (self.sigma_d * n_along) + perp * (self.sigma_b * n_across);
                [z.x, z.y]
            }
            SensorKind::Range => [(target - sensor).norm() + self.sigma_d * n_along, 0.0],
        }
    }

    /// Log-likelihood of measurement `z` if the obstacle were at `target`, up
    /// to an additive constant that does not depend on `target` or `sensor`.
    #[inline]
    pub fn log_likelihood(&self, sensor: Vec2, target: Vec2, z: [f64; 2]) -> f64 {
        match self.kind {
            SensorKind::Position => {
                // -0.5 (along^2 / sd^2 + across^2 / sb^2) with across^2 = |r|^2 - along^2 and
                // along^2 = (d . r)^2 / |d|^2: no square root (the filter calls this M times a reading).
                let r = Vec2::new(z[0], z[1]) - target;
                let d = target - sensor;
                let d2 = d.norm_squared();
                let along2 = if d2 < MIN_RANGE * MIN_RANGE {
                    r.x * r.x
                } else {
                    let dr = d.dot(&r);
                    dr * dr / d2
                };
                -0.5 * (r.norm_squared() / (self.sigma_b * self.sigma_b) + along2 * self.along_excess())
            }
            SensorKind::Range => {
                let r = z[0] - (target - sensor).norm();
                -0.5 * r * r / (self.sigma_d * self.sigma_d)
            }
        }
    }

    /// The terms of [`SensorModel::log_likelihood`] for reading `z` from
    /// `sensor` that do not depend on the target, to evaluate it at many targets.
    pub fn reading_terms(&self, sensor: Vec2, z: [f64; 2]) -> ReadingTerms {
        ReadingTerms {
            kind: self.kind,
            sensor: [sensor.x, sensor.y],
            z,
            across_var: self.sigma_b * self.sigma_b,
            range_var: self.sigma_d * self.sigma_d,
            excess: self.along_excess(),
        }
    }

    /// The constant [`SensorModel::log_likelihood`] leaves out: the log of the
    /// noise density's normaliser, so that their sum is the log of a density
    /// over the reading (1/m^2 for position, 1/m for range).
    pub fn log_normaliser(&self) -> f64 {
        match self.kind {
            SensorKind::Position => -ln(std::f64::consts::TAU * self.sigma_d * self.sigma_b),
            SensorKind::Range => -0.5 * ln(std::f64::consts::TAU) - ln(self.sigma_d),
        }
    }

    /// Log-density of the noise-free measurement of hypothesis `x_a` under
    /// hypothesis `x_b`'s noise model, `log P(z(x_a); z(x_b), eta)`, and its
    /// total gradient with respect to the sensor position. Both are up to a
    /// constant independent of `sensor`. Used by the mutual-information estimator.
    pub fn pair_log_density(&self, sensor: Vec2, x_a: Vec2, x_b: Vec2) -> (f64, Vec2) {
        self.pair_log_density_with(x_a, &Sight::new(sensor, x_a), x_b, &Sight::new(sensor, x_b))
    }

    /// [`SensorModel::pair_log_density`] with the per-hypothesis geometry
    /// computed once (O(M) square roots instead of O(M^2) in the MI estimate).
    #[inline]
    pub fn pair_log_density_with(&self, x_a: Vec2, a: &Sight, x_b: Vec2, b: &Sight) -> (f64, Vec2) {
        let l = self.pair_log_density_value(x_a, a, x_b, b);
        let grad = match self.kind {
            SensorKind::Position => {
                // z(x) = x does not move with the sensor; the noise ellipse turns with
                // the line of sight to x_b. d(along)/d(sensor) = -(r - along e) / dist.
                let r = x_a - x_b;
                let along = b.los.dot(&r);
                (r - b.los * along) * (self.along_excess() * along * b.inv_range)
            }
            // d(range)/d(sensor) = -los.
            SensorKind::Range => (b.los - a.los) * (-(a.range - b.range) / (self.sigma_d * self.sigma_d)),
        };
        (l, grad)
    }

    /// The log-density of [`SensorModel::pair_log_density_with`] alone, without its gradient.
    #[inline]
    pub fn pair_log_density_value(&self, x_a: Vec2, a: &Sight, x_b: Vec2, b: &Sight) -> f64 {
        match self.kind {
            SensorKind::Position => {
                let r = x_a - x_b;
                let along = b.los.dot(&r);
                -0.5 * (r.norm_squared() / (self.sigma_b * self.sigma_b) + self.along_excess() * along * along)
            }
            SensorKind::Range => {
                let r = a.range - b.range;
                -0.5 * r * r / (self.sigma_d * self.sigma_d)
            }
        }
    }

    /// One obstacle position (m) drawn from the prior that a single reading
    /// `z` taken at `sensor` gives: spread like this sensor's noise, `inflate`
    /// times wider; for a range reading, anywhere on the ring at that range.
    /// Draws two standard normals (and one uniform angle for range). A
    /// position reading's noise draw that no obstacle could have produced
    /// (across noise beyond the reading's range, or a source behind the
    /// sensor) is drawn again, at most [`PRIOR_DRAWS`] times in all: the prior
    /// is the noise distribution truncated to the possible sources.
    pub fn draw_prior(&self, sensor: Vec2, z: [f64; 2], inflate: f64, rng: &mut ChaCha8Rng) -> Vec2 {
        let a: f64 = rng.sample(StandardNormal);
        let b: f64 = rng.sample(StandardNormal);
        match self.kind {
            SensorKind::Position => {
                let range = (Vec2::new(z[0], z[1]) - sensor).norm();
                let possible = |a: f64, b: f64| {
                    let s = self.sigma_b * b / range;
                    s.abs() < 1.0 && range * (1.0 - s * s).sqrt() > self.sigma_d * a
                };
                let (mut a, mut b) = (inflate * a, inflate * b);
                for _ in 1..PRIOR_DRAWS {
                    if range < MIN_RANGE || possible(a, b) {
                        break;
                    }
                    a = inflate * rng.sample::<f64, _>(StandardNormal);
                    b = inflate * rng.sample::<f64, _>(StandardNormal);
                }
                self.source_of(sensor, z, a, b)
            }
            SensorKind::Range => {
                let r = (z[0] + inflate * self.sigma_d * a).max(0.0);
                let theta = std::f64::consts::PI * (2.0 * rng.random::<f64>() - 1.0);
                sensor + Vec2::new(cos(theta), sin(theta)) * r
            }
        }
    }

    /// The obstacle position from which a position sensor at `sensor` reads
    /// `z` with the noises `n_along`, `n_across` (standard normals, as in
    /// [`SensorModel::sample`]): the exact inverse of `sample`. The noise is
    /// along and across the line of sight to the obstacle, not to the
    /// reading, so the obstacle lies on the arc through the reading's range,
    /// not on the tangent: a reading 1.5 sigma_b = 45 m across at 78 m range
    /// lies 12 m farther out than the obstacle, and a tangent prior missed the
    /// obstacle by 5 of its sigmas along the line of sight. Across noise
    /// beyond the reading's range has no source; it is clamped to a right
    /// angle (see [`SensorModel::draw_prior`], which avoids it).
    pub fn source_of(&self, sensor: Vec2, z: [f64; 2], n_along: f64, n_across: f64) -> Vec2 {
        let zp = Vec2::new(z[0], z[1]);
        let range = (zp - sensor).norm();
        let e = line_of_sight(sensor, zp);
        if range < MIN_RANGE {
            let perp = Vec2::new(-e.y, e.x);
            return zp - e * (self.sigma_d * n_along) - perp * (self.sigma_b * n_across);
        }
        // In the obstacle's frame the reading is at angle atan2(sigma_b n_across, rho + sigma_d
        // n_along) off its line of sight, at range `range`: sin of that angle = sigma_b n_across / range.
        let s = (self.sigma_b * n_across / range).clamp(-1.0, 1.0);
        let c = (1.0 - s * s).sqrt();
        // The obstacle's line of sight: the reading's, turned back by that angle.
        let los = Vec2::new(e.x * c + e.y * s, e.y * c - e.x * s);
        sensor + los * (range * c - self.sigma_d * n_along)
    }

    /// Precision along the line of sight beyond the across one, 1/m^2.
    #[inline]
    fn along_excess(&self) -> f64 {
        1.0 / (self.sigma_d * self.sigma_d) - 1.0 / (self.sigma_b * self.sigma_b)
    }
}

/// One reading's terms of [`SensorModel::log_likelihood`] that do not depend
/// on the target ([`SensorModel::reading_terms`]).
#[derive(Debug, Clone, Copy)]
pub struct ReadingTerms {
    kind: SensorKind,
    sensor: [f64; 2],
    z: [f64; 2],
    /// sigma_b^2, m^2 (divided by, as `log_likelihood` does, for the same bits).
    across_var: f64,
    /// sigma_d^2, m^2.
    range_var: f64,
    /// [`SensorModel::along_excess`], 1/m^2.
    excess: f64,
}

/// Targets' positions as two coordinate arrays (x and y, m), with their
/// bounding box: [`ReadingTerms::log_likelihoods`]' input.
#[derive(Debug, Clone, Copy)]
pub struct Cloud<'a> {
    xs: &'a [f64],
    ys: &'a [f64],
    /// The least and the largest x and y, m.
    lo: [f64; 2],
    hi: [f64; 2],
}

impl<'a> Cloud<'a> {
    /// The targets `(xs[i], ys[i])` (the shorter array sets how many).
    pub fn new(xs: &'a [f64], ys: &'a [f64]) -> Self {
        let n = xs.len().min(ys.len());
        let (xs, ys) = (&xs[..n], &ys[..n]);
        // Four running extremes each, so the loop vectorises.
        let extremes = |v: &[f64]| {
            let (mut lo, mut hi) = ([f64::INFINITY; 4], [f64::NEG_INFINITY; 4]);
            let mut chunks = v.chunks_exact(4);
            for c in &mut chunks {
                for k in 0..4 {
                    lo[k] = if c[k] < lo[k] { c[k] } else { lo[k] };
                    hi[k] = if c[k] > hi[k] { c[k] } else { hi[k] };
                }
            }
            for &x in chunks.remainder() {
                lo[0] = lo[0].min(x);
                hi[0] = hi[0].max(x);
            }
            (lo.into_iter().fold(f64::INFINITY, f64::min), hi.into_iter().fold(f64::NEG_INFINITY, f64::max))
        };
        let ((x0, x1), (y0, y1)) = (extremes(xs), extremes(ys));
        Cloud { xs, ys, lo: [x0, y0], hi: [x1, y1] }
    }

    /// How many targets.
    pub fn len(&self) -> usize {
        self.xs.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.xs.is_empty()
    }

    /// Whether every target is certainly farther than [`MIN_RANGE`] from
    /// `sensor` (the box is, with a factor 2 to spare for rounding). False
    /// when a coordinate is not finite.
    fn clear_of(&self, sensor: [f64; 2]) -> bool {
        let gap = |k: usize| (self.lo[k] - sensor[k]).max(sensor[k] - self.hi[k]).max(0.0);
        let d2 = gap(0) * gap(0) + gap(1) * gap(1);
        d2 >= 4.0 * MIN_RANGE * MIN_RANGE
    }
}

impl ReadingTerms {
    /// [`SensorModel::log_likelihood`] of a position reading at `(x, y)`, the same bits.
    /// With `NEAR`, the near-sensor case is a select rather than a branch; without, the
    /// target must be farther than [`MIN_RANGE`] from the sensor.
    #[inline(always)]
    fn position_at<const NEAR: bool>(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.sensor[0], y - self.sensor[1]);
        let d2 = dx * dx + dy * dy;
        let (rx, ry) = (self.z[0] - x, self.z[1] - y);
        let dr = dx * rx + dy * ry;
        let along2 = if NEAR {
            let near = d2 < MIN_RANGE * MIN_RANGE;
            // x / 1 is x exactly, so both cases divide.
            (if near { rx * rx } else { dr * dr }) / if near { 1.0 } else { d2 }
        } else {
            dr * dr / d2
        };
        -0.5 * ((rx * rx + ry * ry) / self.across_var + along2 * self.excess)
    }

    /// [`SensorModel::log_likelihood`] of a range reading at `(x, y)`, the same bits.
    #[inline(always)]
    fn range_at(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.sensor[0], y - self.sensor[1]);
        let r = self.z[0] - (dx * dx + dy * dy).sqrt();
        -0.5 * r * r / self.range_var
    }

    /// The loop of [`ReadingTerms::add_log_likelihoods`], with `acc` when `ADD`.
    #[inline(always)]
    fn each<const ADD: bool>(&self, cloud: &Cloud, acc: &mut [f64], out: &mut [f64]) {
        let n = out.len();
        let (xs, ys) = (&cloud.xs[..n], &cloud.ys[..n]);
        let acc = if ADD { &mut acc[..n] } else { acc };
        // Branch-free loops over the two arrays, which the compiler runs in vector lanes; the
        // near-sensor select only when the cloud's box comes within MIN_RANGE of the sensor.
        macro_rules! over {
            ($f:expr) => {
                if ADD {
                    for (((o, a), &x), &y) in out.iter_mut().zip(acc.iter_mut()).zip(xs).zip(ys) {
                        let l = $f(x, y);
                        *a += l;
                        *o = l;
                    }
                } else {
                    for ((o, &x), &y) in out.iter_mut().zip(xs).zip(ys) {
                        *o = $f(x, y);
                    }
                }
            };
        }
        match self.kind {
            SensorKind::Position if cloud.clear_of(self.sensor) => over!(|x, y| self.position_at::<false>(x, y)),
            SensorKind::Position => over!(|x, y| self.position_at::<true>(x, y)),
            SensorKind::Range => over!(|x, y| self.range_at(x, y)),
        }
    }

    /// `out[i]` = [`SensorModel::log_likelihood`] of the reading at target i of `cloud`,
    /// the same bits, for every `i` of `out` (the cloud at least as long). The filter
    /// evaluates M targets per reading.
    pub fn log_likelihoods(&self, cloud: &Cloud, out: &mut [f64]) {
        assert!(cloud.len() >= out.len(), "a target per output");
        crate::simd::wide(Each::<false> { terms: self, cloud, acc: &mut [], out });
    }

    /// [`ReadingTerms::log_likelihoods`] into `out`, each also added to `acc[i]` (the
    /// same bits as `acc[i] += log_likelihood(..)`), in one pass.
    pub fn add_log_likelihoods(&self, cloud: &Cloud, acc: &mut [f64], out: &mut [f64]) {
        assert!(cloud.len() >= out.len() && acc.len() >= out.len(), "a target and a sum per output");
        crate::simd::wide(Each::<true> { terms: self, cloud, acc, out });
    }
}

/// [`ReadingTerms`]' loop, run through [`crate::simd::wide`].
struct Each<'a, 'b, const ADD: bool> {
    terms: &'a ReadingTerms,
    cloud: &'a Cloud<'b>,
    acc: &'a mut [f64],
    out: &'a mut [f64],
}

impl<const ADD: bool> crate::simd::Kernel for Each<'_, '_, ADD> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        self.terms.each::<ADD>(self.cloud, self.acc, self.out);
    }
}

/// Line of sight from a sensor to one hypothesis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sight {
    /// Unit vector from the sensor to the hypothesis.
    pub los: Vec2,
    /// Distance, m.
    pub range: f64,
    /// 1 / distance, 1/m.
    pub inv_range: f64,
}

impl Sight {
    /// The line of sight from `sensor` to `target`.
    #[inline]
    pub fn new(sensor: Vec2, target: Vec2) -> Self {
        let d = target - sensor;
        let range = d.norm().max(MIN_RANGE);
        Sight { los: d / range, range, inv_range: 1.0 / range }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pos() -> SensorModel {
        SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 }
    }

    proptest::proptest! {
        #[test]
        fn reading_terms_give_the_bits_of_log_likelihood_one_reading_after_another(
            targets in proptest::collection::vec((-60.0..60.0f64, -60.0..60.0f64, 0u8..16), 0..23),
            start in proptest::collection::vec(-50.0..0.0f64, 23),
            readings in proptest::collection::vec(
                (0.1..5.0f64, 0.1..30.0f64, proptest::bool::ANY, -60.0..60.0f64, -60.0..60.0f64, -9.0..9.0f64),
                0..5,
            ),
        ) {
            let sensor_at = |j: usize| Vec2::new(3.0 - j as f64, -4.0);
            // Some targets on a sensor itself or within 1e-9 m of it (the line of sight's x-axis case),
            // or just beyond; clouds without any near one take the loop without the select.
            let targets_of = |j: usize| -> Vec<[f64; 2]> {
                let sensor = sensor_at(j);
                targets
                    .iter()
                    .map(|&(x, y, k)| match k {
                        0 => [sensor.x, sensor.y],
                        1 => [sensor.x + 3e-10, sensor.y - 2e-10],
                        2 => [sensor.x + 2.5e-9, sensor.y],
                        _ => [x + j as f64, y],
                    })
                    .collect()
            };
            let models: Vec<SensorModel> = readings
                .iter()
                .map(|&(sigma_d, sigma_b, range, ..)| {
                    let kind = if range { SensorKind::Range } else { SensorKind::Position };
                    SensorModel { kind, sigma_d, sigma_b }
                })
                .collect();
            let zs: Vec<[f64; 2]> = readings.iter().map(|r| [r.3, r.4 + r.5]).collect();
            let sets: Vec<Vec<[f64; 2]>> = (0..readings.len()).map(targets_of).collect();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let terms: Vec<ReadingTerms> =
                models.iter().zip(&zs).enumerate().map(|(j, (m, z))| m.reading_terms(sensor_at(j), *z)).collect();
            let mut acc = start[..targets.len()].to_vec();
            for (r, set) in terms.iter().zip(&sets) {
                let xs: Vec<f64> = set.iter().map(|t| t[0]).collect();
                let ys: Vec<f64> = set.iter().map(|t| t[1]).collect();
                let mut out = vec![0.0; set.len()];
                let cloud = Cloud::new(&xs, &ys);
                r.add_log_likelihoods(&cloud, &mut acc, &mut out);
                let mut alone = vec![0.0; set.len()];
                r.log_likelihoods(&cloud, &mut alone);
                proptest::prop_assert_eq!(bits(&alone), bits(&out));
            }
            let mut want = start[..targets.len()].to_vec();
            for (j, (m, z)) in models.iter().zip(&zs).enumerate() {
                for (w, t) in want.iter_mut().zip(&sets[j]) {
                    *w += m.log_likelihood(sensor_at(j), Vec2::new(t[0], t[1]), *z);
                }
            }
            proptest::prop_assert_eq!(bits(&acc), bits(&want));
        }

        #[test]
        fn source_of_inverts_sample(
            x in -200.0..200.0f64, y in -200.0..200.0f64, a in -4.0..4.0f64, b in -4.0..4.0f64,
            sigma_b in 1.0..30.0f64,
        ) {
            let s = SensorModel { sigma_b, ..pos() };
            let (sensor, target) = (Vec2::new(150.0, 0.0), Vec2::new(x, y));
            // Noise beyond the obstacle's own range has no inverse (the reading wraps past the sensor).
            proptest::prop_assume!((target - sensor).norm() > 1.0 + (sigma_b * b).abs() + (s.sigma_d * a).abs());
            let z = s.sample(sensor, target, a, b);
            let back = s.source_of(sensor, z, a, b);
            proptest::prop_assert!((back - target).norm() < 1e-8, "{back:?} vs {target:?}");
        }
    }

    #[test]
    fn a_prior_point_is_never_a_source_the_sensor_could_not_have_seen() {
        // 45 m across at 78 m (sigma_b 30, inflated 1.5): one noise draw in twelve has no source
        // and is drawn again.
        let s = SensorModel { sigma_d: 3.0, sigma_b: 30.0, ..pos() };
        let sensor = Vec2::new(150.0, 0.0);
        let z = [75.0, -20.0];
        let range = (Vec2::new(z[0], z[1]) - sensor).norm();
        let mut rng = crate::rng::stream(2, crate::rng::Purpose::Filter, 0);
        for _ in 0..5000 {
            let p = s.draw_prior(sensor, z, 1.5, &mut rng);
            // The reading's offset across this source's line of sight is the across noise that
            // produced it; a clamped draw would sit at exactly the reading's range.
            let e = line_of_sight(sensor, p);
            let r = Vec2::new(z[0], z[1]) - p;
            let (across, along) = ((e.x * r.y - e.y * r.x).abs(), e.dot(&r));
            assert!(across < 0.999 * range, "{p:?}: across noise {across} m, the reading is {range} m away");
            assert!(
                (p - sensor).dot(&(Vec2::new(z[0], z[1]) - sensor)) > 0.0 && along.abs() < 6.0 * 1.5 * 3.0,
                "{p:?}"
            );
        }
    }

    #[test]
    fn the_prior_of_a_reading_far_across_holds_the_obstacle_at_its_range() {
        // A 30 m-across sensor at 78 m reads 1.5 sigma across: the reading is 12 m farther out.
        let s = SensorModel { sigma_d: 3.0, sigma_b: 30.0, ..pos() };
        let (sensor, target) = (Vec2::new(150.0, 0.0), Vec2::new(75.0, -20.0));
        let z = s.sample(sensor, target, 0.0, 1.5);
        assert!(((Vec2::new(z[0], z[1]) - sensor).norm() - (target - sensor).norm()) > 10.0);
        let mut rng = crate::rng::stream(1, crate::rng::Purpose::Filter, 0);
        let prior: Vec<Vec2> = (0..4000).map(|_| s.draw_prior(sensor, z, 1.0, &mut rng)).collect();
        // The obstacle is a typical prior point: many prior points lie within 3 m of it.
        let near = prior.iter().filter(|p| (*p - target).norm() < 3.0).count();
        assert!(near >= 20, "{near} of 4000 prior points within 3 m of the obstacle");
    }

    #[test]
    fn position_likelihood_is_sharper_along_line_of_sight() {
        let s = pos();
        let sensor = Vec2::new(0.0, 0.0);
        let target = Vec2::new(50.0, 0.0);
        // 3 m error along the line of sight vs 3 m across it.
        let along = s.log_likelihood(sensor, target, [53.0, 0.0]);
        let across = s.log_likelihood(sensor, target, [50.0, 3.0]);
        assert!((along - (-4.5)).abs() < 1e-12);
        assert!((across - (-0.045)).abs() < 1e-12);
    }

    #[test]
    fn range_likelihood_depends_only_on_distance() {
        let s = SensorModel { kind: SensorKind::Range, ..pos() };
        let a = s.log_likelihood(Vec2::zeros(), Vec2::new(10.0, 0.0), [10.5, 0.0]);
        let b = s.log_likelihood(Vec2::zeros(), Vec2::new(0.0, 10.0), [10.5, 0.0]);
        assert!((a - b).abs() < 1e-12 && (a + 0.125).abs() < 1e-12);
    }

    #[test]
    fn samples_have_the_stated_spread_along_and_across() {
        let s = pos();
        let mut rng = crate::rng::stream(1, crate::rng::Purpose::SensorNoise, 0);
        let sensor = Vec2::new(0.0, 0.0);
        let target = Vec2::new(0.0, 40.0);
        let n = 20000;
        let (mut sx, mut sy) = (0.0, 0.0);
        for _ in 0..n {
            let z = s.sample(sensor, target, rng.sample(StandardNormal), rng.sample(StandardNormal));
            sx += (z[0] - target.x).powi(2);
            sy += (z[1] - target.y).powi(2);
        }
        // Line of sight is the y axis: 1 m along y, 10 m across (x).
        let (stdx, stdy) = ((sx / n as f64).sqrt(), (sy / n as f64).sqrt());
        assert!((stdx - 10.0).abs() < 0.3, "{stdx}");
        assert!((stdy - 1.0).abs() < 0.03, "{stdy}");
    }

    #[test]
    fn pair_density_gradient_matches_finite_differences() {
        for kind in [SensorKind::Position, SensorKind::Range] {
            let s = SensorModel { kind, ..pos() };
            let (x_a, x_b) = (Vec2::new(5.0, 1.0), Vec2::new(3.0, 4.0));
            let sensor = Vec2::new(-20.0, 7.0);
            let (_, g) = s.pair_log_density(sensor, x_a, x_b);
            let h = 1e-6;
            for i in 0..2 {
                let mut e = Vec2::zeros();
                e[i] = h;
                let fd = (s.pair_log_density(sensor + e, x_a, x_b).0 - s.pair_log_density(sensor - e, x_a, x_b).0)
                    / (2.0 * h);
                assert!((fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()), "{kind:?} {i}: {fd} vs {}", g[i]);
            }
        }
    }
}
