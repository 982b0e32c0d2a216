"""The status reply (``mission/status``), built in one place from what the daemon tracks.

Keys: ``gcs_time`` [Unix s], ``command`` (the latest SwarmCommand), ``mavlink_port``,
``mission_id``, ``phase``, ``vehicles``, ``monitor`` and ``result``; with a mission also
``name``, ``version``, ``started_at`` [Unix s], ``elapsed_s`` (in flight),
``tube_length_m``, ``vehicles_up``, ``vehicles_lost``, ``events`` (the last 20
conflicts/exits) and ``failures``.  Each of ``vehicles`` (one per planned vehicle):
``sysid`` (the vehicle id, :mod:`columba.planner.mission.ids`; the MAVLink sysid in a
mission of one network), ``label`` (``"17"``, or ``"2:17"`` -- network 2, sysid 17 --
in a mission of several MAVLink networks), ``network`` and ``mavlink_sysid``, ``up``
(liveliness token present), ``lost``, ``lost_reason``, ``state_age_s``,
``telemetry_age_s``, ``armed`` / ``custom_mode`` (latest HEARTBEAT), from the monitor
``xy`` [m], ``altitude_m``, ``along_m``, ``progress`` (0..1), ``boundary_distance_m``,
``finished``, and ``agent`` (what the agent reports, not used for safety, or None).
``monitor`` is :meth:`columba.gcs.daemon.monitor.SafetyMonitor.metrics` without the events:
``min_separation_m``, ``conflicts``, ``min_boundary_clearance_m``, ``tube_exits``, the disc
figures ``min_disc_boundary_clearance_m``, ``disc_exits``, ``min_disc_obstacle_gap_m``,
``obstacle_contacts`` (and who: ``disc_exited_sysids``, ``contact_sysids``),
``dropped_samples`` and the counts; ``result`` (once the verdict is given) repeats them.
Always, from the daemon: ``dropped_states`` (agent states refused by
:mod:`columba.gcs.admission`, ``{sender sysid: {reason: count}}``) and ``security``
(``enabled``, the ``credentials`` file).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from columba.gcs.daemon.monitor import SafetyMonitor
from columba.gcs.daemon.phases import IN_FLIGHT
from columba.gcs.daemon.presence import Presence
from columba.gcs.daemon.store import MissionRecord
from columba.gcs.protocol import SwarmCommand
from columba.planner.mission.ids import NETWORK_SIZE, label, split

ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode
EVENTS_SHOWN = 20


def idle_report(*, wall: float, command: SwarmCommand | None, mavlink_port: int | None) -> dict[str, Any]:
    """The reply when no mission is current."""
    return {**_base(wall, command, mavlink_port), "mission_id": None, "phase": "idle", "vehicles": [],
            "monitor": None, "result": None}


def mission_report(
    *,
    wall: float,
    now: float,
    command: SwarmCommand | None,
    mavlink_port: int | None,
    record: MissionRecord,
    sysids: Iterable[int],
    tube_length_m: float,
    monitor: SafetyMonitor,
    failures: list[dict[str, Any]],
    presence: Presence,
    heartbeats: Mapping[int, tuple[int, int]],
    network_size: int = NETWORK_SIZE,
) -> dict[str, Any]:
    """The reply for the current mission; ``wall`` [Unix s] for stamps, ``now``
    [monotonic s] for the ages."""
    sysids = list(sysids)
    count = max(sysids, default=0)
    vehicles = [_vehicle(sysid, now, monitor, presence, heartbeats.get(sysid), count, network_size)
                for sysid in sysids]
    metrics = monitor.metrics()
    started = record.started_at
    return {
        **_base(wall, command, mavlink_port),
        "mission_id": record.id,
        "name": record.name,
        "version": record.version,
        "phase": record.phase,
        "started_at": started,
        "elapsed_s": round(wall - started, 3) if started is not None and record.phase in IN_FLIGHT else None,
        "tube_length_m": round(tube_length_m, 4),
        "vehicles": vehicles,
        "vehicles_up": sum(v["up"] for v in vehicles),
        "vehicles_lost": [v["sysid"] for v in vehicles if v["lost"]],
        "monitor": {k: v for k, v in metrics.items() if k != "events"},
        "events": metrics["events"][-EVENTS_SHOWN:],
        "failures": failures,
        "result": record.result,
    }


def _base(wall: float, command: SwarmCommand | None, mavlink_port: int | None) -> dict[str, Any]:
    return {
        "gcs_time": wall,
        "command": command.model_dump(mode="json") if command is not None else None,
        "mavlink_port": mavlink_port,
    }


def _vehicle(sysid: int, now: float, monitor: SafetyMonitor, presence: Presence,
             heartbeat: tuple[int, int] | None, count: int, network_size: int) -> dict[str, Any]:
    state_age = presence.state_age_s(sysid, now)
    telemetry_age = presence.telemetry_age_s(sysid, now)
    state = presence.last_state(sysid)
    network, mavlink_sysid = split(sysid, network_size)
    return {
        "sysid": sysid,
        "label": label(sysid, count, network_size),
        "network": network,
        "mavlink_sysid": mavlink_sysid,
        "up": presence.up(sysid),
        "lost": presence.lost(sysid, now),
        "lost_reason": presence.lost_reason(sysid, now),
        "state_age_s": round(state_age, 3) if state_age is not None else None,
        "telemetry_age_s": round(telemetry_age, 3) if telemetry_age is not None else None,
        "armed": bool(heartbeat[0] & ARMED) if heartbeat else None,
        "custom_mode": heartbeat[1] if heartbeat else None,
        **monitor.progress(sysid),
        "agent": (
            {"along_m": round(state.along, 3), "flags": state.flags, "finished": state.finished}
            if state is not None else None
        ),
    }
