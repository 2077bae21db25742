//! `swarm study comm`: what imperfect links do to a swarm that needs them.
//!
//! Runs each scenario of a family (by default `configs/comm/`) over seeds at
//! every point of several series: the main robot alone (no observers); i.i.d.
//! loss x fixed delay; Gilbert-Elliott bursts at the same mean loss as the
//! i.i.d. points; distance-limited links; and, for the first scenario, joint
//! planning under loss and delay and the naive late fusion. Reports per point
//! the margin-violation rate with its Wilson interval, path, estimation RMSE,
//! NEES and the fraction of steps with the truth outside the 2-sigma ellipse.

use crate::experiments::sweep::{Task, mean_ci};
use std::fmt::Write as _;
use swarm_common::stats::wilson;
use swarm_world::record::Summary;

/// The scenario files `swarm study comm` runs when none are given.
pub const DEFAULT_FAMILY: [&str; 3] =
    ["configs/comm/range-main.toml", "configs/comm/hetero.toml", "configs/comm/range-all.toml"];

/// What a point of the study varies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Series {
    /// The main robot without observers: what the links are worth.
    Alone,
    /// Bernoulli loss and a fixed delay on every link.
    Iid,
    /// Gilbert-Elliott bursts with the same mean loss as an i.i.d. point.
    Burst,
    /// Links that lose every message over a distance.
    Range,
    /// Joint planning (plans through the same links) under loss and delay.
    Joint,
    /// Late measurements fused as if current (the naive baseline).
    AsCurrent,
}

impl Series {
    /// Name in tables and CSV.
    pub fn name(self) -> &'static str {
        match self {
            Series::Alone => "alone",
            Series::Iid => "iid",
            Series::Burst => "burst",
            Series::Range => "range",
            Series::Joint => "joint",
            Series::AsCurrent => "as_current",
        }
    }
}

/// The grid of a study.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Mean loss rates (i.i.d. drop probability; the bursts' stationary loss).
    pub losses: Vec<f64>,
    /// Fixed link delays, steps.
    pub delays: Vec<u64>,
    /// Link ranges of the distance-limited series, m.
    pub ranges: Vec<f64>,
    /// Mean length of a burst (messages in the bad state), at least 1.
    pub burst_length: f64,
}

/// A task with the study point it belongs to.
#[derive(Debug, Clone)]
pub struct StudyTask {
    /// The run.
    pub task: Task,
    /// The point's series.
    pub series: Series,
    /// Mean loss rate of the point.
    pub loss: f64,
    /// Fixed delay, steps.
    pub delay: u64,
    /// Link range, m (0 = unlimited).
    pub range_m: f64,
}

/// `x` to 12 significant digits, in its shortest form: a switching probability worked out in
/// floating point (0.025000000000000005) names its runs' directories as the number it means
/// (0.025). Far finer than any loss rate a study can resolve.
fn decimal(x: f64) -> String {
    format!("{x:.11e}").parse::<f64>().map_or_else(|_| x.to_string(), |r| r.to_string())
}

/// Every run of the study and notes for the user (points skipped and why).
pub fn tasks(
    files: &[std::path::PathBuf],
    grid: &Grid,
    seeds: &[u64],
) -> Result<(Vec<StudyTask>, Vec<String>), crate::ScenarioError> {
    let list = |v: &[String]| v.join(",");
    let losses: Vec<String> = grid.losses.iter().map(|x| x.to_string()).collect();
    let delays: Vec<String> = grid.delays.iter().map(|x| x.to_string()).collect();
    let mut out = Vec::new();
    let mut notes = Vec::new();
    // `loss`: the mean loss of a burst point (its switching probabilities, worked out in floating
    // point, would give back 0.20000000000000004 for 0.2); the i.i.d. drop probability otherwise.
    let add =
        |file: &std::path::PathBuf, axes: Vec<String>, series: Series, loss: Option<f64>, out: &mut Vec<StudyTask>| {
            let (ts, _) = crate::experiments::sweep::tasks(std::slice::from_ref(file), &axes, seeds)?;
            for mut t in ts {
                // Thousands of runs read by their summaries: no replay page for each.
                t.scenario.output.replay = false;
                if series == Series::Alone {
                    // `observers = []` leaves a `[swarm]` section's observers (expanded on loading)
                    // and links naming them: the main robot alone has neither.
                    t.scenario.observers.clear();
                    t.scenario.comm.links.clear();
                }
                let c = &t.scenario.comm;
                let loss = loss.unwrap_or(c.drop_probability);
                let (delay, range_m) = (c.delay_steps, c.range_m);
                out.push(StudyTask { task: t, series, loss, delay, range_m });
            }
            Ok::<(), crate::ScenarioError>(())
        };
    let mut names: Vec<(String, &std::path::PathBuf)> = Vec::new();
    for f in files {
        let name = crate::load_scenario(Some(f))?.name;
        if let Some((_, g)) = names.iter().find(|(n, _)| *n == name) {
            return Err(crate::ScenarioError::Set(
                format!("{}", f.display()),
                format!(
                    "its scenario name {name:?} is also {}'s: a study tells its scenarios apart by name",
                    g.display()
                ),
            ));
        }
        names.push((name, f));
    }
    // A burst of mean length L leaves the bad state with probability 1 / L per message.
    let exit = 1.0 / grid.burst_length;
    for (i, f) in files.iter().enumerate() {
        add(f, vec!["observers=[]".into()], Series::Alone, None, &mut out)?;
        add(
            f,
            vec![format!("comm.drop_probability={}", list(&losses)), format!("comm.delay_steps={}", list(&delays))],
            Series::Iid,
            None,
            &mut out,
        )?;
        for &p in grid.losses.iter().filter(|&&p| p > 0.0) {
            // Stationary bad fraction enter / (enter + exit) = p, every message lost there.
            let enter = p * exit / (1.0 - p);
            if p >= 1.0 || enter > 1.0 {
                notes.push(format!(
                    "burst at mean loss {p}: needs a switching probability {enter:.3} > 1 with bursts of {} messages; skipped",
                    grid.burst_length
                ));
                continue;
            }
            let axes = vec![
                "comm.burst=true".into(),
                "comm.drop_probability=0".into(),
                "comm.burst_loss=1".into(),
                format!("comm.burst_exit={}", decimal(exit)),
                format!("comm.burst_enter={}", decimal(enter)),
            ];
            add(f, axes, Series::Burst, Some(p), &mut out)?;
        }
        if !grid.ranges.is_empty() {
            let ranges: Vec<String> = grid.ranges.iter().map(|x| x.to_string()).collect();
            add(f, vec![format!("comm.range_m={}", list(&ranges))], Series::Range, None, &mut out)?;
        }
        if i == 0 {
            let few: Vec<String> = delays.iter().take(2).cloned().collect();
            let axes = vec![
                "planner.coordination=joint".into(),
                format!("comm.drop_probability={}", list(&losses)),
                format!("comm.delay_steps={}", list(&few)),
            ];
            add(f, axes, Series::Joint, None, &mut out)?;
            let late: Vec<String> = grid.delays.iter().filter(|&&d| d > 0).map(|d| d.to_string()).collect();
            if !late.is_empty() {
                let axes = vec!["comm.late_fusion=as_current".into(), format!("comm.delay_steps={}", list(&late))];
                add(f, axes, Series::AsCurrent, None, &mut out)?;
            }
        }
    }
    Ok((out, notes))
}

/// One point's outcome over its seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Scenario name.
    pub scenario: String,
    /// Series.
    pub series: Series,
    /// Mean loss rate.
    pub loss: f64,
    /// Fixed delay, steps.
    pub delay: u64,
    /// Link range, m (0 = unlimited).
    pub range_m: f64,
    /// Runs that finished.
    pub n: usize,
    /// Runs that failed.
    pub failed: usize,
    /// Runs that came within D of the obstacle.
    pub violated: usize,
    /// Mean and 95 % half-width of the path length, m.
    pub path: (f64, f64),
    /// Of the main robot's estimation RMSE over the episode, m.
    pub rmse: (f64, f64),
    /// Of its RMSE once it fused its first peer reading (`estimation_rmse_settled_m`), m.
    pub rmse_settled: (f64, f64),
    /// Of the NEES (2 when consistent).
    pub nees: (f64, f64),
    /// Of the fraction of steps with the truth outside the 2-sigma ellipse (0.135 when consistent).
    pub outside: (f64, f64),
    /// Of the true minimum distance, m.
    pub min_distance: (f64, f64),
}

impl Point {
    /// Measured violation rate with its Wilson 95 % interval.
    pub fn rate(&self) -> (f64, f64, f64) {
        wilson(self.violated, self.n).unwrap_or((f64::NAN, f64::NAN, f64::NAN))
    }
}

/// Groups the runs by point, in task order.
pub fn points(tasks: &[StudyTask], results: &[Option<Summary>]) -> Vec<Point> {
    type Acc = (Point, [Vec<f64>; 6]);
    let mut out: Vec<Acc> = Vec::new();
    for (t, r) in tasks.iter().zip(results) {
        let name = &t.task.scenario.name;
        let same = |p: &Point| {
            &p.scenario == name
                && p.series == t.series
                && p.loss == t.loss
                && p.delay == t.delay
                && p.range_m == t.range_m
        };
        let i = match out.iter().position(|(p, _)| same(p)) {
            Some(i) => i,
            None => {
                let nan = (f64::NAN, f64::NAN);
                let p = Point {
                    scenario: name.clone(),
                    series: t.series,
                    loss: t.loss,
                    delay: t.delay,
                    range_m: t.range_m,
                    n: 0,
                    failed: 0,
                    violated: 0,
                    path: nan,
                    rmse: nan,
                    rmse_settled: nan,
                    nees: nan,
                    outside: nan,
                    min_distance: nan,
                };
                out.push((p, Default::default()));
                out.len() - 1
            }
        };
        let (p, xs) = &mut out[i];
        match r {
            None => p.failed += 1,
            Some(s) => {
                p.n += 1;
                p.violated += usize::from(s.margin_violated);
                let values = [
                    s.path_length_m,
                    s.estimation_rmse_m,
                    s.estimation_nees,
                    s.estimation_outside_2sigma,
                    s.min_distance_m,
                    s.estimation_rmse_settled_m,
                ];
                for (x, v) in xs.iter_mut().zip(values) {
                    if v.is_finite() {
                        x.push(v);
                    }
                }
            }
        }
    }
    out.into_iter()
        .map(|(p, xs)| Point {
            path: mean_ci(&xs[0]),
            rmse: mean_ci(&xs[1]),
            nees: mean_ci(&xs[2]),
            outside: mean_ci(&xs[3]),
            min_distance: mean_ci(&xs[4]),
            rmse_settled: mean_ci(&xs[5]),
            ..p
        })
        .collect()
}

/// Scenario names in first-seen order.
pub fn scenarios(points: &[Point]) -> Vec<&str> {
    let mut names: Vec<&str> = Vec::new();
    for p in points {
        if !names.contains(&p.scenario.as_str()) {
            names.push(&p.scenario);
        }
    }
    names
}

/// The clean-link point of a scenario: i.i.d. series, no loss, no delay.
pub fn clean<'a>(points: &'a [Point], scenario: &str) -> Option<&'a Point> {
    points.iter().find(|p| p.scenario == scenario && p.series == Series::Iid && p.loss == 0.0 && p.delay == 0)
}

fn pm((m, ci): (f64, f64), digits: usize) -> String {
    if m.is_nan() {
        "-".into()
    } else if ci.is_nan() {
        format!("{m:.digits$}")
    } else {
        format!("{m:.digits$} ± {ci:.digits$}")
    }
}

fn rate_cell(p: &Point) -> String {
    let (r, lo, hi) = p.rate();
    if r.is_nan() { "-".into() } else { format!("{}/{} = {r:.2} ({lo:.2}-{hi:.2})", p.violated, p.n) }
}

const HEADER: &str =
    "| violated (95 % Wilson) | path (m) | RMSE (m) | RMSE after the first peer reading (m) | NEES | outside 2-sigma |";
const RULE: &str = "|---|---|---|---|---|---|";

fn metric_cells(p: &Point) -> String {
    format!(
        "| {} | {} | {} | {} | {} | {} |",
        rate_cell(p),
        pm(p.path, 1),
        pm(p.rmse, 2),
        pm(p.rmse_settled, 2),
        pm(p.nees, 2),
        pm(p.outside, 3)
    )
}

/// A table of a series against its i.i.d. baseline: for each point, `row` gives its leading
/// cells (one per `keys` column), its baseline point, and the two rows' names in the `label`
/// column; the baseline's row comes first. Nothing when the series is empty.
fn comparison<'a>(
    md: &mut String,
    title: &str,
    keys: &[&str],
    label: &str,
    series: &[&'a Point],
    row: impl Fn(&Point) -> (Vec<String>, Option<&'a Point>, [&str; 2]),
) {
    if series.is_empty() {
        return;
    }
    let header: String = keys.iter().map(|k| format!("| {k} ")).collect();
    let _ = writeln!(md, "\n{title}\n");
    let _ = writeln!(md, "{header}| {label} {HEADER}\n{}{RULE}", "|---".repeat(keys.len() + 1));
    for p in series {
        let (cells, baseline, [base_name, name]) = row(p);
        let lead: String = cells.iter().map(|c| format!("| {c} ")).collect();
        if let Some(b) = baseline {
            let _ = writeln!(md, "{lead}| {base_name} {}", metric_cells(b));
        }
        let _ = writeln!(md, "{lead}| {name} {}", metric_cells(p));
    }
}

/// The study's tables (Markdown), per scenario.
pub fn report(points: &[Point]) -> String {
    let mut md = String::from(
        "Two estimation errors of the main robot: *RMSE* over the whole episode, and *RMSE after the first \
         peer reading*, from the step at which it first fused another robot's reading (from step 0 when it \
         has no peers). A main robot that cannot place the obstacle alone is tens of metres off until its \
         peers' readings arrive, so a delay of d steps raises the episode's RMSE by those first d steps \
         even when the estimate is as good as the clean link's afterwards.\n\n",
    );
    for name in scenarios(points) {
        let of = |s: Series| points.iter().filter(move |p| p.scenario == name && p.series == s);
        let _ = writeln!(md, "## {name}\n");
        let clean = clean(points, name);
        let _ = writeln!(md, "What the links are worth (delay 0):\n\n| links {HEADER}\n|---{RULE}");
        for p in of(Series::Alone) {
            let _ = writeln!(md, "| none: the main robot alone {}", metric_cells(p));
        }
        for p in of(Series::Iid).filter(|p| p.delay == 0) {
            let _ = writeln!(md, "| i.i.d. loss {} {}", p.loss, metric_cells(p));
        }
        let _ = writeln!(md, "\nLoss x delay (i.i.d.; late measurements fused at their own step):\n");
        let _ = writeln!(md, "| loss | delay (steps) {HEADER} within the clean rate's interval |\n|---|---{RULE}---|");
        let (c_lo, c_hi) = clean.map_or((f64::NAN, f64::NAN), |c| (c.rate().1, c.rate().2));
        for p in of(Series::Iid) {
            let (r, _, _) = p.rate();
            let within = if r.is_nan() || c_lo.is_nan() {
                "-"
            } else if r >= c_lo && r <= c_hi {
                "yes"
            } else if r > c_hi {
                "no: higher"
            } else {
                "no: lower"
            };
            let _ = writeln!(md, "| {} | {} {} {within} |", p.loss, p.delay, metric_cells(p));
        }
        let iid = |loss: f64, delay: u64| of(Series::Iid).find(move |p| p.loss == loss && p.delay == delay);
        let bursts: Vec<&Point> = of(Series::Burst).collect();
        comparison(
            &mut md,
            "Bursts (Gilbert-Elliott) against i.i.d. loss of the same mean (delay 0):",
            &["mean loss"],
            "links",
            &bursts,
            |b| (vec![b.loss.to_string()], iid(b.loss, 0), ["i.i.d.", "bursts"]),
        );
        let ranges: Vec<&Point> = of(Series::Range).collect();
        if !ranges.is_empty() {
            let _ = writeln!(md, "\nDistance-limited links (every message over the range lost):\n");
            let _ = writeln!(md, "| range (m) {HEADER}\n|---{RULE}");
            for p in ranges {
                let _ = writeln!(md, "| {} {}", p.range_m, metric_cells(p));
            }
        }
        let joint: Vec<&Point> = of(Series::Joint).collect();
        comparison(
            &mut md,
            "Joint against independent planning, plans and measurements over the same links:",
            &["loss", "delay (steps)"],
            "planning",
            &joint,
            |j| (vec![j.loss.to_string(), j.delay.to_string()], iid(j.loss, j.delay), ["independent", "joint"]),
        );
        let naive: Vec<&Point> = of(Series::AsCurrent).collect();
        comparison(
            &mut md,
            "Late fusion: at the measurement's own step against as if current (no loss):",
            &["delay (steps)"],
            "late fusion",
            &naive,
            |a| (vec![a.delay.to_string()], iid(0.0, a.delay), ["at measurement time", "as current"]),
        );
        md.push('\n');
    }
    md
}

/// Every point as CSV: rates as fractions with their Wilson interval, means with 95 % half-widths.
pub fn csv(points: &[Point]) -> String {
    let mut csv = String::from(
        "scenario,series,loss,delay_steps,range_m,n,failed,violated,violation_rate,violation_lo,violation_hi,path_m,path_ci95,rmse_m,rmse_ci95,rmse_settled_m,rmse_settled_ci95,nees,nees_ci95,outside_2sigma,outside_2sigma_ci95,min_distance_m,min_distance_ci95\n",
    );
    for p in points {
        let (r, lo, hi) = p.rate();
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{r},{lo},{hi},{},{},{},{},{},{},{},{},{},{},{},{}",
            p.scenario,
            p.series.name(),
            p.loss,
            p.delay,
            p.range_m,
            p.n,
            p.failed,
            p.violated,
            p.path.0,
            p.path.1,
            p.rmse.0,
            p.rmse.1,
            p.rmse_settled.0,
            p.rmse_settled.1,
            p.nees.0,
            p.nees.1,
            p.outside.0,
            p.outside.1,
            p.min_distance.0,
            p.min_distance.1
        );
    }
    csv
}

/// Per scenario: `heatmap-<name>.svg` (violation rate, path and RMSE over loss x delay, i.i.d.)
/// and `curves-<name>.svg` (the same against mean loss at delay 0: i.i.d. and bursts with their
/// 95 % bands, the main robot alone dashed). Returns the files written.
pub fn write_figures(points: &[Point], out: &std::path::Path) -> anyhow::Result<Vec<std::path::PathBuf>> {
    use crate::views::plot::{BandSeries, HeatPanel, write_band_curves, write_heatmaps};
    let mut written = Vec::new();
    for name in scenarios(points) {
        let iid: Vec<&Point> = points.iter().filter(|p| p.scenario == name && p.series == Series::Iid).collect();
        let mut losses: Vec<f64> = iid.iter().map(|p| p.loss).collect();
        losses.sort_by(f64::total_cmp);
        losses.dedup();
        let mut delays: Vec<u64> = iid.iter().map(|p| p.delay).collect();
        delays.sort_unstable();
        delays.dedup();
        if losses.is_empty() || delays.is_empty() {
            continue;
        }
        let at = |l: f64, d: u64| iid.iter().find(|p| p.loss == l && p.delay == d);
        let grid = |f: &dyn Fn(&Point) -> f64| -> Vec<Vec<f64>> {
            delays.iter().map(|&d| losses.iter().map(|&l| at(l, d).map_or(f64::NAN, |p| f(p))).collect()).collect()
        };
        let panels = [
            HeatPanel { title: "margin-violation rate", values: grid(&|p| p.rate().0), digits: 2 },
            HeatPanel { title: "path length (m)", values: grid(&|p| p.path.0), digits: 1 },
            HeatPanel { title: "estimation RMSE, episode (m)", values: grid(&|p| p.rmse.0), digits: 1 },
            HeatPanel {
                title: "RMSE after the first peer reading (m)",
                values: grid(&|p| p.rmse_settled.0),
                digits: 1,
            },
        ];
        let xl: Vec<String> = losses.iter().map(|l| l.to_string()).collect();
        let yl: Vec<String> = delays.iter().map(|d| d.to_string()).collect();
        let path = out.join(format!("heatmap-{name}.svg"));
        let n = iid.first().map_or(0, |p| p.n);
        let title = format!("{name}: i.i.d. loss x delay ({n} seeds per cell)");
        write_heatmaps(&title, ("loss rate", &xl), ("delay (steps)", &yl), &panels, &path)?;
        written.push(path);

        let of = |s: Series| points.iter().filter(move |p| p.scenario == name && p.series == s);
        let mut bursts: Vec<&Point> = of(Series::Burst).collect();
        bursts.sort_by(|a, b| a.loss.total_cmp(&b.loss));
        let at0: Vec<&Point> = losses.iter().filter_map(|&l| at(l, 0).copied()).collect();
        let alone = of(Series::Alone).next();
        let (x0, x1) = (losses[0], losses[losses.len() - 1]);
        let metric = |f: &dyn Fn(&Point) -> (f64, f64, f64)| -> Vec<BandSeries<'static>> {
            let line = |ps: &[&Point]| ps.iter().map(|p| (p.loss, f(p).0, f(p).1, f(p).2)).collect::<Vec<_>>();
            let mut v: Vec<BandSeries<'static>> = vec![("i.i.d. loss", 0, false, line(&at0))];
            if !bursts.is_empty() {
                // The burst series starts from the same clean-link point.
                let mut ps: Vec<&Point> = at0.iter().copied().filter(|p| p.loss == 0.0).collect();
                ps.extend(bursts.iter().copied());
                v.push(("bursts, same mean loss", 1, false, line(&ps)));
            }
            if let Some(a) = alone {
                let (m, lo, hi) = f(a);
                v.push(("main robot alone", 2, true, vec![(x0, m, lo, hi), (x1, m, lo, hi)]));
            }
            v
        };
        let ci = |(m, c): (f64, f64)| (m, m - c, m + c);
        let panels = vec![
            ("margin-violation rate (Wilson 95 %)", metric(&|p| p.rate())),
            ("path length (m)", metric(&|p| ci(p.path))),
            ("estimation RMSE, episode (m)", metric(&|p| ci(p.rmse))),
            ("RMSE after the first peer reading (m)", metric(&|p| ci(p.rmse_settled))),
        ];
        let path = out.join(format!("curves-{name}.svg"));
        write_band_curves(
            &format!("{name}: against mean loss, delay 0 ({n} seeds per point)"),
            "mean loss rate",
            &panels,
            &path,
        )?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> Grid {
        Grid { losses: vec![0.0, 0.5, 0.95], delays: vec![0, 2, 5], ranges: vec![50.0], burst_length: 10.0 }
    }

    #[test]
    fn the_study_grid_has_every_series_and_bursts_of_the_requested_mean_loss() {
        let f = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/case4.toml"));
        let (ts, notes) = tasks(&[f], &grid(), &[0, 1]).unwrap();
        let count = |s: Series| ts.iter().filter(|t| t.series == s).count();
        // 1 alone point, 3 x 3 iid, 1 burst (0.95 needs a switching probability above 1), 1 range,
        // 3 x 2 joint (the first two delays) and 2 late-fusion points; two seeds each.
        assert_eq!(
            [Series::Alone, Series::Iid, Series::Burst, Series::Range, Series::Joint, Series::AsCurrent].map(count),
            [2, 18, 2, 2, 12, 4]
        );
        assert_eq!(notes.len(), 1, "{notes:?}");
        let b = ts.iter().find(|t| t.series == Series::Burst).unwrap();
        assert!((b.loss - 0.5).abs() < 1e-12 && b.task.scenario.comm.burst && b.task.scenario.comm.burst_exit == 0.1);
        assert!(ts.iter().filter(|t| t.series == Series::Alone).all(|t| t.task.scenario.observers.is_empty()));
        let dirs: std::collections::HashSet<&str> = ts.iter().map(|t| t.task.dir.as_str()).collect();
        assert_eq!(dirs.len(), ts.len(), "every run has its own directory");
    }

    #[test]
    fn burst_directories_name_their_switching_probabilities_without_float_noise() {
        let f = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/case4.toml"));
        let g = Grid { losses: vec![0.2, 0.5, 0.8], delays: vec![0], ranges: vec![], burst_length: 10.0 };
        let (ts, _) = tasks(&[f], &g, &[0]).unwrap();
        let bursts: Vec<&str> = ts.iter().filter(|t| t.series == Series::Burst).map(|t| t.task.dir.as_str()).collect();
        assert_eq!(bursts.len(), 3);
        // 0.2 * 0.1 / 0.8 is 0.025000000000000005 in floating point.
        assert!(bursts[0].contains("comm.burst_enter=0.025-"), "{bursts:?}");
        assert!(bursts.iter().all(|d| d.len() < 120 && !d.contains("0000000")), "{bursts:?}");
        assert_eq!(
            (decimal(0.1), decimal(0.4), decimal(1.0 / 3.0)),
            ("0.1".into(), "0.4".into(), "0.333333333333".into())
        );
    }
}
