//! Unlabelled readings end to end: a run with missed detections, clutter and
//! lossy, late links records every reading its robots fused, and `swarm
//! track` reruns each robot's tracker on that file to the run's own tracks,
//! bit for bit. Bad input to `swarm track` is refused naming the value.

mod support;

use support::{run, summary, swarm, tmp};

/// `clutter.toml` with lossy, late links (lagged scans, scans lost) and the readings recorded.
const SETS: [&str; 6] = [
    "output.readings=true",
    "filter.particles=300",
    "comm.drop_probability=0.3",
    "comm.delay_steps=1",
    "comm.jitter=\"geometric\"",
    "max_steps=40",
];

fn clutter_run(d: &std::path::Path) {
    let mut args = vec!["run", "configs/crowd/clutter.toml", "--seed", "5", "--in-process"];
    for s in SETS {
        args.extend(["--set", s]);
    }
    let o = run(&args, d);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn swarm_track_reproduces_every_robots_tracks_bit_for_bit() {
    let d = tmp("swarm-tracking", "rerun");
    clutter_run(&d);
    let readings = std::fs::read_to_string(d.join("readings.csv")).unwrap();
    let tracks = std::fs::read_to_string(d.join("tracks.csv")).unwrap();
    // The file has false readings, readings of each obstacle, and late ones (taken before the step they were fused at).
    let rows: Vec<Vec<&str>> = readings.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert!(rows.iter().any(|f| f[10] == "clutter"), "no false reading");
    for j in ["0", "1", "2"] {
        assert!(rows.iter().any(|f| f[10] == j), "no reading of obstacle {j}");
    }
    assert!(rows.iter().any(|f| f[1] != f[2]), "no late reading");
    let s = summary(&d);
    let t = &s["tracking"];
    assert_eq!(t["cutoff_m"], 10.0);
    assert!(t["main"]["ospa_p1_m"].as_f64().unwrap() < 10.0, "{t}");
    for robot in 0..3 {
        let o = swarm()
            .args(["track", d.join("scenario.toml").to_str().unwrap(), "--readings"])
            .arg(d.join("readings.csv"))
            .args(["--robot", &robot.to_string()])
            .output()
            .unwrap();
        assert!(o.status.success(), "robot {robot}: {}", String::from_utf8_lossy(&o.stderr));
        let ours = String::from_utf8(o.stdout).unwrap();
        let theirs: Vec<&str> =
            tracks.lines().skip(1).filter(|l| l.split(',').nth(1) == Some(&robot.to_string())).collect();
        let ours: Vec<&str> = ours.lines().skip(1).collect();
        assert!(theirs.len() > 20, "robot {robot}: {} track rows", theirs.len());
        assert_eq!(ours, theirs, "robot {robot}: the rerun differs from the run");
    }
}

#[test]
fn bad_input_to_swarm_track_is_refused_naming_the_value() {
    let d = tmp("swarm-tracking", "refusals");
    clutter_run(&d);
    let scenario = d.join("scenario.toml");
    let track = |readings: &std::path::Path, robot: &str| {
        let o = swarm()
            .args(["track", scenario.to_str().unwrap(), "--readings"])
            .arg(readings)
            .args(["--robot", robot])
            .output()
            .unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stderr).to_string())
    };
    let (code, e) = track(&d.join("nothing.csv"), "0");
    assert!(code == Some(2) && e.contains("nothing.csv"), "{e}");
    let (code, e) = track(&d.join("readings.csv"), "9");
    assert!(code == Some(2) && e.contains("--robot 9: expected a robot of the scenario, 0..=2"), "{e}");
    // A robot of the scenario the file has no reading of.
    let only_0: String = std::fs::read_to_string(d.join("readings.csv"))
        .unwrap()
        .lines()
        .enumerate()
        .filter(|(i, l)| *i == 0 || l.starts_with("0,"))
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    std::fs::write(d.join("only0.csv"), &only_0).unwrap();
    let (code, e) = track(&d.join("only0.csv"), "2");
    assert!(code == Some(2) && e.contains("--robot 2:") && e.contains("has no reading of that robot"), "{e}");
    // A step the run cannot have had (it would otherwise be walked to, step by step).
    let late = only_0.replacen("\n0,0,0,0,0,150", "\n0,18446744073709551615,0,0,0,150", 1);
    std::fs::write(d.join("late.csv"), late).unwrap();
    let (code, e) = track(&d.join("late.csv"), "0");
    assert!(code == Some(2) && e.contains("step = 18446744073709551615: expected a step below"), "{e}");
    let broken = only_0.replacen("0,0,0,0,0,150", "0,0,0,0,0,NaN", 1);
    std::fs::write(d.join("broken.csv"), broken).unwrap();
    let (code, e) = track(&d.join("broken.csv"), "0");
    assert!(code == Some(2) && e.contains("line 2: sensor_x = \"NaN\": expected a finite number"), "{e}");
    // The sensor's new fields are refused by name, with --set as in a file.
    for (set, needle) in [
        ("sensor.detection_probability=0", "sensor.detection_probability = 0: expected a probability in (0, 1]"),
        ("sensor.detection_probability=1.2", "sensor.detection_probability = 1.2: expected a probability in (0, 1]"),
        ("sensor.clutter_rate=-2", "sensor.clutter_rate = -2: expected a mean number of false readings per scan"),
    ] {
        let o = swarm().args(["validate", "configs/crowd/clutter.toml", "--set", set]).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(2) && e.contains(needle), "{set}: {e}");
    }
}
