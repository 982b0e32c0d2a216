"""Obstacle geometry: signed distances and the continuous segment clearance; the path cost."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from columba.planner.mission.geometry import Obstacles, in_bounds, path_length, point_segment_distance
from columba.planner.path.cost import BudgetExhausted, PathCost

SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def test_disc_signed_distance() -> None:
    obs = Obstacles.discs([[0.0, 0.0], [5.0, 0.0]], [1.0, 0.5])
    d = obs.distance([[3.0, 0.0], [0.5, 0.0], [5.0, 2.0]])
    np.testing.assert_allclose(d, [1.5, -0.5, 1.5])


def test_polygon_signed_distance_inside_outside_and_at_corner() -> None:
    obs = Obstacles(np.empty((0, 2)), np.empty(0), (SQUARE,))
    d = obs.distance([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0], [2.0, 2.0]])
    np.testing.assert_allclose(d, [-1.0, -0.5, 2.0, math.sqrt(2.0)])


def test_segment_passing_through_a_disc_is_caught_although_both_ends_are_clear() -> None:
    # The check the paper's Table 3 lengths suggest it skipped: both end points are
    # 2 m clear of the disc, the segment between them goes through its centre.
    obs = Obstacles.discs([[5.0, 3.0]], [0.8])
    a, b = np.array([[2.0, 3.0]]), np.array([[8.0, 3.0]])
    assert obs.distance(np.vstack([a, b])).min() > 2.0
    assert obs.segment_clearance(a, b)[0] == pytest.approx(-0.8)


def test_segment_clearance_to_disc_is_point_segment_distance_minus_radius() -> None:
    obs = Obstacles.discs([[0.0, 2.0]], [0.5])
    c = obs.segment_clearance(np.array([[-3.0, 0.0], [1.0, 0.0]]), np.array([[3.0, 0.0], [4.0, 0.0]]))
    np.testing.assert_allclose(c, [1.5, math.hypot(1.0, 2.0) - 0.5])


def test_segment_crossing_a_polygon_is_negative_and_passing_one_is_edge_distance() -> None:
    obs = Obstacles(np.empty((0, 2)), np.empty(0), (SQUARE,))
    crossing = obs.segment_clearance(np.array([[-3.0, 0.0]]), np.array([[3.0, 0.0]]))[0]
    passing = obs.segment_clearance(np.array([[-3.0, 1.5]]), np.array([[3.0, 1.5]]))[0]
    assert crossing < 0.0
    assert passing == pytest.approx(0.5)


def test_population_shapes_are_vectorised() -> None:
    obs = Obstacles.discs([[0.0, 0.0], [3.0, 3.0]], [1.0, 1.0])
    a = np.zeros((7, 5, 2)) + [5.0, -5.0]
    b = np.zeros((7, 5, 2)) + [5.0, 5.0]
    assert obs.segment_clearance(a, b).shape == (7, 5)
    assert obs.segment_clearances_each(a, b).shape == (7, 5, 2)


@st.composite
def fields(draw: st.DrawFn) -> Obstacles:
    n = draw(st.integers(1, 5))
    centres = draw(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=n, max_size=n))
    radii = draw(st.lists(st.floats(0.1, 2.0), min_size=n, max_size=n))
    polys: tuple[np.ndarray, ...] = ()
    if draw(st.booleans()):
        cx, cy = draw(st.tuples(st.floats(-4, 4), st.floats(-4, 4)))
        k = draw(st.integers(3, 7))
        ang = np.sort(np.array(draw(st.lists(st.floats(0, 2 * np.pi), min_size=k, max_size=k, unique=True))))
        rad = draw(st.floats(0.3, 2.0))
        polys = (np.column_stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)]),)
    return Obstacles(np.array(centres), np.array(radii), polys)


@settings(max_examples=60, deadline=None)
@given(
    fields(),
    st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
    st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
)
def test_segment_clearance_is_the_minimum_over_the_whole_segment(obs: Obstacles, a: tuple, b: tuple) -> None:
    a_, b_ = np.array([a]), np.array([b])
    clear = obs.segment_clearance(a_, b_)[0]
    u = np.linspace(0.0, 1.0, 2001)[:, None]
    samples = obs.distance(a_ + u * (b_ - a_))
    step = float(np.linalg.norm(b_ - a_)) / 2000
    if samples.min() >= 0.0 or not obs.polygons:
        # Never above the clearance of any point of the segment (never optimistic) ...
        assert clear <= samples.min() + 1e-9
    if samples.min() > 0.0:
        # ... and, when the segment stays outside, within sampling error of the minimum.
        assert clear >= samples.min() - step
    # The sign is exact: negative iff some part of the segment is inside an obstacle
    # (inside a polygon only the sign is exact; the depth is estimated from samples).
    if samples.min() < -1e-6:
        assert clear < 0.0


def test_point_segment_distance_handles_zero_length_segments() -> None:
    d = point_segment_distance(np.array([3.0, 4.0]), np.array([0.0, 0.0]), np.array([0.0, 0.0]))
    assert float(d) == pytest.approx(5.0)


def test_bounds_and_length_helpers() -> None:
    assert in_bounds([[0.0, 0.0], [10.0, 5.0], [10.1, 5.0]], (0.0, 10.0, 0.0, 10.0)).tolist() == [True, True, False]
    assert path_length([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]]) == pytest.approx(6.0)


def _cost(budget: int | None = None) -> PathCost:
    obs = Obstacles.discs([[5.0, 3.0]], [0.8])
    return PathCost(obs, np.array([1.0, 3.0]), np.array([8.0, 3.0]), 0.4, (0.0, 10.0, 0.0, 10.0), budget=budget)


def test_cost_is_length_for_feasible_paths_and_penalises_every_intruding_segment() -> None:
    cost = _cost()
    above = np.array([[[5.0, 5.0]]])
    through = np.array([[[5.0, 3.0]]])
    grazing_segment = np.array([[[4.5, 4.1]]])  # waypoint clear, segment to goal is not
    f = cost(np.concatenate([above, through, grazing_segment]))
    assert f[0] == pytest.approx(math.hypot(4, 2) + math.hypot(3, 2))
    assert f[1] > f[0] + cost.infeasible_cost_m
    assert cost.feasible(np.concatenate([above, through, grazing_segment])).tolist() == [True, False, False]
    assert cost.evaluations == 3


def test_cost_budget_is_enforced() -> None:
    cost = _cost(budget=5)
    cost(np.zeros((4, 2, 2)) + 5.0)
    with pytest.raises(BudgetExhausted):
        cost(np.zeros((2, 2, 2)) + 5.0)
    assert cost.evaluations == 4 and cost.remaining == 1


def test_waypoints_outside_bounds_are_infeasible() -> None:
    cost = _cost()
    assert not cost.feasible(np.array([[[5.0, 11.0]]]))[0]
