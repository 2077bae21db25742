//! Communication imperfections end to end, in one process.

use swarm::runners::sim::run_in_process;
use swarm_common::config::Scenario;

fn scenario(case: u32, sets: &[&str], seed: u64) -> Scenario {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let mut s =
        swarm::load_scenario_with(Some(std::path::Path::new(&format!("configs/case{case}.toml"))), &sets).unwrap();
    s.seed = seed;
    s
}

fn rows<'a>(csv: &'a str, entity: &str) -> Vec<&'a str> {
    csv.lines().filter(|l| l.split(',').nth(2) == Some(entity)).collect()
}

#[test]
fn late_measurements_fused_at_their_time_beat_treating_them_as_current() {
    let seeds = [0, 1, 2, 3];
    let rmse = |mode: &str| -> f64 {
        seeds
            .iter()
            .map(|&seed| {
                let s = scenario(4, &["comm.delay_steps=5", &format!("comm.late_fusion=\"{mode}\"")], seed);
                run_in_process(&s).unwrap().summary.estimation_rmse_m
            })
            .sum::<f64>()
            / seeds.len() as f64
    };
    let (at_time, as_current) = (rmse("at_measurement_time"), rmse("as_current"));
    assert!(at_time < as_current, "RMSE fused at measurement time {at_time} vs as current {as_current}");
}

#[test]
fn faults_never_shift_sensor_noise_or_filter_randomness() {
    let faults = ["comm.drop_probability=0.5", "comm.jitter=\"geometric\"", "comm.jitter_steps=2.0", "comm.burst=true"];
    // Case 2 has no links: enabling faults must change nothing at all.
    let a = run_in_process(&scenario(2, &[], 3)).unwrap();
    let b = run_in_process(&scenario(2, &faults, 3)).unwrap();
    assert_eq!(a.trajectory, b.trajectory);
    // Case 4: the obstacle's motion and the step-0 measurements are untouched; the estimates differ.
    let a = run_in_process(&scenario(4, &[], 3)).unwrap();
    let b = run_in_process(&scenario(4, &faults, 3)).unwrap();
    let (oa, ob) = (rows(&a.trajectory, "obstacle"), rows(&b.trajectory, "obstacle"));
    let n = oa.len().min(ob.len());
    assert_eq!(oa[..n], ob[..n]);
    assert_ne!(a.trajectory, b.trajectory, "faults had no effect");
    let c = &b.summary.comm.total;
    assert!(c.dropped > 0 && c.delayed > 0 && c.sent == c.delivered + c.dropped + c.too_late + c.in_flight, "{c:?}");
}

#[test]
fn same_seed_same_fault_pattern() {
    let faults = ["comm.drop_probability=0.3", "comm.jitter=\"uniform\"", "comm.jitter_steps=3.0"];
    let a = run_in_process(&scenario(4, &faults, 8)).unwrap();
    let b = run_in_process(&scenario(4, &faults, 8)).unwrap();
    assert_eq!(a.trajectory, b.trajectory);
    assert_eq!(a.summary.comm, b.summary.comm);
    assert_eq!(a.summary.comm.links.len(), 6, "3 robots: 6 directed links");
    let per_link: u64 = a.summary.comm.links.iter().map(|l| l.dropped).sum();
    assert_eq!(per_link, a.summary.comm.total.dropped);
}

#[test]
fn duplicated_messages_are_fused_once_so_the_run_is_unchanged() {
    // Duplicates draw from their own streams and the receiver drops the
    // second copy: the trajectory must be the one without duplicates.
    let base = ["comm.drop_probability=0.2", "comm.jitter=\"uniform\"", "comm.jitter_steps=2.0"];
    let a = run_in_process(&scenario(4, &base, 1)).unwrap();
    let dup = [base.as_slice(), &["comm.duplicate_probability=0.7"]].concat();
    let b = run_in_process(&scenario(4, &dup, 1)).unwrap();
    assert!(a.trajectory == b.trajectory, "duplicates changed the run");
    assert!(b.summary.comm.total.delivered == a.summary.comm.total.delivered);
}

fn comm_scenario(name: &str, sets: &[&str], seed: u64) -> Scenario {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let path = format!("configs/comm/{name}.toml");
    let mut s = swarm::load_scenario_with(Some(std::path::Path::new(&path)), &sets).unwrap();
    s.seed = seed;
    s
}

#[test]
fn in_the_range_only_main_robot_scenario_loss_costs_estimate_and_path() {
    // The main robot measures only its distance to the obstacle: its peers' position readings
    // are what localise it, so losing them must show in the estimate and in the path.
    let seeds: Vec<u64> = (0..8).collect();
    let mean = |loss: f64| -> (f64, f64) {
        let runs: Vec<_> = seeds
            .iter()
            .map(|&seed| {
                let s = comm_scenario("range-main", &[&format!("comm.drop_probability={loss}")], seed);
                run_in_process(&s).unwrap().summary
            })
            .collect();
        let n = runs.len() as f64;
        (
            runs.iter().map(|s| s.estimation_rmse_m).sum::<f64>() / n,
            runs.iter().map(|s| s.path_length_m).sum::<f64>() / n,
        )
    };
    let (r0, p0) = mean(0.0);
    let (_, p5) = mean(0.5);
    let (r8, p8) = mean(0.8);
    assert!(r8 >= 2.0 * r0, "RMSE at loss 0.8 ({r8:.2} m) is not twice that at loss 0 ({r0:.2} m)");
    assert!(p0 < p5 && p5 < p8, "path does not grow with loss: {p0:.2} / {p5:.2} / {p8:.2} m at loss 0 / 0.5 / 0.8");
}

#[test]
fn plans_go_through_the_links_so_with_every_link_lost_joint_planning_is_independent_planning() {
    // With every message lost the observers get no plans either: joint planning has nothing to
    // account for and must plan exactly as independent planning does. Plans that bypassed the
    // links would still reach the observers and change their paths.
    let lost = "comm.drop_probability=1";
    let joint = run_in_process(&scenario(4, &[lost, "planner.coordination=\"joint\""], 5)).unwrap();
    let independent = run_in_process(&scenario(4, &[lost], 5)).unwrap();
    assert_eq!(joint.trajectory, independent.trajectory);
    // With links up, the plans arrive and joint planning differs.
    let joint = run_in_process(&scenario(4, &["planner.coordination=\"joint\""], 5)).unwrap();
    let independent = run_in_process(&scenario(4, &[], 5)).unwrap();
    assert_ne!(joint.trajectory, independent.trajectory);
}

#[test]
fn without_observers_the_range_only_main_robot_is_clearly_worse() {
    let seeds = [0, 1, 2, 3];
    let mean = |sets: &[&str]| -> (f64, f64) {
        let runs: Vec<_> = seeds
            .iter()
            .map(|&seed| run_in_process(&comm_scenario("range-main", sets, seed)).unwrap().summary)
            .collect();
        let n = runs.len() as f64;
        (
            runs.iter().map(|s| s.estimation_rmse_m).sum::<f64>() / n,
            runs.iter().map(|s| s.path_length_m).sum::<f64>() / n,
        )
    };
    let (alone_rmse, alone_path) = mean(&["observers=[]"]);
    let (swarm_rmse, swarm_path) = mean(&[]);
    assert!(alone_rmse > 5.0 * swarm_rmse, "RMSE alone {alone_rmse:.2} m vs with observers {swarm_rmse:.2} m");
    assert!(alone_path > swarm_path + 5.0, "path alone {alone_path:.1} m vs with observers {swarm_path:.1} m");
}
