"""A swarm that stopped making progress: noticed, explained, ended (pure).

A vehicle that holds in the air where the tube is too narrow beside it cannot be
passed (:mod:`columba.planner.swarm.detour`); the vehicles behind it queue, safely,
for ever.  Without this the mission would end only at its time limit, minutes later,
with "time_limit" as the reason.  :class:`StallWatch` sees the queue form: no vehicle
still flying the tube gained ``min_progress_m`` of arc length for ``timeout_s``, counted
from the first progress (take-off and the wait for the others are no stall; a swarm
that never moves at all is the time limit's).  The
daemon then ends the mission (failure ``stalled``, the swarm lands) and
:func:`explain` says why, from the monitor's telemetry: which vehicles stand in the
tube and how much room the tube leaves beside each.

A swarm whose every vehicle still in the tube holds (PX4 hold, by its heartbeat: an
agent's fail-safe hold, a vehicle's own failsafe) for ``held_timeout_s`` is stalled as
well, without waiting for ``timeout_s``: nothing flies the tube any more.  A hold from a
link outage that its agent resumes from (``resume_after_s``, 1 s of fresh telemetry) ends
long before; measured on the sine tube with vehicle 9's law raising, the others past the
finish: the verdict 5 s after the last of them instead of 15.

Times are the daemon's monotonic clock [s], passed in.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from columba.planner.swarm.control import ControlParams
from columba.planner.swarm.detour import passage_room
from columba.planner.tube import Tube


class StallWatch:
    """When the swarm last made progress along the tube."""

    def __init__(self, timeout_s: float, min_progress_m: float = 0.2, held_timeout_s: float = 5.0) -> None:
        self.timeout_s = float(timeout_s)
        self.min_progress_m = float(min_progress_m)
        self.held_timeout_s = min(float(held_timeout_s), self.timeout_s)
        self._best: dict[int, float] = {}  # furthest arc length seen per vehicle [m]
        self._progress_at: float | None = None
        self._held_since: dict[int, float] = {}  # vehicle -> since when it holds
        self._moving: tuple[int, ...] = ()
        self._observed_at = -math.inf

    def observe(self, now: float, along: Mapping[int, float | None], moving: Iterable[int],
                holding: Iterable[int] = ()) -> None:
        """Arc lengths [m] of the vehicles ``moving`` (flying the tube, not finished, not lost);
        ``holding``: those of them in PX4 hold now."""
        moving = tuple(moving)
        self._moving = moving
        held = set(holding)
        if now - self._observed_at > 3.0:  # not watched in between (an operator's hold): afresh
            self._held_since = {}
        self._observed_at = now
        self._held_since = {i: self._held_since.get(i, now) for i in moving if i in held}
        for sysid in moving:
            s = along.get(sysid)
            if s is None or not math.isfinite(s):
                continue
            best = self._best.get(sysid)
            if best is None:
                self._best[sysid] = s
            elif s > best + self.min_progress_m:
                self._best[sysid] = s
                self._progress_at = now

    def stalled_for_s(self, now: float) -> float:
        return 0.0 if self._progress_at is None else now - self._progress_at

    def held_for_s(self, now: float) -> float:
        """How long every vehicle still flying the tube has held (0: one of them does not)."""
        if not self._moving or any(i not in self._held_since for i in self._moving):
            return 0.0
        return now - max(self._held_since[i] for i in self._moving)

    def stalled(self, now: float) -> bool:
        return self.stalled_for_s(now) > self.timeout_s or self.held_for_s(now) > self.held_timeout_s


def explain(tube: Tube, params: ControlParams, standing: Mapping[int, tuple[float, float]],
            waiting: Iterable[int], stalled_s: float, held_s: float = 0.0) -> str:
    """One line: who stands in the tube, how much room it leaves, who waits behind
    (``held_s`` > 0: every one of them has held that long)."""
    waiting = sorted(waiting)
    head = f"no progress for {stalled_s:.0f} s"
    if waiting and held_s > 0.0:
        head = f"every vehicle not past the finish (vehicles {_ranges(waiting)}) holding for {held_s:.0f} s"
    elif waiting:
        head += f" (vehicles {_ranges(waiting)} not past the finish)"
    if not standing:
        return head
    ids = sorted(standing)
    pts = np.array([standing[i] for i in ids], dtype=float)
    along = tube.project(pts).along
    parts = []
    for sysid, s, room in zip(ids, along, passage_room(tube, pts, params)):
        verdict = "passable" if room.passable else "too narrow to pass"
        parts.append(f"vehicle {sysid} stands in the tube at s = {s:.1f} m, leaving {room.left_m:.2f} m and "
                     f"{room.right_m:.2f} m beside it ({room.need_m:.2f} m needed: {verdict})")
    return head + ": " + "; ".join(parts)


def _ranges(ids: list[int]) -> str:
    out: list[str] = []
    start = prev = ids[0]
    for i in ids[1:] + [None]:  # type: ignore[list-item]
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ",".join(out)
