//! How well the robots track when readings are unlabelled: each robot's
//! confirmed tracks (as its controls report them) against the true
//! obstacles, step by step, by OSPA and GOSPA (cut-off [`CUTOFF_M`], orders 1
//! and 2), false tracks, missed obstacles, track switches and NEES.

use serde::{Deserialize, Serialize};
use swarm_common::config::{PlannerKind, Scenario};
use swarm_common::messages::{Control, MAIN_ROBOT};
use swarm_common::tracking::{assign, gospa, ospa};
use swarm_common::{Mat2, Vec2};

/// The OSPA and GOSPA cut-off c, m: a track farther than this from every
/// obstacle is a false track, an obstacle farther from every track is missed.
pub const CUTOFF_M: f64 = 10.0;

/// Header of `tracking.csv`: per step and tracking robot, its confirmed
/// tracks against the truth (OSPA and GOSPA in m, c = 10 m).
pub const TRACKING_HEADER: &str =
    "step,robot,tracks,ospa_p1,ospa_p2,gospa_p1,gospa_p2,missed,false_tracks,switches,matched_nees\n";

/// One robot's tracking figures over a run (`summary.json` `tracking`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrackingFigures {
    /// Mean OSPA distance, order 1, m.
    pub ospa_p1_m: f64,
    /// Mean OSPA distance, order 2, m.
    pub ospa_p2_m: f64,
    /// Mean GOSPA distance (alpha = 2), order 1, m.
    pub gospa_p1_m: f64,
    /// Mean GOSPA distance (alpha = 2), order 2, m.
    pub gospa_p2_m: f64,
    /// Confirmed tracks farther than c from every obstacle they could be
    /// matched to, per step.
    pub false_tracks_per_step: f64,
    /// Obstacle-steps with no confirmed track within c (matched one to one).
    pub missed_obstacle_steps: f64,
    /// Times an obstacle's matched track changed from one track to another.
    pub track_switches: f64,
    /// Mean NEES of the matched tracks' positions (2 when consistent; null without a match).
    #[serde(deserialize_with = "crate::record::number_or_null")]
    pub matched_nees: f64,
    /// RMS position error of the matched tracks, m (null without a match).
    #[serde(deserialize_with = "crate::record::number_or_null")]
    pub matched_rmse_m: f64,
    /// Steps counted.
    pub steps: u64,
}

/// `summary.json` `tracking`: the main robot's figures and their mean over every tracking robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingSummary {
    /// The cut-off c of every figure, m.
    pub cutoff_m: f64,
    /// The main robot's.
    pub main: TrackingFigures,
    /// The mean over every robot that tracks (the main robot and the information-seeking observers).
    pub all_robots: TrackingFigures,
}

/// One robot's running sums.
#[derive(Debug, Clone, Default)]
struct Sums {
    ospa1: f64,
    ospa2: f64,
    gospa1: f64,
    gospa2: f64,
    false_tracks: u64,
    missed: u64,
    switches: u64,
    nees: f64,
    n_nees: u64,
    sq_err: f64,
    /// Matched pairs (the RMSE's count; NEES counts only those with an invertible covariance).
    matched: u64,
    steps: u64,
    /// The track each obstacle was last matched to.
    last: Vec<Option<u32>>,
}

impl Sums {
    fn figures(&self) -> TrackingFigures {
        let n = self.steps.max(1) as f64;
        TrackingFigures {
            ospa_p1_m: self.ospa1 / n,
            ospa_p2_m: self.ospa2 / n,
            gospa_p1_m: self.gospa1 / n,
            gospa_p2_m: self.gospa2 / n,
            false_tracks_per_step: self.false_tracks as f64 / n,
            missed_obstacle_steps: self.missed as f64,
            track_switches: self.switches as f64,
            matched_nees: if self.n_nees > 0 { self.nees / self.n_nees as f64 } else { f64::NAN },
            matched_rmse_m: if self.matched > 0 { (self.sq_err / self.matched as f64).sqrt() } else { f64::NAN },
            steps: self.steps,
        }
    }
}

/// A confirmed track as a control reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReportedTrack {
    /// The robot's id for the track.
    pub id: u32,
    /// `[px, py, vx, vy]`, m and m/s.
    pub mean: [f64; 4],
    /// Position covariance `[cxx, cxy, cyy]`, m^2.
    pub cov: [f64; 3],
}

impl ReportedTrack {
    /// Position, m.
    pub fn position(&self) -> Vec2 {
        Vec2::new(self.mean[0], self.mean[1])
    }
    /// Position covariance, m^2.
    pub fn covariance(&self) -> Mat2 {
        Mat2::new(self.cov[0], self.cov[1], self.cov[1], self.cov[2])
    }
}

/// The tracks a control carries: a tracking robot's confirmed tracks (slots
/// with `seen` = 1 + id), or with `labelled` readings each seen obstacle's
/// estimate as the track of its id.
pub fn reported_tracks(c: &Control, labelled: bool) -> Vec<ReportedTrack> {
    let track = |id: u32, mean: &[f64; 4], cov: &[f64; 3]| ReportedTrack { id, mean: *mean, cov: *cov };
    let slots = c.estimates.iter().take(c.more as usize);
    if labelled {
        let first = (c.first_unknown == 0).then(|| track(0, &c.estimate_mean, &c.estimate_cov));
        let rest = slots.enumerate().filter(|(_, e)| e.seen != 0).map(|(j, e)| track(1 + j as u32, &e.mean, &e.cov));
        first.into_iter().chain(rest).collect()
    } else {
        slots.filter(|e| e.seen != 0).map(|e| track(e.seen - 1, &e.mean, &e.cov)).collect()
    }
}

/// The tracking record of a run whose robots track ([`Scenario::tracks`]).
#[derive(Debug, Clone)]
pub struct TrackingRecord {
    /// Whether the readings are labelled (`output.tracking`): a robot's
    /// estimate of obstacle j is then its track j.
    labelled: bool,
    /// Which robots track, by id (policy observers keep no estimate).
    tracking: Vec<bool>,
    sums: Vec<Sums>,
    csv: String,
}

impl TrackingRecord {
    /// The record of `s`, or `None` when its readings are labelled and
    /// `output.tracking` is off.
    pub fn of(s: &Scenario) -> Option<Self> {
        (s.tracks() || s.output.tracking).then(|| {
            let n = s.robot_count();
            let obstacles = s.obstacle_list().len();
            TrackingRecord {
                labelled: !s.tracks(),
                tracking: (0..n as u32)
                    .map(|id| id == MAIN_ROBOT || s.planner_kind_of(id) == Some(PlannerKind::Mi))
                    .collect(),
                sums: vec![Sums { last: vec![None; obstacles], ..Sums::default() }; n],
                csv: TRACKING_HEADER.to_string(),
            }
        })
    }

    /// Scores each tracking robot's control of `step` against the true obstacle positions `truth` (m).
    pub fn observe(&mut self, step: u64, truth: &[Vec2], controls: &[Control]) {
        for c in controls {
            let k = c.robot as usize;
            if !self.tracking.get(k).copied().unwrap_or(false) {
                continue;
            }
            let tracks = reported_tracks(c, self.labelled);
            let positions: Vec<Vec2> = tracks.iter().map(|t| t.position()).collect();
            let g1 = gospa(&positions, truth, CUTOFF_M, 1.0);
            let g2 = gospa(&positions, truth, CUTOFF_M, 2.0);
            let s = &mut self.sums[k];
            s.steps += 1;
            s.ospa1 += ospa(&positions, truth, CUTOFF_M, 1.0);
            s.ospa2 += ospa(&positions, truth, CUTOFF_M, 2.0);
            s.gospa1 += g1.distance;
            s.gospa2 += g2.distance;
            s.false_tracks += g1.false_targets as u64;
            s.missed += g1.missed as u64;
            // The one-to-one matching of order 1: a pair nearer than c is a track of that obstacle.
            let mut switches = 0;
            let (mut nees_sum, mut n_nees) = (0.0, 0);
            if !tracks.is_empty() && !truth.is_empty() {
                let (rows, cols) = (tracks.len().min(truth.len()), tracks.len().max(truth.len()));
                let by_track = tracks.len() <= truth.len();
                let d = |i: usize, j: usize| {
                    let (t, o) = if by_track { (i, j) } else { (j, i) };
                    (tracks[t].position() - truth[o]).norm()
                };
                let cost: Vec<f64> = (0..rows)
                    .flat_map(|i| (0..cols).map(move |j| (i, j)))
                    .map(|(i, j)| d(i, j).min(CUTOFF_M))
                    .collect();
                for (i, j) in assign(&cost, rows, cols).into_iter().enumerate() {
                    let (t, o) = if by_track { (i, j) } else { (j, i) };
                    let e = tracks[t].position() - truth[o];
                    if e.norm() >= CUTOFF_M {
                        continue;
                    }
                    if s.last[o].is_some_and(|prev| prev != tracks[t].id) {
                        switches += 1;
                    }
                    s.last[o] = Some(tracks[t].id);
                    s.sq_err += e.norm_squared();
                    s.matched += 1;
                    if let Some(inv) = tracks[t].covariance().try_inverse() {
                        let nees = (e.transpose() * inv * e)[0];
                        nees_sum += nees;
                        n_nees += 1;
                        s.nees += nees;
                        s.n_nees += 1;
                    }
                }
            }
            s.switches += switches;
            let nees = if n_nees > 0 { nees_sum / n_nees as f64 } else { f64::NAN };
            self.csv.push_str(&format!(
                "{step},{},{},{},{},{},{},{},{},{switches},{}\n",
                c.robot,
                tracks.len(),
                ospa(&positions, truth, CUTOFF_M, 1.0),
                ospa(&positions, truth, CUTOFF_M, 2.0),
                g1.distance,
                g2.distance,
                g1.missed,
                g1.false_targets,
                if nees.is_nan() { String::new() } else { nees.to_string() },
            ));
        }
    }

    /// Whether the readings are labelled (the record scores estimates by obstacle id).
    pub fn labelled(&self) -> bool {
        self.labelled
    }

    /// `tracking.csv` so far, with its header.
    pub fn csv(&self) -> &str {
        &self.csv
    }

    /// The summary: the main robot's figures and their mean over the tracking robots.
    pub fn summary(&self) -> TrackingSummary {
        let figures: Vec<TrackingFigures> = self
            .sums
            .iter()
            .zip(&self.tracking)
            .filter(|(s, t)| **t && s.steps > 0)
            .map(|(s, _)| s.figures())
            .collect();
        let n = figures.len().max(1) as f64;
        let mean = |f: fn(&TrackingFigures) -> f64| {
            let known: Vec<f64> = figures.iter().map(f).filter(|v| !v.is_nan()).collect();
            if known.is_empty() { f64::NAN } else { known.iter().sum::<f64>() / known.len() as f64 }
        };
        let all = TrackingFigures {
            ospa_p1_m: figures.iter().map(|f| f.ospa_p1_m).sum::<f64>() / n,
            ospa_p2_m: figures.iter().map(|f| f.ospa_p2_m).sum::<f64>() / n,
            gospa_p1_m: figures.iter().map(|f| f.gospa_p1_m).sum::<f64>() / n,
            gospa_p2_m: figures.iter().map(|f| f.gospa_p2_m).sum::<f64>() / n,
            false_tracks_per_step: figures.iter().map(|f| f.false_tracks_per_step).sum::<f64>() / n,
            missed_obstacle_steps: figures.iter().map(|f| f.missed_obstacle_steps).sum::<f64>() / n,
            track_switches: figures.iter().map(|f| f.track_switches).sum::<f64>() / n,
            matched_nees: mean(|f| f.matched_nees),
            matched_rmse_m: mean(|f| f.matched_rmse_m),
            steps: figures.iter().map(|f| f.steps).sum(),
        };
        TrackingSummary { cutoff_m: CUTOFF_M, main: self.sums[MAIN_ROBOT as usize].figures(), all_robots: all }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_common::messages::ObstacleEstimate;

    fn control(robot: u32, tracks: &[(u32, [f64; 2])]) -> Control {
        let mut c = Control { robot, first_unknown: 1, more: tracks.len() as u32, ..Control::default() };
        for (e, (id, p)) in c.estimates.iter_mut().zip(tracks) {
            *e = ObstacleEstimate { mean: [p[0], p[1], 0.0, 0.0], cov: [1.0, 0.0, 1.0], seen: 1 + id, reserved: 0 };
        }
        c
    }

    #[test]
    fn switches_false_tracks_and_misses_are_counted() {
        let mut s = Scenario::default();
        s.sensor.labelled = false;
        s.obstacles = vec![s.obstacle.clone(), s.obstacle.clone()];
        let mut r = TrackingRecord::of(&s).expect("unlabelled readings track");
        let truth = [Vec2::new(0.0, 0.0), Vec2::new(50.0, 0.0)];
        // Step 0: track 3 on obstacle 0, track 5 30 m from anything (false), obstacle 1 missed.
        r.observe(0, &truth, &[control(0, &[(3, [1.0, 0.0]), (5, [20.0, 30.0])])]);
        // Step 1: track 4 takes obstacle 0 over (a switch); track 6 on obstacle 1.
        r.observe(1, &truth, &[control(0, &[(4, [0.0, 1.0]), (6, [50.0, 0.5])])]);
        let f = r.summary().main;
        assert_eq!((f.steps, f.track_switches, f.false_tracks_per_step, f.missed_obstacle_steps), (2, 1.0, 0.5, 1.0));
        // NEES of unit covariance: the squared errors 1, 1, 0.25.
        assert!((f.matched_nees - 2.25 / 3.0).abs() < 1e-12, "{}", f.matched_nees);
        // GOSPA p = 1 at step 0: 1 + 10/2 (false) + 10/2 (missed) = 11; at step 1: 1 + 0.5.
        assert!((f.gospa_p1_m - (11.0 + 1.5) / 2.0).abs() < 1e-12, "{}", f.gospa_p1_m);
        assert_eq!(r.csv().lines().count(), 3);
        assert!(r.csv().lines().nth(2).unwrap().starts_with("1,0,2,"));
        // Labelled readings have no tracking record, unless asked for: then estimate j is track j.
        assert!(TrackingRecord::of(&Scenario::default()).is_none());
        let mut s = Scenario::default();
        s.output.tracking = true;
        let mut r = TrackingRecord::of(&s).expect("asked for");
        let labelled = Control {
            robot: 0,
            first_unknown: 0,
            estimate_mean: [1.0, 0.0, 0.0, 0.0],
            estimate_cov: [1.0, 0.0, 1.0],
            ..Control::default()
        };
        r.observe(0, &[Vec2::zeros()], &[labelled]);
        let f = r.summary().main;
        assert_eq!((f.false_tracks_per_step, f.missed_obstacle_steps, f.ospa_p1_m), (0.0, 0.0, 1.0));
    }
}
