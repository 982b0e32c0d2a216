"""Start formations: inside the tube, at least the configured spacing apart, seeded."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist

from columba.planner.mission.schema import FormationSpec, SineTube
from columba.planner.swarm.formation import start_positions
from columba.planner.tube import Tube


@settings(max_examples=40, deadline=None)
@given(
    st.integers(1, 60),
    st.floats(0.5, 1.5),
    st.floats(0.0, 0.3),
    st.integers(0, 2**31),
    st.floats(0.0, 3.0),
    st.floats(1.0, 3.0),
)
def test_start_positions_are_spaced_and_inside(n: int, spacing: float, jitter: float, seed: int,
                                               amplitude: float, radius: float) -> None:
    tube = Tube.from_sine(SineTube(length_m=60.0, amplitude_m=amplitude, wavelength_m=20.0,
                                   radius_mean_m=radius, radius_amplitude_m=0.3 * radius))
    spec = FormationSpec(spacing_m=spacing, jitter_m=jitter, seed=seed)
    try:
        p = start_positions(tube, n, spec)
    except ValueError as err:
        assert "do not fit" in str(err)
        return
    assert p.shape == (n, 2)
    if n > 1:
        assert pdist(p).min() >= spacing - 1e-9
    proj = tube.project(p)
    assert np.all(proj.boundary_distance >= 0.5 * spacing - 1e-9)
    assert not np.any(proj.past_finish)


def test_leader_in_front_near_the_centre_line_and_seeded_jitter() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [30.0, 0.0]], [2.0, 2.0])
    for spacing in (0.6, 0.8, 1.0):
        p = start_positions(tube, 10, FormationSpec(spacing_m=spacing))
        assert abs(p[0, 1]) <= spacing / 2 + 1e-9 and p[0, 0] == pytest.approx(p[:, 0].max())
    a = start_positions(tube, 10, FormationSpec(spacing_m=0.8, jitter_m=0.1, seed=1, wall_margin_m=0.4))
    b = start_positions(tube, 10, FormationSpec(spacing_m=0.8, jitter_m=0.1, seed=1, wall_margin_m=0.4))
    c = start_positions(tube, 10, FormationSpec(spacing_m=0.8, jitter_m=0.1, seed=2, wall_margin_m=0.4))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.all(np.linalg.norm(a - start_positions(tube, 10, FormationSpec(spacing_m=1.0, wall_margin_m=0.4)), axis=1) <= 0.1 + 1e-9)


def test_a_swarm_that_does_not_fit_is_a_clear_error() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [3.0, 0.0]], [0.5, 0.5])
    with pytest.raises(ValueError, match="do not fit"):
        start_positions(tube, 20, FormationSpec(spacing_m=0.8))
