"""The mission phase table: which command moves which phase where, and what it switches."""

from __future__ import annotations

import pytest

from columba.gcs.daemon.phases import (
    COMMANDS,
    FINAL,
    IN_FLIGHT,
    PHASES,
    CommandRefused,
    command,
    upload_refusal,
    verdict,
)

MISSION_PHASES = [p for p in PHASES if p != "idle"]  # the phases a current mission can be in


@pytest.mark.parametrize("phase", MISSION_PHASES)
def test_safety_commands_are_never_refused_and_land_in_a_known_phase(phase: str) -> None:
    for name in ("hold", "land", "abort"):
        move = command(phase, name, mission_id="m")
        assert move.before == phase and move.after in PHASES


@pytest.mark.parametrize(("phase", "after"), [("planned", "flying"), ("holding", "flying")])
def test_start_flies_a_planned_or_held_mission(phase: str, after: str) -> None:
    move = command(phase, "start", mission_id="m")
    assert move.after == after and move.monitor_on and not move.ends_flight_early


@pytest.mark.parametrize("phase", ["flying", "landing", "completed", "failed", "aborted"])
def test_start_is_refused_elsewhere_and_a_final_phase_says_how_to_fly_again(phase: str) -> None:
    with pytest.raises(CommandRefused) as info:
        command(phase, "start", mission_id="m")
    assert str(info.value).startswith(f"cannot start: mission 'm' is {phase}")
    assert ("upload it again" in str(info.value)) == (phase in FINAL)


def test_the_table() -> None:
    after = {}
    for phase in MISSION_PHASES:
        for name in COMMANDS:
            try:
                after[phase, name] = command(phase, name, mission_id="m").after
            except CommandRefused:
                after[phase, name] = None
    assert after == {
        ("planned", "start"): "flying", ("planned", "hold"): "planned",
        ("planned", "land"): "landing", ("planned", "abort"): "aborted",
        ("flying", "start"): None, ("flying", "hold"): "holding",
        ("flying", "land"): "landing", ("flying", "abort"): "aborted",
        ("holding", "start"): "flying", ("holding", "hold"): "holding",
        ("holding", "land"): "landing", ("holding", "abort"): "aborted",
        ("landing", "start"): None, ("landing", "hold"): "landing",
        ("landing", "land"): "landing", ("landing", "abort"): "aborted",
        **{(p, "start"): None for p in FINAL},
        **{(p, c): p for p in FINAL for c in ("hold", "land", "abort")},
    }


def test_what_a_move_switches() -> None:
    assert command("flying", "hold", mission_id="m").starts_hold
    assert not command("planned", "hold", mission_id="m").starts_hold  # nothing to hold yet
    # the numbers are recorded when a flight ends before its verdict, once
    assert command("flying", "land", mission_id="m").ends_flight_early
    assert command("holding", "abort", mission_id="m").ends_flight_early
    assert not command("landing", "abort", mission_id="m").ends_flight_early
    assert not command("completed", "abort", mission_id="m").ends_flight_early
    # the monitor stops judging once aborted, or landed without ever flying; a landing
    # flight is still judged
    assert command("landing", "abort", mission_id="m").monitor_off
    assert command("planned", "land", mission_id="m").monitor_off
    assert not command("flying", "land", mission_id="m").monitor_off


def test_an_unknown_command_is_an_error_not_a_refusal() -> None:
    with pytest.raises(ValueError, match="unknown command 'explode'"):
        command("flying", "explode", mission_id="m")


def test_the_verdict_ends_a_flying_mission_only() -> None:
    assert verdict("flying", "completed") == "completed" and verdict("flying", "failed") == "failed"
    assert verdict("aborted", "failed") == "failed"  # a failure aborted it, then ended it
    for phase in ("planned", "holding", "landing", "completed"):
        with pytest.raises(ValueError):
            verdict(phase, "completed")


def test_uploads_wait_while_a_mission_is_in_flight_unless_they_repeat_it() -> None:
    def refusal(phase: str, mission_id: str = "a", sha: str = "s1") -> str | None:
        return upload_refusal(current_id="a", phase=phase, current_sha="s1", current_version=3,
                              mission_id=mission_id, sha=sha)

    for phase in IN_FLIGHT:
        assert refusal(phase) is None  # the same text: idempotent
        assert refusal(phase, "b") == f"mission 'a' is {phase}; land or abort it before uploading 'b'"
        assert "other content (v3)" in (refusal(phase, sha="s2") or "")
    for phase in ("planned", *FINAL):
        assert refusal(phase, "b") is None and refusal(phase, sha="s2") is None
