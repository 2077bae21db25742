//! Particle filter over the obstacle state `[px, py, vx, vy]` (m, m/s).

use nalgebra::Matrix4;
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use swarm_common::math::{exp, exp_nonpositive, exp_nonpositive_or_zero, largest, ln, ln_positive, powf};
use swarm_common::messages::Measurement;
use swarm_common::motion::ObstacleModel;
use swarm_common::rng::StandardNormal;
use swarm_common::sensor::{Cloud, SensorModel};
use swarm_common::simd;
use swarm_common::{Mat2, Vec2};

/// Obstacle state hypothesis `[px, py, vx, vy]`.
pub type State = [f64; 4];

/// Filter parameters: the scenario's `[filter]` section itself, so a new
/// parameter is declared (with its default and docs) in one place.
pub use swarm_common::config::Filter as FilterSettings;

/// How much wider than one reading's noise the prior it gives is drawn.
const PRIOR_INFLATION: f64 = 1.5;

/// Most stages one step's progressive correction is split into (the readings
/// of a step are applied together; what is left after the last stage is
/// applied at once).
const MAX_TEMPERING_STAGES: usize = 8;

/// Bisection steps for a tempering stage's exponent: lambda to 2^-16 of what
/// remains, far finer than the effective-sample-size floor it aims at needs.
const TEMPERING_BISECTIONS: usize = 16;

/// The normalised weights `exp(lnw + lambda * lls)` written into `out`, and
/// their effective sample size; `None` when every weight is zero.
fn weigh(lnw: &[f64], lls: &[f64], lambda: f64, out: &mut Vec<f64>) -> Option<f64> {
    simd::wide(Weigh { lnw, lls, lambda, out })
}

#[inline(always)]
fn weigh_in_lanes(lnw: &[f64], lls: &[f64], lambda: f64, out: &mut Vec<f64>) -> Option<f64> {
    out.clear();
    out.extend(lnw.iter().zip(lls).map(|(w, l)| w + lambda * l));
    let max = largest(f64::NEG_INFINITY, out);
    if !max.is_finite() {
        return None;
    }
    let (mut s1, mut s2) = (0.0, 0.0);
    for v in out.iter_mut() {
        *v = exp_nonpositive_or_zero(*v - max);
        s1 += *v;
        s2 += *v * *v;
    }
    let inv = 1.0 / s1;
    out.iter_mut().for_each(|v| *v *= inv);
    Some(s1 * s1 / s2)
}

/// Effective sample size of `exp(lnw + lambda * lls)`.
fn ess_at(lnw: &[f64], lls: &[f64], lambda: f64) -> f64 {
    simd::wide(EssAt { lnw, lls, lambda })
}

#[inline(always)]
fn ess_in_lanes(lnw: &[f64], lls: &[f64], lambda: f64) -> f64 {
    let max = lnw.iter().zip(lls).map(|(w, l)| w + lambda * l).fold(f64::NEG_INFINITY, f64::max);
    let (mut s1, mut s2) = (0.0, 0.0);
    for (w, l) in lnw.iter().zip(lls) {
        let v = exp_nonpositive_or_zero(w + lambda * l - max);
        s1 += v;
        s2 += v * v;
    }
    s1 * s1 / s2
}

// The filter's loops over its particles, run through `simd::wide` (AVX2 where the CPU has
// it, the same bits).
struct Weigh<'a> {
    lnw: &'a [f64],
    lls: &'a [f64],
    lambda: f64,
    out: &'a mut Vec<f64>,
}

impl simd::Kernel for Weigh<'_> {
    type Output = Option<f64>;
    #[inline(always)]
    fn run(self) -> Option<f64> {
        weigh_in_lanes(self.lnw, self.lls, self.lambda, self.out)
    }
}

struct EssAt<'a> {
    lnw: &'a [f64],
    lls: &'a [f64],
    lambda: f64,
}

impl simd::Kernel for EssAt<'_> {
    type Output = f64;
    #[inline(always)]
    fn run(self) -> f64 {
        ess_in_lanes(self.lnw, self.lls, self.lambda)
    }
}

struct FuseAssociated<'a, 'b>(&'a mut ParticleFilter, &'b [Mixture]);

impl simd::Kernel for FuseAssociated<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        self.0.fuse_associated_in_lanes(self.1);
    }
}

struct MixtureLogLikelihoods<'a, 'b>(&'a mut ParticleFilter, &'b [Mixture]);

impl simd::Kernel for MixtureLogLikelihoods<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        self.0.mixture_log_likelihoods_in_lanes(self.1);
    }
}

struct RefreshLogWeights<'a>(&'a mut ParticleFilter);

impl simd::Kernel for RefreshLogWeights<'_> {
    type Output = ();
    #[inline(always)]
    fn run(self) {
        self.0.refresh_log_weights_in_lanes();
    }
}

/// One reading to fuse: the measurement, its sensor model, and how many steps
/// ago it was taken (at most the filter's history).
#[derive(Debug, Clone, Copy)]
pub struct Reading {
    /// The measurement.
    pub z: Measurement,
    /// The model of the sensor that took it.
    pub model: SensorModel,
    /// Steps between when it was taken and now.
    pub lag: usize,
}

/// One scan's likelihood of a track under uncertain association:
/// `miss + sum_j c_j g_j(x)` ([`ParticleFilter::fuse_mixtures`]).
#[derive(Debug, Clone)]
pub struct Mixture {
    /// `ln miss`: the weight of the track having no reading in the scan.
    pub log_miss: f64,
    /// Each reading that may be the track's, with `ln c_j`.
    pub terms: Vec<(Reading, f64)>,
}

/// What a fusion multiplies the weights by.
#[derive(Clone, Copy)]
enum Likelihood<'a> {
    /// The product of the readings' likelihoods (labelled readings).
    Product(&'a [Reading]),
    /// The product of scans' mixtures ([`ParticleFilter::fuse_mixtures`]).
    Mixtures(&'a [Mixture]),
}

impl Likelihood<'_> {
    fn lags(&self) -> Vec<usize> {
        match self {
            Likelihood::Product(r) => r.iter().map(|r| r.lag).collect(),
            Likelihood::Mixtures(m) => m.iter().flat_map(|x| x.terms.iter().map(|(r, _)| r.lag)).collect(),
        }
    }
}

/// Silverman's rule for the Gaussian kernel of a regularised particle filter
/// (Musso, Oudjane and Le Gland 2001): the bandwidth, relative to the sample's
/// covariance square root, that minimises the mean integrated squared error
/// of a Gaussian density estimated from `m` samples in `d` dimensions,
/// `(4 / (m (d + 2)))^(1 / (d + 4))`. 0.37 for M = 2000 in 4-D, 0.30 for 10000.
pub fn silverman_bandwidth(m: usize, d: usize) -> f64 {
    powf(4.0 / (m as f64 * (d as f64 + 2.0)), 1.0 / (d as f64 + 4.0))
}

/// Weighted mean and covariance of the particle set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Weighted mean `[px, py, vx, vy]`.
    pub mean: State,
    /// Weighted covariance (4x4, m^2 / m^2/s / m^2/s^2 blocks).
    pub cov: Matrix4<f64>,
}

impl Estimate {
    /// Mean position, m.
    pub fn position(&self) -> Vec2 {
        Vec2::new(self.mean[0], self.mean[1])
    }
    /// Mean velocity, m/s.
    pub fn velocity(&self) -> Vec2 {
        Vec2::new(self.mean[2], self.mean[3])
    }
    /// 2x2 blocks (position-position, position-velocity, velocity-velocity).
    pub fn blocks(&self) -> (Mat2, Mat2, Mat2) {
        let c = &self.cov;
        (
            c.fixed_view::<2, 2>(0, 0).into_owned(),
            c.fixed_view::<2, 2>(0, 2).into_owned(),
            c.fixed_view::<2, 2>(2, 2).into_owned(),
        )
    }
}

/// A bootstrap particle filter with systematic resampling.
#[derive(Debug, Clone)]
pub struct ParticleFilter {
    settings: FilterSettings,
    /// Steps of position history kept per particle, so a measurement up to
    /// this many steps old is weighted by the particle's state when it was taken.
    history_steps: usize,
    particles: Vec<State>,
    weights: Vec<f64>,
    rng: ChaCha8Rng,
    initialized: bool,
    /// Positions of each particle's ancestry at the last `len` steps, carried
    /// through resampling, slot by slot (slot `(head - lag) mod len`): its M
    /// x coordinates, then its M y coordinates ([`Self::history_slot`]). A
    /// lag's coordinates are contiguous arrays, as a reading reads them
    /// ([`ReadingTerms::log_likelihoods`]), in one allocation.
    history: Vec<f64>,
    head: usize,
    reseeds: usize,
    /// The step length of the last prediction, s (0 before the first: no past).
    last_dt: f64,
    /// Whether every weight is 1/M (then their logarithm is one number).
    uniform: bool,
    /// Scratch kept between steps: summed log-likelihoods, one reading's, log-weights, new weights.
    lls: Vec<f64>,
    column: Vec<f64>,
    lnw: Vec<f64>,
    next: Vec<f64>,
}

impl ParticleFilter {
    /// An empty filter keeping `history_steps` steps of each particle's past
    /// positions; it initialises itself from its first measurement.
    pub fn new(settings: FilterSettings, history_steps: usize, rng: ChaCha8Rng) -> Self {
        let m = settings.particles;
        let len = history_steps + 1;
        ParticleFilter {
            settings,
            history_steps,
            particles: vec![[0.0; 4]; m],
            weights: vec![1.0 / m as f64; m],
            rng,
            initialized: false,
            history: vec![0.0; 2 * m * len],
            head: 0,
            reseeds: 0,
            last_dt: 0.0,
            uniform: true,
            lls: Vec::new(),
            column: Vec::new(),
            lnw: Vec::new(),
            next: Vec::new(),
        }
    }

    fn history_len(&self) -> usize {
        self.history_steps + 1
    }

    /// Records every particle's current position as the newest history entry.
    fn record_history(&mut self) {
        let m = self.particles.len();
        let (xs, ys) = self.history[2 * self.head * m..2 * (self.head + 1) * m].split_at_mut(m);
        for ((x, y), p) in xs.iter_mut().zip(ys).zip(&self.particles) {
            (*x, *y) = (p[0], p[1]);
        }
    }

    /// The particles' positions `slot` of the history holds (x and y, m).
    fn history_slot(&self, slot: usize) -> (&[f64], &[f64]) {
        let m = self.particles.len();
        self.history[2 * slot * m..2 * (slot + 1) * m].split_at(m)
    }

    /// Where particle `i`'s x and y are in `slot` of the history.
    fn history_at(&self, slot: usize, i: usize) -> (usize, usize) {
        let m = self.particles.len();
        (2 * slot * m + i, (2 * slot + 1) * m + i)
    }

    /// [`Self::history_slot`] as the targets of a reading's likelihood.
    fn cloud(&self, slot: usize) -> Cloud<'_> {
        let (xs, ys) = self.history_slot(slot);
        Cloud::new(xs, ys)
    }

    /// The history slot of `lag` steps ago.
    fn slot_of(&self, lag: usize) -> usize {
        let len = self.history_len();
        (self.head + len - lag) % len
    }

    /// Position of particle `i` `lag` steps ago (lag <= history_steps).
    #[cfg(test)]
    fn position_at(&self, i: usize, lag: usize) -> Vec2 {
        let (x, y) = self.history_at(self.slot_of(lag), i);
        Vec2::new(self.history[x], self.history[y])
    }

    /// Whether a prior has been drawn yet.
    pub fn is_initialized(&self) -> bool {
        self.initialized
    }

    /// The particles.
    pub fn particles(&self) -> &[State] {
        &self.particles
    }

    /// The normalised weights.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Draws the prior from one measurement: positions spread like the
    /// sensor noise (inflated 1.5x, so the prior is wider than one reading),
    /// velocities around zero with `init_velocity_std`.
    pub fn initialize(&mut self, z: &Measurement, model: &SensorModel) {
        for i in 0..self.particles.len() {
            self.particles[i] = self.draw_around(z, model);
        }
        self.weights.fill(1.0 / self.particles.len() as f64);
        self.uniform = true;
        self.initialized = true;
        // Before the first measurement there is no past: every lag sees the prior.
        for _ in 0..self.history_len() {
            self.head = (self.head + 1) % self.history_len();
            self.record_history();
        }
    }

    /// One state drawn from the prior a single measurement gives (see [`ParticleFilter::initialize`]).
    fn draw_around(&mut self, z: &Measurement, model: &SensorModel) -> State {
        let pos = model.draw_prior(z.sensor(), z.value, PRIOR_INFLATION, &mut self.rng);
        let vx: f64 = self.rng.sample(StandardNormal);
        let vy: f64 = self.rng.sample(StandardNormal);
        let s = self.settings.init_velocity_std;
        [pos.x, pos.y, vx * s, vy * s]
    }

    /// Advances every particle by `dt` seconds under constant velocity plus
    /// white acceleration noise (Eq. 1).
    pub fn predict(&mut self, dt: f64) {
        let model = ObstacleModel { accel_std: self.settings.accel_noise };
        for p in self.particles.iter_mut() {
            let noise = [self.rng.sample(StandardNormal), self.rng.sample(StandardNormal)];
            *p = model.propagate(p, noise, dt);
        }
        self.head = (self.head + 1) % self.history_len();
        self.record_history();
        self.last_dt = dt;
    }

    /// Multiplies the weights by the likelihood of `z` and renormalises.
    pub fn update(&mut self, z: &Measurement, model: &SensorModel) {
        self.update_lagged(z, model, 0);
    }

    /// Like [`ParticleFilter::update`] for a measurement taken `lag` steps
    /// ago: each particle is weighted by where its ancestry was then.
    /// `lag` must not exceed `history_steps`.
    pub fn update_lagged(&mut self, z: &Measurement, model: &SensorModel, lag: usize) {
        self.fuse(&[Reading { z: *z, model: *model, lag }]);
    }

    /// Fuses every reading of a step in one pass over the particles: their
    /// log-likelihoods are summed, the weights normalised once, and the set
    /// resampled only if progressive correction needs it. A reading taken
    /// `lag` steps ago weighs each particle by where its ancestry was then.
    ///
    /// Divergence gate: when even the closest particle is more than
    /// `reseed_gate` sigma from a current reading (lag 0), the set has
    /// lost the obstacle (typically locked onto a wrong velocity after a
    /// prior drawn from an unlucky first reading), and reweighting alone
    /// would only shrink it further around the wrong state. A fraction of the
    /// particles, evenly spaced in the set, is then re-drawn around the first
    /// such reading as at initialisation before weighting (sensor resetting,
    /// Lenser and Veloso 2000). A consistent filter never trips it, and then
    /// draws no random numbers for it.
    pub fn fuse(&mut self, readings: &[Reading]) {
        if readings.is_empty() {
            return;
        }
        self.fuse_with(Likelihood::Product(readings));
    }

    /// Multiplies each particle's weight by the product of scans' mixtures
    /// `miss + sum_j c_j g_j(x)` ([`Mixture`], `g_j` the density of reading j at
    /// the particle's position when it was taken), in one
    /// pass (and one progressive correction), as [`ParticleFilter::fuse`]
    /// fuses a step's labelled readings together.
    pub fn fuse_mixtures(&mut self, mixtures: &[Mixture]) {
        if mixtures.iter().all(|x| x.terms.is_empty()) {
            return;
        }
        self.fuse_with(Likelihood::Mixtures(mixtures));
    }

    /// Fuses scans whose terms carry association probabilities: each mixture's
    /// `terms` are `(reading j, ln beta_j)`, and `log_miss` is `ln beta_0'`, the
    /// weight of the track existing unread. The particles are weighed by
    /// `beta_0' + sum_j beta_j g_j(x) / l_j`, with `l_j` this filter's own
    /// predicted likelihood of reading j (`sum_i w_i g_j(x_i)`,
    /// taken before any of the scans is applied), so the posterior gives each
    /// reading exactly its association probability of the track's mass.
    pub fn fuse_associated(&mut self, mixtures: &[Mixture]) {
        simd::wide(FuseAssociated(self, mixtures));
    }

    #[inline(always)]
    fn fuse_associated_in_lanes(&mut self, mixtures: &[Mixture]) {
        let mixtures: Vec<&Mixture> = mixtures.iter().filter(|x| !x.terms.is_empty()).collect();
        if mixtures.is_empty() {
            return;
        }
        for (r, _) in mixtures.iter().flat_map(|x| &x.terms) {
            assert!(r.lag <= self.history_steps, "lag {} beyond the kept history", r.lag);
        }
        let m = self.particles.len();
        // One pass per reading: its log-density at each particle, whose weighted sum is l_j and
        // whose scaled values make the mixture's, with l_j fixed for any later tempering stage.
        let mut fixed = Vec::with_capacity(mixtures.len());
        let mut product = vec![1.0; m];
        let mut value_of = vec![0.0; m];
        let mut column: Vec<f64> = Vec::with_capacity(m);
        let mut scaled: Vec<Vec<f64>> = Vec::new();
        let mut clouds = std::collections::BTreeMap::new();
        for x in &mixtures {
            scaled.clear();
            let mut terms = Vec::with_capacity(x.terms.len());
            let mut weights = Vec::with_capacity(x.terms.len());
            for (r, log_beta) in &x.terms {
                column.clear();
                column.resize(m, 0.0);
                let cloud = clouds.entry(r.lag).or_insert_with(|| self.cloud(self.slot_of(r.lag)));
                r.model.reading_terms(r.z.sensor(), r.z.value).log_likelihoods(cloud, &mut column);
                let top = largest(f64::NEG_INFINITY, &column);
                column.iter_mut().for_each(|v| *v = exp_nonpositive(*v - top));
                let sum: f64 = column.iter().zip(&self.weights).map(|(e, w)| e * w).sum();
                // Only particles of no weight near the reading: it says nothing of this track's.
                if !(sum > 0.0 && sum.is_finite()) {
                    continue;
                }
                // g_j(x) / l_j = e_j(x) / sum_j, with l_j = exp(top + normaliser) sum_j.
                terms.push((*r, log_beta - top - ln(sum) - r.model.log_normaliser()));
                weights.push(exp(*log_beta) / sum);
                scaled.push(column.clone());
            }
            let miss = exp(x.log_miss);
            value_of.fill(miss);
            for (col, k) in scaled.iter().zip(&weights) {
                for (v, e) in value_of.iter_mut().zip(col) {
                    *v += k * e;
                }
            }
            let peak = largest(0.0, &value_of);
            for (p, v) in product.iter_mut().zip(&value_of) {
                *p *= v / peak;
            }
            fixed.push(Mixture { log_miss: x.log_miss, terms });
        }
        self.lls.clear();
        self.lls.extend(product.iter().map(|p| ln_positive(p.max(f64::MIN_POSITIVE))));
        self.temper(Likelihood::Mixtures(&fixed));
    }

    /// The weighted mean and covariance of the particles' positions `lag`
    /// steps ago (m, m^2).
    pub fn position_moments_at(&self, lag: usize) -> (Vec2, Mat2) {
        let (xs, ys) = self.history_slot(self.slot_of(lag.min(self.history_steps)));
        let mut mean = Vec2::zeros();
        for ((&x, &y), &w) in xs.iter().zip(ys).zip(&self.weights) {
            mean += Vec2::new(x, y) * w;
        }
        let mut cov = Mat2::zeros();
        for ((&x, &y), &w) in xs.iter().zip(ys).zip(&self.weights) {
            let d = Vec2::new(x, y) - mean;
            cov += d * d.transpose() * w;
        }
        (mean, cov)
    }

    fn fuse_with(&mut self, likelihood: Likelihood) {
        for lag in likelihood.lags() {
            assert!(lag <= self.history_steps, "lag {lag} beyond the kept history");
        }
        if let Likelihood::Product(readings) = likelihood
            && let Some(lost) = self.log_likelihoods(readings, true)
        {
            self.reseed(&readings[lost].z, &readings[lost].model);
            self.log_likelihoods(readings, false);
        }
        if let Likelihood::Mixtures(mixtures) = likelihood {
            self.mixture_log_likelihoods(mixtures);
        }
        self.temper(likelihood);
    }

    /// The weights times `exp(self.lls)` (the likelihood of `likelihood`, already in
    /// `self.lls`), by progressive correction when it is too sharp.
    fn temper(&mut self, likelihood: Likelihood) {
        // Progressive correction (Musso, Oudjane and Le Gland): readings that would leave fewer
        // than `tempering_threshold * M` effective particles are applied in stages, each a power
        // lambda of their likelihood that keeps that many, with resampling and the kernel move in
        // between. Applied at once, such a reading left ESS = 3 of 2000 after the lone robot's
        // second reading and collapsed the cross-range spread it cannot observe (to 0.3 m at
        // 8-12 m of error, case 2 seed 86).
        let floor = self.settings.tempering_threshold * self.particles.len() as f64;
        let mut remaining = 1.0;
        // Whether `self.next` holds the weights after the `remaining` power.
        let mut ready = false;
        for _ in 0..MAX_TEMPERING_STAGES {
            self.refresh_log_weights();
            let Some(ess) = weigh(&self.lnw, &self.lls, remaining, &mut self.next) else {
                // Every particle lost (cannot happen with Gaussian likelihoods): keep the weights
                // as they are (the prior, or what the stages so far made of it).
                return;
            };
            ready = true;
            if floor <= 0.0 || ess >= floor {
                break;
            }
            // ESS falls as lambda grows: bisect for the stage that keeps `floor`.
            let (mut lo, mut hi) = (0.0, remaining);
            for _ in 0..TEMPERING_BISECTIONS {
                let mid = 0.5 * (lo + hi);
                if ess_at(&self.lnw, &self.lls, mid) >= floor { lo = mid } else { hi = mid }
            }
            if lo <= 0.0 {
                break;
            }
            self.reweight(lo);
            ready = false;
            remaining -= lo;
            self.resample();
            match likelihood {
                Likelihood::Product(readings) => {
                    self.log_likelihoods(readings, false);
                }
                Likelihood::Mixtures(mixtures) => self.mixture_log_likelihoods(mixtures),
            }
        }
        if ready {
            self.adopt_next();
        } else {
            self.reweight(remaining);
        }
    }

    /// Sums the readings' log-likelihoods of every particle into `self.lls`.
    /// With `gate`, returns the first current reading that no particle is
    /// within `reseed_gate` sigma of.
    fn log_likelihoods(&mut self, readings: &[Reading], gate: bool) -> Option<usize> {
        let m = self.particles.len();
        let bound = -0.5 * self.settings.reseed_gate * self.settings.reseed_gate;
        let gate = gate && self.settings.reseed_gate > 0.0;
        let mut lls = std::mem::take(&mut self.lls);
        lls.clear();
        lls.resize(m, 0.0);
        let mut column = std::mem::take(&mut self.column);
        column.resize(m, 0.0);
        let mut lost = None;
        let mut clouds = std::collections::BTreeMap::new();
        for (j, r) in readings.iter().enumerate() {
            let cloud = clouds.entry(r.lag).or_insert_with(|| self.cloud(self.slot_of(r.lag)));
            r.model.reading_terms(r.z.sensor(), r.z.value).add_log_likelihoods(cloud, &mut lls, &mut column);
            // Lost: the largest log-likelihood is finite and below the bound. Asked as whether any
            // particle reaches the bound (most readings have one among the first few particles),
            // and only then whether any is finite: the same answer without a pass over them all.
            if gate
                && lost.is_none()
                && r.lag == 0
                && !column.iter().any(|&l| l >= bound)
                && column.iter().any(|&l| l > f64::NEG_INFINITY)
            {
                lost = Some(j);
            }
        }
        self.lls = lls;
        self.column = column;
        lost
    }

    /// `self.lls`: each particle's `sum_s ln(miss_s + sum_j c_sj g_sj(x))` over
    /// the mixtures s ([`ParticleFilter::fuse_mixtures`]), up to a constant
    /// (which normalising the weights removes). Each mixture is evaluated in
    /// plain numbers, scaled by its largest term, and the scans' products take
    /// one logarithm per particle: the scaled factors lie in (0, 1] and each is
    /// at least its miss weight over its largest value; a product that still
    /// underflows is floored at the least positive number (the particle then
    /// keeps a weight of about nothing, as it would have).
    fn mixture_log_likelihoods(&mut self, mixtures: &[Mixture]) {
        simd::wide(MixtureLogLikelihoods(self, mixtures));
    }

    #[inline(always)]
    fn mixture_log_likelihoods_in_lanes(&mut self, mixtures: &[Mixture]) {
        let m = self.particles.len();
        let mut product = vec![1.0; m];
        let mut column: Vec<f64> = Vec::with_capacity(m);
        let mut scratch = vec![0.0; m];
        let mut value_of = vec![0.0; m];
        let mut clouds = std::collections::BTreeMap::new();
        for mixture in mixtures.iter().filter(|x| !x.terms.is_empty()) {
            // ln of each term per particle, then the terms' sum with the miss weight, in plain
            // numbers relative to the mixture's largest log term.
            let mut logs: Vec<Vec<f64>> = Vec::with_capacity(mixture.terms.len());
            let mut top = mixture.log_miss;
            for (r, log_c) in &mixture.terms {
                let (sensor, value) = (r.z.sensor(), r.z.value);
                let offset = log_c + r.model.log_normaliser();
                column.clear();
                column.resize(m, offset);
                let cloud = clouds.entry(r.lag).or_insert_with(|| self.cloud(self.slot_of(r.lag)));
                r.model.reading_terms(sensor, value).add_log_likelihoods(cloud, &mut column, &mut scratch);
                top = largest(top, &column);
                logs.push(column.clone());
            }
            let miss = exp_nonpositive(mixture.log_miss - top);
            value_of.fill(miss);
            for col in &logs {
                for (v, l) in value_of.iter_mut().zip(col) {
                    *v += exp_nonpositive(l - top);
                }
            }
            let peak = largest(0.0, &value_of);
            for (p, v) in product.iter_mut().zip(&value_of) {
                *p *= v / peak;
            }
        }
        self.lls.clear();
        self.lls.extend(product.iter().map(|p| ln_positive(p.max(f64::MIN_POSITIVE))));
    }

    /// `self.lnw`: the logarithms of the weights.
    fn refresh_log_weights(&mut self) {
        simd::wide(RefreshLogWeights(self));
    }

    #[inline(always)]
    fn refresh_log_weights_in_lanes(&mut self) {
        self.lnw.clear();
        if self.uniform {
            let l = ln(1.0 / self.weights.len() as f64);
            self.lnw.resize(self.weights.len(), l);
        } else {
            self.lnw.extend(self.weights.iter().map(|&w| ln_positive(w)));
        }
    }

    /// Multiplies the weights by `exp(lambda * lls)` and normalises.
    fn reweight(&mut self, lambda: f64) {
        self.refresh_log_weights();
        if weigh(&self.lnw, &self.lls, lambda, &mut self.next).is_some() {
            self.adopt_next();
        }
    }

    /// Makes the weights [`weigh`] left in `self.next` the filter's.
    fn adopt_next(&mut self) {
        std::mem::swap(&mut self.weights, &mut self.next);
        self.uniform = false;
    }

    /// Indices of the particles the gate re-draws: `reseed_fraction * M`
    /// of them (rounded, at least one), evenly spread over the set.
    fn reseed_indices(&self) -> Vec<usize> {
        let m = self.particles.len();
        let k = ((self.settings.reseed_fraction * m as f64).round() as usize).clamp(1, m);
        (0..k).map(|j| j * m / k).collect()
    }

    /// Re-draws [`ParticleFilter::reseed_indices`] around `z` with the mean
    /// weight. A re-drawn particle has no observed past, so its history is
    /// where its own velocity puts it at each earlier step: a late reading
    /// then weighs it where it would have been, not where it is now.
    fn reseed(&mut self, z: &Measurement, model: &SensorModel) {
        let m = self.particles.len();
        let len = self.history_len();
        let dt = self.last_dt;
        for i in self.reseed_indices() {
            let p = self.draw_around(z, model);
            self.particles[i] = p;
            self.weights[i] = 1.0 / m as f64;
            for lag in 0..len {
                let back = lag as f64 * dt;
                let (x, y) = self.history_at((self.head + len - lag) % len, i);
                (self.history[x], self.history[y]) = (p[0] - p[2] * back, p[1] - p[3] * back);
            }
        }
        let sum: f64 = self.weights.iter().sum();
        self.weights.iter_mut().for_each(|w| *w /= sum);
        self.uniform = false;
        self.reseeds += 1;
    }

    /// How many times the divergence gate has tripped.
    pub fn reseeds(&self) -> usize {
        self.reseeds
    }

    /// Effective sample size `1 / sum w^2`.
    pub fn ess(&self) -> f64 {
        1.0 / self.weights.iter().map(|w| w * w).sum::<f64>()
    }

    /// Systematic resampling when ESS < threshold * M. Returns whether it resampled.
    pub fn resample_if_needed(&mut self) -> bool {
        let m = self.particles.len();
        if self.ess() >= self.settings.resample_threshold * m as f64 {
            return false;
        }
        self.resample();
        true
    }

    /// Systematic resampling followed by the regularisation kernel.
    fn resample(&mut self) {
        self.resample_to(self.particles.len());
    }

    /// Systematic resampling to `m` particles (the filter keeps `m` from
    /// then on), followed by the regularisation kernel: a tentative track
    /// grows to its full set this way once it is confirmed.
    pub fn resample_to(&mut self, m: usize) {
        let before_m = self.particles.len();
        let spread = if self.settings.kernel_bandwidth > 0.0 {
            let e = self.estimate();
            e.cov.cholesky().map(|c| (c.l(), e.mean))
        } else {
            None
        };
        let idx = systematic_indices(&self.weights, m, self.rng.random::<f64>());
        self.particles = idx.iter().map(|&i| self.particles[i]).collect();
        // Each slot's x and then y coordinates, resampled in place of one another.
        let mut kept = Vec::with_capacity(2 * m * (self.history_steps + 1));
        for coordinates in self.history.chunks_exact(before_m) {
            kept.extend(idx.iter().map(|&i| coordinates[i]));
        }
        self.history = kept;
        self.weights.clear();
        self.weights.resize(m, 1.0 / m as f64);
        self.settings.particles = m;
        self.uniform = true;
        if let Some((l, mean)) = spread {
            // Liu and West's shrinkage: each particle is pulled towards the mean by
            // a = sqrt(1 - h^2) before the jitter, so the set keeps the weighted
            // sample's mean and covariance instead of growing by (1 + h^2) on every
            // resampling. (Without it, over 200 seeds, the lone main robot of case 2
            // missed the margin by more than 3 m in 36 runs instead of 20.)
            let h = (self.settings.kernel_bandwidth * silverman_bandwidth(m, 4)).min(1.0);
            let a = (1.0 - h * h).sqrt();
            let len = self.history_len();
            let dt = self.last_dt;
            for (k, p) in self.particles.iter_mut().enumerate() {
                let n = nalgebra::Vector4::from_fn(|_, _| self.rng.sample::<f64, _>(StandardNormal));
                let j = l * n * h;
                let before = *p;
                for i in 0..4 {
                    p[i] = mean[i] + a * (p[i] - mean[i]) + j[i];
                }
                // The kernel moves the particle's whole past with it, as constant velocity
                // relates them: lag steps back, by the position shift minus lag dt times the
                // velocity shift. Moving only the present cut the tie between a particle and
                // the past a late reading weighs it by: a reading 5 steps late, fused in
                // tempering stages whose kernel moved the present by up to 20 m, left the
                // range-only main robot's estimate 23 m off with a 4 m sigma.
                let (dp, dv) = ([p[0] - before[0], p[1] - before[1]], [p[2] - before[2], p[3] - before[3]]);
                for lag in 1..len {
                    let back = lag as f64 * dt;
                    let x = 2 * ((self.head + len - lag) % len) * m + k;
                    self.history[x] += dp[0] - back * dv[0];
                    self.history[x + m] += dp[1] - back * dv[1];
                }
            }
            self.record_history();
        }
    }

    /// Weighted mean and covariance.
    pub fn estimate(&self) -> Estimate {
        let mut mean = [0.0; 4];
        for (p, &w) in self.particles.iter().zip(&self.weights) {
            for i in 0..4 {
                mean[i] += w * p[i];
            }
        }
        let mut cov = Matrix4::zeros();
        for (p, &w) in self.particles.iter().zip(&self.weights) {
            let d = nalgebra::Vector4::new(p[0] - mean[0], p[1] - mean[1], p[2] - mean[2], p[3] - mean[3]);
            cov += d * d.transpose() * w;
        }
        Estimate { mean, cov }
    }

    /// `n` equally weighted particles drawn by the low-variance sampler with a
    /// fixed offset, so subsampling consumes no randomness.
    pub fn subsample(&self, n: usize) -> Vec<State> {
        systematic_indices(&self.weights, n, 0.5).into_iter().map(|i| self.particles[i]).collect()
    }
}

/// Low-variance (systematic) sampler: `n` indices drawn with one offset
/// `offset01` in [0, 1), so index i is picked about `n * w_i` times.
pub fn systematic_indices(weights: &[f64], n: usize, offset01: f64) -> Vec<usize> {
    let total: f64 = weights.iter().sum();
    let step = total / n as f64;
    let mut out = Vec::with_capacity(n);
    let mut target = offset01 * step;
    let mut acc = weights[0];
    let mut i = 0;
    for _ in 0..n {
        while target > acc && i + 1 < weights.len() {
            i += 1;
            acc += weights[i];
        }
        out.push(i);
        target += step;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use swarm_common::rng::{Purpose, stream};

    /// The scenario defaults with `m` particles and a milder process noise.
    fn settings(m: usize) -> FilterSettings {
        FilterSettings { particles: m, accel_noise: 1.0, ..FilterSettings::default() }
    }

    /// Steps of history the test filters keep.
    const HISTORY: usize = 4;

    fn model() -> SensorModel {
        SensorModel { kind: swarm_common::sensor::SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 }
    }

    fn meas(step: u64, sensor: [f64; 2], value: [f64; 2]) -> Measurement {
        Measurement { step, sender: 0, kind: 0, sensor_position: sensor, value, ..Default::default() }
    }

    #[test]
    fn regularised_resampling_keeps_the_mean_and_covariance() {
        // Weighted set from a prior and one reading; resample (threshold 1: always) with the kernel.
        let s = FilterSettings { resample_threshold: 1.0, ..settings(20000) };
        let mut f = ParticleFilter::new(s, HISTORY, stream(9, Purpose::Filter, 0));
        f.initialize(&meas(0, [150.0, 0.0], [75.0, -20.0]), &model());
        f.predict(0.1);
        f.update(&meas(1, [110.0, 50.0], [75.5, -19.0]), &model());
        let before = f.estimate();
        assert!(f.resample_if_needed());
        let after = f.estimate();
        for i in 0..4 {
            let sd = before.cov[(i, i)].sqrt();
            assert!((after.mean[i] - before.mean[i]).abs() < 0.05 * sd, "mean {i}: {after:?} vs {before:?}");
            // Without the shrinkage the variances would grow by h^2 = 11 % (h = 0.33 at M = 20000).
            let ratio = after.cov[(i, i)] / before.cov[(i, i)];
            assert!((ratio - 1.0).abs() < 0.05, "variance {i} changed by a factor {ratio}");
        }
    }

    /// A set tightened to about 0.5 m along the line of sight by repeated readings
    /// but still spread across it (the readings say nothing about y), and then a
    /// reading 5 m off along it: the effective sample size after that update and
    /// the cross-range spread left after resampling (a fraction of before),
    /// with progressive correction at `threshold` (0 = off).
    fn cross_range_spread_after_an_outlying_reading(threshold: f64) -> (f64, f64) {
        let s = FilterSettings { tempering_threshold: threshold, reseed_gate: 0.0, ..settings(2000) };
        let mut f = ParticleFilter::new(s, HISTORY, stream(4, Purpose::Filter, 0));
        f.initialize(&meas(0, [150.0, 0.0], [75.0, 0.0]), &model());
        for _ in 0..4 {
            f.update(&meas(0, [150.0, 0.0], [75.0, 0.0]), &model());
            f.resample_if_needed();
        }
        f.resample();
        let before = f.estimate();
        assert!(before.cov[(0, 0)].sqrt() < 0.8 && before.cov[(1, 1)].sqrt() > 3.0, "set {before:?}");
        f.update(&meas(0, [150.0, 0.0], [70.0, 0.0]), &model());
        let ess = f.ess();
        f.resample_if_needed();
        (ess, f.estimate().cov[(1, 1)].sqrt() / before.cov[(1, 1)].sqrt())
    }

    #[test]
    fn progressive_correction_keeps_the_effective_sample_size_of_an_outlying_reading() {
        let (ess_once, _) = cross_range_spread_after_an_outlying_reading(0.0);
        let (ess_staged, staged) = cross_range_spread_after_an_outlying_reading(0.1);
        assert!(ess_once < 200.0, "precondition: at once the reading leaves few effective particles ({ess_once})");
        assert!(ess_staged >= 200.0, "in stages the set keeps at least 10 % ({ess_staged})");
        assert!(staged > 0.7, "and the cross-range spread the reading does not observe ({staged})");
    }

    #[test]
    fn silverman_bandwidth_follows_the_rule_of_thumb() {
        // (4 / (2000 * 6))^(1/8) and (4 / (10000 * 6))^(1/8).
        assert!((silverman_bandwidth(2000, 4) - 0.3676).abs() < 1e-4);
        assert!((silverman_bandwidth(10000, 4) - 0.3006).abs() < 1e-4);
        // In 1-D with a single sample it is (4/3)^(1/5) = 1.06, the textbook constant.
        assert!((silverman_bandwidth(1, 1) - 1.0592).abs() < 1e-4);
    }

    #[test]
    fn prior_follows_the_first_measurement() {
        let mut f = ParticleFilter::new(settings(5000), HISTORY, stream(1, Purpose::Filter, 0));
        f.initialize(&meas(0, [150.0, 0.0], [75.0, 0.0]), &model());
        let e = f.estimate();
        // Centred on the reading, a little towards the sensor at x = 150: a reading across the
        // line of sight comes from an obstacle on the arc through its range, nearer the sensor.
        let p = e.position();
        assert!(p.x > 75.0 && (p - Vec2::new(75.0, 0.0)).norm() < 3.5, "{p:?}");
        // Line of sight is the x axis: wide in y (15 m, the inflated sigma_b), narrow in x: 1.5 m
        // along plus the arc's sag towards the sensor, 3 b^2 m for b sigma across (variance 18).
        assert!(e.cov[(1, 1)] > 8.0 * e.cov[(0, 0)] && e.cov[(0, 0)] < 25.0, "{:?}", e.cov);
    }

    #[test]
    fn filter_converges_on_a_static_target_seen_from_two_sides() {
        let mut f = ParticleFilter::new(settings(2000), HISTORY, stream(2, Purpose::Filter, 0));
        let truth = Vec2::new(10.0, 5.0);
        let mut noise = stream(2, Purpose::SensorNoise, 0);
        let m = model();
        for step in 0..40 {
            for sensor in [Vec2::new(-50.0, 5.0), Vec2::new(10.0, 60.0)] {
                let z = m.sample(sensor, truth, noise.sample(StandardNormal), noise.sample(StandardNormal));
                let z = meas(step, [sensor.x, sensor.y], z);
                if f.is_initialized() { f.update(&z, &m) } else { f.initialize(&z, &m) }
            }
            f.resample_if_needed();
            f.predict(0.1);
        }
        let e = f.estimate();
        assert!((e.position() - truth).norm() < 1.5, "{:?}", e.position());
    }

    /// The first reading's noise along the line of sight, sensor sigmas: with 3 sigma across, an
    /// outlier 3 of the prior's (1.5x wider) sigmas from the obstacle, which the prior barely covers.
    const ALONG: f64 = -4.5;
    /// A filter whose prior came from an outlying reading (3 sigma across, 4.5 along), then tracks a target
    /// moving at 8 m/s seen from two sides; returns the final position error
    /// and how often the divergence gate tripped.
    fn track_after_a_bad_first_reading(reseed_gate: f64, kernel_bandwidth: f64) -> (f64, usize) {
        // Without progressive correction, to isolate the gate and the kernel.
        let s = FilterSettings { reseed_gate, kernel_bandwidth, tempering_threshold: 0.0, ..settings(2000) };
        let mut f = ParticleFilter::new(s, HISTORY, stream(5, Purpose::Filter, 0));
        let mut noise = stream(5, Purpose::SensorNoise, 0);
        let m = model();
        let (start, v) = (Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0));
        f.initialize(&meas(0, [150.0, 0.0], m.sample(Vec2::new(150.0, 0.0), start, ALONG, -3.0)), &m);
        let mut truth = start;
        for step in 1..40 {
            f.predict(0.1);
            truth = start + v * (0.1 * step as f64);
            for sensor in [Vec2::new(150.0, 0.0), Vec2::new(110.0, 50.0)] {
                let z = m.sample(sensor, truth, noise.sample(StandardNormal), noise.sample(StandardNormal));
                f.update(&meas(step, [sensor.x, sensor.y], z), &m);
            }
            f.resample_if_needed();
        }
        ((f.estimate().position() - truth).norm(), f.reseeds())
    }

    #[test]
    fn divergence_gate_recovers_a_filter_that_lost_the_target() {
        // With a kernel too narrow to bring the set back by itself (a fifth of the
        // spread), so that the gate has to.
        let narrow = 0.2 / silverman_bandwidth(2000, 4);
        let (lost, _) = track_after_a_bad_first_reading(0.0, narrow);
        let (recovered, reseeds) = track_after_a_bad_first_reading(5.0, narrow);
        assert!(lost > 5.0, "without the gate the set should stay lost (error {lost} m)");
        assert!(reseeds > 0 && recovered < 2.0, "with the gate: error {recovered} m after {reseeds} reseeds");
    }

    #[test]
    fn silverman_regularisation_alone_recovers_from_a_bad_first_reading() {
        // The kernel keeps enough spread for the likelihood to pull the set back;
        // a fifth of the spread (the earlier default, 0.54 of Silverman's rule) did not.
        let (narrow, _) = track_after_a_bad_first_reading(0.0, 0.2 / silverman_bandwidth(2000, 4));
        let (recovered, _) = track_after_a_bad_first_reading(0.0, 1.0);
        assert!(narrow > 5.0, "a narrow kernel should stay lost (error {narrow} m)");
        assert!(recovered < 2.0, "Silverman's kernel: error {recovered} m");
    }

    #[test]
    fn the_gate_re_draws_the_fraction_it_is_given() {
        let f = |fraction: f64| {
            let s = FilterSettings { reseed_fraction: fraction, ..settings(2000) };
            ParticleFilter::new(s, HISTORY, stream(0, Purpose::Filter, 0)).reseed_indices()
        };
        for (fraction, count) in [(0.25, 500), (0.3, 600), (0.4, 800), (0.7, 1400), (1.0, 2000), (1e-6, 1)] {
            let idx = f(fraction);
            assert_eq!(idx.len(), count, "fraction {fraction}");
            assert!(idx.windows(2).all(|w| w[0] < w[1]) && *idx.last().unwrap() < 2000, "distinct, in range");
        }
        // Evenly spread: no gap more than one particle wider than M / k.
        let idx = f(0.3);
        assert!(idx.windows(2).all(|w| (3..=4).contains(&(w[1] - w[0]))), "{:?}", &idx[..8]);
    }

    #[test]
    fn a_re_drawn_particle_has_the_past_its_velocity_implies() {
        // One-stage updates: staged ones resample, which would move the re-drawn particles.
        let s = FilterSettings { reseed_gate: 5.0, reseed_fraction: 0.5, tempering_threshold: 0.0, ..settings(500) };
        let mut f = ParticleFilter::new(s, HISTORY, stream(8, Purpose::Filter, 0));
        f.initialize(&meas(0, [150.0, 0.0], [75.0, 0.0]), &model());
        for _ in 0..HISTORY {
            f.predict(0.1);
        }
        // A reading 55 m off along the line of sight trips the gate.
        f.update(&meas(4, [150.0, 0.0], [20.0, 0.0]), &model());
        assert_eq!(f.reseeds(), 1);
        for i in f.reseed_indices() {
            let p = f.particles()[i];
            for lag in 0..=HISTORY {
                let back = lag as f64 * 0.1;
                let want = Vec2::new(p[0] - p[2] * back, p[1] - p[3] * back);
                assert!((f.position_at(i, lag) - want).norm() < 1e-9, "particle {i} lag {lag}");
            }
        }
    }

    #[test]
    fn divergence_gate_stays_quiet_while_the_filter_is_consistent() {
        let mut f = ParticleFilter::new(settings(2000), HISTORY, stream(6, Purpose::Filter, 0));
        let mut noise = stream(6, Purpose::SensorNoise, 0);
        let m = model();
        let (start, v) = (Vec2::new(75.0, -20.0), Vec2::new(0.0, 8.0));
        for step in 0..40 {
            if step > 0 {
                f.predict(0.1);
            }
            let truth = start + v * (0.1 * step as f64);
            for sensor in [Vec2::new(150.0, 0.0), Vec2::new(110.0, 50.0)] {
                let z = m.sample(sensor, truth, noise.sample(StandardNormal), noise.sample(StandardNormal));
                let z = meas(step, [sensor.x, sensor.y], z);
                if f.is_initialized() { f.update(&z, &m) } else { f.initialize(&z, &m) }
            }
            f.resample_if_needed();
        }
        assert_eq!(f.reseeds(), 0);
    }

    #[test]
    fn resampling_follows_the_ess_rule() {
        let mut f = ParticleFilter::new(settings(100), HISTORY, stream(3, Purpose::Filter, 0));
        f.initialize(&meas(0, [0.0, 0.0], [20.0, 0.0]), &model());
        assert!(!f.resample_if_needed(), "uniform weights must not resample");
        // A sharp measurement collapses the weights: ESS drops, resampling happens.
        let sharp = SensorModel { sigma_d: 0.1, sigma_b: 0.1, ..model() };
        f.update(&meas(0, [0.0, 0.0], [20.0, 0.0]), &sharp);
        assert!(f.ess() < 50.0);
        let mut g = f.clone();
        g.settings.kernel_bandwidth = 0.0;
        assert!(g.resample_if_needed());
        assert_eq!(g.particles().len(), 100);
        assert!((g.ess() - 100.0).abs() < 1e-9);
        assert!(f.resample_if_needed());
        assert_eq!(f.particles().len(), 100);
        assert!((f.ess() - 100.0).abs() < 1e-9);
    }

    #[test]
    fn one_pass_fusion_equals_the_readings_applied_one_after_another() {
        // Without tempering, the product of the likelihoods is what sequential Bayes gives,
        // whatever the readings' lags and sensors.
        let s = FilterSettings { tempering_threshold: 0.0, ..settings(3000) };
        let mut f = ParticleFilter::new(s, HISTORY, stream(9, Purpose::Filter, 0));
        f.initialize(&meas(0, [-50.0, 0.0], [0.0, 0.0]), &model());
        f.update(&meas(0, [0.0, 50.0], [0.5, 0.0]), &model());
        f.predict(0.1);
        f.predict(0.1);
        let range = SensorModel { kind: swarm_common::sensor::SensorKind::Range, ..model() };
        let readings = [
            Reading { z: meas(2, [-50.0, 0.0], [0.3, -0.2]), model: model(), lag: 0 },
            Reading { z: meas(1, [40.0, 40.0], [0.1, 0.4]), model: model(), lag: 1 },
            Reading { z: meas(0, [30.0, -30.0], [42.0, 0.0]), model: range, lag: 2 },
        ];
        let mut once = f.clone();
        once.fuse(&readings);
        let mut sequential = f.clone();
        for r in &readings {
            sequential.update_lagged(&r.z, &r.model, r.lag);
        }
        assert!(once.ess() < 0.9 * f.ess(), "the readings carry information");
        let worst = once.weights().iter().zip(sequential.weights()).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-12, "one pass and sequential differ by {worst}");
        assert!((once.weights().iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_reading_certainly_the_tracks_weighs_it_as_a_labelled_reading_does() {
        let prior = || {
            let mut f = ParticleFilter::new(settings(2000), HISTORY, stream(4, Purpose::Filter, 0));
            f.initialize(&meas(0, [150.0, 0.0], [75.0, -12.0]), &model());
            f.predict(0.1);
            f
        };
        let r = Reading { z: meas(1, [110.0, 50.0], [76.0, -11.0]), model: model(), lag: 0 };
        let (mut labelled, mut associated) = (prior(), prior());
        labelled.fuse(&[r]);
        // Association probability 1, and a miss weight of e^-700: the mixture is the reading's likelihood.
        associated.fuse_associated(&[Mixture { log_miss: -700.0, terms: vec![(r, 0.0)] }]);
        let (a, b) = (labelled.estimate(), associated.estimate());
        for i in 0..4 {
            assert!((a.mean[i] - b.mean[i]).abs() < 1e-9, "{:?} vs {:?}", a.mean, b.mean);
        }
        // Split evenly between two readings 25 m apart across robot 0's line of sight (where the
        // prior is 15 m wide), the track's mass is split evenly too.
        let far = Reading { z: meas(1, [110.0, 50.0], [76.0, 14.0]), ..r };
        let mut split = prior();
        let half = ln(0.5f64);
        split.fuse_associated(&[Mixture { log_miss: -700.0, terms: vec![(r, half), (far, half)] }]);
        // The far reading sits 1.7 prior sigma out, yet gets half the mass as asked.
        let near_mass: f64 = split
            .particles()
            .iter()
            .zip(split.weights())
            .filter(|(p, _)| (p[1] + 11.0).abs() < (p[1] - 14.0).abs())
            .map(|(_, w)| w)
            .sum();
        assert!((near_mass - 0.5).abs() < 0.05, "{near_mass}");
    }

    #[test]
    fn lagged_update_weights_by_the_past_state() {
        // One-stage updates, so the weights can be checked against the likelihoods.
        let s = FilterSettings { tempering_threshold: 0.0, ..settings(3000) };
        let mut f = ParticleFilter::new(s, HISTORY, stream(4, Purpose::Filter, 0));
        // A static target seen from two sides, then moved away by predict steps.
        f.initialize(&meas(0, [-50.0, 0.0], [0.0, 0.0]), &model());
        f.update(&meas(0, [0.0, 50.0], [0.0, 0.0]), &model());
        let before = f.estimate();
        f.predict(0.1);
        f.predict(0.1);
        // A measurement of step 0 (lag 2) agreeing with the step-0 estimate barely moves
        // the step-0 belief; fused as current it would be judged against moved particles.
        let mut lagged = f.clone();
        lagged.update_lagged(&meas(0, [-50.0, 0.0], [before.mean[0], before.mean[1]]), &model(), 2);
        let w_lagged: Vec<f64> = lagged.weights().to_vec();
        // The lagged likelihood must equal the one computed from the step-0 positions directly.
        let mut direct = f.clone();
        let z = meas(0, [-50.0, 0.0], [before.mean[0], before.mean[1]]);
        let lw: Vec<f64> = (0..direct.particles.len())
            .map(|i| ln(direct.weights[i]) + model().log_likelihood(z.sensor(), direct.position_at(i, 2), z.value))
            .collect();
        let max = lw.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = lw.iter().map(|l| exp(l - max)).sum();
        for (i, w) in w_lagged.iter().enumerate() {
            assert!((w - exp(lw[i] - max) / sum).abs() < 1e-12);
        }
        // History survives resampling: ancestry is copied with the particle.
        direct.weights.iter_mut().enumerate().for_each(|(i, w)| *w = if i == 7 { 1.0 } else { 0.0 });
        let past = direct.position_at(7, 2);
        direct.settings.kernel_bandwidth = 0.0;
        assert!(direct.resample_if_needed());
        assert!((0..direct.particles.len()).all(|i| direct.position_at(i, 2) == past));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn weights_sum_to_one_and_covariance_is_symmetric_psd(
            seed in 0u64..1000, zx in -50.0f64..50.0, zy in -50.0f64..50.0, m in 20usize..400
        ) {
            let mut f = ParticleFilter::new(settings(m), HISTORY, stream(seed, Purpose::Filter, 0));
            f.initialize(&meas(0, [0.0, 0.0], [zx, zy]), &model());
            f.predict(0.1);
            f.update(&meas(1, [30.0, 30.0], [zx + 1.0, zy - 2.0]), &model());
            let sum: f64 = f.weights().iter().sum();
            prop_assert!((sum - 1.0).abs() < 1e-9);
            let e = f.estimate();
            prop_assert!((e.cov - e.cov.transpose()).norm() < 1e-9 * (1.0 + e.cov.norm()));
            let eig = e.cov.symmetric_eigen();
            prop_assert!(eig.eigenvalues.iter().all(|&l| l > -1e-9 * (1.0 + e.cov.norm())));
            // Covariance equals the weighted sample covariance computed independently.
            let (w, p) = (f.weights(), f.particles());
            let mx: f64 = w.iter().zip(p).map(|(w, p)| w * p[0]).sum();
            let vx: f64 = w.iter().zip(p).map(|(w, p)| w * (p[0] - mx).powi(2)).sum();
            prop_assert!((vx - e.cov[(0, 0)]).abs() < 1e-8 * (1.0 + vx));
            f.resample_if_needed();
            prop_assert_eq!(f.particles().len(), m);
        }

        #[test]
        fn systematic_sampler_keeps_count_and_proportions(
            w in proptest::collection::vec(0.0f64..1.0, 1..50), n in 1usize..500, off in 0.0f64..1.0
        ) {
            prop_assume!(w.iter().sum::<f64>() > 1e-6);
            let idx = systematic_indices(&w, n, off);
            prop_assert_eq!(idx.len(), n);
            let total: f64 = w.iter().sum();
            for (i, wi) in w.iter().enumerate() {
                let count = idx.iter().filter(|&&j| j == i).count() as f64;
                prop_assert!((count - n as f64 * wi / total).abs() <= 1.0 + 1e-9);
            }
        }
    }
}
