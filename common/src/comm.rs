//! Simulated communication imperfections on the measurement broadcast.
//!
//! Every directed link (sender -> receiver) has a [`LinkModel`] drawing from
//! its own seeded stream, so faults never shift sensor-noise or filter
//! randomness, and the same seed gives the same fault pattern. Delays are in
//! simulation steps, never wall time. The model is applied by the receiver
//! ([`Inbox`]), so it behaves identically in one process or many.

use crate::config::{Comm, JitterKind, LinkParams};
use crate::messages::{LinkCounters, MAX_ROBOTS, Measurement};
use crate::rng::{Purpose, stream};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

/// Fault model of one directed link.
#[derive(Debug, Clone)]
pub struct LinkModel {
    params: LinkParams,
    rng: ChaCha8Rng,
    /// Gilbert-Elliott channel state: true while in the bad (bursty) state.
    bad: bool,
}

/// Stream id of the link `from -> to`.
fn link_index(from: u32, to: u32) -> u64 {
    from as u64 * MAX_ROBOTS as u64 + to as u64
}

impl LinkModel {
    /// The model of link `from -> to` of a run with `seed`.
    pub fn new(params: LinkParams, seed: u64, from: u32, to: u32) -> Self {
        LinkModel { params, rng: stream(seed, Purpose::LinkFaults, link_index(from, to)), bad: false }
    }

    /// Decides the fate of one message sent over `distance_m` metres:
    /// `None` when lost, otherwise its delay in steps. Always draws the same
    /// number of random numbers, so one outcome never shifts the next draws.
    pub fn transmit(&mut self, distance_m: f64) -> Option<u64> {
        let p = &self.params;
        let (u_state, u_loss, u_delay): (f64, f64, f64) = (self.rng.random(), self.rng.random(), self.rng.random());
        if p.burst {
            self.bad = if self.bad { u_state >= p.burst_exit } else { u_state < p.burst_enter };
        }
        let mut loss = if p.burst && self.bad { p.burst_loss } else { p.drop_probability };
        loss = (loss + p.loss_per_100m * distance_m / 100.0).min(1.0);
        if (p.range_m > 0.0 && distance_m > p.range_m) || u_loss < loss {
            return None;
        }
        let extra = match p.jitter {
            JitterKind::None => 0,
            // Uniform on 0..=jitter_steps.
            JitterKind::Uniform => (u_delay * (p.jitter_steps.floor() + 1.0)).floor() as u64,
            // Geometric with mean jitter_steps: P(k) = q (1-q)^k, q = 1 / (1 + mean).
            JitterKind::Geometric => {
                let q = 1.0 / (1.0 + p.jitter_steps);
                if q >= 1.0 { 0 } else { ((1.0 - u_delay).ln() / (1.0 - q).ln()).floor() as u64 }
            }
        };
        Some(p.delay_steps.saturating_add(extra))
    }
}

/// A robot's receiving end: applies each incoming link's model and holds
/// delayed messages until their delivery step.
#[derive(Debug, Clone)]
pub struct Inbox {
    me: u32,
    links: Vec<LinkModel>,
    queue: Vec<(u64, Measurement)>,
    max_lag: u64,
    counters: [LinkCounters; MAX_ROBOTS],
}

impl Inbox {
    /// The inbox of robot `me` in a run of `robots` robots.
    pub fn new(comm: &Comm, seed: u64, me: u32, robots: usize) -> Self {
        let links = (0..robots as u32).map(|from| LinkModel::new(comm.link_params(from, me), seed, from, me)).collect();
        Inbox {
            me,
            links,
            queue: Vec::new(),
            max_lag: comm.max_lag_steps,
            counters: [LinkCounters::default(); MAX_ROBOTS],
        }
    }

    /// Offers this step's broadcasts (the receiver is at `position`) and returns
    /// every message due now, ordered by (step taken, sender). Messages older
    /// than the lag window are discarded and counted as too late.
    pub fn receive(&mut self, step: u64, position: [f64; 2], broadcasts: &[Measurement]) -> Vec<Measurement> {
        let mut sorted: Vec<&Measurement> = broadcasts.iter().filter(|m| m.sender != self.me).collect();
        sorted.sort_by_key(|m| m.sender);
        for m in sorted {
            let from = m.sender as usize;
            if from >= self.links.len() {
                continue;
            }
            let d =
                ((m.sensor_position[0] - position[0]).powi(2) + (m.sensor_position[1] - position[1]).powi(2)).sqrt();
            self.counters[from].sent += 1;
            match self.links[from].transmit(d) {
                None => self.counters[from].dropped += 1,
                Some(delay) => self.queue.push((m.step.saturating_add(delay), *m)),
            }
        }
        let mut due = Vec::new();
        let max_lag = self.max_lag;
        let counters = &mut self.counters;
        self.queue.retain(|(at, m)| {
            if *at > step {
                return true;
            }
            let c = &mut counters[m.sender as usize];
            let lag = step - m.step;
            if lag > max_lag {
                c.too_late += 1;
            } else {
                c.delivered += 1;
                c.delay_sum += lag;
                if lag > 0 {
                    c.delayed += 1;
                }
                due.push(*m);
            }
            false
        });
        due.sort_by_key(|m| (m.step, m.sender));
        due
    }

    /// Cumulative counters of every incoming link, indexed by sender.
    pub fn counters(&self) -> [LinkCounters; MAX_ROBOTS] {
        self.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> LinkParams {
        LinkParams::default()
    }

    fn run(p: LinkParams, n: usize, distance: f64) -> Vec<Option<u64>> {
        let mut l = LinkModel::new(p, 42, 1, 0);
        (0..n).map(|_| l.transmit(distance)).collect()
    }

    /// Five standard errors of a proportion: generous enough never to flake, tight enough to catch a wrong model.
    fn tol(p: f64, n: usize) -> f64 {
        5.0 * (p * (1.0 - p) / n as f64).sqrt()
    }

    #[test]
    fn ideal_link_delivers_everything_at_once() {
        assert!(run(params(), 1000, 50.0).iter().all(|o| *o == Some(0)));
    }

    #[test]
    fn bernoulli_loss_matches_its_probability() {
        let n = 20000;
        for p in [0.2, 0.5, 0.8] {
            let lost =
                run(LinkParams { drop_probability: p, ..params() }, n, 10.0).iter().filter(|o| o.is_none()).count();
            let rate = lost as f64 / n as f64;
            assert!((rate - p).abs() < tol(p, n), "p {p}: measured {rate}");
        }
    }

    #[test]
    fn gilbert_elliott_matches_stationary_loss_and_burst_length() {
        let n = 50000;
        let (enter, exit, loss_bad) = (0.05, 0.25, 0.9);
        let p = LinkParams { burst: true, burst_enter: enter, burst_exit: exit, burst_loss: loss_bad, ..params() };
        let out = run(p, n, 0.0);
        // Stationary bad fraction enter / (enter + exit); loss only in the bad state.
        let expected = enter / (enter + exit) * loss_bad;
        let rate = out.iter().filter(|o| o.is_none()).count() as f64 / n as f64;
        // Bursts are correlated, so allow a wider margin than for independent draws.
        assert!((rate - expected).abs() < 3.0 * tol(expected, n), "{rate} vs {expected}");
        // Losses come in runs: mean run length well above the independent-loss value 1 / (1 - rate).
        let mut runs = Vec::new();
        let mut cur = 0;
        for o in &out {
            if o.is_none() {
                cur += 1;
            } else if cur > 0 {
                runs.push(cur);
                cur = 0;
            }
        }
        let mean_run = runs.iter().sum::<usize>() as f64 / runs.len() as f64;
        assert!(mean_run > 2.0 / (1.0 - rate), "mean loss run {mean_run}");
    }

    #[test]
    fn distance_loss_and_range_cutoff() {
        let n = 20000;
        let p = LinkParams { loss_per_100m: 0.5, range_m: 150.0, ..params() };
        let near = run(p.clone(), n, 20.0).iter().filter(|o| o.is_none()).count() as f64 / n as f64;
        let far = run(p.clone(), n, 100.0).iter().filter(|o| o.is_none()).count() as f64 / n as f64;
        assert!((near - 0.1).abs() < tol(0.1, n) && (far - 0.5).abs() < tol(0.5, n), "{near} {far}");
        assert!(run(p, 100, 151.0).iter().all(|o| o.is_none()));
    }

    #[test]
    fn delay_models_match_their_parameters() {
        let n = 20000;
        let fixed = run(LinkParams { delay_steps: 3, ..params() }, 100, 0.0);
        assert!(fixed.iter().all(|o| *o == Some(3)));
        let uni =
            run(LinkParams { delay_steps: 1, jitter: JitterKind::Uniform, jitter_steps: 4.0, ..params() }, n, 0.0);
        let d: Vec<f64> = uni.iter().map(|o| o.unwrap() as f64).collect();
        let mean = d.iter().sum::<f64>() / n as f64;
        // 1 + U{0..4}: mean 3, variance 2.
        assert!((mean - 3.0).abs() < 5.0 * (2.0 / n as f64).sqrt(), "{mean}");
        assert!(d.iter().all(|&x| (1.0..=5.0).contains(&x)));
        let geo = run(LinkParams { jitter: JitterKind::Geometric, jitter_steps: 2.0, ..params() }, n, 0.0);
        let g: Vec<f64> = geo.iter().map(|o| o.unwrap() as f64).collect();
        let mean = g.iter().sum::<f64>() / n as f64;
        // Geometric with mean 2: variance m (1 + m) = 6.
        assert!((mean - 2.0).abs() < 5.0 * (6.0 / n as f64).sqrt(), "{mean}");
    }

    #[test]
    fn same_seed_same_faults_other_link_other_faults() {
        let p = LinkParams { drop_probability: 0.5, jitter: JitterKind::Uniform, jitter_steps: 3.0, ..params() };
        let a = run(p.clone(), 500, 0.0);
        assert_eq!(a, run(p.clone(), 500, 0.0));
        let mut other = LinkModel::new(p, 42, 2, 0);
        let b: Vec<_> = (0..500).map(|_| other.transmit(0.0)).collect();
        assert_ne!(a, b);
    }

    #[test]
    fn inbox_delays_reorders_and_discards_too_late() {
        let mut comm = Comm { max_lag_steps: 2, ..Comm::default() };
        comm.links.push(crate::config::LinkOverride { from: 1, to: 0, delay_steps: Some(3), ..Default::default() });
        comm.links.push(crate::config::LinkOverride { from: 2, to: 0, delay_steps: Some(1), ..Default::default() });
        let mut inbox = Inbox::new(&comm, 0, 0, 3);
        let m = |step, sender| Measurement { step, sender, ..Default::default() };
        let mut got = Vec::new();
        for step in 0..6 {
            let due = inbox.receive(step, [0.0, 0.0], &[m(step, 0), m(step, 1), m(step, 2)]);
            got.push(due.iter().map(|x| (x.step, x.sender)).collect::<Vec<_>>());
        }
        // Link 2 -> 0 arrives one step late; link 1 -> 0 three steps late = beyond the lag window.
        assert_eq!(got[0], vec![]);
        assert_eq!(got[1], vec![(0, 2)]);
        assert_eq!(got[5], vec![(4, 2)]);
        let c = inbox.counters();
        assert_eq!((c[1].sent, c[1].delivered, c[1].too_late), (6, 0, 3));
        assert_eq!((c[2].sent, c[2].delivered, c[2].delayed, c[2].delay_sum), (6, 5, 5, 5));
        assert_eq!(c[0].sent, 0, "own measurements bypass the inbox");
    }
}
