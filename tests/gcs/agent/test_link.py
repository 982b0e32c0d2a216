"""The MAVSDK edge speaks NED; the agent, the plane: the link converts with the frames module."""

from __future__ import annotations

import numpy as np

from columba.gcs.agent.link import Telemetry
from columba.planner.mission.frames import (
    ned_scalars_to_plane,
    ned_to_plane,
    plane_scalars_to_ned,
    plane_to_ned,
    plane_velocity_to_ned,
)


def test_a_ned_sample_reaches_the_agent_in_the_plane() -> None:
    """x = east, y = north, altitude and climb up (-down), as ned_to_plane says."""
    pos, vel = (4.0, -2.5, -3.0), (0.5, 1.5, 0.25)  # north, east, down
    s = Telemetry.from_ned(pos, vel, received_mono=12.5)
    np.testing.assert_array_equal(s.p_xy, ned_to_plane(pos))
    np.testing.assert_array_equal(s.v_xy, ned_to_plane(vel))
    assert (s.altitude_m, s.climb_m_s, s.received_mono) == (3.0, -0.25, 12.5)
    assert s.p_xy == (-2.5, 4.0)


def test_the_scalar_forms_are_the_array_forms() -> None:
    """The link's per-sample scalars map exactly as the frames module's array forms."""
    rng = np.random.default_rng(0)
    for x, y, up in rng.normal(size=(20, 3)):
        n, e, d = plane_scalars_to_ned(x, y, up)
        np.testing.assert_array_equal([n, e, d], plane_to_ned([x, y], up))
        np.testing.assert_array_equal([n, e, d], plane_velocity_to_ned([x, y], -up))
        assert ned_scalars_to_plane(n, e, d) == (x, y, up)
