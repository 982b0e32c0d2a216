"""A mission of two MAVLink networks flown end to end (planner/mission/ids.py).

Six vehicles in networks of 3: network 0 is vehicles 1-3, network 1 vehicles 4-6, both
with sysids 1-3, each network its own simulator process on its own port block, the
agents on their network's ports, the daemon listening on one port per network.  What
must hold: the flight completes with no conflict, every vehicle is fenced and finishes,
and the monitor (the vehicles' own telemetry) names them by (network, sysid).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from columba.gcs.harness import LoopbackStack

pytestmark = pytest.mark.timeout(180)


def test_two_networks_of_three_fly_the_corridor_without_a_conflict(tmp_path: Path, e2e) -> None:
    mission = tmp_path / "corridor6.toml"
    text = (e2e.configs / "corridor.toml").read_text().replace("goal = [16.0, 0.0]", "goal = [8.0, 0.0]")
    mission.write_text(re.sub(r"(?m)^count = \d+", "count = 6", text))  # 6 vehicles, an 8 m corridor
    with LoopbackStack(mission, tmp_path / "stack", 6, network_size=3, network_stride=100) as s:
        assert sorted(n for n in s.procs if n.startswith("sim")) == ["sim", "sim-1"]
        client, plan = e2e.fly(s)
        status = client.wait(plan.mission_id, timeout_s=120)
        client.close()
        assert s.dead() == []
    result = status["result"]
    assert status["phase"] == "completed" and result["completed"], status
    assert result["conflicts"] == 0 and result["min_separation_m"] >= 2 * plan.controller.r_p
    assert result["tube_exits"] == 0 and result["finished"] == 6
    assert [v["label"] for v in status["vehicles"]] == ["0:1", "0:2", "0:3", "1:1", "1:2", "1:3"]
    fence = status["geofence"]
    assert sorted(int(k) for k, v in fence["vehicles"].items() if v["ok"]) == list(range(1, 7)), fence
    assert len(status["mavlink"]["ports"]) == 2
