//! `swarm sweep`: scenarios x seeds, several runs at a time, with a table of
//! margin-violation rate, goal rate and means with 95% confidence intervals.

use crate::sim::{Outcome, run_in_process};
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

/// Runs every scenario for every seed, `jobs` at a time, writing each run's
/// outputs under `out/<scenario>-seed<N>/`. Results come back in input order.
pub fn run_all(scenarios: &[Scenario], seeds: &[u64], jobs: usize, out: &Path) -> anyhow::Result<Vec<Summary>> {
    let tasks: Vec<Scenario> =
        scenarios.iter().flat_map(|s| seeds.iter().map(move |&seed| Scenario { seed, ..s.clone() })).collect();
    let next = Mutex::new(0usize);
    let results: Mutex<Vec<Option<anyhow::Result<Summary>>>> = Mutex::new((0..tasks.len()).map(|_| None).collect());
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
                    let Some(s) = tasks.get(i) else { break };
                    let r = run_in_process(s).and_then(|o: Outcome| {
                        crate::write_outputs(&out.join(format!("{}-seed{}", s.name, s.seed)), &o)?;
                        Ok(o.summary)
                    });
                    eprintln!("[{}/{}] {} seed {}", i + 1, tasks.len(), s.name, s.seed);
                    results.lock().expect("sweep results poisoned")[i] = Some(r);
                }
            });
        }
    });
    results
        .into_inner()
        .expect("sweep results poisoned")
        .into_iter()
        .zip(&tasks)
        .map(|(r, s)| r.expect("every task ran").with_context(|| format!("{} seed {}", s.name, s.seed)))
        .collect()
}

/// The per-scenario table in Markdown.
pub fn summary_table(summaries: &[Summary]) -> String {
    let mut names: Vec<&str> = Vec::new();
    for s in summaries {
        if !names.contains(&s.scenario.as_str()) {
            names.push(&s.scenario);
        }
    }
    let mut md = String::from(
        "| scenario | n | margin violated | reached goal | path length (m) | time to goal (s) | min distance (m) | estimation RMSE (m) | MPC median (us) |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for name in names {
        let rs: Vec<&Summary> = summaries.iter().filter(|s| s.scenario == name).collect();
        let f = |g: &dyn Fn(&Summary) -> Option<f64>| {
            let xs: Vec<f64> = rs.iter().filter_map(|s| g(s)).collect();
            let (m, ci) = mean_ci(&xs);
            format!("{m:.2} ± {ci:.2}")
        };
        let _ = writeln!(
            md,
            "| {name} | {} | {}/{} | {}/{} | {} | {} | {} | {} | {} |",
            rs.len(),
            rs.iter().filter(|s| s.margin_violated).count(),
            rs.len(),
            rs.iter().filter(|s| s.reached_goal).count(),
            rs.len(),
            f(&|s| Some(s.path_length_m)),
            f(&|s| s.time_to_goal_s),
            f(&|s| Some(s.min_distance_m)),
            f(&|s| Some(s.estimation_rmse_m)),
            f(&|s| Some(s.mpc_solve_us.median)),
        );
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confidence_interval_of_constant_is_zero() {
        assert_eq!(mean_ci(&[2.0, 2.0, 2.0]), (2.0, 0.0));
        let (m, ci) = mean_ci(&[1.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (ci - 1.96).abs() < 1e-12);
    }
}
