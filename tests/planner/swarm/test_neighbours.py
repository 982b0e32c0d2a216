"""The conservative neighbour rules on a fake timeline (times are plain numbers [s]).

A fresh state is carried forward by its age on the command it was sent with; a stale
state, or one whose agent is gone, makes the vehicle a silent obstacle along the path
the vehicle model says it sweeps (coasting on its last command, then braking to a rest
point that stays put); a vehicle never heard stands at its plan start.  A late loop
gets parameters at least as cautious as the plan's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from columba.planner.swarm.control import DEFAULTS
from columba.planner.swarm.neighbours import HeardTable, coast_points, degraded, heard_view

T0 = 5000.0  # when the states below were sent
STALE_S = 0.5
COAST_S = 1.0
GAIN_L = 4.0


def _table(**rows: dict) -> HeardTable:
    t = HeardTable()
    for sysid, row in rows.items():
        i = int(sysid.lstrip("v"))
        t.record(i, row.get("stamp", T0), xi=row["xi"], v=row["v"], p=row["p"], v_cmd=row["v_cmd"],
                 offboard=row.get("offboard", True))
        t.set_alive(i, row.get("alive", True))
    return t


def _view(table: HeardTable, ids, starts, now: float):
    return heard_view(table, np.asarray(ids, dtype=np.intp), np.asarray(starts, dtype=float).reshape(-1, 2), now,
                      stale_after_s=STALE_S, coast_s=COAST_S, gain_l=GAIN_L)


ROW = {"xi": (2.0, 1.0), "v": (0.5, 0.0), "p": (1.875, 1.0), "v_cmd": (1.0, -0.5)}


def _model(p, v, v_c, t, l=GAIN_L):
    """Closed form of v' = -l (v - v_c) from (p, v) after t [s]."""
    p, v, v_c = (np.asarray(a, dtype=float) for a in (p, v, v_c))
    e = math.exp(-l * t)
    return p + v_c * t + (v - v_c) * (1 - e) / l, v_c + (v - v_c) * e


def _coasting(p, v, v_c, t):
    """Where a silent vehicle is t [s] after its last state: on v_c up to COAST_S, then braking."""
    if t <= COAST_S:
        return _model(p, v, v_c, t)[0]
    p_b, v_b = _model(p, v, v_c, COAST_S)
    return _model(p_b, v_b, (0.0, 0.0), t - COAST_S)[0]


@pytest.mark.parametrize("age", [0.0, 0.1, 0.3, STALE_S])
def test_a_fresh_state_is_carried_forward_by_its_age_on_its_sent_command(age: float) -> None:
    t = _table(v3=ROW)
    view = _view(t, [3], [(9.0, 9.0)], T0 + age)
    want = np.add(ROW["xi"], np.multiply(ROW["v_cmd"], age))
    np.testing.assert_allclose(view.xi_now[0], want, atol=1e-12)
    np.testing.assert_allclose(view.points, [want], atol=1e-12)  # one point, where it is now
    assert view.point_ids.tolist() == [3]
    assert view.lost == frozenset()
    assert view.max_fresh_age_s == pytest.approx(age)


def test_outside_offboard_a_fresh_state_is_carried_forward_on_its_velocity() -> None:
    """Not flying its agent's commands, the vehicle's own velocity stands in."""
    t = _table(v3={**ROW, "offboard": False})
    view = _view(t, [3], [(9.0, 9.0)], T0 + 0.2)
    np.testing.assert_allclose(view.points[0], np.add(ROW["xi"], np.multiply(ROW["v"], 0.2)), atol=1e-12)


@pytest.mark.parametrize("how", ["stale", "gone"])
def test_a_silent_vehicle_is_an_obstacle_at_its_coast_points(how: str) -> None:
    """Stale (older than stale_after_s) or gone (no liveliness token): lost, and passed
    as three points -- where the model puts it now and the path it sweeps next."""
    age = 0.7 if how == "stale" else 0.1
    fresh = {**ROW, "xi": (8.0, 0.0), "p": (8.0, 0.0), "stamp": T0 + age - 0.05}
    t = _table(v3={**ROW, "alive": how == "stale"}, v4=fresh)
    view = _view(t, [3, 4], [(9.0, 9.0), (9.0, 9.0)], T0 + age)
    assert view.lost == {3}
    assert view.point_ids.tolist() == [3, 4, 3, 3]
    now_pt, soon, far = coast_points(np.array([ROW["p"]]), np.array([ROW["v"]]), np.array([ROW["v_cmd"]]),
                                     np.array([age]), GAIN_L, COAST_S)
    np.testing.assert_allclose(view.points[[0, 2, 3]], [now_pt[0], soon[0], far[0]], atol=1e-12)
    # ... which is the vehicle model flying its last command (and braking after coast_s)
    for q, dt in ((now_pt, 0.0), (soon, 0.25), (far, 0.5)):
        np.testing.assert_allclose(q[0], _coasting(ROW["p"], ROW["v"], ROW["v_cmd"], age + dt), atol=1e-12)
    assert view.max_fresh_age_s == pytest.approx(0.05)  # the fresh one's age alone


def test_a_never_heard_vehicle_stands_at_its_plan_start() -> None:
    t = _table(v3=ROW)
    view = _view(t, [3, 7], [(9.0, 9.0), (4.0, -1.0)], T0 + 0.1)
    assert view.lost == {7}
    assert view.point_ids.tolist() == [3, 7]  # a single point: it is not moving
    np.testing.assert_allclose(view.points[1], [4.0, -1.0])


def test_coasting_then_braking_to_a_rest_point_that_stays_put() -> None:
    """Up to coast_s on v_cmd, then commanded to zero: at rest ``v(coast_s) / l`` past
    the braking point, where every later query puts it."""
    p, v, v_c = np.array([[0.0, 0.0]]), np.array([[2.0, 0.0]]), np.array([[1.0, 1.0]])
    p_b, v_b = _model(p[0], v[0], v_c[0], COAST_S)
    rest = p_b + v_b / GAIN_L
    for age in (0.0, 0.4, 0.9):
        now_pt, _, _ = coast_points(p, v, v_c, np.array([age]), GAIN_L, COAST_S)
        np.testing.assert_allclose(now_pt[0], _model(p[0], v[0], v_c[0], age)[0], atol=1e-12)
    # braking: the model from the braking point with a zero command
    now_pt, soon, _ = coast_points(p, v, v_c, np.array([1.2]), GAIN_L, COAST_S)
    np.testing.assert_allclose(now_pt[0], _model(p_b, v_b, (0.0, 0.0), 0.2)[0], atol=1e-12)
    np.testing.assert_allclose(soon[0], _model(p_b, v_b, (0.0, 0.0), 0.45)[0], atol=1e-12)
    fars = [coast_points(p, v, v_c, np.array([age]), GAIN_L, COAST_S)[2][0] for age in (1.01, 2.0, 30.0)]
    for far in fars:
        np.testing.assert_allclose(far, rest, atol=1e-12)
    late = coast_points(p, v, v_c, np.array([30.0]), GAIN_L, COAST_S)
    for q in late:  # long at rest: every point is the rest point
        np.testing.assert_allclose(q[0], rest, atol=1e-9)


def test_the_table_keeps_the_newest_state_of_each_vehicle() -> None:
    t = _table(v3=ROW)
    t.record(3, T0 - 0.1, xi=(0.0, 0.0), v=(0.0, 0.0), p=(0.0, 0.0), v_cmd=(0.0, 0.0))  # reordered: older
    np.testing.assert_allclose(t.xi[3], ROW["xi"])
    assert t.stamp[3] == T0
    t.record(0, T0, xi=(1.0, 1.0), v=(0.0, 0.0), p=(0.0, 0.0), v_cmd=(0.0, 0.0))  # out of range: ignored
    t.record(256, T0, xi=(1.0, 1.0), v=(0.0, 0.0), p=(0.0, 0.0), v_cmd=(0.0, 0.0))
    assert not np.isfinite(t.stamp[0]) and t.fresh(np.array([3, 4]), T0 + 0.5, STALE_S).tolist() == [True, False]


def test_an_on_time_loop_keeps_the_planned_parameters() -> None:
    for hold, age in [(0.0, 0.0), (0.03, 0.01), (DEFAULTS.dt, DEFAULTS.latency_margin_s)]:
        assert degraded(DEFAULTS, hold, age) is DEFAULTS


def test_a_late_loop_gets_rounded_up_parameters_and_a_speed_limit_scaled_by_dt_over_hold() -> None:
    late = degraded(DEFAULTS, 0.083, 0.21)
    assert late.dt == pytest.approx(0.085) and late.latency_margin_s == pytest.approx(0.21)
    assert late.v_max == pytest.approx(DEFAULTS.v_max * DEFAULTS.dt / 0.085)
    assert degraded(DEFAULTS, 0.083, 0.21) is late  # one parameter set per level of lateness
    only_old = degraded(DEFAULTS, 0.04, 0.051)  # late states alone: no slower, more margin
    assert only_old.dt == DEFAULTS.dt and only_old.v_max == DEFAULTS.v_max
    assert only_old.latency_margin_s == pytest.approx(0.055)


@pytest.mark.parametrize("seed", range(3))
def test_a_late_loop_is_never_less_cautious_than_planned(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for hold, age in rng.uniform(0.0, 0.4, (200, 2)):
        q = degraded(DEFAULTS, float(hold), float(age))
        # the measured value or the planned one, whichever is larger, rounded up by < 5 ms
        need_dt, need_lat = max(DEFAULTS.dt, hold), max(DEFAULTS.latency_margin_s, age)
        assert need_dt - 1e-12 <= q.dt < need_dt + 0.005 + 1e-9
        assert need_lat - 1e-12 <= q.latency_margin_s < need_lat + 0.005 + 1e-9
        assert q.v_max <= DEFAULTS.v_max
        # no further per step than one planned period at full speed
        assert q.v_max * q.dt <= DEFAULTS.v_max * DEFAULTS.dt + 1e-12
        assert {f: getattr(q, f) for f in ("k1", "k3", "r_s", "gain_l", "filter_gamma")} == \
            {f: getattr(DEFAULTS, f) for f in ("k1", "k3", "r_s", "gain_l", "filter_gamma")}


# ---------------------------------------------------------------- landed, standing, the ground station's word
def _row(xi, v=(0.0, 0.0), **kw):
    return {"xi": xi, "v": v, "p": xi, "v_cmd": v, **kw}


def test_a_vehicle_whose_agent_says_it_landed_is_no_obstacle_and_no_leader() -> None:
    t = _table(v1=_row((1.0, 0.0)), v2=_row((3.0, 0.0), offboard=False))
    t.landed[2] = True
    view = _view(t, [1, 2], [(0, 0), (0, 0)], T0 + 0.05)
    assert 2 not in view.point_ids.tolist() and 1 in view.point_ids.tolist()
    assert 2 in view.lost  # followers re-attach: nobody follows a vehicle on the ground
    assert len(view.stationary) == 0


def test_a_silent_vehicle_the_ground_station_sees_landed_is_dropped_and_one_it_sees_in_the_air_is_kept_there() -> None:
    t = _table(v1=_row((1.0, 0.0)), v2=_row((3.0, 0.0)), v3=_row((6.0, 0.0)))
    now = T0 + 10.0  # 2 and 3 silent for 10 s (1 too, but that does not matter here)
    t.observe(2, now - 0.2, p=(3.1, 0.0), landed=True)
    t.observe(3, now - 0.2, p=(6.4, 0.2), landed=False)
    view = _view(t, [1, 2, 3], [(0, 0)] * 3, now)
    ids = view.point_ids.tolist()
    assert 2 not in ids
    pts3 = view.points[view.point_ids == 3]
    assert np.allclose(pts3, (6.4, 0.2))  # the measured position replaces the model's guess
    assert np.any(np.all(np.isclose(view.stationary, (6.4, 0.2)), axis=1))  # standing still: stepped around
    t.observe(3, now - 0.1, p=(6.4, 0.2), v=(1.0, 0.0), landed=False)  # moving: a path, not stationary
    view = _view(t, [1, 2, 3], [(0, 0)] * 3, now)
    assert np.allclose(view.points[view.point_ids == 3], [(6.5, 0.2), (6.75, 0.2), (7.0, 0.2)])
    assert not np.any(np.linalg.norm(view.stationary - (6.5, 0.2), axis=1) < 1.0)
    # a stale word from the station is not used: the conservative rest point stays
    t2 = _table(v2=_row((3.0, 0.0)))
    t2.observe(2, now - 5.0, p=(3.1, 0.0), landed=True)
    assert 2 in _view(t2, [2], [(0, 0)], now).point_ids.tolist()


def test_the_ground_station_never_overrides_a_live_agent() -> None:
    t = _table(v2=_row((3.0, 0.0)))
    t.observe(2, T0, p=(9.0, 9.0), landed=True)
    view = _view(t, [2], [(0, 0)], T0 + 0.05)
    assert view.point_ids.tolist() == [2] and np.allclose(view.points[0], (3.0, 0.0))
    assert 2 not in view.lost


def test_a_fresh_vehicle_holding_out_of_offboard_stands_still_for_the_law() -> None:
    t = _table(v1=_row((1.0, 0.0), v=(2.0, 0.0)), v2=_row((3.0, 0.0), offboard=False),
               v3=_row((5.0, 0.0), v=(1.0, 0.0), offboard=False))
    view = _view(t, [1, 2, 3], [(0, 0)] * 3, T0 + 0.05)
    assert np.allclose(view.stationary, [(3.0, 0.0)])  # 1 flies (offboard), 3 still moves


def test_a_vehicle_holding_by_its_own_word_is_an_obstacle_but_no_leader() -> None:
    t = HeardTable()
    t.record(2, T0, xi=(3.0, 0.0), v=(0.0, 0.0), p=(3.0, 0.0), v_cmd=(0.0, 0.0), offboard=False, holding=True)
    t.set_alive(2, True)
    view = _view(t, [2], [(0, 0)], T0 + 0.05)
    assert 2 in view.lost and view.point_ids.tolist() == [2]
    assert np.allclose(view.stationary, [(3.0, 0.0)])
