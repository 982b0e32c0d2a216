"""The pigeon velocity command: the distributed per-agent form, the vectorised form, and
the properties each term must have (METHOD.md section 4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.planner.mission.schema import ControllerSpec, SineTube
from columba.planner.swarm.control import DEFAULTS, PAPER, ControlParams, pigeon_command, pigeon_commands
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.tube import Tube


@pytest.fixture(scope="module")
def tube() -> Tube:
    return Tube.from_sine(SineTube(length_m=20.0, amplitude_m=1.5, wavelength_m=16.0))


def straight(radius: float = 2.0, length: float = 20.0) -> Tube:
    return Tube.from_samples([[0.0, 0.0], [length, 0.0]], [radius, radius])


def _per_agent(xi, v, tube, params, hierarchy, ids):
    out = np.empty_like(xi)
    row = {sysid: k for k, sysid in enumerate(ids)}
    for k, sysid in enumerate(ids):
        others = np.delete(xi, k, axis=0)
        lead = [row[le] for le in hierarchy.leaders[sysid]]
        out[k] = pigeon_command(
            xi[k], v[k], tube, params,
            neighbours_xi=others, leaders_xi=xi[lead], leaders_v=v[lead],
        )
    return out


@pytest.mark.parametrize("params", [PAPER, DEFAULTS], ids=["paper", "defaults"])
@pytest.mark.parametrize("n", [2, 10, 37])
def test_per_agent_and_vectorised_commands_agree(tube: Tube, params: ControlParams, n: int) -> None:
    rng = np.random.default_rng(n)
    # a dense cloud inside and around the tube, so every term is active somewhere
    s = rng.uniform(0.0, tube.length + 1.0, n)
    xi = tube.point_at(np.minimum(s, tube.length)) + rng.normal(scale=0.6, size=(n, 2))
    v = rng.normal(scale=1.0, size=(n, 2))
    ids = list(range(1, n + 1))
    hierarchy = Hierarchy.table1() if n == 10 else Hierarchy.auto(ids)
    vec = pigeon_commands(xi, v, tube, params, hierarchy)
    one = _per_agent(xi, v, tube, params, hierarchy, ids)
    np.testing.assert_allclose(vec, one, rtol=1e-9, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from(["paper", "defaults"]))
def test_commands_never_exceed_v_max(seed: int, which: str) -> None:
    params = PAPER if which == "paper" else DEFAULTS
    rng = np.random.default_rng(seed)
    t = straight(1.0)
    xi = rng.uniform([-1, -1.5], [21, 1.5], size=(12, 2))
    v = rng.normal(scale=3.0, size=(12, 2))
    cmd = pigeon_commands(xi, v, t, params, Hierarchy.auto(range(1, 13)))
    assert np.all(np.linalg.norm(cmd, axis=1) <= params.v_max + 1e-9)


def test_lone_leader_on_the_centre_line_migrates_at_v_max_along_the_tangent(tube: Tube) -> None:
    s = 5.0
    xi = tube.point_at(s)
    cmd = pigeon_command(xi, np.zeros(2), tube, DEFAULTS, neighbours_xi=np.empty((0, 2)),
                         leaders_xi=np.empty((0, 2)), leaders_v=np.empty((0, 2)))
    np.testing.assert_allclose(cmd, DEFAULTS.v_max * tube.project(xi).tangent[0], atol=1e-9)


def test_migration_past_the_finishing_line() -> None:
    """The paper stops migrating at the line; Columba's default runs out exit_distance_m
    along the final tangent first, so arrivals do not meet a wall of stopped vehicles."""
    t = straight()
    none = np.empty((0, 2))

    def cmd(params: ControlParams, x: float, **kw: object) -> np.ndarray:
        return pigeon_command([x, 0.0], [0.0, 0.0], t, params, neighbours_xi=none, leaders_xi=none,
                              leaders_v=none, **kw)

    np.testing.assert_allclose(cmd(PAPER, 20.5), 0.0)
    np.testing.assert_allclose(cmd(DEFAULTS, 20.5), [DEFAULTS.v_max, 0.0], atol=1e-9)
    np.testing.assert_allclose(cmd(DEFAULTS, 20.0 + DEFAULTS.exit_distance_m + 0.1), 0.0)
    # the agent may say it is finished; the run-out is still measured from the line
    np.testing.assert_allclose(cmd(PAPER, 19.0, finished=True), 0.0)
    # "past the line" is the vehicle p = xi - v / l, not xi, which runs |v| / l ahead
    ahead = pigeon_command([20.5, 0.0], [3.0, 0.0], t, PAPER, neighbours_xi=none, leaders_xi=none, leaders_v=none)
    np.testing.assert_allclose(ahead, [PAPER.v_max, 0.0], atol=1e-9)


@pytest.mark.parametrize("params", [PAPER, DEFAULTS], ids=["paper", "defaults"])
def test_boundary_term_pushes_inward_and_grows_towards_the_wall(params: ControlParams) -> None:
    t = straight(1.0)
    none = np.empty((0, 2))
    no_migration = dataclasses.replace(params, k1=0.0, v_max=1e9, pair_cap=None)
    pushes = []
    for y in (0.62, 0.7, 0.78, 0.83):
        cmd = pigeon_command([5.0, y], [0.0, 0.0], t, no_migration, neighbours_xi=none, leaders_xi=none, leaders_v=none)
        assert abs(cmd[0]) < 1e-9 and cmd[1] < 0  # towards the centre line
        pushes.append(-cmd[1])
    assert pushes == sorted(pushes) and pushes[-1] > pushes[0]
    # on the centre line of a wide tube: no boundary term at all
    far = pigeon_command([5.0, 0.0], [0.0, 0.0], straight(3.0), no_migration, neighbours_xi=none,
                         leaders_xi=none, leaders_v=none)
    np.testing.assert_allclose(far, 0.0, atol=1e-12)


@pytest.mark.parametrize("params", [PAPER, DEFAULTS], ids=["paper", "defaults"])
def test_inter_vehicle_repulsion_is_mutual_and_local(params: ControlParams) -> None:
    t = straight(3.0)
    p = dataclasses.replace(params, k1=0.0)
    close = p.pair_offset_m + 0.5 * p.r_c
    xi = np.array([[5.0, 0.0], [5.0 + close, 0.0]])
    cmd = pigeon_commands(xi, np.zeros((2, 2)), t, p, None)
    assert cmd[0, 0] < 0 < cmd[1, 0]
    np.testing.assert_allclose(cmd[0], -cmd[1], atol=1e-12)
    apart = np.array([[5.0, 0.0], [5.0 + p.neighbour_range_m + 0.01, 0.0]])
    np.testing.assert_allclose(pigeon_commands(apart, np.zeros((2, 2)), t, p, None), 0.0, atol=1e-12)


def test_priority_saturation_keeps_repulsion_whole_against_the_task() -> None:
    """A follower pulled straight into a neighbour by a far leader (filter and caps off,
    so the saturation alone is tested)."""
    t = straight(3.0)
    none = np.empty((0, 2))
    leader = (np.array([[15.0, 0.0]]), np.zeros((1, 2)))  # pull k4 * 10 = 5 m/s forward
    for sat in ("priority", "clip"):
        p = dataclasses.replace(DEFAULTS, k1=0.0, saturation=sat, filter_gamma=None, follow_cap=None)
        # barely inside the band: repulsion small, the task is scaled to fit, not the repulsion
        nb = np.array([[5.0 + 2 * p.r_s + 0.5, 0.0]])
        rep = pigeon_command([5.0, 0.0], [0.0, 0.0], t, p, neighbours_xi=nb, leaders_xi=none, leaders_v=none)
        pulled = pigeon_command([5.0, 0.0], [0.0, 0.0], t, p, neighbours_xi=nb, leaders_xi=leader[0], leaders_v=leader[1])
        assert rep[0] < 0 and pulled[0] == pytest.approx(p.v_max)
        # deep in the band: repulsion alone exceeds v_max
        nb = np.array([[5.0 + 2 * p.r_s + 0.2, 0.0]])
        rep = pigeon_command([5.0, 0.0], [0.0, 0.0], t, p, neighbours_xi=nb, leaders_xi=none, leaders_v=none)
        pulled = pigeon_command([5.0, 0.0], [0.0, 0.0], t, p, neighbours_xi=nb, leaders_xi=leader[0], leaders_v=leader[1])
        if sat == "priority":
            # the whole speed budget goes to moving away; the leader's pull is dropped
            np.testing.assert_allclose(pulled, [-p.v_max, 0.0], atol=1e-12)
            np.testing.assert_allclose(pulled, rep, atol=1e-12)
        else:
            assert rep[0] == pytest.approx(-p.v_max) and rep[0] + 1.0 < pulled[0] < 0  # diluted


def test_priority_saturation_never_lets_neighbours_push_into_the_wall() -> None:
    t = straight(1.0)
    none = np.empty((0, 2))
    p = dataclasses.replace(DEFAULTS, k1=0.0, filter_gamma=None)
    xi = np.array([5.0, 0.6])  # near the left wall
    nb = np.array([[5.0, 0.6 - 2 * p.r_s - 0.05], [5.2, 0.6 - 2 * p.r_s - 0.02]])  # two below, pushing up
    cmd = pigeon_command(xi, [0.0, 0.0], t, p, neighbours_xi=nb, leaders_xi=none, leaders_v=none)
    assert cmd[1] < 0  # still towards the centre line
    clip = pigeon_command(xi, [0.0, 0.0], t, dataclasses.replace(p, saturation="clip", wall_step=None),
                          neighbours_xi=nb, leaders_xi=none, leaders_v=none)
    assert np.linalg.norm(clip) <= p.v_max + 1e-9


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 100_000))
def test_safety_filter_keeps_every_gap_from_closing_faster_than_gamma(seed: int) -> None:
    """With the filter, one held command shrinks no pair gap and no wall gap below
    (1 - gamma) of its value (pairs: both agents' commands applied).  A pair's gap is
    |xi_ij| - 2 r_p (the agent ahead may close on one clearly behind it down to the
    discs), and |xi_ij| - 2 r_s too while neither is clearly behind the other."""
    rng = np.random.default_rng(seed)
    t = straight(1.2)
    p = dataclasses.replace(DEFAULTS, latency_margin_s=0.0)
    n = 8
    # spread out so every pair starts with a positive gap
    xi = np.column_stack([rng.uniform(1.0, 19.0, n), rng.uniform(-0.5, 0.5, n)])
    xi = xi[np.argsort(xi[:, 0])]
    xi[:, 0] = 1.0 + np.cumsum(np.full(n, 2 * p.r_s + 0.05)) + np.cumsum(rng.uniform(0, 0.4, n))
    v = rng.normal(scale=2.0, size=(n, 2))
    cmd = pigeon_commands(xi, v, t, p, Hierarchy.auto(range(1, n + 1)))
    nxt = xi + p.dt * cmd
    iu = np.triu_indices(n, 1)
    rel = xi[:, None] - xi[None]
    dist0 = np.linalg.norm(rel, axis=2)
    dist1 = np.linalg.norm(nxt[:, None] - nxt[None], axis=2)
    for offset, pairs in ((2 * p.r_p, np.ones((n, n), dtype=bool)),
                          (2 * p.r_s, np.abs(rel[..., 0]) <= 0.1 * dist0)):  # the tube runs along x
        d0, d1 = dist0 - offset, dist1 - offset
        sel = pairs[iu]
        assert np.all(d1[iu][sel] >= (1 - p.filter_gamma) * d0[iu][sel] - 1e-9)
    w0 = t.project(xi).boundary_distance - p.wall_offset_m
    w1 = t.project(nxt).boundary_distance - p.wall_offset_m
    assert np.all(w1 >= (1 - p.filter_gamma) * np.minimum(w0, 10) - 1e-9)


def test_leader_follower_term_matches_eq_20() -> None:
    t = straight(5.0)
    p = dataclasses.replace(PAPER, k1=0.0, k2=0.0, k3=0.0, saturation="clip", v_max=100.0)
    xi, v = np.array([2.0, 0.5]), np.array([0.3, 0.0])
    lx = np.array([[4.0, 0.0], [3.0, 1.0]])
    lv = np.array([[1.0, 0.0], [0.5, 0.5]])
    cmd = pigeon_command(xi, v, t, p, neighbours_xi=lx, leaders_xi=lx, leaders_v=lv)
    expect = -sum(p.k4 * (xi - lx[k]) + p.k5 * (v - lv[k]) for k in range(2))
    np.testing.assert_allclose(cmd, expect, atol=1e-12)


def test_params_from_spec_fill_unset_fields_with_defaults_and_round_trip() -> None:
    spec = ControllerSpec(k1=1.0, r_c=0.4, v_max=2.0)
    params = ControlParams.from_spec(spec)
    assert (params.r_c, params.v_max) == (0.4, 2.0)
    assert params.r_s == DEFAULTS.r_s and params.saturation == DEFAULTS.saturation
    assert ControlParams.from_spec(ControllerSpec()) == DEFAULTS
    assert ControlParams.from_dict(params.to_dict()) == params
    assert ControlParams.from_dict(PAPER.to_dict()) == PAPER
    with pytest.raises(ValueError, match="unknown controller parameter"):
        ControlParams.from_dict({"k9": 1.0})
    with pytest.raises(ValueError, match="controller.r_p"):
        dataclasses.replace(DEFAULTS, r_p=-1.0)


def test_paper_preset_is_section_5_1() -> None:
    assert (PAPER.k1, PAPER.k2, PAPER.k3, PAPER.k4, PAPER.k5) == (1, 1, 1, 0.5, 0.5)
    assert (PAPER.r_p, PAPER.r_c, PAPER.r_d, PAPER.v_max) == (0.25, 0.4, 0.4, 3.0)
    assert PAPER.barrier == "paper"


def test_stale_vehicles_as_obstacles_repel_like_neighbours() -> None:
    t = straight(3.0)
    p = dataclasses.replace(DEFAULTS, k1=0.0)
    xi = np.array([[5.0, 0.0]])
    # close enough that the repulsion takes the whole speed budget: the side-step around
    # a stationary vehicle (served after the neighbours) then adds nothing
    obs = np.array([[5.0 + 2 * p.r_s + 0.15, 0.0]])
    vec = pigeon_commands(xi, np.zeros((1, 2)), t, p, None, obstacles_xi=obs)
    one = pigeon_command(xi[0], np.zeros(2), t, p, neighbours_xi=obs, leaders_xi=np.empty((0, 2)),
                         leaders_v=np.empty((0, 2)))
    np.testing.assert_allclose(vec[0], one, atol=1e-12)
    assert vec[0, 0] < 0


def test_an_agent_holding_station_before_the_go_is_pulled_back_and_kept_apart() -> None:
    """``hold_xy`` (an agent climbing in offboard before the go): no migration, a pull back
    to its station like PX4's position hold, and the neighbours, margins and filter as in
    flight -- a pair pushed inside its hold band by a gust moves apart, it does not wait."""
    import dataclasses

    from columba.planner.swarm.control import HOLD_GAIN, local_commands

    t = Tube.from_samples([[0.0, 0.0], [20.0, 0.0]], [3.0, 3.0])
    none = np.zeros((0, 2))

    def law(xi, stations, params=DEFAULTS, others=None):
        xi = np.asarray(xi, dtype=float)
        src = xi if others is None else others
        return local_commands(xi, np.zeros_like(xi), t, params, agent_ids=np.arange(len(xi)), sources_xi=src,
                              sources_id=np.arange(len(src)), leader_owner=np.zeros(0, dtype=np.intp),
                              leaders_xi=none, leaders_v=none, hold_xy=stations)

    # alone: on its station it stays (a flying agent would migrate at k1 v_max); off it, back
    on = law([[2.0, 0.0]], [[2.0, 0.0]])[0]
    flying = law([[2.0, 0.0]], [[np.nan, np.nan]])[0]
    assert np.linalg.norm(on) < 1e-9 and flying[0] > 0.5 * DEFAULTS.k1 * DEFAULTS.v_max
    off = law([[2.3, -0.2]], [[2.0, 0.0]])[0]
    np.testing.assert_allclose(off, HOLD_GAIN * np.array([-0.3, 0.2]), atol=1e-9)
    # a pair 0.55 m apart under the margins of 0.5 m/s gusts (hard limit 2 r_p + 2 m): apart
    gusty = dataclasses.replace(DEFAULTS, position_margin_m=0.03, disturbance_m_s=1.25)
    xi = np.array([[2.0, 0.0], [2.55, 0.0]])
    cmd = law(xi, xi.copy(), gusty)
    assert cmd[1, 0] - cmd[0, 0] > 0.5, cmd  # the gap opens at over 0.5 m/s
    # the same pair, one holding and one flying towards it: the flying one may not close in
    cmd = law(xi, np.array([[np.nan, np.nan], xi[1]]), gusty)
    assert cmd[0, 0] <= 0.0, cmd
