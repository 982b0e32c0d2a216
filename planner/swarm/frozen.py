"""Offline: a swarm in which one vehicle's agent freezes mid-flight, flown as the agents fly.

The e2e flight (``tests/e2e/test_lost_vehicles.py``, SIGSTOP on one agent process) in
a few hundred milliseconds of CPU, so that the case can be run by the hundred:

* every agent publishes its state (filtered position, velocity, position, the command it
  sent) each control period; the others hear it one period later, in a
  :class:`~columba.planner.swarm.neighbours.HeardTable`, and each runs the law from its
  own view of that table (:func:`~columba.planner.swarm.neighbours.heard_view`,
  :func:`~columba.planner.swarm.control.local_commands`, the hierarchy rebuilt without
  the vehicles the view calls lost), exactly what :func:`columba.gcs.agent.agent.step_commands`
  does;
* at ``freeze_at_s`` the victim's agent stops: no more states (its liveliness token
  lives on, as a stopped process's does for the Zenoh lease), and its vehicle flies the
  last setpoint it was sent for ``coast_s`` (the offboard-loss failsafe COM_OF_LOSS_T:
  0.5 s as the agents set it, 1 s PX4's default), then brakes to a hold (a zero command
  under the vehicle model); the others' model of a silent vehicle assumes the same.

Judged on the true positions, every physics step: the smallest distance from the victim
to any other vehicle after the freeze, and the smallest between any two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from columba.planner.swarm.control import ControlParams, local_commands
from columba.planner.swarm.dynamics import filtered_position, step
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.neighbours import COAST_S, HeardTable, degraded, heard_view
from columba.planner.tube import Tube

FloatArray = NDArray[np.float64]

STALE_AFTER_S = 0.5  # the agents' --stale-after


@dataclass(frozen=True)
class FrozenRun:
    victim: int
    freeze_at_s: float
    victim_min_m: float  # smallest distance from the victim to any other vehicle after the freeze [m]
    min_separation_m: float  # smallest distance between any two vehicles, the whole run [m]
    passed: int  # vehicles other than the victim past the finishing line
    elapsed_s: float


def fly_with_frozen_agent(
    tube: Tube,
    params: ControlParams,
    hierarchy: Hierarchy,
    starts: FloatArray,
    victim: int,
    freeze_at_s: float,
    *,
    limit_s: float = 40.0,
    substeps: int = 5,
    after_s: float = 6.0,
    coast_s: float = COAST_S,
) -> FrozenRun:
    """Fly ``starts`` [m; (N, 2)] (vehicle ``i`` = row ``i - 1``) through ``tube`` under
    ``params``; ``victim``'s agent freezes at ``freeze_at_s`` [s].  Stops when every other
    vehicle has passed the finish, ``after_s`` after the freeze at the latest (the
    victim's neighbours have got past it or not by then), or at ``limit_s``."""
    n = len(starts)
    ids = np.arange(1, n + 1)
    table = HeardTable(max_sysid=n)
    for i in ids:
        table.set_alive(int(i), True)
    p = np.asarray(starts, dtype=float).copy()
    v = np.zeros_like(p)
    cmd = np.zeros_like(p)
    dt, gain_l = params.dt, params.gain_l
    others = ids != victim
    victim_row = victim - 1
    victim_cmd = np.zeros(2)
    victim_min = np.inf
    min_sep = np.inf
    t = 0.0
    finished = np.zeros(n, dtype=bool)
    rebuilt: dict[frozenset[int], Hierarchy] = {}
    while t < limit_s:
        frozen = t >= freeze_at_s
        xi = filtered_position(p, v, gain_l)
        proj = tube.project(xi)
        finished |= proj.past_finish
        # the states heard now were published one period ago (and carry that stamp)
        view = heard_view(table, ids, starts, t, stale_after_s=STALE_AFTER_S, coast_s=coast_s, gain_l=gain_l)
        lost = view.lost
        h = rebuilt.get(lost)
        if h is None:
            h = rebuilt[lost] = hierarchy.without_all(lost) if lost else hierarchy
        rows = np.flatnonzero(others | ~frozen)
        owner: list[int] = []
        lead_rows: list[int] = []
        for r, k in enumerate(rows):
            me = int(ids[k])
            for le in h.leaders.get(me, ()):
                if le not in lost:
                    owner.append(r)
                    lead_rows.append(le - 1)
        law = degraded(params, dt, view.max_fresh_age_s)
        cmds = local_commands(
            xi[rows], v[rows], tube, law, agent_ids=ids[rows], sources_xi=view.points, sources_id=view.point_ids, sources_v=view.point_v,
            leader_owner=np.array(owner, dtype=np.intp), leaders_xi=view.xi_now[lead_rows],
            leaders_v=table.v[np.array(lead_rows, dtype=np.intp) + 1], finished=finished[rows],
            stationary_xi=view.stationary,
        )
        cmd[rows] = cmds
        if frozen:  # its vehicle flies the last setpoint, then brakes (PX4 hold)
            cmd[victim_row] = victim_cmd if t < freeze_at_s + coast_s else 0.0
        else:
            victim_cmd = cmd[victim_row].copy()
        for k in rows:  # published now, heard by the others from the next period on
            if frozen and k == victim_row:
                continue
            i = int(ids[k])
            table.record(i, t, xi=xi[k], v=v[k], p=p[k], v_cmd=cmd[k], along=float(proj.along[k]),
                         offboard=True, finished=bool(finished[k]))
        for _ in range(substeps):
            p, v = step(p, v, cmd, gain_l, params.v_max, dt / substeps, None)
            d = np.linalg.norm(p[:, None] - p[None], axis=2)
            np.fill_diagonal(d, np.inf)
            min_sep = min(min_sep, float(d.min()))
            if frozen:
                victim_min = min(victim_min, float(d[victim_row].min()))
        t += dt
        if frozen and (np.all(finished[others]) or t > freeze_at_s + after_s):
            break
    return FrozenRun(victim=victim, freeze_at_s=freeze_at_s, victim_min_m=victim_min, min_separation_m=min_sep,
                     passed=int(np.sum(finished[others])), elapsed_s=t)
