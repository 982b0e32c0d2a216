"""PIO's operators, its reproducibility and budget, the rivals, and plans on the paper's scenario."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import parse_mission
from columba.planner.path.cost import PathCost
from columba.planner.path.exact import NoRouteError, shortest_path
from columba.planner.path.pio import PIOParams, landmark_centre, landmark_step, map_compass_step, pio
from columba.planner.path.planning import PlanningError, plan_mission
from columba.planner.path.rivals import ga, pppio, pso
from columba.planner.path.search import SearchSpace, initial_population

TABLE2 = str(Path(__file__).resolve().parents[3] / "configs" / "paper_table2.toml")


def table2_cost(budget: int | None = 6000) -> tuple[PathCost, np.ndarray]:
    m = load_mission(TABLE2, check_geometry=False)
    obs = Obstacles.from_environment(m.environment)
    exact = shortest_path(obs, m.route.start, m.route.goal, 0.4, m.environment.bounds)
    return PathCost(obs, m.route.start, m.route.goal, 0.4, m.environment.bounds, budget=budget), exact.points


# ------------------------------------------------------------------ operators
def test_map_compass_step_moves_toward_gbest_with_decaying_memory() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 10, size=(20, 8, 2))
    gbest = np.full((8, 2), 5.0)
    v0 = np.zeros_like(x)
    x1, v1 = map_compass_step(x, v0, gbest, t=1, r_factor=0.2, rng=rng)
    # With no memory each coordinate moves a random fraction in [0, 1) of the way to gbest.
    frac = (x1 - x) / (gbest - x)
    assert np.all((frac >= 0.0) & (frac < 1.0))
    # The memory term is V * exp(-R t): with gbest == x only it remains.
    v = np.ones_like(x)
    _, v_t = map_compass_step(x, v, x[0], t=3, r_factor=0.2, rng=rng)
    np.testing.assert_allclose(v_t[0], np.exp(-0.6) * v[0])


def test_landmark_centre_is_the_fitness_weighted_mean_without_the_np_misprint() -> None:
    x = np.array([[[0.0, 0.0]], [[3.0, 0.0]]])
    f = np.array([1.0, 2.0])  # fitness 1 and 1/2: weights 2/3 and 1/3
    np.testing.assert_allclose(landmark_centre(x, f), [[1.0, 0.0]])
    # A flock gathered at one point has its centre there (the misprint would give X / Np).
    same = np.repeat(np.array([[[4.0, 7.0]]]), 10, axis=0)
    np.testing.assert_allclose(landmark_centre(same, np.arange(1.0, 11.0)), [[4.0, 7.0]])


def test_landmark_step_keeps_the_better_half_and_contracts_toward_the_centre() -> None:
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 10, size=(9, 4, 2))
    f = rng.uniform(1, 2, size=9)
    new, kept_costs = landmark_step(x, f, rng)
    assert new.shape[0] == 5  # ceil(9 / 2)
    np.testing.assert_allclose(np.sort(kept_costs), np.sort(f)[:5])
    keep = np.argsort(f)[:5]
    centre = landmark_centre(x[keep], f[keep])
    assert np.all(np.abs(new - centre) <= np.abs(x[keep] - centre) + 1e-12)


def test_initial_population_seeds_the_reference_and_stays_in_bounds() -> None:
    cost, ref = table2_cost()
    space = SearchSpace.for_cost(cost, 8)
    pop = initial_population(cost, space, 30, np.random.default_rng(0), ref, seeded_fraction=0.5)
    assert pop.shape == (30, 8, 2)
    assert np.all((pop >= space.lo) & (pop <= space.hi))
    assert cost.evaluations == 0


# ------------------------------------------------------------------ runs
def test_pio_is_reproducible_from_its_seed() -> None:
    runs = []
    for seed in (7, 7, 8):
        cost, ref = table2_cost()
        runs.append(pio(cost, 8, np.random.default_rng(seed), PIOParams(), ref))
    np.testing.assert_array_equal(runs[0].waypoints, runs[1].waypoints)
    assert runs[0].evaluations == runs[1].evaluations
    assert not np.array_equal(runs[0].waypoints, runs[2].waypoints)


@pytest.mark.parametrize("name", ["pio", "pppio", "pso", "ga"])
def test_every_planner_respects_the_budget_and_improves_monotonically(name: str) -> None:
    cost, ref = table2_cost(budget=3000)
    rng = np.random.default_rng(3)
    run = {
        "pio": lambda: pio(cost, 8, rng, PIOParams(nc1=100, nc2=30), ref),
        "pppio": lambda: pppio(cost, 8, rng, PIOParams(nc1=100, nc2=30), ref),
        "pso": lambda: pso(cost, 8, rng, population=30, iterations=100, reference=ref),
        "ga": lambda: ga(cost, 8, rng, population=30, iterations=100, reference=ref),
    }[name]
    result = run()
    assert result.evaluations == cost.evaluations <= 3000
    assert all(b <= a for a, b in zip(result.history, result.history[1:]))
    assert result.feasible
    assert cost.obstacles.path_clearance(np.vstack([cost.start, result.waypoints, cost.goal])) >= 0.4 - 1e-9


def test_unseeded_pio_without_polish_still_finds_a_feasible_path() -> None:
    # The operators alone, from a random flock: no exact path, no local polish.
    cost, _ = table2_cost()
    result = pio(cost, 8, np.random.default_rng(0), PIOParams(polish=False), reference=None)
    assert result.feasible
    assert result.length_m < 1.1 * 7.4248


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_table2_pio_plan_is_feasible_and_within_one_percent_of_exact(seed: int) -> None:
    m = load_mission(TABLE2)
    plan = plan_mission(m, seed=seed)
    assert plan.planner == "pio" and plan.seed == seed
    assert plan.feasible
    assert plan.exact_length_m == pytest.approx(7.4248, abs=1e-4)
    assert 1.0 <= plan.ratio_to_exact <= 1.01
    obs = Obstacles.from_environment(m.environment)
    assert obs.path_clearance(plan.waypoints) >= plan.clearance_m - 1e-9
    assert plan.waypoints.shape == (10, 2)
    np.testing.assert_allclose(plan.waypoints[[0, -1]], [m.route.start, m.route.goal])


def test_plan_mission_is_pure_and_reproducible() -> None:
    m = load_mission(TABLE2)
    a, b = plan_mission(m, seed=4), plan_mission(m, seed=4)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    np.testing.assert_array_equal(a.tube.radius, b.tube.radius)


# ------------------------------------------------------------------ random fields
def random_mission(centres: list[tuple[float, float]], radii: list[float], clearance: float) -> dict:
    return {
        "id": "random",
        "environment": {
            "bounds": [0.0, 10.0, 0.0, 10.0],
            "obstacles": [{"center": list(c), "radius": r} for c, r in zip(centres, radii)],
        },
        "route": {"start": [0.7, 5.0], "goal": [9.3, 5.0]},
        "tube": {"min_radius_m": clearance, "max_radius_m": 1.0, "smoothing": 0.4},
        "planner": {"population": 16, "iterations": 60},
    }


# Obstacles crowd the start-goal line (y = 5) so that most fields force a detour.
fields = st.integers(1, 6).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(st.floats(2.0, 8.0), st.floats(3.0, 7.0)), min_size=n, max_size=n),
        st.lists(st.floats(0.2, 1.4), min_size=n, max_size=n),
    )
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(fields, st.sampled_from(["pio", "pso", "ga", "pppio"]), st.integers(0, 1000))
def test_plans_over_random_fields_keep_clearance_and_exact_is_never_longer(
    field: tuple, algorithm: str, seed: int
) -> None:
    centres, radii = field
    clearance = 0.3
    data = random_mission(centres, radii, clearance)
    obs = Obstacles.discs(np.array(centres), np.array(radii))
    assume(obs.distance([data["route"]["start"], data["route"]["goal"]]).min() > clearance)
    try:
        shortest_path(obs, data["route"]["start"], data["route"]["goal"], clearance, (0.0, 10.0, 0.0, 10.0))
    except NoRouteError:
        assume(False)
    mission = parse_mission(data)
    try:
        plan = plan_mission(mission, algorithm=algorithm, seed=seed)
    except PlanningError:
        pytest.fail(f"{algorithm} found no feasible path on a field where one exists")
    assert obs.path_clearance(plan.waypoints) >= clearance - 1e-9
    assert plan.exact_length_m <= plan.path_length_m + 1e-9
    assert plan.path_length_m >= math.dist(data["route"]["start"], data["route"]["goal"]) - 1e-9


def test_predator_push_drives_the_flock_away_from_the_worst_and_spares_the_best() -> None:
    from columba.planner.path.rivals import predator_push

    rng = np.random.default_rng(5)
    x = rng.uniform(0, 10, size=(12, 4, 2))
    f = rng.uniform(1, 2, size=12)
    worst, best = int(np.argmax(f)), int(np.argmin(f))
    pushed = predator_push(x, f, strength=0.5, scale_m=1.0, rng=rng)
    np.testing.assert_array_equal(pushed[best], x[best])
    np.testing.assert_array_equal(pushed[worst], x[worst])  # zero offset from itself
    d_before = np.linalg.norm((x - x[worst]).reshape(12, -1), axis=1)
    d_after = np.linalg.norm((pushed - x[worst]).reshape(12, -1), axis=1)
    assert np.all(d_after >= d_before - 1e-12)
