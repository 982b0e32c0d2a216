"""The optimized-flocking baseline (Vasarhelyi et al. 2018): each term does what the
paper says, and the whole runs through the shared simulator."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.planner.swarm.flocking import FLOCKING_DEFAULTS, FlockingParams, braking_curve, flocking_commands
from columba.planner.tube import Tube


def straight(radius: float = 2.0) -> Tube:
    return Tube.from_samples([[0.0, 0.0], [30.0, 0.0]], [radius, radius])


def quiet(**kw: float) -> FlockingParams:
    """Only the named terms on."""
    off = dict(v_flock=0.0, p_rep=0.0, c_frict=0.0, c_shill=0.0, v_max=100.0)
    off.update(kw)
    return dataclasses.replace(FLOCKING_DEFAULTS, **off)


def test_braking_curve_is_continuous_monotone_and_zero_at_the_stopping_point() -> None:
    a, p = 2.0, 3.0
    r = np.linspace(-1.0, 10.0, 5001)
    d = braking_curve(r, a, p)
    assert np.all(d[r <= 0] == 0.0)
    assert np.all(np.diff(d) >= -1e-12)
    assert np.max(np.abs(np.diff(d))) < 0.05  # no jump at the linear/sqrt switch
    # far away it is the constant-deceleration stopping speed
    assert braking_curve(50.0, a, p) == pytest.approx(np.sqrt(2 * a * 50.0 - a * a / p / p))


def test_repulsion_pushes_close_pairs_apart_only_within_r0() -> None:
    t = straight()
    params = quiet(p_rep=2.0)
    p = np.array([[5.0, 0.0], [5.5, 0.0]])
    cmd = flocking_commands(p, np.zeros((2, 2)), t, params)
    assert cmd[0, 0] < 0 < cmd[1, 0]
    assert cmd[1, 0] == pytest.approx(params.p_rep * (params.r0_rep - 0.5))
    far = np.array([[5.0, 0.0], [5.0 + params.r0_rep + 0.01, 0.0]])
    np.testing.assert_allclose(flocking_commands(far, np.zeros((2, 2)), t, params), 0.0, atol=1e-12)


def test_friction_aligns_velocities_beyond_the_allowed_difference() -> None:
    t = straight()
    params = quiet(c_frict=0.5)
    p = np.array([[5.0, 0.0], [5.0, 1.0]])
    v = np.array([[2.0, 0.0], [0.0, 0.0]])
    cmd = flocking_commands(p, v, t, params)
    assert cmd[0, 0] < 0 < cmd[1, 0]  # each pulled towards the other's velocity
    np.testing.assert_allclose(cmd[0], -cmd[1], atol=1e-12)
    slow = np.array([[0.1, 0.0], [0.0, 0.0]])  # within v_frict: no friction
    np.testing.assert_allclose(flocking_commands(p, slow, t, params), 0.0, atol=1e-12)


def test_shill_agents_turn_vehicles_away_from_the_wall() -> None:
    t = straight(1.0)
    params = quiet(c_shill=1.0)
    near = flocking_commands(np.array([[5.0, 0.9]]), np.array([[0.0, 0.5]]), t, params)
    assert near[0, 1] < 0  # pushed back inward
    centre = flocking_commands(np.array([[5.0, 0.0]]), np.zeros((1, 2)), t, params)
    assert abs(centre[0, 1]) < 1e-9


def test_migration_follows_the_tube_and_stops_past_the_line() -> None:
    t = straight()
    params = quiet(v_flock=2.0)
    cmd = flocking_commands(np.array([[5.0, 0.0], [31.0, 0.0]]), np.zeros((2, 2)), t, params)
    np.testing.assert_allclose(cmd, [[2.0, 0.0], [0.0, 0.0]], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_commands_are_within_v_max(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = rng.uniform([0, -1.5], [30, 1.5], size=(15, 2))
    v = rng.normal(scale=3.0, size=(15, 2))
    cmd = flocking_commands(p, v, straight(1.5), FLOCKING_DEFAULTS)
    assert np.all(np.linalg.norm(cmd, axis=1) <= FLOCKING_DEFAULTS.v_max + 1e-9)
