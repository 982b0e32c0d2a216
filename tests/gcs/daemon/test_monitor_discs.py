"""The safety monitor's disc figures and its honesty across gaps: obstacle contacts and
disc exits with their events, bad samples dropped, and a restarted monitor that neither
counts anything twice nor judges what happened while it was down."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from columba.gcs.daemon.monitor import MAX_GAP_S, SafetyMonitor
from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.schema import GivenTube
from columba.planner.tube import Tube

R_P = 0.25


def straight_tube(length: float = 10.0, radius: float = 1.0) -> Tube:
    return Tube.from_given(GivenTube(centerline=[(0.0, 0.0), (length, 0.0)], radius=[radius, radius]))


def put(m: SafetyMonitor, sysid: int, x: float, y: float, t: float = 0.0, vx: float = 0.0) -> None:
    m.observe(sysid, t, north_m=y, east_m=x, down_m=-5.0, v_east_m_s=vx)


def wall_obstacle() -> Obstacles:
    """A disc whose surface is the tube's upper wall at x = 5 (y = 1)."""
    return Obstacles(np.array([[5.0, 2.0]]), np.array([1.0]))


def test_a_disc_touching_an_obstacle_is_a_contact_with_its_event() -> None:
    """The issue's case: the centre inside the tube (no exit), the disc over the obstacle."""
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2], obstacles=wall_obstacle())
    m.activate()
    put(m, 2, 1.0, 0.0)
    for k, y in enumerate([0.0, 0.70, 0.79, 0.80, 0.5, 0.78]):
        put(m, 1, 5.0, y, t=float(k))
        m.evaluate(float(k))
    metrics = m.metrics()
    assert metrics["tube_exits"] == 0
    assert metrics["obstacle_contacts"] == 2 and metrics["contact_sysids"] == [1]
    assert metrics["min_disc_obstacle_gap_m"] == pytest.approx(1.0 - 0.80 - R_P, abs=1e-4)
    contacts = [e for e in metrics["events"] if e["kind"] == "obstacle_contact"]
    assert [(e["t"], e["sysid"], e["obstacle"]) for e in contacts] == [(2.0, 1, 1), (5.0, 1, 1)]
    assert contacts[0]["gap_m"] == pytest.approx(1.0 - 0.79 - R_P, abs=1e-3)
    # ... and the disc left the tube each time too
    assert metrics["disc_exits"] == 2 and metrics["disc_exited_sysids"] == [1]
    assert [e["t"] for e in metrics["events"] if e["kind"] == "disc_exit"] == [2.0, 5.0]
    assert metrics["min_disc_boundary_clearance_m"] == pytest.approx(1.0 - 0.80 - R_P, abs=1e-4)


def test_without_obstacles_the_gap_is_unknown_and_nothing_touches() -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1])
    m.activate()
    put(m, 1, 5.0, 0.9)
    m.evaluate(0.0)
    metrics = m.metrics()
    assert metrics["min_disc_obstacle_gap_m"] is None and metrics["obstacle_contacts"] == 0
    assert metrics["disc_exits"] == 1 and metrics["tube_exits"] == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_sample_with_nan_or_inf_is_dropped_and_counted(bad: float) -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2])
    m.activate()
    put(m, 1, 2.0, 0.0)
    put(m, 2, 4.0, 0.0)
    m.evaluate(0.0)
    m.observe(1, 0.05, north_m=bad, east_m=2.1, down_m=-5.0)
    m.observe(2, 0.05, north_m=0.0, east_m=4.1, down_m=-5.0, v_north_m_s=bad)
    m.evaluate(0.05)  # does not raise
    metrics = m.metrics()
    assert metrics["dropped_samples"] == 2 and metrics["samples"] == 2
    assert m.progress(1)["xy"] == [2.0, 0.0]  # the last good sample stands
    assert metrics["min_separation_m"] == pytest.approx(2.0)


def _fly(m: SafetyMonitor, t0: float, t1: float, x0: dict[int, float], speed: float = 2.0) -> None:
    """Vehicles flying +x at ``speed`` on the centre line, sampled at 20 Hz."""
    for t in np.arange(t0, t1, 0.05):
        for sysid, x in x0.items():
            put(m, sysid, x + speed * (t - t0), 0.0, t=float(t), vx=speed)
        m.evaluate(float(t))


def test_a_restarted_monitor_does_not_judge_the_crossings_it_did_not_see() -> None:
    """The daemon's restart: a snapshot, a gap of 3 s in the telemetry during which the
    front vehicles crossed the finishing line and flew on into the run-out (off to the
    side), then telemetry again.  The verdict must be what the telemetry shows: no exit,
    no negative clearance, every vehicle past the line with a plausible crossing time."""
    tube = straight_tube(radius=1.0)
    first = SafetyMonitor(tube, r_p=R_P, sysids=[1, 2, 3])
    first.activate()
    _fly(first, 0.0, 2.0, {1: 6.0, 2: 5.0, 3: 1.0})  # vehicle 1 at 10 m at t = 2: about to cross
    snap = json.loads(json.dumps(first.snapshot()))  # what the store keeps
    restarted = SafetyMonitor(tube, r_p=R_P, sysids=[1, 2, 3])
    restarted.restore(snap)
    restarted.activate()
    # 3 s later: 1 and 2 are past the line, drifting sideways in the run-out
    for t in np.arange(5.0, 9.0, 0.05):
        put(restarted, 1, 13.0, 2.5, t=float(t))
        put(restarted, 2, 12.0 + 0.1 * (t - 5.0), -2.0, t=float(t))
        put(restarted, 3, 1.0 + 2.0 * t, 0.0, t=float(t), vx=2.0)
        restarted.evaluate(float(t))
    metrics = restarted.metrics()
    assert metrics["tube_exits"] == 0 and metrics["disc_exits"] == 0
    assert metrics["min_boundary_clearance_m"] == pytest.approx(1.0, abs=1e-3)
    assert metrics["finished_sysids"] == [1, 2, 3]
    # crossing times interpolated along the tube between the last sample before the gap
    # and the first after it (vehicle 2: at 8.95 m at t = 1.95, at 12 m at t = 5)
    assert 1.95 <= restarted.passage.passed_at[1] <= 5.0
    assert restarted.finish_time([3]) == pytest.approx(4.5, abs=0.06)
    assert not any(e["kind"] in ("tube_exit", "disc_exit") for e in metrics["events"])


def test_a_short_gap_is_bridged_and_the_crossing_judged() -> None:
    m = SafetyMonitor(straight_tube(radius=1.0), r_p=R_P, sysids=[1])
    m.activate()
    put(m, 1, 9.9, 0.0, t=0.0)
    m.evaluate(0.0)
    gap = 0.8 * MAX_GAP_S
    put(m, 1, 10.3, 0.9, t=gap)
    m.evaluate(gap)
    assert m.metrics()["disc_exits"] == 1


def test_restore_continues_the_approach_state_without_counting_twice() -> None:
    first = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2], obstacles=wall_obstacle())
    first.activate()
    put(first, 1, 5.0, 0.8)  # touching the obstacle, disc out of the tube
    put(first, 2, 5.4, 0.7)  # 0.41 m from vehicle 1: a conflict
    first.evaluate(0.0)
    again = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2], obstacles=wall_obstacle())
    again.restore(json.loads(json.dumps(first.snapshot())))
    again.activate()
    put(again, 1, 5.0, 0.8, t=0.1)
    put(again, 2, 5.4, 0.7, t=0.1)
    again.evaluate(0.1)
    metrics = again.metrics()
    assert (metrics["conflicts"], metrics["obstacle_contacts"], metrics["disc_exits"]) == (1, 1, 1)
    assert len(metrics["events"]) == len(first.metrics()["events"])
