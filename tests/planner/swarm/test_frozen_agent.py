"""A vehicle whose agent froze flies its last setpoint until its autopilot's offboard-loss
failsafe holds it: with COM_OF_LOSS_T as the agents set it (0.5 s) the vehicles around
it keep clear of it; with PX4's default (1 s) the same cases end in a conflict (offline,
as the agents fly: planner/swarm/frozen.py; the flown case is tests/e2e/test_lost_vehicles.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from columba.planner.mission.loading import load_mission
from columba.planner.swarm.control import FAST, PAPER, ControlParams, local_commands
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.frozen import fly_with_frozen_agent
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.neighbours import COAST_S, HeardTable, heard_view
from columba.planner.swarm.simulation import mission_tube
from columba.planner.tube import Tube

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


def test_with_late_and_silent_vehicles_at_once_every_point_keeps_its_owner_and_velocity() -> None:
    """A late state (older than the coast, a longer --stale-after) and a silent vehicle in
    one view: points, owners and velocities stay row-aligned (the silent branch used to
    rebuild the owners from scratch, dropping the late vehicle's three)."""
    table = HeardTable(max_sysid=3)
    for i in (1, 2, 3):
        table.set_alive(i, True)
    now = 10.0
    for i, age in ((1, 0.05), (2, COAST_S + 0.05), (3, 3.0)):
        table.record(i, now - age, xi=(0.0, 5.0 * i), v=(2.0, 0.0), p=(-0.5, 5.0 * i), v_cmd=(2.0, 0.0),
                     offboard=True)
    view = heard_view(table, np.array([1, 2, 3]), np.zeros((3, 2)), now, stale_after_s=COAST_S + 0.5,
                      coast_s=COAST_S, gain_l=4.0)
    assert len(view.points) == len(view.point_ids) == len(view.point_v)
    assert [int(np.sum(view.point_ids == i)) for i in (1, 2, 3)] == [1, 4, 3]
    assert np.allclose(view.point_v[view.point_ids == 1], (2.0, 0.0))  # on time: its sent command
    assert not view.point_v[view.point_ids == 3].any()  # silent, not measured: assumed standing
    assert np.all(np.abs(view.points[:, 1] - 5.0 * view.point_ids) < 1e-9)  # each point is its owner's


# freezes of benchmarks/frozen_agent.py in which control.FAST's single file is rear-ended
# at the 0.5 s failsafe (the frozen vehicle reaches the slower one ahead of it)
@pytest.mark.parametrize("victim, at_s", [(6, 6.98), (10, 6.49)])
def test_with_the_failsafe_horizon_a_frozen_vehicle_cannot_reach_the_one_ahead(sine, victim: int,
                                                                                 at_s: float) -> None:
    tube, _, h, starts = sine
    bare = fly_with_frozen_agent(tube, FAST, h, starts, victim, at_s, after_s=3.0)
    assert bare.min_separation_m < 2 * FAST.r_p, bare  # the hazard
    guarded = dataclasses.replace(FAST, failsafe_horizon_s=COAST_S)
    run = fly_with_frozen_agent(tube, guarded, h, starts, victim, at_s, after_s=3.0)
    assert run.min_separation_m >= 2 * FAST.r_p, run


def test_the_failsafe_horizon_caps_the_approach_to_a_neighbour_ahead_by_its_gap() -> None:
    """Straight tube, a neighbour 1.5 m straight ahead: with the horizon h the command
    towards it is at most (gap - 2 r_p) / h, less what it closes itself, and never negative."""
    tube = Tube.from_samples([[0.0, 0.0], [20.0, 0.0]], [2.0, 2.0])
    me, ahead = np.array([[5.0, 0.0]]), np.array([[6.5, 0.0]])

    def cmd(params, v_ahead):
        return local_commands(me, np.array([[2.0, 0.0]]), tube, params, agent_ids=[1], sources_xi=ahead,
                              sources_id=[2], leader_owner=[], leaders_xi=np.zeros((0, 2)),
                              leaders_v=np.zeros((0, 2)), sources_v=np.array([v_ahead]))[0]

    free = cmd(FAST, (0.0, 0.0))
    guarded = dataclasses.replace(FAST, failsafe_horizon_s=0.5)
    gap = 1.5 - 2 * FAST.r_p
    assert free[0] > gap / 0.5 + 0.1  # without it: the filter's one-period bound only
    assert cmd(guarded, (0.0, 0.0))[0] <= gap / 0.5 + 1e-9
    assert cmd(guarded, (2.5, 0.0))[0] <= gap / 0.5 + 1e-9  # no credit for it moving away
    coming = cmd(guarded, (-1.5, 0.0))[0]
    assert coming <= max(gap / 0.5 - 1.5, 0.0) + 1e-9  # it comes back towards this one: less


def test_the_failsafe_horizon_without_the_safety_filter_is_refused_naming_the_field() -> None:
    with pytest.raises(ValueError, match="controller.failsafe_horizon_s"):
        dataclasses.replace(PAPER, failsafe_horizon_s=0.5)  # the paper's law has no filter
