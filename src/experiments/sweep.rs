//! `swarm sweep`: scenarios x seeds, several runs at a time, with a table of
//! margin-violation rate, goal rate and means with 95% confidence intervals.

use crate::runners::sim::{Outcome, run_to_dir};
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
        let mut base = base.clone();
        // Figures and replay pages name the grid point.
        if base.output.label.is_empty() {
            base.output.label = p.join(" ");
        }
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
/// is recorded and does not stop the others. Results come back in task order, with the
/// number of runs whose outputs were kept from before.
pub fn run_all(tasks: &[Task], jobs: usize, out: &Path, multi_process: bool) -> (Vec<anyhow::Result<Summary>>, usize) {
    let next = Mutex::new(0usize);
    let kept = std::sync::atomic::AtomicUsize::new(0);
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
                    if crate::runners::launch::stop_requested() {
                        // Interrupted: the runs in progress finish; the rest wait for the next invocation.
                        break;
                    }
                    let dir = out.join(&t.dir);
                    let r = match finished(&dir, &t.scenario) {
                        Some(s) => {
                            kept.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            Ok(s)
                        }
                        None if multi_process => {
                            crate::runners::launch::run_multi_process(&t.scenario, &dir).map(|o| o.summary)
                        }
                        None => run_to_dir(&t.scenario, &dir).map(|o: Outcome| o.summary),
                    };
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
    let results = results
        .into_inner()
        .expect("sweep results poisoned")
        .into_iter()
        .map(|r| r.unwrap_or_else(|| Err(anyhow::Error::new(NotRun))))
        .collect();
    (results, kept.into_inner())
}

/// What a sweep did: its runs, those kept from before, failed and not run; shown in one line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tally {
    /// Runs of the sweep.
    pub runs: usize,
    /// Runs whose outputs were kept from before.
    pub kept: usize,
    /// Runs that failed.
    pub failed: usize,
    /// Runs an interrupted sweep never started.
    pub not_run: usize,
}

impl Tally {
    /// The tally of `results`, `kept` of which were kept from before.
    pub fn of(results: &[anyhow::Result<Summary>], kept: usize) -> Self {
        let count = |f: fn(&Fate) -> bool| results.iter().filter(|r| f(&fate(r))).count();
        Tally {
            runs: results.len(),
            kept,
            failed: count(|f| matches!(f, Fate::Failed)),
            not_run: count(|f| matches!(f, Fate::NotRun)),
        }
    }
}

impl std::fmt::Display for Tally {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let Tally { runs, kept, failed, not_run } = *self;
        write!(
            f,
            "{runs} runs: {kept} kept from before, {} run ({failed} failed), {not_run} not run",
            runs - kept - not_run
        )
    }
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
    crate::rundir::RunDir::new(dir).complete_summary()
}

/// A run that an interrupted sweep never started: counted apart from the runs that failed.
#[derive(Debug, thiserror::Error)]
#[error("not run: the sweep was interrupted")]
pub struct NotRun;

/// One run as the sweep's tables see it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunRow {
    /// Scenario name plus grid assignment: the run's row of the summary table.
    pub label: String,
    /// Its directory: under the sweep's output directory, or as given to `swarm sweep merge`.
    pub dir: String,
    /// Its grid point, `KEY=VALUE` per `--grid` axis.
    pub point: Vec<String>,
    /// Its seed.
    pub seed: u64,
}

impl From<&Task> for RunRow {
    fn from(t: &Task) -> Self {
        RunRow { label: t.label.clone(), dir: t.dir.clone(), point: t.point.clone(), seed: t.scenario.seed }
    }
}

/// What became of one run.
#[derive(Debug, Clone, Copy)]
enum Fate<'a> {
    Done(&'a Summary),
    Failed,
    NotRun,
}

fn fate(r: &anyhow::Result<Summary>) -> Fate<'_> {
    match r {
        Ok(s) => Fate::Done(s),
        Err(e) if e.downcast_ref::<NotRun>().is_some() => Fate::NotRun,
        Err(_) => Fate::Failed,
    }
}

/// Statistics of one grid point over its seeds.
#[derive(Debug, Clone)]
pub struct GroupStats {
    /// Scenario name plus grid assignment.
    pub label: String,
    /// Its grid point, `KEY=VALUE` per axis.
    pub point: Vec<String>,
    /// Runs that finished.
    pub n: usize,
    /// Runs that failed (no summary).
    pub failed: usize,
    /// Runs an interrupted sweep never started.
    pub not_run: usize,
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

/// Groups the runs by label, in first-seen order.
pub fn group_stats(runs: &[RunRow], results: &[anyhow::Result<Summary>]) -> Vec<GroupStats> {
    let mut labels: Vec<&RunRow> = Vec::new();
    for r in runs {
        if !labels.iter().any(|l| l.label == r.label) {
            labels.push(r);
        }
    }
    labels
        .into_iter()
        .map(|first| {
            let fates: Vec<Fate> =
                runs.iter().zip(results).filter(|(r, _)| r.label == first.label).map(|(_, r)| fate(r)).collect();
            let rs: Vec<&Summary> =
                fates.iter().filter_map(|f| if let Fate::Done(s) = f { Some(*s) } else { None }).collect();
            GroupStats {
                label: first.label.clone(),
                point: first.point.clone(),
                n: rs.len(),
                failed: fates.iter().filter(|f| matches!(f, Fate::Failed)).count(),
                not_run: fates.iter().filter(|f| matches!(f, Fate::NotRun)).count(),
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

/// The grid's axes (`--grid` keys), in first-seen order.
fn axes(points: &[&[String]]) -> Vec<String> {
    let mut keys: Vec<String> = Vec::new();
    for a in points.iter().flat_map(|p| p.iter()) {
        let key = a.split_once('=').map_or(a.as_str(), |(k, _)| k);
        if !keys.iter().any(|k| k == key) {
            keys.push(key.to_string());
        }
    }
    keys
}

/// The value of `axis` at `point` as a table cell: a number or boolean as written, a string
/// without its quotes, an array or table in TOML; empty where the point has no such axis.
fn axis_value(point: &[String], axis: &str) -> String {
    let Some(raw) = point.iter().find_map(|a| a.strip_prefix(axis)?.strip_prefix('=')) else {
        return String::new();
    };
    match crate::set_value(raw) {
        toml::Value::String(s) => s,
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) => f.to_string(),
        toml::Value::Boolean(b) => b.to_string(),
        other => other.to_string(),
    }
}

/// The axes' column names: each key, or `grid.KEY` where the key is also a column in `taken`.
fn axis_columns(axes: &[String], taken: &[String]) -> Vec<String> {
    axes.iter().map(|k| if taken.contains(k) { format!("grid.{k}") } else { k.clone() }).collect()
}

/// One table cell: mean ± 95% CI, or what is missing.
fn cell(mean: f64, ci: f64) -> String {
    match (mean.is_nan(), ci.is_nan()) {
        (true, _) => "no data".to_string(),
        (false, true) => format!("{mean:.2} (n = 1, no interval)"),
        (false, false) => format!("{mean:.2} ± {ci:.2}"),
    }
}

/// The per-grid-point table in Markdown (mean ± 95% CI; failed and not-run runs counted, not averaged).
pub fn summary_table(groups: &[GroupStats]) -> String {
    let mut md = String::from(
        "| scenario | n | failed | not run | margin violated | reached goal | path length (m) | time to goal (s) | min distance (m) | estimation RMSE (m) | NEES | MPC median (us) |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for g in groups {
        let _ = write!(
            md,
            "| {} | {} | {} | {} | {}/{} | {}/{} |",
            g.label, g.n, g.failed, g.not_run, g.violated, g.n, g.reached, g.n
        );
        for (m, ci) in &g.metrics {
            let _ = write!(md, " {} |", cell(*m, *ci));
        }
        md.push('\n');
    }
    md
}

/// The same statistics as CSV: the label, one typed column per grid axis, counts, rates as
/// fractions (with the violation rate's Wilson 95 % interval), then mean and CI columns.
pub fn summary_csv(groups: &[GroupStats]) -> String {
    let mut fixed: Vec<String> = ["scenario", "n", "failed", "not_run", "margin_violation_rate"]
        .into_iter()
        .chain(["margin_violation_lo", "margin_violation_hi", "goal_rate"])
        .map(String::from)
        .collect();
    fixed.extend(METRICS.iter().flat_map(|(name, _)| [format!("{name}_mean"), format!("{name}_ci95")]));
    let axes = axes(&groups.iter().map(|g| g.point.as_slice()).collect::<Vec<_>>());
    let mut header = vec![fixed[0].clone()];
    header.extend(axis_columns(&axes, &fixed));
    header.extend(fixed[1..].iter().cloned());
    let mut csv = header.iter().map(|h| csv_field(h)).collect::<Vec<_>>().join(",") + "\n";
    for g in groups {
        let n = g.n.max(1) as f64;
        let _ = write!(csv, "{}", csv_field(&g.label));
        for a in &axes {
            let _ = write!(csv, ",{}", csv_field(&axis_value(&g.point, a)));
        }
        let (_, lo, hi) = swarm_common::stats::wilson(g.violated, g.n).unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let _ = write!(
            csv,
            ",{},{},{},{},{lo},{hi},{}",
            g.n,
            g.failed,
            g.not_run,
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

/// Writes a sweep's tables into `out`: `summary.md` (returned too), `summary.csv`,
/// `runs.csv` and `summary.html`, from its runs and their results, in the sweep's order.
/// A run's directory is relative to `out`, or absolute.
pub fn write_tables(out: &Path, runs: &[RunRow], results: &[anyhow::Result<Summary>]) -> anyhow::Result<String> {
    let groups = group_stats(runs, results);
    let md = summary_table(&groups);
    let write = |name: &str, text: &str| {
        std::fs::write(out.join(name), text).with_context(|| format!("writing {}/{name}", out.display()))
    };
    write("summary.md", &md)?;
    write("summary.csv", &summary_csv(&groups))?;
    write("runs.csv", &runs_csv(runs, results))?;
    write("summary.html", &summary_html(runs, results, &groups, out)?)?;
    Ok(md)
}

/// One row per run: its label, directory, outcome (`ok`, `failed: ...`, or `not run: ...`),
/// one typed column per grid axis, and every summary field (nested fields joined with '_';
/// per-link lists left to each summary.json).
pub fn runs_csv(runs: &[RunRow], results: &[anyhow::Result<Summary>]) -> String {
    let flat: Vec<Option<Vec<(String, String)>>> = results
        .iter()
        .map(|r| r.as_ref().ok().and_then(|s| serde_json::to_value(s).ok()).map(|v| flatten("", &v)))
        .collect();
    let columns: Vec<String> =
        flat.iter().flatten().next().map(|f| f.iter().map(|(k, _)| k.clone()).collect()).unwrap_or_default();
    let axes = axes(&runs.iter().map(|r| r.point.as_slice()).collect::<Vec<_>>());
    let mut taken: Vec<String> = ["label", "dir", "outcome"].map(String::from).to_vec();
    taken.extend(columns.iter().cloned());
    let mut header = vec!["label".to_string(), "dir".into(), "outcome".into()];
    header.extend(axis_columns(&axes, &taken));
    header.extend(columns.iter().cloned());
    let mut csv = header.iter().map(|h| csv_field(h)).collect::<Vec<_>>().join(",") + "\n";
    for ((run, r), f) in runs.iter().zip(results).zip(&flat) {
        let outcome = match r {
            Ok(_) => "ok".to_string(),
            Err(e) if e.is::<NotRun>() => e.to_string(),
            Err(e) => csv_field(&format!("failed: {e:#}")),
        };
        let _ = write!(csv, "{},{},{outcome}", csv_field(&run.label), csv_field(&run.dir));
        for a in &axes {
            let _ = write!(csv, ",{}", csv_field(&axis_value(&run.point, a)));
        }
        let values: Vec<(String, String)> = f.clone().unwrap_or_default();
        for c in &columns {
            let v = values.iter().find(|(k, _)| k == c).map_or(String::new(), |(_, v)| csv_field(v));
            let _ = write!(csv, ",{v}");
        }
        csv.push('\n');
    }
    csv
}

/// One line's runs along an axis: (axis value, the summaries of its runs there).
type AxisRuns<'a> = Vec<(String, Vec<&'a Summary>)>;

/// Escapes text for HTML.
fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// A quantity of `summary.html`'s figures: the margin-violation rate, or a [`METRICS`] entry.
#[derive(Clone, Copy)]
enum Quantity {
    Rate,
    Mean(Metric),
}

impl Quantity {
    /// Every figure's quantity, with its title: the rate first, then [`METRICS`] in order.
    fn all() -> impl Iterator<Item = (&'static str, Quantity)> {
        std::iter::once(("margin-violation rate (95 % Wilson)", Quantity::Rate))
            .chain(METRICS.iter().map(|&(name, f)| (name, Quantity::Mean(f))))
    }

    /// Its estimate over `runs` with a 95 % interval `(value, low, high)`; None without data.
    fn estimate(self, runs: &[&Summary]) -> Option<(f64, f64, f64)> {
        match self {
            Quantity::Rate => {
                swarm_common::stats::wilson(runs.iter().filter(|s| s.margin_violated).count(), runs.len())
            }
            Quantity::Mean(f) => {
                let xs: Vec<f64> = runs.iter().filter_map(|s| f(s)).collect();
                let (m, ci) = mean_ci(&xs);
                (!xs.is_empty()).then_some((m, m - ci, m + ci))
            }
        }
    }
}

/// `summary.html`: the summary table, each row linking to its runs' replay pages (those that
/// have one), and one figure per quantity and grid axis: its estimate with its 95 % interval
/// against the axis, one line per scenario and combination of the other axes. Self-contained:
/// no script, no network.
pub fn summary_html(
    runs: &[RunRow],
    results: &[anyhow::Result<Summary>],
    groups: &[GroupStats],
    out: &Path,
) -> anyhow::Result<String> {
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
        runs.len(),
        groups.len()
    );
    html.push_str("<div style=\"overflow-x: auto\">\n<table>\n<tr><th>scenario</th><th>n</th><th>failed</th><th>not run</th><th>margin violated</th><th>reached goal</th>");
    for (name, _) in METRICS {
        let _ = write!(html, "<th>{}</th>", html_escape(name));
    }
    html.push_str("<th>runs</th></tr>\n");
    for g in groups {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}/{}</td><td>{}/{}</td>",
            html_escape(&g.label),
            g.n,
            g.failed,
            g.not_run,
            g.violated,
            g.n,
            g.reached,
            g.n
        );
        for (m, ci) in &g.metrics {
            let _ = write!(html, "<td>{}</td>", html_escape(&cell(*m, *ci)));
        }
        html.push_str("<td class=\"runs\">");
        for r in runs.iter().filter(|r| r.label == g.label) {
            let dir = out.join(&r.dir);
            if dir.join("replay.html").is_file() {
                let _ = write!(html, "<a href=\"{}/replay.html\">seed {}</a>", html_escape(&r.dir), r.seed);
            }
        }
        html.push_str("</td></tr>\n");
    }
    html.push_str("</table>\n</div>\n");
    let axes = axes(&runs.iter().map(|r| r.point.as_slice()).collect::<Vec<_>>());
    for axis in &axes {
        let _ = writeln!(html, "<h2>Against {}</h2>\n<div class=\"figures\">", html_escape(axis));
        // Lines: the scenario and the other axes' values; points: this axis' values.
        let mut lines: Vec<(String, AxisRuns)> = Vec::new();
        for (run, r) in runs.iter().zip(results) {
            let Ok(summary) = r else { continue };
            let value = run.point.iter().find_map(|a| a.strip_prefix(&format!("{axis}="))).unwrap_or("");
            let others: Vec<&str> =
                run.point.iter().filter(|a| !a.starts_with(&format!("{axis}="))).map(String::as_str).collect();
            let line = std::iter::once(summary.scenario.as_str()).chain(others).collect::<Vec<_>>().join(" ");
            let l = match lines.iter_mut().find(|(n, _)| *n == line) {
                Some(l) => l,
                None => {
                    lines.push((line, Vec::new()));
                    lines.last_mut().expect("just pushed")
                }
            };
            match l.1.iter_mut().find(|(x, _)| x == value) {
                Some((_, vs)) => vs.push(summary),
                None => l.1.push((value.to_string(), vec![summary])),
            }
        }
        for (title, quantity) in Quantity::all() {
            let series: Vec<crate::views::plot::IntervalSeries> = lines
                .iter()
                .map(|(label, pts)| {
                    let pts = pts.iter().filter_map(|(x, rs)| Some((x.clone(), quantity.estimate(rs)?))).collect();
                    (label.clone(), pts)
                })
                .collect();
            html.push_str(&crate::views::plot::interval_svg(title, axis, &series)?);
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
    if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() }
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
    fn axis_columns_hold_typed_values_and_never_shadow_a_summary_field() {
        let point = ["mpc.alpha=1.5", "planner.coordination=joint", "comm.burst=true", "main.goal=[0,0]", "x=\"a,b\""]
            .map(String::from);
        let values: Vec<String> = ["mpc.alpha", "planner.coordination", "comm.burst", "main.goal", "x", "seed"]
            .iter()
            .map(|a| axis_value(&point, a))
            .collect();
        assert_eq!(values, ["1.5", "joint", "true", "[0, 0]", "a,b", ""]);
        let axes = axes(&[&point[..2], &["dt=0.05".to_string()]]);
        assert_eq!(axes, ["mpc.alpha", "planner.coordination", "dt"]);
        assert_eq!(axis_columns(&axes, &["dt".to_string()]), ["mpc.alpha", "planner.coordination", "grid.dt"]);
    }

    #[test]
    fn confidence_interval_of_constant_is_zero() {
        assert_eq!(mean_ci(&[2.0, 2.0, 2.0]), (2.0, 0.0));
        let (m, ci) = mean_ci(&[1.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (ci - 1.96).abs() < 1e-12);
    }
}
