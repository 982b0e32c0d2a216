"""The vehicle model: exact first-order velocity tracking and its limits."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.planner.mission.frames import ned_to_plane, plane_to_ned, plane_velocity_to_ned
from columba.planner.swarm.dynamics import filtered_position, limit_norm, step


def test_velocity_reaches_command_with_time_constant_one_over_l() -> None:
    l = 2.0
    p, v = np.zeros((1, 2)), np.zeros((1, 2))
    cmd = np.array([[1.0, 0.0]])
    for _ in range(50):  # 0.5 s = one time constant
        p, v = step(p, v, cmd, l, 3.0, 0.01)
    assert abs(v[0, 0] - (1 - np.exp(-1.0))) < 1e-9


@settings(max_examples=50, deadline=None)
@given(st.floats(0.5, 8.0), st.floats(0.005, 0.5), st.floats(-5, 5), st.floats(-5, 5))
def test_filtered_position_moves_at_the_command(l: float, dt: float, cx: float, cy: float) -> None:
    """xi' = v_c (paper eq. 3): exactly, for a command held over the step."""
    rng = np.random.default_rng(0)
    p, v = rng.normal(size=(3, 2)), rng.normal(size=(3, 2))
    cmd = np.array([[cx, cy]] * 3)
    vc = limit_norm(cmd, 10.0)
    p2, v2 = step(p, v, cmd, l, 10.0, dt)
    xi1, xi2 = filtered_position(p, v, l), filtered_position(p2, v2, l)
    np.testing.assert_allclose(xi2 - xi1, vc * dt, atol=1e-9)


def test_speed_and_acceleration_limits() -> None:
    p, v = np.zeros((2, 2)), np.zeros((2, 2))
    cmd = np.array([[30.0, 40.0], [0.0, 1.0]])
    for _ in range(500):
        p2, v2 = step(p, v, cmd, 5.0, np.array([3.0, 3.0]), 0.01, a_max=2.0)
        assert np.all(np.linalg.norm(v2 - v, axis=1) <= 2.0 * 0.01 + 1e-12)
        p, v = p2, v2
    np.testing.assert_allclose(np.linalg.norm(v[0]), 3.0, atol=1e-6)
    np.testing.assert_allclose(v[1], [0.0, 1.0], atol=1e-6)


def test_plane_ned_round_trip() -> None:
    xy = np.array([[1.0, 2.0], [-3.0, 0.5]])
    ned = plane_to_ned(xy, 5.0)
    np.testing.assert_allclose(ned, [[2.0, 1.0, -5.0], [0.5, -3.0, -5.0]])
    np.testing.assert_allclose(ned_to_plane(ned), xy)
    np.testing.assert_allclose(plane_velocity_to_ned([[1.0, 0.0]]), [[0.0, 1.0, 0.0]])
