"""Seals: every message is bound to its key and to the robot that joined.

    sealed = message | counter (u64 LE) | HMAC-SHA256(secret, key | 0x00 | counter | message)

The counter rises by one with every message on a key, from 1; a receiver drops
a message whose counter is not above the last it accepted (docs/protocol.md, "Seals").
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from typing import Optional, Tuple

TAG_BYTES = 32
SEAL_BYTES = 8 + TAG_BYTES


def _tag(secret: bytes, key: str, counter: int, message: bytes) -> bytes:
    m = hmac.new(secret, digestmod=hashlib.sha256)
    m.update(key.encode("ascii") + b"\x00" + struct.pack("<Q", counter))
    m.update(message)
    return m.digest()


def seal(secret: bytes, key: str, counter: int, message: bytes) -> bytes:
    return message + struct.pack("<Q", counter) + _tag(secret, key, counter, message)


def open_sealed(secret: bytes, key: str, data: bytes) -> Optional[Tuple[int, bytes]]:
    """(counter, message) if the tag is right, else None (compared in constant time)."""
    if len(data) < SEAL_BYTES:
        return None
    message, counter_bytes, tag = data[:-SEAL_BYTES], data[-SEAL_BYTES:-TAG_BYTES], data[-TAG_BYTES:]
    counter = struct.unpack("<Q", counter_bytes)[0]
    if not hmac.compare_digest(tag, _tag(secret, key, counter, message)):
        return None
    return counter, message


class Sealer:
    """The sending end of one key."""

    def __init__(self, secret: bytes, key: str):
        self.secret, self.key, self.last = secret, key, 0

    def seal(self, message: bytes) -> bytes:
        self.last += 1
        return seal(self.secret, self.key, self.last, message)


class Opener:
    """The receiving end of one key: drops what is not sealed with the secret, or is played again."""

    def __init__(self, secret: bytes, key: str):
        self.secret, self.key, self.last = secret, key, None

    def open(self, data: bytes) -> Tuple[Optional[bytes], str]:
        """(message, "") or (None, why): "malformed", "unauthenticated" or "replayed"."""
        if len(data) < SEAL_BYTES:
            return None, "malformed"
        opened = open_sealed(self.secret, self.key, data)
        if opened is None:
            return None, "unauthenticated"
        counter, message = opened
        if self.last is not None and counter <= self.last:
            return None, "replayed"
        self.last = counter
        return message, ""
