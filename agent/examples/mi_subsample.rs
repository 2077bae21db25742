//! Measures the error of the 20-particle MI subsample against larger subsamples.
use swarm_agent::filter::*;
use swarm_agent::info::mutual_information;
use swarm_common::Vec2;
use swarm_common::messages::Measurement;
use swarm_common::rng::*;
use swarm_common::sensor::*;
fn main() {
    let model = SensorModel { kind: SensorKind::Position, sigma_d: 1.0, sigma_b: 10.0 };
    // The scenario defaults' filter; no history needed (no late measurements here).
    let settings = FilterSettings::default();
    // The main robot's filter after a few of its own measurements: elongated across its line of sight.
    let mut f = ParticleFilter::new(settings, 0, stream(1, Purpose::Filter, 0));
    let z = |s: u64, v: [f64; 2]| Measurement {
        step: s,
        sender: 0,
        kind: 0,
        sensor_position: [150.0, 0.0],
        value: v,
        ..Default::default()
    };
    f.initialize(&z(0, [75.0, -20.0]), &model);
    for (s, v) in [(1, [75.3, -17.0]), (2, [74.8, -24.0]), (3, [75.1, -15.0])] {
        f.predict(0.1);
        f.update(&z(s, v), &model);
        f.resample_if_needed();
    }
    for sensor in [Vec2::new(140.0, 0.0), Vec2::new(110.0, 50.0), Vec2::new(75.0, 40.0)] {
        print!("sensor {:?}:", [sensor.x, sensor.y]);
        for m in [20, 50, 200, 1000] {
            let hyp: Vec<Vec2> = f.subsample(m).iter().map(|s| Vec2::new(s[0], s[1])).collect();
            print!("  M={m}: {:.3}", mutual_information(&model, sensor, &hyp).0);
        }
        println!();
    }
}
