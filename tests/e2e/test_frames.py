"""Frames as PX4 has them, end to end: the Table 2 mission flown by vehicles whose EKF
origins differ by tens of metres, while a stranger sends spoofed MAVLink to the daemon
and, a fifth of the way, an invalid mission is uploaded (refused, naming its field; the
flying plan untouched).

Every vehicle's LOCAL_POSITION_NED is about its own origin (its start moved 15-30 m in
a seeded random direction); the agents and the daemon's monitor map it through that
vehicle's GPS_GLOBAL_ORIGIN.  Measured by hand on this machine (two runs each): the
same mission with ``--shared-origin`` completes with 0 conflicts, min separation
0.533-0.534 m, min boundary clearance 0.266 m, disc-obstacle gap 0.060-0.070 m,
pass-through 21.3-21.5 s; with these origins 0 conflicts, 0.534-0.535 m, 0.266 m,
0.059-0.074 m, 19.8-21.3 s.
"""

from __future__ import annotations

import itertools
import math
import socket
import threading

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.tlog import tlog_name
from columba.planner.mission.frames import DEFAULT_ANCHOR

pytestmark = pytest.mark.timeout(240)


def _stranger(port: int, stop: threading.Event, sent: dict[str, int]) -> None:
    """Raw UDP from one socket: spoofed sysids 21-120 on the route, vehicle 5's sysid out
    of the tube with a false origin, and garbage."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for k in itertools.count():
            if stop.wait(0.005):
                return
            spoof = mavlink2.MAVLink(None, srcSystem=21 + k % 100, srcComponent=1)
            frame = spoof.local_position_ned_encode(k, 3.0, 4.0, -3.0, 0, 1.0, 0).pack(spoof)
            sock.sendto(frame + spoof.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(spoof), ("127.0.0.1", port))
            five = mavlink2.MAVLink(None, srcSystem=5, srcComponent=1)
            lie = five.local_position_ned_encode(k, 9.0, 2.5, -3.0, 0, 0, 0).pack(five)
            lie += five.gps_global_origin_encode(*DEFAULT_ANCHOR.to_mavlink()).pack(five)
            sock.sendto(lie, ("127.0.0.1", port))
            sock.sendto(b"\xfe\x05garbage" * 3, ("127.0.0.1", port))
            sent["datagrams"] += 3
    finally:
        sock.close()


def test_table2_with_per_vehicle_origins_tens_of_metres_apart_flies_as_with_a_shared_one(stack, e2e) -> None:
    s = stack("paper_table2.toml", sim_args=("--origin-offset", "30", "--origin-seed", "7"))
    client, plan = e2e.fly(s, start=False)
    def origins_heard() -> dict | None:
        st = client.status()
        return st if st["monitor"] and not st["monitor"]["awaiting_origin"] else None

    status = e2e.wait_for(origins_heard, 30, what="every vehicle's origin heard by the monitor")
    origins = [v["origin"] for v in status["vehicles"]]
    # the local frames differ by tens of metres (and none is the mission's anchor)
    from columba.planner.mission.frames import Geodetic, Projection

    anchor = Projection(DEFAULT_ANCHOR)
    offsets = [anchor.to_ned(*Geodetic(*o).as_tuple())[:2] for o in origins]
    starts = {vp.sysid: vp.start_xy for vp in plan.vehicles}
    shift = [math.dist(off, (starts[i + 1][1], starts[i + 1][0])) for i, off in enumerate(offsets)]
    assert min(shift) > 14.0 and max(shift) <= 30.01, shift
    assert max(math.dist(a, b) for a, b in itertools.combinations(offsets, 2)) > 30.0
    for v in status["vehicles"]:  # the monitor sees each vehicle where it stands
        assert math.dist(v["xy"], starts[v["sysid"]]) < 0.05, v

    stop, sent = threading.Event(), {"datagrams": 0}
    stranger = threading.Thread(target=_stranger, args=(s.gcs_port, stop, sent), daemon=True)
    ack = client.command("start", plan.mission_id)
    assert ack.get("ok"), ack
    stranger.start()
    try:
        e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.2, 90, what="a fifth of the tube flown")
        before = client.plan()
        # a mission with an obstacle over its start: refused with its error, nothing else changes
        bad = (e2e.configs / "paper_table2.toml").read_text().replace("start = [1.0, 3.0]", "start = [5.0, 3.0]")
        reply = client.upload(bad, source="bad.toml")
        assert not reply.ok
        assert reply.field == "route.start" and "obstacle" in reply.error, reply
        assert client.plan() == before  # the flying plan is untouched
        status = client.wait(plan.mission_id, timeout_s=150)
    finally:
        stop.set()
        stranger.join(timeout=5)
    result = status["result"]
    assert status["phase"] == "completed" and result["completed"] is True, status
    assert result["finished"] == 20 and result["conflicts"] == 0 and result["min_separation_m"] >= 2 * plan.controller.r_p
    assert result["tube_exits"] == 0 and result["disc_exits"] == 0 and result["obstacle_contacts"] == 0
    assert result["geofence_breaches"] == 0 and status["geofence"]["reported_by"] == list(range(1, 21))  # fenced, never held
    dropped = status["monitor"]["admission"]["dropped"]
    print(f"stranger: {sent['datagrams']} datagrams; dropped {dropped}; result {result}")
    assert sent["datagrams"] > 300 and dropped["unknown_sysid"] > 0 and dropped["wrong_address"] > 0
    assert dropped["undecodable"] > 0
    assert sorted(p.name for p in s.tlog_dir.glob("*.tlog")) == [tlog_name(i) for i in range(1, 21)]
    assert s.dead() == []
