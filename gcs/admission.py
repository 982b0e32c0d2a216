"""Which agent states are believed: parse, bounds, identity, time and continuity checks.

Every receiver of :class:`~columba.gcs.protocol.AgentState` publications (each agent
process, the GCS daemon) passes them through a :class:`StateGate` first.  Zenoh's access
control already keeps strangers and other agents off a vehicle's state key
(:mod:`columba.gcs.security`); this is the second line, and the only one on a lab bench
with security off.  A state is used only if:

* it parses (``malformed``) and the sysid inside is the one its key names
  (``key_mismatch``) and the plan flies it (``not_in_plan``);
* every number is finite (``non_finite``);
* its positions lie inside the plan's area: the bounding box of the tube and the start
  grid, plus ``AREA_MARGIN_M`` (``out_of_area``); its along-tube arc length within the
  tube's length plus that margin;
* its speeds (velocity and commanded velocity) are at most ``SPEED_FACTOR`` v_max +
  ``SPEED_SLACK_M_S`` (``too_fast``);
* its stamp is at most ``FUTURE_TOLERANCE_S`` ahead of the receiver's clock
  (``future_stamp``; the computers' clocks must agree that well, as with NTP or GPS
  time) and newer than the sender's last admitted one (``not_newer``: reordered or
  duplicated in transit, also a replay);
* it does not teleport: its position is within what ``too_fast`` allows of the last
  admitted one, plus ``JUMP_SLACK_M`` (``teleport``).  A sender silent for
  ``TRACK_RESET_S`` starts a new track (so a restarted agent is heard again).

Anything else is dropped and counted per sender (the sysid its key names) and reason:
``counts`` is what ``columba mission status`` shows as ``dropped_states``.  A forged
state that passes every check (possible only without access control) can move a vehicle's
believed position no further than its real motion could, for at most the future
tolerance.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable
from dataclasses import dataclass

from columba.planner.mission.ids import MAX_VID

AREA_MARGIN_M = 20.0
SPEED_FACTOR = 1.5
SPEED_SLACK_M_S = 1.0
FUTURE_TOLERANCE_S = 1.0
JUMP_SLACK_M = 1.0
TRACK_RESET_S = 2.0
MAX_SYSID = MAX_VID  # vehicle ids (planner/mission/ids.py), not one network's sysids

REASONS = ("malformed", "key_mismatch", "not_in_plan", "non_finite", "out_of_area", "too_fast",
           "future_stamp", "not_newer", "teleport")


@dataclass(frozen=True)
class AdmissionLimits:
    """What a plausible state of this plan looks like (see the module docstring)."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    along_max: float  # [m]
    speed_max: float  # [m/s]
    sysids: frozenset[int]

    @classmethod
    def for_plan(cls, plan: object) -> "AdmissionLimits":
        """From a :class:`~columba.gcs.protocol.SwarmPlan`."""
        tube = plan.tube  # type: ignore[attr-defined]
        r = max(tube.radius)
        xs = [x for x, _ in tube.centerline] + [v.start_xy[0] for v in plan.vehicles]  # type: ignore[attr-defined]
        ys = [y for _, y in tube.centerline] + [v.start_xy[1] for v in plan.vehicles]  # type: ignore[attr-defined]
        m = AREA_MARGIN_M + r
        v_max = plan.controller.v_max  # type: ignore[attr-defined]
        return cls(min(xs) - m, min(ys) - m, max(xs) + m, max(ys) + m, tube.length_m + AREA_MARGIN_M,
                   SPEED_FACTOR * v_max + SPEED_SLACK_M_S,
                   frozenset(v.sysid for v in plan.vehicles))  # type: ignore[attr-defined]


class StateGate:
    """Admits or drops states, counting drops per sender and reason (thread-safe)."""

    def __init__(self, limits: AdmissionLimits | None = None) -> None:
        self._limits = limits
        self._last: dict[int, tuple[float, float, float]] = {}  # sysid -> (stamp, x, y) last admitted
        self._lock = threading.Lock()
        self.counts: dict[int, dict[str, int]] = {}
        self.admitted = 0

    @property
    def limits(self) -> AdmissionLimits | None:
        return self._limits

    def set_limits(self, limits: AdmissionLimits | None) -> None:
        self._limits = limits

    def drop(self, sender: int, reason: str) -> str:
        with self._lock:
            per = self.counts.setdefault(sender, {})
            per[reason] = per.get(reason, 0) + 1
        return reason

    def dropped(self) -> int:
        with self._lock:
            return sum(sum(v.values()) for v in self.counts.values())

    def snapshot(self) -> dict[str, dict[str, int]]:
        """``{sender: {reason: count}}`` (JSON-ready: string keys)."""
        with self._lock:
            return {str(k): dict(v) for k, v in sorted(self.counts.items())}

    def admit(self, key_sysid: int, state: object, now: float) -> str | None:
        """None if ``state`` (an AgentState heard on the state key of ``key_sysid``) may be
        used, else the reason it was dropped.  ``now``: the receiver's wall time [s]."""
        s = state
        sysid = s.sysid  # type: ignore[attr-defined]
        if sysid != key_sysid:
            return self.drop(key_sysid, "key_mismatch")
        lim = self._limits
        if lim is not None and sysid not in lim.sysids:
            return self.drop(key_sysid, "not_in_plan")
        stamp = s.stamp  # type: ignore[attr-defined]
        xi, v, p, v_cmd = s.xi, s.v, s.p, s.v_cmd  # type: ignore[attr-defined]
        along = s.along  # type: ignore[attr-defined]
        if not math.isfinite(stamp + along + xi[0] + xi[1] + v[0] + v[1] + p[0] + p[1] + v_cmd[0] + v_cmd[1]):
            return self.drop(key_sysid, "non_finite")
        if stamp > now + FUTURE_TOLERANCE_S:
            return self.drop(key_sysid, "future_stamp")
        if lim is not None:
            if not (_inside(lim, xi) and _inside(lim, p) and -AREA_MARGIN_M <= along <= lim.along_max):
                return self.drop(key_sysid, "out_of_area")
            if math.hypot(*v) > lim.speed_max or math.hypot(*v_cmd) > lim.speed_max:
                return self.drop(key_sysid, "too_fast")
        with self._lock:
            last = self._last.get(sysid)
            if last is not None:
                t0, x0, y0 = last
                if stamp <= t0:
                    reason: str | None = "not_newer"
                elif stamp - t0 < TRACK_RESET_S and lim is not None and \
                        math.hypot(p[0] - x0, p[1] - y0) > lim.speed_max * (stamp - t0) + JUMP_SLACK_M:
                    reason = "teleport"
                else:
                    reason = None
                if reason is not None:
                    per = self.counts.setdefault(key_sysid, {})
                    per[reason] = per.get(reason, 0) + 1
                    return reason
            self._last[sysid] = (stamp, p[0], p[1])
            self.admitted += 1
        return None

    def forget(self, sysids: Iterable[int]) -> None:
        """Start new tracks for these senders (e.g. a new plan version)."""
        with self._lock:
            for i in sysids:
                self._last.pop(i, None)


def _inside(lim: AdmissionLimits, xy: tuple[float, float]) -> bool:
    return lim.x_min <= xy[0] <= lim.x_max and lim.y_min <= xy[1] <= lim.y_max
