//! `swarm scale`: how a step's cost grows with the swarm, or with the
//! obstacles. Case 4's encounter with N - 1 observers on a ring around the
//! crossing point (and, for `--obstacles`, K obstacles crossing the main
//! robot's way in turn), run in both modes, with each step's wall time split
//! into the world's work, the robots' filter and planner, and what is left
//! (barrier, transport, waiting for a core).

use anyhow::Context;
use std::fmt::Write as _;
use std::path::Path;
use swarm_common::config::{Layout, Scenario, SwarmLayout};
use swarm_common::math::ln;
use swarm_world::record::Summary;

/// One run of the scale series.
#[derive(Debug, Clone)]
pub struct Point {
    /// Robots (main plus observers).
    pub robots: usize,
    /// Moving obstacles.
    pub obstacles: usize,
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

/// [`scenario`] with `obstacles` moving obstacles crossing the main robot's way in turn, named
/// `scale<robots>-obstacles<obstacles>`. One is `base`'s own. Several cross at even steps
/// along the way (the k-th of K at the fraction k / (K + 1) of it), alternately from either
/// side, each at the speed of `base`'s obstacle and as far from the way as `base`'s is, times
/// 0.5 + that fraction, so each reaches the way about when the main robot does (`base`'s
/// obstacle at the middle of the way, case 4's, keeps its own start).
pub fn crowd(base: &Scenario, robots: usize, obstacles: usize) -> Scenario {
    let mut s = scenario(base, robots);
    s.name = format!("scale{robots}-obstacles{obstacles}");
    if obstacles > 1 {
        let v = |a: [f64; 2]| swarm_common::Vec2::from(a);
        let (start, goal, o) = (v(s.main.start), v(s.main.goal), s.obstacle.clone());
        let way = (goal - start).normalize();
        let normal = swarm_common::Vec2::new(-way.y, way.x);
        // The side base's obstacle starts on, and how far from the way.
        let offset = (v(o.position) - start).dot(&normal);
        let speed = v(o.velocity).norm();
        s.obstacles = (1..=obstacles)
            .map(|k| {
                let f = k as f64 / (obstacles + 1) as f64;
                let side = if k % 2 == 1 { offset } else { -offset };
                let at = start + (goal - start) * f + normal * (side * (0.5 + f));
                let velocity = normal * (-side.signum() * speed);
                swarm_common::config::Obstacle {
                    position: [at.x, at.y],
                    velocity: [velocity.x, velocity.y],
                    ..o.clone()
                }
            })
            .collect();
        s.obstacle = s.obstacles[0].clone();
    }
    s
}

/// The modes `swarm scale` runs: processes over iceoryx2, one process, and (with `--zenoh`)
/// processes over Zenoh on loopback.
pub const MODES: [&str; 3] = ["multi-process", "in-process", "zenoh"];

/// Runs every size, and with `obstacles` every obstacle count at each size ([`crowd`]), in each of
/// `modes` ([`MODES`]) under `out/<name>-<mode>/`, in order.
pub fn run(
    base: &Scenario,
    sizes: &[usize],
    obstacles: &[usize],
    out: &Path,
    modes: &[&'static str],
) -> anyhow::Result<Vec<Point>> {
    let mut points = Vec::new();
    let runs: Vec<(usize, Option<usize>)> = sizes
        .iter()
        .flat_map(|&n| {
            let counts: Vec<Option<usize>> =
                if obstacles.is_empty() { vec![None] } else { obstacles.iter().map(|&k| Some(k)).collect() };
            counts.into_iter().map(move |k| (n, k))
        })
        .collect();
    for (n, k) in runs {
        let s = k.map_or_else(|| scenario(base, n), |k| crowd(base, n, k));
        let what = k.map_or(format!("{n} robots"), |k| format!("{n} robots, {k} obstacles"));
        s.validate().map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
        for &mode in modes {
            let dir = out.join(format!("{}-{mode}", s.name));
            let multi = mode != "in-process";
            let (cpu0, wall0) = (cpu_seconds(multi), std::time::Instant::now());
            let outcome = match mode {
                "multi-process" => crate::runners::launch::run_multi_process(&s, &dir),
                "zenoh" => crate::runners::net::run_local(&s, &dir, false, &[]),
                _ => crate::runners::sim::run_to_dir(&s, &dir),
            }
            .with_context(|| format!("{what}, {mode}"))?;
            let cores = (cpu_seconds(multi) - cpu0) / wall0.elapsed().as_secs_f64();
            eprintln!("{what}, {mode}: {:.2} s, {cores:.2} cores busy", outcome.summary.wall_s);
            let obstacles = s.obstacle_list().len();
            points.push(Point { robots: n, obstacles, mode, summary: outcome.summary, cores });
        }
    }
    Ok(points)
}

/// Least-squares slope of log(cost) against log(size) over the sizes of at least `from`
/// (robots from 2: a single robot has no peers to wait for): cost ~ N^slope.
pub fn growth_exponent(points: &[(usize, f64)], from: usize) -> Option<f64> {
    let xy: Vec<(f64, f64)> =
        points.iter().filter(|(n, c)| *n >= from && *c > 0.0).map(|(n, c)| (ln(*n as f64), ln(*c))).collect();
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
const COLUMNS: &str = "robots,mode,steps,wall_s,real_time_factor,cores,step_us,world_us,filter_us,mpc_us,observer_plan_us,sync_us,obstacles";

/// `scale.csv`: one row per run, medians per step.
pub fn csv(points: &[Point]) -> String {
    let mut out = format!("{COLUMNS}\n");
    for p in points {
        let s = &p.summary;
        let _ = writeln!(
            out,
            "{},{},{},{:.3},{:.3},{:.2},{:.0},{:.0},{:.0},{:.0},{:.0},{:.0},{}",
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
            s.sync_us.median,
            p.obstacles
        );
    }
    out
}

/// Whether the points are a series over obstacle counts (`swarm scale --obstacles`).
fn by_obstacles(points: &[Point]) -> bool {
    points.iter().any(|p| p.obstacles != points[0].obstacles)
}

/// The Markdown table, with the growth exponent of each mode's step time; over obstacle
/// counts, each row's step, MPC and observer plan also as a ratio to the same robots and mode
/// with the fewest obstacles.
pub fn table(points: &[Point]) -> String {
    let obstacles = by_obstacles(points);
    let mut md = String::from(
        "| robots | obstacles | mode | wall (s) | x real time | cores busy | step (ms) | world (ms) | filter (ms) | MPC (ms) | observer plan (ms) | sync (ms) | multi / in-process wall |",
    );
    md += if obstacles { " step / MPC / plan against the fewest obstacles |\n" } else { "\n" };
    md += "|---|---|---|---|---|---|---|---|---|---|---|---|---|";
    md += if obstacles { "---|\n" } else { "\n" };
    for p in points {
        let s = &p.summary;
        let ratio = points
            .iter()
            .find(|q| q.robots == p.robots && q.obstacles == p.obstacles && q.mode == "in-process")
            .filter(|_| p.mode == "multi-process")
            .map_or(String::new(), |q| format!("{:.2}", s.wall_s / q.summary.wall_s));
        let ms = |us: f64| us / 1000.0;
        let _ = write!(
            md,
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.2} | {:.2} | {:.2} | {:.2} | {ratio} |",
            p.robots,
            p.obstacles,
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
        if obstacles {
            let fewest = points
                .iter()
                .filter(|q| q.robots == p.robots && q.mode == p.mode)
                .min_by_key(|q| q.obstacles)
                .map(|q| &q.summary)
                .unwrap_or(s);
            let r = |a: f64, b: f64| if b > 0.0 { format!("{:.2}", a / b) } else { "-".into() };
            let _ = write!(
                md,
                " {} / {} / {} |",
                r(s.step_us.median, fewest.step_us.median),
                r(s.mpc_solve_us.median, fewest.mpc_solve_us.median),
                r(s.observer_plan_us.median, fewest.observer_plan_us.median)
            );
        }
        md.push('\n');
    }
    let n = if obstacles { "K (obstacles)" } else { "N" };
    for (mode, _, exponent) in series(points) {
        if let Some(e) = exponent {
            let over = if obstacles { "all K" } else { "N > 1" };
            let _ = writeln!(md, "\n{mode}: step time ~ {n}^{e:.2} (least squares over {over})");
        }
    }
    md
}

/// Each mode's (size, median step us) and its fitted growth exponent, for the table and the
/// figure: the size is the robots, or the obstacles for a series over obstacle counts.
pub fn series(points: &[Point]) -> Vec<crate::views::plot::ScaleSeries<'static>> {
    let obstacles = by_obstacles(points);
    MODES
        .into_iter()
        .filter(|mode| points.iter().any(|p| p.mode == *mode))
        .map(|mode| {
            let pts: Vec<(usize, f64)> = points
                .iter()
                .filter(|p| p.mode == mode)
                .map(|p| (if obstacles { p.obstacles } else { p.robots }, p.summary.step_us.median))
                .collect();
            let e = growth_exponent(&pts, if obstacles { 1 } else { 2 });
            (mode, pts, e)
        })
        .collect()
}

/// What the figure's size axis counts: `robots`, or `obstacles` for a series over obstacle counts.
pub fn size_axis(points: &[Point]) -> &'static str {
    if by_obstacles(points) { "obstacles" } else { "robots" }
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_common::math::{hypot, powf};

    #[test]
    fn the_growth_exponent_of_a_power_law_is_its_power() {
        let pts: Vec<(usize, f64)> = [1, 4, 8, 16, 32].iter().map(|&n| (n, 3.0 * powf(n as f64, 1.5))).collect();
        assert!((growth_exponent(&pts, 2).unwrap() - 1.5).abs() < 1e-9);
        assert_eq!(growth_exponent(&pts[..2], 2), None, "one size above 1 fits nothing");
        assert!((growth_exponent(&pts[..2], 1).unwrap() - 1.5).abs() < 1e-9, "from 1: both");
    }

    #[test]
    fn a_scale_scenario_has_the_asked_robots_on_a_ring() {
        let base = crate::load_scenario(None).unwrap();
        for n in [1, 4, 128] {
            let s = scenario(&base, n);
            assert_eq!(s.robot_count(), n);
            s.validate().unwrap();
            assert!(s.observers.iter().all(|o| (hypot(o.start[0] - 75.0, o.start[1]) - 45.0).abs() < 1e-9));
        }
    }

    #[test]
    fn a_crowd_scenario_has_the_asked_obstacles_crossing_the_way_in_turn() {
        let base = crate::load_scenario(None).unwrap();
        // One: case 4's own obstacle, the scenario otherwise the ring's.
        let one = crowd(&base, 7, 1);
        assert_eq!((one.obstacle_list(), one.observers.len()), (std::slice::from_ref(&base.obstacle), 6));
        for k in [2, 4, 8, 16, 32] {
            let s = crowd(&base, 7, k);
            s.validate().unwrap();
            assert_eq!(s.obstacle_list().len(), k);
            let mut crossings = Vec::new();
            for (i, o) in s.obstacle_list().iter().enumerate() {
                // Each moves straight across the way (the x axis here) towards it.
                assert!(o.velocity[0] == 0.0 && o.velocity[1] * o.position[1] < 0.0, "{k}: obstacle {i} {o:?}");
                assert_eq!(o.velocity[1].abs(), 8.0);
                crossings.push(o.position[0]);
            }
            assert!(crossings.windows(2).all(|w| w[0] > w[1]), "{k}: crossings {crossings:?}");
            let middle = (k % 2 == 1).then(|| &s.obstacle_list()[k / 2]);
            assert!(middle.is_none_or(|o| o.position == base.obstacle.position), "{k}: {middle:?}");
        }
    }
}
