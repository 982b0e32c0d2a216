"""The compiled velocity law (numba): every agent's command, one agent at a time.

* :func:`agent_commands` -- every agent's command ``v_c`` from its own state and the
  points it knows of, one agent at a time: a cell list finds each agent's sources
  within range, and the terms, the priority saturation and the safety filter follow
  :mod:`columba.planner.swarm.control` (whose docstrings are the specification).  The one-agent
  form and the vectorised form of the law both call it, so they cannot drift apart.

Why compiled: the numpy form cost 4.4 ms for 1,000 agents and 57 ms for 10,000 (tens
of array passes over ragged neighbour lists, and a Gauss-Seidel sweep vectorised
over agents that runs as many sweeps as the worst agent needs); the targets are 1 ms
and 10 ms.  ``cache=True`` keeps the machine code next to this file (or in numba's
user cache), so a process pays the compilation once per installation, not per start.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit


class LawParams(NamedTuple):
    """:class:`columba.planner.swarm.control.ControlParams` as the kernel reads them (derived values
    resolved; an option that is off is -1 or inf, see ``ControlParams.kernel_params``)."""

    k1: float
    k2: float
    k3: float
    v_max: float
    r_s: float
    r_c: float
    r_d: float
    pair_offset: float  # distance between filtered positions where the pair barrier blows up [m]
    wall_offset_eff: float  # the wall barrier's offset [m]
    gap_floor: float
    cap3: float  # pair term cap / k3 (inf: none)
    wall_step: float  # -1: off
    dt: float
    gamma: float  # safety filter rate; -1: off
    iterations: int
    latency: float  # latency margin [s]
    wall_offset: float  # the filter's wall offset [m]
    exit_distance: float
    range: float  # neighbour range [m]
    gap_barrier: bool
    priority: bool
    r_p: float  # physical radius [m]: the filter's pair offset towards a neighbour that yields
    pos_margin: float  # position-uncertainty margin per vehicle [m] (0: off)
    disturbance: float  # disturbance-speed bound per vehicle [m/s] (0: off)
    ahead_share: float = 0.5  # the filter's share of a pair's gap for the one behind (0.5: even)
    side_share: float = 0.5  # each one's share for a neighbour neither clearly ahead nor behind
    failsafe_horizon: float = 0.0  # towards any neighbour: close at most its gap beyond 2 r_p over this [s] (0: off)


# The safety filter's cones (``ahead_share``): a neighbour within AHEAD_COS of the agent's
# tangent is clearly ahead, one beyond -BEHIND_COS clearly behind.  Their half-angles
# (25 and 65 degrees) add up to 90: whenever one agent of a pair sees the other clearly
# ahead, the other sees it clearly behind, provided their tangents (and their views of
# each other) differ by less than 40 degrees -- so their shares never add up to more
# than the whole gap.
AHEAD_COS = 0.9063077870366499  # cos 25 deg
BEHIND_COS = 0.42261826174069944  # cos 65 deg

# Two neighbour constraints whose directions are within this of opposite are merged
# into one slab (see the safety filter in :func:`agent_commands`) [deg]
OPPOSED_DEG = 8.0
OPPOSED_COS = math.cos(math.radians(OPPOSED_DEG))

# --------------------------------------------------------------------------- law


@njit(cache=True, nogil=True)
def _barrier(gap: float, band: float, floor: float) -> float:
    """``(1/gap - 1/band)^2`` for ``gap < band``, else 0; the gap clamped to ``floor``."""
    if gap >= band:
        return 0.0
    g = max(gap, floor)
    x = 1.0 / g - 1.0 / band
    return x * x


@njit(cache=True, nogil=True)
def _add_within(bx: float, by: float, ex: float, ey: float, vmax: float):
    """``base + alpha * extra`` with the largest ``alpha in [0, 1]`` keeping the norm
    within ``vmax`` (``base`` already within it; a saturated base takes it all)."""
    uu = ex * ex + ey * ey
    su = bx * ex + by * ey
    ss = bx * bx + by * by
    if ss >= vmax * vmax * (1.0 - 1e-12):
        return bx, by
    if uu > 0.0:
        disc = max(su * su - uu * (ss - vmax * vmax), 0.0)
        root = (-su + math.sqrt(disc)) / uu
    else:
        root = 1.0
    root = min(max(root, 0.0), 1.0)
    return bx + root * ex, by + root * ey


@njit(cache=True, nogil=True)
def _not_against(x: float, y: float, ux: float, uy: float, active: bool):
    along = x * ux + y * uy
    if active and along < 0.0:
        return x - along * ux, y - along * uy
    return x, y


@njit(cache=True, nogil=True)
def _pseudo_angle(x: float, y: float) -> float:
    """A number in (-2, 2] that grows with the angle of the unit vector (x, y) over
    (-pi, pi], as atan2 does, at a fraction of its cost."""
    r = abs(x) + abs(y)
    if r == 0.0:  # coincident points: no direction
        return 0.0
    p = 1.0 - x / r
    return p if y >= 0.0 else -p


@njit(cache=True, nogil=True)
def _cell_list(src: np.ndarray, cell: float):
    """Sources sorted by grid cell (counting sort): origin, shape, starts, order."""
    m = src.shape[0]
    x0 = np.inf
    y0 = np.inf
    x1 = -np.inf
    y1 = -np.inf
    for j in range(m):
        x0 = min(x0, src[j, 0])
        y0 = min(y0, src[j, 1])
        x1 = max(x1, src[j, 0])
        y1 = max(y1, src[j, 1])
    if m == 0:
        x0 = y0 = x1 = y1 = 0.0
    # never more cells than about 4 per source (sources spread far apart: bigger
    # cells; the 3 x 3 search stays exact because a cell is never below the range)
    area = (x1 - x0 + cell) * (y1 - y0 + cell)
    cell = max(cell, math.sqrt(area / (4.0 * m + 16.0)))
    nx = int((x1 - x0) / cell) + 1
    ny = int((y1 - y0) / cell) + 1
    starts, order = _bucket(_cell_keys(src, x0, y0, cell, nx, ny), nx * ny)
    return x0, y0, cell, nx, ny, starts, order


@njit(cache=True, nogil=True)
def _cell_keys(pts: np.ndarray, x0: float, y0: float, cell: float, nx: int, ny: int) -> np.ndarray:
    """The grid cell of every point (clamped to the grid), as ``ix * ny + iy``."""
    key = np.empty(pts.shape[0], dtype=np.int64)
    for i in range(pts.shape[0]):
        kx = min(max(int(math.floor((pts[i, 0] - x0) / cell)), 0), nx - 1)
        ky = min(max(int(math.floor((pts[i, 1] - y0) / cell)), 0), ny - 1)
        key[i] = kx * ny + ky
    return key


@njit(cache=True, nogil=True)
def _bucket(key: np.ndarray, cells: int):
    """Stable counting sort by cell: where each cell starts in ``order`` (``cells + 1``
    entries), and the rows in cell order."""
    count = np.zeros(cells + 1, dtype=np.int64)
    for i in range(key.shape[0]):
        count[key[i] + 1] += 1
    for q in range(cells):
        count[q + 1] += count[q]
    fill = count[:-1].copy()
    order = np.empty(key.shape[0], dtype=np.int64)
    for i in range(key.shape[0]):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return count, order


@njit(cache=True, nogil=True)
def agent_commands(
    xi: np.ndarray,  # (N, 2) own filtered positions [m]
    agent_id: np.ndarray,  # (N,) int64: a source with this id is the agent itself
    along: np.ndarray,  # (N,) projection of xi: extended arc length [m]
    tangent: np.ndarray,  # (N, 2)
    normal: np.ndarray,  # (N, 2)
    lateral: np.ndarray,  # (N,) [m]
    radius: np.ndarray,  # (N,) [m]
    done: np.ndarray,  # (N,) bool: past the finishing line
    follow: np.ndarray,  # (N, 2) leader-follower term, already capped (0 when done) [m/s]
    hold: np.ndarray,  # (N,) bool: holding station (no migration; ``follow`` is the hold pull)
    slope: np.ndarray,  # (N,) dr/ds of the tube's radius at each agent's foot [-]
    side_step: np.ndarray,  # (N, 2) detour around stationary vehicles (planner.swarm.detour) [m/s]
    src: np.ndarray,  # (M, 2) points the agents avoid [m]
    src_id: np.ndarray,  # (M,) int64 owner of each point (-1: nobody's)
    src_v: np.ndarray,  # (M, 2) each point's velocity as known [m/s] (0: standing or unknown)
    t0: np.ndarray,  # (2,) the tube's tangent at the start terminal
    length: float,  # tube length [m]
    lp: "LawParams",
) -> np.ndarray:
    k1, k2, k3, v_max, r_s, r_c, r_d = lp.k1, lp.k2, lp.k3, lp.v_max, lp.r_s, lp.r_c, lp.r_d
    pair_offset, wall_off_eff, gap_floor, cap3 = lp.pair_offset, lp.wall_offset_eff, lp.gap_floor, lp.cap3
    wall_step, dt, gamma, iterations = lp.wall_step, lp.dt, lp.gamma, lp.iterations
    latency, wall_offset, exit_distance, rng = lp.latency, lp.wall_offset, lp.exit_distance, lp.range
    gap_barrier, priority = lp.gap_barrier, lp.priority
    m_p, w_d = lp.pos_margin, lp.disturbance
    # with margins the filter's bounds are shortened by them (never below 0: the zero
    # command stays feasible) and a gap found inside its hold band is reopened actively
    recover = m_p > 0.0 or w_d > 0.0
    n = xi.shape[0]
    out = np.empty((n, 2))
    gx0, gy0, cell, nx, ny, starts, order = _cell_list(src, rng)
    # sources copied in cell order (contiguous per cell), agents visited in cell order:
    # neighbouring agents then read neighbouring memory
    m = src.shape[0]
    sx = np.empty(m)
    sy = np.empty(m)
    sid = np.empty(m, dtype=np.int64)
    svx = np.empty(m)
    svy = np.empty(m)
    for t in range(m):
        sx[t] = src[order[t], 0]
        sy[t] = src[order[t], 1]
        sid[t] = src_id[order[t]]
        svx[t] = src_v[order[t], 0]
        svy[t] = src_v[order[t], 1]
    horizon = lp.failsafe_horizon
    _, visit = _bucket(_cell_keys(xi, gx0, gy0, cell, nx, ny), nx * ny)
    # per-agent scratch: constraints of the safety filter (pairs, then 3 walls)
    cap_k = m + 3
    cu = np.empty((cap_k, 2))
    cb = np.empty(cap_k)
    ckey = np.empty(cap_k)
    idx = np.empty(cap_k, dtype=np.int64)
    rng2 = rng * rng
    for i in visit:
        xx = xi[i, 0]
        xy = xi[i, 1]
        me = agent_id[i]
        active = not done[i]
        # -- migration (continues along the final tangent for exit_distance past the line)
        running = (active or (exit_distance > 0.0 and along[i] < length + exit_distance)) and not hold[i]
        mig_x = k1 * v_max * tangent[i, 0] if running else 0.0
        mig_y = k1 * v_max * tangent[i, 1] if running else 0.0
        rec_x = 0.0  # active recovery (margins on): away from walls and neighbours inside their hold band
        rec_y = 0.0
        # -- tube boundary
        d_left = radius[i] - lateral[i] - wall_off_eff - m_p
        d_right = radius[i] + lateral[i] - wall_off_eff - m_p
        mag = 0.0
        if active:
            mag = k2 * (_barrier(d_right, r_d, gap_floor) - _barrier(d_left, r_d, gap_floor))
        if wall_step > 0.0:
            limit = wall_step * abs(lateral[i]) / dt
            mag = min(max(mag, -limit), limit)
        wall_x = mag * normal[i, 0]
        wall_y = mag * normal[i, 1]
        if recover and active:
            # xi inside r_p + m_p (+ the band the disturbance needs) of a wall: back inwards,
            # served with the wall term (first)
            for side in (1.0, -1.0):
                h = radius[i] - side * lateral[i] - lp.r_p - m_p
                rec = w_d - h / dt
                if rec > 0.0:
                    rec = min(rec, v_max)
                    rec_x -= side * rec * normal[i, 0]
                    rec_y -= side * rec * normal[i, 1]
        if gap_barrier and active:
            rear = k2 * _barrier(along[i] - wall_off_eff - m_p, r_d, gap_floor)
            wall_x += rear * t0[0]
            wall_y += rear * t0[1]
        # -- neighbours within range (cell list), repulsion and filter constraints
        mut_x = 0.0
        mut_y = 0.0
        nk = 0
        cx = int(math.floor((xx - gx0) / cell))
        cy = int(math.floor((xy - gy0) / cell))
        for ax in range(max(cx - 1, 0), min(cx + 2, nx)):
            for ay in range(max(cy - 1, 0), min(cy + 2, ny)):
                q = ax * ny + ay
                for t in range(starts[q], starts[q + 1]):
                    if sid[t] == me and me >= 0:
                        continue
                    rx = xx - sx[t]
                    ry = xy - sy[t]
                    d2 = rx * rx + ry * ry
                    if d2 > rng2:
                        continue
                    dist = math.sqrt(d2)
                    inv = 1.0 / max(dist, 1e-12)
                    if not hold[i] or w_d > 0.0:
                        # the comfort repulsion: not while holding station in still air (a
                        # pack stands denser than 2 r_s; pushed apart and pulled back it
                        # would reach the go spread out, not in its formation); under a
                        # declared disturbance it acts, spreading a pack climbing in gusts
                        pm = k3 * min(_barrier(dist - pair_offset - 2.0 * m_p, r_c, gap_floor), cap3)
                        mut_x += pm * rx * inv
                        mut_y += pm * ry * inv
                    if gamma > 0.0:
                        # a neighbour clearly behind along the tube yields (it keeps 2 r_s
                        # from this one); this agent may come as close as the discs plus
                        # the latency margin allow, so a pack denser than 2 r_s merges
                        # into a narrowing front first instead of jamming
                        off = 2.0 * r_s
                        if rx * tangent[i, 0] + ry * tangent[i, 1] > 0.1 * dist:
                            off = 2.0 * lp.r_p
                        # measured gap less both vehicles' position margins; the disturbance
                        # may close it by w_d dt per vehicle and period on top of the command
                        # this agent's share of the gap: even, or (ahead_share) most of it for
                        # the one behind and the rest for the one ahead, so a stream can follow
                        # at the distance one period at speed needs, not twice it
                        share = lp.side_share
                        ahead = -(rx * tangent[i, 0] + ry * tangent[i, 1]) * inv
                        if ahead >= AHEAD_COS:
                            share = lp.ahead_share
                        elif ahead <= -BEHIND_COS:
                            share = 1.0 - lp.ahead_share
                        bound = share * gamma * max(dist - off - v_max * latency - 2.0 * m_p, 0.0) / dt
                        bound = max(bound - w_d, 0.0)
                        if recover:
                            # the hard limit: the discs plus both margins.  Inside the hold
                            # band 2 dt w_d beyond it the agent moves apart actively (each its
                            # half of the deficit per period, plus the disturbance).  Towards
                            # any neighbour the command may close gamma of the gap beyond the
                            # discs, the margins and the latency allowance (the bound the law
                            # uses towards a neighbour that yields): a vehicle squeezed by a
                            # gust steps towards a neighbour clear of them instead of being
                            # pinned, and no filtered position is let nearer than the law
                            # lets it in calm (|p - xi| = |v| / l needs that allowance)
                            hard = dist - 2.0 * lp.r_p - 2.0 * m_p
                            yielded = share * gamma * max(hard - v_max * latency, 0.0) / dt
                            bound = max(bound, yielded)
                            rec = w_d - hard / (2.0 * dt)
                            if rec > 0.0:
                                rec = min(rec, v_max)
                                rec_x += rec * rx * inv
                                rec_y += rec * ry * inv
                        if horizon > 0.0:
                            # this agent may freeze now (its vehicle then flies this command
                            # for the offboard-loss failsafe and brakes): towards any neighbour
                            # (ahead, or behind for a command that backs), close at most the
                            # gap beyond the discs over that horizon, less what the neighbour
                            # closes itself (no credit for it moving away: it may stop)
                            away = -(svx[t] * rx + svy[t] * ry) * inv  # its speed away from this agent
                            fs = max(min(away, 0.0) + max(dist - 2.0 * lp.r_p - 2.0 * m_p, 0.0) / horizon, 0.0)
                            bound = min(bound, fs)
                        if bound < v_max:  # the others can never bind within v_max
                            cu[nk, 0] = -rx * inv  # towards the neighbour
                            cu[nk, 1] = -ry * inv
                            cb[nk] = bound
                            ckey[nk] = 2.0 * bound / v_max
                            nk += 1
        # -- task and saturation
        task_x = mig_x + follow[i, 0]
        task_y = mig_y + follow[i, 1]
        if priority:
            wn = math.sqrt(wall_x * wall_x + wall_y * wall_y)
            sc = v_max / max(wn, v_max)
            wx = wall_x * sc
            wy = wall_y * sc
            on = wn > 0.0
            ux = wall_x / max(wn, 1e-300)
            uy = wall_y / max(wn, 1e-300)
            ox, oy = wx, wy
            if recover:
                # the recovery is served first: it acts where a disc contact or a wall
                # contact is one disturbance away; the wall barrier fills what it leaves
                rn = math.sqrt(rec_x * rec_x + rec_y * rec_y)
                sc = v_max / max(rn, v_max)
                ox, oy = _add_within(rec_x * sc, rec_y * sc, wall_x * (v_max / max(wn, v_max)),
                                     wall_y * (v_max / max(wn, v_max)), v_max)
            mx, my = _not_against(mut_x, mut_y, ux, uy, on)
            ox, oy = _add_within(ox, oy, mx, my, v_max)
            # the side-step around a stationary vehicle is served after the neighbours and
            # before the task, and may move towards a wall: a lane beside the obstacle is
            # always within the wall barrier's band, and the safety filter bounds the approach
            ox, oy = _add_within(ox, oy, side_step[i, 0], side_step[i, 1], v_max)
            tx, ty = _not_against(task_x, task_y, ux, uy, on)
            # ... and the task may not undo it: served last, a forward pull would still turn
            # a side-step that circles back behind the obstacle (to cross to the passable
            # side) into one towards it, a saddle the vehicle never leaves (measured: the
            # sine tube, a vehicle 0.5 m behind and 0.9 m beside one held in the air with
            # 1.70 m of room on the far side, stuck for the mission's rest)
            sn = math.sqrt(side_step[i, 0] * side_step[i, 0] + side_step[i, 1] * side_step[i, 1])
            tx, ty = _not_against(tx, ty, side_step[i, 0] / max(sn, 1e-300), side_step[i, 1] / max(sn, 1e-300),
                                  sn > 0.0)
            ox, oy = _add_within(ox, oy, tx, ty, v_max)
        else:
            ox = wall_x + rec_x + mut_x + side_step[i, 0] + task_x
            oy = wall_y + rec_y + mut_y + side_step[i, 1] + task_y
            sc = v_max / max(math.sqrt(ox * ox + oy * oy), v_max)
            ox *= sc
            oy *= sc
        # -- discrete safety filter
        if gamma > 0.0:
            if active:
                for side in (1.0, -1.0):  # +1: left wall (outward = +normal), -1: right wall
                    gap = radius[i] - side * lateral[i] - wall_offset
                    # the gap shrinks by moving out (normal) and, where the tube narrows,
                    # by moving on (dr/ds along the tangent): d gap/dt = -(side n - r' t).u
                    wnx = side * normal[i, 0] - slope[i] * tangent[i, 0]
                    wny = side * normal[i, 1] - slope[i] * tangent[i, 1]
                    wnorm = math.sqrt(wnx * wnx + wny * wny)
                    bound = max(gamma * max(gap - m_p, 0.0) / dt / wnorm - w_d, 0.0)
                    if recover:  # the hard limit: xi keeps r_p + m_p from the wall
                        hard = gamma * ((radius[i] - side * lateral[i] - lp.r_p - m_p) / dt - w_d) / wnorm
                        bound = max(bound, hard)
                    if bound < v_max:
                        cu[nk, 0] = wnx / wnorm
                        cu[nk, 1] = wny / wnorm
                        cb[nk] = bound
                        ckey[nk] = 8.0 + 2.0 * bound / v_max
                        nk += 1
                bound = max(gamma * max(along[i] - wall_offset - m_p, 0.0) / dt - w_d, 0.0)
                if bound < v_max:  # the start terminal: towards it = against t0
                    cu[nk, 0] = -t0[0]
                    cu[nk, 1] = -t0[1]
                    cb[nk] = bound
                    ckey[nk] = 8.0 + 2.0 * bound / v_max
                    nk += 1
            # Two neighbours on opposite sides (this agent between them, all three in a
            # line): their half-planes meet in a wedge as wide as the line is bent, and
            # which way it opens -- forwards, or only backwards -- is decided by position
            # noise a few millimetres wide (PX4's 1e-7 degree EKF origin alone), so the
            # sweeps below find no forward motion and the pack jams.  The two become one
            # slab about their mean line: motion along the line's normal stays free.  The
            # approach it allows towards either is at most |u| sin(OPPOSED_DEG / 2), and
            # only while the line stays that straight, which the motion itself ends: at
            # most d w^2 / 2 in all (w = OPPOSED_DEG in radians), 0.5 cm at d = 0.55 m.
            for k in range(nk):
                if ckey[k] >= 8.0:  # the walls and the start terminal keep their own
                    continue
                for j in range(k + 1, nk):
                    if ckey[j] >= 8.0:
                        continue
                    if cu[k, 0] * cu[j, 0] + cu[k, 1] * cu[j, 1] < -OPPOSED_COS:
                        mx = cu[k, 0] - cu[j, 0]
                        my = cu[k, 1] - cu[j, 1]
                        mn = math.sqrt(mx * mx + my * my)
                        cu[k, 0] = mx / mn
                        cu[k, 1] = my / mn
                        cu[j, 0] = -mx / mn
                        cu[j, 1] = -my / mn
            violated = False
            for k in range(nk):
                if ox * cu[k, 0] + oy * cu[k, 1] > cb[k] + 1e-12:
                    violated = True
                    break
            if violated:
                # canonical order (pairs by bound, then the walls; ties by direction), so
                # the result does not depend on the order the neighbours were found in
                for k in range(nk):  # stable insertion sort: a few dozen at most
                    ckey[k] += 1.5e-4 * _pseudo_angle(cu[k, 0], cu[k, 1])
                    q = k
                    while q > 0 and ckey[idx[q - 1]] > ckey[k]:
                        idx[q] = idx[q - 1]
                        q -= 1
                    idx[q] = k
                u0 = ox
                u1 = oy
                for _ in range(iterations):
                    worst = 0.0
                    for q in range(nk):
                        k = idx[q]
                        ex = u0 * cu[k, 0] + u1 * cu[k, 1] - cb[k]
                        if ex > 0.0:
                            u0 -= ex * cu[k, 0]
                            u1 -= ex * cu[k, 1]
                            worst = max(worst, ex)
                    if worst < 1e-9:
                        break
                # what the sweeps left violated, a shrink towards zero fixes exactly
                scale = 1.0
                for k in range(nk):
                    dot = u0 * cu[k, 0] + u1 * cu[k, 1]
                    if dot > cb[k] + 1e-12 and cb[k] >= 0.0:
                        scale = min(scale, cb[k] / dot)
                scale = min(max(scale, 0.0), 1.0)
                ox = u0 * scale
                oy = u1 * scale
            sc = v_max / max(math.sqrt(ox * ox + oy * oy), v_max)
            ox *= sc
            oy *= sc
        out[i, 0] = ox
        out[i, 1] = oy
    return out


@njit(cache=True, nogil=True)
def follow_terms(
    xi: np.ndarray,  # (N, 2) followers' filtered positions [m]
    v: np.ndarray,  # (N, 2) followers' velocities [m/s]
    owner: np.ndarray,  # (E,) int64: follower row of each edge
    lead: np.ndarray,  # (E,) int64: row of the leader in lx, lv
    lx: np.ndarray,  # (L, 2) leader filtered positions [m]
    lv: np.ndarray,  # (L, 2) leader velocities [m/s]
    done: np.ndarray,  # (N,) bool: finished followers follow nobody
    k4: float,
    k5: float,
    cap: float,  # |v_f| limit [m/s] (inf: none)
) -> np.ndarray:
    """``v_f,i = -sum_le k4 (xi_i - xi_le) + k5 (v_i - v_le)``, capped to ``cap``."""
    n = xi.shape[0]
    out = np.zeros((n, 2))
    for r in range(owner.shape[0]):
        i = owner[r]
        j = lead[r]
        out[i, 0] -= k4 * (xi[i, 0] - lx[j, 0]) + k5 * (v[i, 0] - lv[j, 0])
        out[i, 1] -= k4 * (xi[i, 1] - lx[j, 1]) + k5 * (v[i, 1] - lv[j, 1])
    for i in range(n):
        if done[i]:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            continue
        norm = math.sqrt(out[i, 0] ** 2 + out[i, 1] ** 2)
        if norm > cap:
            out[i, 0] *= cap / norm
            out[i, 1] *= cap / norm
    return out
