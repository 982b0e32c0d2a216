"""Presence and loss on a manual clock: no sleeps, exact boundaries."""

from __future__ import annotations

import pytest

from columba.gcs.clock import ManualClock
from columba.gcs.daemon.presence import Presence
from columba.gcs.protocol import AgentState

TIMEOUT_S = 2.0


def state(sysid: int) -> AgentState:
    return AgentState(sysid, 0.0, (1.0, 0.0), (0.0, 0.0), (1.0, 0.0))


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


def test_a_vehicle_never_heard_from_is_absent_not_lost(clock: ManualClock) -> None:
    p = Presence(TIMEOUT_S)
    clock.advance(3600.0)
    assert not p.lost(1, clock.monotonic())
    assert p.state_age_s(1, clock.monotonic()) is None and p.telemetry_age_s(1, clock.monotonic()) is None


def test_an_agent_silent_for_the_timeout_is_lost_whatever_its_telemetry_says(clock: ManualClock) -> None:
    """A frozen agent keeps its token and its vehicle keeps talking (its failsafe holds
    it), yet nobody flies it: its states stopping is what counts."""
    p = Presence(TIMEOUT_S)
    p.token(1, True)
    p.state(state(1), clock.monotonic())
    for _ in range(int(TIMEOUT_S / 0.05)):
        clock.advance(0.05)
        p.telemetry(1, clock.monotonic())  # the vehicle streams on after its agent went quiet
    assert not p.lost(1, clock.monotonic())  # exactly the timeout since the state
    assert p.state_age_s(1, clock.monotonic()) == pytest.approx(TIMEOUT_S)
    clock.advance(0.001)
    p.telemetry(1, clock.monotonic())
    assert p.lost(1, clock.monotonic())
    assert p.lost_reason(1, clock.monotonic()).startswith("agent silent for 2.0 s (telemetry 0.0 s old")
    p.state(state(1), clock.monotonic())  # heard again: no longer lost
    assert not p.lost(1, clock.monotonic()) and p.lost_reason(1, clock.monotonic()) is None


def test_telemetry_alone_keeps_a_vehicle_no_agent_spoke_for_present(clock: ManualClock) -> None:
    p = Presence(TIMEOUT_S)
    for _ in range(10):
        p.telemetry(1, clock.monotonic())
        clock.advance(1.0)
    assert not p.lost(1, clock.monotonic())
    clock.advance(TIMEOUT_S)
    assert p.lost(1, clock.monotonic())


def test_a_token_gone_is_lost_at_once_however_fresh_the_state(clock: ManualClock) -> None:
    p = Presence(TIMEOUT_S)
    p.token(1, True)
    p.state(state(1), clock.monotonic())
    assert p.up(1) and not p.lost(1, clock.monotonic())
    p.token(1, False)
    assert not p.up(1) and p.lost(1, clock.monotonic())
    p.token(1, True)  # the agent restarted
    assert not p.lost(1, clock.monotonic())


def test_listener_stamps_count_as_heard_when_they_change(clock: ManualClock) -> None:
    """The listener's stamps are wall time: only a change of stamp says a frame arrived."""
    p = Presence(TIMEOUT_S)
    p.telemetry_seen({1: 1_700_000_000.0, 2: 1_700_000_000.0}, clock.monotonic())
    clock.advance(1.5)
    p.telemetry_seen({1: 1_700_000_001.4, 2: 1_700_000_000.0}, clock.monotonic())  # only 1 sent again
    assert p.telemetry_age_s(1, clock.monotonic()) == 0.0
    assert p.telemetry_age_s(2, clock.monotonic()) == pytest.approx(1.5)
    clock.advance(0.6)
    assert p.lost(2, clock.monotonic()) and not p.lost(1, clock.monotonic())


def test_the_last_state_is_kept_for_the_report(clock: ManualClock) -> None:
    p = Presence(TIMEOUT_S)
    s = state(4)
    p.state(s, clock.monotonic())
    assert p.last_state(4) is s and p.last_state(5) is None


def test_the_timeout_must_be_positive() -> None:
    with pytest.raises(ValueError, match="lost_timeout_s"):
        Presence(0.0)


def test_a_withdrawn_token_counts_after_a_grace_that_lets_the_daemon_see_its_router_went(clock: ManualClock) -> None:
    """When a router goes, every token is withdrawn at once: the daemon gets half a
    second to notice that its own link went, before it believes every agent did."""
    p = Presence(TIMEOUT_S)
    p.token(1, True)
    p.state(state(1), clock.monotonic())
    p.token(1, False, at=clock.monotonic())
    clock.advance(Presence.TOKEN_GRACE_S - 0.01)
    assert not p.lost(1, clock.monotonic())
    clock.advance(0.02)
    assert p.lost(1, clock.monotonic()) and p.lost_reason(1, clock.monotonic()).startswith("agent gone")
