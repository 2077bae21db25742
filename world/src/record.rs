//! The episode record: `trajectory.csv` rows and the statistics of `summary.json`.

use crate::World;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use swarm_common::Vec2;
use swarm_common::config::Scenario;
use swarm_common::messages::{Control, MAIN_ROBOT, ObstacleEstimate, Plan, status};

/// Header of `trajectory.csv`. One row per step per entity: each obstacle's
/// truth (entity `obstacle`, or `obstacle0`, `obstacle1`, ... when there are
/// several), then each robot's truth, control and estimate of obstacle 0.
pub const TRAJECTORY_HEADER: &str =
    "step,time_s,entity,px,py,vx,vy,ux,uy,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy,status,fused,passing\n";

/// Median, 95th percentile and maximum of a timing, microseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Timing {
    /// Median, us.
    pub median: f64,
    /// 95th percentile, us.
    pub p95: f64,
    /// Maximum, us.
    pub max: f64,
}

/// One robot's [`Summary::deadline_misses`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DeadlineMisses {
    /// The robot.
    pub robot: u32,
    /// How many steps it missed.
    pub misses: usize,
    /// Which.
    pub steps: Vec<u64>,
}

/// One robot's [`Summary::reading_turnaround_us`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Turnaround {
    /// The robot.
    pub robot: u32,
    /// Steps measured.
    pub steps: usize,
    /// Median, us.
    pub median: f64,
    /// 99th percentile, us.
    pub p99: f64,
}

impl Turnaround {
    /// Of robot `robot`'s `samples` (us).
    pub fn of(robot: u32, samples: &[f64]) -> Self {
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s.get(((s.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(0.0);
        Turnaround { robot, steps: s.len(), median: at(0.5), p99: at(0.99) }
    }
}

impl Timing {
    /// Statistics of `samples` (all zero when empty).
    pub fn of(samples: &[f64]) -> Self {
        if samples.is_empty() {
            return Timing::default();
        }
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let q = |p: f64| s[((p * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)];
        Timing { median: q(0.5), p95: q(0.95), max: s[s.len() - 1] }
    }
}

/// How often the main robot's solver ended each way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct StatusCounts {
    /// Converged.
    pub optimal: u64,
    /// Feasible at the iteration cap.
    pub iteration_limit: u64,
    /// Soft-constraint fallback.
    pub infeasible: u64,
}

/// Delivery statistics of one link, or of all links together.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct LinkStats {
    /// Sender robot id (absent in the total).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub from: Option<u32>,
    /// Receiver robot id (absent in the total).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub to: Option<u32>,
    /// Messages broadcast over the link.
    pub sent: u64,
    /// Messages fused by the receiver.
    pub delivered: u64,
    /// Messages lost.
    pub dropped: u64,
    /// Delivered after the step they were taken at.
    pub delayed: u64,
    /// Arrived beyond the lag window and discarded.
    pub too_late: u64,
    /// Still delayed on the link when the episode ended.
    pub in_flight: u64,
    /// Mean delay of the delivered messages, steps.
    pub mean_delay_steps: f64,
    /// Plans read over the link (joint planning only; the fields above count measurements).
    #[serde(default)]
    pub plans_sent: u64,
    /// Plans that arrived (possibly late).
    #[serde(default)]
    pub plans_delivered: u64,
    /// Plans lost.
    #[serde(default)]
    pub plans_dropped: u64,
}

/// Communication statistics of the run (measurement broadcast).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct CommSummary {
    /// All links together.
    pub total: LinkStats,
    /// Every directed link, ordered by (from, to).
    pub links: Vec<LinkStats>,
}

impl CommSummary {
    /// The statistics of every receiver's report: (receiver, its incoming
    /// links' counters indexed by sender).
    pub fn from_reports(reports: &[(u32, Vec<swarm_common::messages::LinkCounters>)]) -> Self {
        let mut links = Vec::new();
        let mut total = LinkStats::default();
        let mut delay_sum = 0u64;
        let mut pairs: Vec<(u32, u32, swarm_common::messages::LinkCounters)> = Vec::new();
        for (to, counters) in reports {
            for (from, k) in counters.iter().enumerate() {
                if from as u32 != *to {
                    pairs.push((from as u32, *to, *k));
                }
            }
        }
        pairs.sort_by_key(|(f, t, _)| (*f, *t));
        for (from, to, k) in pairs {
            let s = LinkStats {
                from: Some(from),
                to: Some(to),
                sent: k.sent.into(),
                delivered: k.delivered.into(),
                dropped: k.dropped.into(),
                delayed: k.delayed.into(),
                too_late: k.too_late.into(),
                // Saturating: the counters come from other processes.
                in_flight: u64::from(k.sent)
                    .saturating_sub(u64::from(k.delivered) + u64::from(k.dropped) + u64::from(k.too_late)),
                mean_delay_steps: if k.delivered > 0 { k.delay_sum as f64 / k.delivered as f64 } else { 0.0 },
                plans_sent: k.plans_sent.into(),
                plans_delivered: k.plans_delivered.into(),
                plans_dropped: k.plans_dropped.into(),
            };
            total.sent += s.sent;
            total.delivered += s.delivered;
            total.dropped += s.dropped;
            total.delayed += s.delayed;
            total.too_late += s.too_late;
            total.in_flight += s.in_flight;
            total.plans_sent += s.plans_sent;
            total.plans_delivered += s.plans_delivered;
            total.plans_dropped += s.plans_dropped;
            delay_sum += k.delay_sum;
            links.push(s);
        }
        total.mean_delay_steps = if total.delivered > 0 { delay_sum as f64 / total.delivered as f64 } else { 0.0 };
        CommSummary { total, links }
    }
}

/// A field older summaries do not have: NaN, so means leave it out instead of counting 0.
fn not_recorded() -> f64 {
    f64::NAN
}

/// A number that may be undefined (no steps, no peer reading): JSON has no NaN or infinity, so
/// serde_json writes them as `null`, which reads back as NaN here.
pub(crate) fn number_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The contents of `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Scenario name.
    pub scenario: String,
    /// Seed.
    pub seed: u64,
    /// Control steps simulated.
    pub steps: u64,
    /// Time step, s.
    pub dt: f64,
    /// Robots (main plus observers).
    pub robots: usize,
    /// Whether the main robot came within `goal_tolerance` of its goal.
    pub reached_goal: bool,
    /// Time until then, s (null if not reached).
    pub time_to_goal_s: Option<f64>,
    /// Length of the main robot's path, m.
    pub path_length_m: f64,
    /// Smallest true main-robot-to-obstacle distance, m.
    #[serde(deserialize_with = "number_or_null")]
    pub min_distance_m: f64,
    /// Whether `min_distance_m` < the safety distance D.
    pub margin_violated: bool,
    /// RMS error of the main robot's obstacle position estimate over the episode, m.
    #[serde(deserialize_with = "number_or_null")]
    pub estimation_rmse_m: f64,
    /// The same RMS error from the first step at which the main robot fused a peer's
    /// reading on (from step 0 when it has no peers), m; null when it never did. A main
    /// robot that cannot place the obstacle alone (a range sensor) starts tens of metres
    /// off until its peers' readings arrive: this is the estimate once they do, which
    /// the episode's RMSE mixes with those first steps.
    #[serde(default = "not_recorded", deserialize_with = "number_or_null")]
    pub estimation_rmse_settled_m: f64,
    /// Mean normalised estimation error squared of the main robot's position
    /// estimate, `e^T C^-1 e` over the episode: 2 for a consistent filter,
    /// larger when it is overconfident (its margin `alpha * sigma` is then too
    /// thin). Steps with a singular covariance are left out.
    #[serde(deserialize_with = "number_or_null")]
    pub estimation_nees: f64,
    /// Fraction of the main robot's steps at which the true obstacle position
    /// lies outside the estimate's 2-sigma ellipse (NEES > 4): e^-2 = 0.135
    /// for a consistent Gaussian estimate, more when it is overconfident.
    #[serde(default = "not_recorded", deserialize_with = "number_or_null")]
    pub estimation_outside_2sigma: f64,
    /// Main robot's MPC solve times, us (timing: may differ between runs).
    pub mpc_solve_us: Timing,
    /// Observers' plan times, us (timing: may differ between runs).
    pub observer_plan_us: Timing,
    /// Every robot's filter time per step (predict, fuse, resample), us (timing).
    #[serde(default)]
    pub filter_us: Timing,
    /// The world's own work per step (sensors, physics, recording), us (timing).
    #[serde(default)]
    pub world_us: Timing,
    /// Wall time per step, from the world sending the inputs to the last control, us (timing).
    #[serde(default)]
    pub step_us: Timing,
    /// Per step, `step_us` minus the slowest robot's filter and planner time:
    /// barrier, transport and waiting for a core, us (timing).
    #[serde(default)]
    pub sync_us: Timing,
    /// Over Zenoh, per robot: wall time from the world publishing the robot's input of a
    /// step to the robot's reading of that step arriving back, us (timing). The same path
    /// for every robot (receive, check, decode, seal, publish), none waiting on another:
    /// what a robot of another program adds to it shows here.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub reading_turnaround_us: Vec<Turnaround>,
    /// With `runtime.clock = "wall"`, per robot: the steps whose control had not
    /// arrived by the step's deadline (the robot kept its newest earlier one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deadline_misses: Option<Vec<DeadlineMisses>>,
    /// How the main robot's solves ended.
    pub mpc_status: StatusCounts,
    /// Accelerations or speeds the world had to clip.
    pub saturations: u64,
    /// Measurement broadcast statistics, from the robots' end-of-episode
    /// reports (empty when the run was cut short before they reported).
    pub comm: CommSummary,
    /// Robots dropped from the swarm during the run
    /// (`runtime.on_observer_failure = "continue"`), in the order they were lost.
    #[serde(default)]
    pub lost_robots: Vec<LostRobot>,
    /// Messages dropped because they were not from the robot (or the world) that
    /// joined, or were not messages at all, by key relative to the run
    /// (`control/0`, `meas/1`, ...) and reason (`malformed`, `unauthenticated`,
    /// `replayed`, `not joined`). Only Zenoh runs can receive a stranger's bytes;
    /// absent when nothing was rejected.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rejected_messages: BTreeMap<String, BTreeMap<String, u64>>,
    /// With several obstacles: the main robot against each. `min_distance_m`,
    /// `margin_violated` and the estimation figures above are then over all
    /// of them (the nearest; any; every obstacle-step pooled).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obstacles: Vec<ObstacleSummary>,
    /// With a map: the smallest distance from any robot to a wall or polygon
    /// over the run, each step's motion taken as the segment it moved along,
    /// m (0 or less: it met one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_wall_clearance_m: Option<f64>,
    /// With a map: whether a robot came closer to it than `map.clearance`, or met it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_clearance_violated: Option<bool>,
    /// With a map: how many times a robot's step would have met it (robot-steps;
    /// the world stopped the robot where it was instead).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_contacts: Option<u64>,
    /// When the robots track unlabelled readings: their confirmed tracks
    /// against the truth (`estimation_rmse_m` and `estimation_nees` above are
    /// then the main robot's matched tracks').
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking: Option<crate::tracking::TrackingSummary>,
    /// When the robots track: false readings left out because a scan was full (32 readings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clutter_dropped: Option<u64>,
    /// False when the run was cut short by a failure.
    pub complete: bool,
    /// Wall time of the whole run, s (timing: may differ between runs).
    pub wall_s: f64,
}

/// Header of `estimates.csv` (runs with several obstacles): each robot's
/// estimate of each obstacle it has seen, per step (m, m/s, m^2).
pub const ESTIMATES_HEADER: &str = "step,robot,obstacle,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy\n";

/// Header of `tracks.csv` (runs whose robots track): each robot's confirmed
/// tracks per step, by its own track id (m, m/s, m^2).
pub const TRACKS_HEADER: &str = "step,robot,track,est_px,est_py,est_vx,est_vy,est_cxx,est_cxy,est_cyy\n";

/// The main robot against one obstacle (`summary.json` `obstacles`, with several).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObstacleSummary {
    /// Obstacle id.
    pub obstacle: u32,
    /// Its safety distance D, m.
    pub safe_distance_m: f64,
    /// Smallest true main-robot-to-obstacle distance, m.
    #[serde(deserialize_with = "number_or_null")]
    pub min_distance_m: f64,
    /// Whether `min_distance_m` < D.
    pub margin_violated: bool,
    /// RMS error of the main robot's position estimate of it, over the steps it had one, m.
    #[serde(deserialize_with = "number_or_null")]
    pub estimation_rmse_m: f64,
    /// Mean NEES of that estimate (2 when consistent).
    #[serde(deserialize_with = "number_or_null")]
    pub estimation_nees: f64,
}

/// A robot dropped from the swarm.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LostRobot {
    /// Robot id.
    pub robot: u32,
    /// The step it was dropped at (it sent no control for this step).
    pub step: u64,
    /// Why, as the barrier saw it.
    pub reason: String,
}

/// Writes the trajectory and accumulates the summary statistics step by step.
#[derive(Debug, Clone)]
pub struct Recorder {
    scenario: String,
    seed: u64,
    dt: f64,
    goal: Vec2,
    goal_tolerance: f64,
    /// Safety distance D from each obstacle, m.
    safe_distances: Vec<f64>,
    robots: usize,
    steps: u64,
    path_length: f64,
    min_distance: f64,
    /// With a map: the clearance robots must keep and the least they kept, m.
    wall_clearance: Option<(f64, f64)>,
    /// Per obstacle: smallest distance (m), squared errors, their count, NEES sum and count.
    per_obstacle: Vec<ObstacleRecord>,
    /// `estimates.csv` rows so far (several obstacles only).
    estimates: Option<String>,
    /// When the robots track: their tracks against the truth, and `tracks.csv` so far.
    tracking: Option<(crate::tracking::TrackingRecord, String)>,
    /// Whether the robots track (their estimates are tracks, not obstacles by id).
    tracks: bool,
    sq_err: f64,
    n_err: u64,
    /// Of the steps since the main robot first fused a peer's reading (or from the start
    /// when it has none).
    sq_err_settled: f64,
    n_err_settled: u64,
    settled: bool,
    nees_sum: f64,
    n_nees: u64,
    /// Steps with NEES above 4 (truth outside the 2-sigma ellipse).
    n_outside_2sigma: u64,
    mpc_us: Vec<f64>,
    observer_us: Vec<f64>,
    filter_us: Vec<f64>,
    world_us: Vec<f64>,
    step_us: Vec<f64>,
    sync_us: Vec<f64>,
    status: StatusCounts,
    reached: Option<u64>,
    last_main: Option<Vec2>,
    lost: Vec<LostRobot>,
}

fn push_row(
    csv: &mut dyn Write,
    step: u64,
    dt: f64,
    entity: &str,
    p: Vec2,
    v: Vec2,
    // The robot's control, and whether it tracks (then it has no estimate of obstacle 0).
    c: Option<(&Control, bool)>,
) -> std::io::Result<()> {
    write!(csv, "{step},{},{entity},{},{},{},{}", step as f64 * dt, p.x, p.y, v.x, v.y)?;
    match c {
        // A tracking robot has no estimate of obstacle 0 (its tracks are in tracks.csv).
        Some((c, true)) => writeln!(
            csv,
            ",{},{},,,,,,,,{},{},{}",
            c.accel[0],
            c.accel[1],
            c.status,
            c.fused,
            swarm_common::messages::passing::name(c.passing)
        ),
        Some((c, false)) => {
            let m = c.estimate_mean;
            let k = c.estimate_cov;
            writeln!(
                csv,
                ",{},{},{},{},{},{},{},{},{},{},{},{}",
                c.accel[0],
                c.accel[1],
                m[0],
                m[1],
                m[2],
                m[3],
                k[0],
                k[1],
                k[2],
                c.status,
                c.fused,
                swarm_common::messages::passing::name(c.passing)
            )
        }
        None => csv.write_all(b",,,,,,,,,,,,\n"),
    }
}

impl Recorder {
    /// An empty record for `scenario`.
    pub fn new(s: &Scenario) -> Self {
        Recorder {
            scenario: s.name.clone(),
            seed: s.seed,
            dt: s.dt,
            goal: Vec2::new(s.main.goal[0], s.main.goal[1]),
            goal_tolerance: s.goal_tolerance,
            safe_distances: (0..s.obstacle_list().len()).map(|j| s.safe_distance_of(j)).collect(),
            robots: s.robot_count(),
            steps: 0,
            path_length: 0.0,
            min_distance: f64::INFINITY,
            wall_clearance: (!s.map.is_empty()).then_some((s.map.clearance, f64::INFINITY)),
            per_obstacle: vec![ObstacleRecord::default(); s.obstacle_list().len()],
            estimates: (s.obstacle_list().len() > 1 && !s.tracks()).then(|| ESTIMATES_HEADER.to_string()),
            tracking: crate::tracking::TrackingRecord::of(s).map(|r| (r, TRACKS_HEADER.to_string())),
            tracks: s.tracks(),
            sq_err: 0.0,
            n_err: 0,
            sq_err_settled: 0.0,
            n_err_settled: 0,
            settled: s.robot_count() == 1,
            nees_sum: 0.0,
            n_nees: 0,
            n_outside_2sigma: 0,
            mpc_us: Vec::new(),
            observer_us: Vec::new(),
            filter_us: Vec::new(),
            world_us: Vec::new(),
            step_us: Vec::new(),
            sync_us: Vec::new(),
            status: StatusCounts::default(),
            reached: None,
            last_main: None,
            lost: Vec::new(),
        }
    }

    /// Observes the world's state at its current step; with `controls`, the
    /// robots' decisions for that step. Writes the step's rows to `csv`
    /// (after [`TRAJECTORY_HEADER`]), so a long run never holds its trajectory in memory.
    pub fn observe(&mut self, world: &World, controls: Option<&[Control]>, csv: &mut dyn Write) -> std::io::Result<()> {
        let step = world.step();
        let obstacles = world.obstacles();
        for (j, o) in obstacles.iter().enumerate() {
            let name = if obstacles.len() == 1 { "obstacle".to_string() } else { format!("obstacle{j}") };
            push_row(csv, step, self.dt, &name, o.position, o.velocity, None)?;
        }
        for (i, r) in world.robots().iter().enumerate() {
            let c = controls.and_then(|cs| cs.iter().find(|c| c.robot as usize == i));
            push_row(csv, step, self.dt, &format!("robot{i}"), r.position, r.velocity, c.map(|c| (c, self.tracks)))?;
        }
        let main = world.robots()[MAIN_ROBOT as usize].position;
        if let Some(prev) = self.last_main {
            self.path_length += (main - prev).norm();
        }
        self.last_main = Some(main);
        self.min_distance = self.min_distance.min(world.main_distance());
        if let Some((_, least)) = &mut self.wall_clearance {
            *least = least.min(world.wall_clearance());
        }
        for (r, d) in self.per_obstacle.iter_mut().zip(world.main_distances()) {
            r.min_distance = r.min_distance.min(d);
        }
        if let Some(cs) = controls {
            self.steps += 1;
            if let Some((record, rows)) = &mut self.tracking {
                let truth: Vec<Vec2> = obstacles.iter().map(|o| o.position).collect();
                record.observe(step, &truth, cs);
                for c in cs {
                    for t in crate::tracking::reported_tracks(c, record.labelled()) {
                        let (m, k) = (t.mean, t.cov);
                        rows.push_str(&format!(
                            "{step},{},{},{},{},{},{},{},{},{}\n",
                            c.robot, t.id, m[0], m[1], m[2], m[3], k[0], k[1], k[2]
                        ));
                    }
                }
            }
            for c in cs {
                self.filter_us.push(c.filter_us);
                let reported = std::iter::once(ObstacleEstimate {
                    mean: c.estimate_mean,
                    cov: c.estimate_cov,
                    seen: u32::from(c.first_unknown == 0),
                    reserved: 0,
                })
                .chain(c.estimates.iter().take(c.more as usize).copied());
                let estimates: Vec<ObstacleEstimate> = reported.take(obstacles.len()).collect();
                if let Some(rows) = &mut self.estimates {
                    for (j, e) in estimates.iter().enumerate().filter(|(_, e)| e.seen != 0) {
                        let (m, k) = (e.mean, e.cov);
                        rows.push_str(&format!(
                            "{step},{},{j},{},{},{},{},{},{},{}\n",
                            c.robot, m[0], m[1], m[2], m[3], k[0], k[1], k[2]
                        ));
                    }
                }
                if c.robot == MAIN_ROBOT {
                    // Its own readings are some of `fused`: one more is a peer's.
                    self.settled |= c.fused > world.own_readings(MAIN_ROBOT);
                    // A tracking robot's slots are its tracks, not the obstacles by id.
                    let labelled = if self.tracks { &[] } else { estimates.as_slice() };
                    for (j, e) in labelled.iter().enumerate().filter(|(_, e)| e.seen != 0) {
                        let d = Vec2::new(e.mean[0], e.mean[1]) - obstacles[j].position;
                        self.sq_err += d.norm_squared();
                        self.n_err += 1;
                        self.per_obstacle[j].sq_err += d.norm_squared();
                        self.per_obstacle[j].n_err += 1;
                        if self.settled {
                            self.sq_err_settled += d.norm_squared();
                            self.n_err_settled += 1;
                        }
                        let [a, b, cc] = e.cov;
                        let det = a * cc - b * b;
                        if det > 0.0 {
                            let nees = (cc * d.x * d.x - 2.0 * b * d.x * d.y + a * d.y * d.y) / det;
                            self.nees_sum += nees;
                            self.n_nees += 1;
                            self.n_outside_2sigma += u64::from(nees > 4.0);
                            self.per_obstacle[j].nees_sum += nees;
                            self.per_obstacle[j].n_nees += 1;
                        }
                    }
                    self.mpc_us.push(c.solve_us);
                    match c.status {
                        status::OPTIMAL => self.status.optimal += 1,
                        status::ITERATION_LIMIT => self.status.iteration_limit += 1,
                        status::INFEASIBLE => self.status.infeasible += 1,
                        _ => {}
                    }
                } else {
                    self.observer_us.push(c.solve_us);
                }
            }
        }
        if self.reached.is_none() && (main - self.goal).norm() <= self.goal_tolerance {
            self.reached = Some(step);
        }
        Ok(())
    }

    /// Records one step's timing: its wall time and the world's own work, us.
    /// `controls` are the step's: their slowest robot is the step's critical path.
    pub fn time_step(&mut self, step_us: f64, world_us: f64, controls: &[Control]) {
        let slowest = controls.iter().map(|c| c.filter_us + c.solve_us).fold(0.0, f64::max);
        self.step_us.push(step_us);
        self.world_us.push(world_us);
        self.sync_us.push((step_us - slowest).max(0.0));
    }

    /// Records that `robot` was dropped at `step`.
    pub fn lose(&mut self, robot: u32, step: u64, reason: &str) {
        self.lost.push(LostRobot { robot, step, reason: reason.to_string() });
    }

    /// The summary so far; `wall_s` is filled in by the caller.
    pub fn summary(&self, world: &World, complete: bool) -> Summary {
        let rms = |sq: f64, n: u64| if n > 0 { (sq / n as f64).sqrt() } else { f64::NAN };
        Summary {
            scenario: self.scenario.clone(),
            seed: self.seed,
            steps: self.steps,
            dt: self.dt,
            robots: self.robots,
            reached_goal: self.reached.is_some(),
            time_to_goal_s: self.reached.map(|s| s as f64 * self.dt),
            path_length_m: self.path_length,
            min_distance_m: self.min_distance,
            margin_violated: self.per_obstacle.iter().zip(&self.safe_distances).any(|(r, d)| r.min_distance < *d),
            estimation_rmse_m: match &self.tracking {
                Some((r, _)) if self.tracks => r.summary().main.matched_rmse_m,
                _ => rms(self.sq_err, self.n_err),
            },
            estimation_rmse_settled_m: rms(self.sq_err_settled, self.n_err_settled),
            estimation_nees: match &self.tracking {
                Some((r, _)) if self.tracks => r.summary().main.matched_nees,
                _ if self.n_nees > 0 => self.nees_sum / self.n_nees as f64,
                _ => f64::NAN,
            },
            estimation_outside_2sigma: if self.n_nees > 0 {
                self.n_outside_2sigma as f64 / self.n_nees as f64
            } else {
                f64::NAN
            },
            mpc_solve_us: Timing::of(&self.mpc_us),
            observer_plan_us: Timing::of(&self.observer_us),
            filter_us: Timing::of(&self.filter_us),
            world_us: Timing::of(&self.world_us),
            step_us: Timing::of(&self.step_us),
            sync_us: Timing::of(&self.sync_us),
            reading_turnaround_us: Vec::new(),
            deadline_misses: None,
            mpc_status: self.status,
            saturations: world.saturations,
            comm: CommSummary::default(),
            // By (step, robot): robots lost together may be noticed in either order.
            lost_robots: {
                let mut lost = self.lost.clone();
                lost.sort_by_key(|l| (l.step, l.robot));
                lost
            },
            rejected_messages: BTreeMap::new(),
            obstacles: if self.per_obstacle.len() > 1 {
                self.per_obstacle
                    .iter()
                    .zip(&self.safe_distances)
                    .enumerate()
                    .map(|(j, (r, &d))| ObstacleSummary {
                        obstacle: j as u32,
                        safe_distance_m: d,
                        min_distance_m: r.min_distance,
                        margin_violated: r.min_distance < d,
                        estimation_rmse_m: rms(r.sq_err, r.n_err),
                        estimation_nees: if r.n_nees > 0 { r.nees_sum / r.n_nees as f64 } else { f64::NAN },
                    })
                    .collect()
            } else {
                Vec::new()
            },
            min_wall_clearance_m: self.wall_clearance.map(|(_, least)| least),
            wall_clearance_violated: self.wall_clearance.map(|(need, least)| least < need || world.wall_contacts > 0),
            wall_contacts: self.wall_clearance.map(|_| world.wall_contacts),
            tracking: self.tracking.as_ref().map(|(r, _)| r.summary()),
            clutter_dropped: self.tracks.then_some(world.clutter_dropped),
            complete,
            wall_s: 0.0,
        }
    }
}

/// One obstacle's running figures in a [`Recorder`].
#[derive(Debug, Clone)]
struct ObstacleRecord {
    min_distance: f64,
    sq_err: f64,
    n_err: u64,
    nees_sum: f64,
    n_nees: u64,
}

impl Default for ObstacleRecord {
    fn default() -> Self {
        ObstacleRecord { min_distance: f64::INFINITY, sq_err: 0.0, n_err: 0, nees_sum: 0.0, n_nees: 0 }
    }
}

impl Recorder {
    /// `tracking.csv` and `tracks.csv` so far, with their headers (runs whose robots track).
    pub fn tracking_csvs(&self) -> Option<(&str, &str)> {
        self.tracking.as_ref().map(|(r, rows)| (r.csv(), rows.as_str()))
    }

    /// `estimates.csv` so far, with its header (runs with several obstacles; `None` with one).
    pub fn estimates_csv(&self) -> Option<&str> {
        self.estimates.as_deref()
    }
}

/// Header of `plans.csv`: one row per horizon step of every plan a robot
/// made. A plan made at step `step` puts the robot at (px, py) at step `step + k`, m.
pub const PLANS_HEADER: &str = "step,robot,k,px,py\n";

/// The `plans.csv` rows (no header) of one robot's plans.
pub fn plan_rows(plans: &[Plan]) -> String {
    let mut out = String::new();
    for p in plans {
        for (k, q) in p.positions.iter().take(p.len as usize).enumerate() {
            out.push_str(&format!("{},{},{},{},{}\n", p.step, p.robot, k + 1, q[0], q[1]));
        }
    }
    out
}

/// `plans.csv`: the header and every robot's rows ([`plan_rows`]), ordered
/// by step, then robot, then horizon step. Rows that do not start with a
/// step and a robot id are dropped.
pub fn merge_plan_rows(bodies: &[String]) -> String {
    let mut rows: Vec<((u64, u32), &str)> = bodies
        .iter()
        .flat_map(|b| b.lines())
        .filter_map(|l| {
            let mut f = l.split(',');
            Some(((f.next()?.parse().ok()?, f.next()?.parse().ok()?), l))
        })
        .collect();
    // Stable: a robot's horizon steps stay in order.
    rows.sort_by_key(|(key, _)| *key);
    let mut out = String::from(PLANS_HEADER);
    for (_, l) in rows {
        out.push_str(l);
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timing_statistics() {
        let t = Timing::of(&[5.0, 1.0, 3.0, 2.0, 4.0]);
        assert_eq!((t.median, t.max), (3.0, 5.0));
        assert_eq!(Timing::of(&[]), Timing::default());
    }

    #[test]
    fn a_summary_with_undefined_numbers_reads_back() {
        // A main robot that never heard a peer, with no steps at all: NaN and infinity, written as null.
        let s = Scenario { observers: vec![Default::default(); 2], ..Scenario::default() };
        let sum = Recorder::new(&s).summary(&World::new(&s), false);
        assert!(sum.estimation_rmse_settled_m.is_nan() && sum.min_distance_m.is_infinite());
        let text = serde_json::to_string(&sum).unwrap();
        assert!(text.contains("\"estimation_rmse_settled_m\":null"), "{text}");
        let back: Summary = serde_json::from_str(&text).unwrap();
        assert!(
            back.estimation_rmse_settled_m.is_nan() && back.estimation_nees.is_nan() && back.min_distance_m.is_nan()
        );
        assert_eq!(back.steps, sum.steps);
    }

    #[test]
    fn the_settled_rmse_starts_at_the_first_peer_reading_and_is_null_without_one() {
        let s = Scenario { observers: vec![Default::default(); 2], ..Scenario::default() };
        let mut w = World::new(&s);
        let mut r = Recorder::new(&s);
        let mut csv = Vec::new();
        let mut step = |r: &mut Recorder, w: &mut World, off: f64, fused: u32| {
            w.step_inputs();
            let o = w.obstacle().position;
            let c = Control { robot: 0, estimate_mean: [o.x + off, o.y, 0.0, 0.0], fused, ..Default::default() };
            r.observe(w, Some(&[c]), &mut csv).unwrap();
        };
        // Alone for two steps (10 m off), then a peer's reading (1 m off) and its own again.
        step(&mut r, &mut w, 10.0, 1);
        step(&mut r, &mut w, 10.0, 1);
        assert!(r.summary(&w, true).estimation_rmse_settled_m.is_nan(), "no peer reading yet");
        step(&mut r, &mut w, 1.0, 3);
        step(&mut r, &mut w, 1.0, 1);
        let sum = r.summary(&w, true);
        assert!((sum.estimation_rmse_m - (202.0f64 / 4.0).sqrt()).abs() < 1e-9, "{}", sum.estimation_rmse_m);
        assert!((sum.estimation_rmse_settled_m - 1.0).abs() < 1e-9, "{}", sum.estimation_rmse_settled_m);
        // Before the main robot knows the obstacle its zero estimate is not an error of it.
        let (mut w, mut r) = (World::new(&s), Recorder::new(&s));
        w.step_inputs();
        let unknown = Control { robot: 0, first_unknown: 1, fused: 0, ..Default::default() };
        r.observe(&w, Some(&[unknown]), &mut Vec::new()).unwrap();
        assert!(r.summary(&w, true).estimation_rmse_m.is_nan());
        // A main robot without peers is settled from its first step.
        let alone = Scenario { observers: Vec::new(), ..s };
        let (mut w, mut r) = (World::new(&alone), Recorder::new(&alone));
        step(&mut r, &mut w, 2.0, 1);
        assert!((r.summary(&w, true).estimation_rmse_settled_m - 2.0).abs() < 1e-9);
    }

    #[test]
    fn recorder_tracks_distance_path_and_goal() {
        let mut s = Scenario::default();
        s.main.start = [0.5, 0.0];
        s.obstacle.accel_noise = 0.0;
        let mut w = World::new(&s);
        let mut r = Recorder::new(&s);
        let mut csv = TRAJECTORY_HEADER.as_bytes().to_vec();
        r.observe(&w, None, &mut csv).unwrap();
        w.step_inputs();
        let c = [Control {
            step: 0,
            robot: 0,
            accel: [0.0, 0.0],
            estimate_mean: [75.0, -19.0, 0.0, 8.0],
            ..Default::default()
        }];
        r.observe(&w, Some(&c), &mut csv).unwrap();
        let sum = r.summary(&w, true);
        assert_eq!(sum.steps, 1);
        assert!((sum.estimation_rmse_m - 1.0).abs() < 1e-12);
        assert!((sum.min_distance_m - (74.5f64.powi(2) + 400.0).sqrt()).abs() < 1e-9);
        assert_eq!(sum.time_to_goal_s, Some(0.0));
        assert_eq!(String::from_utf8(csv).unwrap().lines().count(), 1 + 4);
    }
}
