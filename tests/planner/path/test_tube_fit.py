"""Tube fitting: the radius never exceeds the true clearance, even after smoothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import parse_mission
from columba.planner.path.exact import NoRouteError, shortest_path
from columba.planner.path.planning import plan_mission
from columba.planner.path.tube_fit import TubeFitError, fit_tube, generating_curve, smooth_radius

TABLE2 = str(Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml")


def assert_obstacle_free(tube, obs: Obstacles) -> None:  # type: ignore[no-untyped-def]
    """Each centre-line sample's disc of its radius touches no obstacle."""
    gap = obs.distance(tube.centerline) - tube.radius
    assert gap.min() >= -1e-9, f"disc reaches {-gap.min():.2e} m into an obstacle"


@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.floats(0.3, 3.0), min_size=5, max_size=300),
    st.floats(0.0, 1.0),
    st.floats(0.05, 1.0),
)
def test_smoothed_radius_never_exceeds_the_raw_clearance(raw: list[float], smoothing: float, slope: float) -> None:
    r = np.array(raw)
    s = np.arange(r.shape[0]) * 0.02
    out = smooth_radius(s, r, smoothing_m=smoothing, max_slope=slope)
    assert np.all(out <= r + 1e-12)
    assert out.min() >= r.min() - 1e-12
    assert np.all(np.abs(np.diff(out)) <= slope * 0.02 + 1e-9)


def test_generating_curve_starts_and_ends_at_the_route_and_is_uniformly_sampled() -> None:
    path = np.array([[1.0, 3.0], [4.0, 5.0], [6.0, 4.5], [8.0, 3.0]])
    curve = generating_curve(path, spacing_m=0.02)
    np.testing.assert_allclose(curve[[0, -1]], path[[0, -1]], atol=1e-12)
    step = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    assert step.max() <= 0.02 + 1e-9 and step.min() >= 0.015
    # C1: no sharp turn between consecutive fine samples.
    t = np.diff(curve, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", t[1:], t[:-1]).min() > np.cos(np.deg2rad(5.0))


def test_table2_tube_is_obstacle_free_and_within_the_radius_limits() -> None:
    m = load_mission(TABLE2)
    plan = plan_mission(m, seed=0)
    tube = plan.tube
    obs = Obstacles.from_environment(m.environment)
    assert_obstacle_free(tube, obs)
    assert tube.min_radius >= m.tube.min_radius_m
    assert tube.radius.max() <= m.tube.max_radius_m + 1e-12
    np.testing.assert_allclose(tube.start, m.route.start, atol=1e-9)
    np.testing.assert_allclose(tube.end, m.route.goal, atol=1e-9)
    # Slowly varying radius, as the tube's boundary model requires.
    assert np.abs(np.diff(tube.radius) / np.diff(tube.s)).max() <= 0.5 + 1e-9
    # Tight where the path grazes obstacle 2 (the radius is the true clearance there).
    assert tube.min_radius == pytest.approx(m.tube.min_radius_m, abs=0.01)


def test_tube_through_a_too_narrow_gap_is_a_clear_error() -> None:
    obs = Obstacles.discs([[5.0, 3.0], [5.0, 5.0]], [0.8, 0.8])  # 0.4 m gap: clearance 0.2
    with pytest.raises(TubeFitError, match="below tube.min_radius_m"):
        fit_tube([[1.0, 4.0], [9.0, 4.0]], obs, min_radius_m=0.3, max_radius_m=1.0)
    tube = fit_tube([[1.0, 4.0], [9.0, 4.0]], obs, min_radius_m=0.15, max_radius_m=1.0)
    assert tube.min_radius == pytest.approx(0.2, abs=1e-3)
    assert_obstacle_free(tube, obs)


def test_tube_without_obstacles_has_the_maximum_radius() -> None:
    obs = Obstacles.discs(np.empty((0, 2)), np.empty(0))
    tube = fit_tube([[0.0, 0.0], [3.0, 4.0]], obs, min_radius_m=0.3, max_radius_m=0.8)
    np.testing.assert_allclose(tube.radius, 0.8)
    assert tube.length == pytest.approx(5.0)


fields = st.integers(1, 6).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(st.floats(2.0, 8.0), st.floats(3.0, 7.0)), min_size=n, max_size=n),
        st.lists(st.floats(0.2, 1.4), min_size=n, max_size=n),
    )
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(fields, st.sampled_from(["exact", "pio"]), st.floats(0.1, 0.5), st.floats(0.0, 1.0))
def test_every_returned_tube_over_random_fields_is_obstacle_free(
    field: tuple, algorithm: str, clearance: float, smoothing: float
) -> None:
    centres, radii = field
    start, goal = (0.7, 5.0), (9.3, 5.0)
    obs = Obstacles.discs(np.array(centres), np.array(radii))
    assume(obs.distance([start, goal]).min() > clearance)
    try:
        shortest_path(obs, start, goal, clearance, (0.0, 10.0, 0.0, 10.0))
    except NoRouteError:
        assume(False)
    mission = parse_mission(
        {
            "id": "random",
            "environment": {
                "bounds": [0.0, 10.0, 0.0, 10.0],
                "obstacles": [{"center": list(c), "radius": r} for c, r in zip(centres, radii)],
            },
            "route": {"start": list(start), "goal": list(goal)},
            "tube": {"min_radius_m": clearance, "max_radius_m": 1.2, "smoothing": smoothing},
            "planner": {"population": 16, "iterations": 60},
        }
    )
    plan = plan_mission(mission, algorithm=algorithm, seed=1)
    assert_obstacle_free(plan.tube, obs)
    assert plan.tube.min_radius >= clearance
    assert plan.tube.radius.max() <= 1.2 + 1e-12
    assert obs.path_clearance(plan.waypoints) >= clearance - 1e-9


@pytest.mark.parametrize("seed", range(12))
def test_seeded_monte_carlo_fields_that_force_a_detour(seed: int) -> None:
    """Fields with a disc on the start-goal line: the plan must bend, the tube stay clear."""
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(2, 8))
    centres = np.column_stack([rng.uniform(2.0, 8.0, n), rng.uniform(2.5, 7.5, n)])
    centres[0] = [rng.uniform(3.0, 7.0), 5.0 + rng.uniform(-0.3, 0.3)]
    radii = rng.uniform(0.3, 1.3, n)
    clearance = float(rng.uniform(0.15, 0.45))
    start, goal = (0.7, 5.0), (9.3, 5.0)
    obs = Obstacles.discs(centres, radii)
    # These seeds give valid fields (start/goal clear, a route exists); checked, not assumed.
    assert obs.distance([start, goal]).min() > clearance
    exact = shortest_path(obs, start, goal, clearance, (0.0, 10.0, 0.0, 10.0))
    mission = parse_mission(
        {
            "id": "mc",
            "environment": {
                "bounds": [0.0, 10.0, 0.0, 10.0],
                "obstacles": [{"center": c.tolist(), "radius": float(r)} for c, r in zip(centres, radii)],
            },
            "route": {"start": list(start), "goal": list(goal)},
            "tube": {"min_radius_m": clearance, "max_radius_m": 1.0, "smoothing": 0.5},
            "planner": {"seed": seed},
        }
    )
    plan = plan_mission(mission)
    assert plan.path_length_m > 8.6 + 1e-6  # it had to bend around the disc on the line
    assert plan.exact_length_m == pytest.approx(exact.length_m)
    assert 1.0 - 1e-12 <= plan.ratio_to_exact <= 1.05  # and in the best homotopy class
    assert obs.path_clearance(plan.waypoints) >= clearance - 1e-9
    assert_obstacle_free(plan.tube, obs)
    assert plan.tube.min_radius >= clearance


@pytest.mark.parametrize("algorithm", ["pio", "exact"])
@pytest.mark.parametrize("seed", range(4))
def test_polygon_fields_give_obstacle_free_tubes(algorithm: str, seed: int) -> None:
    """A random convex polygon across the start-goal line plus discs: plan, fit, verify."""
    rng = np.random.default_rng(500 + seed)
    k = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0.0, 2 * np.pi, k))
    size = rng.uniform(0.8, 1.8)
    centre = np.array([rng.uniform(4.0, 6.0), 5.0 + rng.uniform(-0.4, 0.4)])
    poly = centre + size * np.column_stack([np.cos(ang), np.sin(ang)])
    discs = np.column_stack([rng.uniform(2.0, 8.0, 3), rng.uniform(2.0, 8.0, 3)])
    radii = rng.uniform(0.2, 0.8, 3)
    data = {
        "id": "poly",
        "environment": {
            "bounds": [0.0, 10.0, 0.0, 10.0],
            "obstacles": [{"center": c.tolist(), "radius": float(r)} for c, r in zip(discs, radii)],
            "polygons": [{"vertices": poly.tolist()}],
        },
        "route": {"start": [0.7, 5.0], "goal": [9.3, 5.0]},
        "tube": {"min_radius_m": 0.3, "max_radius_m": 1.0, "smoothing": 0.5},
        "planner": {"seed": seed},
    }
    mission = parse_mission(data)
    obs = Obstacles.from_environment(mission.environment)
    assert obs.distance([[0.7, 5.0], [9.3, 5.0]]).min() > 0.3  # these seeds give valid fields
    plan = plan_mission(mission, algorithm=algorithm)
    assert obs.path_clearance(plan.waypoints) >= 0.3 - 1e-9
    assert plan.ratio_to_exact >= 1.0 - 1e-12
    assert plan.ratio_to_exact <= 1.05
    assert_obstacle_free(plan.tube, obs)
    assert plan.tube.min_radius >= 0.3
