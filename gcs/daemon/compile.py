"""The pure mission compile: mission text -> a validated mission -> the swarm plan message.

:func:`read_mission` validates (schema, then geometry); :func:`compile_mission` plans the
tube, assigns the hierarchy, the start formation and the controller parameters, and
returns the :class:`~columba.gcs.protocol.SwarmPlan` (version 1; the store assigns the
real one) with the upload summary.  No Zenoh, no store, no clock: the caller stamps
``issued_at``.  Every error is a :class:`~columba.planner.mission.schema.MissionError`
naming the field.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from columba.gcs.protocol import MAX_SYSID, ControllerMessage, SwarmPlan, TubeMessage, VehiclePlan
from columba.planner.mission.ids import MAX_NETWORKS, NETWORK_SIZE
from columba.planner.mission.schema import Mission, MissionError

if TYPE_CHECKING:  # pragma: no cover
    from columba.gcs.daemon.replan import Update
    from columba.planner.mission.geometry import Obstacles
    from columba.planner.mission.schema import UploadLimits
    from columba.planner.tube import Tube

_FIELD_PREFIX = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_\[\]]+)*):? (.*)$")


@dataclass(frozen=True)
class Compiled:
    """A compiled mission: the plan message and the numbers the upload reply reports."""

    plan: SwarmPlan
    summary: dict[str, Any]


def as_mission_error(err: Exception, source: str) -> MissionError:
    """A planner ValueError ("swarm.formation: ...") as a MissionError naming the field."""
    if isinstance(err, MissionError):
        return err
    text = str(err).splitlines()[0] if str(err) else type(err).__name__
    match = _FIELD_PREFIX.match(text)
    if match and "." in match.group(1):
        return MissionError(match.group(2), source=source, field=match.group(1))
    return MissionError(text, source=source)


def read_mission(text: str, source: str, limits: "UploadLimits | None" = None) -> Mission:
    """Parse and validate a mission: its size and counts (``limits``, default
    :data:`~columba.planner.mission.schema.DEFAULT_LIMITS`), its schema, then its geometry."""
    from columba.planner.mission.loading import loads_checked_mission
    from columba.planner.mission.schema import DEFAULT_LIMITS

    try:
        return loads_checked_mission(text, source, limits or DEFAULT_LIMITS)
    except MissionError:
        raise
    except ValueError as err:
        raise as_mission_error(err, source) from None


def mission_obstacles(text: str, source: str = "<mission>") -> "Obstacles":
    """The obstacles of a stored mission's text (schema only: it was checked on upload),
    for the safety monitor's disc-to-obstacle figures."""
    from columba.planner.mission.geometry import Obstacles
    from columba.planner.mission.schema import loads_mission

    return Obstacles.from_environment(loads_mission(text, source).environment)


def compile_mission(mission: Mission, source: str, *, issued_at: float) -> Compiled:
    """The CPU-heavy part: tube, hierarchy, formation, controller parameters."""
    from columba.planner.path.planning import PlanningError, plan_mission
    from columba.planner.swarm.conditions import check_conditions
    from columba.planner.swarm.control import ControlParams
    from columba.planner.swarm.formation import start_positions
    from columba.planner.swarm.hierarchy import Hierarchy

    count = mission.swarm.count
    if count > MAX_SYSID:  # 254 a MAVLink network, up to MAX_NETWORKS networks (planner/mission/ids.py)
        raise MissionError(f"at most {MAX_SYSID} vehicles ({MAX_NETWORKS} MAVLink networks of {NETWORK_SIZE}), "
                           f"got {count}", source=source, field="swarm.count")
    try:
        result = plan_mission(mission)
        tube = result.tube
        ids = list(range(1, count + 1))
        hierarchy = Hierarchy.from_spec(mission.swarm, ids=ids)
        starts = start_positions(tube, count, mission.swarm.formation)
        check_conditions(mission, source, tube)  # the declared [conditions] vs the law's margins
        params = ControlParams.for_mission(mission)  # [controller] + the margins of [conditions]
    except MissionError:
        raise
    except PlanningError as err:  # a valid mission no collision-free path was found for
        raise MissionError(f"no collision-free path found: {err}", source=source, field="planner") from None
    except ValueError as err:
        raise as_mission_error(err, source) from None
    vehicles = [
        VehiclePlan(
            sysid=i,
            level=int(hierarchy.level.get(i, 0)),
            leaders=[int(x) for x in hierarchy.leaders.get(i, ())],
            start_xy=(float(starts[k][0]), float(starts[k][1])),
        )
        for k, i in enumerate(ids)
    ]
    plan = SwarmPlan(
        mission_id=mission.id, version=1, issued_at=issued_at, altitude_m=mission.swarm.altitude_m,
        tube=TubeMessage.from_tube(tube), controller=ControllerMessage.from_params(params), vehicles=vehicles,
        anchor=mission.environment.anchor.as_tuple(),
    )

    def num(name: str) -> float | None:
        value = getattr(result, name, None)
        return round(float(value), 4) if value is not None and math.isfinite(float(value)) else None

    summary = {
        "name": mission.name,
        "vehicles": count,
        "altitude_m": mission.swarm.altitude_m,
        "tube_length_m": round(tube.length, 4),
        "min_radius_m": round(tube.min_radius, 4),
        "path_length_m": num("path_length_m"),
        "exact_length_m": num("exact_length_m"),
        "ratio_to_exact": num("ratio_to_exact"),
        "clearance_m": num("clearance_m"),
        "planner": getattr(result, "planner", None),
        "seed": getattr(result, "seed", None),
        "levels": max(hierarchy.level.values(), default=0) + 1,
        "r_p": params.r_p,
    }
    return Compiled(plan, summary)


def compile_replan(update: "Update", old: SwarmPlan, positions: dict[int, tuple[float, float]],
                   along_m: dict[int, float], *, issued_at: float, source: str,
                   old_tube: "Tube | None" = None,
                   stops: dict[int, tuple[float, float]] | None = None) -> Compiled:
    """The plan of a mission changed in flight (:mod:`columba.gcs.daemon.replan`): the tube
    from around the vehicles (``positions`` [m; plane] of every vehicle the monitor sees,
    ``along_m`` the arc lengths on ``old``'s tube of those not past its finishing line)
    to the new goal, the same vehicles, roles and anchor, each vehicle's ``start_xy``
    where it is now; the controller is the new file's (``update`` of kind ``mission``)
    or the flying one.  ``summary["hold"]``: the vehicles whose disc is outside the new
    tube (their agents hold first), each given its ``rejoin_xy``: the nearest centre-line
    point it reaches in a straight line clear of every obstacle from ``stops`` (where it
    comes to rest, p + v / l; default its position).  Raises :class:`MissionError` for what the update
    itself gets wrong and :class:`~columba.gcs.daemon.replan.NoRoute` when it leaves no
    route from where the swarm is.  ``old_tube``: ``old``'s tube already parsed (the daemon's)."""
    import numpy as np

    from columba.gcs.daemon.replan import REPLAN_ALGORITHM, NoRoute, outside, rejoin_points, swarm_prefix
    from columba.planner.mission.feasibility import check_tube_clear
    from columba.planner.mission.geometry import Obstacles
    from columba.planner.path.exact import NoRouteError
    from columba.planner.path.planning import PlanningError, plan_tube_from
    from columba.planner.path.tube_fit import TubeFitError
    from columba.planner.swarm.conditions import check_conditions
    from columba.planner.swarm.control import ControlParams

    mission = update.mission
    if not along_m:
        raise MissionError("every vehicle is past the finishing line: nothing left to replan", source=source,
                           field="mission_id")
    old_tube = old.tube.to_tube() if old_tube is None else old_tube
    obstacles = Obstacles.from_environment(mission.environment)
    clearance = mission.tube.min_radius_m
    prefix, prefix_radius, s0, s1 = swarm_prefix(old_tube, obstacles, clearance, np.array(list(along_m.values())))
    try:
        result = plan_tube_from(mission, prefix, algorithm=REPLAN_ALGORITHM, prefix_radius=prefix_radius)
    except NoRouteError as err:
        raise NoRoute(f"no route from the swarm (the current tube at s = {s1:.1f} m) to the goal keeps "
                      f"tube.min_radius_m = {clearance:g} m from every obstacle ({err})") from None
    except (PlanningError, TubeFitError) as err:
        raise NoRoute(f"no tube from the swarm to the goal: {err}") from None
    except ValueError as err:
        raise as_mission_error(err, source) from None
    tube = result.tube
    try:  # the fit keeps every sample's disc clear by construction; a plan is checked all the same
        check_tube_clear(tube, obstacles, "tube", source)
    except MissionError as err:
        raise NoRoute(f"the tube fitted from the swarm to the goal is not obstacle-free: {err.reason}") from None
    try:
        check_conditions(mission, source, tube)
        params = ControlParams.for_mission(mission) if update.kind == "mission" else old.controller.to_params()
    except MissionError:
        raise
    except ValueError as err:
        raise as_mission_error(err, source) from None
    flying = {i: positions[i] for i in along_m if i in positions}
    stops = {i: (stops or {}).get(i, p) for i, p in flying.items()}
    hold = sorted(set(outside(tube, flying, params.r_p)) | set(outside(tube, stops, params.r_p)))
    ways = rejoin_points(tube, obstacles, {i: stops[i] for i in hold}, params.r_p, mission.environment.bounds)
    vehicles = [vp.model_copy(update={"start_xy": tuple(float(c) for c in positions[vp.sysid]),
                                      "rejoin_xy": ways.get(vp.sysid)})
                if vp.sysid in positions else vp.model_copy(update={"rejoin_xy": None}) for vp in old.vehicles]
    plan = SwarmPlan(
        mission_id=old.mission_id, version=old.version + 1, issued_at=issued_at,
        altitude_m=mission.swarm.altitude_m, tube=TubeMessage.from_tube(tube),
        controller=ControllerMessage.from_params(params), vehicles=vehicles, anchor=old.anchor,
    )
    summary = {
        "name": mission.name,
        "vehicles": len(vehicles),
        "kind": update.kind,
        **update.detail,
        "from_version": old.version,
        "tube_length_m": round(tube.length, 4),
        "min_radius_m": round(tube.min_radius, 4),
        "prefix_m": [round(s0, 3), round(s1, 3)],  # the stretch of the old tube the new one begins along
        "path_length_m": round(float(result.path_length_m), 4),
        "planner": result.planner,
        "hold": hold,
        "no_way_back": [i for i in hold if ways.get(i) is None],  # these hold where they are
        "r_p": params.r_p,
    }
    return Compiled(plan, summary)
