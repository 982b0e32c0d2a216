"""The verdict and failure policy as pure rules, on a manual clock."""

from __future__ import annotations

import pytest

from columba.gcs.clock import ManualClock
from columba.gcs.daemon.config import FailurePolicy, load_config
from columba.gcs.daemon.presence import Presence
from columba.gcs.daemon.verdict import FlightTimer, Verdict, time_limit_s
from columba.gcs.protocol import AgentState, ControllerMessage
from columba.planner.swarm.control import DEFAULTS

T = 1_700_000_100.0  # a wall time for failure stamps
METRICS = {"min_separation_m": 0.8, "conflicts": 0, "conflict_distance_m": 0.5, "min_boundary_clearance_m": 0.4,
           "tube_exits": 0, "finished": 3, "count": 3}


def verdict(policy: FailurePolicy | None = None, limit_s: float = 60.0) -> Verdict:
    return Verdict(policy or FailurePolicy(), [1, 2, 3], limit_s)


# ---------------------------------------------------------------------- time
def test_the_time_limit_is_the_plans_plus_the_takeoff_allowance_unless_configured() -> None:
    controller = ControllerMessage.from_params(DEFAULTS)
    assert time_limit_s(load_config(), controller) == DEFAULTS.time_limit_s + 30.0
    assert time_limit_s(load_config(overrides={"takeoff_allowance_s": 5.0}), controller) == DEFAULTS.time_limit_s + 5
    assert time_limit_s(load_config(overrides={"mission_timeout_s": 7.0}), controller) == 7.0


def test_the_flight_timer_excludes_holds() -> None:
    clock = ManualClock()
    timer = FlightTimer()
    assert timer.flown_s(clock.monotonic()) == 0.0  # not started
    timer.start(clock.monotonic())
    clock.advance(10.0)
    timer.hold(clock.monotonic())
    clock.advance(5.0)
    timer.hold(clock.monotonic())  # hold while holding: the hold still began 5 s ago
    clock.advance(5.0)
    assert timer.flown_s(clock.monotonic()) == pytest.approx(10.0)
    timer.start(clock.monotonic())
    clock.advance(2.0)
    assert timer.flown_s(clock.monotonic()) == pytest.approx(12.0)


def test_a_recovered_timer_takes_up_the_flight_from_its_start() -> None:
    clock = ManualClock()
    timer = FlightTimer()
    timer.recover(clock.monotonic(), started_ago_s=20.0, holding=True)
    clock.advance(30.0)  # still holding after the restart
    assert timer.flown_s(clock.monotonic()) == pytest.approx(20.0)


def test_the_time_limit_ends_the_flight_once_exceeded_not_at_it() -> None:
    clock = ManualClock()
    timer, v = FlightTimer(), verdict(limit_s=60.0)
    timer.start(clock.monotonic())
    clock.advance(60.0)
    assert v.ending(passed=False, passed_at=None, flown_s=timer.flown_s(clock.monotonic()), t=T) is None
    clock.advance(0.01)
    ending = v.ending(passed=False, passed_at=None, flown_s=timer.flown_s(clock.monotonic()), t=T)
    assert ending is not None and ending.reason == "time_limit"
    assert ending.failure == {"kind": "time_limit", "t": T, "counts": True, "limit_s": 60.0}


# ---------------------------------------------------------------------- failures
def test_a_vehicle_silent_past_the_timeout_is_one_lost_vehicle_failure() -> None:
    clock = ManualClock()
    presence, v = Presence(2.0), verdict()
    for i in (1, 2, 3):
        presence.token(i, True)
        presence.state(AgentState(i, 0.0, (0, 0), (0, 0), (0, 0)), clock.monotonic())

    def judge() -> list[dict]:
        now = clock.monotonic()
        lost = {i for i in v.sysids if presence.lost(i, now)}
        return v.presence(lost, {i for i in v.sysids if presence.up(i)}, T)

    clock.advance(1.0)
    for i in (1, 3):
        presence.state(AgentState(i, 0.0, (0, 0), (0, 0), (0, 0)), clock.monotonic())
    clock.advance(1.0)
    assert judge() == []  # vehicle 2: exactly the timeout
    clock.advance(0.5)
    assert judge() == [{"kind": "lost_vehicle", "t": T, "counts": True, "sysid": 2}]
    assert judge() == [] and v.lost == {2} and v.flying() == [1, 3]
    presence.state(AgentState(2, 0.0, (0, 0), (0, 0), (0, 0)), clock.monotonic())
    assert judge() == [] and v.lost == set()  # back with its token: flying again, the failure stays logged
    presence.token(3, False)
    assert [f["sysid"] for f in judge()] == [3]  # token gone: lost at once


def test_a_lost_vehicle_heard_again_without_its_token_stays_lost() -> None:
    v = verdict()
    v.presence({2}, set(), T)
    v.presence(set(), set(), T)
    assert v.lost == {2}


def test_monitor_counts_become_one_failure_per_increase() -> None:
    v = verdict()
    new = v.monitor_failure(conflicts=1, tube_exits=0, t=T)
    assert new == [{"kind": "conflict", "t": T, "counts": True, "count": 1}]
    v.record(new[0])
    assert v.monitor_failure(conflicts=1, tube_exits=0, t=T) == []
    assert [f["kind"] for f in v.monitor_failure(conflicts=2, tube_exits=1, t=T)] == ["conflict", "tube_exit"]


@pytest.mark.parametrize("kind", ["conflict", "tube_exit", "lost_vehicle"])
def test_the_policy_decides_which_failures_count(kind: str) -> None:
    lenient = verdict(FailurePolicy(**{kind: False}))
    strict = verdict()
    for v in (lenient, strict):
        for f in v.monitor_failure(conflicts=1, tube_exits=1, t=T) + v.presence({3}, set(), T):
            v.record(f)
    assert [f["kind"] for f in strict.failures] == ["conflict", "tube_exit", "lost_vehicle"]
    assert all(f["counts"] for f in strict.failures) and strict.outcome == "failed"
    assert [f["counts"] for f in lenient.failures] == [f["kind"] != kind for f in lenient.failures]
    assert kind not in [f["kind"] for f in lenient.result(METRICS, completed=False, started_at=T, now=T)["failures"]]


def test_only_a_counting_failure_aborts_and_only_if_the_policy_says_so() -> None:
    aborting = verdict(FailurePolicy(abort_on_failure=True, tube_exit=False))
    assert not aborting.record(Verdict.failure("tube_exit", T, counts=False))
    assert aborting.record(Verdict.failure("conflict", T, counts=True))
    assert not verdict().record(Verdict.failure("conflict", T, counts=True))


# ---------------------------------------------------------------------- the end
def test_every_flying_vehicle_past_the_line_ends_it_completed_without_counting_failures() -> None:
    v = verdict(FailurePolicy(lost_vehicle=False))
    for f in v.presence({3}, set(), T):
        v.record(f)
    ending = v.ending(passed=True, passed_at=T - 4.0, flown_s=10.0, t=T)
    assert ending is not None and (ending.reason, ending.passed_at, ending.failure) == ("passed", T - 4.0, None)
    assert v.outcome == "completed"
    result = v.result(METRICS, completed=True, started_at=T - 20.0, now=T, passed_at=T - 4.0)
    assert (result["pass_through_time_s"], result["elapsed_s"]) == (16.0, 20.0)
    assert result["lost_vehicles"] == [3] and result["failures"] == []


def test_a_counting_failure_fails_a_passed_mission() -> None:
    v = verdict()
    v.record(v.monitor_failure(conflicts=1, tube_exits=0, t=T)[0])
    assert v.ending(passed=True, passed_at=None, flown_s=1.0, t=T).passed_at == T  # unknown: now
    assert v.outcome == "failed"


def test_every_vehicle_lost_ends_it_at_once() -> None:
    v = verdict(FailurePolicy(lost_vehicle=False), limit_s=1e9)
    v.presence({1, 2, 3}, set(), T)
    ending = v.ending(passed=False, passed_at=None, flown_s=0.0, t=T)
    assert ending is not None and ending.reason == "all_vehicles_lost" and ending.failure["counts"]


def test_a_snapshot_restores_the_failure_log_and_the_lost_set() -> None:
    v = verdict()
    for f in v.presence({2}, set(), T):
        v.record(f)
    snap = v.snapshot({"conflicts": 0})
    again = Verdict(FailurePolicy(), [1, 2, 3], 60.0, failures=snap["failures"], lost=snap["lost_sysids"])
    assert again.failures == v.failures and again.lost == {2} and again.outcome == "failed"


# ---------------------------------------------------------------------- discs
def test_an_obstacle_contact_fails_the_mission_by_default_and_a_disc_exit_is_only_reported() -> None:
    v = verdict()
    for f in v.monitor_failure(conflicts=0, tube_exits=0, obstacle_contacts=1, disc_exits=1, t=T):
        v.record(f)
    assert [(f["kind"], f["count"], f["counts"]) for f in v.failures] == [
        ("obstacle_contact", 1, True), ("disc_exit", 1, False)]
    assert v.ending(passed=True, passed_at=T, flown_s=1.0, t=T).reason == "passed"
    assert v.outcome == "failed"  # every vehicle passed, but one touched an obstacle
    result = v.result({**METRICS, "obstacle_contacts": 1, "min_disc_obstacle_gap_m": -0.039, "disc_exits": 1,
                       "min_disc_boundary_clearance_m": -0.04}, completed=False, started_at=T - 5.0, now=T)
    assert (result["obstacle_contacts"], result["min_disc_obstacle_gap_m"]) == (1, -0.039)
    assert (result["disc_exits"], result["min_disc_boundary_clearance_m"]) == (1, -0.04)
    assert [f["kind"] for f in result["failures"]] == ["obstacle_contact"]


def test_the_disc_policies_are_configurable_like_conflicts(tmp_path) -> None:
    path = tmp_path / "gcs.toml"
    path.write_text("[failure]\nobstacle_contact = false\ndisc_exit = true\n")
    policy = load_config(path).failure
    assert (policy.obstacle_contact, policy.disc_exit, policy.conflict) == (False, True, True)
    v = verdict(policy)
    for f in v.monitor_failure(conflicts=0, tube_exits=0, obstacle_contacts=1, disc_exits=1, t=T):
        v.record(f)
    assert [(f["kind"], f["counts"]) for f in v.failures] == [("obstacle_contact", False), ("disc_exit", True)]
    assert v.outcome == "failed"
    assert v.monitor_failure(conflicts=0, tube_exits=0, obstacle_contacts=1, disc_exits=1, t=T) == []
