//! Tracking an unknown number of obstacles from unlabelled readings: a joint
//! integrated probabilistic data association (JIPDA) filter over particle
//! tracks, with the association probabilities by belief propagation
//! (Williams and Lau 2014). `docs/tracking.md` says why this design.
//!
//! Each track is a [`ParticleFilter`] with an existence probability. A scan
//! (one sender's readings of one step) is associated to the tracks as a
//! whole: every track gets the marginal probability that each reading is
//! its own, or that it was missed, and is updated with the mixture those
//! probabilities weigh. Readings that no track explains start tentative
//! tracks, which are confirmed once their existence is high and deleted once
//! it is low.

use crate::filter::{Estimate, FilterSettings, Mixture, ParticleFilter, Reading};
use std::sync::Arc;
use swarm_common::config::Tracker as TrackerSettings;
use swarm_common::map::Geometry;
use swarm_common::math::{exp, ln};
use swarm_common::messages::Measurement;
use swarm_common::rng::{Purpose, stream};
use swarm_common::sensor::{Detection, FieldOfView, SensorKind, SensorModel, line_of_sight};
use swarm_common::{Mat2, Vec2};

/// The most the tracker believes a detection: with p_D = 1 a single scan
/// that misses a track would prove it absent, and one wrong sight-line test
/// (a track's mean in view while the obstacle is just behind a corner) would
/// delete a real obstacle's track.
pub const MAX_BELIEVED_DETECTION: f64 = 0.99;

/// The fewest false readings per scan the tracker assumes, so that a
/// reading is never certain to be some track's when the sensor makes none.
pub const MIN_BELIEVED_CLUTTER: f64 = 0.01;

/// The most the tracker believes a track exists: at 1 a track could never be
/// deleted (a miss leaves certainty certain). From it, five scans in a row
/// that miss a track in view (p_D = 0.9) delete it.
pub const MAX_EXISTENCE: f64 = 0.999;

/// Belief propagation stops once no message moves by more than this (relative).
const ASSOCIATION_TOLERANCE: f64 = 1e-9;

/// One sender's readings of one step, with what the tracker knows of its sensor.
#[derive(Debug, Clone)]
pub struct Scan {
    /// The readings (one sender, one step).
    pub readings: Vec<Measurement>,
    /// Where the sensor was, m (a scan with no readings still says what it did not see).
    pub sensor: Vec2,
    /// The sender's sensor noise.
    pub model: SensorModel,
    /// What the sender's sensor detects.
    pub detection: Detection,
    /// What the sender's sensor can see.
    pub fov: FieldOfView,
    /// Steps between when it was taken and now.
    pub lag: usize,
}

/// One track: an obstacle the robot believes may exist.
#[derive(Debug, Clone)]
pub struct Track {
    /// The robot's own id for it, from 0 in order of birth (never reused).
    pub id: u32,
    /// The probability that the obstacle exists.
    pub existence: f64,
    /// Whether its existence has reached `tracker.confirm_existence` (it stays
    /// confirmed until deleted).
    pub confirmed: bool,
    filter: ParticleFilter,
    /// The step's scans' mixtures, fused together when the step's scans are done.
    pending: Vec<Mixture>,
    /// A Gaussian summary of its position now (mean m, covariance m^2), taken
    /// from the particles at the step's first current scan and updated by each
    /// current scan after it: later scans of the step are associated against
    /// what the earlier ones taught (the particles are weighed once, at the end).
    now: Option<(Vec2, Mat2)>,
}

impl Track {
    /// The track's state estimate.
    pub fn estimate(&self) -> Estimate {
        self.filter.estimate()
    }

    /// Its particle filter.
    pub fn filter(&self) -> &ParticleFilter {
        &self.filter
    }
}

/// The marginal association probabilities of one scan.
#[derive(Debug, Clone, PartialEq)]
pub struct Marginals {
    /// `beta[i][0]`: track i missed (or absent); `beta[i][1 + j]`: reading j is track i's.
    pub beta: Vec<Vec<f64>>,
    /// The probability that reading j is no track's (false, or a new obstacle).
    pub unassigned: Vec<f64>,
}

/// Most joint associations a cluster may have to be enumerated exactly.
const MAX_EXACT_HYPOTHESES: usize = 20_000;

/// The marginal association probabilities of one scan ([`belief_propagation`]
/// for the weights). The tracks and readings fall apart into clusters that
/// share no gated pair; each cluster whose joint associations number at
/// most `MAX_EXACT_HYPOTHESES` is enumerated exactly (JPDA), a larger one
/// is left to belief propagation, at most `iterations` sweeps.
// Index loops: the code follows the equations' track i and reading j.
#[allow(clippy::needless_range_loop)]
pub fn associate(miss: &[f64], psi: &[Vec<f64>], m: usize, iterations: usize) -> Marginals {
    let n = miss.len();
    let mut out = Marginals { beta: vec![vec![0.0; m + 1]; n], unassigned: vec![1.0; m] };
    for i in 0..n {
        out.beta[i][0] = 1.0;
    }
    // Clusters: connected components of the gated pairs (psi > 0), by union-find over n + m nodes.
    let mut parent: Vec<usize> = (0..n + m).collect();
    fn root(parent: &mut [usize], mut a: usize) -> usize {
        while parent[a] != a {
            parent[a] = parent[parent[a]];
            a = parent[a];
        }
        a
    }
    for i in 0..n {
        for j in 0..m {
            if psi[i][j] > 0.0 {
                let (a, b) = (root(&mut parent, i), root(&mut parent, n + j));
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    let mut seen = vec![false; n + m];
    for start in 0..n {
        let r = root(&mut parent, start);
        if seen[r] {
            continue;
        }
        seen[r] = true;
        let tracks: Vec<usize> = (0..n).filter(|&i| root(&mut parent, i) == r).collect();
        let readings: Vec<usize> = (0..m).filter(|&j| root(&mut parent, n + j) == r).collect();
        if readings.is_empty() {
            continue;
        }
        let sub_miss: Vec<f64> = tracks.iter().map(|&i| miss[i]).collect();
        let sub_psi: Vec<Vec<f64>> = tracks.iter().map(|&i| readings.iter().map(|&j| psi[i][j]).collect()).collect();
        // An upper bound on the joint associations: each track takes none or one of its gated readings.
        let bound = sub_psi.iter().try_fold(1usize, |acc, row| {
            acc.checked_mul(1 + row.iter().filter(|&&p| p > 0.0).count()).filter(|&b| b <= MAX_EXACT_HYPOTHESES)
        });
        let sub = match bound {
            Some(_) => enumerate(&sub_miss, &sub_psi, readings.len()),
            None => belief_propagation(&sub_miss, &sub_psi, readings.len(), iterations),
        };
        for (a, &i) in tracks.iter().enumerate() {
            out.beta[i][0] = sub.beta[a][0];
            for (b, &j) in readings.iter().enumerate() {
                out.beta[i][1 + j] = sub.beta[a][1 + b];
            }
        }
        for (b, &j) in readings.iter().enumerate() {
            out.unassigned[j] = sub.unassigned[b];
        }
    }
    out
}

/// The exact marginals of [`associate`] by enumerating every joint
/// association with a non-zero weight (depth first over the tracks).
pub fn enumerate(miss: &[f64], psi: &[Vec<f64>], m: usize) -> Marginals {
    let n = miss.len();
    let mut beta = vec![vec![0.0; m + 1]; n];
    let mut unassigned = vec![0.0; m];
    let mut chosen = vec![0usize; n];
    let mut used = vec![false; m];
    let mut total = 0.0;
    #[allow(clippy::too_many_arguments)]
    fn walk(
        i: usize,
        w: f64,
        miss: &[f64],
        psi: &[Vec<f64>],
        chosen: &mut [usize],
        used: &mut [bool],
        beta: &mut [Vec<f64>],
        unassigned: &mut [f64],
        total: &mut f64,
    ) {
        if i == miss.len() {
            *total += w;
            for (k, &c) in chosen.iter().enumerate() {
                beta[k][c] += w;
            }
            for (j, u) in used.iter().enumerate() {
                if !u {
                    unassigned[j] += w;
                }
            }
            return;
        }
        chosen[i] = 0;
        walk(i + 1, w * miss[i], miss, psi, chosen, used, beta, unassigned, total);
        for j in 0..used.len() {
            if !used[j] && psi[i][j] > 0.0 {
                used[j] = true;
                chosen[i] = 1 + j;
                walk(i + 1, w * psi[i][j], miss, psi, chosen, used, beta, unassigned, total);
                used[j] = false;
            }
        }
    }
    walk(0, 1.0, miss, psi, &mut chosen, &mut used, &mut beta, &mut unassigned, &mut total);
    if total > 0.0 {
        beta.iter_mut().flatten().for_each(|b| *b /= total);
        unassigned.iter_mut().for_each(|u| *u /= total);
    }
    let _ = n;
    Marginals { beta, unassigned }
}

/// The marginal probabilities of the association of `m` readings to
/// `miss.len()` tracks by loopy belief propagation, where a joint association (each track at most one
/// reading, each reading at most one track) weighs the product of
/// `miss[i]` for each track i left without a reading and `psi[i][j]` for each
/// pair (track i, reading j) in it. By loopy belief propagation on the
/// association's bipartite graph (Williams and Lau 2014), at most
/// `iterations` sweeps; exact when there is one track or one reading.
#[allow(clippy::needless_range_loop)]
pub fn belief_propagation(miss: &[f64], psi: &[Vec<f64>], m: usize, iterations: usize) -> Marginals {
    let n = miss.len();
    // nu[i][j]: reading j's message to track i; mu[i][j]: track i's to reading j.
    let mut nu = vec![vec![1.0; m]; n];
    let mut mu = vec![vec![0.0; m]; n];
    for _ in 0..iterations {
        for i in 0..n {
            let total: f64 = miss[i] + (0..m).map(|j| psi[i][j] * nu[i][j]).sum::<f64>();
            for j in 0..m {
                // The others' sum is at least the miss weight: a dominant term cancelling in the
                // subtraction must not leave less (or nothing).
                let rest = (total - psi[i][j] * nu[i][j]).max(miss[i]);
                mu[i][j] = if rest > 0.0 { psi[i][j] / rest } else { 0.0 };
            }
        }
        let mut moved: f64 = 0.0;
        for j in 0..m {
            let total: f64 = 1.0 + (0..n).map(|i| mu[i][j]).sum::<f64>();
            for i in 0..n {
                let next = 1.0 / (total - mu[i][j]).max(1.0);
                moved = moved.max((next - nu[i][j]).abs() / next.max(1e-300));
                nu[i][j] = next;
            }
        }
        if moved < ASSOCIATION_TOLERANCE {
            break;
        }
    }
    let beta = (0..n)
        .map(|i| {
            let total: f64 = miss[i] + (0..m).map(|j| psi[i][j] * nu[i][j]).sum::<f64>();
            std::iter::once(miss[i] / total).chain((0..m).map(|j| psi[i][j] * nu[i][j] / total)).collect()
        })
        .collect();
    let unassigned = (0..m)
        .map(|j| {
            // The messages of the last sweep: mu from the nu before it (close to it on convergence).
            let total: f64 = 1.0 + (0..n).map(|i| mu[i][j]).sum::<f64>();
            1.0 / total
        })
        .collect();
    Marginals { beta, unassigned }
}

/// An association probability below this leaves its reading out of the track's update.
const MIN_ASSOCIATION: f64 = 1e-4;

/// The log of the density of reading `z` from `sensor` under a Gaussian
/// summary of a track (position mean `mean`, covariance `cov`, m, m^2) and
/// sensor `model`'s noise, when it lies within `gate` sigma of the track's
/// predicted reading (Mahalanobis distance under the track's spread plus the
/// noise); `None` outside the gate. Used to associate; the track's update
/// weighs its particles by the readings themselves.
fn gated_log_likelihood(
    model: &SensorModel,
    sensor: Vec2,
    z: [f64; 2],
    mean: Vec2,
    cov: &Mat2,
    gate: f64,
) -> Option<f64> {
    let e = line_of_sight(sensor, mean);
    match model.kind {
        SensorKind::Position => {
            let perp = Vec2::new(-e.y, e.x);
            let r = e * e.transpose() * (model.sigma_d * model.sigma_d)
                + perp * perp.transpose() * (model.sigma_b * model.sigma_b);
            let s = cov + r;
            let d = Vec2::new(z[0], z[1]) - mean;
            let inv = s.try_inverse()?;
            let q = (d.transpose() * inv * d)[0];
            (q <= gate * gate)
                .then(|| -0.5 * q - ln(std::f64::consts::TAU * s.determinant().max(f64::MIN_POSITIVE).sqrt()))
        }
        SensorKind::Range => {
            let s = (e.transpose() * cov * e)[0] + model.sigma_d * model.sigma_d;
            let d = z[0] - (mean - sensor).norm();
            (d * d <= gate * gate * s).then(|| -0.5 * d * d / s - 0.5 * ln(std::f64::consts::TAU * s))
        }
    }
}

/// The Gaussian summary (`mean`, `cov`: m, m^2) of a track's position after
/// one scan from `sensor` under sensor `model`: the mixture of the track
/// unread (weight `missed`) and updated by each reading `z` (weight beta, by
/// a Kalman update; linearised for a range sensor), collapsed to its mean and
/// covariance (probabilistic data association).
fn pda_update(
    model: &SensorModel,
    sensor: Vec2,
    mean: Vec2,
    cov: Mat2,
    missed: f64,
    readings: &[([f64; 2], f64)],
) -> (Vec2, Mat2) {
    let e = line_of_sight(sensor, mean);
    let updated: Vec<(Vec2, Mat2, f64)> = readings
        .iter()
        .filter_map(|&(z, w)| {
            let (m, p) = match model.kind {
                SensorKind::Position => {
                    let perp = Vec2::new(-e.y, e.x);
                    let r = e * e.transpose() * (model.sigma_d * model.sigma_d)
                        + perp * perp.transpose() * (model.sigma_b * model.sigma_b);
                    let k = cov * (cov + r).try_inverse()?;
                    (mean + k * (Vec2::new(z[0], z[1]) - mean), (Mat2::identity() - k) * cov)
                }
                SensorKind::Range => {
                    let s = (e.transpose() * cov * e)[0] + model.sigma_d * model.sigma_d;
                    let k = cov * e / s;
                    (mean + k * (z[0] - (mean - sensor).norm()), cov - k * k.transpose() * s)
                }
            };
            Some((m, p, w))
        })
        .collect();
    let total = missed + updated.iter().map(|u| u.2).sum::<f64>();
    if total <= 0.0 {
        return (mean, cov);
    }
    let mut m = mean * (missed / total);
    for (mu, _, w) in &updated {
        m += mu * (w / total);
    }
    let spread = |mu: Vec2| (mu - m) * (mu - m).transpose();
    let mut p = (cov + spread(mean)) * (missed / total);
    for (mu, pj, w) in &updated {
        p += (pj + spread(*mu)) * (w / total);
    }
    (m, (p + p.transpose()) * 0.5)
}

/// Every track of one robot.
#[derive(Debug, Clone)]
pub struct MultiTargetTracker {
    settings: TrackerSettings,
    filter: FilterSettings,
    history_steps: usize,
    seed: u64,
    robot: u32,
    map: Arc<Geometry>,
    next_id: u32,
    tracks: Vec<Track>,
    /// Tracks born and deleted so far.
    born: u64,
    deleted: u64,
}

impl MultiTargetTracker {
    /// Robot `robot`'s tracker; each track's filter keeps `history_steps` of
    /// past positions (late readings) and draws from its own stream of `seed`.
    pub fn new(
        settings: TrackerSettings,
        filter: FilterSettings,
        history_steps: usize,
        seed: u64,
        robot: u32,
        map: Arc<Geometry>,
    ) -> Self {
        MultiTargetTracker {
            settings,
            filter,
            history_steps,
            seed,
            robot,
            map,
            next_id: 0,
            tracks: Vec::new(),
            born: 0,
            deleted: 0,
        }
    }

    /// Every track, tentative and confirmed, in order of birth.
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// The confirmed tracks, in order of birth.
    pub fn confirmed(&self) -> impl Iterator<Item = &Track> {
        self.tracks.iter().filter(|t| t.confirmed)
    }

    /// Tracks born and deleted so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.born, self.deleted)
    }

    /// Moves every track on by `dt` seconds.
    pub fn predict(&mut self, dt: f64) {
        for t in &mut self.tracks {
            t.filter.predict(dt);
            t.now = None;
        }
    }

    /// Associates one scan to the tracks, updates their existence, keeps the
    /// scan's mixture of each for [`MultiTargetTracker::manage`] to weigh its
    /// particles by, and starts tracks from the readings no track explains
    /// (brought forward `scan.lag` steps of `dt` s). The scans of a step are
    /// associated one after another against the tracks' predicted particles.
    /// Returns how many readings it used (all of them).
    pub fn update(&mut self, scan: &Scan, dt: f64) -> usize {
        let m = scan.readings.len();
        if m == 0 && self.tracks.is_empty() {
            return 0;
        }
        let p_d = scan.detection.probability.min(MAX_BELIEVED_DETECTION);
        let clutter = scan.detection.clutter_rate.max(MIN_BELIEVED_CLUTTER);
        let kappa = clutter / Detection::field_size(scan.model.kind, &scan.fov);
        let log_kappa = ln(kappa);
        let reading = |z: &Measurement| Reading { z: *z, model: scan.model, lag: scan.lag };
        let mut miss = Vec::with_capacity(self.tracks.len());
        let mut psi = Vec::with_capacity(self.tracks.len());
        let mut detect = Vec::with_capacity(self.tracks.len());
        // ln of each gated pair's predicted likelihood (None: outside the gate).
        let mut log_l: Vec<Vec<Option<f64>>> = Vec::with_capacity(self.tracks.len());
        for t in &mut self.tracks {
            let (mean, cov) = match (scan.lag, t.now) {
                (0, Some(now)) => now,
                (0, None) => *t.now.insert(t.filter.position_moments_at(0)),
                _ => t.filter.position_moments_at(scan.lag),
            };
            // A track the sender could not have seen (beyond its range, behind a wall) is not missed.
            let pd = if scan.fov.sees(&self.map, scan.sensor, mean) { p_d } else { 0.0 };
            let ls: Vec<Option<f64>> = scan
                .readings
                .iter()
                .map(|z| {
                    (pd > 0.0)
                        .then(|| gated_log_likelihood(&scan.model, z.sensor(), z.value, mean, &cov, self.settings.gate))
                        .flatten()
                })
                .collect();
            miss.push(1.0 - t.existence * pd);
            psi.push(ls.iter().map(|l| l.map_or(0.0, |l| t.existence * pd * exp(l - log_kappa))).collect());
            detect.push(pd);
            log_l.push(ls);
        }
        let marginals = associate(&miss, &psi, m, self.settings.association_iterations);
        for (i, t) in self.tracks.iter_mut().enumerate() {
            let (r, pd) = (t.existence, detect[i]);
            let beta = &marginals.beta[i];
            // Missed while it exists, against not existing at all.
            let missed = if miss[i] > 0.0 { beta[0] * r * (1.0 - pd) / miss[i] } else { 0.0 };
            let terms: Vec<(Reading, f64)> = (0..m)
                .filter(|&j| log_l[i][j].is_some() && beta[1 + j] >= MIN_ASSOCIATION)
                .map(|j| (reading(&scan.readings[j]), ln(beta[1 + j])))
                .collect();
            let assigned: f64 = beta[1..].iter().sum();
            t.existence = (missed + assigned).clamp(0.0, MAX_EXISTENCE);
            if let (0, Some((mean, cov))) = (scan.lag, t.now)
                && !terms.is_empty()
            {
                let weighted: Vec<([f64; 2], f64)> = terms.iter().map(|(r, b)| (r.z.value, exp(*b))).collect();
                t.now = Some(pda_update(&scan.model, scan.sensor, mean, cov, missed, &weighted));
            }
            if !terms.is_empty() {
                t.pending.push(Mixture { log_miss: ln(missed), terms });
            }
        }
        for (j, z) in scan.readings.iter().enumerate() {
            let q = marginals.unassigned[j];
            if q < self.settings.birth_unexplained || self.tracks.len() >= self.settings.max_tracks {
                continue;
            }
            let id = self.next_id;
            self.next_id += 1;
            self.born += 1;
            let rng = stream(self.seed, Purpose::Tracks, u64::from(self.robot) | (u64::from(id) << 16));
            // A tentative track starts with a small set; it grows to the full one once confirmed.
            let small =
                FilterSettings { particles: self.settings.birth_particles.min(self.filter.particles), ..self.filter };
            let mut filter = ParticleFilter::new(small, self.history_steps, rng);
            filter.initialize(z, &scan.model);
            for _ in 0..scan.lag {
                filter.predict(dt);
            }
            let existence = self.settings.birth_existence * q;
            let confirmed = existence >= self.settings.confirm_existence;
            self.tracks.push(Track { id, existence, confirmed, filter, pending: Vec::new(), now: None });
        }
        m
    }

    /// Ends the step's scans: weighs each track's particles by all its scans'
    /// mixtures at once ([`ParticleFilter::fuse_associated`]), confirms the tracks
    /// whose existence reached `confirm_existence` (a tentative track's small
    /// set grows to `filter.particles`), and deletes those below
    /// `delete_existence` or spread wider than `max_position_std`.
    pub fn manage(&mut self) {
        for t in &mut self.tracks {
            let pending = std::mem::take(&mut t.pending);
            t.filter.fuse_associated(&pending);
        }
        let before = self.tracks.len();
        let s = self.settings;
        self.tracks.retain(|t| {
            let (_, cov) = t.filter.position_moments_at(0);
            let widest = cov.symmetric_eigenvalues().max();
            t.existence >= s.delete_existence && widest.sqrt() <= s.max_position_std
        });
        self.deleted += (before - self.tracks.len()) as u64;
        let full = self.filter.particles;
        for t in &mut self.tracks {
            t.confirmed |= t.existence >= s.confirm_existence;
            if t.confirmed && t.filter.particles().len() < full {
                t.filter.resample_to(full);
            }
        }
    }

    /// Resamples every track whose filter needs it.
    pub fn resample_if_needed(&mut self) {
        for t in &mut self.tracks {
            t.filter.resample_if_needed();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The exact marginals by enumerating every joint association.
    fn exact(miss: &[f64], psi: &[Vec<f64>], m: usize) -> Marginals {
        let n = miss.len();
        let mut beta = vec![vec![0.0; m + 1]; n];
        let mut unassigned = vec![0.0; m];
        let mut total = 0.0;
        // a[i] = 0 (no reading) or 1 + j.
        let mut a = vec![0usize; n];
        loop {
            let mut used = vec![false; m];
            let mut ok = true;
            let mut w = 1.0;
            for i in 0..n {
                if a[i] == 0 {
                    w *= miss[i];
                } else if used[a[i] - 1] {
                    ok = false;
                    break;
                } else {
                    used[a[i] - 1] = true;
                    w *= psi[i][a[i] - 1];
                }
            }
            if ok {
                total += w;
                for i in 0..n {
                    beta[i][a[i]] += w;
                }
                for j in 0..m {
                    if !used[j] {
                        unassigned[j] += w;
                    }
                }
            }
            // Next assignment (odometer).
            let mut k = 0;
            while k < n {
                a[k] += 1;
                if a[k] <= m {
                    break;
                }
                a[k] = 0;
                k += 1;
            }
            if k == n {
                break;
            }
        }
        beta.iter_mut().flatten().for_each(|b| *b /= total);
        unassigned.iter_mut().for_each(|u| *u /= total);
        Marginals { beta, unassigned }
    }

    fn close(a: &Marginals, b: &Marginals, tol: f64) -> f64 {
        let worst = a
            .beta
            .iter()
            .flatten()
            .zip(b.beta.iter().flatten())
            .chain(a.unassigned.iter().zip(&b.unassigned))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(worst <= tol, "worst {worst}\n{a:?}\n{b:?}");
        worst
    }

    proptest::proptest! {
        #[test]
        fn belief_propagation_is_exact_for_one_track_or_one_reading(
            miss in proptest::collection::vec(0.01..1.0f64, 1..5),
            psi in proptest::collection::vec(proptest::collection::vec(0.0..50.0f64, 5), 5),
            m in 1usize..5,
        ) {
            // One track, m readings.
            let one: Vec<Vec<f64>> = vec![psi[0][..m].to_vec()];
            close(&belief_propagation(&miss[..1], &one, m, 100), &exact(&miss[..1], &one, m), 1e-9);
            // n tracks, one reading.
            let n = miss.len();
            let column: Vec<Vec<f64>> = psi[..n].iter().map(|r| vec![r[0]]).collect();
            close(&belief_propagation(&miss, &column, 1, 100), &exact(&miss, &column, 1), 1e-9);
        }

        #[test]
        fn small_clusters_are_associated_exactly(
            miss in proptest::collection::vec(0.01..1.0f64, 1..6),
            psi in proptest::collection::vec(proptest::collection::vec(0.0..50.0f64, 5), 5),
            gated in proptest::collection::vec(proptest::bool::weighted(0.4), 25),
            m in 1usize..6,
        ) {
            // Pairs outside the gate weigh nothing: the tracks fall into clusters.
            let n = miss.len();
            let psi: Vec<Vec<f64>> =
                (0..n).map(|i| (0..m).map(|j| if gated[5 * i + j] { psi[i][j] } else { 0.0 }).collect()).collect();
            let ours = associate(&miss, &psi, m, 200);
            close(&ours, &exact(&miss, &psi, m), 1e-9);
            for b in &ours.beta {
                proptest::prop_assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            }
        }

        #[test]
        fn belief_propagation_gives_probabilities(
            miss in proptest::collection::vec(0.01..1.0f64, 1..8),
            psi in proptest::collection::vec(proptest::collection::vec(0.0..50.0f64, 8), 8),
            m in 1usize..8,
        ) {
            let n = miss.len();
            let psi: Vec<Vec<f64>> = psi[..n].iter().map(|r| r[..m].to_vec()).collect();
            let bp = belief_propagation(&miss, &psi, m, 200);
            for b in &bp.beta {
                proptest::prop_assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                proptest::prop_assert!(b.iter().all(|x| (0.0..=1.0).contains(x)));
            }
            proptest::prop_assert!(bp.unassigned.iter().all(|x| (0.0..=1.0).contains(x)));
        }
    }

    #[test]
    fn two_tracks_share_a_reading_by_their_likelihoods() {
        // Two tracks, one reading four times likelier under track 0: beta in proportion.
        let miss = [0.1, 0.1];
        let psi = vec![vec![40.0], vec![10.0]];
        let bp = belief_propagation(&miss, &psi, 1, 100);
        let ex = exact(&miss, &psi, 1);
        close(&bp, &ex, 1e-9);
        close(&associate(&miss, &psi, 1, 100), &ex, 1e-9);
        assert!(bp.beta[0][1] > 0.75 && bp.beta[1][1] < 0.25, "{bp:?}");
    }

    fn scenario_tracker() -> MultiTargetTracker {
        let filter = FilterSettings { particles: 500, ..FilterSettings::default() };
        MultiTargetTracker::new(TrackerSettings::default(), filter, 5, 1, 0, Arc::new(Geometry::default()))
    }

    fn scan(points: &[[f64; 2]], lag: usize) -> Scan {
        let sensor = [150.0, 0.0];
        Scan {
            readings: points
                .iter()
                .map(|&value| Measurement { sensor_position: sensor, value, ..Default::default() })
                .collect(),
            sensor: Vec2::new(sensor[0], sensor[1]),
            model: SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 3.0 },
            detection: Detection { labelled: false, probability: 0.9, clutter_rate: 2.0 },
            fov: FieldOfView { range_m: 100.0, occlusion: false },
            lag,
        }
    }

    #[test]
    fn a_steady_obstacle_is_confirmed_and_false_readings_are_not() {
        let mut t = scenario_tracker();
        // An obstacle at (100, 0), still; a false reading in a different place every scan.
        for k in 0..6 {
            t.predict(0.1);
            let false_reading = [60.0 + 7.0 * k as f64, 50.0 - 15.0 * k as f64];
            t.update(&scan(&[[100.0, 0.3], false_reading], 0), 0.1);
            t.update(&scan(&[[99.8, -0.2]], 0), 0.1);
            t.manage();
        }
        let confirmed: Vec<&Track> = t.confirmed().collect();
        assert_eq!(confirmed.len(), 1, "{:?}", t.tracks().iter().map(|t| (t.id, t.existence)).collect::<Vec<_>>());
        assert!((confirmed[0].estimate().position() - Vec2::new(100.0, 0.0)).norm() < 2.0);
        assert!(confirmed[0].existence > 0.99);
        let (born, deleted) = t.counts();
        assert!(born >= 6 && deleted >= 5, "born {born}, deleted {deleted}");
    }

    #[test]
    fn a_track_that_stops_being_seen_where_it_is_in_view_is_deleted() {
        let mut t = scenario_tracker();
        for _ in 0..4 {
            t.predict(0.1);
            t.update(&scan(&[[100.0, 0.0]], 0), 0.1);
            t.manage();
        }
        assert_eq!(t.confirmed().count(), 1);
        for _ in 0..8 {
            t.predict(0.1);
            t.update(&scan(&[], 0), 0.1);
            t.manage();
        }
        assert_eq!(t.tracks().len(), 0, "missed 8 times in view");
        // Out of the sensor's range, a track is not missed.
        let mut t = scenario_tracker();
        for _ in 0..4 {
            t.predict(0.1);
            t.update(&scan(&[[100.0, 0.0]], 0), 0.1);
            t.manage();
        }
        let mut far = scan(&[], 0);
        far.fov.range_m = 20.0;
        far.readings = vec![Measurement { sensor_position: [150.0, 0.0], value: [140.0, 0.0], ..Default::default() }];
        for _ in 0..8 {
            t.predict(0.1);
            t.update(&far, 0.1);
            t.manage();
        }
        assert!(t.tracks().iter().any(|k| k.id == 0 && k.existence > 0.99), "unseen, not missed");
    }
}
