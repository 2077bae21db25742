//! One process, many threads, the same bytes every time: runs whose threads
//! race (a robot lost while its peers read its last plan) repeated in this
//! process and compared byte for byte.

use swarm::runners::sim::run_in_process;

/// Case 4 with joint planning, late links and observer 2 failing at `fail_at`,
/// kept by `on_observer_failure = "continue"`: its peers read its last plan
/// while the world drops it.
fn joint_with_a_lost_observer(fail_at: u64) -> swarm_common::config::Scenario {
    let sets = [
        "planner.coordination=\"joint\"".to_string(),
        "comm.delay_steps=2".into(),
        "runtime.on_observer_failure=\"continue\"".into(),
        format!("runtime.inject_failures=[{{robot=2,step={fail_at}}}]"),
        "max_steps=16".into(),
        "filter.particles=300".into(),
    ];
    swarm::load_scenario_with(Some(std::path::Path::new("configs/case4.toml")), &sets).unwrap()
}

#[test]
fn a_lost_observers_last_plan_reaches_its_peers_the_same_way_in_every_one_of_50_runs() {
    // The loss early, so most of the run depends on what the peers planned with.
    let s = joint_with_a_lost_observer(3);
    let first = run_in_process(&s).unwrap();
    assert_eq!(first.summary.lost_robots.len(), 1, "{:?}", first.summary.lost_robots);
    for i in 1..50 {
        let again = run_in_process(&s).unwrap();
        assert!(again.trajectory == first.trajectory, "run {i}: trajectory.csv differs from run 0's");
        assert_eq!(again.summary.comm, first.summary.comm, "run {i}: link counters differ from run 0's");
    }
}
