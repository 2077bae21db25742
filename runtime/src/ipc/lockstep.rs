//! The lockstep barrier ([`LockstepBarrier`]) and the world's view of the
//! robots' processes, which tells it at once that one ended.

use super::*;

/// Longest single wait on an event; the barrier re-polls at least this often.
pub(super) const POLL_CAP: Duration = Duration::from_millis(50);

/// Waits until every expected sender's message for a step has arrived.
#[derive(Debug, Clone)]
pub struct LockstepBarrier {
    /// How long to wait for the slowest participant.
    pub timeout: Duration,
    /// Set by a signal handler: stop waiting and fail with [`IpcError::Interrupted`].
    pub abort: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl LockstepBarrier {
    pub(super) fn aborted(&self) -> bool {
        self.abort.as_ref().is_some_and(|a| a.load(std::sync::atomic::Ordering::Relaxed))
    }
}

impl LockstepBarrier {
    /// Collects one message per expected sender for `step`, sorted by sender.
    /// Messages of older steps are discarded; `key` gives (step, sender).
    /// `ended` is told, after every wake-up, the senders still missing once
    /// everything sent so far was read, and returns those that can no longer
    /// send (their process ended); those still missing after one more read
    /// end the wait with [`IpcError::Ended`]. On a timeout or an end, what did
    /// arrive goes back to `pending`.
    #[allow(clippy::too_many_arguments)]
    pub fn gather<T: std::fmt::Debug + ZeroCopySend + Copy + 'static>(
        &self,
        subscriber: &Subscriber<Svc, T, ()>,
        listener: &Listener<Svc>,
        expected: &[u32],
        step: u64,
        phase: &'static str,
        key: impl Fn(&T) -> (u64, u32),
        pending: &mut Vec<T>,
        ended: &mut dyn FnMut(&[u32]) -> Vec<u32>,
    ) -> Result<Vec<T>, IpcError> {
        let deadline = Instant::now() + self.timeout;
        let mut got: BTreeMap<u32, T> = BTreeMap::new();
        // Messages that arrived early for this step while waiting on an earlier one.
        pending.retain(|m| {
            let (s, id) = key(m);
            if s == step && expected.contains(&id) {
                got.insert(id, *m);
                false
            } else {
                s > step
            }
        });
        let drain = |got: &mut BTreeMap<u32, T>, pending: &mut Vec<T>| -> Result<(), IpcError> {
            while let Some(sample) = subscriber.receive().map_err(ice("receive"))? {
                let m = *sample.payload();
                let (s, id) = key(&m);
                if s == step && expected.contains(&id) {
                    got.insert(id, m);
                } else if s > step && s != swarm_common::messages::HELLO_STEP {
                    pending.push(m);
                }
            }
            Ok(())
        };
        loop {
            drain(&mut got, pending)?;
            let missing: Vec<u32> = expected.iter().copied().filter(|i| !got.contains_key(i)).collect();
            if missing.is_empty() {
                return Ok(got.into_values().collect());
            }
            let gone = ended(&missing);
            if !gone.is_empty() {
                // It may have sent its message after the read above and ended before the look:
                // read once more (an ended process sends nothing after), so timing never decides.
                drain(&mut got, pending)?;
                let gone: Vec<u32> = gone.into_iter().filter(|i| !got.contains_key(i)).collect();
                if !gone.is_empty() {
                    pending.extend(got.into_values());
                    return Err(IpcError::Ended(gone));
                }
                continue;
            }
            if self.aborted() {
                return Err(IpcError::Interrupted(step));
            }
            let now = Instant::now();
            if now >= deadline {
                pending.extend(got.into_values());
                return Err(IpcError::Timeout { step, phase, missing, timeout_ms: self.timeout.as_millis() as u64 });
            }
            listener.timed_wait(|_| {}, (deadline - now).min(POLL_CAP)).map_err(ice("wait"))?;
        }
    }
}

/// The robots' processes as their hellos named them, so the world can tell at once that one
/// ended (the launcher reaps it; its control will never come) instead of waiting out the
/// barrier timeout. A process is known by its pid and start time, so a reused pid is not it.
#[derive(Debug, Default)]
pub(super) struct Processes {
    /// Robot id -> (pid, start time in clock ticks since boot).
    known: BTreeMap<u32, (u32, u64)>,
    /// When they were last looked at: at most every [`POLL_CAP`], however often the world wakes.
    looked: Option<Instant>,
}

impl Processes {
    /// What `/proc/<pid>/stat` says of process `pid`: `Ok(None)` when it has ended (no such
    /// process, or a zombie the launcher has not reaped yet), `Ok(Some(start time))` while it
    /// lives, `Err` when it cannot be read for another reason (then nothing is concluded).
    pub(super) fn start_time(pid: u32) -> Result<Option<u64>, ()> {
        let stat = match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
            Ok(s) => s,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(_) => return Err(()),
        };
        // The command name may hold spaces and parentheses: the fields follow the last ')'.
        let mut fields = stat.rsplit_once(')').ok_or(())?.1.split_whitespace();
        let state = fields.next().ok_or(())?;
        if state == "Z" || state == "X" {
            return Ok(None);
        }
        // starttime is field 22 of the line, the 19th after the state.
        fields.nth(18).and_then(|f| f.parse().ok()).map(Some).ok_or(())
    }

    /// Notes robot `id`'s process from its hello (pid 0: not told).
    pub(super) fn note(&mut self, id: u32, pid: u32) {
        if pid != 0
            && let Ok(Some(start)) = Self::start_time(pid)
        {
            self.known.insert(id, (pid, start));
        }
    }

    /// Those of `robots` whose process has ended (looked at no more often than every [`POLL_CAP`]).
    pub(super) fn ended(&mut self, robots: &[u32]) -> Vec<u32> {
        if self.looked.is_some_and(|t| t.elapsed() < POLL_CAP) {
            return Vec::new();
        }
        self.looked = Some(Instant::now());
        robots
            .iter()
            .copied()
            .filter(|r| {
                self.known.get(r).is_some_and(|&(pid, start)| match Self::start_time(pid) {
                    Ok(now) => now != Some(start),
                    Err(()) => false,
                })
            })
            .collect()
    }
}
