//! What the integration tests share: the binary under test, scratch
//! directories, summaries without their timing fields, and child processes
//! that are killed and reaped on drop, waited for with a hard timeout.
#![allow(dead_code)] // Each test file uses its own part.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

/// The `swarm` binary of this build.
pub fn swarm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_swarm"))
}

/// A scratch directory `group-<pid>-name` under the temporary directory, removed on drop.
pub fn tmp(group: &str, name: &str) -> swarm::TempDir {
    swarm::TempDir::new(group, name).unwrap()
}

/// A summary without its timing fields (`*_us`, `wall_s`: the only ones that may differ).
pub fn strip_timing(mut v: serde_json::Value) -> serde_json::Value {
    v.as_object_mut().unwrap().retain(|k, _| !k.ends_with("_us") && k != "wall_s");
    v
}

/// `dir/summary.json`.
pub fn summary(dir: &Path) -> serde_json::Value {
    let path = dir.join("summary.json");
    serde_json::from_slice(&std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

/// Processes killed and reaped on drop, whatever the test did.
pub struct Procs(pub Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Waits for `c` at most `limit`; kills it and fails past that.
pub fn wait_output(c: Child, limit: Duration) -> Output {
    let id = c.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(c.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(o) => o.unwrap(),
        Err(_) => {
            let _ = nix::sys::signal::kill(nix::unistd::Pid::from_raw(id as i32), nix::sys::signal::SIGKILL);
            panic!("process {id} did not end within {limit:?}");
        }
    }
}

/// `swarm ARGS --out OUT`, waited for at most 120 s.
pub fn run(args: &[&str], out: &Path) -> Output {
    let c = swarm().args(args).arg("--out").arg(out).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    wait_output(c, Duration::from_secs(120))
}

/// Every file under `dir` (relative path, bytes), sorted, except `logs/` and what `skip` names.
pub fn files(dir: &Path, skip: &[&str]) -> Vec<(PathBuf, Vec<u8>)> {
    fn walk(root: &Path, at: &Path, skip: &[&str], out: &mut Vec<(PathBuf, Vec<u8>)>) {
        for e in std::fs::read_dir(at).unwrap().flatten() {
            let p = e.path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            if rel == Path::new("logs") || skip.iter().any(|s| rel == Path::new(s)) {
                continue;
            }
            if p.is_dir() {
                walk(root, &p, skip, out);
            } else {
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, skip, &mut out);
    out.sort();
    out
}

/// `c` with no input and its output captured, waited for at most `limit` (killed past it).
pub fn quiet(c: &mut Command, limit: Duration) -> std::io::Result<Output> {
    c.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().map(|c| wait_output(c, limit))
}

/// The last three lines a process printed, for an error message.
pub fn tail(o: &Output) -> String {
    let s = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let lines: Vec<&str> = s.trim().lines().collect();
    lines[lines.len().saturating_sub(3)..].join(" / ")
}

/// A Python that has `package` (`name==version`), by `has`: the interpreter named by the
/// environment variable `given`, or a venv `venv` under the target directory, made once
/// with pip and reused while `has` holds. `Err` says why there is none (no python3, no
/// venv module, no network for pip, ...), for the test to skip with.
pub fn python_with(given: &str, venv: &str, package: &str, has: fn(&Path) -> bool) -> Result<PathBuf, String> {
    if let Some(p) = std::env::var_os(given) {
        let p = PathBuf::from(p);
        return match has(&p) {
            true => Ok(p),
            false => Err(format!("{given}={} has no {package}", p.display())),
        };
    }
    let venv = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(venv);
    let py = venv.join("bin").join("python");
    if has(&py) {
        return Ok(py);
    }
    match quiet(Command::new("python3").arg("--version"), Duration::from_secs(30)) {
        Ok(o) if o.status.success() => {}
        _ => return Err(format!("python3 is not available (needed for {package})")),
    }
    let _ = std::fs::remove_dir_all(&venv);
    match quiet(Command::new("python3").args(["-m", "venv"]).arg(&venv), Duration::from_secs(120)) {
        Ok(o) if o.status.success() => {}
        Ok(o) => return Err(format!("python3 -m venv failed (no venv or ensurepip module?): {}", tail(&o))),
        Err(e) => return Err(format!("python3 -m venv: {e}")),
    }
    let pip = ["-m", "pip", "install", "--disable-pip-version-check", "--quiet"];
    match quiet(Command::new(&py).args(pip).arg(package), Duration::from_secs(900)) {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            return Err(format!(
                "pip could not install {package} (no network, or no wheel for this platform?): {}",
                tail(&o)
            ));
        }
        Err(e) => return Err(format!("pip is not available in {}: {e}", venv.display())),
    }
    match has(&py) {
        true => Ok(py),
        false => Err(format!("{package} installed into {} does not import", venv.display())),
    }
}

/// The map of the run in `dir` (its resolved `scenario.toml`) as each shape's vertices, m, as
/// the world's geometry has them.
pub fn map_of(dir: &Path) -> Vec<Vec<(f64, f64)>> {
    let s: swarm_common::config::Scenario =
        toml::from_str(&std::fs::read_to_string(dir.join("scenario.toml")).unwrap()).unwrap();
    swarm_common::map::Geometry::of(&s.map)
        .shapes
        .iter()
        .map(|shape| shape.vertices().iter().map(|v| (v.x, v.y)).collect())
        .collect()
}

/// Two network namespaces joined by a veth pair, as two hosts on one link: the world's at
/// 10.77.0.1, the robots' at 10.77.0.2. Removed (with the pair) on drop.
pub struct TwoHosts([String; 2]);

impl TwoHosts {
    /// None where namespaces cannot be made (no `ip`, or no CAP_NET_ADMIN).
    pub fn new() -> Option<Self> {
        let tag = std::process::id() % 1_000_000;
        let hosts = TwoHosts([format!("swarm-world-{tag}"), format!("swarm-robots-{tag}")]);
        let (a, b) = (format!("sw{tag}a"), format!("sw{tag}b"));
        let [w, r] = &hosts.0;
        let steps: [&[&str]; 10] = [
            &["netns", "add", w],
            &["netns", "add", r],
            &["link", "add", &a, "type", "veth", "peer", "name", &b],
            &["link", "set", &a, "netns", w],
            &["link", "set", &b, "netns", r],
            &["-n", w, "addr", "add", "10.77.0.1/24", "dev", &a],
            &["-n", r, "addr", "add", "10.77.0.2/24", "dev", &b],
            &["-n", w, "link", "set", &a, "up"],
            &["-n", r, "link", "set", &b, "up"],
            &["-n", w, "link", "set", "lo", "up"],
        ];
        for args in steps {
            let ok = Command::new("ip").args(args).stderr(Stdio::null()).status().is_ok_and(|s| s.success());
            if !ok {
                return None;
            }
        }
        Some(hosts)
    }

    /// `swarm ARGS` run on host `i` (0: the world's, 1: the robots').
    pub fn swarm(&self, i: usize) -> Command {
        self.exec(i, Path::new(env!("CARGO_BIN_EXE_swarm")))
    }

    /// `program ARGS` run on host `i`.
    pub fn exec(&self, i: usize, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.0[i]]).arg(program);
        c
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for n in &self.0 {
            let _ = Command::new("ip").args(["netns", "del", n]).status();
        }
    }
}

/// A certificate authority and a certificate for `localhost` signed by it, as PEM
/// files `NAME-ca.pem`, `NAME-cert.pem` and `NAME-key.pem` in `d`.
pub fn certificates(d: &Path, name: &str) -> [PathBuf; 3] {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose};
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name.push(DnType::CommonName, format!("swarm test authority {name}"));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate().unwrap();
    let ca_pem = ca.self_signed(&ca_key).unwrap().pem();
    let issuer = Issuer::new(ca, ca_key);
    let mut leaf = CertificateParams::new(vec!["localhost".to_string()]).unwrap();
    leaf.distinguished_name.push(DnType::CommonName, "localhost");
    let key = KeyPair::generate().unwrap();
    let cert_pem = leaf.signed_by(&key, &issuer).unwrap().pem();
    let files = ["ca", "cert", "key"].map(|f| d.join(format!("{name}-{f}.pem")));
    for (f, pem) in files.iter().zip([ca_pem, cert_pem, key.serialize_pem()]) {
        std::fs::write(f, pem).unwrap();
    }
    files
}
