//! A run's iceoryx2 resources by name ([`RunId`]), and the removal of what
//! runs whose launcher died left behind ([`remove_stale_runs`]).

use super::*;

/// Where runs' root directories go: `/dev/shm` (tmpfs, beside the run's
/// shared memory) when there is one, else the temporary directory. iceoryx2
/// creates a file per node, service and port there, which costs several times
/// more on a disk file system.
pub(super) fn runs_dir() -> std::path::PathBuf {
    let shm = std::path::Path::new("/dev/shm");
    if shm.is_dir() { shm.to_path_buf() } else { std::env::temp_dir() }
}

/// Names one run's iceoryx2 resources: shared memory `/dev/shm/<prefix>*`
/// and the root directory `/dev/shm/<tag>/` (the temporary directory
/// without `/dev/shm`; see `runs_dir`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunId {
    /// iceoryx2 global prefix.
    pub prefix: String,
    /// iceoryx2 root directory (ends with '/').
    pub root: String,
}

impl RunId {
    /// A run id unique on this machine: launcher pid, a per-process counter and the time.
    pub fn unique() -> Self {
        use std::sync::atomic::{AtomicU64, Ordering};
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
        let tag = format!("swarm{}x{n}x{nanos:x}", std::process::id());
        RunId { prefix: format!("{tag}_"), root: format!("{}/{tag}/", runs_dir().display()) }
    }

    /// The iceoryx2 config of this run.
    pub fn config(&self) -> Result<Config, IpcError> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(self.prefix.as_bytes()).map_err(ice("prefix"))?;
        config.global.set_root_path(&Path::new(self.root.as_bytes()).map_err(ice("root path"))?);
        // Each of these scans every node of the run (reading its files), so
        // with them on, N processes opening 7 services each cost O(N^2) file
        // reads (about 3 s at 128 robots). A run's nodes never outlive it and
        // no port is created after a peer died, so nothing in a run needs a
        // dead node's resources back; what a killed run leaves behind is
        // removed as a whole ([`remove_stale_runs`]).
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        config.global.service.cleanup_dead_nodes_on_open = false;
        Ok(config)
    }

    /// Removes every resource of this run. Call only when no process of the run is alive.
    pub fn remove_all(&self) {
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        let _ = std::fs::remove_dir_all(&self.root);
    }

    /// Files of this run still present (shared memory and root).
    pub fn leftovers(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Ok(rd) = std::fs::read_dir("/dev/shm") {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(&self.prefix) {
                    out.push(e.path().display().to_string());
                }
            }
        }
        if std::path::Path::new(&self.root).exists() {
            out.push(self.root.clone());
        }
        out
    }
}

/// Removes what runs whose launcher is no longer alive left behind (a launcher
/// killed with SIGKILL cannot remove its run's resources): shared memory
/// `/dev/shm/swarm<pid>x<n>x<nonce>_*` and root directories
/// `swarm<pid>x<n>x<nonce>/` of [`RunId::unique`], in `/dev/shm` or (where
/// earlier versions put them, or without `/dev/shm`) the temporary directory.
/// Returns the paths removed. An entry is kept while its launcher pid is alive
/// and started before the entry was last written; a pid reused by a process
/// started since does not keep it. (No name check: test and bench binaries
/// launch runs too.)
pub fn remove_stale_runs() -> Vec<String> {
    let mut removed = Vec::new();
    let shm_dir = std::path::PathBuf::from("/dev/shm");
    let mut dirs = vec![shm_dir.clone(), std::env::temp_dir()];
    dirs.dedup();
    for dir in dirs {
        let Ok(rd) = std::fs::read_dir(&dir) else { continue };
        for e in rd.flatten() {
            // Not followed: a symlink is neither a run's file nor its directory.
            let Ok(meta) = e.metadata() else { continue };
            // Shared-memory files only in /dev/shm; root directories in either.
            let file = meta.is_file();
            if !(meta.is_dir() || file && dir == shm_dir) {
                continue;
            }
            let Some(pid) = e.file_name().to_str().and_then(|n| run_launcher(n, file)) else { continue };
            let Ok(written) = meta.modified() else { continue };
            if launcher_alive(pid, written) {
                continue;
            }
            let path = e.path();
            let gone = if file { std::fs::remove_file(&path) } else { std::fs::remove_dir_all(&path) };
            if gone.is_ok() {
                removed.push(path.display().to_string());
            }
        }
    }
    removed
}

/// The launcher pid in the name of a run's shared-memory file (`shm`) or root
/// directory: `swarm<pid>x<n>x<hex nonce>` followed by `_...` or nothing.
pub(super) fn run_launcher(name: &str, shm: bool) -> Option<u32> {
    let (pid, rest) = name.strip_prefix("swarm")?.split_once('x')?;
    let (n, rest) = rest.split_once('x')?;
    let nonce = if shm { rest.split_once('_')?.0 } else { rest };
    let digits = |s: &str, radix| !s.is_empty() && s.chars().all(|c| c.is_digit(radix));
    if !(digits(pid, 10) && digits(n, 10) && digits(nonce, 16)) {
        return None;
    }
    pid.parse().ok().filter(|&p| p > 0)
}

/// Whether `pid` may still be the launcher that wrote an entry last at
/// `written`: a live (not zombie) process that started no later than that
/// (with a second of slack for clock granularity). When in doubt, alive.
pub(super) fn launcher_alive(pid: u32, written: std::time::SystemTime) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return false };
    // After the parenthesised command name: field 3 (state) .. field 22 (start, clock ticks after boot).
    let fields: Vec<&str> = stat.rsplit_once(')').map_or(vec![], |(_, f)| f.split_whitespace().collect());
    if fields.first() == Some(&"Z") {
        return false;
    }
    let started = || -> Option<std::time::SystemTime> {
        let ticks: u64 = fields.get(19)?.parse().ok()?;
        let hz = nix::unistd::sysconf(nix::unistd::SysconfVar::CLK_TCK).ok()??;
        let proc_stat = std::fs::read_to_string("/proc/stat").ok()?;
        let boot: u64 = proc_stat.lines().find_map(|l| l.strip_prefix("btime "))?.trim().parse().ok()?;
        let since_boot = Duration::from_secs_f64(ticks as f64 / u64::try_from(hz).ok().filter(|&h| h > 0)? as f64);
        Some(std::time::UNIX_EPOCH + Duration::from_secs(boot) + since_boot)
    };
    started().is_none_or(|s| s <= written + Duration::from_secs(1))
}

#[cfg(test)]
mod stale_tests {
    use super::*;

    /// A fake run of launcher `pid`: one shared-memory file and one root
    /// directory (in `/dev/shm` for even `n`, else in the temporary
    /// directory, where earlier versions put it), written at `written`.
    pub(super) fn fake_run(pid: u32, n: u32, written: Option<std::time::SystemTime>) -> [std::path::PathBuf; 2] {
        let tag = format!("swarm{pid}x{n}xfa4e{n}");
        let shm = std::path::PathBuf::from(format!("/dev/shm/{tag}_node.global_mgmt"));
        let root = if n.is_multiple_of(2) { runs_dir() } else { std::env::temp_dir() }.join(&tag);
        std::fs::write(&shm, b"x").unwrap();
        std::fs::create_dir_all(root.join("nodes")).unwrap();
        if let Some(t) = written {
            for p in [&shm, &root] {
                std::fs::File::open(p).unwrap().set_modified(t).unwrap();
            }
        }
        [shm, root]
    }

    #[test]
    pub(super) fn stale_runs_of_dead_or_reused_launcher_pids_are_removed_live_ones_kept() {
        assert_eq!(run_launcher("swarm12x0x1f_abc.data", true), Some(12));
        assert_eq!(run_launcher("swarm12x0x1f", false), Some(12));
        for (name, shm) in
            [("swarm-base", false), ("swarm12x0x1f", true), ("swarmx0x1f", false), ("swarm12x0x1f_a", false)]
        {
            assert_eq!(run_launcher(name, shm), None, "{name}");
        }
        let mut t = std::process::Command::new("true").spawn().unwrap();
        let dead = t.id();
        t.wait().unwrap();
        let me = std::process::id();
        let dead_run = fake_run(dead, 1, None);
        let dead_shm_run = fake_run(dead, 4, None);
        let live_run = fake_run(me, 2, None);
        // Written long before this process started: its pid was reused since.
        let reused_run = fake_run(me, 3, Some(std::time::UNIX_EPOCH + Duration::from_secs(86_400)));
        let removed = remove_stale_runs();
        for p in dead_run.iter().chain(&dead_shm_run).chain(&reused_run) {
            assert!(!p.exists(), "{} kept", p.display());
            assert!(removed.contains(&p.display().to_string()), "{} not reported in {removed:?}", p.display());
        }
        for p in &live_run {
            assert!(p.exists(), "{} of a live launcher removed", p.display());
        }
        let _ = std::fs::remove_file(&live_run[0]);
        let _ = std::fs::remove_dir_all(&live_run[1]);
    }
}
