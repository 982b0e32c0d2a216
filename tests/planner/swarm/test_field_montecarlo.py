"""A seeded offline Monte Carlo in field conditions (the benchmark is benchmarks/field_mc.py),
and the field options of ``columba simulate`` / ``columba sim spawn`` (one set of names).

What the controller must hold (issue 10): no conflict (2 r_p) and no disc-obstacle
contact at RTK-like noise (0.02 m, 0.02 m/s) on Table 2 and on the sine tube, and on the
wider sine tube also under a 2 m/s wind from any direction with 0.5 m/s gusts and +-20 %
vehicle spread.  (Table 2's 0.55 m start spacing leaves no room for gusts: see
benchmarks/field_mc.py.)  Metrics are of the true positions.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from columba.gcs.cli import cli
from columba.planner.mission.loading import load_mission
from columba.planner.swarm.field import FieldSpec
from columba.planner.swarm.simulation import mission_tube, simulate

ROOT = Path(__file__).resolve().parents[3]
RTK = {"pos_noise_m": 0.02, "vel_noise_m_s": 0.02}


@pytest.fixture(scope="module")
def missions() -> dict[str, tuple[object, object]]:
    out = {}
    for name in ("paper_table2", "sine_tube"):
        m = load_mission(ROOT / "configs" / f"{name}.toml")
        out[name] = (m, mission_tube(m))
    return out


def _windy(seed: int) -> dict[str, float]:
    angle = np.random.default_rng([seed, 99]).uniform(0.0, 2.0 * math.pi)
    return {"wind_north_m_s": 2.0 * math.cos(angle), "wind_east_m_s": 2.0 * math.sin(angle), "gust_m_s": 0.5,
            "gain_spread": 0.2, "vmax_spread": 0.2}


CASES = [("paper_table2", s, RTK) for s in range(6)] + [("sine_tube", s, {**RTK, **_windy(s)}) for s in range(8)]


@pytest.mark.parametrize("name, seed, fields", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_no_conflict_and_no_contact_in_the_field(missions, name: str, seed: int, fields: dict) -> None:
    mission, tube = missions[name]
    spec = FieldSpec(seed=seed, **fields)
    m = simulate(mission, tube=tube, record=False, field=spec).metrics
    summary = f"{name} {spec.describe()}: {m}"
    assert m["completed"], summary
    assert m["conflicts"] == 0 and m["min_separation_m"] >= 0.5, summary
    assert m["obstacle_contacts"] == 0, summary
    if m["min_disc_obstacle_gap_m"] is not None:
        assert m["min_disc_obstacle_gap_m"] > 0.0, summary
    if name == "sine_tube":
        assert m["disc_exits"] == 0 and m["tube_exits"] == 0, summary


@pytest.mark.parametrize("args, option", [
    (["--pos-noise", "-1"], "--pos-noise"), (["--wind", "2"], "--wind"), (["--wind", "a,b"], "--wind"),
    (["--gust-tau", "0"], "--gust-tau"), (["--gain-spread", "1.5"], "--gain-spread"),
    (["--dropout", "1"], "--dropout"), (["--field-seed", "x"], "--field-seed"),
    (["--wind-rejection", "-2"], "--wind-rejection"),
])
@pytest.mark.parametrize("command", ["simulate", "sim"])
def test_bad_field_options_exit_2_naming_the_option(command: str, args: list[str], option: str) -> None:
    head = ["simulate", str(ROOT / "configs" / "sine_tube.toml")] if command == "simulate" else \
        ["sim", "spawn", "-n", "1", "--gcs-port", "0"]
    result = CliRunner().invoke(cli, [*head, *args])
    assert result.exit_code == 2, result.output
    assert option + ":" in result.output, result.output


def test_simulate_options_reach_the_model() -> None:
    result = CliRunner().invoke(cli, ["simulate", str(ROOT / "configs" / "sine_tube.toml"), "--json", "--sensor", "rtk",
                                      "--wind", "1.5,-0.5", "--gust", "0.2", "--vmax-spread", "0.1",
                                      "--field-seed", "4"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    f = out["field"]
    assert (f["pos_noise_m"], f["wind_north_m_s"], f["wind_east_m_s"], f["gust_m_s"], f["vmax_spread"], f["seed"]) \
        == (0.02, 1.5, -0.5, 0.2, 0.1, 4)
    assert out["completed"] and out["conflicts"] == 0
