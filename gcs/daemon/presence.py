"""Presence and loss of vehicles: liveliness tokens, state and telemetry stamps (pure).

Three signals per vehicle: its agent's liveliness token, the last
:class:`~columba.gcs.protocol.AgentState` its agent published, and the last MAVLink
frame the vehicle itself sent to the monitor.  A vehicle is *lost* once its token is
gone, or, once its agent has been heard, when its agent's states stop for
``lost_timeout_s`` *whatever its telemetry says*: a frozen agent (SIGSTOP, a hung
process) keeps its Zenoh session, hence its token, for the session's lease (about
10 s), and its vehicle keeps streaming telemetry while its failsafe holds it, yet
nobody flies it.  A vehicle no agent ever spoke for is lost when its telemetry stops
for ``lost_timeout_s``; one never heard from at all is absent, not lost.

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

    #: a withdrawn token counts only once it has stayed withdrawn this long [s]: when a
    #: router goes away every token is withdrawn at once, before anybody can tell that
    #: it is the router, not the agents, that went (the daemon checks its own link)
    TOKEN_GRACE_S = 0.5

    def __init__(self, lost_timeout_s: float) -> None:
        if not (math.isfinite(lost_timeout_s) and lost_timeout_s > 0):
            raise ValueError(f"lost_timeout_s must be a positive number, got {lost_timeout_s!r}")
        self.lost_timeout_s = float(lost_timeout_s)
        self._token: dict[int, bool] = {}
        self._withdrawn_at: dict[int, float] = {}  # [monotonic s]
        self._state: dict[int, tuple[AgentState, float]] = {}
        self._telemetry: dict[int, float] = {}  # heard at [monotonic s]
        self._frame_stamp: dict[int, float] = {}  # the listener's last stamp, as last seen

    # ------------------------------------------------------------------ input
    def token(self, sysid: int, up: bool, at: float | None = None) -> None:
        """The agent's liveliness token appeared (``up``) or went away (at ``at``; None:
        long enough ago to count at once)."""
        self._token[sysid] = up
        if not up:
            self._withdrawn_at[sysid] = -math.inf if at is None else at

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
        """Token gone, or its agent silent (else its telemetry) for ``lost_timeout_s``."""
        return self.lost_reason(sysid, now) is not None

    def lost_reason(self, sysid: int, now: float) -> str | None:
        """Why ``sysid`` is lost now (None: it is not), for the log and the status."""
        if self._token.get(sysid) is False and now - self._withdrawn_at.get(sysid, -math.inf) >= self.TOKEN_GRACE_S:
            return "agent gone (its liveliness token was withdrawn)"
        state = self._state.get(sysid)
        telemetry = self._telemetry.get(sysid)
        if state is not None:
            silent = now - state[1]
            if silent <= self.lost_timeout_s:
                return None
            seen = f"telemetry {now - telemetry:.1f} s old" if telemetry is not None else "no telemetry"
            return f"agent silent for {silent:.1f} s ({seen})"
        if telemetry is not None and now - telemetry > self.lost_timeout_s:
            return f"no agent, telemetry silent for {now - telemetry:.1f} s"
        return None

    def last_state(self, sysid: int) -> AgentState | None:
        state = self._state.get(sysid)
        return state[0] if state else None

    def state_age_s(self, sysid: int, now: float) -> float | None:
        state = self._state.get(sysid)
        return now - state[1] if state else None

    def telemetry_age_s(self, sysid: int, now: float) -> float | None:
        heard = self._telemetry.get(sysid)
        return now - heard if heard is not None else None
