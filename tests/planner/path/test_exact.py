"""The exact reference: shortest path at a clearance among discs and polygons."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from columba.planner.mission.geometry import Obstacles, in_bounds, path_length
from columba.planner.mission.loading import load_mission
from columba.planner.path.exact import NoRouteError, shortest_path

BOUNDS = (0.0, 10.0, 0.0, 10.0)


def table2() -> tuple[Obstacles, tuple[float, float], tuple[float, float]]:
    m = load_mission(Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml", check_geometry=False)
    return Obstacles.from_environment(m.environment), m.route.start, m.route.goal


@pytest.mark.parametrize(
    ("clearance", "expected"),
    [(1e-9, 7.1876), (0.25, 7.3243), (0.4, 7.4248)],
)
def test_table2_shortest_lengths_match_method_md(clearance: float, expected: float) -> None:
    obs, s, g = table2()
    path = shortest_path(obs, s, g, clearance, BOUNDS)
    assert path.length_m == pytest.approx(expected, abs=1e-4)
    # The polyline (arcs circumscribed) keeps the clearance and is only a hair longer.
    assert obs.path_clearance(path.points) >= clearance - 1e-7
    assert path.length_m <= path.polyline_length_m <= path.length_m * 1.0002


def test_single_disc_matches_the_closed_form() -> None:
    d, r, c = 4.0, 1.0, 0.5
    rr = r + c
    obs = Obstacles.discs([[0.0, 0.0]], [r])
    path = shortest_path(obs, (-d, 0.0), (d, 0.0), c)
    expected = 2 * math.sqrt(d * d - rr * rr) + rr * (math.pi - 2 * math.acos(rr / d))
    assert path.length_m == pytest.approx(expected, rel=1e-9)


def test_square_polygon_matches_the_closed_form() -> None:
    # Around a 2 m square at clearance c: tangent to the rounded corner, arc, offset edge.
    c = 0.5
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    obs = Obstacles(np.empty((0, 2)), np.empty(0), (square,))
    path = shortest_path(obs, (-3.0, 0.0), (3.0, 0.0), c)
    sa = math.hypot(2.0, 1.0)
    tangent = math.sqrt(sa * sa - c * c)
    phi = math.atan2(-1.0, -2.0) % (2 * math.pi)  # direction corner -> start
    touch = phi - math.acos(c / sa)  # upper tangent point angle on the corner circle
    arc = c * (touch - math.pi / 2)
    assert path.length_m == pytest.approx(2 * (tangent + arc) + 2.0, rel=1e-9)
    assert obs.path_clearance(path.points) >= c - 1e-7


def test_straight_line_when_nothing_is_in_the_way() -> None:
    obs = Obstacles.discs([[5.0, 8.0]], [1.0])
    path = shortest_path(obs, (1.0, 3.0), (8.0, 3.0), 0.4, BOUNDS)
    assert path.length_m == pytest.approx(7.0)
    assert path.points.shape == (2, 2)


def test_no_route_through_a_wall_of_discs() -> None:
    # Overlapping discs from the bottom to the top of the bounds: no way past.
    centres = [[5.0, y] for y in np.arange(0.0, 10.5, 1.0)]
    obs = Obstacles.discs(centres, [0.8] * len(centres))
    with pytest.raises(NoRouteError):
        shortest_path(obs, (1.0, 5.0), (9.0, 5.0), 0.1, BOUNDS)


def test_gap_narrower_than_twice_the_clearance_is_closed() -> None:
    obs = Obstacles.discs([[5.0, 3.0], [5.0, 5.0]], [0.8, 0.8])  # 0.4 m gap
    path_small = shortest_path(obs, (1.0, 4.0), (9.0, 4.0), 0.15, (0.0, 10.0, 2.6, 5.4))
    assert path_small.length_m == pytest.approx(8.0)  # straight through the gap
    with pytest.raises(NoRouteError):
        shortest_path(obs, (1.0, 4.0), (9.0, 4.0), 0.25, (0.0, 10.0, 2.6, 5.4))


def test_start_without_clearance_is_rejected() -> None:
    obs = Obstacles.discs([[2.0, 3.0]], [0.8])
    with pytest.raises(NoRouteError, match="start"):
        shortest_path(obs, (1.0, 3.0), (8.0, 3.0), 0.4, BOUNDS)


@st.composite
def disc_fields(draw: st.DrawFn) -> Obstacles:
    n = draw(st.integers(1, 6))
    centres = draw(st.lists(st.tuples(st.floats(2.0, 8.0), st.floats(1.0, 9.0)), min_size=n, max_size=n))
    radii = draw(st.lists(st.floats(0.2, 1.3), min_size=n, max_size=n))
    return Obstacles.discs(np.array(centres), np.array(radii))


@settings(max_examples=40, deadline=None)
@given(disc_fields(), st.floats(0.05, 0.5), st.floats(2.0, 8.0), st.floats(2.0, 8.0))
def test_exact_path_keeps_clearance_and_beats_sampled_detours(
    obs: Obstacles, clearance: float, y_start: float, y_goal: float
) -> None:
    start, goal = (0.5, y_start), (9.5, y_goal)
    assume(obs.distance([start, goal]).min() > clearance)
    try:
        path = shortest_path(obs, start, goal, clearance, BOUNDS)
    except NoRouteError:
        return
    assert obs.path_clearance(path.points) >= clearance - 1e-7
    assert in_bounds(path.points, BOUNDS).all()
    assert np.allclose(path.points[0], start) and np.allclose(path.points[-1], goal)
    assert path.length_m >= math.dist(start, goal) - 1e-9
    # Any feasible polyline through random detour points is at least as long.
    rng = np.random.default_rng(0)
    for _ in range(200):
        mid = rng.uniform(0.0, 10.0, size=(2, 2))
        poly = np.vstack([start, mid, goal])
        if obs.path_clearance(poly) >= clearance:
            assert path.length_m <= path_length(poly) + 1e-9
