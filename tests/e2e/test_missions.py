"""Missions flown end to end: daemon, simulated vehicles and agents as separate processes.

Safety is measured by the daemon's independent monitor from the vehicles' own MAVLink
telemetry (not from what the agents claim).
"""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.timeout(240)


def test_sine_tube_completes_safely_and_an_invalid_upload_mid_flight_changes_nothing(stack, e2e) -> None:
    s = stack("sine_tube.toml", daemon_args=())
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: e2e.progress_of(client.status()) > 0.2, 90, what="a fifth of the tube flown")
    before = client.plan()

    # A mission with an obstacle over its start: refused with its error, nothing else changes.
    bad = (e2e.configs / "paper_table2.toml").read_text().replace("start = [1.0, 3.0]", "start = [5.0, 3.0]")
    reply = client.upload(bad, source="bad.toml")
    assert not reply.ok
    assert reply.field == "route.start" and "obstacle" in reply.error, reply
    assert client.plan() == before  # the flying plan is untouched

    status = client.wait(plan.mission_id, timeout_s=120)
    result = status["result"]
    assert status["phase"] == "completed", status
    assert result["completed"] is True
    assert result["conflicts"] == 0 and result["min_separation_m"] >= 2 * plan.controller.r_p
    assert result["tube_exits"] == 0 and result["min_boundary_clearance_m"] > 0
    assert result["finished"] == len(plan.vehicles)
    assert s.dead() == []  # nobody crashed along the way
    # the tube was every vehicle's geofence (uploaded before start, enforced: SYS_STATUS
    # reports it present) and held no vehicle of this good flight
    fence, sysids = status["geofence"], sorted(v.sysid for v in plan.vehicles)
    assert fence["uploaded"] and sorted(int(k) for k, v in fence["vehicles"].items() if v["ok"]) == sysids, fence
    assert fence["reported_by"] == sysids, fence
    assert fence["breaches"] == 0 and result["geofence_breaches"] == 0, fence


# The paper's own parameters (configs/paper_fig6.toml) are flown offline in the suite
# (tests/planner/swarm/test_simulate_cli.py) and end to end by the benchmark:
# python benchmarks/field_flown.py -m paper_fig6 -c calm  (73 s of suite time saved)
