"""Time as a dependency: the daemon and the agents read the clock through one object.

Two readings, because they answer different questions:

* ``monotonic()`` [s]: for timeouts, ages and periods inside one process (never jumps);
* ``wall()`` [Unix s]: for stamps that other processes compare (plan ``issued_at``,
  agent states), since only wall time means the same thing on two machines.

:class:`SystemClock` is the real one.  :class:`ManualClock` is set and advanced by hand,
so the timing rules (stale states, silent neighbours, a late loop, a lost vehicle) are
tested without sleeping; it keeps ``wall - monotonic`` constant, as a system whose wall
clock is not stepped does.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def monotonic(self) -> float: ...

    def wall(self) -> float: ...


class SystemClock:
    """``time.monotonic`` and ``time.time``."""

    __slots__ = ()

    def monotonic(self) -> float:
        return time.monotonic()

    def wall(self) -> float:
        return time.time()


SYSTEM_CLOCK = SystemClock()


class ManualClock:
    """A clock that moves only when told to (thread-safe)."""

    def __init__(self, monotonic_s: float = 1000.0, wall_s: float = 1_700_000_000.0) -> None:
        self._mono = float(monotonic_s)
        self._offset = float(wall_s) - float(monotonic_s)
        self._lock = threading.Lock()

    def monotonic(self) -> float:
        with self._lock:
            return self._mono

    def wall(self) -> float:
        with self._lock:
            return self._mono + self._offset

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"a clock does not run backwards: advance({seconds})")
        with self._lock:
            self._mono += float(seconds)
