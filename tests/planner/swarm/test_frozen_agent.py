"""A vehicle whose agent froze flies its last setpoint until its autopilot's offboard-loss
failsafe holds it: with COM_OF_LOSS_T as the agents set it (0.5 s) the vehicles around
it keep clear of it; with PX4's default (1 s) the same cases end in a conflict (offline,
as the agents fly: planner/swarm/frozen.py; the flown case is tests/e2e/test_lost_vehicles.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from columba.planner.mission.loading import load_mission
from columba.planner.swarm.control import ControlParams
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.frozen import fly_with_frozen_agent
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.neighbours import COAST_S, HeardTable, heard_view
from columba.planner.swarm.simulation import mission_tube

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
PX4_DEFAULT_S = 1.0


@pytest.fixture(scope="module")
def sine():
    m = load_mission(CONFIGS / "sine_tube.toml")
    tube = mission_tube(m)
    ids = tuple(range(1, m.swarm.count + 1))
    return tube, ControlParams.from_spec(m.controller), Hierarchy.from_spec(m.swarm, ids), \
        start_positions(tube, len(ids), m.swarm.formation)


# freezes of benchmarks/frozen_agent.py that end closer than 2 r_p at PX4's default
@pytest.mark.parametrize("victim, at_s", [(10, 5.25), (4, 4.95)])
def test_a_frozen_agents_vehicle_hits_nobody_once_its_failsafe_is_set_short(sine, victim: int, at_s: float) -> None:
    tube, params, h, starts = sine
    short = fly_with_frozen_agent(tube, params, h, starts, victim, at_s, coast_s=COAST_S)
    assert short.min_separation_m >= 2 * params.r_p, short
    assert short.passed > 0  # the others fly on past it
    long = fly_with_frozen_agent(tube, params, h, starts, victim, at_s, coast_s=PX4_DEFAULT_S, after_s=3.0)
    assert long.victim_min_m < 2 * params.r_p, long  # the hazard the short failsafe removes


def test_a_state_older_than_the_coast_is_also_where_its_vehicle_would_have_braked() -> None:
    table = HeardTable(max_sysid=3)
    for i in (1, 2, 3):
        table.set_alive(i, True)
    now = 10.0
    for i, age in ((1, 0.05), (2, COAST_S + 0.05)):
        table.record(i, now - age, xi=(0.0, 5.0 * i), v=(2.0, 0.0), p=(-0.5, 5.0 * i), v_cmd=(2.0, 0.0),
                     offboard=True)
    # (with the defaults a state goes stale as the failsafe fires: this takes a longer --stale-after)
    view = heard_view(table, np.array([1, 2, 3]), np.zeros((3, 2)), now, stale_after_s=COAST_S + 0.5,
                      coast_s=COAST_S, gain_l=4.0)
    mine = {i: view.points[view.point_ids == i] for i in (1, 2)}
    assert len(mine[1]) == 1  # on time: where its state, carried forward, puts it
    assert len(mine[2]) == 4  # late: that, and where it is had its agent stopped, braking to rest
    carried = mine[2][0, 0]
    assert np.all(mine[2][1:, 0] < carried)  # braked short of the carried-forward point
    assert view.lost == frozenset({3})  # late is not lost (3: never heard)
