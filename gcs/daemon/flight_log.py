"""A flown passage read back from the daemon's ``.tlog`` files (the vehicles' own telemetry).

:func:`read_tlogs` collects every vehicle's ``LOCAL_POSITION_NED`` (time-stamped with the
instant the vehicle took it: its ``time_boot_ms`` mapped onto the tlog records' Unix
seconds by :class:`~columba.gcs.mavlink.boot_clock.BootClock`, as the daemon's monitor
does, so a jittery link moves no sample) and :func:`flown_passage` resamples them on a common clock
and replays them through :class:`columba.planner.swarm.metrics.PassageRecorder`, giving a
:class:`columba.planner.swarm.simulation.SimResult` of what was actually flown, so the offline
figures (:mod:`columba.gcs.figures.swarm`) draw real flights too.  An observer of the run, not
part of it: nothing here runs while vehicles fly.
"""

from __future__ import annotations

import glob
import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from columba.gcs.mavlink.boot_clock import BootClock
from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic, LocalFrame

FloatArray = NDArray[np.float64]


def read_tlogs(directory: str | Path,
               anchor: Geodetic | tuple[float, float, float] | None = None) -> dict[int, FloatArray]:
    """vid -> rows ``(unix_time_s, x, y, altitude_m, vx, vy)`` in the plane, by time.

    A file ``vehicle-<vid>.tlog`` is that vehicle's (the daemon records one file per
    vehicle id: in a mission of several MAVLink networks the frames' sysid is the one in
    its network, :mod:`columba.planner.mission.ids`); another file's frames are keyed by
    their MAVLink sysid.

    Each vehicle's LOCAL_POSITION_NED is about its own EKF origin: it is mapped through
    the GPS_GLOBAL_ORIGIN recorded in the same tlog (the latest before the sample, or
    the first one for samples before it: an origin holds until the EKF is reset) and
    the mission's ``anchor`` (None: the default).  A vehicle without a recorded origin
    has no rows.
    """
    from pymavlink import mavutil

    a = DEFAULT_ANCHOR if anchor is None else anchor if isinstance(anchor, Geodetic) else Geodetic(*anchor)
    out: dict[int, list[tuple[float, ...]]] = {}
    for path in sorted(glob.glob(str(Path(directory) / "*.tlog"))):
        named = re.fullmatch(r"vehicle-(\d+)\.tlog", Path(path).name)
        file_vid = int(named.group(1)) if named else None
        conn = mavutil.mavlink_connection(path)
        raw: dict[int, list[tuple[float, ...]]] = {}
        clock = BootClock()
        frames: dict[int, LocalFrame] = {}
        first: dict[int, LocalFrame] = {}
        try:
            while True:
                msg = conn.recv_match(type=["LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN"])
                if msg is None:
                    break
                sysid = msg.get_srcSystem() if file_vid is None else file_vid
                if msg.get_type() == "GPS_GLOBAL_ORIGIN":
                    try:
                        frames[sysid] = LocalFrame(Geodetic.from_mavlink(msg.latitude, msg.longitude, msg.altitude), a)
                    except ValueError:
                        continue
                    first.setdefault(sysid, frames[sysid])
                    continue
                taken = clock.stamp(sysid, msg.time_boot_ms, float(msg._timestamp))
                row = (taken, float(msg.x), float(msg.y), float(msg.z), float(msg.vx), float(msg.vy))
                frame = frames.get(sysid)
                if frame is None:
                    raw.setdefault(sysid, []).append(row)  # mapped once the origin is read
                else:
                    out.setdefault(sysid, []).append(_plane_row(frame, row))
        finally:
            conn.close()
        for sysid, rows in raw.items():
            if sysid in first:
                out.setdefault(sysid, []).extend(_plane_row(first[sysid], row) for row in rows)
    return {sysid: np.array(sorted(rows)) for sysid, rows in out.items() if rows}


def _plane_row(frame: LocalFrame, row: tuple[float, ...]) -> tuple[float, ...]:
    t, north, east, down, v_north, v_east = row
    x, y, up = frame.to_plane(north, east, down)
    return (t, x, y, up, v_east, v_north)


def flown_passage(plan, tracks: dict[int, FloatArray], *, t0: float, t1: float | None = None, dt: float = 0.05,
                  obstacles=None):
    """The flown passage between Unix times ``t0`` and ``t1`` as a ``SimResult``.

    ``plan`` is the :class:`~columba.gcs.protocol.SwarmPlan` that was flown.  Vehicles are
    sampled by linear interpolation every ``dt`` [s] (the telemetry rate is 20-30 Hz);
    the metrics come from :class:`~columba.planner.swarm.metrics.PassageRecorder` on those samples
    (``obstacles``: the mission's :class:`~columba.planner.mission.geometry.Obstacles`, for the
    disc-to-obstacle figures).
    """
    from columba.planner.swarm.field import CALM
    from columba.planner.swarm.hierarchy import Hierarchy
    from columba.planner.swarm.metrics import PassageRecorder
    from columba.planner.swarm.simulation import SimResult

    ids = tuple(sorted(vp.sysid for vp in plan.vehicles if vp.sysid in tracks))
    if not ids:
        raise ValueError("no telemetry of any plan vehicle")
    end = min(float(tracks[i][-1, 0]) for i in ids)
    t1 = end if t1 is None else min(t1, end)
    start = max(t0, max(float(tracks[i][0, 0]) for i in ids))
    if t1 <= start:
        raise ValueError("the telemetry does not cover the flight")
    times = np.arange(start, t1, dt)
    pos = np.empty((len(times), len(ids), 2))
    vel = np.empty_like(pos)
    for k, i in enumerate(ids):
        tr = tracks[i]
        for c in range(2):
            pos[:, k, c] = np.interp(times, tr[:, 0], tr[:, 1 + c])
            vel[:, k, c] = np.interp(times, tr[:, 0], tr[:, 4 + c])
    tube = plan.tube.to_tube()
    params = plan.controller.to_params()
    hierarchy = Hierarchy.from_leaders({vp.sysid: tuple(vp.leaders) for vp in plan.vehicles if vp.sysid in ids})
    rec = PassageRecorder(tube=tube, ids=ids, r_p=params.r_p, v_max=params.v_max, start=pos[0],
                          obstacles=obstacles)
    rel = times - start
    series = np.array([rec.observe(float(t), pos[k]) for k, t in enumerate(rel)])
    return SimResult(
        controller="flown",
        ids=ids,
        tube=tube,
        hierarchy=hierarchy,
        params=params,
        flocking=None,
        field=CALM,  # a flight's field is what it was; nothing is modelled here
        seed=None,
        latency_s=0.0,
        times_s=rel,
        positions=pos,
        velocities=vel,
        series_time_s=rel,
        min_separation_series_m=series[:, 0],
        min_boundary_series_m=series[:, 1],
        metrics=rec.summary(),
    )
