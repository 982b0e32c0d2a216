"""The Zenoh protocol: key expressions and the binary agent state."""

from __future__ import annotations

import pytest

from columba.gcs.protocol import STATE_SIZE, AgentState, Keys, SwarmCommand


def test_agent_state_round_trip() -> None:
    st = AgentState(17, 1_765_000_000.125, (1.5, -2.25), (0.5, 0.0), (1.25, -2.0), 3.5, flags=1, v_cmd=(0.75, -0.5))
    back = AgentState.decode(st.encode())
    assert (back.sysid, back.flags, back.stamp) == (17, 1, 1_765_000_000.125)
    assert back.xi == pytest.approx((1.5, -2.25)) and back.v == pytest.approx((0.5, 0.0))
    assert back.v_cmd == pytest.approx((0.75, -0.5))
    assert back.finished and len(st.encode()) == STATE_SIZE
    assert AgentState(1, 0.0, (0, 0), (1.0, 2.0), (0, 0)).v_cmd == (1.0, 2.0)  # unknown command: its velocity


def test_truncated_state_is_refused_with_its_size() -> None:
    with pytest.raises(ValueError, match=str(STATE_SIZE)):
        AgentState.decode(b"\x00" * (STATE_SIZE - 1))


def test_keys_and_sysid_parsing() -> None:
    keys = Keys("fleet/a")
    assert keys.state(7) == "fleet/a/state/7"
    assert Keys.sysid_of(keys.agent_alive(42)) == 42
    assert keys.plan_version("m1", 3) == "fleet/a/plan/m1/v3"


def test_swarm_command_rejects_unknown_commands() -> None:
    with pytest.raises(ValueError):
        SwarmCommand(seq=1, mission_id="m", command="explode", issued_at=0.0)  # type: ignore[arg-type]
