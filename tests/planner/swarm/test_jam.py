"""An agent between two neighbours in a line does not jam (the safety filter's slab).

Per-vehicle EKF origins put each vehicle's plane position off by up to a few
millimetres (GPS_GLOBAL_ORIGIN is sent in 1e-7 degrees), and RTK noise or a jittered
start grid by more.  Before the slab, the filter's two half-planes towards neighbours
on opposite sides met in a wedge that opened forwards or only backwards by the sign of
that error: Table 2's 20 vehicles from starts moved +/- 4 mm jammed in 3 of 8 seeds
offline and in 6 of 7 flown runs (three abreast where the tube narrows, every command
exactly zero).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from columba.planner.mission.loading import load_mission
from columba.planner.swarm.control import DEFAULTS, pigeon_command
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.kernels import OPPOSED_DEG
from columba.planner.swarm.simulation import mission_tube, simulate
from columba.planner.tube import Tube

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def straight() -> Tube:
    return Tube.from_samples(np.array([[0.0, 0.0], [20.0, 0.0]]), np.array([1.5, 1.5]))


def _between(bend_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An agent on the centre line of a straight tube, neighbours 0.55 m to each side,
    the line through the three bent by ``bend_deg`` (the near one slightly ahead)."""
    b = math.radians(bend_deg)
    me = np.array([5.0, 0.0])
    left = me + 0.55 * np.array([math.sin(b), math.cos(b)])
    right = me + 0.55 * np.array([0.0, -1.0])
    return me, left, right


@pytest.mark.parametrize("bend_deg", [0.0, 0.3, -0.3, 2.0, -2.0, 0.9 * OPPOSED_DEG])
def test_agent_between_two_neighbours_moves_on_and_barely_closes_either(bend_deg: float) -> None:
    tube = straight()
    me, left, right = _between(bend_deg)
    cmd = pigeon_command(me, (0.0, 0.0), tube, DEFAULTS, neighbours_xi=np.array([left, right]),
                         leaders_xi=np.zeros((0, 2)), leaders_v=np.zeros((0, 2)))
    assert cmd[0] > 0.5 * DEFAULTS.v_max  # on along the tube, not jammed at zero
    w = math.radians(OPPOSED_DEG)
    for nb in (left, right):
        towards = (nb - me) / np.linalg.norm(nb - me)
        assert float(cmd @ towards) <= np.linalg.norm(cmd) * math.sin(w / 2) + 1e-9


def test_a_neighbour_straight_ahead_still_stops_the_agent() -> None:
    """The slab is only for neighbours on opposite sides: one ahead inside 2 r_s is not
    approached at all."""
    tube = straight()
    me = np.array([5.0, 0.0])
    cmd = pigeon_command(me, (0.0, 0.0), tube, DEFAULTS, neighbours_xi=np.array([[5.55, 0.01], [5.0, 0.55]]),
                         leaders_xi=np.zeros((0, 2)), leaders_v=np.zeros((0, 2)))
    assert cmd[0] <= 1e-9


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_table2_from_starts_moved_2cm_passes_without_conflict(seed: int) -> None:
    mission = load_mission(CONFIGS / "paper_table2.toml")
    tube = mission_tube(mission)
    p0 = start_positions(tube, mission.swarm.count, mission.swarm.formation)
    start = p0 + np.random.default_rng(seed).uniform(-0.02, 0.02, p0.shape)
    result = simulate(mission, tube=tube, start=start, record=False, time_limit_s=40.0)
    d = result.to_dict()
    assert result.completed, d
    assert d["conflicts"] == 0
    assert d["min_separation_m"] > 2 * DEFAULTS.r_p
