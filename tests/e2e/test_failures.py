"""Losing parts mid-flight: an agent process killed, the GCS daemon killed and restarted."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.flight_log import read_tlogs

pytestmark = pytest.mark.timeout(240)

HOLD_MODE = 0x03040000  # PX4 AUTO.LOITER (main 4, sub 3)


def _entry(status, sysid):
    return next(v for v in status["vehicles"] if v["sysid"] == sysid)


def test_killed_agent_vehicle_holds_others_keep_clear_and_the_daemon_reports_it_lost(stack, e2e) -> None:
    victim = 4  # a first-level leader in Table 1: its followers 7 and 10 must re-attach
    groups = [[victim], [i for i in range(1, 11) if i != victim]]
    s = stack("sine_tube.toml", agent_groups=groups, sim_args=("--failsafe-land-delay", "-1"))
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.15, 90, what="flying a bit")

    s.procs[s.group_name([victim])].kill()
    killed = time.time()
    e2e.wait_for(lambda: victim in client.status().get("vehicles_lost", []), 10, poll_s=0.1,
                 what=f"vehicle {victim} reported lost")
    assert time.time() - killed <= 3.0  # the bound on detection

    # Its vehicle holds (offboard-loss failsafe) and brakes to rest where it was.
    e2e.wait_for(lambda: _entry(client.status(), victim)["custom_mode"] == HOLD_MODE, 5, what="failsafe hold")
    last: dict[str, np.ndarray] = {}

    def at_rest() -> bool:  # the monitor's position of it changes by < 1 cm between polls
        xy = np.array(_entry(client.status(), victim)["xy"])
        prev, last["xy"] = last.get("xy"), xy
        return prev is not None and float(np.linalg.norm(xy - prev)) < 0.01

    e2e.wait_for(at_rest, 10, what=f"vehicle {victim} at rest")
    rested = time.time()
    status = client.status()
    held = _entry(status, victim)
    held_at, held_along = np.array(held["xy"]), held["along_m"]
    behind = {v["sysid"] for v in status["vehicles"] if v["sysid"] != victim and v["along_m"] < held_along}
    ahead = {v["sysid"] for v in status["vehicles"] if v["sysid"] != victim} - behind
    assert ahead, f"no vehicle ahead of the held vehicle at {held_along} m: {status['vehicles']}"

    # The others keep going: every vehicle ahead of it flies on past the finishing line,
    # while it stays held.  (Those behind may queue behind it; not stalling them is #12.)
    def ahead_finished() -> bool:
        st = client.status()
        e = _entry(st, victim)
        assert e["custom_mode"] == HOLD_MODE and e["armed"], e
        assert np.linalg.norm(np.array(e["xy"]) - held_at) < 0.3, (e["xy"], held_at)
        return all(v["finished"] for v in st["vehicles"] if v["sysid"] in ahead)

    e2e.wait_for(ahead_finished, 90, what=f"{sorted(ahead)}, ahead of the held vehicle {victim}, past the finish")
    s.stop()

    # From the vehicles' own telemetry: after the kill nobody came within 2 r_p of it.
    tracks = read_tlogs(s.tlog_dir)
    r_p = plan.controller.r_p
    v = tracks[victim]
    others = [sysid for sysid in tracks if sysid != victim]
    assert sorted(others) == sorted(x.sysid for x in plan.vehicles if x.sysid != victim)
    for sysid in others:
        tr = tracks[sysid]
        sel = tr[:, 0] >= killed
        assert sel.any(), f"no telemetry of vehicle {sysid} after the kill"
        t = tr[sel, 0]
        vx = np.interp(t, v[:, 0], v[:, 1])
        vy = np.interp(t, v[:, 0], v[:, 2])
        closest = float(np.hypot(tr[sel, 1] - vx, tr[sel, 2] - vy).min())
        assert closest > 2 * r_p, (sysid, closest)
    # ... and it stayed where it came to rest until the end.
    after = v[:, 0] >= rested
    assert after.any() and np.hypot(*(v[after, 1:3] - held_at).T).max() < 0.3


def test_daemon_killed_and_restarted_mid_flight_the_mission_completes(stack, e2e) -> None:
    s = stack("sine_tube.toml")
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.25, 90, what="a quarter of the tube flown")
    client.close()
    s.procs["gcs"].kill()  # no clean shutdown
    # Without the daemon the agents fly on the tube they hold, hearing each other directly:
    # seen on the daemon's own MAVLink port (free while it is down), every vehicle moves on.
    ids = {v.sysid for v in plan.vehicles}
    first: dict[int, float] = {}
    moved: dict[int, float] = {}
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", s.gcs_port))
        sock.settimeout(0.5)
        deadline = time.monotonic() + 20.0
        while not (set(moved) == ids and min(moved.values()) > 0.5) and time.monotonic() < deadline:
            try:
                data = sock.recv(65535)
            except TimeoutError:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() in ids:
                    east = float(m.y)  # plane x: along this tube
                    first.setdefault(m.get_srcSystem(), east)
                    moved[m.get_srcSystem()] = east - first[m.get_srcSystem()]
    assert set(moved) == ids and min(moved.values()) > 0.5, f"metres flown east without the daemon: {moved}"
    s.start_daemon()
    client = s.client()
    status = client.status()
    assert status["mission_id"] == plan.mission_id and status["phase"] in ("flying", "completed")
    status = client.wait(plan.mission_id, timeout_s=120)
    result = status["result"]
    assert status["phase"] == "completed", status
    assert result["completed"] and result["finished"] == len(plan.vehicles)
    assert result["conflicts"] == 0 and result["tube_exits"] == 0
    # status is whole again: every vehicle up, none lost, each with state and fresh telemetry
    status = client.status()
    assert status["vehicles_up"] == len(plan.vehicles) and status["vehicles_lost"] == []
    assert all(v["agent"] is not None and v["telemetry_age_s"] is not None and v["telemetry_age_s"] < 2.0
               for v in status["vehicles"])
    client.close()
