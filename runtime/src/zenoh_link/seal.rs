//! Messages bound to the robot that joined. Anyone who can reach the world's
//! endpoint and knows the run's key can publish on the run's keys, and a
//! sample's source information is set by its publisher, so neither proves
//! who sent it. Instead the world hands each robot a fresh secret in the
//! reply to its join query (a reply reaches only the querier), and every
//! message between that robot and the world carries an HMAC-SHA256 tag under
//! it:
//!
//! ```text
//! message bytes (crate::wire) | counter: u64 LE | tag: HMAC-SHA256(secret, key | 0 | counter | message)
//! ```
//!
//! The key (`swarm/<key>/control/3`) is in the tag, so a message cannot be
//! moved to another key; the counter rises with every message on a key, so an
//! old message cannot be played again. Readings and plans, which every peer
//! checks, are sealed with the run's secret instead, which the world hands
//! (sealed with the robot's own) only to a robot whose sealed hello it has
//! seen. What fails a check is dropped and counted ([`Rejections`]), never
//! fatal.

use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::collections::{BTreeMap, BTreeSet};

/// Bytes of a tag.
pub const TAG_BYTES: usize = 32;
/// Bytes a seal adds to a message: the counter and the tag.
pub const SEAL_BYTES: usize = 8 + TAG_BYTES;

/// A robot's secret for one run, shared only by it and the world (and the
/// HMAC keyed with it, ready: keying costs two of SHA-256's blocks, a reading
/// only two more).
#[derive(Clone)]
pub struct Secret([u8; 32], Hmac<Sha256>);

impl PartialEq for Secret {
    fn eq(&self, other: &Self) -> bool {
        self.0 == other.0
    }
}

impl Eq for Secret {}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(..)")
    }
}

impl Secret {
    /// A fresh secret from the operating system's generator (a secret is never
    /// a decision: no output depends on it).
    pub fn fresh() -> Result<Self, getrandom::Error> {
        let mut b = [0u8; 32];
        getrandom::fill(&mut b)?;
        Ok(Secret::of(b))
    }

    fn of(b: [u8; 32]) -> Self {
        Secret(b, <Hmac<Sha256> as Mac>::new_from_slice(&b).expect("HMAC takes a key of any length"))
    }

    /// As 64 lowercase hex digits, for the join reply.
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// From 64 hex digits.
    pub fn from_hex(s: &str) -> Option<Self> {
        if s.len() != 64 || !s.is_ascii() {
            return None;
        }
        let mut b = [0u8; 32];
        for (i, x) in b.iter_mut().enumerate() {
            *x = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(Secret::of(b))
    }

    fn mac(&self, key: &str, counter: u64) -> Hmac<Sha256> {
        let mut m = self.1.clone();
        m.update(key.as_bytes());
        m.update(&[0]);
        m.update(&counter.to_le_bytes());
        m
    }

    /// `message` sealed for `key` with `counter`.
    pub fn seal(&self, key: &str, counter: u64, mut message: Vec<u8>) -> Vec<u8> {
        let mut m = self.mac(key, counter);
        m.update(&message);
        let tag = m.finalize().into_bytes();
        message.extend_from_slice(&counter.to_le_bytes());
        message.extend_from_slice(&tag);
        message
    }

    /// The message and counter of `bytes` sealed for `key`, if the tag is right
    /// (checked in constant time).
    pub fn open<'a>(&self, key: &str, bytes: &'a [u8]) -> Result<(u64, &'a [u8]), Rejected> {
        let Some(split) = bytes.len().checked_sub(SEAL_BYTES) else { return Err(Rejected::Malformed) };
        let (message, seal) = bytes.split_at(split);
        let (counter, tag) = seal.split_at(8);
        let counter = u64::from_le_bytes(counter.try_into().expect("8 bytes"));
        let mut m = self.mac(key, counter);
        m.update(message);
        m.verify_slice(tag).map_err(|_| Rejected::Unauthenticated)?;
        Ok((counter, message))
    }
}

/// Why a message was dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Rejected {
    /// Not a sealed message of ours, or its contents do not decode, or they
    /// name another robot than the key.
    Malformed,
    /// Its tag is wrong: not sealed by the robot (or the world) that joined.
    Unauthenticated,
    /// Its counter is not above the last one accepted on its key: played again.
    Replayed,
    /// No robot has joined as that id.
    NotJoined,
}

impl Rejected {
    /// The reason as `summary.json` counts it.
    pub fn as_str(self) -> &'static str {
        match self {
            Rejected::Malformed => "malformed",
            Rejected::Unauthenticated => "unauthenticated",
            Rejected::Replayed => "replayed",
            Rejected::NotJoined => "not joined",
        }
    }
}

/// The receiving end of one key: the secret and the last counter accepted.
#[derive(Debug, Clone)]
pub struct Opener {
    secret: Secret,
    last: Option<u64>,
}

impl Opener {
    /// Opens messages sealed with `secret`.
    pub fn new(secret: Secret) -> Self {
        Opener { secret, last: None }
    }

    /// Whether this opener checks with `secret`.
    pub fn is_for(&self, secret: &Secret) -> bool {
        self.secret == *secret
    }

    /// The counter of the last message accepted.
    pub fn last(&self) -> Option<u64> {
        self.last
    }

    /// The message of `bytes` on `key`, if sealed with this secret and newer than the last.
    pub fn open<'a>(&mut self, key: &str, bytes: &'a [u8]) -> Result<&'a [u8], Rejected> {
        let (counter, message) = self.secret.open(key, bytes)?;
        if self.last.is_some_and(|l| counter <= l) {
            return Err(Rejected::Replayed);
        }
        self.last = Some(counter);
        Ok(message)
    }
}

/// The sending end of one key: the secret and the next counter.
#[derive(Debug, Clone)]
pub struct Sealer {
    secret: Secret,
    next: u64,
}

impl Sealer {
    /// Seals messages with `secret`.
    pub fn new(secret: Secret) -> Self {
        Sealer { secret, next: 0 }
    }

    /// Whether this sealer seals with `secret`.
    pub fn is_for(&self, secret: &Secret) -> bool {
        self.secret == *secret
    }

    /// The counter the last sealed message carried.
    pub fn last(&self) -> u64 {
        self.next
    }

    /// `message` sealed for `key` with the next counter.
    pub fn seal(&mut self, key: &str, message: Vec<u8>) -> Vec<u8> {
        self.next += 1;
        self.secret.seal(key, self.next, message)
    }
}

/// Dropped messages, counted by key (relative to the run, `control/0`) and
/// reason, each kind logged once.
#[derive(Debug, Clone, Default)]
pub struct Rejections {
    counts: BTreeMap<String, BTreeMap<String, u64>>,
    logged: BTreeSet<(String, Rejected)>,
}

impl Rejections {
    /// Counts a message on `key` dropped for `why`; the first of its kind is logged.
    pub fn note(&mut self, key: &str, why: Rejected) {
        *self.counts.entry(key.to_string()).or_default().entry(why.as_str().to_string()).or_default() += 1;
        if self.logged.insert((key.to_string(), why)) {
            tracing::warn!("dropped a message on {key}: {} (later ones like it are only counted)", why.as_str());
        }
    }

    /// The counts, as `summary.json`'s `rejected_messages`.
    pub fn counts(&self) -> &BTreeMap<String, BTreeMap<String, u64>> {
        &self.counts
    }

    /// Adds `other`'s counts (a robot's, from its report).
    pub fn merge(
        counts: &mut BTreeMap<String, BTreeMap<String, u64>>,
        other: &BTreeMap<String, BTreeMap<String, u64>>,
    ) {
        for (key, by) in other {
            for (why, n) in by {
                *counts.entry(key.clone()).or_default().entry(why.clone()).or_default() += n;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sealed_message_opens_once_on_its_own_key_with_its_own_secret() {
        let s = Secret::fresh().unwrap();
        let other = Secret::fresh().unwrap();
        assert_ne!(s, other);
        assert_eq!(Secret::from_hex(&s.to_hex()), Some(s.clone()));
        let mut tx = Sealer::new(s.clone());
        let a = tx.seal("swarm/k/control/0", b"hello".to_vec());
        let b = tx.seal("swarm/k/control/0", b"again".to_vec());
        let mut rx = Opener::new(s.clone());
        assert_eq!(rx.open("swarm/k/control/0", &a), Ok(&b"hello"[..]));
        // Played again, or out of order: dropped.
        assert_eq!(rx.open("swarm/k/control/0", &a), Err(Rejected::Replayed));
        assert_eq!(rx.open("swarm/k/control/0", &b), Ok(&b"again"[..]));
        // Another key, another secret, a flipped bit, a short message.
        let mut fresh = Opener::new(s);
        assert_eq!(fresh.open("swarm/k/control/1", &a), Err(Rejected::Unauthenticated));
        assert_eq!(Opener::new(other).open("swarm/k/control/0", &a), Err(Rejected::Unauthenticated));
        let mut flipped = a.clone();
        flipped[0] ^= 1;
        assert_eq!(fresh.open("swarm/k/control/0", &flipped), Err(Rejected::Unauthenticated));
        assert_eq!(fresh.open("swarm/k/control/0", &a[..SEAL_BYTES - 1]), Err(Rejected::Malformed));
        assert!(format!("{:?}", Secret::fresh().unwrap()) == "Secret(..)");
    }

    #[test]
    fn rejections_count_by_key_and_reason() {
        let mut r = Rejections::default();
        r.note("control/0", Rejected::Unauthenticated);
        r.note("control/0", Rejected::Unauthenticated);
        r.note("meas/1", Rejected::Malformed);
        let mut all = r.counts().clone();
        Rejections::merge(&mut all, r.counts());
        assert_eq!(all["control/0"]["unauthenticated"], 4);
        assert_eq!(all["meas/1"]["malformed"], 2);
    }
}
