"""Telemetry logs: every vehicle's raw MAVLink stream as a ``.tlog`` file.

The format is the one MAVProxy, QGroundControl and pymavlink use: each record is an
8-byte big-endian Unix timestamp in microseconds followed by one raw MAVLink frame.
``pymavlink.mavutil.mavlink_connection("vehicle-003.tlog")`` and ``mavlogdump.py`` read
it back.  One file per vehicle (``vehicle-<sysid, 3 digits>.tlog``) in the tlog
directory; a restarted daemon appends to the same files.

Writes are buffered and flushed at least every ``flush_interval_s`` so a crash loses at
most that much; :meth:`TlogRecorder.close` flushes everything.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

_STAMP = struct.Struct(">Q")


def tlog_name(sysid: int) -> str:
    return f"vehicle-{sysid:03d}.tlog"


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
            f = self._files.get(sysid)
            if f is None:
                f = open(self.path(sysid), "ab")  # noqa: SIM115 - kept open for the run
                self._files[sysid] = f
            f.write(_STAMP.pack(stamp_us) + frame)
            self.frames_written += 1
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

    def _flush_locked(self) -> None:
        for f in self._files.values():
            f.flush()

    @property
    def paths(self) -> list[Path]:
        with self._lock:
            return [self.path(sysid) for sysid in sorted(self._files)]
