"""The flown pass-through split into take-off and transit (Verdict.airborne): latched
once, at the first instant every flying vehicle is at altitude in offboard; carried
across a daemon restart; None while unknown."""

from __future__ import annotations

import pytest

from columba.gcs.daemon.config import FailurePolicy
from columba.gcs.daemon.verdict import Verdict

T = 1_700_000_100.0
METRICS = {"min_separation_m": 0.8, "conflicts": 0, "conflict_distance_m": 0.5, "min_boundary_clearance_m": 0.4,
           "tube_exits": 0, "finished": 3, "count": 3}


def test_takeoff_and_transit_add_up_to_the_pass_through_time() -> None:
    v = Verdict(FailurePolicy(), [1, 2, 3], 60.0)
    started = T
    assert not v.airborne(False, T + 2.0) and v.takeoff_at is None  # still climbing
    assert v.airborne(True, T + 6.5)
    assert not v.airborne(True, T + 7.0) and v.takeoff_at == T + 6.5  # latched once
    r = v.result(METRICS, completed=True, started_at=started, now=T + 20.0, passed_at=T + 17.25)
    assert r["takeoff_time_s"] == 6.5 and r["transit_time_s"] == 10.75
    assert r["takeoff_time_s"] + r["transit_time_s"] == pytest.approx(r["pass_through_time_s"])


def test_the_split_survives_a_restart_and_is_none_while_unknown() -> None:
    v = Verdict(FailurePolicy(), [1, 2], 60.0)
    r = v.result(METRICS, completed=False, started_at=T, now=T + 3.0, passed_at=None)
    assert r["takeoff_time_s"] is None and r["transit_time_s"] is None
    v.airborne(True, T + 5.0)
    restored = Verdict(FailurePolicy(), [1, 2], 60.0, takeoff_at=v.snapshot(METRICS)["takeoff_at"])
    r = restored.result(METRICS, completed=True, started_at=T, now=T + 12.0, passed_at=T + 11.0)
    assert (r["takeoff_time_s"], r["transit_time_s"]) == (5.0, 6.0)
