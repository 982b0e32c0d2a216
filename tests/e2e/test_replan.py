"""Replanning in flight, end to end: daemon, simulated vehicles and agents as processes.

One flight of ``configs/corridor.toml`` (4 vehicles, a straight 16 m corridor) takes bad
updates (refused naming the field; the plan flown does not change), an obstacle dropped on
the tube ahead of the swarm and then a moved goal, and completes through the last tube
with no conflict and no disc ever touching the obstacle, as the daemon's own monitor sees
the vehicles.  A second, short one takes an update that closes every route: the swarm
holds, the mission fails naming why, the previous plan stays stored and current.  Longer
variants (20 vehicles, 30 obstacles, repeated updates) are ``benchmarks/replan.py``.
"""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from columba.gcs.daemon.store import Store
from columba.gcs.mavlink.modes import FlightMode
from columba.gcs.protocol import version_code

pytestmark = pytest.mark.timeout(180)


def _cli(s, *args: str) -> subprocess.CompletedProcess:
    """``columba mission ...`` against the stack, as an operator would type it."""
    return subprocess.run([sys.executable, "-m", "columba.gcs.cli", "mission", "--connect", s.endpoint,
                           "--credentials", str(s.credentials_path), *args],
                          capture_output=True, text=True, timeout=60)


def _along(status) -> list[float]:
    return [v.get("along_m") or 0.0 for v in status.get("vehicles", [])]


def _flying_version(client, version: int) -> bool:
    codes = client.status()["replan"]["agents_version_code"]
    return len(codes) == 4 and all(c == version_code(version) for c in codes.values())


def test_an_obstacle_ahead_and_a_moved_goal_are_flown_without_stopping(stack, e2e) -> None:
    s = stack("corridor.toml")
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: client.status()["phase"] == "flying" and min(_along(client.status())) > 1.5, 60,
                 what="the swarm flying 1.5 m down the tube")

    # bad updates: an error naming the field, and the mission flies on its plan
    for change, field in (({"obstacle": (40.0, 0.0, 1.0)}, "obstacle"),
                          ({"obstacle": (math.nan, 0.0, 1.0)}, "obstacle"),
                          ({"goal": (16.0, 0.0), "mission_id": "no-such-mission"}, "mission_id")):
        reply = client.replan(**change)
        assert not reply.ok and reply.field == field, reply
    cli = _cli(s, "obstacle", "add", "nan", "0", "1")
    assert cli.returncode == 2 and "obstacle" in cli.stderr and len(cli.stderr.splitlines()) == 1, cli
    assert client.plan().version == plan.version and client.status()["phase"] == "flying"

    # an obstacle on the tube ahead: v2 from where the swarm is, every agent switches
    reply = client.replan(obstacle=(9.0, 0.2, 0.8))
    assert reply.ok, reply.error
    v2 = reply.version
    assert v2 == plan.version + 1 and reply.summary["hold"] == [], reply.summary
    assert reply.summary["plan_time_s"] < 1.0
    e2e.wait_for(lambda: _flying_version(client, v2), 10, what=f"every agent flying v{v2}")

    # the goal moved: v3
    reply = client.replan(goal=(16.0, 2.5))
    assert reply.ok, reply.error
    v3 = reply.version
    e2e.wait_for(lambda: _flying_version(client, v3), 10, what=f"every agent flying v{v3}")

    final = client.wait(plan.mission_id, timeout_s=90)
    result = final["result"]
    assert final["phase"] == "completed", final
    assert result["finished"] == 4 and result["conflicts"] == 0 and result["tube_exits"] == 0, result
    # the new obstacle is the mission's from v2 on: no disc ever touched it (nor any other)
    assert result["obstacle_contacts"] == 0 and result["min_disc_obstacle_gap_m"] > 0, result
    assert final["replan"]["judged_version"] == v3 and final["replan"]["switch"]["switched_after_s"] is not None
    assert [e["version"] for e in final["replan"]["history"]] == [v2, v3]
    store = Store(s.data_dir / "gcs.sqlite3")
    try:
        assert store.plan_versions(plan.mission_id) == [1, v2, v3]
    finally:
        store.close()
    assert s.dead() == []


def test_an_update_that_closes_every_route_holds_the_swarm_and_fails_cleanly(stack, e2e) -> None:
    s = stack("corridor.toml")
    client, plan = e2e.fly(s)
    e2e.wait_for(lambda: client.status()["phase"] == "flying" and min(_along(client.status())) > 0.5, 60,
                 what="the swarm flying")
    cli = _cli(s, "obstacle", "add", "10", "0", "4.5")  # wall to wall across the corridor
    assert cli.returncode == 1 and "no route" in cli.stderr and "holds" in cli.stderr, cli
    status = client.status()
    assert status["phase"] == "failed" and "no route" in status["result"]["reason"], status
    assert any(f["kind"] == "no_route" for f in status["failures"]), status["failures"]
    assert client.plan().version == plan.version  # the previous plan stays current ...
    store = Store(s.data_dir / "gcs.sqlite3")
    try:  # ... and stored; the log says what was asked and why it failed
        assert store.plan_versions(plan.mission_id) == [plan.version]
        assert [(e["ok"], e["kind"]) for e in store.replans(plan.mission_id)] == [(False, "obstacle")]
    finally:
        store.close()
    hold = FlightMode.HOLD.custom_mode
    e2e.wait_for(lambda: all(v.get("custom_mode") == hold for v in client.status()["vehicles"]), 15,
                 what="every vehicle holding")
    assert client.status()["monitor"]["conflicts"] == 0
    assert s.dead() == []
