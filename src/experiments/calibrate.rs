//! `swarm calibrate`: does the chance-constrained MPC deliver the collision
//! risk it is asked for? Runs each scenario with `mpc.tightening = "chance"`
//! at each requested risk, and with the paper's sigma tightening at each
//! alpha, over the same seeds; reports the measured margin-violation rate
//! with its Wilson interval and the mean path, and for each risk the alpha
//! whose measured rate is the same, with that alpha's path.

use crate::experiments::sweep::{Task, mean_ci};
use std::fmt::Write as _;
use swarm_common::stats::wilson;
use swarm_world::record::Summary;

/// The tasks: every file x (chance at each risk, then sigma at each alpha) x seed.
pub fn tasks(
    files: &[std::path::PathBuf],
    risks: &[f64],
    alphas: &[f64],
    seeds: &[u64],
) -> Result<Vec<Task>, crate::ScenarioError> {
    let list = |v: &[f64]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(",");
    let chance = ["mpc.tightening=chance".to_string(), format!("mpc.risk={}", list(risks))];
    let sigma = ["mpc.tightening=sigma".to_string(), format!("mpc.alpha={}", list(alphas))];
    let mut out = crate::experiments::sweep::tasks(files, &chance, seeds)?.0;
    out.extend(crate::experiments::sweep::tasks(files, &sigma, seeds)?.0);
    // Thousands of runs read by their summaries: no replay page for each.
    for t in &mut out {
        t.scenario.output.replay = false;
    }
    Ok(out)
}

/// One grid point's outcome over its seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Scenario name.
    pub scenario: String,
    /// The requested risk (chance) or `None` (sigma).
    pub risk: Option<f64>,
    /// alpha (sigma) or `None` (chance).
    pub alpha: Option<f64>,
    /// Runs that finished.
    pub n: usize,
    /// Runs that came within D of the obstacle.
    pub violated: usize,
    /// Mean path length and its 95 % half-width, m.
    pub path: (f64, f64),
}

impl Point {
    /// Measured violation rate with its Wilson 95 % interval.
    pub fn rate(&self) -> (f64, f64, f64) {
        wilson(self.violated, self.n).unwrap_or((f64::NAN, f64::NAN, f64::NAN))
    }
}

/// Groups the runs (task, summary or `None` if it failed) by grid point, in task order.
pub fn points(tasks: &[Task], results: &[Option<Summary>]) -> Vec<Point> {
    let mut out: Vec<(Point, Vec<f64>)> = Vec::new();
    for (t, r) in tasks.iter().zip(results) {
        let s = &t.scenario;
        let chance = s.mpc.tightening == swarm_common::config::Tightening::Chance;
        let (risk, alpha) = if chance { (Some(s.mpc.risk), None) } else { (None, Some(s.mpc.alpha)) };
        let i = match out.iter().position(|(p, _)| p.scenario == s.name && p.risk == risk && p.alpha == alpha) {
            Some(i) => i,
            None => {
                let p = Point { scenario: s.name.clone(), risk, alpha, n: 0, violated: 0, path: (0.0, 0.0) };
                out.push((p, Vec::new()));
                out.len() - 1
            }
        };
        if let Some(sum) = r {
            let (p, paths) = &mut out[i];
            p.n += 1;
            p.violated += usize::from(sum.margin_violated);
            paths.push(sum.path_length_m);
        }
    }
    out.into_iter().map(|(p, paths)| Point { path: mean_ci(&paths), ..p }).collect()
}

/// The alpha at which the sigma tightening's measured rate equals `rate`,
/// linear between the sweep's alphas, and the mean path there; `None` when
/// the rate is outside the sweep's range.
pub fn matching_alpha(sigma: &[&Point], rate: f64) -> Option<(f64, f64)> {
    let mut pts: Vec<(f64, f64, f64)> =
        sigma.iter().filter_map(|p| Some((p.alpha?, p.rate().0, p.path.0))).filter(|p| p.1.is_finite()).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    for w in pts.windows(2) {
        let ((a0, r0, l0), (a1, r1, l1)) = (w[0], w[1]);
        let (lo, hi) = (r0.min(r1), r0.max(r1));
        if rate >= lo && rate <= hi {
            let f = if r1 == r0 { 0.0 } else { (rate - r0) / (r1 - r0) };
            return Some((a0 + f * (a1 - a0), l0 + f * (l1 - l0)));
        }
    }
    None
}

/// The reliability figure's series: per scenario, in order of first appearance, each requested
/// risk with the measured margin-violation rate and its 95 % Wilson interval.
pub fn reliability_series(points: &[Point]) -> Vec<crate::views::plot::ReliabilitySeries<'_>> {
    let mut names: Vec<&str> = Vec::new();
    for p in points {
        if !names.contains(&p.scenario.as_str()) {
            names.push(&p.scenario);
        }
    }
    names
        .iter()
        .map(|&name| {
            let pts = points
                .iter()
                .filter(|p| p.scenario == name)
                .filter_map(|p| {
                    let (rate, lo, hi) = p.rate();
                    Some((p.risk?, rate, lo, hi))
                })
                .collect();
            (name, pts)
        })
        .collect()
}

/// The calibration table (Markdown): per scenario and requested risk, the
/// measured rate with its interval, whether the interval reaches the request, the
/// path, and the sigma tightening's alpha of equal rate with its path.
pub fn table(points: &[Point]) -> String {
    let mut md = String::from(
        "| scenario | requested risk (per horizon) | n | violated | measured rate per episode (95 % Wilson) | interval reaches the request | path (m) | alpha of equal rate | its path (m) |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for p in points.iter().filter(|p| p.risk.is_some()) {
        let (rate, lo, hi) = p.rate();
        let risk = p.risk.unwrap_or(f64::NAN);
        let sigma: Vec<&Point> = points.iter().filter(|q| q.scenario == p.scenario && q.alpha.is_some()).collect();
        let (alpha, path) = match matching_alpha(&sigma, rate) {
            Some((a, l)) => (format!("{a:.2}"), format!("{l:.2}")),
            None => ("outside the sweep".into(), String::new()),
        };
        let _ = writeln!(
            md,
            "| {} | {risk} | {} | {} | {rate:.3} ({lo:.3}-{hi:.3}) | {} | {:.2} ± {:.2} | {alpha} | {path} |",
            p.scenario,
            p.n,
            p.violated,
            if lo <= risk { "yes" } else { "no" },
            p.path.0,
            p.path.1
        );
    }
    md.push_str(
        "\n| scenario | alpha (sigma) | n | violated | measured rate (95 % Wilson) | path (m) |\n|---|---|---|---|---|---|\n",
    );
    for p in points.iter().filter(|p| p.alpha.is_some()) {
        let (rate, lo, hi) = p.rate();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {rate:.3} ({lo:.3}-{hi:.3}) | {:.2} ± {:.2} |",
            p.scenario,
            p.alpha.unwrap_or(f64::NAN),
            p.n,
            p.violated,
            p.path.0,
            p.path.1
        );
    }
    md
}

/// `calibration.csv`: one row per grid point.
pub fn csv(points: &[Point]) -> String {
    let mut out =
        String::from("scenario,tightening,risk,alpha,n,violated,rate,rate_low,rate_high,path_mean_m,path_ci95_m\n");
    for p in points {
        let (rate, lo, hi) = p.rate();
        let opt = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{rate},{lo},{hi},{},{}",
            p.scenario,
            if p.risk.is_some() { "chance" } else { "sigma" },
            opt(p.risk),
            opt(p.alpha),
            p.n,
            p.violated,
            p.path.0,
            p.path.1
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(alpha: f64, violated: usize, path: f64) -> Point {
        Point { scenario: "s".into(), risk: None, alpha: Some(alpha), n: 100, violated, path: (path, 0.1) }
    }

    #[test]
    fn the_matching_alpha_interpolates_between_the_sweeps_points() {
        let sigma = [point(0.0, 40, 150.0), point(1.0, 20, 152.0), point(2.0, 5, 155.0)];
        let refs: Vec<&Point> = sigma.iter().collect();
        let (a, l) = matching_alpha(&refs, 0.10).unwrap();
        assert!((a - (1.0 + 10.0 / 15.0)).abs() < 1e-12 && (l - (152.0 + 2.0)).abs() < 1e-9, "{a} {l}");
        assert!((matching_alpha(&refs, 0.30).unwrap().0 - 0.5).abs() < 1e-12);
        assert_eq!(matching_alpha(&refs, 0.01), None, "below the sweep's lowest rate");
    }
}
