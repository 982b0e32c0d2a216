"""MAVLink 2 message signing: verify incoming frames, sign outgoing ones.

A signed frame ends with a 13-byte trailer: link id (1 byte), timestamp (6 bytes, units
of 10 us since 2015-01-01 UTC) and the first 6 bytes of
``SHA-256(secret_key + header + payload + crc + link_id + timestamp)``.

pymavlink records a stream's timestamp *before* checking the signature, so one forged
packet carrying a timestamp near 2**48 makes every later genuine packet look like a
replay.  :class:`SignatureVerifier` checks the signature first and only then compares and
records the timestamp, so forgeries cannot move the replay window.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct

MAVLINK_IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
# 2015-01-01T00:00:00Z as a Unix time [s]: the epoch of signing timestamps
SIGNING_EPOCH_UNIX_S = 1420070400
# a new stream may start at most this far behind our clock (MAVLink spec: one minute)
_NEW_STREAM_MAX_LAG_10US = 60 * 100_000


class Verdict(enum.Enum):
    OK = "ok"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    REPLAY = "replay"
    STALE = "stale"


def signing_timestamp(unix_time_s: float) -> int:
    """A signing timestamp [10 us since 2015] for a Unix time [s]."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def signature(key: bytes, frame_without_signature: bytes, link_id: int, timestamp: int) -> bytes:
    """The 6-byte signature of a frame (header..crc) with its link id and timestamp."""
    trailer = struct.pack("<BQ", link_id, timestamp)[:7]
    return hashlib.sha256(key + frame_without_signature + trailer).digest()[:6]


class SignatureVerifier:
    """Checks signed frames for one vehicle; keeps the replay window per stream.

    A stream is (source system, source component, link id), as the MAVLink spec says.
    ``timestamp`` tracks the newest accepted timestamp (our notion of signing time).
    """

    def __init__(self, key: bytes, now_unix_s: float) -> None:
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self._key = bytes(key)
        self._streams: dict[tuple[int, int, int], int] = {}
        self.timestamp = signing_timestamp(now_unix_s)

    def advance_clock(self, now_unix_s: float) -> None:
        self.timestamp = max(self.timestamp, signing_timestamp(now_unix_s))

    def check(self, frame: bytes) -> Verdict:
        """Verdict for one complete MAVLink 2 frame (header to signature)."""
        if len(frame) < 12 or frame[0] != 0xFD or not (frame[2] & MAVLINK_IFLAG_SIGNED):
            return Verdict.UNSIGNED
        if len(frame) < 10 + 2 + SIGNATURE_LEN:
            return Verdict.BAD_SIGNATURE
        body = frame[:-SIGNATURE_LEN]
        trailer = frame[-SIGNATURE_LEN:]
        link_id = trailer[0]
        timestamp = int.from_bytes(trailer[1:7], "little")
        expected = signature(self._key, body, link_id, timestamp)
        # the signature first: nothing from an unauthenticated frame is recorded
        if not hmac.compare_digest(expected, trailer[7:13]):
            return Verdict.BAD_SIGNATURE
        stream = (frame[5], frame[6], link_id)
        last = self._streams.get(stream)
        if last is None:
            if timestamp + _NEW_STREAM_MAX_LAG_10US < self.timestamp:
                return Verdict.STALE
        elif timestamp <= last:
            return Verdict.REPLAY
        self._streams[stream] = timestamp
        self.timestamp = max(self.timestamp, timestamp)
        return Verdict.OK


class Signer:
    """Signs outgoing frames with a strictly increasing timestamp."""

    def __init__(self, key: bytes, link_id: int = 0) -> None:
        if len(key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self._key = bytes(key)
        self.link_id = link_id
        self.timestamp = 0

    def sign(self, frame_without_signature: bytes, now_unix_s: float) -> bytes:
        """The 13-byte trailer for a frame whose incompat flags already say 'signed'."""
        self.timestamp = max(self.timestamp + 1, signing_timestamp(now_unix_s))
        ts = self.timestamp
        return struct.pack("<BQ", self.link_id, ts)[:7] + signature(self._key, frame_without_signature, self.link_id, ts)
