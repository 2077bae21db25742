"""The messages of the swarm protocol as bytes: the reference decoder.

Every field is little-endian, in the order given here (docs/protocol.md,
"Messages"); floats are IEEE 754 binary64 and travel by their bits, so a value
arrives exactly as it left. Decoding checks every length and returns None on
anything malformed: bytes from a network are untrusted.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

#: Obstacles a run holds at most (a reading carries at most this many sightings).
MAX_OBSTACLES = 32
#: Positions a plan holds at most.
MAX_HORIZON = 64
#: The step of a robot's hello (a control that says "subscribed and ready").
HELLO_STEP = 2**64 - 1

#: Sensor kinds of a reading: the obstacle's position [x, y] (m), or only its
#: distance from the sensor [d, 0] (m).
POSITION, RANGE = 0, 1


class _Reader:
    """Reads fields from the front of a buffer; None once it runs short."""

    def __init__(self, data: bytes):
        self.data = memoryview(data)
        self.at = 0

    def take(self, fmt: str):
        size = struct.calcsize(fmt)
        if self.at + size > len(self.data):
            raise ValueError("short")
        v = struct.unpack_from(fmt, self.data, self.at)
        self.at += size
        return v

    def u8(self) -> int:
        return self.take("<B")[0]

    def u32(self) -> int:
        return self.take("<I")[0]

    def u64(self) -> int:
        return self.take("<Q")[0]

    def f64s(self, n: int) -> Tuple[float, ...]:
        return self.take("<%dd" % n)

    def done(self) -> bool:
        return self.at == len(self.data)


@dataclass
class Sighting:
    """One obstacle seen in a reading: its id and the sensor's value."""

    obstacle: int
    value: Tuple[float, float]


@dataclass
class Readings:
    """What one robot's sensor returned at one step."""

    step: int
    sender: int
    kind: int
    sensor_position: Tuple[float, float]
    sightings: List[Sighting] = field(default_factory=list)

    def encode(self) -> bytes:
        out = [struct.pack("<QII2dI", self.step, self.sender, self.kind, *self.sensor_position, len(self.sightings))]
        for s in self.sightings:
            out.append(struct.pack("<I2d", s.obstacle, *s.value))
        return b"".join(out)

    @staticmethod
    def read(r: _Reader) -> "Readings":
        step, sender, kind = r.u64(), r.u32(), r.u32()
        pos = r.f64s(2)
        n = r.u32()
        if n > MAX_OBSTACLES:
            raise ValueError("too many sightings")
        sightings = [Sighting(r.u32(), r.f64s(2)) for _ in range(n)]
        return Readings(step, sender, kind, pos, sightings)


@dataclass
class StepInput:
    """The world's input of one step: the robot's state and its own reading."""

    step: int
    robot: int
    position: Tuple[float, float]
    velocity: Tuple[float, float]
    readings: Readings


@dataclass
class EndOfEpisode:
    """The episode is over at `step`."""

    step: int


@dataclass
class PeerLost:
    """Robot `robot` left the swarm at `step` (the world's deliveries already leave it out)."""

    step: int
    robot: int


def decode_input(data: bytes):
    """A StepInput, EndOfEpisode or PeerLost, or None."""
    try:
        r = _Reader(data)
        tag = r.u8()
        if tag == 0:
            step, robot, _reserved = r.u64(), r.u32(), r.u32()
            position, velocity = r.f64s(2), r.f64s(2)
            m = StepInput(step, robot, position, velocity, Readings.read(r))
        elif tag == 1:
            m = EndOfEpisode(r.u64())
        elif tag == 2:
            m = PeerLost(r.u64(), r.u32())
        else:
            return None
        return m if r.done() else None
    except (ValueError, struct.error):
        return None


@dataclass
class Delivery:
    """The peers' readings a robot's incoming links delivered at `step`, after the link faults."""

    step: int
    readings: List[Readings]


def decode_delivery(data: bytes) -> Optional[Delivery]:
    try:
        r = _Reader(data)
        step, n = r.u64(), r.u32()
        if n > 1 << 16:
            return None
        readings = [Readings.read(r) for _ in range(n)]
        return Delivery(step, readings) if r.done() else None
    except (ValueError, struct.error):
        return None


@dataclass
class Estimate:
    """A robot's estimate of one obstacle: [px, py, vx, vy] (m, m/s), position covariance [cxx, cxy, cyy] (m^2)."""

    mean: Tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    cov: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    seen: bool = False


@dataclass
class Control:
    """A robot's decision of one step, with the estimates it was based on (one per obstacle)."""

    step: int
    robot: int
    accel: Tuple[float, float]
    estimates: List[Estimate]
    status: int = 0
    iterations: int = 0
    fused: int = 0
    passing: int = 0
    solve_us: float = 0.0
    filter_us: float = 0.0

    def encode(self) -> bytes:
        first = self.estimates[0] if self.estimates else Estimate()
        more = self.estimates[1:MAX_OBSTACLES]
        out = [
            struct.pack(
                "<QII2d4d3dIII2dII",
                self.step,
                self.robot,
                self.status,
                *self.accel,
                *first.mean,
                *first.cov,
                self.iterations,
                self.fused,
                self.passing,
                self.solve_us,
                self.filter_us,
                len(more),
                0 if first.seen else 1,
            )
        ]
        for e in more:
            out.append(struct.pack("<4d3dI", *e.mean, *e.cov, 1 if e.seen else 0))
        return b"".join(out)


def hello(robot: int) -> bytes:
    """The hello control: step HELLO_STEP, every other field zero (first_unknown too)."""
    return Control(HELLO_STEP, robot, (0.0, 0.0), [Estimate(seen=True)]).encode()


@dataclass
class Plan:
    """The positions a robot plans to be at over the next steps (m), made at `step` from `origin`."""

    step: int
    robot: int
    origin: Tuple[float, float]
    positions: List[Tuple[float, float]] = field(default_factory=list)

    def encode(self) -> bytes:
        ps = self.positions[:MAX_HORIZON]
        out = [struct.pack("<QII2d", self.step, self.robot, len(ps), *self.origin)]
        for p in ps:
            out.append(struct.pack("<2d", *p))
        return b"".join(out)
