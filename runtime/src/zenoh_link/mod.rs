//! Zenoh transport between hosts: the world process is a Zenoh router that
//! listens on an explicit endpoint; each robot process is a Zenoh client
//! that connects to it. Multicast scouting and gossip are off, so two runs
//! never see each other; every key of a run starts with `swarm/<key>/`, the
//! run's key.
//!
//! | key | pattern | what |
//! |---|---|---|
//! | `swarm/<key>/join/<id>` | query (world's queryable) | a robot asks to join with its program version; the reply is the resolved scenario (TOML) and the robot's secret ([`JoinReply`]), or why it is refused ([`JoinRefusal`]) |
//! | `swarm/<key>/alive/<id>` | liveliness token | held by robot `id` while its process lives: its loss is seen at once |
//! | `swarm/<key>/group/<id>` | query (world's queryable) | robot `id`, after its hello, asks for the run's secret (its readings and plans are sealed with it) |
//! | `swarm/<key>/input/<id>` | pub-sub | world -> robot `id`: [`RobotInput`] |
//! | `swarm/<key>/meas/<id>` | pub-sub | robot `id` -> every robot: its [`Readings`] |
//! | `swarm/<key>/plan/<id>` | pub-sub | robot `id` -> every robot: its [`Plan`] |
//! | `swarm/<key>/control/<id>` | pub-sub | robot `id` -> world: its [`Control`] (a hello first) |
//! | `swarm/<key>/report/<id>` | query (world's queryable) | robot `id`'s end-of-episode report, acknowledged |
//! | `swarm/<key>/peers/<id>` | pub-sub | world -> external robot `id`: the peers' readings its links delivered this step ([`Delivery`](crate::wire::Delivery)) |
//!
//! The whole protocol, for writing a robot in another language, is in
//! `docs/protocol.md`; `python/` holds a client that uses nothing of this code.
//!
//! Messages travel as [`crate::wire`] bytes, reliably and in order (the
//! publishers block rather than drop), each sealed ([`seal`]): controls,
//! reports and inputs with the secret of the robot that joined, readings and
//! plans with the run's secret that only robots that joined get. What a
//! stranger publishes on a run's keys is dropped and counted, never applied
//! and never fatal. Every wait blocks on a channel with a
//! timeout; nothing spins. The lockstep is the same as over iceoryx2: the
//! world releases a step when every live robot's control of the previous one
//! has arrived, and a robot fuses a step when every live peer's measurement
//! of it has arrived, so the trajectory is byte-identical to one process.

use crate::link::{Gathered, RobotLink, Stall, WorldLink};
use crate::wire::Wire;
use std::collections::BTreeMap;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use swarm_common::messages::{Control, HELLO_STEP, Plan, Readings, RobotInput, StepInput};
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

mod robot;
pub mod seal;
mod world;

pub use robot::ZenohRobot;
use seal::{Opener, Rejected, Rejections, Sealer, Secret};
use world::WorldEvent;
pub use world::{JOIN_GRACE, JoinRefusal, JoinReply, ZenohWorld};

/// Zenoh transport failures.
#[derive(Debug, thiserror::Error)]
pub enum ZenohError {
    /// A Zenoh call failed.
    #[error("zenoh {what}: {detail}")]
    Zenoh {
        /// What was attempted.
        what: String,
        /// Zenoh's error.
        detail: String,
    },
    /// The world refused this robot.
    #[error("the world refused robot {id}: {why}")]
    Refused {
        /// The robot.
        id: u32,
        /// The world's reason.
        why: String,
    },
    /// Nothing arrived in time.
    #[error("{0}")]
    Timeout(String),
    /// A robot's process or host went away.
    #[error("{0}")]
    Gone(String),
}

fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> ZenohError {
    let what = what.into();
    move |e| ZenohError::Zenoh { what, detail: e.to_string() }
}

/// Where the world listens and robots connect, and the run's key.
#[derive(Debug, Clone)]
pub struct Endpoint {
    /// A Zenoh locator, e.g. `tcp/127.0.0.1:7447`, or `quic/host:7447` with [`Endpoint::tls`].
    pub locator: String,
    /// The run's key: only robots that give it may join.
    pub key: String,
    /// TLS files, for a `quic/` locator.
    pub tls: Tls,
    /// Zenoh's user/password authentication, the run key as the password: a
    /// session that does not give it is refused when it opens, before it can
    /// publish, subscribe or query anything.
    pub auth: bool,
}

/// The user name every session of a run authenticates as (`--auth`); the run key is the password.
pub const AUTH_USER: &str = "swarm";

/// The PEM files of a link secured by TLS 1.3 (Zenoh's QUIC link): the world's
/// certificate and private key (it listens), or the certificate authority a
/// robot checks the world's certificate against. (Zenoh 1.10's `tls/` link is
/// not used: it reads and writes one rustls stream from two tasks through an
/// `UnsafeCell`, eclipse-zenoh/zenoh#2557, and here dropped links a few seconds
/// into most runs. QUIC's send and receive streams are separate objects.)
#[derive(Debug, Clone, Default)]
pub struct Tls {
    /// The world's certificate chain (PEM).
    pub certificate: Option<String>,
    /// The world's private key (PEM).
    pub private_key: Option<String>,
    /// The authority that signed the world's certificate (PEM), for robots.
    pub root_ca: Option<String>,
}

impl Endpoint {
    /// Whether the locator asks for TLS (a `quic/` link).
    pub fn is_tls(&self) -> bool {
        self.locator.starts_with("quic/")
    }

    /// Why this endpoint's locator cannot be used, if it cannot: only `tcp/`
    /// and `quic/` links are built in.
    pub fn unsupported(&self) -> Option<String> {
        let l = &self.locator;
        if l.starts_with("tcp/") || l.starts_with("quic/") {
            return None;
        }
        Some(match l.starts_with("tls/") {
            true => format!(
                "{l}: Zenoh's tls/ link is not built in (Zenoh 1.10's TLS link drops links under load, eclipse-zenoh/zenoh#2557); use quic/{} with the same certificate files: TLS 1.3 over UDP",
                &l[4..]
            ),
            false => format!("{l}: expected tcp/HOST:PORT, or quic/HOST:PORT for TLS"),
        })
    }
}

/// A run key must be a plain word: letters, digits, `-` and `_` (it is part of every key expression).
pub fn valid_key(key: &str) -> bool {
    !key.is_empty() && key.len() <= 64 && key.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// The file of users and passwords a world with `--auth` checks sessions
/// against (Zenoh reads it when the session opens); removed on drop.
struct Dictionary(std::path::PathBuf);

impl Dictionary {
    fn write(key: &str) -> Result<Self, ZenohError> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let path = std::env::temp_dir().join(format!("swarm-auth-{}-{key}", std::process::id()));
        let fail = |e: std::io::Error| ZenohError::Zenoh {
            what: format!("writing {}", path.display()),
            detail: e.to_string(),
        };
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(0o600)
            .open(&path)
            .map_err(fail)?;
        writeln!(f, "{AUTH_USER}:{key}").map_err(fail)?;
        Ok(Dictionary(path))
    }
}

impl Drop for Dictionary {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Opens a Zenoh session of `mode` for `endpoint` (the world listens, a robot connects).
fn open_session(mode: &str, endpoint: &Endpoint) -> Result<Session, ZenohError> {
    let listen = mode == "router";
    let (l, c) = if listen { (Some(endpoint.locator.as_str()), None) } else { (None, Some(endpoint.locator.as_str())) };
    let mut cfg = config(mode, l, c, &endpoint.tls)?;
    let set =
        |cfg: &mut zenoh::Config, k: &str, v: String| cfg.insert_json5(k, &v).map_err(zerr(format!("config {k}")));
    let mut dictionary = None;
    if endpoint.auth {
        set(&mut cfg, "transport/auth/usrpwd/user", format!("{AUTH_USER:?}"))?;
        set(&mut cfg, "transport/auth/usrpwd/password", format!("{:?}", endpoint.key))?;
        if listen {
            let d = Dictionary::write(&endpoint.key)?;
            set(&mut cfg, "transport/auth/usrpwd/dictionary_file", format!("{:?}", d.0.display().to_string()))?;
            dictionary = Some(d);
        }
    }
    let what = match listen {
        true => format!("listening on {}", endpoint.locator),
        false => format!("connecting to the world at {}", endpoint.locator),
    };
    let session = zenoh::open(cfg).wait().map_err(zerr(what));
    drop(dictionary);
    session
}

/// A Zenoh configuration with explicit endpoints only: no multicast scouting, no gossip.
fn config(mode: &str, listen: Option<&str>, connect: Option<&str>, tls: &Tls) -> Result<zenoh::Config, ZenohError> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).map_err(zerr(format!("config {k}")));
    set(&mut c, "mode", format!("{mode:?}"))?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "listen/endpoints", serde_list(listen))?;
    set(&mut c, "connect/endpoints", serde_list(connect))?;
    if connect.is_some() {
        // A robot may start before the world listens: keep trying for a while (ms).
        set(&mut c, "connect/timeout_ms", "30000".into())?;
    }
    // The admin space and timestamps are not needed.
    set(&mut c, "adminspace/enabled", "false".into())?;
    for (key, file) in [
        ("listen_certificate", &tls.certificate),
        ("listen_private_key", &tls.private_key),
        ("root_ca_certificate", &tls.root_ca),
    ] {
        if let Some(f) = file {
            set(&mut c, &format!("transport/link/tls/{key}"), format!("{f:?}"))?;
        }
    }
    Ok(c)
}

/// A QUIC locator with one stream per link. With a stream per priority (Zenoh's
/// `multistream=auto`), a key's declaration and the data that uses it can
/// arrive out of order ("Route data with unknown scope"), and no robot joins.
fn one_stream(e: &str) -> String {
    match e.starts_with("quic/") && !e.contains("multistream=") {
        true => format!("{e}{}multistream=0", if e.contains('?') { '&' } else { '?' }),
        false => e.to_string(),
    }
}

fn serde_list(e: Option<&str>) -> String {
    match e.map(one_stream) {
        Some(e) => format!("[{e:?}]"),
        None => "[]".into(),
    }
}

/// A subscriber on `key` (`.../<id>` keys) that hands each sample's robot id and bytes to `tx` as `event`.
fn forward_by_id(
    session: &Session,
    key: String,
    tx: &Sender<WorldEvent>,
    event: fn(u32, Vec<u8>) -> WorldEvent,
) -> Result<zenoh::pubsub::Subscriber<()>, ZenohError> {
    let t = tx.clone();
    session
        .declare_subscriber(key.clone())
        .callback(move |s| {
            if let Some(id) = id_of(s.key_expr().as_str()) {
                let _ = t.send(event(id, s.payload().to_bytes().to_vec()));
            }
        })
        .wait()
        .map_err(zerr(format!("subscriber {key}")))
}

/// The robot id at the end of a key expression `.../<id>`.
fn id_of(key: &str) -> Option<u32> {
    key.rsplit('/').next()?.parse().ok()
}

/// The version of the protocol between the world and its robots
/// (`docs/protocol.md`): its keys, its join, its seals and its message layouts.
/// A robot that speaks another is refused by name when it joins.
pub const PROTOCOL: u32 = 1;

/// What a robot says when it asks to join.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JoinRequest {
    /// Its program version (e.g. `0.1.0`).
    pub version: String,
    /// Its source revision (a git hash, or `unknown`).
    pub revision: String,
    /// The protocol it speaks ([`PROTOCOL`]; 0 when it does not say).
    #[serde(default)]
    pub protocol: u32,
}

impl JoinRequest {
    /// A robot of program `version` at `revision`, speaking this build's [`PROTOCOL`].
    pub fn new(version: impl Into<String>, revision: impl Into<String>) -> Self {
        JoinRequest { version: version.into(), revision: revision.into(), protocol: PROTOCOL }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_plain_words() {
        assert!(valid_key("a1-B_2"));
        for bad in ["", "a/b", "a*", "a b", "$x", &"k".repeat(65)] {
            assert!(!valid_key(bad), "{bad:?}");
        }
    }
}
