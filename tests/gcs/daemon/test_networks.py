"""More vehicles than one MAVLink network holds: the daemon keeps the networks apart.

Real UDP: an in-process daemon (its own Zenoh router on a free port) monitoring
networks of 3 vehicles (``[mavlink] network_size = 3``, the 254 of real missions made
small), two simulator fleets -- network 0 (vehicles 1-3) and network 1 (vehicles 4-6),
both speaking sysids 1-3 -- each sending to its own network's GCS port.  What must hold:
each vehicle's position in the status is its own (each simulated vehicle's EKF origin is
its own start, so a frame or an origin credited to the wrong network would put it at
another's start), the origin requests and the geofence upload reach the vehicle they are
for, each vehicle's tlog holds its own telemetry, and a sysid beyond the network size is
nobody.  Plus the limits that are about vehicle ids, not one network's sysids.
"""

from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.client import GcsClient
from columba.gcs.daemon.config import load_config
from columba.gcs.daemon.flight_log import read_tlogs
from columba.gcs.daemon.service import GcsDaemon
from columba.gcs.harness import free_tcp_port, free_udp_block
from columba.vehicle_sim import SimConfig, SimServer
from columba.vehicle_sim.config import ConfigError, initial_positions_from_plan

SIZE = 3  # vehicles per network in this test
COUNT = 6

MISSION = f"""
id = "two-networks"
[environment]
bounds = [-2.0, 16.0, -5.0, 5.0]
[route]
start = [0.0, 0.0]
goal = [12.0, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [12.0, 0.0]], radius = [1.5, 1.5] }}
[swarm]
count = {COUNT}
altitude_m = 3.0
"""


def _wait(predicate, timeout_s: float, period_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(period_s)


@pytest.mark.timeout(60)
def test_two_networks_with_the_same_sysids_are_kept_apart(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = load_config(overrides={
        "data_dir": str(tmp_path / "data"), "zenoh": {"listen": [endpoint]},
        "mavlink": {"port": 0, "network_size": SIZE},  # one port at start; the plan opens the second
    })
    daemon = GcsDaemon(config)
    daemon.start()
    sims: list[SimServer] = []
    client = None
    try:
        client = GcsClient.connect(endpoint, credentials=config.resolved_security_dir / "credentials.json")
        # more vehicles than agent identities ([security] agents, 254 by default): refused, naming both
        big = client.upload(MISSION.replace(f"count = {COUNT}", "count = 300"), source="big.toml")
        assert not big.ok and big.field == "swarm.count" and "agents = 254" in big.error, big
        assert client.upload(MISSION, source="two.toml").ok
        def both_ports():
            s = client.status()
            return s if len(s["mavlink"]["ports"]) == 2 else None

        status = _wait(both_ports, 10.0)
        assert status, "the daemon did not open network 1's port"
        ports = status["mavlink"]["ports"]
        plan = client.plan()
        starts = {v.sysid: v.start_xy for v in plan.vehicles}
        for network in (0, 1):
            sim = SimServer(SimConfig(count=SIZE, base_port=free_udp_block(SIZE), gcs_port=ports[network],
                                      origin=plan.anchor,
                                      initial_positions_ned=initial_positions_from_plan(starts, network, SIZE)))
            sims.append(sim.start())

        def placed():
            s = client.status()
            return s if all(v["xy"] is not None for v in s["vehicles"]) else None

        status = _wait(placed, 15.0)
        assert status, "not every vehicle was placed (origins asked of the right network?)"
        for v in status["vehicles"]:
            x, y = starts[v["sysid"]]
            assert math.dist(v["xy"], (x, y)) < 0.05, (v["sysid"], v["xy"], (x, y))
        assert [v["label"] for v in status["vehicles"]] == ["0:1", "0:2", "0:3", "1:1", "1:2", "1:3"]
        assert math.dist(starts[1], starts[4]) > 0.3  # a mix-up would show

        # the geofence reaches every vehicle of both networks (addressed to its own sysid)
        def fenced():
            return all(sim.fence_status(s)["areas"] == 2 for sim in sims for s in range(1, SIZE + 1))

        assert _wait(fenced, 15.0), [[sim.fence_status(s) for s in range(1, SIZE + 1)] for sim in sims]
        assert all(o["ok"] for o in client.status()["geofence"]["vehicles"].values())

        # a sysid beyond the network size on network 0's port is nobody (not vehicle 4)
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            mav = mavlink2.MAVLink(None, srcSystem=SIZE + 1, srcComponent=1)
            hb = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(mav)
            intruder.sendto(hb, ("127.0.0.1", ports[0]))
            admission = _wait(lambda: (a := client.status()["monitor"]["admission"])["dropped"]["unknown_sysid"]
                              and a, 5.0)
        finally:
            intruder.close()
        assert admission, "the intruder's frame was not refused"
        assert admission["pinned"]["4"] == "127.0.0.1:%d" % sims[1].local_address(1)[1]
    finally:
        if client is not None:
            client.close()
        for sim in sims:
            sim.stop()
        daemon.stop()
    # one tlog per vehicle, each with that vehicle's own telemetry
    tracks = read_tlogs(config.resolved_tlog_dir, anchor=plan.anchor)
    assert sorted(tracks) == list(range(1, COUNT + 1))
    for vid, rows in tracks.items():
        assert math.dist(rows[-1, 1:3], starts[vid]) < 0.05, vid


def test_the_limits_are_about_vehicle_ids_and_one_network_stays_254() -> None:
    from columba.gcs.agent.runner import parse_sysids
    from columba.gcs.security import access_control
    from columba.planner.swarm.neighbours import HeardTable

    assert parse_sysids("250-1000")[-1] == 1000
    with pytest.raises(ValueError, match="8129"):
        parse_sysids("8129")
    table = HeardTable()
    assert table.max_sysid == 8128
    with pytest.raises(ConfigError, match="count"):
        SimConfig(count=255)  # one simulator process is one network
    acl = access_control("columba", ["gcs", "operator", "agent-1", "agent-300"])
    assert any(r["id"] == "own-300" for r in acl["rules"])
