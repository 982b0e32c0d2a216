"""Geometric validation of a mission, after its schema is valid.

:func:`check_mission` is called by :func:`columba.planner.mission.loading.load_mission` (with
``check_geometry=True``) and raises a :class:`~columba.planner.mission.schema.MissionError` that
names the field:

* ``route.start`` / ``route.goal``: inside an obstacle, or closer to one than
  ``tube.min_radius_m`` (a tube of that radius could not even begin there), or
  outside ``environment.bounds``;
* ``route``: no path from start to goal keeps ``tube.min_radius_m`` from every
  obstacle inside the bounds (decided by the exact planner, :mod:`columba.planner.path.exact`);
* ``tube.given`` / ``tube.sine``: the given tube intersects an obstacle, i.e. some
  centre-line sample's disc of its radius reaches into an obstacle;
* ``environment.polygons[i]``: a degenerate (zero-area) polygon;
* ``planner.evaluations``: a budget smaller than one flock; ``planner.seed``: negative.

Whether the declared ``[conditions]`` leave the law room enough is checked where the
law's parameters are known (:func:`columba.planner.swarm.conditions.check_conditions`).
"""

from __future__ import annotations

import numpy as np

from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.schema import Mission, MissionError
from columba.planner.path.exact import NoRouteError, shortest_path
from columba.planner.tube import Tube


def _polygon_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def check_tube_clear(tube: Tube, obstacles: Obstacles, field: str, source: str) -> None:
    """Raise if any centre-line sample's disc of its radius reaches into an obstacle."""
    if obstacles.count == 0:
        return
    d, which = obstacles.nearest(tube.centerline)
    gap = d - tube.radius
    k = int(np.argmin(gap))
    if gap[k] < 0.0:
        x, y = tube.centerline[k]
        raise MissionError(
            f"intersects {obstacles.describe(int(which[k]))}: at centre-line point "
            f"({x:.2f}, {y:.2f}) the radius is {tube.radius[k]:.3f} m but the clearance is "
            f"{max(d[k], 0.0):.3f} m",
            source=source,
            field=field,
        )


def check_mission(mission: Mission, source: str = "<mission>") -> None:
    """Raise :class:`MissionError` naming the field if the mission's geometry is invalid."""
    env = mission.environment
    for i, poly in enumerate(env.polygons):
        if abs(_polygon_area(np.asarray(poly.vertices, dtype=float))) < 1e-12:
            raise MissionError("polygon has zero area", source=source, field=f"environment.polygons[{i}]")
    spec = mission.planner
    if spec.seed < 0:
        raise MissionError(f"must be a non-negative integer, got {spec.seed}", source=source, field="planner.seed")
    if spec.evaluations is not None and spec.evaluations < spec.population:
        raise MissionError(
            f"{spec.evaluations} is smaller than planner.population ({spec.population}): "
            "the first flock could not even be scored",
            source=source,
            field="planner.evaluations",
        )
    obstacles = Obstacles.from_environment(env)

    if mission.tube.given is not None:
        check_tube_clear(Tube.from_given(mission.tube.given), obstacles, "tube.given", source)
        return
    if mission.tube.sine is not None:
        check_tube_clear(Tube.from_sine(mission.tube.sine), obstacles, "tube.sine", source)
        return

    clearance = mission.tube.min_radius_m
    for field, point in (("route.start", mission.route.start), ("route.goal", mission.route.goal)):
        if not env.contains(point):
            raise MissionError(
                f"{tuple(point)} is outside environment.bounds {tuple(env.bounds)}", source=source, field=field
            )
        if obstacles.count == 0:
            continue
        d, which = obstacles.nearest(np.asarray(point, dtype=float))
        name = obstacles.describe(int(which[0]))
        if d[0] <= 0.0:
            raise MissionError(f"{tuple(point)} is inside {name}", source=source, field=field)
        if d[0] < clearance:
            raise MissionError(
                f"{tuple(point)} is {d[0]:.3f} m from {name}, closer than tube.min_radius_m = {clearance:g} m",
                source=source,
                field=field,
            )
    try:
        shortest_path(obstacles, mission.route.start, mission.route.goal, clearance, env.bounds)
    except NoRouteError:
        raise MissionError(
            f"no route from start to goal inside environment.bounds keeps tube.min_radius_m = "
            f"{clearance:g} m from every obstacle",
            source=source,
            field="route",
        ) from None
