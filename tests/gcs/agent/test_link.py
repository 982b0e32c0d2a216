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


def test_a_backlog_delivered_late_reads_as_its_delay() -> None:
    """The link's position samples (a 20 Hz stream) arrive on time, then stop for
    300 ms (a starved process) and the six sent meanwhile arrive at once: each is
    handed to the agent with about the delay it really had (300, 250 ... 50 ms), not
    as fresh; on time again, the estimate is about zero, also after a 3 s pause whose
    samples arrive in one burst."""
    from columba.gcs.agent.link import VehicleLink
    from columba.gcs.clock import ManualClock
    from columba.planner.mission.frames import DEFAULT_ANCHOR

    clock = ManualClock()
    link = VehicleLink(1, clock=clock)
    link.set_anchor(DEFAULT_ANCHOR)
    link.set_origin(DEFAULT_ANCHOR)
    samples: list[Telemetry] = []
    link.on_telemetry(samples.append)
    rng = np.random.default_rng(1)
    t0 = clock.monotonic()
    for k in range(100):  # on time, with up to 3 ms of jitter
        clock.advance(t0 + 0.05 * k + rng.uniform(0.0, 0.003) - clock.monotonic())
        link._on_position_velocity(1.0, 2.0, -3.0, 0.5, 0.0, 0.0)
    assert max(s.queued_s for s in samples[5:]) < 0.01  # (the jitter itself: up to 3 ms late)
    assert samples[-1].p_xy == (2.0, 1.0) and samples[-1].altitude_m == 3.0
    late = t0 + 0.05 * 99 + 0.3  # the samples sent at +50 ... +300 ms arrive here
    got = []
    for j in range(6):
        clock.advance(late + 0.0005 * j - clock.monotonic())
        link._on_position_velocity(1.0, 2.0, -3.0, 0.5, 0.0, 0.0)
        got.append(samples[-1].queued_s)
    true = [0.25 - 0.05 * j for j in range(6)]  # how long each waited
    np.testing.assert_allclose(got, true, atol=0.03)
    assert link.max_queued_s == max(got)
    for k in range(1, 60):  # on time again
        clock.advance(late + 0.0025 + 0.05 * k - clock.monotonic())
        link._on_position_velocity(1.0, 2.0, -3.0, 0.5, 0.0, 0.0)
    assert samples[-1].queued_s < 0.03
    # the process stopped for 3 s (SIGSTOP): the 60 samples sent meanwhile arrive at
    # once, the last of them current; the burst says nothing of the stream's period,
    # so the samples on time after it are not taken as late
    t1 = clock.monotonic() + 3.0
    for j in range(60):
        clock.advance(t1 + 0.0002 * j - clock.monotonic())
        link._on_position_velocity(1.0, 2.0, -3.0, 0.5, 0.0, 0.0)
    assert samples[-1].queued_s < 0.01
    for k in range(1, 40):
        clock.advance(t1 + 0.012 + 0.05 * k - clock.monotonic())
        link._on_position_velocity(1.0, 2.0, -3.0, 0.5, 0.0, 0.0)
        assert samples[-1].queued_s < 0.03
