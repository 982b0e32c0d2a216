"""Noticing that the swarm stopped, and saying why (pure, on fake times)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from columba.gcs.daemon.stall import StallWatch, explain
from columba.planner.mission.loading import load_mission
from columba.planner.swarm.control import ControlParams
from columba.planner.swarm.simulation import mission_tube

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def test_no_stall_before_the_first_progress_nor_while_anybody_moves() -> None:
    w = StallWatch(timeout_s=10.0)
    for t in range(30):  # take-off: nobody moves along the tube for 30 s
        w.observe(float(t), {1: 0.0, 2: 0.0}, moving=[1, 2])
    assert not w.stalled(30.0)
    for t in range(30, 60):  # 2 creeps on, 1 is stuck: progress all the same
        w.observe(float(t), {1: 1.0, 2: 0.3 * (t - 29)}, moving=[1, 2])
    assert not w.stalled(60.0)


def test_a_queue_that_stopped_is_a_stall_after_the_timeout_exactly() -> None:
    w = StallWatch(timeout_s=10.0)
    w.observe(0.0, {1: 0.0}, moving=[1])
    w.observe(1.0, {1: 2.0}, moving=[1])  # progress at t = 1
    for t in np.arange(1.0, 11.0, 0.5):
        w.observe(float(t), {1: 2.1}, moving=[1])  # less than 0.2 m more
    assert not w.stalled(11.0) and w.stalled(11.01)
    assert w.stalled_for_s(12.0) == 11.0


def test_the_reason_names_the_vehicle_standing_in_the_tube_and_the_room_beside_it() -> None:
    m = load_mission(CONFIGS / "paper_table2.toml")
    tube, params = mission_tube(m), ControlParams.from_spec(m.controller)
    point = tuple(tube.point_at(np.array([3.0]))[0])
    text = explain(tube, params, {6: point}, waiting=[7, 8, 9, 12], stalled_s=15.2)
    assert text.startswith("no progress for 15 s (vehicles 7-9,12 not past the finish): vehicle 6 stands in the tube at s = 3.0 m")
    assert "needed" in text


def test_every_vehicle_left_in_the_tube_holding_is_a_stall_after_the_held_timeout() -> None:
    w = StallWatch(timeout_s=15.0, held_timeout_s=5.0)
    for t in np.arange(0.0, 10.0, 0.5):  # 1 and 2 fly on; 2 holds from t = 4 (its agent's fail-safe)
        w.observe(float(t), {1: float(t), 2: min(float(t), 4.0)}, moving=[1, 2], holding=[2] if t >= 4.0 else [])
    assert not w.stalled(10.0) and w.held_for_s(10.0) == 0.0  # 1 still flies the tube
    for t in np.arange(10.0, 14.6, 0.5):  # 1 is past the finish: only 2 is left, holding since t = 4
        w.observe(float(t), {1: 30.0, 2: 4.0}, moving=[2], holding=[2])
    assert w.held_for_s(14.5) == 10.5 and w.stalled(14.5)  # long before 15 s without progress


def test_a_hold_that_ends_and_an_unwatched_while_are_no_stall() -> None:
    w = StallWatch(timeout_s=15.0, held_timeout_s=5.0)
    w.observe(0.0, {2: 0.0}, moving=[2])
    w.observe(0.5, {2: 1.0}, moving=[2])  # progress
    for t in np.arange(1.0, 5.0, 0.5):  # a link outage: the vehicle's failsafe holds it for 4 s
        w.observe(float(t), {2: 1.0}, moving=[2], holding=[2])
    w.observe(5.0, {2: 1.0}, moving=[2])  # its agent flies it on
    for t in np.arange(5.5, 9.0, 0.5):
        w.observe(float(t), {2: 1.0}, moving=[2], holding=[2])  # held again, 3.5 s so far
    assert not w.stalled(9.0)
    # the daemon did not watch for 20 s (the swarm held by the operator): the hold counts afresh
    w.observe(30.0, {2: 1.0 + 0.3}, moving=[2], holding=[2])
    assert w.held_for_s(30.0) == 0.0
