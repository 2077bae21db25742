//! A robot's end-of-run report ([`RobotReport`]): what a robot hands back to
//! the run when its episode is over (its incoming links' counters, its plans,
//! and the main robot's particle snapshots and MPC instances). It travels
//! one way per runner: a robot thread returns it on join, a robot process
//! leaves it in `logs/report-agent-N.json` for the launcher, a Zenoh robot
//! sends it to the world. [`outcome`] makes the run's outcome of the reports,
//! the same for every runner.

use crate::runners::sim::Outcome;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use swarm_agent::problem::{PlanJson, ProblemJson};
use swarm_common::config::Scenario;
use swarm_common::messages::{LinkCounters, MAIN_ROBOT};
use swarm_runtime::robot_loop::Finished;
use swarm_world::record::{CommSummary, Summary, merge_plan_rows, plan_rows};

/// What one robot reports at the end of its episode.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotReport {
    /// The robot.
    pub robot: u32,
    /// Its incoming links' counters, indexed by sender (an external robot's are the world's own).
    #[serde(default)]
    pub links: Vec<LinkCounters>,
    /// Its plans as `plans.csv` rows (no header; empty unless `output.replay`).
    #[serde(default)]
    pub plans: String,
    /// `particles.csv`, when it logged particle snapshots (the main robot, `output.particle_steps`).
    #[serde(default)]
    pub particles: Option<String>,
    /// Its recorded MPC instances (the main robot, `output.mpc_steps`): (step, `swarm mpc` input).
    #[serde(default)]
    pub mpc: Vec<(u64, ProblemJson)>,
    /// Its recorded planning instances (an observer, `output.planner_steps`): (step, `swarm plan` input).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub planner: Vec<(u64, PlanJson)>,
    /// The readings it fused (`output.readings`, a tracking robot): `readings.csv` rows without their source.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub readings: Vec<String>,
    /// Messages it dropped as not from the world (Zenoh), by key and reason.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rejected_messages: BTreeMap<String, BTreeMap<String, u64>>,
}

impl RobotReport {
    /// The report of robot `robot`, whose episode ended as `done`.
    pub fn of(robot: u32, done: &Finished) -> Self {
        RobotReport {
            robot,
            links: done.links.clone(),
            plans: plan_rows(&done.plans),
            particles: done.robot.particles_csv(),
            mpc: done.robot.mpc_instances().to_vec(),
            planner: done.robot.planner_instances().to_vec(),
            readings: done.robot.readings_log().to_vec(),
            rejected_messages: BTreeMap::new(),
        }
    }
}

/// The run's outcome from the world's `summary` and the robots' reports (any order, any
/// subset): the links' counters and the plans of the robots still in the swarm at the end
/// (a robot dropped from the swarm may live on and report, but its links are not the
/// swarm's), and the main robot's particle snapshots and MPC instances.
pub fn outcome(s: &Scenario, mut summary: Summary, mut reports: Vec<RobotReport>, sources: Option<&str>) -> Outcome {
    let lost: Vec<u32> = summary.lost_robots.iter().map(|l| l.robot).collect();
    // What any robot dropped counts, lost or not.
    for r in &reports {
        swarm_runtime::zenoh_link::seal::Rejections::merge(&mut summary.rejected_messages, &r.rejected_messages);
    }
    reports.retain(|r| !lost.contains(&r.robot));
    reports.sort_by_key(|r| r.robot);
    let readings = sources.map(|sources| readings_csv(sources, &reports));
    let links: Vec<(u32, Vec<LinkCounters>)> = reports.iter().map(|r| (r.robot, r.links.clone())).collect();
    summary.comm = CommSummary::from_reports(&links);
    let plans = s.output.replay.then(|| merge_plan_rows(&reports.iter().map(|r| r.plans.clone()).collect::<Vec<_>>()));
    let planner_instances = reports
        .iter_mut()
        .flat_map(|r| std::mem::take(&mut r.planner).into_iter().map(|(k, p)| (r.robot, k, p)))
        .collect();
    let main = reports.into_iter().find(|r| r.robot == MAIN_ROBOT);
    let (particles, mpc_instances) = main.map_or((None, Vec::new()), |m| (m.particles, m.mpc));
    Outcome { summary, particles, mpc_instances, planner_instances, plans, estimates: None, tracking: None, readings }
}

/// `readings.csv` ([`swarm_agent::readings::READINGS_HEADER`]): the robots'
/// fused readings (`reports`, by robot) with the true source of each from the
/// world's `sources` (rows `step,sender,reading,source`).
pub fn readings_csv(sources: &str, reports: &[RobotReport]) -> String {
    let source: std::collections::HashMap<(&str, &str, &str), &str> = sources
        .lines()
        .filter_map(|l| {
            let mut f = l.splitn(4, ',');
            Some(((f.next()?, f.next()?, f.next()?), f.next()?))
        })
        .collect();
    let mut csv = swarm_agent::readings::READINGS_HEADER.to_string();
    for row in reports.iter().flat_map(|r| &r.readings) {
        // Fields: robot, step, taken, sender, kind, sensor_x, sensor_y, reading, ...
        let f: Vec<&str> = row.split(',').collect();
        let of = (f.len() >= 8 && !f[7].is_empty()).then(|| source.get(&(f[2], f[3], f[7]))).flatten();
        csv.push_str(row);
        csv.push(',');
        csv.push_str(of.copied().unwrap_or(""));
        csv.push('\n');
    }
    csv
}
