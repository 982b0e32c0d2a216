"""Table 3 of the paper, measured: PIO and its rivals on the Table 2 scenario.

Usage::

    .venv/bin/python benchmarks/planners.py [--seeds 25] [--mission configs/paper_table2.toml]

For every planner and seed it records the path length, the ratio to the exact
shortest path at the same clearance (``tube.min_radius_m``), whether the path is
collision-free (continuous segment check) and the wall-clock plan time
(``time.perf_counter``, path planning only, no tube fit), and prints medians.

Rows:

* ``pio``, ``pso``, ``pppio``, ``ga`` -- Columba's planners as shipped: the same cost,
  the same budget (``population * iterations`` evaluations), the same initial flock
  (half seeded from the exact path, see :mod:`columba.planner.path.search`) and the same SLSQP +
  compass polish.  Their plan time includes computing the exact reference they seed
  from.
* ``... operators only`` -- the same without the polish: what the operators alone do.
* ``pio unseeded`` -- PIO from a random flock (no exact path), with the polish.
* ``exact`` -- the tangent-graph planner (its polyline, arcs circumscribed).
* ``scipy DE ...`` -- ``scipy.optimize.differential_evolution`` given 10,000
  evaluations of the same length-plus-penalty cost, called one path at a time as a
  user would write it, over 8 lateral offsets (the classic formulation) and over 8
  free 2-D waypoints; ``polish=False`` so the budget is what it says.

Then the end-to-end ``plan_mission`` time (plan + exact reference + tube fit, what
``columba plan`` reports as ``plan_time_s``), and the planners on ``--fields`` seeded
random disc fields (one disc always on the start-goal line), each against its own
exact optimum.

Speed is measured here, never asserted in tests; the machine is shared, so read the
medians side by side rather than as absolute numbers.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import differential_evolution

from columba.planner.mission.geometry import Obstacles, path_length
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import Mission
from columba.planner.path.cost import PathCost
from columba.planner.path.exact import shortest_path
from columba.planner.path.pio import PIOParams, pio
from columba.planner.path.planning import evaluation_budget, pio_params
from columba.planner.path.rivals import ga, pppio, pso
from columba.planner.path.search import SearchResult


@dataclass
class Run:
    length_m: float
    feasible: bool
    time_s: float
    evaluations: int


def make_cost(mission: Mission, budget: int | None) -> PathCost:
    env = mission.environment
    return PathCost(
        Obstacles.from_environment(env),
        np.asarray(mission.route.start, dtype=float),
        np.asarray(mission.route.goal, dtype=float),
        mission.tube.min_radius_m,
        env.bounds,
        budget=budget,
    )


def population_run(mission: Mission, name: str, seed: int, *, polish: bool, seeded: bool) -> Run:
    spec = mission.planner
    params = pio_params(spec)
    params = PIOParams(**{**params.__dict__, "polish": polish})
    t0 = time.perf_counter()
    cost = make_cost(mission, evaluation_budget(spec))
    reference = (
        shortest_path(cost.obstacles, cost.start, cost.goal, cost.clearance_m, cost.bounds).points if seeded else None
    )
    rng = np.random.default_rng(seed)
    d = spec.waypoints
    runners: dict[str, Callable[[], SearchResult]] = {
        "pio": lambda: pio(cost, d, rng, params, reference),
        "pppio": lambda: pppio(cost, d, rng, params, reference),
        "pso": lambda: pso(cost, d, rng, population=spec.population, iterations=spec.iterations,
                           polish=polish, reference=reference),
        "ga": lambda: ga(cost, d, rng, population=spec.population, iterations=spec.iterations,
                         polish=polish, reference=reference),
    }
    result = runners[name]()
    elapsed = time.perf_counter() - t0
    return Run(result.length_m, result.feasible, elapsed, result.evaluations)


def exact_run(mission: Mission) -> Run:
    cost = make_cost(mission, None)
    t0 = time.perf_counter()
    path = shortest_path(cost.obstacles, cost.start, cost.goal, cost.clearance_m, cost.bounds)
    elapsed = time.perf_counter() - t0
    ok = cost.obstacles.path_clearance(path.points) >= cost.clearance_m - 1e-9
    return Run(path_length(path.points), ok, elapsed, 0)


def de_run(mission: Mission, seed: int, *, lateral: bool, evaluations: int = 10_000, waypoints: int = 8) -> Run:
    cost = make_cost(mission, None)
    chord = cost.goal - cost.start
    normal = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
    u = np.arange(1, waypoints + 1) / (waypoints + 1)
    x0, x1, y0, y1 = cost.bounds
    if lateral:
        half = 0.5 * float(np.hypot(x1 - x0, y1 - y0))
        bounds = [(-half, half)] * waypoints

        def to_waypoints(z: np.ndarray) -> np.ndarray:
            return cost.start + u[:, None] * chord + z[:, None] * normal
    else:
        bounds = [(x0, x1), (y0, y1)] * waypoints

        def to_waypoints(z: np.ndarray) -> np.ndarray:
            return z.reshape(waypoints, 2)

    def f(z: np.ndarray) -> float:
        return float(cost(to_waypoints(z)[None])[0])

    popsize = 15
    per_gen = popsize * len(bounds)
    maxiter = evaluations // per_gen - 1
    t0 = time.perf_counter()
    res = differential_evolution(f, bounds, popsize=popsize, maxiter=maxiter, tol=0.0, polish=False, seed=seed)
    elapsed = time.perf_counter() - t0
    w = to_waypoints(res.x)
    return Run(float(cost.length(w[None])[0]), bool(cost.feasible(w[None])[0]), elapsed, cost.evaluations)


def random_field(seed: int) -> Mission:
    """A seeded random disc field with one disc on the start-goal line (a detour is forced)."""
    from columba.planner.mission.schema import parse_mission
    from columba.planner.path.exact import NoRouteError

    rng = np.random.default_rng(seed)
    while True:
        n = int(rng.integers(3, 9))
        centres = np.column_stack([rng.uniform(2.0, 8.0, n), rng.uniform(2.0, 8.0, n)])
        centres[0] = [rng.uniform(3.0, 7.0), 5.0 + rng.uniform(-0.3, 0.3)]
        radii = rng.uniform(0.3, 1.3, n)
        obs = Obstacles.discs(centres, radii)
        if obs.distance([[0.7, 5.0], [9.3, 5.0]]).min() <= 0.4:
            continue
        try:
            shortest_path(obs, (0.7, 5.0), (9.3, 5.0), 0.4, (0.0, 10.0, 0.0, 10.0))
        except NoRouteError:
            continue
        return parse_mission({
            "id": f"field-{seed}",
            "environment": {
                "bounds": [0.0, 10.0, 0.0, 10.0],
                "obstacles": [{"center": c.tolist(), "radius": float(r)} for c, r in zip(centres, radii)],
            },
            "route": {"start": [0.7, 5.0], "goal": [9.3, 5.0]},
            "tube": {"min_radius_m": 0.4, "max_radius_m": 1.0, "smoothing": 0.5},
        })


def plan_mission_run(mission: Mission, seed: int) -> tuple[Run, float]:
    """End to end as ``columba plan`` times it: plan + exact reference + tube fit."""
    from columba.planner.path.planning import plan_mission

    t0 = time.perf_counter()
    plan = plan_mission(mission, seed=seed)
    elapsed = time.perf_counter() - t0
    return Run(plan.path_length_m, plan.feasible, elapsed, plan.evaluations), float(plan.exact_length_m or 0.0)


def table(rows: list[tuple[str, list[Run]]], exact_m: float) -> str:
    head = (
        f"{'planner':<26} {'median length [m]':>17} {'ratio to exact':>14} {'worst ratio':>11} "
        f"{'feasible':>8} {'median time [s]':>15} {'evaluations':>11}"
    )
    lines = [head, "-" * len(head)]
    for name, runs in rows:
        lengths = [r.length_m for r in runs]
        med = statistics.median(lengths)
        lines.append(
            f"{name:<26} {med:>17.4f} {med / exact_m:>14.5f} {max(lengths) / exact_m:>11.5f} "
            f"{sum(r.feasible for r in runs) / len(runs):>8.2f} {statistics.median(r.time_s for r in runs):>15.4f} "
            f"{int(statistics.median(r.evaluations for r in runs)):>11d}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mission", default="configs/paper_table2.toml")
    parser.add_argument("--seeds", type=int, default=25)
    parser.add_argument("--no-de", action="store_true", help="skip the (slow) differential evolution rows")
    parser.add_argument("--fields", type=int, default=30, help="random obstacle fields to plan on (0: none)")
    args = parser.parse_args(argv)
    mission = load_mission(args.mission)
    seeds = range(args.seeds)
    cost = make_cost(mission, None)
    exact = shortest_path(cost.obstacles, cost.start, cost.goal, cost.clearance_m, cost.bounds)

    rows: list[tuple[str, list[Run]]] = []
    for name in ("pso", "pio", "pppio", "ga"):
        rows.append((name, [population_run(mission, name, s, polish=True, seeded=True) for s in seeds]))
    rows.append(("exact (tangent graph)", [exact_run(mission) for _ in seeds]))
    if not args.no_de:
        rows.append(("scipy DE, 8 lateral offs.", [de_run(mission, s, lateral=True) for s in seeds]))
        rows.append(("scipy DE, 8 2-D waypoints", [de_run(mission, s, lateral=False) for s in seeds]))
    rows.append(("pio unseeded", [population_run(mission, "pio", s, polish=True, seeded=False) for s in seeds]))
    for name in ("pso", "pio", "pppio", "ga"):
        rows.append((f"{name} operators only",
                     [population_run(mission, name, s, polish=False, seeded=True) for s in seeds]))
    rows.append(("pio unseeded, ops only", [population_run(mission, "pio", s, polish=False, seeded=False) for s in seeds]))

    spec = mission.planner
    print(
        f"{mission.id}: {len(seeds)} seeds, clearance {mission.tube.min_radius_m:g} m, exact shortest "
        f"{exact.length_m:.4f} m; budget {evaluation_budget(spec)} evaluations "
        f"(population {spec.population}, iterations {spec.iterations}), {spec.waypoints} waypoints"
    )
    print(table(rows, exact.length_m))
    runs = [plan_mission_run(mission, s)[0] for s in seeds]
    print(
        f"plan_mission end to end (pio + exact reference + tube fit, what `columba plan` reports as "
        f"plan_time_s): median {statistics.median(r.time_s for r in runs):.4f} s"
    )
    if args.fields:
        print()
        print(f"{args.fields} seeded random disc fields (3-8 discs, one on the start-goal line, clearance 0.4 m), "
              "ratio to each field's exact optimum:")
        head = f"{'planner':<26} {'median ratio':>12} {'worst ratio':>11} {'feasible':>8} {'median time [s]':>15}"
        print(head)
        print("-" * len(head))
        fields = [random_field(10_000 + k) for k in range(args.fields)]
        exacts = []
        for f in fields:
            c = make_cost(f, None)
            exacts.append(shortest_path(c.obstacles, c.start, c.goal, c.clearance_m, c.bounds).length_m)
        for name, polish in (("pio", True), ("pso", True), ("pppio", True), ("ga", True), ("pio", False)):
            rs = [population_run(f, name, k, polish=polish, seeded=True) for k, f in enumerate(fields)]
            ratios = [r.length_m / e for r, e in zip(rs, exacts)]
            label = name if polish else f"{name} operators only"
            print(f"{label:<26} {statistics.median(ratios):>12.5f} {max(ratios):>11.5f} "
                  f"{sum(r.feasible for r in rs) / len(rs):>8.2f} {statistics.median(r.time_s for r in rs):>15.4f}")
    print()
    print("paper (MATLAB, i5-11300H, waypoint-only obstacle checks): PSO 8.037 m / 1.216 s, "
          "PIO 7.117 m / 1.536 s, PPPIO 7.013 m / 1.704 s, GA 9.282 m / 1.449 s")


if __name__ == "__main__":
    main()
