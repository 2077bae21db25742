//! Lockstep barrier round trip over real iceoryx2 shared memory, and over
//! Zenoh on loopback TCP (each robot its own Zenoh session, as between
//! hosts): the world publishes inputs, every participant broadcasts a
//! measurement, gathers its peers', and returns a control the world gathers.
//! One iteration = one step, without any compute.
#![allow(missing_docs)]

use divan::Bencher;
use std::time::Duration;
use swarm_common::messages::{Control, Plan, RobotInput, StepInput};
use swarm_runtime::ipc::{LockstepBarrier, RobotPorts, RunId, WorldPorts};

fn main() {
    divan::main();
}

/// Every participant's input of `step`, carrying its own measurement.
fn inputs(participants: usize, step: u64) -> Vec<StepInput> {
    (0..participants as u32)
        .map(|robot| {
            let mut i = StepInput { step, robot, ..StepInput::default() };
            i.readings.step = step;
            i.readings.sender = robot;
            i
        })
        .collect()
}

fn barrier() -> LockstepBarrier {
    LockstepBarrier { timeout: Duration::from_secs(10), abort: None }
}

#[divan::bench(args = [1, 3, 4, 8, 16, 32, 64, 128], sample_count = 100)]
fn barrier_round_trip(b: Bencher, participants: usize) {
    let run = RunId::unique();
    let mut world = WorldPorts::open(&run, participants, barrier()).unwrap();
    let threads: Vec<_> = (0..participants as u32)
        .map(|id| {
            let run = run.clone();
            std::thread::spawn(move || {
                let mut ports = RobotPorts::open(&run, id, participants, false, barrier()).unwrap();
                while let RobotInput::Step(input) = ports.next_input().unwrap() {
                    ports.broadcast(input.readings).unwrap();
                    ports.gather_measurements(input.step).unwrap();
                    let c = Control { step: input.step, robot: id, ..Control::default() };
                    ports.send_control(c, Plan::default()).unwrap();
                }
            })
        })
        .collect();
    world.wait_for_robots().unwrap();
    let mut step = 0u64;
    b.bench_local(|| {
        world.send_inputs(&inputs(participants, step)).unwrap();
        world.gather_controls(step).unwrap();
        step += 1;
    });
    world.end_episode(step).unwrap();
    for t in threads {
        t.join().unwrap();
    }
    drop(world);
    run.remove_all();
}

#[divan::bench(args = [1, 3, 8, 32], sample_count = 100)]
fn zenoh_round_trip(b: Bencher, participants: usize) {
    use swarm_runtime::link::{RobotLink, WorldLink};
    use swarm_runtime::zenoh_link::{Endpoint, JoinRequest, ZenohRobot, ZenohWorld};
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = Endpoint {
        locator: format!("tcp/127.0.0.1:{port}"),
        key: "bench".into(),
        tls: Default::default(),
        auth: false,
    };
    let program = JoinRequest::new("bench", "bench");
    let timeout = Duration::from_secs(10);
    let mut world =
        ZenohWorld::open(&endpoint, participants, String::new(), program.clone(), timeout, Duration::from_secs(60))
            .unwrap();
    let threads: Vec<_> = (0..participants as u32)
        .map(|id| {
            let (endpoint, program) = (endpoint.clone(), program.clone());
            std::thread::spawn(move || {
                let (mut ports, _) = ZenohRobot::join(&endpoint, id, &program, Duration::from_secs(60), |_| {
                    Ok((participants, timeout, false))
                })
                .unwrap();
                while let RobotInput::Step(input) = ports.next_input().unwrap() {
                    ports.broadcast(input.readings).unwrap();
                    ports.gather_measurements(input.step).unwrap();
                    let c = Control { step: input.step, robot: id, ..Control::default() };
                    ports.send_control(c, Plan::default()).unwrap();
                }
                ports.close();
            })
        })
        .collect();
    world.wait_for_robots().unwrap();
    let mut step = 0u64;
    b.bench_local(|| {
        world.send_inputs(&inputs(participants, step)).unwrap();
        world.gather_controls(step).unwrap().all().unwrap();
        step += 1;
    });
    world.end_episode(step).unwrap();
    for t in threads {
        t.join().unwrap();
    }
    world.close();
}
