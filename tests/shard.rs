//! Sweeps split into shards (`swarm sweep --shard I/N`), each its own
//! process, and merged (`swarm sweep merge`).

mod support;

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};
use support::swarm;

const SWEEP: [&str; 7] =
    ["sweep", "configs/case4.toml", "configs/case3.toml", "--seeds", "0..3", "--grid", "comm.drop_probability=0,0.5"];

fn root(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn run_shard(out: &Path, shard: &str) {
    let st = swarm()
        .args(SWEEP)
        .args(["--jobs", "1", "--shard", shard, "--out"])
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "shard {shard} failed");
}

/// summary.csv without the MPC timing columns (CPU time: the one thing that differs between runs).
fn without_timing(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len()).filter(|&i| !header[i].starts_with("mpc_solve_us")).collect();
    assert!(keep.len() < header.len() && keep.len() > 10, "{header:?}");
    text.lines()
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| f[i]).collect::<Vec<_>>().join(",")
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn merge(shards: &[PathBuf], out: &Path) -> std::process::Output {
    swarm().args(["sweep", "merge"]).args(shards).arg("--out").arg(out).output().unwrap()
}

#[test]
fn three_shards_merged_give_the_unsharded_sweep() {
    let d = root("shards-merge");
    let shards: Vec<PathBuf> = (0..3).map(|i| d.join(format!("shard{i}"))).collect();
    // Three processes at once, as a job array would start them.
    let children: Vec<_> = (0..3)
        .map(|i| {
            swarm()
                .args(SWEEP)
                .args(["--jobs", "1", "--shard", &format!("{i}/3"), "--out"])
                .arg(&shards[i])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect();
    for mut c in children {
        assert!(c.wait().unwrap().success());
    }
    let whole = d.join("whole");
    let st = swarm().args(SWEEP).arg("--out").arg(&whole).stdout(Stdio::null()).stderr(Stdio::null()).status().unwrap();
    assert!(st.success());
    let merged = d.join("merged");
    let m = merge(&shards, &merged);
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
    assert_eq!(without_timing(&merged.join("summary.csv")), without_timing(&whole.join("summary.csv")));
    let runs = std::fs::read_to_string(merged.join("runs.csv")).unwrap();
    assert_eq!(runs.lines().count(), 1 + 12);
    // The merge writes the sweep's page too, linking every run's replay page where it lies.
    let html = std::fs::read_to_string(merged.join("summary.html")).unwrap();
    assert_eq!(html.matches("/replay.html\">seed ").count(), 12, "replay links in the merged summary.html");
    assert!(html.contains("<h2>Against comm.drop_probability</h2>") && html.contains("margin-violation rate"));
    assert!(
        String::from_utf8_lossy(&m.stdout).contains("12 runs merged into"),
        "{}",
        String::from_utf8_lossy(&m.stdout)
    );

    // A missing shard is named, exit 2.
    let m = merge(&shards[..2], &d.join("partial"));
    assert_eq!(m.status.code(), Some(2));
    let err = String::from_utf8_lossy(&m.stderr);
    assert!(err.contains("shard 2/3 is missing"), "{err}");
    // So is a shard given twice.
    let m = merge(&[shards[0].clone(), shards[1].clone(), shards[2].clone(), shards[1].clone()], &d.join("dup"));
    assert_eq!(m.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&m.stderr).contains("shard 1/3 is given 2 times"));
    // And a shard of another sweep.
    let other = d.join("other");
    let st = swarm()
        .args(["sweep", "configs/case4.toml", "--seeds", "0..3", "--shard", "0/3", "--out"])
        .arg(&other)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let m = merge(&[other, shards[1].clone(), shards[2].clone()], &d.join("mixed"));
    assert_eq!(m.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&m.stderr).contains("ran another sweep"), "{}", String::from_utf8_lossy(&m.stderr));
}

#[test]
fn a_shard_killed_mid_way_and_restarted_finishes_its_runs() {
    let d = root("shards-kill");
    let shard = d.join("shard0");
    // One shard of two holds 6 runs; kill it once the first is done.
    let mut child = swarm()
        .args(SWEEP)
        .args(["--jobs", "1", "--shard", "0/2", "--out"])
        .arg(&shard)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let done = |dir: &Path| {
        std::fs::read_dir(dir)
            .map(|rd| rd.flatten().filter(|e| e.path().join("summary.json").is_file()).count())
            .unwrap_or(0)
    };
    while done(&shard) == 0 {
        assert!(Instant::now() < deadline, "no run finished within 60 s");
        assert!(child.try_wait().unwrap().is_none(), "the shard finished before it could be killed");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = done(&shard);
    assert!(before < 6, "all runs were done before the kill");
    run_shard(&shard, "0/2");
    assert_eq!(done(&shard), 6);
    let other = d.join("shard1");
    run_shard(&other, "1/2");
    let m = merge(&[shard, other], &d.join("merged"));
    assert!(m.status.success(), "{}", String::from_utf8_lossy(&m.stderr));
}

#[test]
fn a_bad_shard_is_refused() {
    for (shard, want) in [("3/3", "expected I/N"), ("x", "expected I/N")] {
        let out = swarm().args(SWEEP).args(["--shard", shard, "--out", "/tmp/never"]).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "--shard {shard}");
        assert!(String::from_utf8_lossy(&out.stderr).contains(want), "{}", String::from_utf8_lossy(&out.stderr));
    }
    // A Kubernetes index without the count.
    let out = swarm().args(SWEEP).args(["--out", "/tmp/never"]).env("JOB_COMPLETION_INDEX", "1").output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("SWARM_SHARD_COUNT"));
}

#[test]
fn merge_refuses_a_run_whose_summary_is_another_runs() {
    let d = root("merge-swap");
    let sweep = |shard: &str, out: &Path| {
        let st = swarm()
            .args(["sweep", "configs/case4.toml", "--seeds", "0..2", "--jobs", "1", "--shard", shard, "--out"])
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success());
    };
    sweep("0/2", &d.join("s0"));
    sweep("1/2", &d.join("s1"));
    // Seed 1's summary copied over seed 0's.
    std::fs::copy(d.join("s1/case4-seed1/summary.json"), d.join("s0/case4-seed0/summary.json")).unwrap();
    let out = swarm()
        .args(["sweep", "merge"])
        .arg(d.join("s0"))
        .arg(d.join("s1"))
        .arg("--out")
        .arg(d.join("m"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is of case4 seed 1, not case4 seed 0"));
}
