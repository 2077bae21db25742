//! `swarm sweep`: scenarios x seeds, several runs at a time, with a table of
//! margin-violation rate, goal rate and means with 95% confidence intervals.

use crate::sim::{Outcome, run_to_dir};
use anyhow::Context;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Mutex;
use swarm_common::config::Scenario;
use swarm_world::record::Summary;

/// Mean and half-width of the 95% confidence interval (normal approximation).
pub fn mean_ci(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, f64::NAN);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, 1.96 * (var / n).sqrt())
}

/// One run of a sweep: the grid point's label and the resolved scenario.
#[derive(Debug, Clone)]
pub struct Task {
    /// Scenario name plus grid assignment, e.g. `case4 comm.drop_probability=0.2`.
    pub label: String,
    /// Directory name of the run under the sweep's output directory.
    pub dir: String,
    /// The resolved scenario (seed included).
    pub scenario: Scenario,
    /// Its grid point: the `KEY=VALUE` assignments of the `--grid` axes, in axis order.
    pub point: Vec<String>,
}

/// The cartesian product of `grid` (`KEY=V1,V2,...` each) over the scenario
/// files and seeds, plus notes for the user. A file that resolves to a
/// scenario already in the sweep (the same file twice) is run once, with a
/// note. Distinct scenarios that share a name are told apart by their
/// [`Scenario::fingerprint`] in labels and directories (`case4-1a2b3c4d`), so
/// their rows and runs never mix.
pub fn tasks(
    files: &[std::path::PathBuf],
    grid: &[String],
    seeds: &[u64],
) -> Result<(Vec<Task>, Vec<String>), crate::ScenarioError> {
    let mut points: Vec<Vec<String>> = vec![vec![]];
    for g in grid {
        let (key, values) = g
            .split_once('=')
            .ok_or_else(|| crate::ScenarioError::Set(format!("--grid {g}"), "expected KEY=V1,V2,...".into()))?;
        points = points
            .into_iter()
            .flat_map(|p| {
                grid_values(values).into_iter().map(move |v| {
                    let mut q = p.clone();
                    q.push(format!("{key}={v}"));
                    q
                })
            })
            .collect();
    }
    // (file, grid point, resolved scenario), each distinct resolved scenario once.
    let mut bases: Vec<(&std::path::PathBuf, &Vec<String>, Scenario)> = Vec::new();
    let mut notes = Vec::new();
    for f in files {
        for p in &points {
            let base = crate::load_scenario_overridden(Some(f), p, "--grid")?;
            // The seed is the sweep's to set: files that differ only in it are the same scenario.
            let same = |b: &Scenario| Scenario { seed: 0, ..b.clone() } == Scenario { seed: 0, ..base.clone() };
            match bases.iter().find(|(_, _, b)| same(b)) {
                Some((g, _, _)) => notes.push(format!(
                    "{}{}: the same scenario as {}; run once",
                    f.display(),
                    p.iter().map(|s| format!(" {s}")).collect::<String>(),
                    g.display()
                )),
                None => bases.push((f, p, base)),
            }
        }
    }
    let label_of = |name: &str, p: &[String]| {
        std::iter::once(name.to_string()).chain(p.iter().cloned()).collect::<Vec<_>>().join(" ")
    };
    let mut out = Vec::new();
    for (f, p, base) in &bases {
        let plain = label_of(&base.name, p);
        let shared = bases.iter().filter(|(_, q, b)| label_of(&b.name, q) == plain).count() > 1;
        let label = if shared { label_of(&format!("{}-{}", base.name, base.fingerprint()), p) } else { plain };
        if shared {
            notes.push(format!(
                "{}: its scenario name is shared by a different scenario; labelled {label:?}",
                f.display()
            ));
        }
        let stem: String =
            label.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.=".contains(c) { c } else { '_' }).collect();
        for &seed in seeds {
            out.push(Task {
                label: label.clone(),
                dir: format!("{stem}-seed{seed}"),
                scenario: Scenario { seed, ..base.clone() },
                point: p.to_vec(),
            });
        }
    }
    Ok((out, notes))
}

/// The values of a `--grid` axis: split at the commas outside brackets,
/// braces and quotes, so array and table values (`main.goal=[0,0],[10,0]`)
/// stay whole, as `--set` takes them.
fn grid_values(values: &str) -> Vec<&str> {
    let (mut out, mut depth, mut quote, mut start) = (Vec::new(), 0i32, None, 0);
    for (i, c) in values.char_indices() {
        match (quote, c) {
            (Some(q), _) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(c),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',') if depth == 0 => {
                out.push(&values[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    out.push(&values[start..]);
    out
}

/// Runs every task, `jobs` at a time, writing each run's outputs under
/// `out/<task.dir>/`. A run whose directory already holds the outputs of the
/// same resolved scenario is not run again (resumable sweeps). One failed run
/// is recorded and does not stop the others. Results come back in task order.
pub fn run_all(tasks: &[Task], jobs: usize, out: &Path, multi_process: bool) -> Vec<anyhow::Result<Summary>> {
    let next = Mutex::new(0usize);
    let results: Mutex<Vec<Option<anyhow::Result<Summary>>>> = Mutex::new((0..tasks.len()).map(|_| None).collect());
    let bar = indicatif::ProgressBar::new(tasks.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs, {elapsed} elapsed, ETA {eta} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1) {
            scope.spawn(|| {
                loop {
                    let i = {
                        let mut n = next.lock().expect("sweep queue poisoned");
                        let i = *n;
                        *n += 1;
                        i
                    };
                    let Some(t) = tasks.get(i) else { break };
                    if crate::launch::stop_requested() {
                        // Interrupted: the runs in progress finish; the rest wait for the next invocation.
                        break;
                    }
                    let dir = out.join(&t.dir);
                    let r = finished(&dir, &t.scenario).map(Ok).unwrap_or_else(|| {
                        if multi_process {
                            crate::launch::run_multi_process(&t.scenario, &dir).map(|o| o.summary)
                        } else {
                            run_to_dir(&t.scenario, &dir).map(|o: Outcome| o.summary)
                        }
                    });
                    let r = r.with_context(|| format!("{} seed {}", t.label, t.scenario.seed));
                    if let Err(e) = &r {
                        // A hidden bar (stderr not a terminal) drops println: say it plainly.
                        if bar.is_hidden() {
                            eprintln!("failed: {e:#}");
                        } else {
                            bar.println(format!("failed: {e:#}"));
                        }
                    }
                    bar.inc(1);
                    results.lock().expect("sweep results poisoned")[i] = Some(r);
                }
            });
        }
    });
    bar.finish();
    results
        .into_inner()
        .expect("sweep results poisoned")
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(anyhow::anyhow!("not run: the sweep was interrupted"))))
        .collect()
}

/// The summary of a finished run of exactly this scenario by this build, if `dir` holds one.
fn finished(dir: &Path, s: &Scenario) -> Option<Summary> {
    let recorded = std::fs::read_to_string(dir.join("scenario.toml")).ok()?;
    if recorded != toml::to_string(s).ok()? || !dir.join("trajectory.csv").exists() {
        return None;
    }
    let provenance: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("provenance.json")).ok()?).ok()?;
    let build = crate::build_id()?;
    if provenance.get("build").and_then(|b| b.as_str()) != Some(build.as_str()) {
        return None;
    }
    let summary: Summary = serde_json::from_slice(&std::fs::read(dir.join("summary.json")).ok()?).ok()?;
    summary.complete.then_some(summary)
}

/// Statistics of one grid point over its seeds.
#[derive(Debug, Clone)]
pub struct GroupStats {
    /// Scenario name plus grid assignment.
    pub label: String,
    /// Runs that finished.
    pub n: usize,
    /// Runs that failed (no summary).
    pub failed: usize,
    /// Runs whose true minimum distance fell below D.
    pub violated: usize,
    /// Runs that reached the goal.
    pub reached: usize,
    /// (mean, 95% CI half-width) of each [`METRICS`] entry.
    pub metrics: Vec<(f64, f64)>,
}

/// Reads one metric from a run's summary (None when it does not apply, e.g. goal not reached).
pub type Metric = fn(&Summary) -> Option<f64>;

/// Metrics averaged per grid point: (column name, value of one run).
pub const METRICS: [(&str, Metric); 6] = [
    ("path_length_m", |s| Some(s.path_length_m)),
    ("time_to_goal_s", |s| s.time_to_goal_s),
    ("min_distance_m", |s| Some(s.min_distance_m)),
    ("estimation_rmse_m", |s| Some(s.estimation_rmse_m)),
    ("estimation_nees", |s| Some(s.estimation_nees)),
    ("mpc_solve_us_median", |s| Some(s.mpc_solve_us.median)),
];

/// Groups `rows` (task label, summary or None for a failed run) by label, in first-seen order.
pub fn group_stats(rows: &[(String, Option<Summary>)]) -> Vec<GroupStats> {
    let mut labels: Vec<&str> = Vec::new();
    for (label, _) in rows {
        if !labels.contains(&label.as_str()) {
            labels.push(label);
        }
    }
    labels
        .into_iter()
        .map(|label| {
            let of_label = || rows.iter().filter(move |(l, _)| l == label);
            let rs: Vec<&Summary> = of_label().filter_map(|(_, s)| s.as_ref()).collect();
            GroupStats {
                label: label.to_string(),
                n: rs.len(),
                failed: of_label().filter(|(_, s)| s.is_none()).count(),
                violated: rs.iter().filter(|s| s.margin_violated).count(),
                reached: rs.iter().filter(|s| s.reached_goal).count(),
                metrics: METRICS
                    .iter()
                    .map(|(_, f)| mean_ci(&rs.iter().filter_map(|s| f(s)).collect::<Vec<_>>()))
                    .collect(),
            }
        })
        .collect()
}

/// One table cell: mean ± 95% CI, or what is missing.
fn cell(mean: f64, ci: f64) -> String {
    match (mean.is_nan(), ci.is_nan()) {
        (true, _) => "no data".to_string(),
        (false, true) => format!("{mean:.2} (n = 1, no interval)"),
        (false, false) => format!("{mean:.2} ± {ci:.2}"),
    }
}

/// The per-grid-point table in Markdown (mean ± 95% CI; failed runs counted, not averaged).
pub fn summary_table(rows: &[(String, Option<Summary>)]) -> String {
    let mut md = String::from(
        "| scenario | n | failed | margin violated | reached goal | path length (m) | time to goal (s) | min distance (m) | estimation RMSE (m) | NEES | MPC median (us) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for g in group_stats(rows) {
        let _ = write!(md, "| {} | {} | {} | {}/{} | {}/{} |", g.label, g.n, g.failed, g.violated, g.n, g.reached, g.n);
        for (m, ci) in &g.metrics {
            let _ = write!(md, " {} |", cell(*m, *ci));
        }
        md.push('\n');
    }
    md
}

/// The same statistics as CSV: rates as fractions, then mean and CI columns.
pub fn summary_csv(rows: &[(String, Option<Summary>)]) -> String {
    let mut csv = String::from("scenario,n,failed,margin_violation_rate,goal_rate");
    for (name, _) in METRICS {
        let _ = write!(csv, ",{name}_mean,{name}_ci95");
    }
    csv.push('\n');
    for g in group_stats(rows) {
        let n = g.n.max(1) as f64;
        let _ = write!(
            csv,
            "{},{},{},{},{}",
            csv_field(&g.label),
            g.n,
            g.failed,
            g.violated as f64 / n,
            g.reached as f64 / n
        );
        for (m, ci) in &g.metrics {
            let _ = write!(csv, ",{m},{ci}");
        }
        csv.push('\n');
    }
    csv
}

/// Writes a sweep's tables into `out`: `summary.md` (returned too), `summary.csv` and
/// `runs.csv`, from its runs as (label, directory) and their results, in the sweep's order.
pub fn write_tables(
    out: &Path,
    runs: &[(String, String)],
    results: &[anyhow::Result<Summary>],
) -> anyhow::Result<String> {
    let rows: Vec<(String, Option<Summary>)> =
        runs.iter().zip(results).map(|((label, _), r)| (label.clone(), r.as_ref().ok().cloned())).collect();
    let md = summary_table(&rows);
    let write = |name: &str, text: &str| {
        std::fs::write(out.join(name), text).with_context(|| format!("writing {}/{name}", out.display()))
    };
    write("summary.md", &md)?;
    write("summary.csv", &summary_csv(&rows))?;
    write("runs.csv", &runs_csv(runs, results))?;
    Ok(md)
}

/// One row per run (given as label and directory): its label, directory, outcome, and every
/// summary field (nested fields joined with '_'; per-link lists left to each summary.json).
pub fn runs_csv(runs: &[(String, String)], results: &[anyhow::Result<Summary>]) -> String {
    let flat: Vec<Option<Vec<(String, String)>>> = results
        .iter()
        .map(|r| r.as_ref().ok().and_then(|s| serde_json::to_value(s).ok()).map(|v| flatten("", &v)))
        .collect();
    let columns: Vec<String> =
        flat.iter().flatten().next().map(|f| f.iter().map(|(k, _)| k.clone()).collect()).unwrap_or_default();
    let mut csv = format!("label,dir,outcome,{}\n", columns.join(","));
    for (((label, dir), r), f) in runs.iter().zip(results).zip(&flat) {
        let outcome = match r {
            Ok(_) => "ok".to_string(),
            Err(e) => csv_field(&format!("failed: {e:#}")),
        };
        let _ = write!(csv, "{},{},{outcome}", csv_field(label), csv_field(dir));
        let values: Vec<(String, String)> = f.clone().unwrap_or_default();
        for c in &columns {
            let v = values.iter().find(|(k, _)| k == c).map_or(String::new(), |(_, v)| csv_field(v));
            let _ = write!(csv, ",{v}");
        }
        csv.push('\n');
    }
    csv
}

/// One line's values along an axis: (axis value, the metric of each run there).
type AxisSamples = Vec<(String, Vec<f64>)>;

/// Escapes text for HTML.
fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// `summary.html`: the summary table, each row linking to its runs' replay
/// pages (those that have one), and one figure per metric and grid axis:
/// the metric's mean with its 95 % interval against the axis, one line per
/// scenario and combination of the other axes. Self-contained: no script, no network.
pub fn summary_html(tasks: &[Task], results: &[anyhow::Result<Summary>], out: &Path) -> anyhow::Result<String> {
    let rows: Vec<(String, Option<Summary>)> =
        tasks.iter().zip(results).map(|(t, r)| (t.label.clone(), r.as_ref().ok().cloned())).collect();
    let groups = group_stats(&rows);
    let mut html = String::from(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>swarm sweep</title>\n<style>\n\
         body { font: 14px/1.4 system-ui, sans-serif; margin: 16px; color: #1a1a1a; }\n\
         table { border-collapse: collapse; font-variant-numeric: tabular-nums; }\n\
         td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: left; vertical-align: top; }\n\
         th { background: #f2f2f2; }\n td.runs a { margin-right: 6px; }\n\
         .figures { display: flex; flex-wrap: wrap; gap: 12px; }\n a { color: #0b57d0; }\n\
         </style>\n</head>\n<body>\n<h1>Sweep summary</h1>\n",
    );
    let _ = writeln!(
        html,
        "<p>{} runs in {} groups; mean &plusmn; 95 % confidence interval over the seeds. Each run links to its replay page.</p>",
        tasks.len(),
        groups.len()
    );
    html.push_str("<div style=\"overflow-x: auto\">\n<table>\n<tr><th>scenario</th><th>n</th><th>failed</th><th>margin violated</th><th>reached goal</th>");
    for (name, _) in METRICS {
        let _ = write!(html, "<th>{}</th>", html_escape(name));
    }
    html.push_str("<th>runs</th></tr>\n");
    for g in &groups {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}/{}</td><td>{}/{}</td>",
            html_escape(&g.label),
            g.n,
            g.failed,
            g.violated,
            g.n,
            g.reached,
            g.n
        );
        for (m, ci) in &g.metrics {
            let _ = write!(html, "<td>{}</td>", html_escape(&cell(*m, *ci)));
        }
        html.push_str("<td class=\"runs\">");
        for t in tasks.iter().filter(|t| t.label == g.label) {
            if out.join(&t.dir).join("replay.html").is_file() {
                let _ = write!(html, "<a href=\"{}/replay.html\">seed {}</a>", html_escape(&t.dir), t.scenario.seed);
            }
        }
        html.push_str("</td></tr>\n");
    }
    html.push_str("</table>\n</div>\n");
    // One figure per metric and axis.
    let axes: Vec<String> = {
        let mut keys: Vec<String> = Vec::new();
        for t in tasks {
            for a in &t.point {
                let key = a.split_once('=').map_or(a.as_str(), |(k, _)| k).to_string();
                if !keys.contains(&key) {
                    keys.push(key);
                }
            }
        }
        keys
    };
    for axis in &axes {
        let _ = writeln!(html, "<h2>Against {}</h2>\n<div class=\"figures\">", html_escape(axis));
        for (name, metric) in &METRICS {
            // Lines: the scenario and the other axes' values; points: this axis' values.
            let mut lines: Vec<(String, AxisSamples)> = Vec::new();
            for (t, r) in tasks.iter().zip(results) {
                let Ok(summary) = r else { continue };
                let Some(v) = metric(summary) else { continue };
                let value = t.point.iter().find_map(|a| a.strip_prefix(&format!("{axis}="))).unwrap_or("");
                let others: Vec<&str> =
                    t.point.iter().filter(|a| !a.starts_with(&format!("{axis}="))).map(String::as_str).collect();
                let line = std::iter::once(t.scenario.name.as_str()).chain(others).collect::<Vec<_>>().join(" ");
                let l = match lines.iter_mut().find(|(n, _)| *n == line) {
                    Some(l) => l,
                    None => {
                        lines.push((line, Vec::new()));
                        lines.last_mut().expect("just pushed")
                    }
                };
                match l.1.iter_mut().find(|(x, _)| x == value) {
                    Some((_, vs)) => vs.push(v),
                    None => l.1.push((value.to_string(), vec![v])),
                }
            }
            let series: Vec<crate::plot::IntervalSeries> = lines
                .into_iter()
                .map(|(label, pts)| (label, pts.into_iter().map(|(x, vs)| (x, mean_ci(&vs))).collect()))
                .collect();
            html.push_str(&crate::plot::interval_svg(name, axis, &series)?);
        }
        html.push_str("</div>\n");
    }
    html.push_str("</body>\n</html>\n");
    Ok(html)
}

fn flatten(prefix: &str, v: &serde_json::Value) -> Vec<(String, String)> {
    match v {
        serde_json::Value::Object(m) => m
            .iter()
            .flat_map(|(k, v)| flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}_{k}") }, v))
            .collect(),
        serde_json::Value::Array(_) => Vec::new(),
        serde_json::Value::Null => vec![(prefix.to_string(), String::new())],
        serde_json::Value::String(s) => vec![(prefix.to_string(), s.clone())],
        other => vec![(prefix.to_string(), other.to_string())],
    }
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_values_keep_arrays_and_strings_whole() {
        assert_eq!(grid_values("0,0.5,1"), vec!["0", "0.5", "1"]);
        assert_eq!(grid_values("[0,0],[10,0]"), vec!["[0,0]", "[10,0]"]);
        assert_eq!(grid_values("\"a,b\",c"), vec!["\"a,b\"", "c"]);
        assert_eq!(grid_values("{ x = [1, 2] },[3]"), vec!["{ x = [1, 2] }", "[3]"]);
    }

    #[test]
    fn a_grid_over_array_values_resolves_each_point() {
        let cfg = std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/case4.toml"));
        let (t, _) = tasks(&[cfg], &["main.goal=[0,0],[10,0]".to_string()], &[0]).unwrap();
        let goals: Vec<[f64; 2]> = t.iter().map(|t| t.scenario.main.goal).collect();
        assert_eq!(goals, vec![[0.0, 0.0], [10.0, 0.0]]);
    }

    #[test]
    fn confidence_interval_of_constant_is_zero() {
        assert_eq!(mean_ci(&[2.0, 2.0, 2.0]), (2.0, 0.0));
        let (m, ci) = mean_ci(&[1.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (ci - 1.96).abs() < 1e-12);
    }
}
