"""A vehicle that stops mid-tube: the others step around it where the tube is wide
enough, queue safely where it is not, and :func:`passage_room` says which."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from columba.planner.mission.loading import load_mission
from columba.planner.swarm.control import ControlParams, pigeon_commands
from columba.planner.swarm.detour import detour_terms, passage_room
from columba.planner.swarm.dynamics import filtered_position, step
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.simulation import mission_tube

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def fly_with_one_frozen(config: str, victim: int, freeze_at_s: float, limit_s: float = 40.0, brake: bool = False):
    """The mission's swarm; ``victim`` stops dead at ``freeze_at_s`` and stays (its agent
    died, its autopilot holds); the others see it as a stationary point.  Returns the
    frozen position, how many others passed, and the smallest centre distance.

    ``brake``: the victim stops as the vehicle model does on a zero command (its velocity
    decays at the rate l, its filtered position ``xi`` -- where it comes to rest -- stays
    put, and the others see that point), instead of in one step: a vehicle cannot stop
    dead, and a stream that follows at less than its stopping distance ``2 r_p + v / l``
    (Columba's defaults do, see the README) cannot keep ``2 r_p`` from one that does."""
    m = load_mission(CONFIGS / config)
    tube, params = mission_tube(m), ControlParams.from_spec(m.controller)
    ids = tuple(range(1, m.swarm.count + 1))
    h = Hierarchy.from_spec(m.swarm, ids)
    p = start_positions(tube, len(ids), m.swarm.formation)
    v = np.zeros_like(p)
    others = [i for i in ids if i != victim]
    rows = np.array([i - 1 for i in others])
    without = h.without_all(frozenset({victim}))
    frozen = None
    min_sep = np.inf
    t = 0.0
    done = np.zeros(len(ids), bool)
    while t < limit_s:
        xi = filtered_position(p, v, params.gain_l)
        if frozen is None and t >= freeze_at_s:
            frozen = (xi if brake else p)[victim - 1].copy()
        if frozen is None:
            cmd = pigeon_commands(xi, v, tube, params, h, ids=ids)
        else:
            cmd = np.zeros_like(p)
            cmd[rows] = pigeon_commands(xi[rows], v[rows], tube, params, without, ids=others,
                                        obstacles_xi=frozen[None])
        for _ in range(5):
            p, v = step(p, v, cmd, params.gain_l, params.v_max, params.dt / 5, None)
            if frozen is not None and not brake:
                p[victim - 1], v[victim - 1] = frozen, 0.0
        t += params.dt
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        np.fill_diagonal(d, np.inf)
        min_sep = min(min_sep, float(d.min()))
        done = tube.project(p).past_finish
        if frozen is not None and np.all(done[rows]):
            break
    return tube, params, frozen, int(np.sum(done[rows])), min_sep


@pytest.mark.parametrize("seed", range(4))
def test_the_swarm_steps_around_a_vehicle_frozen_in_a_wide_tube(seed: int) -> None:
    rng = np.random.default_rng(seed)
    victim, at = int(rng.integers(1, 11)), float(rng.uniform(2.0, 4.5))
    tube, params, frozen, passed, min_sep = fly_with_one_frozen("sine_tube.toml", victim, at)
    room = passage_room(tube, frozen[None], params)[0]
    assert room.passable  # the sine tube is 3.2-3.8 m wide
    assert passed == 9, f"vehicle {victim} frozen at {frozen}: only {passed} of 9 others passed"
    assert min_sep >= 2 * params.r_p  # nobody touched anybody, the frozen one included


def test_where_the_tube_is_too_narrow_beside_it_the_swarm_queues_without_a_conflict() -> None:
    # vehicle 12 stops in the single-file section over obstacle 2, braking as a vehicle does
    tube, params, frozen, passed, min_sep = fly_with_one_frozen("paper_table2.toml", 12, 2.5, limit_s=25.0,
                                                                brake=True)
    room = passage_room(tube, frozen[None], params)[0]
    assert not room.passable and max(room.left_m, room.right_m) < room.need_m
    assert passed < 19  # some queue behind it (the daemon ends such a mission with the reason)
    assert min_sep >= 2 * params.r_p


def test_no_stationary_vehicle_no_side_step_and_an_agent_ignores_its_own_point() -> None:
    m = load_mission(CONFIGS / "sine_tube.toml")
    tube, params = mission_tube(m), ControlParams.from_spec(m.controller)
    xi = start_positions(tube, 5, m.swarm.formation)
    proj = tube.project(xi)
    done = np.zeros(5, bool)
    assert not detour_terms(xi, proj, done, np.zeros((0, 2)), tube, params).any()
    assert not detour_terms(xi, proj, done, xi[:1], tube, params)[0].any()  # its own report


def _at(tube, s: float, lateral: float) -> np.ndarray:
    tx, ty = tube.tangent_at(s)
    return tube.point_at(s) + lateral * np.array([-ty, tx])  # the normal: the tangent turned left


@pytest.mark.parametrize("behind, beside", [(0.5, 0.9), (0.5, 1.1), (0.8, 1.1)])
def test_a_vehicle_on_the_narrow_side_crosses_behind_the_held_one_to_the_passable_side(behind: float,
                                                                                       beside: float) -> None:
    """Held in the air 0.1 m left of the sine tube's centre line: 1.48 m on its left (too
    narrow), 1.68 m on its right.  A vehicle close behind it on the left must circle back
    behind it to the right; the forward pull of its task used to turn that circling back
    towards the obstacle, a saddle it never left (flown: 25 s until the stall verdict)."""
    m = load_mission(CONFIGS / "sine_tube.toml")
    tube, params = mission_tube(m), ControlParams.from_spec(m.controller)
    held = _at(tube, 4.9, 0.1)
    room = passage_room(tube, held[None], params)[0]
    assert room.left_m < room.need_m <= room.right_m
    ids = tuple(range(1, 11))
    alone = Hierarchy.from_spec(m.swarm, ids).without_all(frozenset(ids[:-1]))
    p = _at(tube, 4.9 - behind, 0.1 + beside)[None].astype(float)
    v = np.zeros_like(p)
    closest, t = np.inf, 0.0
    while tube.project(p).along[0] < 4.9 + 1.0:
        assert t < 10.0, f"still behind it after 10 s, at {tube.project(p).along[0]:.2f} m"
        cmd = pigeon_commands(filtered_position(p, v, params.gain_l), v, tube, params, alone, ids=(10,),
                              obstacles_xi=held[None])
        for _ in range(5):
            p, v = step(p, v, cmd, params.gain_l, params.v_max, params.dt / 5, None)
            closest = min(closest, float(np.linalg.norm(p[0] - held)))
        t += params.dt
    assert tube.project(p).lateral[0] < 0.1  # it went round on the right
    assert closest >= 2 * params.r_s  # the safety discs never touched
