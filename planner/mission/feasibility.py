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
* ``planner.evaluations``: a budget smaller than one flock; ``planner.seed``: negative;
* ``conditions.*`` (:func:`check_conditions`): the declared field conditions need more
  room than the start spacing or the tube gives (the discs plus the law's margins).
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


def check_conditions(mission: Mission, source: str = "<mission>", tube: Tube | None = None) -> None:
    """Refuse a mission its declared ``[conditions]`` cannot be flown safely in.

    The law (:class:`columba.planner.swarm.control.ControlParams`, margins from
    :meth:`~columba.planner.swarm.control.ControlParams.for_mission`) holds two vehicles
    where its hard limit is reached: discs ``2 r_p`` plus both position margins plus
    ``2 dt`` of the disturbance speed (what a gust closes in the period before the
    command answers); it holds ``xi`` ``r_p + m + dt w`` from a wall.  A start formation
    denser than ``2 r_p + m + 2 dt w`` (a pack standing still may start inside its
    position margins by one margin: noise moves no vehicle, and the law reopens the
    measured gaps first; measured with benchmarks/field_mc.py), plus, under any gust,
    one safety-disc allowance ``r_s - r_p``: the hard limit is on the filtered positions
    ``xi``, and vehicles merging at different speeds have their discs ``|v_i - v_j| / l``
    away from them (measured: Table 2's 0.55 m pack conflicts while merging into the
    narrowing even under 0.05 m/s gusts, the sine tube's 0.8 m grid under 0.5 m/s flies
    clean), or a tube narrower than
    ``r_p + m + dt w`` at its narrowest, would be flown into a conflict or a wall contact:
    refused, naming the condition that needs the room and the numbers.  Calm conditions
    (the default) check nothing.
    """
    from columba.planner.swarm.control import ControlParams

    cond = mission.conditions
    if cond.calm:
        return
    params = ControlParams.for_mission(mission)
    m, w, dt, r_p = params.position_margin_m, params.disturbance_m_s, params.dt, params.r_p
    noise = "conditions.pos_bias_m" if cond.pos_bias_m > cond.pos_noise_m else "conditions.pos_noise_m"
    wind = "conditions.gust_m_s" if cond.gust_m_s or cond.wind_rejected else "conditions.wind_m_s"
    noise_key = noise.split(".")[1]
    why = (f"position margin {m:.3f} m per vehicle (from {noise_key} {getattr(cond, noise_key):g}), "
           f"disturbance {w:.2f} m/s (from gust_m_s {cond.gust_m_s:g}"
           + ("" if cond.wind_rejected else f" + wind_m_s {cond.wind_m_s:g} not rejected") + ")")
    allowance = params.r_s - r_p if w > 0 else 0.0
    field = noise if m >= 2.0 * dt * w + allowance else wind
    spacing = float(mission.swarm.formation.spacing_m)
    need = 2.0 * r_p + m + 2.0 * dt * w + allowance
    if spacing < need - 1e-9:
        gusty = f" + r_s - r_p {allowance:g} m" if allowance else ""
        raise MissionError(
            f"these conditions need a start spacing of at least {need:.3f} m (2 r_p {2 * r_p:g} m + "
            f"{m:.3f} m + 2 x {w:.2f} m/s x dt {dt:g} s{gusty}; {why}), but swarm.formation.spacing_m is "
            f"{spacing:g} m: the start pack would be flown into a conflict",
            source=source, field=field)
    if tube is None:
        if mission.tube.given is not None:
            tube = Tube.from_given(mission.tube.given)
        elif mission.tube.sine is not None:
            tube = Tube.from_sine(mission.tube.sine)
    radius = float(tube.min_radius) if tube is not None else float(mission.tube.min_radius_m)
    need_r = r_p + m + dt * w
    if radius < need_r - 1e-9:
        what = "the tube's narrowest radius" if tube is not None else "tube.min_radius_m"
        raise MissionError(
            f"these conditions need a tube radius of at least {need_r:.3f} m (r_p {r_p:g} m + {m:.3f} m + "
            f"{w:.2f} m/s x dt {dt:g} s; {why}), but {what} is {radius:.3f} m: a disc would be flown "
            "into the wall",
            source=source, field=noise if m >= dt * w else wind)


def check_mission(mission: Mission, source: str = "<mission>") -> None:
    """Raise :class:`MissionError` naming the field if the mission's geometry is invalid."""
    check_conditions(mission, source)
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
