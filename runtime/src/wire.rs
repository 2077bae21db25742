//! The messages as bytes, for transports that cross a network: every field
//! little-endian in declaration order, floats by their bits (so a value
//! arrives exactly as it left), a plan with only its `len` positions.
//! Decoding checks lengths and tags and returns `None` on anything else.

use swarm_common::messages::{
    Control, MAX_HORIZON, MAX_OBSTACLES, ObstacleEstimate, Plan, Readings, RobotInput, Sighting, StepInput,
};

/// A message that travels as bytes.
pub trait Wire: Sized {
    /// Appends the message's bytes to `out`.
    fn encode(&self, out: &mut Vec<u8>);
    /// Reads one message from the front of `buf`, advancing it.
    fn decode(buf: &mut &[u8]) -> Option<Self>;

    /// The message's bytes.
    fn to_bytes(&self) -> Vec<u8> {
        let mut v = Vec::new();
        self.encode(&mut v);
        v
    }

    /// The message of exactly `bytes` (`None` if malformed or followed by more).
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        let mut b = bytes;
        let m = Self::decode(&mut b)?;
        b.is_empty().then_some(m)
    }
}

fn take<const N: usize>(buf: &mut &[u8]) -> Option<[u8; N]> {
    let (head, rest) = buf.split_first_chunk::<N>()?;
    *buf = rest;
    Some(*head)
}
fn u32_(buf: &mut &[u8]) -> Option<u32> {
    take::<4>(buf).map(u32::from_le_bytes)
}
fn u64_(buf: &mut &[u8]) -> Option<u64> {
    take::<8>(buf).map(u64::from_le_bytes)
}
fn f64_(buf: &mut &[u8]) -> Option<f64> {
    u64_(buf).map(f64::from_bits)
}
fn f64s<const N: usize>(buf: &mut &[u8]) -> Option<[f64; N]> {
    let mut a = [0.0; N];
    for x in &mut a {
        *x = f64_(buf)?;
    }
    Some(a)
}
fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}
fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}
fn put_f64s(out: &mut Vec<u8>, v: &[f64]) {
    for x in v {
        put_u64(out, x.to_bits());
    }
}

impl Wire for Readings {
    fn encode(&self, out: &mut Vec<u8>) {
        put_u64(out, self.step);
        put_u32(out, self.sender);
        put_u32(out, self.kind);
        put_f64s(out, &self.sensor_position);
        let sightings = self.sightings();
        put_u32(out, sightings.len() as u32);
        for s in sightings {
            put_u32(out, s.obstacle);
            put_f64s(out, &s.value);
        }
    }
    fn decode(buf: &mut &[u8]) -> Option<Self> {
        let mut r = Readings {
            step: u64_(buf)?,
            sender: u32_(buf)?,
            kind: u32_(buf)?,
            sensor_position: f64s(buf)?,
            count: u32_(buf)?,
            ..Readings::default()
        };
        if r.count as usize > MAX_OBSTACLES {
            return None;
        }
        for s in &mut r.sightings[..r.count as usize] {
            *s = Sighting { obstacle: u32_(buf)?, reserved: 0, value: f64s(buf)? };
        }
        Some(r)
    }
}

impl Wire for StepInput {
    fn encode(&self, out: &mut Vec<u8>) {
        put_u64(out, self.step);
        put_u32(out, self.robot);
        put_u32(out, self.reserved);
        put_f64s(out, &self.position);
        put_f64s(out, &self.velocity);
        self.readings.encode(out);
    }
    fn decode(buf: &mut &[u8]) -> Option<Self> {
        Some(StepInput {
            step: u64_(buf)?,
            robot: u32_(buf)?,
            reserved: u32_(buf)?,
            position: f64s(buf)?,
            velocity: f64s(buf)?,
            readings: Readings::decode(buf)?,
        })
    }
}

impl Wire for RobotInput {
    fn encode(&self, out: &mut Vec<u8>) {
        match self {
            RobotInput::Step(s) => {
                out.push(0);
                s.encode(out);
            }
            RobotInput::EndOfEpisode { step } => {
                out.push(1);
                put_u64(out, *step);
            }
            RobotInput::PeerLost { step, robot } => {
                out.push(2);
                put_u64(out, *step);
                put_u32(out, *robot);
            }
        }
    }
    fn decode(buf: &mut &[u8]) -> Option<Self> {
        match take::<1>(buf)?[0] {
            0 => Some(RobotInput::Step(StepInput::decode(buf)?)),
            1 => Some(RobotInput::EndOfEpisode { step: u64_(buf)? }),
            2 => Some(RobotInput::PeerLost { step: u64_(buf)?, robot: u32_(buf)? }),
            _ => None,
        }
    }
}

impl Wire for Control {
    fn encode(&self, out: &mut Vec<u8>) {
        put_u64(out, self.step);
        put_u32(out, self.robot);
        put_u32(out, self.status);
        put_f64s(out, &self.accel);
        put_f64s(out, &self.estimate_mean);
        put_f64s(out, &self.estimate_cov);
        put_u32(out, self.iterations);
        put_u32(out, self.fused);
        put_u32(out, self.passing);
        put_f64s(out, &[self.solve_us, self.filter_us]);
        let more = (self.more as usize).min(MAX_OBSTACLES - 1);
        put_u32(out, more as u32);
        put_u32(out, self.first_unknown);
        for e in &self.estimates[..more] {
            put_f64s(out, &e.mean);
            put_f64s(out, &e.cov);
            put_u32(out, e.seen);
        }
    }
    fn decode(buf: &mut &[u8]) -> Option<Self> {
        let mut c = Control {
            step: u64_(buf)?,
            robot: u32_(buf)?,
            status: u32_(buf)?,
            accel: f64s(buf)?,
            estimate_mean: f64s(buf)?,
            estimate_cov: f64s(buf)?,
            iterations: u32_(buf)?,
            fused: u32_(buf)?,
            passing: u32_(buf)?,
            solve_us: f64_(buf)?,
            filter_us: f64_(buf)?,
            more: u32_(buf)?,
            first_unknown: u32_(buf)?,
            ..Control::default()
        };
        if c.more as usize > MAX_OBSTACLES - 1 {
            return None;
        }
        for e in &mut c.estimates[..c.more as usize] {
            *e = ObstacleEstimate { mean: f64s(buf)?, cov: f64s(buf)?, seen: u32_(buf)?, reserved: 0 };
        }
        Some(c)
    }
}

impl Wire for Plan {
    fn encode(&self, out: &mut Vec<u8>) {
        let len = (self.len as usize).min(MAX_HORIZON);
        put_u64(out, self.step);
        put_u32(out, self.robot);
        put_u32(out, len as u32);
        put_f64s(out, &self.origin);
        for p in &self.positions[..len] {
            put_f64s(out, p);
        }
    }
    fn decode(buf: &mut &[u8]) -> Option<Self> {
        let mut p =
            Plan { step: u64_(buf)?, robot: u32_(buf)?, len: u32_(buf)?, origin: f64s(buf)?, ..Plan::default() };
        if p.len as usize > MAX_HORIZON {
            return None;
        }
        for q in p.positions.iter_mut().take(p.len as usize) {
            *q = f64s(buf)?;
        }
        Some(p)
    }
}

/// The peers' readings a robot's incoming links delivered at one step, after
/// the scenario's link faults: what the world hands a robot outside this
/// program (`--external-robots`), which cannot run the fault model itself.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Delivery {
    /// The step they are delivered at.
    pub step: u64,
    /// The readings, ordered by (step taken, sender).
    pub readings: Vec<Readings>,
}

/// More readings than any delivery holds (robots times the lag window, with copies).
const MAX_DELIVERED: usize = 1 << 16;

impl Wire for Delivery {
    fn encode(&self, out: &mut Vec<u8>) {
        put_u64(out, self.step);
        put_u32(out, self.readings.len() as u32);
        for r in &self.readings {
            r.encode(out);
        }
    }
    fn decode(buf: &mut &[u8]) -> Option<Self> {
        let step = u64_(buf)?;
        let n = u32_(buf)? as usize;
        if n > MAX_DELIVERED {
            return None;
        }
        let mut readings = Vec::with_capacity(n.min(256));
        for _ in 0..n {
            readings.push(Readings::decode(buf)?);
        }
        Some(Delivery { step, readings })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<T: Wire + PartialEq + std::fmt::Debug>(m: T) {
        let bytes = m.to_bytes();
        assert_eq!(T::from_bytes(&bytes), Some(m));
        // Truncated or padded bytes are refused, not misread.
        assert_eq!(T::from_bytes(&bytes[..bytes.len() - 1]), None);
        let mut longer = bytes.clone();
        longer.push(0);
        assert_eq!(T::from_bytes(&longer), None);
    }

    #[test]
    fn every_message_arrives_bit_for_bit() {
        let seen = |obstacle, value| swarm_common::messages::Measurement { obstacle, value, ..Default::default() };
        let m = Readings::of(7, 3, 1, [1.5, -0.1], &[seen(0, [f64::MIN_POSITIVE, 1e300]), seen(5, [-0.0, 2.5])]);
        round_trip(m);
        round_trip(Readings::of(7, 3, 1, [1.5, -0.1], &[]));
        let s = StepInput { step: 9, robot: 2, reserved: 0, position: [0.1, 0.2], velocity: [-3.0, 4.0], readings: m };
        round_trip(RobotInput::Step(s));
        round_trip(Delivery { step: 8, readings: vec![m, Readings::of(6, 1, 0, [0.0, 2.0], &[])] });
        round_trip(Delivery::default());
        round_trip(RobotInput::EndOfEpisode { step: u64::MAX });
        round_trip(RobotInput::PeerLost { step: 4, robot: 127 });
        round_trip(Control {
            step: 1,
            robot: 5,
            status: 2,
            accel: [0.3, -0.7],
            estimate_mean: [1.0, 2.0, 3.0, 4.0],
            estimate_cov: [0.5, -0.25, 0.125],
            iterations: 17,
            fused: 3,
            passing: 4,
            solve_us: 123.456,
            filter_us: f64::EPSILON,
            ..Control::default()
        });
        let mut c = Control { more: 2, first_unknown: 1, ..Control::default() };
        c.estimates[1] = ObstacleEstimate { mean: [1.0, -2.0, 0.5, 0.0], cov: [4.0, 0.1, 9.0], seen: 1, reserved: 0 };
        round_trip(c);
        let mut p = Plan { step: 3, robot: 1, len: 20, origin: [5.0, 6.0], ..Plan::default() };
        for (k, q) in p.positions.iter_mut().take(20).enumerate() {
            *q = [k as f64 * 0.1, -(k as f64)];
        }
        round_trip(p);
        assert_eq!(p.to_bytes().len(), 8 + 4 + 4 + 16 + 20 * 16, "a plan carries only its own positions");
    }

    #[test]
    fn unknown_tags_and_long_plans_are_refused() {
        assert_eq!(RobotInput::from_bytes(&[9, 0, 0, 0, 0, 0, 0, 0, 0]), None);
        let mut bytes = Plan::default().to_bytes();
        bytes[12..16].copy_from_slice(&(MAX_HORIZON as u32 + 1).to_le_bytes());
        assert_eq!(Plan::from_bytes(&bytes), None);
        // A reading set or a control claiming more entries than a message holds.
        let mut bytes = Readings::default().to_bytes();
        bytes[32..36].copy_from_slice(&(MAX_OBSTACLES as u32 + 1).to_le_bytes());
        assert_eq!(Readings::from_bytes(&bytes), None);
        let mut bytes = Control::default().to_bytes();
        let at = bytes.len() - 8;
        bytes[at..at + 4].copy_from_slice(&(MAX_OBSTACLES as u32).to_le_bytes());
        assert_eq!(Control::from_bytes(&bytes), None);
    }
}
