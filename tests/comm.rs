//! Communication imperfections end to end, in one process.

use swarm::sim::run_in_process;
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
