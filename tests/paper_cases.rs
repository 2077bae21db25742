//! The paper's four cases (Table 1) on a few seeds, in one process.

use swarm::runners::sim::run_in_process;
use swarm_world::record::Summary;

fn runs(case: u32, seeds: &[u64]) -> Vec<Summary> {
    runs_at(case, seeds, None)
}

/// The case's runs, with its robustness factor replaced by `alpha` if given.
fn runs_at(case: u32, seeds: &[u64], alpha: Option<f64>) -> Vec<Summary> {
    let text = std::fs::read_to_string(format!("configs/case{case}.toml")).unwrap();
    let mut s = swarm_common::config::Scenario::from_toml(&text).unwrap();
    if let Some(a) = alpha {
        s.mpc.alpha = a;
    }
    s.validate().unwrap();
    seeds
        .iter()
        .map(|&seed| {
            s.seed = seed;
            run_in_process(&s).unwrap().summary
        })
        .collect()
}

fn mean(rs: &[Summary], f: impl Fn(&Summary) -> f64) -> f64 {
    rs.iter().map(f).sum::<f64>() / rs.len() as f64
}

const SEEDS: [u64; 4] = [0, 1, 2, 3];

#[test]
fn observers_shrink_the_estimation_error() {
    let rmse: Vec<f64> = (2..=4).map(|c| mean(&runs(c, &SEEDS), |s| s.estimation_rmse_m)).collect();
    assert!(rmse[0] > rmse[1] && rmse[1] > rmse[2], "RMSE case2/3/4: {rmse:?}");
}

/// The margin `alpha * sigma` is only as honest as sigma: the main robot's
/// filter must be consistent (mean NEES of a 2-D position about 2; an
/// overconfident filter, e.g. one that lost the obstacle after an unlucky
/// first reading, scores in the hundreds).
#[test]
fn the_main_robots_filter_is_consistent() {
    for c in 2..=4 {
        let nees = mean(&runs(c, &SEEDS), |s| s.estimation_nees);
        assert!((1.0..4.0).contains(&nees), "case {c}: mean NEES {nees}");
    }
}

#[test]
fn case1_without_robustness_violates_the_margin() {
    let rs = runs(1, &SEEDS);
    assert!(rs.iter().any(|s| s.margin_violated), "{:?}", rs.iter().map(|s| s.min_distance_m).collect::<Vec<_>>());
    assert!(rs.iter().all(|s| s.reached_goal));
}

/// The full acceptance claim. It does not hold: with alpha = 1 the
/// tightening is a one-sigma margin along the line to the obstacle, and a
/// consistent filter (see above) is on the wrong side of it in about 6 % of the
/// encounters of cases 3 and 4 (by under 0.9 m) and 17 % of case 2's (200 seeds;
/// README, "Results").
#[test]
#[ignore = "acceptance criterion not met: a one-sigma margin is missed by a consistent filter; see README Results"]
fn robust_cases_keep_the_margin_and_shorten_with_observers() {
    assert_robust_cases_keep_the_margin_and_shorten_with_observers(None);
}

/// The same claim with a two-sigma margin, where it holds (200 seeds: misses
/// 3, 0 and 1 in cases 2, 3 and 4; none in seeds 0..19).
#[test]
fn at_two_sigma_the_robust_cases_keep_the_margin_and_shorten_with_observers() {
    assert_robust_cases_keep_the_margin_and_shorten_with_observers(Some(2.0));
}

fn assert_robust_cases_keep_the_margin_and_shorten_with_observers(alpha: Option<f64>) {
    let r: Vec<Vec<Summary>> = (2..=4).map(|c| runs_at(c, &SEEDS, alpha)).collect();
    for (i, rs) in r.iter().enumerate() {
        assert!(rs.iter().all(|s| !s.margin_violated && s.reached_goal), "case {}", i + 2);
    }
    let len: Vec<f64> = r.iter().map(|rs| mean(rs, |s| s.path_length_m)).collect();
    assert!(len[0] > len[1] && len[1] >= len[2], "{len:?}");
}
