"""A robot of a swarm run over Zenoh, as docs/protocol.md describes it.

`run(policy, robot_id, connect, key)` joins the world as robot `robot_id`,
then, every step: receives its state and own reading, broadcasts the reading
to its peers, receives the peers' readings its links delivered (the world
applies the scenario's link faults for an external robot), asks `policy` for
an acceleration, and sends its plan and control. At the end it sends its
report and leaves. Every wait has a timeout; nothing spins.
"""

from __future__ import annotations

import json
import queue
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import zenoh

from . import wire
from .seal import Opener, Sealer, open_sealed

#: The protocol this client speaks (the world refuses another by name).
PROTOCOL = 1
#: What the client says it is when it joins.
VERSION = "swarm-robot 0.1.0"

AUTH_USER = "swarm"


class Refused(Exception):
    """The world refused this robot (its reason is the message)."""


class WorldGone(Exception):
    """The world's process or host went away, or said nothing in time."""


@dataclass
class Observation:
    """What a robot knows at one step.

    position, velocity: its own state (m, m/s). own: its own sensor's reading
    (None when it saw nothing). peers: the peers' readings its links delivered
    this step, late ones included, ordered by (step taken, sender). scenario:
    the run's resolved scenario (a dict, as TOML). robot: its id. dt: the step (s).
    """

    step: int
    robot: int
    dt: float
    position: Tuple[float, float]
    velocity: Tuple[float, float]
    own: wire.Readings
    peers: List[wire.Readings]
    scenario: Dict[str, Any]


@dataclass
class Action:
    """What a policy may return instead of a bare acceleration: the plan it
    broadcasts (positions over the next steps, m) and the estimates it reports
    (one per obstacle, written to trajectory.csv)."""

    accel: Tuple[float, float]
    plan: List[Tuple[float, float]] = field(default_factory=list)
    estimates: Optional[List[wire.Estimate]] = None
    fused: int = 0


def _config(connect: str, key: str, auth: bool, tls_ca: Optional[str] = None) -> "zenoh.Config":
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    if connect.startswith("quic/") and "multistream=" not in connect:
        # One stream per link: with one per priority a key's declaration can overtake its data.
        connect += ("&" if "?" in connect else "?") + "multistream=0"
    c.insert_json5("connect/endpoints", json.dumps([connect]))
    if tls_ca:
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(tls_ca))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("connect/timeout_ms", "30000")
    c.insert_json5("adminspace/enabled", "false")
    if auth:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(AUTH_USER))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(key))
    return c


class _Robot:
    def __init__(self, session, prefix: str, robot: int, timeout: float):
        self.session, self.prefix, self.id, self.timeout = session, prefix, robot, timeout
        self.events: "queue.Queue[Tuple[str, bytes]]" = queue.Queue()
        self.rejected: Dict[str, Dict[str, int]] = {}
        self.keep = []  # subscribers, token, publishers: dropped with the robot

    def key(self, topic: str) -> str:
        return "%s/%s/%d" % (self.prefix, topic, self.id)

    def reject(self, where: str, why: str) -> None:
        by = self.rejected.setdefault(where, {})
        by[why] = by.get(why, 0) + 1

    def ask_to_join(self, join_timeout: float) -> Tuple[str, bytes, bool]:
        request = json.dumps({"version": VERSION, "revision": "python", "protocol": PROTOCOL}).encode()
        deadline = time.monotonic() + join_timeout
        last = None
        while True:
            asked = time.monotonic()
            welcomes, refusals = [], []
            replies = self.session.get(
                self.key("join"),
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=5.0,
                payload=request,
            )
            for reply in replies:
                if reply.ok is not None:
                    welcomes.append(reply.ok.payload.to_bytes())
                else:
                    raw = reply.err.payload.to_bytes()
                    try:
                        r = json.loads(raw)
                        refusals.append({"why": str(r["why"]), "retry": r.get("retry") is True})
                    except (ValueError, KeyError, TypeError, AttributeError):
                        refusals.append({"why": raw.decode("utf-8", "replace"), "retry": False})
            welcomes = list(dict.fromkeys(welcomes))
            if len(welcomes) > 1:
                raise Refused("%d processes answered the join: another process answers for this run's key" % len(welcomes))
            if welcomes:
                # A stranger may answer too: what does not parse is refused, not a crash.
                try:
                    w = json.loads(welcomes[0])
                    protocol, scenario, secret = w.get("protocol", 0), str(w["scenario"]), bytes.fromhex(w["secret"])
                except (ValueError, KeyError, TypeError, AttributeError) as e:
                    raise Refused("the world's welcome is not understood: %s" % e) from None
                if protocol != PROTOCOL:
                    raise Refused("the world speaks protocol %s; this client speaks %d" % (protocol, PROTOCOL))
                if len(secret) != 32:
                    raise Refused("the world's welcome has no secret")
                return scenario, secret, bool(w.get("external"))
            final = [r for r in refusals if not r.get("retry")]
            if final:
                raise Refused(final[0]["why"])
            if time.monotonic() >= deadline:
                if last or refusals:
                    raise Refused((last or refusals[-1])["why"])
                raise WorldGone("no world answered within %.0f s (is it running, and listening there?)" % join_timeout)
            if refusals:
                last = refusals[-1]
            time.sleep(max(0.0, 1.0 - (time.monotonic() - asked)))

    def ask_for_run_secret(self, secret: bytes, timeout: float) -> bytes:
        key = self.key("group")
        sealer = Sealer(secret, key)
        for _ in range(5):
            replies = self.session.get(
                key,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
                payload=sealer.seal(b""),
            )
            for reply in replies:
                if reply.ok is None:
                    continue
                opened = open_sealed(secret, key + "/reply", reply.ok.payload.to_bytes())
                if opened and opened[0] == sealer.last:
                    try:
                        return bytes.fromhex(opened[1].decode("ascii"))
                    except ValueError:
                        pass
            time.sleep(0.2)
        raise Refused("the world did not hand out the run's secret after the hello")

    def subscribe(self, key: str, kind: str) -> None:
        events = self.events
        self.keep.append(self.session.declare_subscriber(key, lambda s: events.put((kind, s.payload.to_bytes()))))

    def next_event(self, what: str) -> Tuple[str, bytes]:
        try:
            return self.events.get(timeout=self.timeout)
        except queue.Empty:
            raise WorldGone("no %s within %.0f s" % (what, self.timeout)) from None


def run(
    policy,
    robot_id: int,
    connect: str,
    key: str,
    auth: bool = False,
    tls_ca: Optional[str] = None,
    join_timeout: float = 60.0,
) -> int:
    """Runs robot `robot_id` of the run at `connect` with `policy` (a function
    `step(observation) -> (ax, ay)` or `Action`, or an object with a `step`
    method and, optionally, `setup(scenario, robot_id)`). Returns the steps taken."""
    step_fn = getattr(policy, "step", policy)
    if connect.startswith("quic/") and not tls_ca:
        raise Refused("--connect %s: a quic/ endpoint (TLS) needs --tls-ca, the authority that signed the world's certificate" % connect)
    session = zenoh.open(_config(connect, key, auth, tls_ca))
    prefix = "swarm/%s" % key
    r = _Robot(session, prefix, robot_id, timeout=join_timeout)
    try:
        scenario_text, secret, external = r.ask_to_join(join_timeout)
        try:
            scenario = tomllib.loads(scenario_text)
        except tomllib.TOMLDecodeError as e:
            raise Refused("the world's scenario does not parse: %s" % e) from None
        if not external:
            raise Refused("the world does not serve robot %d as an external one (start it with --external-robots %d)" % (robot_id, robot_id))
        if hasattr(policy, "setup"):
            policy.setup(scenario, robot_id)
        dt = float(scenario.get("dt", 0.1))
        obstacles = max(1, len(scenario.get("obstacles", [])))
        # Waits are bounded by the world's barrier timeout (twice, as this program's robots do).
        barrier_ms = scenario.get("runtime", {}).get("barrier_timeout_ms")
        step_timeout = 2.0 * (barrier_ms / 1000.0 if barrier_ms else 30.0)
        r.subscribe(r.key("input"), "input")
        r.subscribe(r.key("peers"), "peers")
        events = r.events

        def world_token(sample):
            if sample.kind == zenoh.SampleKind.DELETE:
                events.put(("world-gone", b""))

        r.keep.append(session.liveliness().declare_subscriber(prefix + "/alive/world", world_token))
        r.keep.append(session.liveliness().declare_token(r.key("alive")))
        block = zenoh.CongestionControl.BLOCK
        meas, plan, control = (session.declare_publisher(r.key(t), congestion_control=block) for t in ("meas", "plan", "control"))
        r.keep += [meas, plan, control]
        control_seal = Sealer(secret, r.key("control"))
        control.put(control_seal.seal(wire.hello(robot_id)))
        run_secret = r.ask_for_run_secret(secret, join_timeout)
        meas_seal, plan_seal = Sealer(run_secret, r.key("meas")), Sealer(run_secret, r.key("plan"))
        inputs, peers_in = Opener(secret, r.key("input")), Opener(secret, r.key("peers"))
        deliveries: Dict[int, wire.Delivery] = {}
        pending: List[Any] = []
        steps = 0

        def next_of(want: str, what: str):
            # Sorts events until one of `want` is there (it may have come first: keys are not
            # ordered with each other); the world's loss ends the run.
            while True:
                if want == "input" and pending:
                    return pending.pop(0)
                if want != "input" and int(want) in deliveries:
                    return deliveries.pop(int(want))
                kind, data = r.next_event(what)
                if kind == "world-gone":
                    raise WorldGone("the world's process or host went away")
                opener = inputs if kind == "input" else peers_in
                message, why = opener.open(data)
                if message is None:
                    r.reject("%s/%d" % (kind, robot_id), why)
                    continue
                if kind == "input":
                    m = wire.decode_input(message)
                    if m is None:
                        r.reject("input/%d" % robot_id, "malformed")
                    elif not isinstance(m, wire.PeerLost):
                        pending.append(m)
                else:
                    d = wire.decode_delivery(message)
                    if d is None:
                        r.reject("peers/%d" % robot_id, "malformed")
                    else:
                        deliveries[d.step] = d

        r.timeout = join_timeout
        while True:
            m = next_of("input", "input from the world")
            r.timeout = step_timeout
            if isinstance(m, wire.EndOfEpisode):
                break
            if m.robot != robot_id:
                r.reject("input/%d" % robot_id, "malformed")
                continue
            meas.put(meas_seal.seal(m.readings.encode()))
            delivered = next_of(str(m.step), "peers' readings of step %d" % m.step)
            obs = Observation(m.step, robot_id, dt, m.position, m.velocity, m.readings, delivered.readings, scenario)
            started = time.process_time()
            out = step_fn(obs)
            used_us = (time.process_time() - started) * 1e6
            action = out if isinstance(out, Action) else Action(accel=(float(out[0]), float(out[1])))
            estimates = action.estimates if action.estimates is not None else [wire.Estimate() for _ in range(obstacles)]
            plan.put(plan_seal.seal(wire.Plan(m.step, robot_id, m.position, list(action.plan)).encode()))
            c = wire.Control(m.step, robot_id, action.accel, estimates, fused=action.fused, solve_us=used_us)
            control.put(control_seal.seal(c.encode()))
            steps += 1
        report(r, secret, {"robot": robot_id, "rejected_messages": r.rejected}, join_timeout)
        return steps
    finally:
        r.keep.clear()
        session.close()


def report(r: _Robot, secret: bytes, body: Dict[str, Any], timeout: float) -> None:
    """Sends the end-of-episode report and waits for the world's sealed acknowledgement."""
    key = r.key("report")
    sealer = Sealer(secret, key)
    sealed = sealer.seal(json.dumps(body).encode())
    replies = r.session.get(
        key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout, payload=sealed
    )
    for reply in replies:
        if reply.ok is not None:
            opened = open_sealed(secret, key + "/ack", reply.ok.payload.to_bytes())
            if opened and opened[0] == sealer.last and opened[1] == b"":
                return
    raise WorldGone("the world did not acknowledge the report within %.0f s" % timeout)


def main(policy, argv: Optional[Sequence[str]] = None) -> int:
    """The command line every robot takes: --id K --connect ENDPOINT --key KEY [--auth] [--tls-ca PEM]."""
    import argparse
    import sys

    p = argparse.ArgumentParser(description="A robot of a swarm run (docs/protocol.md).")
    p.add_argument("--id", type=int, required=True, help="this robot's id (an observer: 1..)")
    p.add_argument("--connect", required=True, help="the world's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--key", required=True, help="the run's key")
    p.add_argument("--auth", action="store_true", help="authenticate with the key as the password (a world with --auth)")
    p.add_argument("--tls-ca", metavar="PEM", help="the authority that signed the world's certificate, for a quic/ --connect")
    a = p.parse_args(argv)
    try:
        steps = run(policy, a.id, a.connect, a.key, auth=a.auth, tls_ca=a.tls_ca)
    except Refused as e:
        print("robot %d: refused: %s" % (a.id, e), file=sys.stderr)
        return 2
    except WorldGone as e:
        print("robot %d: %s" % (a.id, e), file=sys.stderr)
        return 1
    print("robot %d: episode over after %d steps; the world has its report" % (a.id, steps), file=sys.stderr)
    return 0
