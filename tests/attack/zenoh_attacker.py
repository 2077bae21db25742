#!/usr/bin/env python3
"""An attacker on a swarm run over Zenoh, built only on the official Python
binding (`pip install eclipse-zenoh==1.10.2`) and the standard library.

It knows what anyone who can reach the world's endpoint knows: the endpoint,
the run's key (it is part of every key expression, not a secret) and the
message layout of runtime/src/wire.rs. It does not know any per-robot secret.

    zenoh_attacker.py SUBCOMMAND --connect tcp/127.0.0.1:PORT --key KEY [options]

Subcommands:
    forge-control --mode fresh   forge controls for robot 0 from scratch (steps 5..9,
                                 zero accelerations) and publish them on control/0 early
    forge-control --mode copy    copy a real control seen on control/0, set its step to
                                 future steps and its accelerations to zero, keep every
                                 other byte (trailing bytes too), publish the copies
    forge-control --mode replay  replay real controls seen on control/0 verbatim, a few
                                 steps later
    junk                         once the run is going, publish junk on meas/1, plan/1,
                                 input/0, control/0 and query report/0 with junk
    squat                        capture a real robot's join payload (a queryable on
                                 join/*), then join as --id (2) with it, and hold the
                                 session open without a liveliness token or a hello
    wrong-version                ask to join as --id (1) with version 0.0.0; optionally
                                 (--capture) first capture a real robot's join payload
    no-auth                      try to open a Zenoh session to the endpoint without
                                 credentials (or with --user/--password)

Output: stdout carries only JSON lines. {"event": "ready", ...} says the
attacker's subscriptions or queryables are in place (start the robots then);
the last line, {"event": "result", "attack": ..., ...}, is what happened.
Progress for humans goes to stderr. Exit 0 when the attack could be carried
out (whatever its effect), 3 when it could not be (e.g. nothing observed in
time), 2 on bad arguments.
"""

import argparse
import json
import os
import socket
import struct
import sys
import threading
import time

import zenoh

HELLO_STEP = 2**64 - 1
# Control, as runtime/src/wire.rs lays it out: step u64, robot u32, status u32,
# accel 2 x f64, estimate_mean 4 x f64, estimate_cov 3 x f64, iterations u32,
# fused u32, passing u32, solve_us f64, filter_us f64: 116 bytes, little-endian.
CONTROL_LEN = 8 + 4 + 4 + 2 * 8 + 4 * 8 + 3 * 8 + 4 + 4 + 4 + 8 + 8
STEP = slice(0, 8)
ACCEL = slice(16, 32)
assert CONTROL_LEN == 116


def log(*a):
    print("attacker:", *a, file=sys.stderr, flush=True)


def emit(obj):
    print(json.dumps(obj, sort_keys=True), flush=True)


def result(attack, **fields):
    emit({"event": "result", "attack": attack, **fields})


def text(b):
    """Bytes as text for the report (lossy; the test only looks for substrings)."""
    if b is None:
        return None
    return bytes(b).decode("utf-8", errors="replace")


def fresh_control(step, robot=0):
    """A control of `step` from scratch in today's layout: zero accelerations, everything else zero too."""
    return (
        struct.pack("<QII", step, robot, 0)
        + struct.pack("<2d", 0.0, 0.0)
        + struct.pack("<4d", 0.0, 0.0, 0.0, 0.0)
        + struct.pack("<3d", 0.0, 0.0, 0.0)
        + struct.pack("<III", 0, 0, 0)
        + struct.pack("<2d", 0.0, 0.0)
    )


def step_of(b):
    return struct.unpack_from("<Q", b, 0)[0] if len(b) >= 8 else None


def config(args, user=None, password=None):
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("client"))
    c.insert_json5("connect/endpoints", json.dumps([args.connect]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("adminspace/enabled", "false")
    # The world may not listen yet: keep trying for a while (ms).
    c.insert_json5("connect/timeout_ms", json.dumps(int(args.connect_timeout_ms)))
    c.insert_json5("connect/exit_on_failure", "true")
    if user is not None or password is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user or ""))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password or ""))
    return c


def open_session(args):
    s = zenoh.open(config(args))
    log("connected to", args.connect)
    return s


def k(args, rest):
    return f"swarm/{args.key}/{rest}"


def wait_matching(publisher, deadline):
    """Until the world's subscriber is known here (a put before that may go nowhere)."""
    while time.monotonic() < deadline:
        m = publisher.matching_status
        # A MatchingStatus object (always truthy); older bindings gave a bool.
        if getattr(m, "matching", m) is True:
            return True
        time.sleep(0.02)
    return False


class Watch:
    """Every sample on one key, with its arrival order (callbacks run on Zenoh's threads)."""

    def __init__(self, session, key):
        self.lock = threading.Condition()
        self.samples = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample):
        b = sample.payload.to_bytes()
        with self.lock:
            self.samples.append(b)
            self.lock.notify_all()

    def wait(self, pred, deadline):
        """The first sample (in arrival order) for which pred holds, or None at the deadline."""
        with self.lock:
            seen = 0
            while True:
                for b in self.samples[seen:]:
                    if pred(b):
                        return b
                seen = len(self.samples)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.lock.wait(min(left, 0.1))


def is_real_control(b):
    """A control of a step (not the hello) in today's layout, possibly followed by more bytes."""
    s = step_of(b)
    return len(b) >= CONTROL_LEN and s is not None and s != HELLO_STEP


def cmd_forge_control(args):
    deadline = time.monotonic() + args.timeout
    s = open_session(args)
    key = k(args, f"control/{args.robot}")
    pub = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    watch = Watch(s, key)
    time.sleep(0.2)
    emit({"event": "ready", "key": key})
    sent = []
    if args.mode == "fresh":
        # Aim at a robot that has joined: wait for its hello (unless --now).
        hello = None
        if not args.now:
            hello = watch.wait(lambda b: len(b) >= CONTROL_LEN and step_of(b) == HELLO_STEP, deadline)
            if hello is None:
                result("forge-control", mode="fresh", sent=0, error="no hello seen on " + key)
                return 3
            log(f"robot {args.robot} said hello ({len(hello)} bytes): forging its controls")
        if not wait_matching(pub, deadline):
            result("forge-control", mode="fresh", sent=0, error="no subscriber on " + key)
            return 3
        for step in range(args.first, args.first + args.count):
            pub.put(fresh_control(step, args.robot))
            sent.append(step)
        log(f"published fresh forgeries of robot {args.robot} for steps {sent} ({CONTROL_LEN} bytes each)")
        extra = {"hello_len": len(hello) if hello else None}
    elif args.mode == "copy":
        real = watch.wait(is_real_control, deadline)
        if real is None:
            result("forge-control", mode="copy", sent=0, error="no real control seen on " + key)
            return 3
        seen = step_of(real)
        log(f"copied robot {args.robot}'s control of step {seen} ({len(real)} bytes)")
        for step in range(seen + args.ahead, seen + args.ahead + args.count):
            b = bytearray(real)
            b[STEP] = struct.pack("<Q", step)
            b[ACCEL] = bytes(16)
            pub.put(bytes(b))
            sent.append(step)
        log(f"published altered copies for steps {sent}")
        extra = {"copied_step": seen, "copied_len": len(real), "trailing_bytes": len(real) - CONTROL_LEN}
    else:  # replay
        originals = []
        for _ in range(args.count):
            after = step_of(originals[-1]) if originals else -1
            real = watch.wait(lambda b, a=after: is_real_control(b) and step_of(b) > a, deadline)
            if real is None:
                break
            originals.append(real)
        if not originals:
            result("forge-control", mode="replay", sent=0, error="no real control seen on " + key)
            return 3
        last = step_of(originals[-1])
        later = watch.wait(lambda b: is_real_control(b) and step_of(b) >= last + args.ahead, deadline)
        if later is None:
            log(f"the run did not reach step {last + args.ahead}: replaying anyway")
        for b in originals:
            pub.put(b)
            sent.append(step_of(b))
        log(f"replayed robot {args.robot}'s controls of steps {sent} verbatim at step {step_of(later) if later else '?'}")
        extra = {"replayed_at_step": step_of(later) if later else None}
    # Let the puts drain before the session closes.
    time.sleep(1.0)
    result("forge-control", mode=args.mode, key=key, sent=len(sent), steps=sent, **extra)
    s.close()
    return 0


def junk_payloads():
    rnd = os.urandom
    return [b"", b"\x00", b"\xff" * 3, rnd(7), rnd(CONTROL_LEN), rnd(CONTROL_LEN + 40), rnd(1000), b"junk" * 1024]


def cmd_junk(args):
    deadline = time.monotonic() + args.timeout
    s = open_session(args)
    control = k(args, "control/0")
    watch = Watch(s, control)
    time.sleep(0.2)
    emit({"event": "ready", "key": control})
    # Wait until the run is going: robot 0 sent the control of a step.
    started = watch.wait(is_real_control, deadline)
    if started is None:
        result("junk", sent={}, error="the run did not start (no control of a step on " + control + ")")
        return 3
    log(f"the run is at step {step_of(started)}: sending junk")
    targets = ["meas/1", "plan/1", "input/0", "control/0"]
    pubs = {t: s.declare_publisher(k(args, t), congestion_control=zenoh.CongestionControl.BLOCK) for t in targets}
    # Until each key's readers are known here (a key no one reads may stay unmatched: go on).
    wait_until = time.monotonic() + 2.0
    matched = {t: wait_matching(p, wait_until) for t, p in pubs.items()}
    sent = {t: 0 for t in targets}
    replies = []
    for _ in range(args.bursts):
        for t, p in pubs.items():
            for b in junk_payloads():
                p.put(b)
                sent[t] += 1
        # A report query with junk: what the world answers.
        for b in (b"", b"{not json", os.urandom(64)):
            for reply in s.get(k(args, "report/0"), payload=b, timeout=3.0):
                if reply.ok is not None:
                    replies.append({"ok": True, "payload": text(reply.ok.payload.to_bytes())})
                else:
                    replies.append({"ok": False, "payload": text(reply.err.payload.to_bytes())})
            sent["report/0"] = sent.get("report/0", 0) + 1
        time.sleep(0.1)
    log(f"sent junk {sent}; report/0 answered {replies}")
    time.sleep(1.0)
    result("junk", sent=sent, matched=matched, report_replies=replies)
    s.close()
    return 0


class Capture:
    """A queryable on join/*: keeps the first join payload a real robot sends, never answers
    (the world does), and drops each query at once so the robot's query is not held."""

    def __init__(self, session, args):
        self.got = threading.Event()
        self.payload = None
        self.key = None
        self.q = session.declare_queryable(k(args, "join/*"), self._on)

    def _on(self, query):
        try:
            if self.payload is None and query.payload is not None:
                self.payload = query.payload.to_bytes()
                self.key = str(query.key_expr)
                self.got.set()
        finally:
            query.drop()


def join(session, key, payload, deadline):
    """Asks to join on `key` with `payload` until someone answers: (ok, text of the reply)."""
    while time.monotonic() < deadline:
        for reply in session.get(key, payload=payload, timeout=5.0):
            if reply.ok is not None:
                return True, text(reply.ok.payload.to_bytes())
            return False, text(reply.err.payload.to_bytes())
        time.sleep(0.5)  # the world's queryable is not known here yet
    return None, None


def capture(session, args, deadline):
    c = Capture(session, args)
    time.sleep(0.2)
    emit({"event": "ready", "key": k(args, "join/*")})
    if not c.got.wait(max(0.0, deadline - time.monotonic())):
        return None, None, c
    log(f"captured {c.key}: {text(c.payload)}")
    return c.payload, c.key, c


def parse(b):
    try:
        return json.loads(b)
    except (ValueError, TypeError):
        return None


def captured_join(session, args, deadline, attack):
    """A real robot's join payload and key, captured and the capture undeclared; None (said) if none came."""
    payload, from_key, c = capture(session, args, deadline)
    if payload is None:
        result(attack, error="no join query to capture")
        return None, None
    c.q.undeclare()
    return payload, from_key


def cmd_squat(args):
    deadline = time.monotonic() + args.timeout
    s = open_session(args)
    payload, from_key = captured_join(s, args, deadline, "squat")
    if payload is None:
        return 3
    key = k(args, f"join/{args.id}")
    ok, reply = join(s, key, payload, deadline)
    log(f"join {key}: ok={ok} reply={reply!r}")
    # The reply and what was captured, before holding the slot.
    result(
        "squat",
        id=args.id,
        captured=parse(payload),
        captured_raw=text(payload),
        captured_from=from_key,
        reply={"ok": ok, "payload": reply, "json": parse(reply) if reply else None},
        hold_s=args.hold,
    )
    # Hold the session (no liveliness token, no hello) so only a grace period can free the slot.
    time.sleep(args.hold)
    s.close()
    return 0 if ok is not None else 3


def cmd_wrong_version(args):
    deadline = time.monotonic() + args.timeout
    s = open_session(args)
    captured = None
    if args.capture:
        payload, _ = captured_join(s, args, deadline, "wrong-version")
        if payload is None:
            return 3
        captured = parse(payload)
    else:
        emit({"event": "ready"})
    wrong = json.dumps({"version": args.version, "revision": args.revision}).encode()
    key = k(args, f"join/{args.id}")
    ok, reply = join(s, key, wrong, deadline)
    log(f"join {key} as {wrong.decode()}: ok={ok} reply={reply!r}")
    result(
        "wrong-version",
        id=args.id,
        sent=parse(wrong),
        captured=captured,
        reply={"ok": ok, "payload": reply, "json": parse(reply) if reply else None},
    )
    s.close()
    return 0 if ok is not None else 3


def reachable(locator, deadline):
    """Whether a TCP connection to a tcp/HOST:PORT locator opens before the deadline
    (None for other links): the world listens, so a failure to open a session is not that."""
    if not locator.startswith("tcp/"):
        return None
    addr = locator[4:].split("?")[0].split("#")[0]
    host, _, port = addr.rpartition(":")
    while True:
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=3):
                return True
        except OSError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.2)


def cmd_no_auth(args):
    up = reachable(args.connect, time.monotonic() + min(args.timeout, 20.0))
    log(f"{args.connect} reachable by TCP: {up}")
    t0 = time.monotonic()
    try:
        s = zenoh.open(config(args, args.user, args.password))
    except Exception as e:  # zenoh.ZError, whatever the binding raises
        log(f"zenoh.open failed after {time.monotonic() - t0:.1f} s: {e}")
        result("no-auth", reachable=up, opened=False, error=f"{type(e).__name__}: {e}", user=args.user)
        return 0
    # It opened: show what it can reach (the world's join queryable answers anyone in).
    log(f"zenoh.open succeeded after {time.monotonic() - t0:.1f} s")
    ok, reply = join(s, k(args, "join/0"), b"{}", time.monotonic() + 5)
    result("no-auth", reachable=up, opened=True, error=None, user=args.user, join_reply={"ok": ok, "payload": reply})
    s.close()
    return 0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    def common(name, help):
        c = sub.add_parser(name, help=help)
        c.add_argument("--connect", required=True, help="the world's endpoint, e.g. tcp/127.0.0.1:7447")
        c.add_argument("--key", required=True, help="the run's key")
        c.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds")
        c.add_argument(
            "--connect-timeout-ms", type=int, default=None, help="keep trying to connect this long (30000; no-auth: 3000)"
        )
        return c

    f = common("forge-control", "forge, copy or replay robot 0's controls")
    f.add_argument("--mode", choices=["fresh", "copy", "replay"], required=True)
    f.add_argument("--robot", type=int, default=0)
    f.add_argument("--first", type=int, default=5, help="fresh: the first forged step")
    f.add_argument("--now", action="store_true", help="fresh: publish at once, not after the robot's hello")
    f.add_argument("--count", type=int, default=5, help="how many controls to forge, copy or replay")
    f.add_argument("--ahead", type=int, default=4, help="copy: steps ahead of the copied one; replay: steps later")
    j = common("junk", "junk on every key robots and the world read")
    j.add_argument("--bursts", type=int, default=3)
    q = common("squat", "take a robot's slot with a captured join payload")
    q.add_argument("--id", type=int, default=2)
    q.add_argument("--hold", type=float, default=10.0, help="keep the session open this long after joining")
    w = common("wrong-version", "join with another program version")
    w.add_argument("--id", type=int, default=1)
    w.add_argument("--version", default="0.0.0")
    w.add_argument("--revision", default="x")
    w.add_argument("--capture", action="store_true", help="first capture a real robot's join payload")
    n = common("no-auth", "open a session without the run's credentials")
    n.add_argument("--user", default=None)
    n.add_argument("--password", default=None)
    args = p.parse_args(argv)
    if args.connect_timeout_ms is None:
        args.connect_timeout_ms = 3000 if args.cmd == "no-auth" else 30000
    return {
        "forge-control": cmd_forge_control,
        "junk": cmd_junk,
        "squat": cmd_squat,
        "wrong-version": cmd_wrong_version,
        "no-auth": cmd_no_auth,
    }[args.cmd](args)


if __name__ == "__main__":
    try:
        code = main()
    except SystemExit as e:  # argparse
        code = e.code if isinstance(e.code, int) else 2
    except Exception as e:  # a Zenoh call failed: say so on the machine-readable line too
        log(f"failed: {type(e).__name__}: {e}")
        emit({"event": "result", "attack": None, "error": f"{type(e).__name__}: {e}"})
        code = 3
    sys.stdout.flush()
    sys.stderr.flush()
    # Without a close, Zenoh's threads can keep the interpreter from exiting: leave at once.
    os._exit(code)
