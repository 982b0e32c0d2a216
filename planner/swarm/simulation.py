"""Offline, vectorised simulation of a swarm passing through a virtual tube.

One run: the vehicles start packed in the tube's start terminal
(:func:`columba.planner.swarm.formation.start_positions`), the controller (``pigeon`` or the
``flocking`` baseline) computes every vehicle's command once per control period
``params.dt`` and holds it (zero-order hold, as a 20 Hz agent does), the vehicle model
:func:`columba.planner.swarm.dynamics.step` advances all vehicles in physics steps of at most
``physics_dt`` (default 10 ms; exact for a held command), and the
:class:`~columba.planner.swarm.metrics.PassageRecorder` observes every physics step.  The run ends
when every vehicle has passed the finishing line or at ``params.time_limit_s``.

``latency_s`` models telemetry delay for the pigeon controller: each agent uses its
own state fresh but the other vehicles' states (neighbours and leaders) as they were
``latency_s`` ago (rounded to physics steps), sampled at its control tick, and -- like
the distributed agent with timestamped states -- extrapolated by their velocity over
that age unless ``extrapolate=False``.

``field`` (:class:`columba.planner.swarm.field.FieldSpec`) flies the swarm in a field
day's conditions, the same models as ``columba sim spawn``: the physics moves the true
state under the wind (a disturbance velocity in the vehicle model) with each vehicle's
own gain and speed limit (the spread); the controller sees the *measured* state (noise
and bias, ``xi = p_meas + v_meas / l`` with the nominal ``l``, as an agent computes it),
measured every physics step.  A vehicle in a dropout keeps its last measurement, carried
forward on the commands it sent since (``xi' = v_c``, as an agent carries its own
sample), for itself and for the others; one whose measurement is older than
``own_timeout_s`` (0.15 s, the agent's) is commanded zero, as the agent does without
fresh telemetry.  The metrics judge the true positions.

A mission whose declared ``[conditions]`` cannot be flown safely is refused
(:func:`columba.planner.swarm.conditions.check_conditions`); otherwise the law flies
with the margins they need (:meth:`ControlParams.for_mission`).

Pure: no clocks, no printing; the same inputs give the same result.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.mission.geometry import Obstacles
from columba.planner.mission.schema import FormationSpec
from columba.planner.swarm.conditions import check_conditions
from columba.planner.swarm.control import ControlParams, leader_edges, pigeon_commands
from columba.planner.swarm.dynamics import filtered_position, step
from columba.planner.swarm.field import CALM, Field, FieldSpec
from columba.planner.swarm.flocking import FlockingParams, flocking_commands
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.metrics import PassageRecorder
from columba.planner.tube import Tube

if TYPE_CHECKING:  # pragma: no cover
    from columba.planner.mission.schema import Mission

FloatArray = NDArray[np.float64]
Controller = Literal["pigeon", "flocking"]


@dataclass(frozen=True, eq=False)
class SimResult:
    """One simulated passage.

    Attributes:
        controller: ``pigeon`` or ``flocking``.
        ids: sysid of each vehicle (row order of the arrays).
        tube, hierarchy, params: what was flown.
        seed: the start-jitter seed used.
        times_s: sample times [s; (T,)] (every control period, plus the last step).
        positions: [m; (T, N, 2)]; velocities [m/s; (T, N, 2)].
        series_time_s: every physics step [s; (S,)] with the minimum pairwise
            distance [m] and minimum boundary clearance [m] at that step.
        metrics: :meth:`columba.planner.swarm.metrics.PassageRecorder.summary`.
    """

    controller: str
    ids: tuple[int, ...]
    tube: Tube
    hierarchy: Hierarchy
    params: ControlParams
    flocking: FlockingParams | None
    seed: int | None
    latency_s: float
    field: FieldSpec
    times_s: FloatArray
    positions: FloatArray
    velocities: FloatArray
    series_time_s: FloatArray
    min_separation_series_m: FloatArray
    min_boundary_series_m: FloatArray
    metrics: dict[str, Any]

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def completed(self) -> bool:
        return bool(self.metrics["completed"])

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary: the metrics plus what was flown."""
        return {
            "controller": self.controller,
            **self.metrics,
            "seed": self.seed,
            "latency_s": self.latency_s,
            "field": self.field.to_dict() if self.field.active else None,
            "control_period_s": self.params.dt,
            "tube_length_m": self.tube.length,
            "tube_min_radius_m": self.tube.min_radius,
            "params": self.params.to_dict(),
            "flocking_params": self.flocking.to_dict() if self.flocking else None,
        }


def mission_tube(mission: "Mission") -> Tube:
    """The tube a mission flies through: planned, or given / sinusoidal outright."""
    from columba.planner.path.planning import plan_mission

    return plan_mission(mission).tube


def simulate(
    mission: "Mission | None" = None,
    *,
    tube: Tube | None = None,
    count: int | None = None,
    ids: ArrayLike | None = None,
    hierarchy: Hierarchy | None = None,
    params: ControlParams | None = None,
    formation: FormationSpec | None = None,
    start: ArrayLike | None = None,
    controller: Controller | None = None,
    flocking: FlockingParams | None = None,
    seed: int | None = None,
    latency_s: float = 0.0,
    extrapolate: bool = True,
    own_latency_s: float = 0.0,
    a_max: float | None = None,
    physics_dt: float | None = None,
    time_limit_s: float | None = None,
    record: bool = True,
    obstacles: Obstacles | None = None,
    field: FieldSpec | None = None,
    own_timeout_s: float = 0.15,
) -> SimResult:
    """Simulate one passage.  Every argument left out comes from ``mission`` (or, with
    no mission, from Columba's defaults: 10 vehicles, automatic hierarchy, grid
    formation).

    Args:
        seed: start-jitter seed (overrides ``formation.seed``).
        latency_s: age of the neighbour/leader states the pigeon agents use [s].
        extrapolate: agents move those states on by their velocity over their age
            (as the distributed agent does with timestamped states); False = use them
            as they are.
        own_latency_s: age of each agent's own state when it computes its command [s]
            (telemetry delay; used as it is, like the MAVLink agent does).
        a_max: acceleration limit of the vehicles [m/s^2] (the MAVLink simulator has
            one); None = the paper's model exactly.
        physics_dt: largest physics / metrics step [s] (default min(dt, 10 ms)).
        record: keep trajectories (False for benchmarks: only metrics and series).
        obstacles: what the disc-to-obstacle metrics measure against (default: the
            mission's environment; none without a mission).
        field: sensor noise, dropouts, wind and vehicle spread (see the module
            docstring); None = calm, the paper's perfect conditions.
        own_timeout_s: with ``field``: a vehicle whose own measurement is older than
            this (a dropout) is commanded zero.
    """
    if mission is not None:
        if obstacles is None:
            obstacles = Obstacles.from_environment(mission.environment)
        tube = mission_tube(mission) if tube is None else tube
        count = mission.swarm.count if count is None and ids is None else count
        check_conditions(mission, mission.id, tube)
        params = ControlParams.for_mission(mission) if params is None else params
        formation = mission.swarm.formation if formation is None else formation
        controller = mission.controller.kind if controller is None else controller
    if tube is None:
        raise ValueError("simulate needs a mission or a tube")
    if ids is None:
        ids_t = tuple(range(1, (10 if count is None else int(count)) + 1))
    else:
        ids_t = tuple(int(i) for i in np.asarray(ids).ravel())
    n = len(ids_t)
    if hierarchy is None:
        hierarchy = Hierarchy.from_spec(mission.swarm, ids_t) if mission is not None else Hierarchy.auto(ids_t)
    if params is None:
        from columba.planner.swarm.control import DEFAULTS

        params = DEFAULTS
    controller = "pigeon" if controller is None else controller
    if controller not in ("pigeon", "flocking"):
        raise ValueError(f"unknown controller {controller!r} (pigeon or flocking)")
    formation = FormationSpec() if formation is None else formation
    if seed is not None:
        formation = formation.model_copy(update={"seed": int(seed)})
    used_seed = formation.seed if formation.jitter_m > 0 else seed
    if start is None:
        p = start_positions(tube, n, formation)
    else:
        p = np.asarray(start, dtype=float).reshape(n, 2).copy()
    v = np.zeros_like(p)
    if controller == "flocking" and flocking is None:
        # same speed and the same run-out past the finishing line as the pigeon agents
        flocking = FlockingParams(v_flock=params.v_max, v_max=params.v_max, exit_distance_m=params.exit_distance_m)

    limit = params.time_limit_s if time_limit_s is None else float(time_limit_s)
    h_max = min(params.dt, 0.01) if physics_dt is None else min(float(physics_dt), params.dt)
    substeps = max(1, math.ceil(params.dt / h_max - 1e-9))
    h = params.dt / substeps
    delay = int(round(latency_s / h)) if latency_s > 0 else 0
    own_delay = int(round(own_latency_s / h)) if own_latency_s > 0 else 0
    edges = leader_edges(hierarchy, ids_t)
    l = params.gain_l
    field = CALM if field is None else field
    world = Field(field, ids_t, frame="xy") if field.active else None
    # the vehicles' own gain and speed limit (the controller keeps the nominal ones)
    l_true = l * world.gain_factor if world is not None else l
    vmax_true = params.v_max * world.vmax_factor if world is not None else params.v_max
    held_xi = held_v = held_p = None  # the latest measurement, carried forward in a dropout
    age = np.zeros(n)  # [s] of each vehicle's measurement
    cmd = np.zeros((n, 2))

    def measured(dt_meas: float) -> tuple[FloatArray, FloatArray]:
        """What the controllers know of every vehicle now: ``(xi, v)``."""
        nonlocal held_xi, held_v, held_p
        if world is None:
            return filtered_position(p, v, l), v.copy()
        pm, vm = world.measure(p, v, dt_meas)
        xi_m = filtered_position(pm, vm, l)
        if held_xi is None:
            held_xi, held_v, held_p = xi_m, vm, pm
            return held_xi.copy(), held_v.copy()
        out = world.dropped
        held_xi = np.where(out[:, None], held_xi + cmd * dt_meas, xi_m)
        held_p = np.where(out[:, None], held_p + cmd * dt_meas, pm)
        held_v = np.where(out[:, None], held_v, vm)
        age[:] = np.where(out, age + dt_meas, 0.0)
        return held_xi.copy(), held_v.copy()

    recorder = PassageRecorder(tube, ids_t, params.r_p, params.v_max, p.copy(), obstacles)
    history: deque[tuple[FloatArray, FloatArray]] = deque(maxlen=max(delay, own_delay) + 1)
    times: list[float] = []
    pos: list[FloatArray] = []
    vel: list[FloatArray] = []
    s_t: list[float] = []
    s_sep: list[float] = []
    s_bnd: list[float] = []

    def sample(t: float) -> None:
        sep, bnd = recorder.observe(t, p)
        s_t.append(t)
        s_sep.append(sep)
        s_bnd.append(bnd)

    t = 0.0
    tick = 0
    sample(t)
    history.append(measured(0.0))
    while t < limit - 1e-9 and not recorder.completed:
        if record:
            times.append(t)
            pos.append(p.copy())
            vel.append(v.copy())
        if controller == "pigeon":
            xi, v_own = history[-1 - min(own_delay, len(history) - 1)]
            if delay:
                known_xi, known_v = history[-1 - min(delay, len(history) - 1)]
                if extrapolate:
                    # what an agent does with a timestamped state: move it on by its
                    # velocity over its age (xi' = v_c, which v tracks)
                    known_xi = known_xi + known_v * (delay * h)
                cmd = pigeon_commands(xi, v_own, tube, params, hierarchy, ids=ids_t, edges=edges,
                                      known_xi=known_xi, known_v=known_v)
            elif own_delay:
                cmd = pigeon_commands(xi, v_own, tube, params, hierarchy, ids=ids_t, edges=edges,
                                      known_xi=xi, known_v=v_own)
            else:
                cmd = pigeon_commands(xi, v_own, tube, params, hierarchy, ids=ids_t, edges=edges)
        else:
            assert flocking is not None
            if world is None:
                cmd = flocking_commands(p, v, tube, flocking)
            else:
                assert held_p is not None and held_v is not None
                cmd = flocking_commands(held_p, held_v, tube, flocking)
        if world is not None:
            # an agent without fresh own telemetry commands zero
            cmd = np.where((age > own_timeout_s + 1e-9)[:, None], 0.0, cmd)
        for _ in range(substeps):
            p, v = step(p, v, cmd, l_true, vmax_true, h, a_max,
                        disturbance=None if world is None else world.wind(h))
            tick += 1
            t = tick * h
            sample(t)
            history.append(measured(h))
            if recorder.completed:
                break
    if record:
        times.append(t)
        pos.append(p.copy())
        vel.append(v.copy())
    empty = np.empty((0, n, 2))
    return SimResult(
        controller=controller,
        ids=ids_t,
        tube=tube,
        hierarchy=hierarchy,
        params=params,
        flocking=flocking if controller == "flocking" else None,
        seed=used_seed,
        latency_s=float(latency_s),
        field=field,
        times_s=np.array(times),
        positions=np.array(pos) if record else empty,
        velocities=np.array(vel) if record else empty,
        series_time_s=np.array(s_t),
        min_separation_series_m=np.array(s_sep),
        min_boundary_series_m=np.array(s_bnd),
        metrics=recorder.summary(),
    )

