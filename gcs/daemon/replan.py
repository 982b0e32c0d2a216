"""Replanning in flight, the pure part: a changed mission -> the tube the swarm switches to.

Three kinds of update change a mission while it flies (``columba mission obstacle add``,
``columba mission goal``, ``columba mission update FILE``); each gives a new mission text
under the same id (:func:`add_obstacle`, :func:`move_goal`, :func:`new_file`), validated
as an upload is (size and counts, schema, then the geometry that still matters: the goal
in the bounds and clear of every obstacle, each new obstacle's centre inside the bounds,
finite numbers) -- an invalid one is a :class:`~columba.planner.mission.schema.MissionError`
naming the field, and the flying mission is not touched.

The new tube (:func:`swarm_prefix`, then
:func:`columba.planner.path.planning.plan_tube_from`) starts around the vehicles where the
daemon's own monitor has them, not at the mission's start:

* the *prefix*: the current tube's centre line from :data:`BEHIND_M` behind the rearmost
  vehicle not yet past the finishing line to :data:`AHEAD_M` ahead of the foremost, cut
  where it comes within ``tube.min_radius_m`` of an obstacle (of the new mission: a new
  obstacle on the tube ends the prefix before it); of the clear stretches, the one holding
  most vehicles;
* from the prefix's end, the mission's planner (its algorithm, seed and clearance) to the
  goal, and one tube fitted around the whole polyline (radius = the true clearance capped
  at ``tube.max_radius_m``, as every planned tube).

This is the blend from the old tube to the new: where the swarm is, the new tube *is* the
old one (the same centre line, within the B-spline's millimetres, and the same radius
unless a new obstacle is near), so an agent that switches mid-step keeps flying the same
law on the same walls and only meets the new route ahead, where the centre line turns
off smoothly (the fitted corner).  A vehicle whose disc is not inside the new tube (a new
obstacle's clearance reaching over it, or a vehicle ahead of a cut prefix) is listed in
``hold``: its agent holds first, then steps back in (:mod:`columba.gcs.agent.agent`).

No clear stretch of the current tube around the swarm, or no route from its end at the
clearance (:class:`NoRoute`): the update leaves no route.  The daemon then holds the swarm
and ends the mission ``failed`` with the reason; the previous plan stays stored and current.

Pure: no clock, no Zenoh, no store.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from columba.planner.mission.schema import Mission, MissionError

if TYPE_CHECKING:  # pragma: no cover
    from columba.planner.mission.geometry import Obstacles
    from columba.planner.mission.schema import UploadLimits
    from columba.planner.tube import Tube

BEHIND_M = 1.0  # the new tube begins this far behind the rearmost vehicle [m of the old tube]
AHEAD_M = 2.0  # ... and follows the old centre line this far ahead of the foremost [m]
SAMPLE_M = 0.1  # the old centre line is checked for clearance at this spacing [m]
PREFIX_STEP_M = 0.5  # the prefix polyline's point spacing [m]
# A prefix point must keep tube.min_radius_m from every obstacle, no more: a planned tube's
# centre line keeps exactly that (plus the fit's 1 mm repair) where it passes obstacles,
# and a margin here cut the prefix at every tight passage of the current tube (a 20-vehicle
# benchmark flight: the leaders left outside the new tube by 3 m)
CLEAR_MARGIN_M = 0.0

KINDS = ("obstacle", "goal", "mission")
#: A replan in flight plans with the exact planner (the shortest path at the clearance,
#: deterministic, a few ms with dozens of obstacles; the mission's population planner
#: would take its whole evaluation budget, 75 ms on Table 2, while the swarm flies on)
REPLAN_ALGORITHM = "exact"


class NoRoute(Exception):
    """The update leaves no route at the clearance from where the swarm is (a valid update)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Update:
    """A validated change of the current mission: its new text and what changed."""

    kind: str  # obstacle | goal | mission
    text: str  # the new mission text (TOML) under the same id
    mission: Mission
    detail: dict[str, Any] = field(default_factory=dict)


# ------------------------------------------------------------------ the mission text
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def _inline(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value) if isinstance(value, float) else str(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string (JSON escapes are TOML's)
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_inline(v)}" for k, v in value.items()) + " }"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_inline(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to a mission file")


def dumps_toml(data: dict[str, Any], header: str = "") -> str:
    """A mission's data (plain TOML values) as TOML text: tables as ``[a.b]`` sections,
    arrays of tables inline."""
    lines = [f"# {line}" for line in header.splitlines()]

    def table(path: list[str], body: dict[str, Any]) -> None:
        plain = {k: v for k, v in body.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in body.items() if isinstance(v, dict)}
        if path and (plain or not subs):
            lines.append("")
            lines.append("[" + ".".join(_key(p) for p in path) + "]")
        for k, v in plain.items():
            lines.append(f"{_key(k)} = {_inline(v)}")
        for k, v in subs.items():
            table([*path, k], v)

    table([], data)
    return "\n".join(lines) + "\n"


def _load(text: str, source: str, limits: "UploadLimits | None") -> Mission:
    """Size and counts, then the schema (the geometry that matters in flight: :func:`check_update`)."""
    from columba.planner.mission.schema import DEFAULT_LIMITS, loads_mission

    return loads_mission(text, source, limits or DEFAULT_LIMITS)


def _finite(values: tuple[float, ...], what: str, source: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise MissionError(f"must be numbers, got {list(values)!r}", source=source, field=what) from None
    if not all(math.isfinite(v) for v in out):
        raise MissionError(f"must be finite numbers, got {list(out)!r}", source=source, field=what)
    return out


def check_update(mission: Mission, source: str) -> None:
    """The geometry an update must have whatever the swarm does: a planned tube, a goal in
    the bounds and clear of every obstacle by ``tube.min_radius_m``, non-degenerate
    polygons (the route itself is judged from where the swarm is: :class:`NoRoute`)."""
    from columba.planner.mission.feasibility import _polygon_area
    from columba.planner.mission.geometry import Obstacles

    if mission.tube.given is not None or mission.tube.sine is not None:
        raise MissionError("the mission gives its tube (tube.given / tube.sine): only a planned tube is replanned",
                           source=source, field="tube")
    env = mission.environment
    for i, poly in enumerate(env.polygons):
        if abs(_polygon_area(np.asarray(poly.vertices, dtype=float))) < 1e-12:
            raise MissionError("polygon has zero area", source=source, field=f"environment.polygons[{i}]")
    goal = mission.route.goal
    if not env.contains(goal):
        raise MissionError(f"{tuple(goal)} is outside environment.bounds {tuple(env.bounds)}", source=source,
                           field="route.goal")
    obstacles = Obstacles.from_environment(env)
    if obstacles.count:
        d, which = obstacles.nearest(np.asarray(goal, dtype=float))
        name = obstacles.describe(int(which[0]))
        if d[0] <= 0.0:
            raise MissionError(f"{tuple(goal)} is inside {name}", source=source, field="route.goal")
        if d[0] < mission.tube.min_radius_m:
            raise MissionError(f"{tuple(goal)} is {d[0]:.3f} m from {name}, closer than tube.min_radius_m = "
                               f"{mission.tube.min_radius_m:g} m", source=source, field="route.goal")


def add_obstacle(text: str, source: str, x: float, y: float, radius: float,
                 limits: "UploadLimits | None" = None) -> Update:
    """The current mission (``text``) with a disc obstacle more; its centre must be
    inside the bounds and its radius positive (field ``obstacle``)."""
    x, y, radius = _finite((x, y, radius), "obstacle", source)
    if radius <= 0.0:
        raise MissionError(f"radius must be positive, got {radius!r}", source=source, field="obstacle")
    data = tomllib.loads(text)
    env = data.setdefault("environment", {})
    bounds = env.get("bounds")
    if bounds is not None and len(bounds) == 4 and not (bounds[0] <= x <= bounds[1] and bounds[2] <= y <= bounds[3]):
        raise MissionError(f"centre ({x:g}, {y:g}) is outside environment.bounds {tuple(bounds)}", source=source,
                           field="obstacle")
    env.setdefault("obstacles", []).append({"center": [x, y], "radius": radius})
    new = dumps_toml(data, f"{data.get('id', '')}: obstacle ({x:g}, {y:g}) r {radius:g} m added in flight")
    mission = _load(new, source, limits)
    check_update(mission, source)
    return Update("obstacle", new, mission, {"obstacle": [x, y, radius]})


def move_goal(text: str, source: str, x: float, y: float, limits: "UploadLimits | None" = None) -> Update:
    """The current mission with its goal at (x, y) (field ``route.goal``)."""
    x, y = _finite((x, y), "route.goal", source)
    data = tomllib.loads(text)
    data.setdefault("route", {})["goal"] = [x, y]
    new = dumps_toml(data, f"{data.get('id', '')}: goal moved to ({x:g}, {y:g}) in flight")
    try:
        mission = _load(new, source, limits)
    except MissionError as err:
        raise MissionError(err.reason, source=source, field=err.field or "route.goal") from None
    check_update(mission, source)
    return Update("goal", new, mission, {"goal": [x, y]})


def new_file(text: str, source: str, current: Mission, limits: "UploadLimits | None" = None) -> Update:
    """A new mission file for the flying mission: the same id, swarm size and anchor."""
    mission = _load(text, source, limits)
    if mission.id != current.id:
        raise MissionError(f"{mission.id!r} is not the flying mission {current.id!r} (an update keeps the id)",
                           source=source, field="id")
    if mission.swarm.count != current.swarm.count:
        raise MissionError(f"{mission.swarm.count}: an update keeps the swarm ({current.swarm.count} vehicles)",
                           source=source, field="swarm.count")
    if mission.environment.anchor != current.environment.anchor:
        raise MissionError("an update keeps the plane's anchor (every vehicle's frame hangs on it)", source=source,
                           field="environment.anchor")
    check_update(mission, source)
    return Update("mission", text, mission, {"source": source})


# ------------------------------------------------------------------ the new tube
def swarm_prefix(tube: "Tube", obstacles: "Obstacles", clearance_m: float,
                 along_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The stretch of ``tube`` the new tube begins along (see the module docstring):
    ``(polyline [m; (K, 2)], tube's radius there [m; (K,)], s0, s1)`` in arc length of
    ``tube``; ``along_m``: the arc lengths of the vehicles not yet past the finishing
    line.  Raises :class:`NoRoute`."""
    along = np.asarray(along_m, dtype=float)
    lo = max(0.0, float(along.min()) - BEHIND_M)
    hi = min(tube.length, float(along.max()) + AHEAD_M)
    n = max(2, int(math.ceil((hi - lo) / SAMPLE_M)) + 1)
    s = np.linspace(lo, hi, n)
    clear = obstacles.distance(tube.point_at(s)) >= clearance_m + CLEAR_MARGIN_M if obstacles.count \
        else np.ones(n, dtype=bool)
    runs: list[tuple[int, int]] = []
    k = 0
    while k < n:
        if not clear[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and clear[j + 1]:
            j += 1
        runs.append((k, j))
        k = j + 1
    if not runs:
        raise NoRoute(f"every point of the current tube around the swarm (s = {lo:.1f} to {hi:.1f} m) is within "
                      f"tube.min_radius_m = {clearance_m:g} m of an obstacle: no new tube can start there")

    def holds(run: tuple[int, int]) -> tuple[int, float]:
        a, b = s[run[0]], s[run[1]]
        return int(np.count_nonzero((along >= a) & (along <= b))), b - a

    a, b = max(runs, key=holds)
    s0, s1 = float(s[a]), float(s[b])
    if s1 - s0 < 1e-6:
        ks = np.array([s0])
    else:
        ks = np.append(np.arange(s0, s1, PREFIX_STEP_M), s1)
        if ks.shape[0] > 2 and ks[-1] - ks[-2] < 0.25 * PREFIX_STEP_M:
            ks = np.delete(ks, -2)
    return tube.point_at(ks), tube.radius_at(ks), s0, s1


def outside(tube: "Tube", positions: dict[int, tuple[float, float]], r_p: float) -> list[int]:
    """The vehicles (of ``positions``) whose disc of radius ``r_p`` is not inside ``tube``."""
    from scipy.spatial import cKDTree

    if not positions:
        return []
    ids = sorted(positions)
    # the nearest centre-line sample (every 2 cm) is the projection to within a
    # millimetre, and costs nothing next to the tube's projection grid (30 ms to build)
    d, k = cKDTree(tube.centerline).query(np.array([positions[i] for i in ids], dtype=float))
    bd = tube.radius[k] - d
    return [i for i, gap in zip(ids, bd.tolist()) if gap < r_p]


REJOIN_CLEARANCE_M = 0.1  # a way back keeps this much beyond r_p from every obstacle [m]
REJOIN_CANDIDATES = 400  # the nearest centre-line points tried for a way back


def rejoin_points(tube: "Tube", obstacles: "Obstacles", stops: dict[int, tuple[float, float]], r_p: float,
                  bounds: tuple[float, float, float, float] | None = None) -> dict[int, tuple[float, float] | None]:
    """For each vehicle of ``stops`` (where it comes to rest when it holds now: p + v / l
    [m; plane]), the nearest point of ``tube``'s centre line it can reach in a straight
    line keeping ``r_p + REJOIN_CLEARANCE_M`` from every obstacle (or, for one already
    nearer, never coming nearer than it is), inside ``bounds``;
    None if none of the nearest ``REJOIN_CANDIDATES`` is (it then holds where it is)."""
    out: dict[int, tuple[float, float] | None] = {}
    c = tube.centerline[tube.radius >= r_p + 0.05]
    if c.shape[0] == 0:
        return {i: None for i in stops}
    if bounds is not None:
        inside = (c[:, 0] >= bounds[0]) & (c[:, 0] <= bounds[1]) & (c[:, 1] >= bounds[2]) & (c[:, 1] <= bounds[3])
        c = c[inside]
    for sysid, stop in stops.items():
        p = np.asarray(stop, dtype=float)
        d = np.hypot(*(c - p).T)
        order = np.argsort(d)[:REJOIN_CANDIDATES]
        cand = c[order]
        if obstacles.count:  # never nearer an obstacle than the vehicle already is (or r_p + the margin)
            need = min(r_p + REJOIN_CLEARANCE_M, float(obstacles.distance(p)[0])) - 1e-6
            clear = obstacles.segment_clearance(np.broadcast_to(p, cand.shape), cand) >= need
        else:
            clear = np.ones(len(cand), dtype=bool)
        ok = np.flatnonzero(clear)
        out[sysid] = (float(cand[ok[0], 0]), float(cand[ok[0], 1])) if ok.size else None
    return out
