"""The Zenoh protocol: key expressions, the binary agent state and the typed plan message."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import typing
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from columba.gcs.protocol import STATE_SIZE, AgentState, ControllerMessage, Keys, SwarmCommand, SwarmPlan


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
    assert keys.state(7, "3_-1") == "fleet/a/state/3_-1/7"
    assert keys.state_at(7, (25.0, -0.5)) == "fleet/a/state/3_-1/7"  # 8 m cells
    assert Keys.sysid_of(keys.state_at(7, (1.0, 1.0))) == 7
    assert Keys.sysid_of(keys.state_moved(7, "0_0")) == 7
    assert Keys.sysid_of(keys.agent_alive(42)) == 42
    assert keys.plan_version("m1", 3) == "fleet/a/plan/m1/v3"


def test_swarm_command_rejects_unknown_commands() -> None:
    with pytest.raises(ValueError):
        SwarmCommand(seq=1, mission_id="m", command="explode", issued_at=0.0)  # type: ignore[arg-type]


# ============================================================================ the plan message
REPO = Path(__file__).resolve().parents[2]
SHIPPED = ["sine_tube.toml", "paper_fig6.toml", "paper_table2.toml"]  # Columba's and the paper's parameters; PIO


def bits(value: Any) -> Any:
    """Every float as its exact hex form (tells -0.0 from 0.0), recursively."""
    if isinstance(value, float):
        return value.hex()
    if isinstance(value, dict):
        return {k: bits(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [bits(v) for v in value]
    return value


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.fixture(scope="module", params=SHIPPED)
def planned(request: pytest.FixtureRequest) -> tuple[Any, Any]:
    """A shipped mission compiled as the daemon compiles it, and the planner's own result."""
    from columba.gcs.daemon.compile import compile_mission, read_mission
    from columba.planner.path.planning import plan_mission

    path = REPO / "configs" / request.param
    mission = read_mission(path.read_text(), str(path))
    return compile_mission(mission, str(path), issued_at=1_765_000_000.5).plan, (mission, plan_mission(mission))


def test_a_planned_missions_tube_and_controller_survive_json_bit_for_bit(planned: tuple[Any, Any]) -> None:
    from columba.planner.swarm.control import ControlParams

    plan, (mission, result) = planned
    back = SwarmPlan.model_validate_json(plan.model_dump_json())
    assert bits(back.model_dump()) == bits(plan.model_dump())
    # the objects an agent and the daemon build from it: the planner's tube at the wire's
    # precision (6 decimals, the only loss) and the planner's parameters exactly
    tube, sent = back.tube.to_tube(), plan.tube.to_tube()
    assert same_bits(tube.centerline, sent.centerline) and same_bits(tube.radius, sent.radius)
    assert same_bits(tube.s, sent.s) and same_bits(tube.tangent, sent.tangent)
    assert same_bits(tube.centerline, result.tube.centerline.round(6))
    assert same_bits(tube.radius, result.tube.radius.round(6))
    params = back.controller.to_params()
    expected = ControlParams.from_spec(mission.controller)
    assert params == expected and bits(dataclasses.asdict(params)) == bits(dataclasses.asdict(expected))
    assert ControllerMessage.from_params(params) == back.controller


def test_the_controller_message_is_every_control_parameter_typed_with_no_defaults() -> None:
    from columba.planner.swarm.control import ControlParams

    hints = typing.get_type_hints(ControlParams)
    fields = ControllerMessage.model_fields
    assert list(fields) == [f.name for f in dataclasses.fields(ControlParams)]
    assert {name: f.annotation for name, f in fields.items()} == {name: hints[name] for name in fields}
    assert all(f.is_required() for f in fields.values())


def refusal(data: dict[str, Any], *, as_json: bool = False) -> tuple[str, str]:
    """Where and why a plan message is refused (its first error)."""
    with pytest.raises(ValidationError) as info:
        if as_json:
            SwarmPlan.model_validate_json(json.dumps(data))  # json.dumps writes NaN as NaN
        else:
            SwarmPlan.model_validate(data)
    first = info.value.errors()[0]
    return ".".join(str(p) for p in first["loc"]), first["msg"]


def test_an_invalid_plan_message_is_refused_naming_the_field(planned: tuple[Any, Any]) -> None:
    good = planned[0].model_dump(mode="json")

    def edited(section: str, change: Any) -> dict[str, Any]:
        data = copy.deepcopy(good)
        change(data[section])
        return data

    def nan_radius(t: dict[str, Any]) -> None:
        t["radius"][3] = math.nan

    assert refusal(edited("tube", nan_radius))[0] == "tube.radius.3"
    assert refusal(edited("tube", nan_radius), as_json=True)[0] == "tube.radius.3"
    inf_point = edited("tube", lambda t: t["centerline"].__setitem__(2, [1.0, math.inf]))
    assert refusal(inf_point)[0] == "tube.centerline.2.1"
    where, why = refusal(edited("tube", lambda t: t["radius"].pop()))
    assert where == "tube.radius" and "radii for" in why
    assert refusal(edited("tube", lambda t: t["centerline"].__setitem__(0, [0.0, 1.0, 2.0])))[0] == "tube.centerline.0"
    assert refusal(edited("tube", lambda t: t.__setitem__("centerline", t["centerline"][:1])))[0] == "tube.centerline"
    assert refusal(edited("tube", lambda t: t["radius"].__setitem__(0, 0.0)))[0] == "tube.radius.0"
    assert refusal(edited("controller", lambda c: c.__setitem__("k9", 1.0))) == ("controller.k9",
                                                                                 "Extra inputs are not permitted")
    assert refusal(edited("controller", lambda c: c.pop("r_p")))[0] == "controller.r_p"
    assert refusal(edited("controller", lambda c: c.__setitem__("barrier", "soft")))[0] == "controller.barrier"
    # the law's own range checks, worded by the law
    negative = edited("controller", lambda c: c.__setitem__("r_s", -1.0))
    assert "controller.r_s must be a positive number" in refusal(negative)[1]
