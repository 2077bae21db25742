//! `readings.csv`: every reading a robot fused, in the order it fused them
//! (`output.readings`), and the offline rerun of a robot's tracker on it
//! (`swarm track`), which reproduces the run's own tracks bit for bit.

use crate::tracker::{MultiTargetTracker, Scan};
use swarm_common::Vec2;
use swarm_common::config::{LateFusion, Scenario};
use swarm_common::messages::{MAX_OBSTACLES, Measurement};

/// Header of `readings.csv`. One row per reading a robot fused: the robot,
/// the step it fused it at, the step it was taken at and its sender, the
/// sensor kind and position (m), the reading's index in its scan, its value
/// (m), and its true source (an obstacle id, or `clutter`; the run adds it
/// from the world's record). A scan with no reading has one row with
/// `reading`, the value and the source empty: it still says what the sender did not see.
pub const READINGS_HEADER: &str = "robot,step,taken,sender,kind,sensor_x,sensor_y,reading,value_0,value_1,source\n";

/// One row of `readings.csv` (without its source).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReadingRecord {
    /// The robot that fused it.
    pub robot: u32,
    /// The step it was fused at.
    pub step: u64,
    /// The step it was taken at.
    pub taken: u64,
    /// The robot that took it.
    pub sender: u32,
    /// Sensor model code.
    pub kind: u32,
    /// Where the sensor was, m.
    pub sensor: [f64; 2],
    /// Its index in the sender's scan and its value, m (`None`: the scan had no reading).
    pub reading: Option<(u32, [f64; 2])>,
}

impl ReadingRecord {
    /// The row's fields before the source, comma separated (floats in their
    /// shortest exact form, so they read back to the same bits).
    pub fn row(&self) -> String {
        let (index, value) = match self.reading {
            Some((i, v)) => (i.to_string(), format!("{},{}", v[0], v[1])),
            None => (String::new(), ",".to_string()),
        };
        format!(
            "{},{},{},{},{},{},{},{index},{value}",
            self.robot, self.step, self.taken, self.sender, self.kind, self.sensor[0], self.sensor[1]
        )
    }

    /// Reads one row (with or without its source), naming what is wrong.
    pub fn parse(line: &str) -> Result<Self, String> {
        let f: Vec<&str> = line.trim_end().split(',').collect();
        if f.len() < 10 {
            return Err(format!("{} fields, expected {}", f.len(), READINGS_HEADER.split(',').count()));
        }
        let int =
            |i: usize, name: &str| f[i].parse::<u64>().map_err(|_| format!("{name} = {:?}: expected an integer", f[i]));
        let real = |i: usize, name: &str| match f[i].parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(format!("{name} = {:?}: expected a finite number", f[i])),
        };
        let small = |v: u64, name: &str| u32::try_from(v).map_err(|_| format!("{name} = {v}: too large"));
        let reading = if f[7].is_empty() {
            None
        } else {
            Some((small(int(7, "reading")?, "reading")?, [real(8, "value_0")?, real(9, "value_1")?]))
        };
        Ok(ReadingRecord {
            robot: small(int(0, "robot")?, "robot")?,
            step: int(1, "step")?,
            taken: int(2, "taken")?,
            sender: small(int(3, "sender")?, "sender")?,
            kind: small(int(4, "kind")?, "kind")?,
            sensor: [real(5, "sensor_x")?, real(6, "sensor_y")?],
            reading,
        })
    }
}

/// The rows of `tracks.csv` (`swarm_world::record::TRACKS_HEADER`) of robot
/// `robot`'s confirmed tracks at `step`: each track's mean and position covariance.
pub fn track_rows(step: u64, robot: u32, tracker: &MultiTargetTracker, out: &mut String) {
    for t in tracker.confirmed().take(MAX_OBSTACLES - 1) {
        let e = t.estimate();
        let (m, c) = (e.mean, e.cov);
        out.push_str(&format!(
            "{step},{robot},{},{},{},{},{},{},{},{}\n",
            t.id,
            m[0],
            m[1],
            m[2],
            m[3],
            c[(0, 0)],
            c[(0, 1)],
            c[(1, 1)]
        ));
    }
}

/// Robot `robot`'s tracker of scenario `s` rerun on `records` (its rows of
/// `readings.csv`, in file order): step by step, the scans in the order the
/// robot fused them. Returns its confirmed tracks per step as `tracks.csv`
/// rows, as the run wrote them.
pub fn rerun_tracker(s: &Scenario, robot: u32, records: &[ReadingRecord]) -> Result<String, String> {
    let sensors = s.sensors();
    let (detections, fovs) = (s.detections(), s.fields_of_view());
    let map = std::sync::Arc::new(swarm_common::map::Geometry::of(&s.map));
    let lag_cap = s.comm.max_lag_steps as usize;
    let mut tracker = MultiTargetTracker::new(s.tracker, s.filter, lag_cap, s.seed, robot, map);
    let mine: Vec<&ReadingRecord> = records.iter().filter(|r| r.robot == robot).collect();
    let Some(last) = mine.last().map(|r| r.step) else {
        return Err(format!("robot {robot} has no rows"));
    };
    if let Some(r) = mine.iter().find(|r| r.step >= s.max_steps) {
        return Err(format!("step = {}: expected a step below the scenario's max_steps = {}", r.step, s.max_steps));
    }
    if let Some(r) = mine.iter().find(|r| sensors.get(r.sender as usize).is_some_and(|m| m.kind.code() != r.kind)) {
        return Err(format!("step {}: kind = {} for sender {}, whose sensor is another", r.step, r.kind, r.sender));
    }
    let mut out = String::new();
    let mut at = 0;
    for step in 0..=last {
        tracker.predict(s.dt);
        while at < mine.len() && mine[at].step == step {
            let first = mine[at];
            let k = first.sender as usize;
            let (Some(model), Some(detection), Some(fov)) = (sensors.get(k), detections.get(k), fovs.get(k)) else {
                return Err(format!("sender = {}: the scenario has no such robot", first.sender));
            };
            if first.taken > step || step - first.taken > s.comm.max_lag_steps {
                return Err(format!("step {step}: a reading taken at step {}, outside the lag window", first.taken));
            }
            let mut readings = Vec::new();
            while at < mine.len()
                && mine[at].step == step
                && (mine[at].taken, mine[at].sender) == (first.taken, first.sender)
            {
                let r = mine[at];
                if let Some((_, value)) = r.reading {
                    readings.push(Measurement {
                        step: r.taken,
                        sender: r.sender,
                        kind: r.kind,
                        sensor_position: r.sensor,
                        value,
                        obstacle: swarm_common::messages::UNLABELLED,
                        reserved: 0,
                    });
                }
                at += 1;
            }
            if readings.len() > MAX_OBSTACLES {
                return Err(format!(
                    "step {step}: {} readings in one scan of sender {}; a scan holds at most {MAX_OBSTACLES}",
                    readings.len(),
                    first.sender
                ));
            }
            let scan = Scan {
                readings,
                sensor: Vec2::new(first.sensor[0], first.sensor[1]),
                model: *model,
                detection: *detection,
                fov: *fov,
                lag: match s.comm.late_fusion {
                    LateFusion::AtMeasurementTime => (step - first.taken) as usize,
                    LateFusion::AsCurrent => 0,
                },
            };
            tracker.update(&scan, s.dt);
        }
        if at < mine.len() && mine[at].step < step {
            return Err(format!("step {}: rows out of step order", mine[at].step));
        }
        tracker.manage();
        track_rows(step, robot, &tracker, &mut out);
        tracker.resample_if_needed();
    }
    Ok(out)
}
