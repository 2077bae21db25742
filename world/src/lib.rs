//! Ground truth of the simulation: robot dynamics, the obstacle's motion and
//! sensor noise, plus the episode record (trajectory and summary statistics).
//!
//! [`World`] consumes and produces only message values, so it runs unchanged
//! in the single-process simulator and in its own OS process.

pub mod episode;
pub mod record;
pub mod tracking;

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use swarm_common::Vec2;
use swarm_common::config::Scenario;
use swarm_common::map::Geometry;
use swarm_common::messages::{Control, MAIN_ROBOT, MAX_OBSTACLES, Measurement, Readings, StepInput, UNLABELLED};
use swarm_common::motion::{ObstacleModel, double_integrator, saturate};
use swarm_common::rng::{Poisson, StandardNormal};
use swarm_common::rng::{Purpose, per_obstacle, stream};
use swarm_common::sensor::{Detection, FieldOfView, SensorModel};

/// Errors in driving the world.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WorldError {
    /// A control for the wrong step or robot, or one missing.
    #[error("expected a control from robot {robot} for step {step}, got {got}")]
    BadControl {
        /// Robot whose control was expected.
        robot: u32,
        /// Current step.
        step: u64,
        /// What arrived instead.
        got: String,
    },
}

/// True state of one robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotTruth {
    /// Position, m.
    pub position: Vec2,
    /// Velocity, m/s.
    pub velocity: Vec2,
}

/// The simulated world.
#[derive(Debug, Clone)]
pub struct World {
    dt: f64,
    v_max: f64,
    a_max: f64,
    step: u64,
    robots: Vec<RobotTruth>,
    /// The moving obstacles, by id.
    obstacles: Vec<RobotTruth>,
    /// Each obstacle's true motion.
    obstacle_models: Vec<ObstacleModel>,
    /// Each robot's sensor, by robot id.
    sensors: Vec<SensorModel>,
    /// What each robot's sensor reads at all, by robot id.
    fields_of_view: Vec<FieldOfView>,
    /// The static map: it hides obstacles from sensors with occlusion.
    map: Geometry,
    /// `sensor_rngs[robot][obstacle]`: one noise stream per robot and obstacle, so adding an
    /// obstacle never shifts the readings of another.
    sensor_rngs: Vec<Vec<ChaCha8Rng>>,
    obstacle_rngs: Vec<ChaCha8Rng>,
    /// Times a commanded acceleration or a resulting speed was clipped.
    pub saturations: u64,
    /// Times a robot's step would have met the map (it was stopped instead).
    pub wall_contacts: u64,
    /// The least distance from a live robot's last step (the segment it moved
    /// along) to the map, m; at step 0 from its start.
    wall_clearance: f64,
    /// Robots dropped from the swarm (by id): they stop where they are.
    lost: Vec<bool>,
    /// How many readings each robot (by id) took at the current step's [`World::step_inputs`].
    own_readings: Vec<u32>,
    /// What each robot's sensor detects, by robot id.
    detections: Vec<Detection>,
    /// `detection_rngs[robot][obstacle]`: whether the obstacle in view is detected.
    detection_rngs: Vec<Vec<ChaCha8Rng>>,
    /// One stream of false readings per robot.
    clutter_rngs: Vec<ChaCha8Rng>,
    /// The true source of each of a robot's readings at the current step, in
    /// the order of its sightings: the obstacle id, or `None` for a false
    /// reading (for evaluation only: no robot is told).
    sources: Vec<Vec<Option<u32>>>,
    /// False readings left out because a scan was full ([`MAX_OBSTACLES`] readings).
    pub clutter_dropped: u64,
    /// With `output.readings`: every reading's true source, as rows `step,sender,reading,source`.
    sources_log: Option<String>,
}

impl World {
    /// The initial world of `scenario`.
    pub fn new(s: &Scenario) -> Self {
        let v = |a: [f64; 2]| Vec2::new(a[0], a[1]);
        let mut robots = vec![RobotTruth { position: v(s.main.start), velocity: v(s.main.velocity) }];
        robots.extend(s.observers.iter().map(|o| RobotTruth { position: v(o.start), velocity: v(o.velocity) }));
        let obstacles = s.obstacle_list();
        let map = Geometry::of(&s.map);
        let wall_clearance = robots.iter().map(|r| map.distance(r.position)).fold(f64::INFINITY, f64::min);
        World {
            dt: s.dt,
            v_max: s.mpc.v_max,
            a_max: s.mpc.a_max,
            step: 0,
            sensor_rngs: (0..robots.len() as u64)
                .map(|i| {
                    (0..obstacles.len() as u64)
                        .map(|j| stream(s.seed, Purpose::SensorNoise, per_obstacle(i, j)))
                        .collect()
                })
                .collect(),
            robots,
            obstacle_models: obstacles.iter().map(|o| ObstacleModel { accel_std: o.accel_noise }).collect(),
            obstacle_rngs: (0..obstacles.len() as u64).map(|j| stream(s.seed, Purpose::ObstacleMotion, j)).collect(),
            obstacles: obstacles
                .iter()
                .map(|o| RobotTruth { position: v(o.position), velocity: v(o.velocity) })
                .collect(),
            sensors: s.sensors(),
            fields_of_view: s.fields_of_view(),
            wall_clearance,
            map,
            saturations: 0,
            wall_contacts: 0,
            lost: vec![false; 1 + s.observers.len()],
            own_readings: vec![0; 1 + s.observers.len()],
            detections: s.detections(),
            detection_rngs: (0..s.robot_count() as u64)
                .map(|i| {
                    (0..obstacles.len() as u64)
                        .map(|j| stream(s.seed, Purpose::Detection, per_obstacle(i, j)))
                        .collect()
                })
                .collect(),
            clutter_rngs: (0..s.robot_count() as u64).map(|i| stream(s.seed, Purpose::Clutter, i)).collect(),
            sources: vec![Vec::new(); s.robot_count()],
            clutter_dropped: 0,
            sources_log: (s.output.readings && s.tracks()).then(String::new),
        }
    }

    /// With `output.readings`: every reading's true source so far, rows
    /// `step,sender,reading,source` (`source` an obstacle id or `clutter`).
    pub fn sources_log(&self) -> Option<&str> {
        self.sources_log.as_deref()
    }

    /// The true source of each of `robot`'s readings at the current step, in
    /// the order of its sightings: the obstacle id, or `None` for a false reading.
    pub fn sources(&self, robot: u32) -> &[Option<u32>] {
        self.sources.get(robot as usize).map_or(&[], Vec::as_slice)
    }

    /// The static map.
    pub fn map(&self) -> &Geometry {
        &self.map
    }

    /// The least distance from a live robot's last step, the segment it
    /// moved along, to the map, m (0: it met a wall and was stopped; at step
    /// 0 from the robots' starts; infinite without a map).
    pub fn wall_clearance(&self) -> f64 {
        self.wall_clearance
    }

    /// Current step.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// True robot states (index = robot id).
    pub fn robots(&self) -> &[RobotTruth] {
        &self.robots
    }

    /// True state of obstacle 0.
    pub fn obstacle(&self) -> RobotTruth {
        self.obstacles[0]
    }

    /// True obstacle states (index = obstacle id).
    pub fn obstacles(&self) -> &[RobotTruth] {
        &self.obstacles
    }

    /// Drops `robot` from the swarm: from now on it stands still where it is,
    /// gets no input and sends no control.
    pub fn lose(&mut self, robot: u32) {
        if let Some(l) = self.lost.get_mut(robot as usize) {
            *l = true;
            self.robots[robot as usize].velocity = Vec2::zeros();
        }
    }

    /// How many readings `robot` took itself at the current step (one per obstacle in view).
    pub fn own_readings(&self, robot: u32) -> u32 {
        self.own_readings.get(robot as usize).copied().unwrap_or(0)
    }

    /// Whether `robot` was dropped.
    pub fn is_lost(&self, robot: u32) -> bool {
        self.lost.get(robot as usize).copied().unwrap_or(false)
    }

    /// Each live robot's own state and own noisy measurement for the current
    /// step. A lost robot's noise is still drawn (and discarded), so losing
    /// one robot never shifts another's stream.
    pub fn step_inputs(&mut self) -> Vec<StepInput> {
        let step = self.step;
        let (obstacles, map) = (&self.obstacles, &self.map);
        let mut inputs = Vec::with_capacity(self.robots.len());
        for (i, r) in self.robots.iter().enumerate() {
            let (sensor, fov, detection) = (&self.sensors[i], &self.fields_of_view[i], &self.detections[i]);
            let at = [r.position.x, r.position.y];
            let reading = |value: [f64; 2], obstacle: u32| Measurement {
                step,
                sender: i as u32,
                kind: sensor.kind.code(),
                sensor_position: at,
                value,
                obstacle,
                reserved: 0,
            };
            let mut seen: Vec<(Measurement, Option<u32>)> = Vec::new();
            for (j, (o, rng)) in obstacles.iter().zip(self.sensor_rngs[i].iter_mut()).enumerate() {
                // Drawn whether or not the obstacle is read, so what one robot sees never
                // shifts the noise of its later readings.
                let a: f64 = rng.sample(StandardNormal);
                let b: f64 = rng.sample(StandardNormal);
                if !fov.sees(map, r.position, o.position) {
                    continue;
                }
                // A stream of its own, drawn only for an obstacle in view and only when p_D < 1:
                // missed detections never shift the noise, nor the noise them.
                if detection.probability < 1.0 && self.detection_rngs[i][j].random::<f64>() >= detection.probability {
                    continue;
                }
                let label = if detection.labelled { j as u32 } else { UNLABELLED };
                seen.push((reading(sensor.sample(r.position, o.position, a, b), label), Some(j as u32)));
            }
            if detection.clutter_rate > 0.0 {
                let rng = &mut self.clutter_rngs[i];
                let n = Poisson::new(detection.clutter_rate).map_or(0, |p| rng.sample(p)) as usize;
                for _ in 0..n {
                    let z = Detection::draw_clutter(sensor.kind, fov, r.position, rng);
                    if seen.len() < MAX_OBSTACLES {
                        seen.push((reading(z, UNLABELLED), None));
                    } else {
                        self.clutter_dropped += 1;
                    }
                }
            }
            // Unlabelled readings in obstacle order would name them by their place: sorted by value.
            if !detection.labelled {
                seen.sort_by(|a, b| a.0.value[0].total_cmp(&b.0.value[0]).then(a.0.value[1].total_cmp(&b.0.value[1])));
            }
            let (measurements, sources): (Vec<Measurement>, Vec<Option<u32>>) = seen.into_iter().unzip();
            if let Some(log) = &mut self.sources_log {
                for (k, src) in sources.iter().enumerate() {
                    let src = src.map_or("clutter".to_string(), |j| j.to_string());
                    log.push_str(&format!("{step},{i},{k},{src}\n"));
                }
            }
            self.sources[i] = sources;
            let readings = Readings::of(step, i as u32, sensor.kind.code(), at, &measurements);
            self.own_readings[i] = readings.count;
            if !self.lost[i] {
                inputs.push(StepInput {
                    step,
                    robot: i as u32,
                    reserved: 0,
                    position: at,
                    velocity: [r.velocity.x, r.velocity.y],
                    readings,
                });
            }
        }
        inputs
    }

    /// Applies one control per live robot (ordered by robot id), saturating
    /// them to the limits, moves the obstacle, and advances to the next step.
    pub fn apply(&mut self, controls: &[Control]) -> Result<(), WorldError> {
        let mut given = controls.iter();
        let mut clearance = f64::INFINITY;
        for (i, r) in self.robots.iter_mut().enumerate() {
            if self.lost[i] {
                continue;
            }
            let next = given.next();
            let c =
                next.filter(|c| c.robot == i as u32 && c.step == self.step).ok_or_else(|| WorldError::BadControl {
                    robot: i as u32,
                    step: self.step,
                    got: next.map_or("nothing".into(), |c| format!("robot {} step {}", c.robot, c.step)),
                })?;
            let (u, clipped_u) = saturate(Vec2::new(c.accel[0], c.accel[1]), self.a_max);
            let u = if u.x.is_finite() && u.y.is_finite() { u } else { Vec2::zeros() };
            let (p, v) = double_integrator(r.position, r.velocity, u, self.dt);
            let (v, clipped_v) = saturate(v, self.v_max);
            self.saturations += u64::from(clipped_u) + u64::from(clipped_v);
            // The map stops a robot: a step that would meet a wall leaves it where it was, at rest.
            if !self.map.is_empty() {
                let swept = self.map.segment_distance(r.position, p);
                clearance = clearance.min(swept);
                if swept <= 0.0 {
                    self.wall_contacts += 1;
                    *r = RobotTruth { position: r.position, velocity: Vec2::zeros() };
                    continue;
                }
            }
            *r = RobotTruth { position: p, velocity: v };
        }
        self.wall_clearance = clearance;
        for ((obstacle, model), rng) in
            self.obstacles.iter_mut().zip(&self.obstacle_models).zip(&mut self.obstacle_rngs)
        {
            let noise = [rng.sample(StandardNormal), rng.sample(StandardNormal)];
            let (p, v) = (obstacle.position, obstacle.velocity);
            let o = model.propagate(&[p.x, p.y, v.x, v.y], noise, self.dt);
            *obstacle = RobotTruth { position: Vec2::new(o[0], o[1]), velocity: Vec2::new(o[2], o[3]) };
        }
        self.step += 1;
        Ok(())
    }

    /// Whether the episode is over: the main robot is within `goal_tolerance`
    /// of its goal, or the step limit is reached.
    pub fn episode_over(&self, s: &Scenario) -> bool {
        let goal = Vec2::new(s.main.goal[0], s.main.goal[1]);
        (self.robots[MAIN_ROBOT as usize].position - goal).norm() <= s.goal_tolerance || self.step >= s.max_steps
    }

    /// Distance from the main robot to the nearest obstacle, m.
    pub fn main_distance(&self) -> f64 {
        self.main_distances().fold(f64::INFINITY, f64::min)
    }

    /// Distance from the main robot to each obstacle, m (by obstacle id).
    pub fn main_distances(&self) -> impl Iterator<Item = f64> + '_ {
        let me = self.robots[MAIN_ROBOT as usize].position;
        self.obstacles.iter().map(move |o| (me - o.position).norm())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn control(step: u64, robot: u32, a: [f64; 2]) -> Control {
        Control { step, robot, accel: a, ..Control::default() }
    }

    #[test]
    fn robots_follow_the_double_integrator_and_limits_are_enforced() {
        let mut s = Scenario::default();
        s.obstacle.accel_noise = 0.0;
        let mut w = World::new(&s);
        w.step_inputs();
        w.apply(&[control(0, 0, [-10.0, 0.0])]).unwrap();
        let r = w.robots()[0];
        assert!((r.position - Vec2::new(150.0 - 0.05, 0.0)).norm() < 1e-12);
        assert!((r.velocity - Vec2::new(-1.0, 0.0)).norm() < 1e-12);
        assert_eq!(w.saturations, 0);
        // Over-limit accelerations are clipped and counted; speed never exceeds v_max.
        for step in 1..40 {
            w.step_inputs();
            w.apply(&[control(step, 0, [-400.0, 0.0])]).unwrap();
            assert!(w.robots()[0].velocity.norm() <= 40.0 + 1e-9);
        }
        assert!(w.saturations >= 39);
        // The obstacle moves at constant velocity without noise.
        assert!((w.obstacle().position - Vec2::new(75.0, -20.0 + 8.0 * 4.0)).norm() < 1e-9);
    }

    #[test]
    fn wrong_control_is_an_error_naming_robot_and_step() {
        let mut w = World::new(&Scenario::default());
        let e = w.apply(&[control(3, 0, [0.0, 0.0])]).unwrap_err();
        assert!(e.to_string().contains("robot 0 for step 0"), "{e}");
    }

    #[test]
    fn each_obstacle_has_its_own_streams_and_is_read_only_within_range() {
        let mut s = Scenario::default();
        let one = World::new(&s).step_inputs();
        let far = swarm_common::config::Obstacle { position: [500.0, 0.0], ..Default::default() };
        s.obstacles = vec![s.obstacle.clone(), far];
        let mut w = World::new(&s);
        let two = w.step_inputs();
        // Adding an obstacle leaves the readings of the first, and its motion, as they were.
        assert_eq!(two[0].readings.sightings[0], one[0].readings.sightings[0]);
        assert_eq!(two[0].readings.count, 2);
        assert_eq!(two[0].readings.sightings[1].obstacle, 1);
        w.apply(&[control(0, 0, [0.0, 0.0])]).unwrap();
        let mut w1 = World::new(&Scenario::default());
        w1.step_inputs();
        w1.apply(&[control(0, 0, [0.0, 0.0])]).unwrap();
        assert_eq!(w.obstacles()[0], w1.obstacle());
        // Out of range: no reading of the far obstacle, and the near one's noise is unchanged.
        s.sensor.range_m = 200.0;
        let limited = World::new(&s).step_inputs();
        assert_eq!(limited[0].readings.count, 1);
        assert_eq!(limited[0].readings.sightings[0], one[0].readings.sightings[0]);
        s.obstacles.swap(0, 1);
        let swapped = World::new(&s).step_inputs();
        assert_eq!(swapped[0].readings.count, 1);
        assert_eq!(swapped[0].readings.sightings[0].obstacle, 1);
        assert!(w.main_distance() < 100.0 && w.main_distances().count() == 2);
    }

    #[test]
    fn a_wall_hides_an_obstacle_only_from_sensors_with_occlusion() {
        use swarm_common::config::{SensorOverride, Wall};
        // The main robot at (150, 0), the obstacle at (75, -20): a wall across the line between them.
        let mut s = Scenario::default();
        s.observers.push(swarm_common::config::Observer { start: [75.0, -60.0], ..Default::default() });
        let open = World::new(&s).step_inputs();
        s.map.walls.push(Wall { from: [110.0, -30.0], to: [110.0, 30.0], thickness: 0.5 });
        s.validate().unwrap();
        assert_eq!(World::new(&s).step_inputs(), open, "without occlusion the map hides nothing");
        s.sensor.occlusion = true;
        let hidden = World::new(&s).step_inputs();
        assert_eq!((hidden[0].readings.count, hidden[1].readings.count), (0, 1));
        assert_eq!(hidden[1].readings, open[1].readings, "the observer's view is clear");
        s.main.sensor = Some(SensorOverride { occlusion: Some(false), ..Default::default() });
        assert_eq!(World::new(&s).step_inputs()[0].readings, open[0].readings);
        let w = World::new(&s);
        assert!((w.wall_clearance() - 39.75).abs() < 1e-9, "{}", w.wall_clearance());
        assert_eq!(World::new(&Scenario::default()).wall_clearance(), f64::INFINITY);
    }

    #[test]
    fn a_wall_stops_a_robot_that_would_pass_through_it_between_two_steps() {
        use swarm_common::config::Wall;
        // A thin wall 1 m ahead of the main robot, which moves 4 m a step at full speed.
        let mut s = Scenario::default();
        s.main.velocity = [-40.0, 0.0];
        s.map.walls.push(Wall { from: [147.0, -5.0], to: [147.0, 5.0], thickness: 0.0 });
        s.map.clearance = 0.5;
        let mut w = World::new(&s);
        w.step_inputs();
        w.apply(&[control(0, 0, [0.0, 0.0])]).unwrap();
        assert_eq!((w.robots()[0].position, w.robots()[0].velocity), (Vec2::new(150.0, 0.0), Vec2::zeros()));
        assert_eq!((w.wall_contacts, w.wall_clearance()), (1, 0.0));
        // Turned away, it moves on, and the clearance is its step's.
        w.step_inputs();
        w.apply(&[control(1, 0, [40.0, 0.0])]).unwrap();
        assert_eq!(w.robots()[0].position, Vec2::new(150.2, 0.0));
        assert!((w.wall_clearance() - 3.0).abs() < 1e-9 && w.wall_contacts == 1, "{}", w.wall_clearance());
    }

    #[test]
    fn unlabelled_readings_name_no_obstacle_and_clutter_and_misses_shift_no_other_draw() {
        let mut s = Scenario {
            obstacles: (0..4)
                .map(|j| swarm_common::config::Obstacle { position: [20.0 * j as f64, 10.0], ..Default::default() })
                .collect(),
            ..Scenario::default()
        };
        s.sensor.labelled = false;
        s.sensor.range_m = 300.0;
        let run = |s: &Scenario| {
            let mut w = World::new(s);
            (0..50)
                .map(|_| {
                    let i = w.step_inputs().remove(0);
                    let sources = w.sources(0).to_vec();
                    let stay = Control { step: w.step(), robot: 0, ..Control::default() };
                    w.apply(&[stay]).unwrap();
                    (i.readings, sources)
                })
                .collect::<Vec<_>>()
        };
        let clean = run(&s);
        for (r, sources) in &clean {
            assert!(r.sightings().iter().all(|x| x.obstacle == UNLABELLED));
            assert_eq!(sources.len(), 4);
            let xs: Vec<f64> = r.sightings().iter().map(|x| x.value[0]).collect();
            assert!(xs.windows(2).all(|w| w[0] <= w[1]), "sorted by value, not by obstacle: {xs:?}");
        }
        s.sensor.clutter_rate = 3.0;
        s.sensor.detection_probability = 0.7;
        let noisy = run(&s);
        let (mut detected, mut clutter) = (0, 0);
        for ((a, sa), (b, sb)) in clean.iter().zip(&noisy) {
            // Every true reading of the noisy run is the clean run's reading of that obstacle.
            for (x, src) in b.sightings().iter().zip(sb) {
                match src {
                    Some(j) => {
                        detected += 1;
                        let k = sa.iter().position(|s| s == &Some(*j)).unwrap();
                        assert_eq!(x.value, a.sightings()[k].value);
                    }
                    None => {
                        clutter += 1;
                        assert!((Vec2::new(x.value[0], x.value[1]) - b.sensor()).norm() <= 300.0);
                    }
                }
            }
        }
        // 200 obstacle-scans at p_D = 0.7, 50 scans of 3 false readings on average.
        assert!((110..=170).contains(&detected), "{detected} detected");
        assert!((110..=190).contains(&clutter), "{clutter} false readings");
    }

    #[test]
    fn measurements_are_seeded_per_robot() {
        let mut s = Scenario::default();
        s.observers.push(Default::default());
        let a = World::new(&s).step_inputs();
        let b = World::new(&s).step_inputs();
        assert_eq!(a, b);
        s.seed = 1;
        let c = World::new(&s).step_inputs();
        assert_ne!(a[0].readings.sightings[0].value, c[0].readings.sightings[0].value);
        // Removing the observer leaves the main robot's noise unchanged.
        s.seed = 0;
        s.observers.clear();
        assert_eq!(World::new(&s).step_inputs()[0], a[0]);
    }
}
