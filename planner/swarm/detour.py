"""Passing a vehicle that stands still in the tube: a side-step in the task tier.

The paper's law has no answer to a vehicle that stops in the middle of the tube (its
agent died and its autopilot holds, or it holds on its own): the inter-vehicle term
pushes the vehicle behind straight back along the line of centres, migration pushes it
straight on, and on that line the two balance -- a saddle the swarm queues behind until
the mission's time limit, however wide the tube is beside the obstacle.

:func:`detour_terms` breaks the symmetry.  For each agent, the nearest *stationary*
vehicle ahead of it along the tube (within ``REACH_M`` of arc length, and in its lane:
laterally closer than ``2 r_s + r_c / 2``) is to be passed on one side.  A side's width
runs from the obstacle's centre to the band the law's wall barrier lets ``xi`` use
(``radius - wall_offset_m``); it is passable if wider than :func:`lane_width_m` (the
safety discs' diameter plus the wall barrier's band).  The agent keeps to its own side if that is
passable (it never crosses in front of the obstacle when it need not), else takes the wider side if passable, else neither (the tube is
too narrow beside it: the agent queues, which is safe, and the daemon ends the mission
with that reason, see :func:`passage_room`).  The term is a lateral velocity towards
the middle of the passing lane, ``k (lateral_target - lateral)`` along the tube normal,
capped at ``v_max / 2``.

It goes into the *task* tier with the leader-follower term, so the law's priority
saturation and discrete safety filter treat it like any wish to move: it can never
push a vehicle into the wall or a neighbour (the filter bounds every approach), it only
chooses where to go around.  The task served after it may not pull against it
(:func:`columba.planner.swarm.kernels.agent_commands`): a vehicle close behind the
obstacle that must cross to its other side circles back first, and a forward pull
added within the speed limit would turn that circling towards the obstacle, a saddle
the vehicle never leaves.  With no stationary vehicle it is exactly zero, so normal
flights are unchanged.

Pure numpy; vectorised over agents x stationary points (a handful of those at most).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # pragma: no cover
    from columba.planner.tube import Projection, Tube


class ControlParams(Protocol):
    """What this module reads of :class:`columba.planner.swarm.control.ControlParams`
    (which calls it: a protocol, not an import, keeps the two free of a cycle)."""

    r_s: float
    r_c: float
    r_d: float
    v_max: float
    wall_offset_m: float

FloatArray = NDArray[np.float64]

DETOUR_GAIN = 2.0  # lateral speed per m of lateral error [1/s]
REACH_M = 2.0  # how far ahead along the tube a stationary vehicle is stepped around [m]
VORTEX_SPEED = 0.5  # circling speed about a stationary vehicle close ahead, as a fraction of v_max


def passing_offset_m(params: ControlParams) -> float:
    """Smallest lateral distance between the centres of a passing vehicle and a
    stationary one: their safety discs touch [m]."""
    return 2.0 * params.r_s




class Room(NamedTuple):
    """The tube beside one stationary vehicle: the width from its centre to the band
    the wall barrier lets ``xi`` use (``radius - wall_offset_m``), on each side."""

    left_m: float  # on the tube normal's side [m]
    right_m: float  # on the other side [m]
    need_m: float  # passable: a side at least this wide (:func:`lane_width_m`) [m]

    @property
    def passable(self) -> bool:
        return max(self.left_m, self.right_m) >= self.need_m


PASS_MARGIN_M = 0.2  # what the flown stack needs beyond the offline model [m]


def lane_width_m(params: ControlParams) -> float:
    """How wide a side must be to pass in [m]: the safety discs' diameter ``2 r_s`` plus
    the wall barrier's band ``r_d``, plus ``PASS_MARGIN_M`` (the loopback stack, with its
    telemetry and state latencies, did not pass a lane of 2 r_s + r_d + 0.02 m that the
    offline model passes).  Narrower lanes squeeze the passing ``xi`` between
    the pair barrier and the wall barrier, both stiff there, and a command held for a
    control period chatters between them without progress (measured on the sine tube:
    a lane of 2 r_s + 0.43 m was not passed in 120 s, one of 2 r_s + 0.66 m was)."""
    return passing_offset_m(params) + params.r_d + PASS_MARGIN_M


def _widths(lateral: FloatArray, radius: FloatArray, params: ControlParams) -> tuple[FloatArray, FloatArray]:
    band = radius - params.wall_offset_m
    return band - lateral, band + lateral


def passage_room(tube: Tube, points: FloatArray, params: ControlParams) -> list[Room]:
    """For each stationary point [m; (S, 2)]: how much room the tube leaves beside it."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return []
    proj = tube.project(pts)
    left, right = _widths(proj.lateral, proj.radius, params)
    need = lane_width_m(params)
    return [Room(float(a), float(b), need) for a, b in zip(left, right)]


def detour_terms(
    xi: FloatArray, proj: Projection, done: NDArray[np.bool_], stationary: FloatArray, tube: Tube,
    params: ControlParams,
) -> FloatArray:
    """Each agent's side-step [m/s; (N, 2)] around the stationary points (module docstring).

    ``xi`` [m; (N, 2)] and ``proj`` (its projection) are the agents'; ``done`` marks
    agents past the finishing line (no detour: they only avoid).
    """
    n = xi.shape[0]
    out = np.zeros((n, 2))
    st = np.asarray(stationary, dtype=float).reshape(-1, 2)
    if len(st) == 0 or n == 0:
        return out
    sp = tube.project(st)
    pair = passing_offset_m(params)
    need = lane_width_m(params)
    ds = sp.along[None, :] - proj.along[:, None]  # (N, S) arc length ahead
    # the agent's own position as a stationary point (a holding agent's own report) is skipped
    own = np.linalg.norm(st[None, :, :] - xi[:, None, :], axis=2) < 1e-6
    dlat = proj.lateral[:, None] - sp.lateral[None, :]
    ahead = (ds > -params.r_s) & (ds < REACH_M) & (np.abs(dlat) < pair + 0.5 * params.r_c) & ~own & ~done[:, None]
    if not np.any(ahead):
        return out
    left, right = _widths(sp.lateral, sp.radius, params)  # (S,)
    for i in np.flatnonzero(ahead.any(axis=1)):
        cand = np.flatnonzero(ahead[i])
        k = cand[np.argmin(ds[i, cand])]  # the nearest ahead
        width = {1.0: float(left[k]), -1.0: float(right[k])}
        wider = 1.0 if width[1.0] >= width[-1.0] else -1.0
        mine = 1.0 if dlat[i, k] > 0 else -1.0 if dlat[i, k] < 0 else wider
        side = mine if width[mine] >= need else wider
        if width[side] < need:
            continue  # no room on either side: queue (safe); the daemon says why
        # the middle of the lane between the obstacle's safety disc and the band's edge
        target = sp.lateral[k] + side * 0.5 * (pair + width[side])
        speed = float(np.clip(DETOUR_GAIN * (target - proj.lateral[i]), -0.5 * params.v_max, 0.5 * params.v_max))
        out[i] = speed * proj.normal[i]
        # Around the obstacle rather than towards its lane: a vehicle close behind it
        # that must reach the other side cannot move sideways (that approaches the
        # obstacle, which the safety filter forbids at a small gap), but it can circle
        # it at constant distance: the tangent of the circle about the obstacle that
        # turns towards the chosen side (and, once beside it, forwards).
        r = xi[i] - st[k]
        dist = float(np.hypot(r[0], r[1]))
        reach = pair + params.r_c
        if ds[i, k] > 0.0 and 0.0 < dist < reach:
            rx, ry = r / dist
            circ = np.array([ry, -rx]) if side > 0 else np.array([-ry, rx])  # (-90 deg) or (+90 deg) turn
            fade = min(1.0, 2.0 * (reach - dist) / params.r_c)
            out[i] += VORTEX_SPEED * params.v_max * fade * circ
    return out
