"""The exact reference: the shortest path at a given clearance, by tangent graph + Dijkstra.

Keeping a clearance ``c`` from every obstacle is the same as avoiding the obstacles
grown by ``c``.  A disc of radius ``r`` grows into a disc of radius ``r + c``; a polygon
grows into its Minkowski sum with a disc of radius ``c`` -- its offset edges joined by
arcs of radius ``c`` around its vertices.  In both cases the grown boundary is made of
circle arcs and of the outer common tangents of consecutive vertex circles, so the
shortest path among the grown obstacles is made of

* common tangent segments between circles (disc circles of radius ``r + c`` and vertex
  circles of radius ``c``), and tangents from the start / goal to the circles, and
* arcs along those circles between tangent points

(the classic result for shortest paths among curved obstacles).  We build that graph,
keep the segments whose *continuous* clearance to the real obstacles is at least ``c``
and the arcs whose samples keep it, and run Dijkstra.  The result is the shortest
path at clearance ``c`` (to the sampling tolerance of the arc check), a lower bound
for every feasible plan at that clearance, used to report optimality ratios.

:func:`shortest_path` also returns a polyline of the path for use as a plan: each arc
is replaced by a *circumscribed* polygon (vertices pushed out so that every chord is
tangent to the grown circle), so the polyline keeps the clearance exactly, at a length
excess below ``R * step**2 / 24`` per radian of arc.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from columba.planner.mission.geometry import Obstacles, in_bounds, path_length

FloatArray = NDArray[np.float64]

#: Clearance tolerance [m] when accepting graph edges (floating point on tangencies).
CLEARANCE_TOL_M = 1e-7
#: Arc check sampling [rad] and arc polyline step [rad].
_ARC_CHECK_STEP_RAD = np.deg2rad(1.0)
_ARC_POLY_STEP_RAD = np.deg2rad(3.0)


class NoRouteError(ValueError):
    """No path from start to goal keeps the required clearance."""


@dataclass(frozen=True)
class ExactPath:
    """Shortest path at a clearance.

    Attributes:
        length_m: exact length (segments plus true arc lengths) [m].
        points: polyline of the path, arcs circumscribed [m; (K, 2)], start to goal.
        clearance_m: the clearance it keeps [m].
    """

    length_m: float
    points: FloatArray
    clearance_m: float

    @property
    def polyline_length_m(self) -> float:
        return path_length(self.points)


def _circles(obstacles: Obstacles, clearance: float) -> tuple[FloatArray, FloatArray]:
    centres = [obstacles.centers]
    radii = [obstacles.radii + clearance]
    for poly in obstacles.polygons:
        centres.append(poly)
        radii.append(np.full(len(poly), clearance))
    return np.concatenate(centres).reshape(-1, 2), np.concatenate(radii)


def _point_tangents(p: FloatArray, q: FloatArray, r: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Tangent points from point ``p`` to circles (q, r): angles (M, 2); NaN if p is inside."""
    d = q - p
    dist = np.linalg.norm(d, axis=1)
    with np.errstate(invalid="ignore"):
        alpha = np.arccos(np.clip(r / dist, -1.0, 1.0))
    base = np.arctan2(-d[:, 1], -d[:, 0])  # direction from centre to p
    ang = np.stack([base + alpha, base - alpha], axis=1)
    ang[dist <= r] = np.nan
    return ang, dist


def _bitangents(q: FloatArray, r: FloatArray) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]:
    """All common tangents between circle pairs: (i, j, angle on i, angle on j)."""
    m = q.shape[0]
    ii, jj = np.triu_indices(m, k=1)
    d = q[jj] - q[ii]
    dist = np.linalg.norm(d, axis=1)
    phi = np.arctan2(d[:, 1], d[:, 0])
    out_i, out_j, ang_i, ang_j = [], [], [], []
    with np.errstate(invalid="ignore", divide="ignore"):
        # Outer tangents: normal at angle phi +- acos((ri - rj)/d) on both circles.
        ok = dist > np.abs(r[ii] - r[jj]) + 1e-12
        beta = np.arccos(np.clip((r[ii] - r[jj]) / dist, -1.0, 1.0))
        for sgn in (1.0, -1.0):
            out_i.append(ii[ok]), out_j.append(jj[ok])
            ang_i.append((phi + sgn * beta)[ok]), ang_j.append((phi + sgn * beta)[ok])
        # Inner tangents: normal phi +- acos((ri + rj)/d) on i, opposite on j.
        ok = dist > r[ii] + r[jj] + 1e-12
        gamma = np.arccos(np.clip((r[ii] + r[jj]) / dist, -1.0, 1.0))
        for sgn in (1.0, -1.0):
            out_i.append(ii[ok]), out_j.append(jj[ok])
            ang_i.append((phi + sgn * gamma)[ok]), ang_j.append((phi + sgn * gamma + np.pi)[ok])
    return (
        np.concatenate(out_i).astype(np.intp),
        np.concatenate(out_j).astype(np.intp),
        np.concatenate(ang_i),
        np.concatenate(ang_j),
    )


def _on_circle(q: FloatArray, r: FloatArray, k: NDArray[np.intp], ang: FloatArray) -> FloatArray:
    return q[k] + r[k, None] * np.column_stack([np.cos(ang), np.sin(ang)])


def shortest_path(
    obstacles: Obstacles,
    start: tuple[float, float] | FloatArray,
    goal: tuple[float, float] | FloatArray,
    clearance_m: float,
    bounds: tuple[float, float, float, float] | None = None,
) -> ExactPath:
    """Shortest path from ``start`` to ``goal`` keeping ``clearance_m`` from every obstacle.

    The path stays inside ``bounds`` when given.  Raises :class:`NoRouteError` when no
    such path exists (or when start or goal themselves lack the clearance).
    """
    s = np.asarray(start, dtype=float)
    g = np.asarray(goal, dtype=float)
    c = float(clearance_m)
    tol = CLEARANCE_TOL_M
    for label, p in (("start", s), ("goal", g)):
        if obstacles.count and obstacles.distance(p)[0] < c - tol:
            raise NoRouteError(f"{label} is closer than {c:g} m to an obstacle")
    direct = np.stack([s, g])
    if obstacles.count == 0 or obstacles.segment_clearance(s, g) >= c - tol:
        return ExactPath(float(np.linalg.norm(g - s)), direct, c)

    q, r = _circles(obstacles, c)
    m = q.shape[0]
    # --- nodes: 0 = start, 1 = goal, then tangent points (circle id, angle)
    node_circle: list[NDArray[np.intp]] = [np.array([-1, -1])]
    node_angle: list[FloatArray] = [np.array([np.nan, np.nan])]
    node_xy: list[FloatArray] = [direct]
    seg_a: list[NDArray[np.intp]] = []
    seg_b: list[NDArray[np.intp]] = []
    count = 2

    def add_nodes(k: NDArray[np.intp], ang: FloatArray) -> NDArray[np.intp]:
        nonlocal count
        idx = np.arange(count, count + k.shape[0])
        count += k.shape[0]
        node_circle.append(k)
        node_angle.append(np.mod(ang, 2 * np.pi))
        node_xy.append(_on_circle(q, r, k, ang))
        return idx

    for end_node, p in ((0, s), (1, g)):
        ang, _ = _point_tangents(p, q, r)
        for col in range(2):
            ok = np.isfinite(ang[:, col])
            k = np.nonzero(ok)[0]
            idx = add_nodes(k, ang[ok, col])
            seg_a.append(np.full(idx.shape[0], end_node))
            seg_b.append(idx)
    bi, bj, ai, aj = _bitangents(q, r)
    ni = add_nodes(bi, ai)
    nj = add_nodes(bj, aj)
    seg_a.append(ni)
    seg_b.append(nj)

    circle_of = np.concatenate(node_circle)
    angle_of = np.concatenate(node_angle)
    xy = np.concatenate(node_xy)
    ea = np.concatenate(seg_a)
    eb = np.concatenate(seg_b)

    # --- keep segments with continuous clearance (and inside bounds)
    ok = obstacles.segment_clearance(xy[ea], xy[eb]) >= c - tol
    if bounds is not None:
        ok &= in_bounds(xy[ea], bounds) & in_bounds(xy[eb], bounds)
    ea, eb = ea[ok], eb[ok]
    w = np.linalg.norm(xy[eb] - xy[ea], axis=1)

    # --- arcs between angularly consecutive nodes on each circle
    arc_a: list[int] = []
    arc_b: list[int] = []
    arc_w: list[float] = []
    arc_info: dict[tuple[int, int], tuple[int, float, float]] = {}
    used = np.zeros(count, dtype=bool)
    used[ea] = used[eb] = True
    for k in range(m):
        nodes = np.nonzero((circle_of == k) & used)[0]
        if nodes.shape[0] < 2:
            continue
        order = nodes[np.argsort(angle_of[nodes])]
        th = angle_of[order]
        nxt = np.roll(order, -1)
        dth = np.mod(np.roll(th, -1) - th, 2 * np.pi)
        for n0, n1, t0, dt in zip(order, nxt, th, dth):
            if dt <= 1e-12:
                # Coincident tangent points: a free connection.
                arc_a.append(int(n0)), arc_b.append(int(n1)), arc_w.append(0.0)
                arc_info[(int(n0), int(n1))] = (k, float(t0), 0.0)
                continue
            steps = max(2, int(np.ceil(dt / _ARC_CHECK_STEP_RAD)) + 1)
            tt = t0 + np.linspace(0.0, dt, steps)
            pts = q[k] + r[k] * np.column_stack([np.cos(tt), np.sin(tt)])
            if obstacles.distance(pts).min() < c - tol:
                continue
            if bounds is not None and not in_bounds(pts, bounds).all():
                continue
            arc_a.append(int(n0)), arc_b.append(int(n1)), arc_w.append(float(r[k] * dt))
            arc_info[(int(n0), int(n1))] = (k, float(t0), float(dt))

    rows = np.concatenate([ea, eb, np.array(arc_a, dtype=np.intp), np.array(arc_b, dtype=np.intp)])
    cols = np.concatenate([eb, ea, np.array(arc_b, dtype=np.intp), np.array(arc_a, dtype=np.intp)])
    wts = np.concatenate([w, w, np.array(arc_w), np.array(arc_w)])
    kind = np.concatenate(
        [np.zeros(2 * w.shape[0], dtype=np.int8), np.ones(2 * len(arc_w), dtype=np.int8)]
    )
    # coo_matrix sums duplicates: keep the lightest edge per (row, col).  A tiny
    # positive weight stands in for zero so that zero-length edges are not dropped.
    order = np.lexsort((wts, cols, rows))
    rows, cols, wts, kind = rows[order], cols[order], wts[order], kind[order]
    first = np.ones(rows.shape[0], dtype=bool)
    first[1:] = (rows[1:] != rows[:-1]) | (cols[1:] != cols[:-1])
    rows, cols, wts, kind = rows[first], cols[first], wts[first], kind[first]
    graph = coo_matrix((np.maximum(wts, 1e-15), (rows, cols)), shape=(count, count)).tocsr()
    dist, pred = dijkstra(graph, directed=True, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        raise NoRouteError(f"no route keeps {c:g} m of clearance from every obstacle")

    chain = [1]
    while chain[-1] != 0:
        chain.append(int(pred[chain[-1]]))
    chain.reverse()
    edge_kind = {(int(a), int(b)): int(kd) for a, b, kd in zip(rows, cols, kind)}

    pts: list[FloatArray] = [xy[0]]
    length = 0.0
    for n0, n1 in zip(chain[:-1], chain[1:]):
        if edge_kind[(n0, n1)] == 1:
            fwd = (n0, n1) in arc_info
            k, t0, dt = arc_info[(n0, n1)] if fwd else arc_info[(n1, n0)]
            length += r[k] * dt
            if dt > 0.0:
                n = max(1, int(np.ceil(dt / _ARC_POLY_STEP_RAD)))
                step = dt / n
                tt = t0 + step * (np.arange(n) + 0.5)
                if not fwd:
                    tt = tt[::-1]
                rr = r[k] / np.cos(step / 2.0)
                pts.append(q[k] + rr * np.column_stack([np.cos(tt), np.sin(tt)]))
            pts.append(xy[n1][None])
        else:
            length += float(np.linalg.norm(xy[n1] - xy[n0]))
            pts.append(xy[n1][None])
    poly = np.vstack([p.reshape(-1, 2) for p in pts])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-12])
    return ExactPath(float(length), poly[keep], c)
