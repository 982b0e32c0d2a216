"""Presence and loss of vehicles: liveliness tokens, state and telemetry stamps (pure).

Three signals per vehicle: its agent's liveliness token, the last
:class:`~columba.gcs.protocol.AgentState` its agent published, and the last MAVLink
frame the vehicle itself sent to the monitor.  A vehicle is *lost* once its token is
gone, or when neither its state nor its telemetry has been heard for
``lost_timeout_s``; one never heard from at all is absent, not lost.

Every time here is the daemon's monotonic clock [s], passed in by the caller.  The
MAVLink listener stamps frames with wall time (its tlogs need it), so its stamps are
only compared with themselves: a stamp that changed since the last look counts as
heard at that look (:meth:`Presence.telemetry_seen`, called at the monitor rate).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from columba.gcs.protocol import AgentState


class Presence:
    """What the daemon last heard of each vehicle, and when.

    Writers run on Zenoh and monitor threads; each write is one dict assignment, which
    readers see whole.
    """

    def __init__(self, lost_timeout_s: float) -> None:
        if not (math.isfinite(lost_timeout_s) and lost_timeout_s > 0):
            raise ValueError(f"lost_timeout_s must be a positive number, got {lost_timeout_s!r}")
        self.lost_timeout_s = float(lost_timeout_s)
        self._token: dict[int, bool] = {}
        self._state: dict[int, tuple[AgentState, float]] = {}
        self._telemetry: dict[int, float] = {}  # heard at [monotonic s]
        self._frame_stamp: dict[int, float] = {}  # the listener's last stamp, as last seen

    # ------------------------------------------------------------------ input
    def token(self, sysid: int, up: bool) -> None:
        """The agent's liveliness token appeared (``up``) or went away."""
        self._token[sysid] = up

    def state(self, state: AgentState, at: float) -> None:
        """An agent state arrived at ``at``."""
        self._state[state.sysid] = (state, at)

    def telemetry(self, sysid: int, at: float) -> None:
        """A MAVLink frame from ``sysid`` was heard at ``at``."""
        self._telemetry[sysid] = at

    def telemetry_seen(self, stamps: Mapping[int, float], at: float) -> None:
        """The listener's last-frame stamps per sysid; each that changed since the last
        call counts as heard at ``at``."""
        for sysid, stamp in stamps.items():
            if self._frame_stamp.get(sysid) != stamp:
                self._frame_stamp[sysid] = stamp
                self._telemetry[sysid] = at

    # ------------------------------------------------------------------ queries
    def up(self, sysid: int) -> bool:
        """Its token is present."""
        return self._token.get(sysid, False)

    def lost(self, sysid: int, now: float) -> bool:
        """Token gone, or nothing (state or telemetry) heard for ``lost_timeout_s``."""
        if self._token.get(sysid) is False:
            return True
        state = self._state.get(sysid)
        heard = max(state[1] if state else -math.inf, self._telemetry.get(sysid, -math.inf))
        if not math.isfinite(heard):
            return False
        return now - heard > self.lost_timeout_s

    def last_state(self, sysid: int) -> AgentState | None:
        state = self._state.get(sysid)
        return state[0] if state else None

    def state_age_s(self, sysid: int, now: float) -> float | None:
        state = self._state.get(sysid)
        return now - state[1] if state else None

    def telemetry_age_s(self, sysid: int, now: float) -> float | None:
        heard = self._telemetry.get(sysid)
        return now - heard if heard is not None else None
