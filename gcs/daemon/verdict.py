"""The verdict and failure policy: which in-flight events are failures, which of them
count, and when a flying mission ends ``completed`` or ``failed`` (pure: times are
passed in).

Failures: a vehicle lost (:mod:`columba.gcs.daemon.presence`), a new conflict (two
vehicles closer than ``2 r_p``), tube exit, obstacle contact (a vehicle's disc touching
an obstacle) or disc exit (its disc partly outside the tube) counted by the safety
monitor, every vehicle lost, and the time limit.  Each is logged with whether it counts (the
:class:`~columba.gcs.daemon.config.FailurePolicy`; the last two always count).  A flying
mission ends when every vehicle not lost is past the finishing line, when every vehicle
is lost, or when its flight time (holds excluded) exceeds the limit: ``failed`` if any
logged failure counts, else ``completed``.

Failures are stamped with wall time (they are reported next to the monitor's events);
the flight time is measured on the monotonic clock (:class:`FlightTimer`).

The result splits the flown pass-through time: ``takeoff_time_s`` from the start command
to the first instant every vehicle not lost was at the mission altitude in offboard
(:meth:`Verdict.airborne`, latched once), and ``transit_time_s`` from then to the last
vehicle past the finishing line -- the part the offline ``columba simulate`` models.
"""

from __future__ import annotations

from collections.abc import Container, Iterable
from dataclasses import dataclass
from typing import Any

from columba.gcs.daemon.config import FailurePolicy, GcsConfig
from columba.gcs.protocol import ControllerMessage


def time_limit_s(config: GcsConfig, controller: ControllerMessage) -> float:
    """The mission's flight-time limit: the configured timeout, else the plan's
    ``time_limit_s`` plus the take-off allowance."""
    if config.mission_timeout_s is not None:
        return config.mission_timeout_s
    return controller.time_limit_s + config.takeoff_allowance_s


class FlightTimer:
    """Time flown since the first start command, time spent holding excluded [monotonic s]."""

    def __init__(self) -> None:
        self.started: float | None = None
        self.held_s = 0.0
        self.hold_since: float | None = None

    def start(self, now: float) -> None:
        """A start command: the first starts the flight, the next ones end a hold."""
        if self.started is None:
            self.started = now
        if self.hold_since is not None:
            self.held_s += now - self.hold_since
            self.hold_since = None

    def hold(self, now: float) -> None:
        if self.hold_since is None:
            self.hold_since = now

    def recover(self, now: float, *, started_ago_s: float, holding: bool) -> None:
        """Take up a flight after a restart: it started ``started_ago_s`` ago (holds
        before the restart are not known and count as flown)."""
        self.started = now - started_ago_s
        self.held_s = 0.0
        self.hold_since = now if holding else None

    def flown_s(self, now: float) -> float:
        if self.started is None:
            return 0.0
        holding = now - self.hold_since if self.hold_since is not None else 0.0
        return now - self.started - self.held_s - holding


@dataclass(frozen=True)
class Ending:
    """Why a flying mission ends now: ``passed`` (``passed_at``: when the last vehicle
    crossed the finishing line [wall s]), ``all_vehicles_lost`` or ``time_limit`` (then
    ``failure`` is the failure to log first)."""

    reason: str
    passed_at: float | None = None
    failure: dict[str, Any] | None = None


class Verdict:
    """One mission's failure log and lost vehicles, and the rules that end it."""

    def __init__(self, policy: FailurePolicy, sysids: Iterable[int], time_limit_s: float, *,
                 failures: Iterable[dict[str, Any]] = (), lost: Iterable[int] = (),
                 takeoff_at: float | None = None) -> None:
        self.policy = policy
        self.sysids = [int(i) for i in sysids]
        self.time_limit_s = float(time_limit_s)
        self.failures: list[dict[str, Any]] = list(failures)
        self.lost: set[int] = set(lost)
        self.takeoff_at = None if takeoff_at is None else float(takeoff_at)  # [wall s]

    def airborne(self, ready: bool, t: float) -> bool:
        """Latch the end of the take-off at ``t`` [wall s] the first time ``ready`` (every
        vehicle not lost at the mission altitude in offboard); True when it latched now."""
        if self.takeoff_at is None and ready:
            self.takeoff_at = float(t)
            return True
        return False

    # ------------------------------------------------------------------ failures
    @staticmethod
    def failure(kind: str, t: float, *, counts: bool, **data: Any) -> dict[str, Any]:
        return {"kind": kind, "t": round(t, 3), "counts": counts, **data}

    def record(self, failure: dict[str, Any]) -> bool:
        """Log a failure; returns whether it aborts the mission (it counts and the policy
        says ``abort_on_failure``)."""
        self.failures.append(failure)
        return bool(failure["counts"]) and self.policy.abort_on_failure

    def presence(self, lost_now: Container[int], up: Container[int], t: float) -> list[dict[str, Any]]:
        """Mark the vehicles lost now; a lost one whose token is back is flying again (its
        failure stays logged).  Returns a ``lost_vehicle`` failure per newly lost vehicle."""
        new = []
        for sysid in self.sysids:
            if sysid in lost_now and sysid not in self.lost:
                self.lost.add(sysid)
                new.append(self.failure("lost_vehicle", t, sysid=sysid, counts=self.policy.lost_vehicle))
            elif sysid not in lost_now and sysid in self.lost and sysid in up:
                self.lost.discard(sysid)
        return new

    def monitor_failure(self, *, conflicts: int, tube_exits: int, t: float, obstacle_contacts: int = 0,
                        disc_exits: int = 0) -> list[dict[str, Any]]:
        """A ``conflict`` / ``tube_exit`` / ``obstacle_contact`` / ``disc_exit`` failure
        when the monitor's count grew past the logged ones (``count``: the monitor's
        total then)."""
        new = []
        p = self.policy
        for kind, count, counts in (("conflict", conflicts, p.conflict),
                                    ("tube_exit", tube_exits, p.tube_exit),
                                    ("obstacle_contact", obstacle_contacts, p.obstacle_contact),
                                    ("disc_exit", disc_exits, p.disc_exit)):
            if count > sum(1 for f in self.failures if f["kind"] == kind):
                new.append(self.failure(kind, t, count=count, counts=counts))
        return new

    # ------------------------------------------------------------------ the end
    def flying(self) -> list[int]:
        """The vehicles not lost."""
        return [i for i in self.sysids if i not in self.lost]

    def ending(self, *, passed: bool, passed_at: float | None, flown_s: float, t: float) -> Ending | None:
        """Whether a flying mission ends now.

        ``passed``: every vehicle of :meth:`flying` is past the finishing line, the last
        at ``passed_at`` (None: unknown, then ``t``).
        """
        flying = self.flying()
        if flying and passed:
            return Ending("passed", passed_at=passed_at if passed_at is not None else t)
        if not flying:
            return Ending("all_vehicles_lost", failure=self.failure("all_vehicles_lost", t, counts=True))
        if flown_s > self.time_limit_s:
            return Ending("time_limit", failure=self.failure("time_limit", t, limit_s=self.time_limit_s,
                                                             counts=True))
        return None

    @property
    def failed(self) -> bool:
        return any(f["counts"] for f in self.failures)

    @property
    def outcome(self) -> str:
        return "failed" if self.failed else "completed"

    # ------------------------------------------------------------------ numbers
    def result(self, metrics: dict[str, Any], *, completed: bool, started_at: float | None, now: float,
               passed_at: float | None = None) -> dict[str, Any]:
        """The mission's numbers, from the monitor's ``metrics``.

        ``pass_through_time_s``: from the start command to the last vehicle past the
        finishing line, whenever they all passed, failed or not; ``takeoff_time_s`` and
        ``transit_time_s`` split it at :attr:`takeoff_at` (None while unknown).  Times in wall s.
        """
        through = round(passed_at - started_at, 3) if (passed_at is not None and started_at is not None) else None
        up = self.takeoff_at
        return {
            "completed": completed,
            "pass_through_time_s": through,
            "takeoff_time_s": round(up - started_at, 3) if (up is not None and started_at is not None) else None,
            "transit_time_s": round(passed_at - up, 3) if (up is not None and passed_at is not None) else None,
            "elapsed_s": round(now - started_at, 3) if started_at is not None else None,
            "min_separation_m": metrics["min_separation_m"],
            "conflicts": metrics["conflicts"],
            "conflict_distance_m": metrics["conflict_distance_m"],
            "min_boundary_clearance_m": metrics["min_boundary_clearance_m"],
            "tube_exits": metrics["tube_exits"],
            "min_disc_boundary_clearance_m": metrics.get("min_disc_boundary_clearance_m"),
            "disc_exits": metrics.get("disc_exits", 0),
            "min_disc_obstacle_gap_m": metrics.get("min_disc_obstacle_gap_m"),
            "obstacle_contacts": metrics.get("obstacle_contacts", 0),
            "finished": metrics["finished"],
            "count": metrics["count"],
            "lost_vehicles": sorted(self.lost),
            "failures": [f for f in self.failures if f["counts"]],
        }

    def snapshot(self, metrics: dict[str, Any]) -> dict[str, Any]:
        """The monitor's metrics plus the failure log and lost set (what a restart restores)."""
        return {**metrics, "failures": self.failures, "lost_sysids": sorted(self.lost), "takeoff_at": self.takeoff_at}
