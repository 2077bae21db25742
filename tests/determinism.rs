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

mod support;

/// Runs `swarm run CONFIG --seed SEED` (with `mode`, `--in-process` or none) with `env` added
/// to its environment, and returns every file it wrote but its provenance (which names the
/// process), with the summary without its timing fields.
fn run_with_env(
    config: &str,
    seed: &str,
    mode: &[&str],
    env: &[(&str, &str)],
    out: &std::path::Path,
) -> Vec<(std::path::PathBuf, Vec<u8>)> {
    let mut c = support::swarm();
    c.args(["run", config, "--seed", seed]).args(mode).args(["--set", "output.replay=false", "--out"]).arg(out);
    // Only what the caller asks for: a SWARM_VECTOR in the test's own environment would make the
    // wide run a baseline one.
    c.env_remove(swarm_common::simd::ENV).envs(env.iter().copied());
    let o = support::quiet(&mut c, std::time::Duration::from_secs(120)).unwrap();
    assert!(o.status.success(), "{config} seed {seed}: {}", support::tail(&o));
    let summary = support::strip_timing(support::summary(out)).to_string().into_bytes();
    let mut files = support::files(out, &["provenance.json", "summary.json"]);
    files.push(("summary.json".into(), summary));
    files
}

#[test]
fn a_cpu_without_fma_or_avx2_gives_the_same_bytes() {
    // glibc picks its exp, log, pow, sin, cos, atan2 ... by the CPU's features when the process
    // starts; these tunables hide FMA and AVX2 from it, as a CPU without them would. With the C
    // library's functions in the model, every one of these runs came out different (case1 and
    // case3 seed 1 at their first MPC plans); the model's own (`swarm_common::math`) are the
    // same arithmetic on every CPU. Such a CPU also runs the inner loops' baseline code
    // (`swarm_common::simd`), which the tunables do not hide from: SWARM_VECTOR does.
    let hide = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX";
    let old_cpu = [("GLIBC_TUNABLES", hide), (swarm_common::simd::ENV, "baseline")];
    for (config, seed) in
        [("configs/case1.toml", "1"), ("configs/case3.toml", "1"), ("configs/crowd/corridor.toml", "2")]
    {
        let dir = support::tmp("determinism-cpu", &format!("{}-{seed}", config.replace('/', "_")));
        let here = run_with_env(config, seed, &["--in-process"], &[], &dir.path().join("here"));
        let other = run_with_env(config, seed, &["--in-process"], &old_cpu, &dir.path().join("other"));
        assert_eq!(here.len(), other.len(), "{config} seed {seed}: the same files");
        for ((f, a), (_, b)) in here.iter().zip(&other) {
            assert!(a == b, "{config} seed {seed}: {} differs on a CPU without FMA and AVX2", f.display());
        }
    }
}

#[test]
fn the_wide_vector_loops_give_the_baseline_bytes() {
    // `swarm_common::simd::wide` runs the filter's, the tracker's and the MI kernel's loops in
    // AVX2 code where the CPU has it; `SWARM_VECTOR=baseline` keeps them in the baseline build's
    // code. Case 4 (observers' plans), clutter (the tracker) over processes, the corridor (map
    // and occlusion).
    let off = [(swarm_common::simd::ENV, "baseline")];
    for (config, seed, mode) in [
        ("configs/case4.toml", "1", &["--in-process"][..]),
        ("configs/crowd/clutter.toml", "0", &[][..]),
        ("configs/crowd/corridor.toml", "1", &["--in-process"][..]),
    ] {
        let dir = support::tmp("determinism-wide", &format!("{}-{seed}", config.replace('/', "_")));
        let wide = run_with_env(config, seed, mode, &[], &dir.path().join("wide"));
        let base = run_with_env(config, seed, mode, &off, &dir.path().join("baseline"));
        assert_eq!(wide.len(), base.len(), "{config} seed {seed}: the same files");
        for ((f, a), (_, b)) in wide.iter().zip(&base) {
            assert!(a == b, "{config} seed {seed}: {} differs between the wide and the baseline loops", f.display());
        }
    }
    println!("wide loops on this CPU: {}", swarm_common::simd::is_wide());
}
