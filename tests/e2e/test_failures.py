"""Losing the GCS daemon mid-flight: killed and restarted, its verdict what the tlogs show.

(Agents frozen or killed mid-flight: ``test_lost_vehicles.py``.)"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.flight_log import read_tlogs
from columba.gcs.daemon.monitor import MAX_GAP_S
from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic, LocalFrame
from columba.planner.swarm.metrics import PassageMetrics

pytestmark = pytest.mark.timeout(240)

def _replay(plan, tracks: dict[int, np.ndarray], t0: float, t1: float) -> PassageMetrics:
    """The passage the .tlogs show, judged like the monitor judges telemetry: every 50 ms,
    each vehicle at its samples (interpolated between two within 0.2 s, else carried on
    its velocity for up to 0.1 s), and not at all where its telemetry has a gap (the
    daemon was down: nothing recorded), with the monitor's gap rule at the line."""
    tube = plan.tube.to_tube()
    ids = tuple(sorted(v.sysid for v in plan.vehicles))
    m = PassageMetrics(tube, ids, plan.controller.r_p, max_gap_s=MAX_GAP_S)
    for t in np.arange(t0, t1, 0.05):
        rows, xy, stamps = [], [], []
        for row, sysid in enumerate(ids):
            tr = tracks[sysid]
            k = int(np.searchsorted(tr[:, 0], t))
            if 0 < k < len(tr) and t - tr[k - 1, 0] <= 0.2 and tr[k, 0] - t <= 0.2:
                u = (t - tr[k - 1, 0]) / max(tr[k, 0] - tr[k - 1, 0], 1e-9)
                pos = tr[k - 1, 1:3] + u * (tr[k, 1:3] - tr[k - 1, 1:3])
            elif k > 0 and t - tr[k - 1, 0] <= 0.1:
                pos = tr[k - 1, 1:3] + tr[k - 1, 4:6] * (t - tr[k - 1, 0])
            else:
                continue
            rows.append(row)
            xy.append(pos)
            stamps.append(tr[k - 1, 0] if k > 0 else tr[0, 0])
        if rows:
            m.observe(float(t), np.array(xy), rows=np.array(rows), stamps=np.array(stamps))
    return m


def test_daemon_killed_and_restarted_mid_flight_the_verdict_is_what_the_tlogs_show(stack, e2e) -> None:
    """Killed (no clean shutdown) as the first vehicles near the finishing line, down while
    they cross it and fly on into the run-out, restarted on the same data directory: the
    mission completes, and its verdict is what the vehicles' own telemetry (.tlogs)
    shows -- no exit, no clearance, no conflict taken from the gap in it."""
    # The router is a process of its own (as a deployment's zenohd): the daemon's death
    # is not the network's.  (A daemon that hosts the router takes the network with it:
    # then every agent is deaf and brakes until it is back -- test_faults' router restart.)
    s = stack("sine_tube.toml", router=True)
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: max(v.get("progress") or 0.0 for v in client.status()["vehicles"]) > 0.85, 90,
                 what="the first vehicle near the finishing line")
    client.close()
    s.procs["gcs"].kill()  # no clean shutdown
    # Without the daemon the agents fly on the tube they hold, hearing each other through the router:
    # seen on the daemon's own MAVLink port (free while it is down), every vehicle moves
    # on, and some cross the finishing line while nobody records it.
    tube = plan.tube.to_tube()
    ids = {v.sysid for v in plan.vehicles}
    first: dict[int, np.ndarray] = {}
    last: dict[int, np.ndarray] = {}
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    anchor = Geodetic(*plan.anchor) if plan.anchor else DEFAULT_ANCHOR
    frames: dict[int, LocalFrame] = {}
    asked: dict[int, float] = {}

    def moved() -> dict[int, float]:
        return {i: float(np.linalg.norm(last[i] - first[i])) for i in last}

    def crossed() -> list[int]:
        return [i for i in last if tube.project(last[i]).past_finish[0]]

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", s.gcs_port))
        sock.settimeout(0.5)
        deadline = time.monotonic() + 20.0
        while not (set(last) == ids and min(moved().values()) > 0.5 and len(crossed()) >= 2) \
                and time.monotonic() < deadline:
            try:
                data, address = sock.recvfrom(65535)
            except TimeoutError:
                continue
            for m in mav.parse_buffer(data) or []:
                i = m.get_srcSystem()
                if i not in ids:
                    continue
                if m.get_type() == "GPS_GLOBAL_ORIGIN":
                    frames[i] = LocalFrame(Geodetic.from_mavlink(m.latitude, m.longitude, m.altitude), anchor)
                elif i not in frames and time.monotonic() - asked.get(i, -1.0) > 0.5:
                    asked[i] = time.monotonic()  # PX4 sends its EKF origin when asked (MAV_CMD_REQUEST_MESSAGE)
                    sock.sendto(gcs.command_long_encode(i, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0).pack(gcs), address)
                elif m.get_type() == "LOCAL_POSITION_NED" and i in frames:
                    xy = np.array(frames[i].to_plane(m.x, m.y, m.z)[:2])  # through the vehicle's own origin
                    first.setdefault(i, xy)
                    last[i] = xy
    assert set(last) == ids and min(moved().values()) > 0.5, f"metres flown without the daemon: {moved()}"
    assert len(crossed()) >= 2, f"no vehicle crossed the finishing line while the daemon was down: {crossed()}"
    s.start_daemon()
    client = s.client()
    status = client.status()
    assert status["mission_id"] == plan.mission_id and status["phase"] in ("flying", "completed")
    status = client.wait(plan.mission_id, timeout_s=120)
    result = status["result"]
    assert status["phase"] == "completed", status
    assert result["completed"] and result["finished"] == len(plan.vehicles)
    assert result["conflicts"] == 0 and result["tube_exits"] == 0, result
    # status is whole again once the agents are back on the restarted router: every vehicle
    # up, none lost, each with state and fresh telemetry
    def whole() -> dict | None:
        st = client.status()
        ok = st["vehicles_up"] == len(plan.vehicles) and st["vehicles_lost"] == [] and all(
            v["agent"] is not None and v["telemetry_age_s"] is not None and v["telemetry_age_s"] < 2.0
            for v in st["vehicles"])
        return st if ok else None

    status = e2e.wait_for(whole, 20, what="every vehicle up with state and telemetry again")
    monitor = status["monitor"]
    client.close()
    s.stop()  # the tlogs complete

    # The verdict against a replay of the .tlogs (which have the same gap).
    started = float(status["started_at"])
    # (a second past the verdict: the last crossing must be inside the replay)
    replay = _replay(plan, read_tlogs(s.tlog_dir), started, started + float(result["elapsed_s"]) + 1.0)
    assert replay.completed, replay.passed
    assert result["conflicts"] == replay.conflicts == 0
    assert monitor["exited_sysids"] == sorted(replay.exited) == []
    assert set(monitor["disc_exited_sysids"]) <= replay.disc_exited  # no disc exit the tlogs do not show
    assert result["min_boundary_clearance_m"] == pytest.approx(replay.min_boundary_clearance_m, abs=0.05)
    assert result["min_separation_m"] == pytest.approx(replay.min_separation_m, abs=0.05)
    # the last crossing, even if unseen, is placed where the telemetry puts it
    assert result["pass_through_time_s"] == pytest.approx(float(np.nanmax(replay.passed_at)) - started, abs=0.5)
