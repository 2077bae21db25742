//! `swarm scale`: how a step's cost grows with the swarm. Case 4's encounter
//! with N - 1 observers on a ring around the crossing point, run in both
//! modes, with each step's wall time split into the world's work, the robots'
//! filter and planner, and what is left (barrier, transport, waiting for a core).

use anyhow::Context;
use std::fmt::Write as _;
use std::path::Path;
use swarm_common::config::{Layout, Scenario, SwarmLayout};
use swarm_world::record::Summary;

/// One run of the scale series.
#[derive(Debug, Clone)]
pub struct Point {
    /// Robots (main plus observers).
    pub robots: usize,
    /// `multi-process` or `in-process`.
    pub mode: &'static str,
    /// The run's summary.
    pub summary: Summary,
    /// CPU time of every process of the run (user + system) over its wall time:
    /// how many of the machine's cores it kept busy.
    pub cores: f64,
}

/// CPU seconds (user + system) used so far by this process (`children`: by
/// its reaped children).
fn cpu_seconds(children: bool) -> f64 {
    use nix::sys::resource::{UsageWho, getrusage};
    let who = if children { UsageWho::RUSAGE_CHILDREN } else { UsageWho::RUSAGE_SELF };
    getrusage(who).map_or(0.0, |u| {
        let t = |v: nix::sys::time::TimeVal| v.tv_sec() as f64 + v.tv_usec() as f64 * 1e-6;
        t(u.user_time()) + t(u.system_time())
    })
}

/// `base` with `robots - 1` observers on a ring around the crossing point
/// (replacing its own), named `scale<robots>`.
pub fn scenario(base: &Scenario, robots: usize) -> Scenario {
    let mut s = base.clone();
    s.name = format!("scale{robots}");
    // Timing runs: nothing recorded beyond the summary's own.
    s.output.replay = false;
    s.observers.clear();
    // The default layout: a ring of 45 m around case 4's crossing point.
    s.swarm =
        (robots > 1).then(|| SwarmLayout { observers: robots - 1, layout: Layout::Ring, ..SwarmLayout::default() });
    s.expand_swarm();
    s
}

/// The modes `swarm scale` runs: processes over iceoryx2, one process, and (with `--zenoh`)
/// processes over Zenoh on loopback.
pub const MODES: [&str; 3] = ["multi-process", "in-process", "zenoh"];

/// Runs every size in each of `modes` ([`MODES`]) under `out/<name>-<mode>/`, in order.
pub fn run(base: &Scenario, sizes: &[usize], out: &Path, modes: &[&'static str]) -> anyhow::Result<Vec<Point>> {
    let mut points = Vec::new();
    for &n in sizes {
        let s = scenario(base, n);
        s.validate().map_err(|e| anyhow::anyhow!("{n} robots: {e}"))?;
        for &mode in modes {
            let dir = out.join(format!("{}-{mode}", s.name));
            let multi = mode != "in-process";
            let (cpu0, wall0) = (cpu_seconds(multi), std::time::Instant::now());
            let outcome = match mode {
                "multi-process" => crate::runners::launch::run_multi_process(&s, &dir),
                "zenoh" => crate::runners::net::run_local(&s, &dir, false),
                _ => crate::runners::sim::run_to_dir(&s, &dir),
            }
            .with_context(|| format!("{n} robots, {mode}"))?;
            let cores = (cpu_seconds(multi) - cpu0) / wall0.elapsed().as_secs_f64();
            eprintln!("{n} robots, {mode}: {:.2} s, {cores:.2} cores busy", outcome.summary.wall_s);
            points.push(Point { robots: n, mode, summary: outcome.summary, cores });
        }
    }
    Ok(points)
}

/// Least-squares slope of log(cost) against log(robots) over the sizes above
/// one (a single robot has no peers to wait for): cost ~ N^slope.
pub fn growth_exponent(points: &[(usize, f64)]) -> Option<f64> {
    let xy: Vec<(f64, f64)> =
        points.iter().filter(|(n, c)| *n > 1 && *c > 0.0).map(|(n, c)| ((*n as f64).ln(), c.ln())).collect();
    if xy.len() < 2 {
        return None;
    }
    let k = xy.len() as f64;
    let (mx, my) = (xy.iter().map(|p| p.0).sum::<f64>() / k, xy.iter().map(|p| p.1).sum::<f64>() / k);
    let sxx: f64 = xy.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = xy.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// Columns of `scale.csv` and the table: median per step, us.
const COLUMNS: &str =
    "robots,mode,steps,wall_s,real_time_factor,cores,step_us,world_us,filter_us,mpc_us,observer_plan_us,sync_us";

/// `scale.csv`: one row per run, medians per step.
pub fn csv(points: &[Point]) -> String {
    let mut out = format!("{COLUMNS}\n");
    for p in points {
        let s = &p.summary;
        let _ = writeln!(
            out,
            "{},{},{},{:.3},{:.3},{:.2},{:.0},{:.0},{:.0},{:.0},{:.0},{:.0}",
            p.robots,
            p.mode,
            s.steps,
            s.wall_s,
            s.steps as f64 * s.dt / s.wall_s,
            p.cores,
            s.step_us.median,
            s.world_us.median,
            s.filter_us.median,
            s.mpc_solve_us.median,
            s.observer_plan_us.median,
            s.sync_us.median
        );
    }
    out
}

/// The Markdown table, with the growth exponent of each mode's step time.
pub fn table(points: &[Point]) -> String {
    let mut md = String::from(
        "| robots | mode | wall (s) | x real time | cores busy | step (ms) | world (ms) | filter (ms) | MPC (ms) | observer plan (ms) | sync (ms) | multi / in-process wall |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for p in points {
        let s = &p.summary;
        let ratio = points
            .iter()
            .find(|q| q.robots == p.robots && q.mode == "in-process")
            .filter(|_| p.mode == "multi-process")
            .map_or(String::new(), |q| format!("{:.2}", s.wall_s / q.summary.wall_s));
        let ms = |us: f64| us / 1000.0;
        let _ = writeln!(
            md,
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} | {ratio} |",
            p.robots,
            p.mode,
            s.wall_s,
            s.steps as f64 * s.dt / s.wall_s,
            p.cores,
            ms(s.step_us.median),
            ms(s.world_us.median),
            ms(s.filter_us.median),
            ms(s.mpc_solve_us.median),
            ms(s.observer_plan_us.median),
            ms(s.sync_us.median),
        );
    }
    for (mode, _, exponent) in series(points) {
        if let Some(e) = exponent {
            let _ = writeln!(md, "\n{mode}: step time ~ N^{e:.2} (least squares over N > 1)");
        }
    }
    md
}

/// Each mode's (robots, median step us) and its fitted growth exponent, for the table and the figure.
pub fn series(points: &[Point]) -> Vec<crate::views::plot::ScaleSeries<'static>> {
    MODES
        .into_iter()
        .filter(|mode| points.iter().any(|p| p.mode == *mode))
        .map(|mode| {
            let pts: Vec<(usize, f64)> =
                points.iter().filter(|p| p.mode == mode).map(|p| (p.robots, p.summary.step_us.median)).collect();
            let e = growth_exponent(&pts);
            (mode, pts, e)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_growth_exponent_of_a_power_law_is_its_power() {
        let pts: Vec<(usize, f64)> = [1, 4, 8, 16, 32].iter().map(|&n| (n, 3.0 * (n as f64).powf(1.5))).collect();
        assert!((growth_exponent(&pts).unwrap() - 1.5).abs() < 1e-9);
        assert_eq!(growth_exponent(&pts[..2]), None, "one size above 1 fits nothing");
    }

    #[test]
    fn a_scale_scenario_has_the_asked_robots_on_a_ring() {
        let base = crate::load_scenario(None).unwrap();
        for n in [1, 4, 128] {
            let s = scenario(&base, n);
            assert_eq!(s.robot_count(), n);
            s.validate().unwrap();
            assert!(s.observers.iter().all(|o| ((o.start[0] - 75.0).hypot(o.start[1]) - 45.0).abs() < 1e-9));
        }
    }
}
