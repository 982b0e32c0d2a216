"""Planning a mission's tube: the one entry point the rest of Columba calls.

:func:`plan_mission` plans a collision-free path with the mission's planner (PIO by
default; PSO, GA, PPPIO or the exact tangent-graph planner on request), measures it
against the exact shortest path at the same clearance, and fits the virtual tube
around it (:mod:`columba.planner.path.tube_fit`).  Missions that give their tube outright
(``tube.given`` / ``tube.sine``) get that tube back without planning.

Pure: no clocks, no printing.  The same mission, planner and seed give the same
result; callers that want a plan time measure it themselves.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.mission.geometry import Obstacles, path_length
from columba.planner.mission.schema import Mission, PlannerSpec
from columba.planner.path.cost import FEASIBILITY_TOL_M, PathCost
from columba.planner.path.exact import ExactPath, shortest_path
from columba.planner.path.pio import PIOParams, pio
from columba.planner.path.rivals import ga, pppio, pso
from columba.planner.path.search import SearchResult
from columba.planner.path.tube_fit import fit_tube
from columba.planner.tube import Tube

FloatArray = NDArray[np.float64]

ALGORITHMS = ("pio", "pso", "ga", "pppio", "exact")


class PlanningError(RuntimeError):
    """The planner found no collision-free path (the mission itself is valid)."""


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned (or given) tube and how good its path is.

    Attributes:
        planner: algorithm (``pio``, ``pso``, ``ga``, ``pppio``, ``exact``) or
            ``given`` / ``sine`` for a tube given by the mission.
        seed: the random seed used (None for given tubes and the exact planner).
        waypoints: the path, start and goal included [m; (K, 2)]; for a given tube its
            centre line.
        path_length_m: length of that path [m].
        exact_length_m: the exact shortest length at the same clearance [m] (None for
            given tubes).
        ratio_to_exact: ``path_length_m / exact_length_m`` (None for given tubes).
        clearance_m: the clearance the path keeps from every obstacle [m]
            (``tube.min_radius_m``; for a given tube, its minimum radius).
        evaluations: path evaluations the planner spent.
        feasible: every segment keeps ``clearance_m``.
        tube: the virtual tube.
    """

    planner: str
    seed: int | None
    waypoints: FloatArray
    path_length_m: float
    exact_length_m: float | None
    ratio_to_exact: float | None
    clearance_m: float
    evaluations: int
    feasible: bool
    tube: Tube

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (``columba plan --json`` adds ``plan_time_s``)."""
        return {
            "planner": self.planner,
            "seed": self.seed,
            "path_length_m": self.path_length_m,
            "exact_length_m": self.exact_length_m,
            "ratio_to_exact": self.ratio_to_exact,
            "clearance_m": self.clearance_m,
            "evaluations": self.evaluations,
            "feasible": self.feasible,
            "waypoints": np.asarray(self.waypoints).round(6).tolist(),
            "tube": self.tube.to_dict(),
        }


#: How far beyond ``tube.max_radius_m`` from the path an obstacle can still shape the tube:
#: the generating curve leaves the path by less than its corner length (0.3 m) and the
#: radius is capped at ``max_radius_m``, so obstacles farther away never enter the fit.
TUBE_REACH_M = 1.0


def near_path(obstacles: Obstacles, path: FloatArray, reach_m: float) -> Obstacles:
    """The obstacles within ``reach_m`` of the polyline ``path`` (all of them, the same
    object, when none is farther): what fitting a tube around it needs to look at."""
    if obstacles.count == 0:
        return obstacles
    p = np.asarray(path, dtype=float)
    step = max(1, (1 << 20) // max(1, p.shape[0]))
    nd = obstacles.radii.shape[0]
    near_d = np.zeros(nd, dtype=bool)
    for k in range(0, nd, step):
        part = Obstacles(obstacles.centers[k:k + step], obstacles.radii[k:k + step])
        near_d[k:k + step] = part.segment_clearances_each(p[:-1], p[1:]).min(axis=0) <= reach_m
    near_p = np.ones(len(obstacles.polygons), dtype=bool)
    if obstacles.polygons:
        polys = Obstacles(np.empty((0, 2)), np.empty(0), obstacles.polygons)
        near_p = polys.segment_clearances_each(p[:-1], p[1:]).min(axis=0) <= reach_m
    if near_d.all() and near_p.all():
        return obstacles
    return Obstacles(obstacles.centers[near_d], obstacles.radii[near_d],
                     tuple(q for q, keep in zip(obstacles.polygons, near_p) if keep))


def pio_params(spec: PlannerSpec) -> PIOParams:
    """PIO settings from a mission's planner section."""
    nc1 = spec.nc1 if spec.nc1 is not None else max(1, (3 * spec.iterations) // 4)
    nc2 = spec.nc2 if spec.nc2 is not None else max(0, spec.iterations - nc1)
    r = spec.map_compass_factor if spec.map_compass_factor is not None else 0.2
    return PIOParams(population=spec.population, nc1=nc1, nc2=nc2, map_compass_factor=r, polish=spec.polish)


def evaluation_budget(spec: PlannerSpec) -> int:
    """The evaluation budget every population planner gets for this mission."""
    return spec.evaluations if spec.evaluations is not None else spec.population * spec.iterations


def run_planner(
    algorithm: str,
    cost: PathCost,
    spec: PlannerSpec,
    rng: np.random.Generator,
    reference: FloatArray | None,
) -> SearchResult:
    """Run one population planner on ``cost`` (which carries the budget)."""
    d = spec.waypoints
    params = pio_params(spec)
    runners: dict[str, Callable[[], SearchResult]] = {
        "pio": lambda: pio(cost, d, rng, params, reference),
        "pppio": lambda: pppio(cost, d, rng, params, reference),
        "pso": lambda: pso(
            cost, d, rng, population=spec.population, iterations=spec.iterations,
            polish=spec.polish, reference=reference,
        ),
        "ga": lambda: ga(
            cost, d, rng, population=spec.population, iterations=spec.iterations,
            polish=spec.polish, reference=reference,
        ),
    }
    if algorithm not in runners:
        raise ValueError(f"unknown planner {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
    return runners[algorithm]()


def plan_path(
    mission: Mission, *, algorithm: str | None = None, seed: int | None = None
) -> tuple[str, int | None, FloatArray, int, bool, ExactPath]:
    """Plan the path only: (algorithm, seed, path (K, 2), evaluations, feasible, exact)."""
    spec = mission.planner
    algo = algorithm or spec.algorithm
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown planner {algo!r}; choose one of {', '.join(ALGORITHMS)}")
    env = mission.environment
    obstacles = Obstacles.from_environment(env)
    clearance = mission.tube.min_radius_m
    start = np.asarray(mission.route.start, dtype=float)
    goal = np.asarray(mission.route.goal, dtype=float)
    exact = shortest_path(obstacles, start, goal, clearance, env.bounds)
    if algo == "exact":
        feasible = obstacles.count == 0 or obstacles.path_clearance(exact.points) >= clearance - FEASIBILITY_TOL_M
        return algo, None, exact.points, 0, bool(feasible), exact
    used_seed = spec.seed if seed is None else seed
    if used_seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {used_seed}")
    cost = PathCost(obstacles, start, goal, clearance, env.bounds, budget=evaluation_budget(spec))
    result = run_planner(algo, cost, spec, np.random.default_rng(used_seed), exact.points)
    path = np.vstack([start, result.waypoints, goal])
    return algo, used_seed, path, result.evaluations, result.feasible, exact


def plan_mission(mission: Mission, *, algorithm: str | None = None, seed: int | None = None) -> PlanResult:
    """Plan the mission's tube (or return its given tube); see the module docstring.

    Raises :class:`PlanningError` if the planner's best path is not collision-free and
    :class:`~columba.planner.path.tube_fit.TubeFitError` if no tube of ``tube.min_radius_m`` fits.
    """
    tube_spec = mission.tube
    if tube_spec.given is not None or tube_spec.sine is not None:
        kind = "given" if tube_spec.given is not None else "sine"
        tube = Tube.from_given(tube_spec.given) if tube_spec.given is not None else Tube.from_sine(tube_spec.sine)  # type: ignore[arg-type]
        return PlanResult(
            planner=kind,
            seed=None,
            waypoints=tube.centerline,
            path_length_m=tube.length,
            exact_length_m=None,
            ratio_to_exact=None,
            clearance_m=tube.min_radius,
            evaluations=0,
            feasible=True,
            tube=tube,
        )
    algo, used_seed, path, evaluations, feasible, exact = plan_path(mission, algorithm=algorithm, seed=seed)
    if not feasible:
        raise PlanningError(
            f"planner {algo} found no collision-free path keeping {tube_spec.min_radius_m:g} m "
            f"within {evaluations} evaluations (try more evaluations or --planner exact)"
        )
    obstacles = near_path(Obstacles.from_environment(mission.environment), path, tube_spec.max_radius_m + TUBE_REACH_M)
    tube = fit_tube(
        path,
        obstacles,
        min_radius_m=tube_spec.min_radius_m,
        max_radius_m=tube_spec.max_radius_m,
        smoothing_m=tube_spec.smoothing,
    )
    length = path_length(path)
    return PlanResult(
        planner=algo,
        seed=used_seed,
        waypoints=path,
        path_length_m=length,
        exact_length_m=exact.length_m,
        ratio_to_exact=length / exact.length_m,
        clearance_m=tube_spec.min_radius_m,
        evaluations=evaluations,
        feasible=feasible,
        tube=tube,
    )


def plan_tube_from(
    mission: Mission, prefix: ArrayLike, *, algorithm: str | None = None, seed: int | None = None,
    prefix_radius: ArrayLike | None = None,
) -> PlanResult:
    """A tube that first follows ``prefix`` and then goes on to the mission's goal (a replan
    in flight: :mod:`columba.gcs.daemon.replan`).

    ``prefix`` [m; (K, 2), K >= 1] is a polyline the new tube must begin along -- the
    stretch of the current tube where the swarm flies -- and must itself keep
    ``tube.min_radius_m`` from every obstacle (the caller checks it).  The path from its
    last point to ``route.goal`` is planned with the mission's planner and seed at the
    same clearance (``route.start`` is not used), and one tube is fitted around the whole
    polyline, as :func:`plan_mission` fits one.  ``prefix_radius`` [m; (K,)]: the radius
    the tube already has at each prefix point (the current tube's); along the prefix the
    new radius is then raised back to it wherever the true clearance allows (and
    slope-limited again), so the fit's smoothing of the new route ahead does not narrow
    the tube where the swarm flies.  Missions that give their tube
    (``tube.given`` / ``tube.sine``) have nothing to replan: ``ValueError`` naming ``tube``.

    Raises :class:`~columba.planner.path.exact.NoRouteError` if no path keeps the
    clearance from there, :class:`PlanningError` and
    :class:`~columba.planner.path.tube_fit.TubeFitError` as :func:`plan_mission` does.
    """
    spec = mission.tube
    if spec.given is not None or spec.sine is not None:
        raise ValueError("tube: the mission gives its tube (tube.given / tube.sine); only a planned tube is replanned")
    head = np.atleast_2d(np.asarray(prefix, dtype=float))
    if head.ndim != 2 or head.shape[1] != 2 or not np.all(np.isfinite(head)):
        raise ValueError("prefix must be a finite (K, 2) polyline")
    route = mission.route.model_copy(update={"start": (float(head[-1, 0]), float(head[-1, 1]))})
    ahead = mission.model_copy(update={"route": route})
    if float(np.hypot(*(np.asarray(route.goal) - head[-1]))) < 1e-3:  # the prefix ends at the goal
        algo, used_seed, path, evaluations, feasible = "prefix", None, head[-1:].copy(), 0, True
        exact_length = None
    else:
        algo, used_seed, path, evaluations, feasible, exact = plan_path(ahead, algorithm=algorithm, seed=seed)
        exact_length = exact.length_m
        if not feasible:
            raise PlanningError(
                f"planner {algo} found no collision-free path keeping {spec.min_radius_m:g} m "
                f"within {evaluations} evaluations (try more evaluations or --planner exact)"
            )
    whole = np.vstack([head[:-1], path]) if head.shape[0] > 1 else path
    if whole.shape[0] < 2:
        raise ValueError("prefix: the tube would have zero length")
    obstacles = near_path(Obstacles.from_environment(mission.environment), whole, spec.max_radius_m + TUBE_REACH_M)
    tube = fit_tube(whole, obstacles, min_radius_m=spec.min_radius_m, max_radius_m=spec.max_radius_m,
                    smoothing_m=spec.smoothing)
    if prefix_radius is not None and head.shape[0] > 1:
        tube = _keep_prefix_radius(tube, head, np.asarray(prefix_radius, dtype=float), obstacles)
    tail = path_length(path) if path.shape[0] > 1 else 0.0
    return PlanResult(
        planner=algo,
        seed=used_seed,
        waypoints=whole,
        path_length_m=path_length(whole),
        exact_length_m=exact_length,
        ratio_to_exact=(tail / exact_length) if exact_length else None,
        clearance_m=spec.min_radius_m,
        evaluations=evaluations,
        feasible=feasible,
        tube=tube,
    )


#: The prefix's last stretch [m] where the fitted corner into the new route may leave it.
PREFIX_CORNER_M = 0.5


def _keep_prefix_radius(tube: Tube, head: FloatArray, head_radius: FloatArray, obstacles: Obstacles,
                        max_slope: float = 0.5) -> Tube:
    """``tube`` with its radius along ``head`` (but its last :data:`PREFIX_CORNER_M`) at
    least ``head_radius`` where the chord clearance allows, then slope-limited: never
    above the true clearance, never below the fitted radius."""
    from columba.planner.path.tube_fit import chord_clearance, smooth_radius

    sp = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(head, axis=0), axis=1))])
    keep = np.where(tube.s <= sp[-1] - PREFIX_CORNER_M, np.interp(tube.s, sp, head_radius), 0.0)
    if obstacles.count:
        keep = np.minimum(keep, chord_clearance(obstacles, tube.centerline))
    raised = np.maximum(tube.radius, keep)
    if not np.any(raised > tube.radius):
        return tube
    radius = np.maximum(smooth_radius(tube.s, raised, smoothing_m=0.0, max_slope=max_slope), tube.radius)
    return Tube.from_samples(tube.centerline, radius, spacing=None)
