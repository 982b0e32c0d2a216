"""Telemetry logs: every vehicle's raw MAVLink stream as a ``.tlog`` file.

The format is the one MAVProxy, QGroundControl and pymavlink use: each record is an
8-byte big-endian Unix timestamp in microseconds followed by one raw MAVLink frame.
``pymavlink.mavutil.mavlink_connection("vehicle-003.tlog")`` and ``mavlogdump.py`` read
it back.  One file per vehicle (``vehicle-<vid, at least 3 digits>.tlog``) in the tlog
directory; a restarted daemon appends to the same files.  The vid is the vehicle id
(:mod:`columba.planner.mission.ids`): in a mission of one MAVLink network the sysid; in
one of several, the frames inside carry the sysid of the vehicle's own network
(``vehicle-300.tlog`` of a 254-vehicle network is network 1's sysid 46).

Records are buffered per vehicle and written with one ``write`` of whole records at
least every ``flush_interval_s`` (or every 64 KiB), so a killed daemon loses at most that
much and never leaves half a record for the next run to append after;
:meth:`TlogRecorder.close` writes everything.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

_STAMP = struct.Struct(">Q")
_FLUSH_BYTES = 64 * 1024


def tlog_name(vid: int) -> str:
    return f"vehicle-{vid:03d}.tlog"


class TlogRecorder:
    """Appends raw frames to one ``.tlog`` file per source system id. Thread-safe."""

    def __init__(
        self,
        directory: str | Path,
        *,
        flush_interval_s: float = 1.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._flush_interval_s = flush_interval_s
        self._clock = clock
        self._files: dict[int, BinaryIO] = {}
        self._pending: dict[int, bytearray] = {}
        self._last_flush = clock()
        self._lock = threading.Lock()
        self._closed = False
        self.frames_written = 0

    def path(self, sysid: int) -> Path:
        return self.directory / tlog_name(sysid)

    def record(self, sysid: int, frame: bytes, stamp_s: float | None = None) -> None:
        """Append one raw MAVLink frame from ``sysid`` received at ``stamp_s`` [Unix s]."""
        now = self._clock()
        stamp_us = int(round((now if stamp_s is None else stamp_s) * 1e6))
        with self._lock:
            if self._closed:
                return
            buf = self._pending.get(sysid)
            if buf is None:
                buf = self._pending[sysid] = bytearray()
            buf += _STAMP.pack(stamp_us)
            buf += frame
            self.frames_written += 1
            if len(buf) >= _FLUSH_BYTES:
                self._write_locked(sysid)
            if now - self._last_flush >= self._flush_interval_s:
                self._flush_locked()
                self._last_flush = now

    def flush(self) -> None:
        with self._lock:
            self._flush_locked()

    def close(self) -> None:
        with self._lock:
            self._flush_locked()
            for f in self._files.values():
                f.close()
            self._files.clear()
            self._closed = True

    def _write_locked(self, sysid: int) -> None:
        buf = self._pending[sysid]
        if not buf:
            return
        f = self._files.get(sysid)
        if f is None:
            # unbuffered: each write() below is whole records, in one system call
            f = self._files[sysid] = open(self.path(sysid), "ab", buffering=0)  # noqa: SIM115
        f.write(buf)
        buf.clear()

    def _flush_locked(self) -> None:
        for sysid in self._pending:
            self._write_locked(sysid)

    @property
    def paths(self) -> list[Path]:
        with self._lock:
            return [self.path(sysid) for sysid in sorted(self._pending)]
