//! Benchmarks of the robot's hot paths: filter step, MPC solve, observer plan.
#![allow(missing_docs)]

use divan::Bencher;
use swarm_agent::filter::{FilterSettings, ParticleFilter, Reading, State};
use swarm_agent::info::InformationPlanner;
use swarm_agent::mpc::{
    BarrierSettings, BarrierSolver, GoalCost, Margin, MpcProblem, ObstaclePrediction, OtherObstacle, shift,
    solve_multi_start,
};
use swarm_common::math::{cos, sin};
use swarm_common::messages::Measurement;
use swarm_common::rng::{Purpose, stream};
use swarm_common::sensor::{SensorKind, SensorModel};
use swarm_common::{Mat2, Vec2};

fn main() {
    divan::main();
}

const MODEL: SensorModel = SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 };

fn measurement(step: u64, sensor: [f64; 2]) -> Measurement {
    Measurement { step, sender: 0, kind: 0, sensor_position: sensor, value: [75.0, -12.0], ..Default::default() }
}

/// The scenario defaults' filter with `m` particles.
fn filter_settings(m: usize) -> FilterSettings {
    FilterSettings { particles: m, ..FilterSettings::default() }
}

#[divan::bench(args = [2000, 10000])]
fn filter_predict_update(b: Bencher, m: usize) {
    let mut f = ParticleFilter::new(filter_settings(m), 10, stream(0, Purpose::Filter, 0));
    f.initialize(&measurement(0, [150.0, 0.0]), &MODEL);
    b.bench_local(|| {
        f.predict(0.1);
        // Case 4: own measurement plus two observers'.
        for s in [[120.0, 0.0], [110.0, 50.0], [110.0, -60.0]] {
            f.update(&measurement(1, s), &MODEL);
        }
        f.resample_if_needed();
        divan::black_box(f.estimate())
    });
}

/// Sensors spread round the obstacle at 45 m, as in `configs/swarm32.toml`.
fn ring_sensors(n: usize) -> Vec<[f64; 2]> {
    (0..n)
        .map(|i| {
            let th = i as f64 * std::f64::consts::TAU / n as f64;
            [75.0 + 45.0 * cos(th), -12.0 + 45.0 * sin(th)]
        })
        .collect()
}

/// Predict plus fusing `n` readings (an n-robot swarm's step) and resampling,
/// M = 2000, from the state five such steps leave (each sample starts from a
/// copy of it, so every sample measures the same step).
fn predict_fuse(b: Bencher, n: usize) {
    let sensors = ring_sensors(n);
    let step = |f: &mut ParticleFilter| {
        f.predict(0.1);
        let readings: Vec<Reading> =
            sensors.iter().map(|&s| Reading { z: measurement(1, s), model: MODEL, lag: 0 }).collect();
        f.fuse(&readings);
        f.resample_if_needed();
    };
    let mut f = ParticleFilter::new(filter_settings(2000), 10, stream(0, Purpose::Filter, 0));
    f.initialize(&measurement(0, [150.0, 0.0]), &MODEL);
    for _ in 0..5 {
        step(&mut f);
    }
    b.with_inputs(|| f.clone()).bench_local_values(|mut f| {
        step(&mut f);
        divan::black_box(f.estimate())
    });
}

/// [`predict_fuse`] with 32 readings (`configs/swarm32.toml`).
#[divan::bench]
fn filter_predict_fuse_32(b: Bencher) {
    predict_fuse(b, 32);
}

/// [`predict_fuse`] with 128 readings (`configs/swarm128.toml`).
#[divan::bench]
fn filter_predict_fuse_128(b: Bencher) {
    predict_fuse(b, 128);
}

/// One reading fused at M = 10000 into a freshly predicted prior (no resampling).
#[divan::bench]
fn filter_fuse_one_10000(b: Bencher) {
    let mut f = ParticleFilter::new(filter_settings(10000), 10, stream(0, Purpose::Filter, 0));
    f.initialize(&measurement(0, [150.0, 0.0]), &MODEL);
    f.predict(0.1);
    b.with_inputs(|| f.clone()).bench_local_values(|mut f| {
        f.update(&measurement(1, [120.0, 0.0]), &MODEL);
        divan::black_box(f.weights()[0])
    });
}

/// The case-4 geometry one second in: main robot closing on the crossing obstacle,
/// `ahead` steps later along the forecast.
fn forecast(ahead: usize) -> Vec<ObstaclePrediction> {
    (1..=20)
        .map(|k| ObstaclePrediction {
            mean: Vec2::new(75.0, -12.0 + 0.8 * (k + ahead) as f64),
            cov: Mat2::new(0.3, 0.05, 0.05, 1.0) + Mat2::identity() * (0.01 * (k * k) as f64),
        })
        .collect()
}

fn case4_problem() -> MpcProblem {
    MpcProblem {
        horizon: 20,
        dt: 0.1,
        safe_distance: 10.0,
        margin: Margin::Sigma { alpha: 1.0 },
        v_max: 40.0,
        a_max: 40.0,
        position: Vec2::new(121.9, 0.4),
        velocity: Vec2::new(-39.0, 1.0),
        obstacle: forecast(0),
        others: Vec::new(),
        map: Default::default(),
    }
}

/// One closed-loop step: the previous solve, the state its first control leads to,
/// the forecast one step on, and the previous plan shifted as the warm start.
fn closed_loop_step() -> (MpcProblem, Vec<Vec2>) {
    let prev = case4_problem();
    let solver = BarrierSolver::new(BarrierSettings::default());
    let sol = solve_multi_start(&solver, &prev, &GoalCost { goal: Vec2::zeros() }, None);
    let (p, v) = swarm_common::motion::double_integrator(prev.position, prev.velocity, sol.controls[0], prev.dt);
    (MpcProblem { position: p, velocity: v, obstacle: forecast(1), ..prev }, shift(&sol.controls))
}

#[divan::bench]
fn mpc_solve_cold(b: Bencher) {
    let (prob, _) = closed_loop_step();
    let solver = BarrierSolver::new(BarrierSettings::default());
    b.bench_local(|| divan::black_box(solve_multi_start(&solver, &prob, &GoalCost { goal: Vec2::zeros() }, None)));
}

#[divan::bench]
fn mpc_solve_warm(b: Bencher) {
    let (prob, warm) = closed_loop_step();
    let solver = BarrierSolver::new(BarrierSettings::default());
    b.bench_local(|| {
        divan::black_box(solve_multi_start(&solver, &prob, &GoalCost { goal: Vec2::zeros() }, Some(&warm)))
    });
}

/// Ten consecutive closed-loop steps of the case-4 geometry (the plan applied,
/// the forecast advanced, the shifted plan offered), timed together: the mix of
/// feasible and infeasible warm starts the controller meets in a run. The
/// reported time is for all ten solves.
#[divan::bench]
fn mpc_ten_closed_loop_steps(b: Bencher) {
    let solver = BarrierSolver::new(BarrierSettings::default());
    let goal = GoalCost { goal: Vec2::zeros() };
    let mut prob = case4_problem();
    let mut warm: Option<Vec<Vec2>> = None;
    let mut steps = Vec::new();
    for ahead in 0..10 {
        prob.obstacle = forecast(ahead);
        let sol = solve_multi_start(&solver, &prob, &goal, warm.as_deref());
        steps.push((prob.clone(), warm.clone()));
        let (p, v) = swarm_common::motion::double_integrator(prob.position, prob.velocity, sol.controls[0], prob.dt);
        prob.position = p;
        prob.velocity = v;
        warm = Some(shift(&sol.controls));
    }
    b.bench_local(|| {
        for (prob, warm) in &steps {
            divan::black_box(solve_multi_start(&solver, prob, &goal, warm.as_deref()));
        }
    });
}

/// Case 4's first observer at its start, 20 hypotheses of the obstacle from the main robot's
/// first reading, and a fresh planner.
fn case4_observer() -> (Vec<State>, MpcProblem, InformationPlanner) {
    let mut f = ParticleFilter::new(filter_settings(2000), 10, stream(0, Purpose::Filter, 1));
    f.initialize(&measurement(0, [150.0, 0.0]), &MODEL);
    let prob = MpcProblem { position: Vec2::new(110.0, 50.0), velocity: Vec2::zeros(), ..case4_problem() };
    (f.subsample(20), prob, InformationPlanner::new(MODEL, Default::default(), 20, 15))
}

#[divan::bench]
fn observer_plan(b: Bencher) {
    let (hyp, prob, mut planner) = case4_observer();
    b.bench_local(|| divan::black_box(planner.plan(&prob, std::slice::from_ref(&hyp), None, &[])));
}

/// [`observer_plan`] on one instance every time: the planner as it stands after a first plan
/// (its warm start that plan shifted), cloned for each solve. The one above plans again from
/// its own last plan each time, so what it measures drifts with the plans it makes.
#[divan::bench]
fn observer_plan_fixed(b: Bencher) {
    let (hyp, prob, mut planner) = case4_observer();
    planner.plan(&prob, std::slice::from_ref(&hyp), None, &[]);
    b.bench_local(|| divan::black_box(planner.clone().plan(&prob, std::slice::from_ref(&hyp), None, &[])));
}

/// `n` obstacles: case 4's crossing one, and the others spread along and beside the main
/// robot's path (every 25 m, alternately 30 m above and below it, crossing towards it).
fn crowd(n: usize, ahead: usize) -> (Vec<ObstaclePrediction>, Vec<OtherObstacle>) {
    let others = (1..n)
        .map(|j| {
            let (x, side) = (150.0 - 25.0 * j as f64, if j % 2 == 0 { 1.0 } else { -1.0 });
            let forecast = (1..=20)
                .map(|k| ObstaclePrediction {
                    mean: Vec2::new(x, side * (30.0 - 0.6 * (k + ahead) as f64)),
                    cov: Mat2::new(0.3, 0.05, 0.05, 1.0) + Mat2::identity() * (0.01 * (k * k) as f64),
                })
                .collect();
            OtherObstacle { safe_distance: 10.0, forecast }
        })
        .collect();
    (forecast(ahead), others)
}

/// The main robot's warm-started solve one closed-loop step on, with `n` obstacles
/// (1: `mpc_warm`'s instance).
#[divan::bench(args = [1, 2, 4, 8, 10])]
fn mpc_warm_obstacles(b: Bencher, n: usize) {
    warm_crowd_solve(b, n, Default::default());
}

/// The warm-started solve of `mpc_warm_obstacles` with `map`.
fn warm_crowd_solve(b: Bencher, n: usize, map: std::sync::Arc<swarm_common::map::Geometry>) {
    let (obstacle, others) = crowd(n, 0);
    let prev = MpcProblem { obstacle, others, map, ..case4_problem() };
    let solver = BarrierSolver::new(BarrierSettings::default());
    let goal = GoalCost { goal: Vec2::zeros() };
    let sol = solve_multi_start(&solver, &prev, &goal, None);
    let (p, v) = swarm_common::motion::double_integrator(prev.position, prev.velocity, sol.controls[0], prev.dt);
    let (obstacle, others) = crowd(n, 1);
    let prob = MpcProblem { position: p, velocity: v, obstacle, others, ..prev };
    let warm = shift(&sol.controls);
    b.bench_local(|| divan::black_box(solve_multi_start(&solver, &prob, &goal, Some(&warm))));
}

/// 20 hypotheses of each obstacle of `crowd`, from a filter started by one reading of it.
fn crowd_hypotheses(obstacle: &[ObstaclePrediction], others: &[OtherObstacle]) -> Vec<Vec<State>> {
    std::iter::once(obstacle[0].mean)
        .chain(others.iter().map(|o| o.forecast[0].mean))
        .enumerate()
        .map(|(j, at)| {
            let mut f = ParticleFilter::new(filter_settings(2000), 10, stream(0, Purpose::Filter, j as u64));
            let z = Measurement { value: [at.x, at.y], ..measurement(0, [150.0, 0.0]) };
            f.initialize(&z, &MODEL);
            f.subsample(20)
        })
        .collect()
}

/// An observer's plan with `n` obstacles to look at (each its own 20 hypotheses and collision
/// constraint; 1: `observer_plan`'s instance).
#[divan::bench(args = [1, 2, 4, 8, 10])]
fn observer_plan_obstacles(b: Bencher, n: usize) {
    let (obstacle, others) = crowd(n, 0);
    let targets = crowd_hypotheses(&obstacle, &others);
    let prob =
        MpcProblem { position: Vec2::new(110.0, 50.0), velocity: Vec2::zeros(), obstacle, others, ..case4_problem() };
    let mut planner = InformationPlanner::new(MODEL, Default::default(), 20, 15);
    b.bench_local(|| divan::black_box(planner.plan(&prob, &targets, None, &[])));
}

/// Twenty thin walls in two broken lines 42 m either side of the main robot's path (12 m
/// pieces with 3 m gaps from x = 0 to 150), each within a horizon's reach of it.
fn broken_walls(clearance: f64) -> std::sync::Arc<swarm_common::map::Geometry> {
    use swarm_common::map::{Geometry, Shape};
    let shapes = [42.0, -42.0]
        .iter()
        .flat_map(|&y| {
            (0..10).map(move |i| {
                let x = 15.0 * i as f64;
                Shape::wall(Vec2::new(x, y), Vec2::new(x + 12.0, y), 0.3).expect("a wall of positive length")
            })
        })
        .collect();
    std::sync::Arc::new(Geometry { shapes, clearance })
}

/// `mpc_warm_obstacles` with the twenty walls of `broken_walls` as well.
#[divan::bench(args = [1, 10])]
fn mpc_warm_obstacles_walls(b: Bencher, n: usize) {
    warm_crowd_solve(b, n, broken_walls(1.0));
}

/// `observer_plan_obstacles` behind the twenty walls of `broken_walls`, which hide the
/// obstacles from the observer (at y = 50) but through their gaps: occlusion on.
#[divan::bench(args = [1, 10])]
fn observer_plan_obstacles_walls(b: Bencher, n: usize) {
    let (obstacle, others) = crowd(n, 0);
    let targets = crowd_hypotheses(&obstacle, &others);
    let prob = MpcProblem {
        position: Vec2::new(110.0, 50.0),
        velocity: Vec2::zeros(),
        obstacle,
        others,
        map: broken_walls(1.0),
        ..case4_problem()
    };
    let fov = swarm_common::sensor::FieldOfView { range_m: 0.0, occlusion: true };
    let mut planner = InformationPlanner::new(MODEL, fov, 20, 15);
    b.bench_local(|| divan::black_box(planner.plan(&prob, &targets, None, &[])));
}

/// One robot's tracker (unlabelled readings) fed, per step, the scans of 8 robots on a 60 m
/// ring round 10 obstacles spread over 80 m, each obstacle detected with p_D = 0.9 and 5
/// false readings per scan on average: the tracker after `steps` such steps, and the step's scans.
fn tracker_in_clutter(
    steps: u64,
) -> (swarm_agent::tracker::MultiTargetTracker, Vec<swarm_agent::tracker::Scan>, rand_chacha::ChaCha8Rng) {
    use rand::RngExt;
    use swarm_agent::tracker::{MultiTargetTracker, Scan};
    use swarm_common::sensor::{Detection, FieldOfView};
    let detection = Detection { labelled: false, probability: 0.9, clutter_rate: 5.0 };
    let fov = FieldOfView { range_m: 100.0, occlusion: false };
    let obstacles: Vec<Vec2> =
        (0..10).map(|j| Vec2::new(8.0 * j as f64 - 36.0, 10.0 * ((j % 3) as f64 - 1.0))).collect();
    let sensors: Vec<Vec2> = (0..8)
        .map(|i| {
            let th = i as f64 * std::f64::consts::TAU / 8.0;
            Vec2::new(60.0 * cos(th), 60.0 * sin(th))
        })
        .collect();
    let mut rng = stream(9, Purpose::SensorNoise, 0);
    let scans = |step: u64, rng: &mut rand_chacha::ChaCha8Rng| -> Vec<Scan> {
        sensors
            .iter()
            .enumerate()
            .map(|(i, &s)| {
                let mut readings: Vec<Measurement> = Vec::new();
                let at = [s.x, s.y];
                let reading = |value: [f64; 2]| Measurement {
                    step,
                    sender: i as u32,
                    sensor_position: at,
                    value,
                    ..Default::default()
                };
                for o in &obstacles {
                    if rng.random::<f64>() < detection.probability {
                        let (a, b): (f64, f64) = (
                            rng.sample(swarm_common::rng::StandardNormal),
                            rng.sample(swarm_common::rng::StandardNormal),
                        );
                        readings.push(reading(MODEL.sample(s, *o, a, b)));
                    }
                }
                let n = rand::distr::Distribution::sample(
                    &swarm_common::rng::Poisson::new(detection.clutter_rate).unwrap(),
                    rng,
                ) as usize;
                for _ in 0..n {
                    readings.push(reading(Detection::draw_clutter(MODEL.kind, &fov, s, rng)));
                }
                Scan { readings, sensor: s, model: MODEL, detection, fov, lag: 0 }
            })
            .collect()
    };
    let settings = swarm_common::config::Tracker::default();
    let map = std::sync::Arc::new(swarm_common::map::Geometry::default());
    let mut t = MultiTargetTracker::new(settings, filter_settings(2000), 10, 1, 0, map);
    for step in 0..steps {
        t.predict(0.1);
        for scan in scans(step, &mut rng) {
            t.update(&scan, 0.1);
        }
        t.manage();
        t.resample_if_needed();
    }
    let last = scans(steps, &mut rng);
    (t, last, rng)
}

/// `tracker_in_clutter`'s step after 10 steps: predict, the 8 scans, track management and
/// resampling (each sample from a copy of the same state, handed back so that dropping the copy,
/// which a run never does, is not timed: it was 1.2 of 8.9 ms).
#[divan::bench]
fn tracker_step_10_obstacles_clutter_5_8_robots(b: Bencher) {
    let (t, scans, _) = tracker_in_clutter(10);
    assert!(t.confirmed().count() >= 8, "{} confirmed", t.confirmed().count());
    b.with_inputs(|| t.clone()).bench_local_values(|mut t| {
        t.predict(0.1);
        for scan in &scans {
            t.update(scan, 0.1);
        }
        t.manage();
        t.resample_if_needed();
        divan::black_box(t.tracks().len());
        t
    });
}
