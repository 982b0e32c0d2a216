"""The tube query API: projection, boundary distance and the finishing line."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.planner.mission.schema import SineTube
from columba.planner.tube import Tube


def straight(length: float = 10.0, radius: float = 1.0) -> Tube:
    return Tube.from_samples([[0.0, 0.0], [length, 0.0]], [radius, radius])


def test_straight_tube_projection_is_exact() -> None:
    tube = straight()
    pr = tube.project(np.array([[2.0, 0.5], [7.25, -0.75], [3.0, 2.0]]))
    np.testing.assert_allclose(pr.s, [2.0, 7.25, 3.0], atol=1e-9)
    np.testing.assert_allclose(pr.lateral, [0.5, -0.75, 2.0], atol=1e-9)
    np.testing.assert_allclose(pr.boundary_distance, [0.5, 0.25, -1.0], atol=1e-9)
    np.testing.assert_allclose(pr.tangent, [[1, 0]] * 3, atol=1e-9)
    assert pr.inside.tolist() == [True, True, False]


def test_finishing_line_and_start_terminal() -> None:
    tube = straight()
    pr = tube.project(np.array([[9.99, 0.0], [10.0, 0.3], [10.5, -0.2], [-0.5, 0.0]]))
    assert pr.past_finish.tolist() == [False, True, True, False]
    np.testing.assert_allclose(pr.along, [9.99, 10.0, 10.5, -0.5], atol=1e-9)


def test_radius_interpolates_linearly() -> None:
    tube = Tube.from_samples([[0.0, 0.0], [4.0, 0.0]], [1.0, 2.0])
    np.testing.assert_allclose(tube.radius_at([0.0, 2.0, 4.0]), [1.0, 1.5, 2.0], atol=1e-9)


@pytest.mark.parametrize(
    "bad",
    [
        ([[0, 0]], [1.0]),
        ([[0, 0], [1, 0]], [1.0]),
        ([[0, 0], [1, np.nan]], [1.0, 1.0]),
        ([[0, 0], [1, 0]], [1.0, -1.0]),
        ([[0, 0], [0, 0]], [1.0, 1.0]),
    ],
)
def test_invalid_tubes_are_refused(bad: tuple[list, list]) -> None:
    with pytest.raises(ValueError):
        Tube.from_samples(*bad)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(0.0, 3.0),
    st.floats(8.0, 30.0),
    st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(-1.0, 1.0)), min_size=1, max_size=40),
)
def test_projection_matches_brute_force_on_sine_tubes(
    amplitude: float, wavelength: float, samples: list[tuple[float, float]]
) -> None:
    """Nearest centre-line point agrees with a brute-force search over a dense curve."""
    tube = Tube.from_sine(SineTube(length_m=20.0, amplitude_m=amplitude, wavelength_m=wavelength))
    pts = np.array([[20.0 * u, amplitude * np.sin(2 * np.pi * 20 * u / wavelength) + 1.5 * w]
                    for u, w in samples])
    pr = tube.project(pts)
    dense = tube.point_at(np.linspace(0, tube.length, 40_001))
    brute = np.min(np.linalg.norm(pts[:, None, :] - dense[None, :, :], axis=2), axis=1)
    np.testing.assert_allclose(pr.offset, brute, atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(pr.tangent, axis=1), 1.0, atol=1e-9)
    # the foot is on the curve and the offset is perpendicular to the tangent
    rel = pts - pr.foot
    interior = (pr.s > 1e-6) & (pr.s < tube.length - 1e-6)
    cos = np.abs(np.einsum("ij,ij->i", rel, pr.tangent))
    assert np.all(cos[interior] <= 0.05 * np.maximum(pr.offset[interior], 1e-3) + 1e-3)


def test_dict_round_trip_preserves_queries() -> None:
    tube = Tube.from_sine(SineTube())
    again = Tube.from_dict(tube.to_dict())
    pts = np.random.default_rng(1).uniform([0, -3], [30, 3], size=(200, 2))
    a, b = tube.project(pts), again.project(pts)
    np.testing.assert_allclose(a.boundary_distance, b.boundary_distance, atol=1e-5)
    np.testing.assert_allclose(a.s, b.s, atol=1e-3)


def test_boundaries_are_radius_away_from_the_centre_line() -> None:
    tube = Tube.from_sine(SineTube())
    left, right = tube.boundaries()
    pr_l, pr_r = tube.project(left[5:-5]), tube.project(right[5:-5])
    np.testing.assert_allclose(np.abs(pr_l.boundary_distance), 0, atol=0.01)
    assert np.all(pr_l.lateral > 0) and np.all(pr_r.lateral < 0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(1.0, 4.0), st.floats(0.3, 1.0))
def test_projection_finds_the_nearest_sample_of_a_winding_tube(seed: int, bend_m: float, radius: float) -> None:
    """The grid-seeded descent lands on the same nearest sample as an exhaustive search,
    for points in and around a tube that doubles back on itself (a U-turn whose legs are
    ``2 * bend_m`` apart), and for points far off the grid."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    a = np.linspace(-np.pi / 2, np.pi / 2, 60)
    centre = np.vstack([
        np.column_stack([np.linspace(0.0, 10.0, 50), np.full(50, -bend_m)]),
        np.column_stack([10.0 + bend_m * np.cos(a), bend_m * np.sin(a)])[1:],
        np.column_stack([np.linspace(10.0, 0.0, 50), np.full(50, bend_m)])[1:],
    ])
    r = min(radius, 0.9 * bend_m)
    tube = Tube.from_samples(centre, np.full(len(centre), r))
    s = rng.uniform(0.0, tube.length, 300)
    pts = tube.point_at(s) + rng.uniform(-1.0, 1.0, (300, 1)) * r * tube.tangent_at(s) @ [[0, 1], [-1, 0]]
    pts = np.vstack([pts, rng.uniform(-200.0, 200.0, (20, 2))])  # far away: off the grid
    _, k = cKDTree(tube.centerline).query(pts)
    d_best = np.linalg.norm(pts - tube.centerline[k], axis=1)
    pr = tube.project(pts)
    # the foot is at least as close as the nearest sample, and next to it
    assert np.all(pr.offset <= d_best + 1e-9)
    assert np.all(np.abs(pr.s - tube.s[k]) <= 2 * np.diff(tube.s).max() + 1e-9)
