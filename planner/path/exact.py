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

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from columba.planner.mission.geometry import Obstacles, in_bounds, path_length

FloatArray = NDArray[np.float64]

#: Clearance tolerance [m] when accepting graph edges (floating point on tangencies).
CLEARANCE_TOL_M = 1e-7
#: Elements (points or segments x obstacles) of one vectorised clearance query: bounds
#: the temporaries (~8 MiB each) however many obstacles and candidate segments there are.
_CHUNK_ELEMENTS = 1 << 20
#: Segments checked together against the obstacles near their common bounding box.
_GROUP_SEGMENTS = 256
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


def _bitangents(
    q: FloatArray, r: FloatArray, rows: NDArray[np.intp] | None = None
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]:
    """Common tangents between circle pairs (i < j, i in ``rows``, default all):
    (i, j, angle on i, angle on j)."""
    m = q.shape[0]
    if rows is None:
        ii, jj = np.triu_indices(m, k=1)
    else:
        ii, jj = np.meshgrid(np.asarray(rows, dtype=np.intp), np.arange(m, dtype=np.intp), indexing="ij")
        upper = jj > ii
        ii, jj = ii[upper], jj[upper]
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


def _subset(obstacles: Obstacles, discs: NDArray[np.bool_], polys: NDArray[np.bool_]) -> Obstacles:
    return Obstacles(obstacles.centers[discs], obstacles.radii[discs],
                     tuple(p for p, keep in zip(obstacles.polygons, polys) if keep))


def _may_reach(obstacles: Obstacles, s: FloatArray, g: FloatArray, length_m: float,
               clearance_m: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which discs and polygons, grown by the clearance, may reach into the ellipse of
    paths from ``s`` to ``g`` no longer than ``length_m`` (``|p - s| + |p - g| <= L``).

    Conservative: an obstacle inside a disc (q, rho) grown by ``c`` is left out only if
    ``|q - s| + |q - g| - 2 (rho + c) > L``, which no point of the grown disc can beat.
    """
    margin = length_m + 1e-6

    def reach(q: FloatArray, rho: FloatArray) -> NDArray[np.bool_]:
        foci = np.linalg.norm(q - s, axis=1) + np.linalg.norm(q - g, axis=1)
        return foci - 2.0 * (rho + clearance_m) <= margin

    discs = reach(obstacles.centers, obstacles.radii)
    if not obstacles.polygons:
        return discs, np.zeros(0, dtype=bool)
    mid = np.array([p.mean(axis=0) for p in obstacles.polygons])
    rho = np.array([np.linalg.norm(p - m, axis=1).max() for p, m in zip(obstacles.polygons, mid)])
    return discs, reach(mid, rho)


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

    Only obstacles that can matter enter the tangent graph.  Every point ``p`` of a path
    of length ``L`` from ``s`` to ``g`` has ``|p - s| + |p - g| <= L``: the path lies in
    that ellipse.  So the graph is built on the obstacles whose grown shapes reach into
    the ellipse of a length bound ``L`` (first 1.5 times the straight distance).  If the
    shortest path among them is no longer than ``L`` (its circumscribed polyline
    included), it avoids every obstacle left out too, and since leaving obstacles out
    can only shorten the shortest path, it is the shortest path among all of them.  If
    it is longer, the bound grows (to that path's length when the path turns out to
    avoid the others, else doubles) and the graph is rebuilt; at worst every obstacle
    is in.  "No route" among a subset means no route at all.  Obstacles far from the
    route (the issue's 100,000 away from it) cost one vectorised distance each.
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

    bound = 1.5 * float(np.linalg.norm(g - s))
    while True:
        discs, polys = _may_reach(obstacles, s, g, bound, c)
        if discs.all() and polys.all():
            return _tangent_graph_path(obstacles, s, g, c, bounds)
        path = _tangent_graph_path(_subset(obstacles, discs, polys), s, g, c, bounds)
        longest = max(path.length_m, path.polyline_length_m)
        if longest <= bound:
            return path
        # Does it avoid the obstacles left out?  Only those in its own ellipse can touch it.
        d2, p2 = _may_reach(obstacles, s, g, longest, c)
        others = _subset(obstacles, d2 & ~discs, p2 & ~polys)
        clear = others.count == 0 or _path_clearance(others, path.points) >= c - tol
        bound = longest * (1.0 + 1e-3) if clear else max(2.0 * bound, longest)


def _path_clearance(obstacles: Obstacles, points: FloatArray) -> float:
    """:meth:`Obstacles.path_clearance` in chunks of obstacles, so memory stays small."""
    step = max(1, _CHUNK_ELEMENTS // max(1, points.shape[0]))
    nd = obstacles.radii.shape[0]
    worst = np.inf
    for k in range(0, nd, step):
        part = Obstacles(obstacles.centers[k:k + step], obstacles.radii[k:k + step])
        worst = min(worst, part.path_clearance(points))
    if obstacles.polygons:
        worst = min(worst, Obstacles(np.empty((0, 2)), np.empty(0), obstacles.polygons).path_clearance(points))
    return float(worst)


def _distance(obstacles: Obstacles, points: FloatArray) -> FloatArray:
    """``obstacles.distance(points)`` in chunks of points (memory ~ chunk x obstacles)."""
    step = max(1, _CHUNK_ELEMENTS // max(1, obstacles.count + len(obstacles._edge_a)))  # type: ignore[attr-defined]
    out = np.empty(points.shape[0])
    for k in range(0, points.shape[0], step):
        out[k:k + step] = obstacles.distance(points[k:k + step])
    return out


def _neighbours(obstacles: Obstacles, q: FloatArray, r: FloatArray, c: float) -> Callable[[int], Obstacles]:
    """``near(k)``: the obstacles that can come within ``c`` of circle k (centre q[k],
    radius r[k]): a disc (o, ro) only if ``|q - o| < r + ro + c``, a polygon only if its
    bounding disc does.  Nothing farther can veto an arc of that circle."""
    centres, radii = obstacles.centers, obstacles.radii
    tree = cKDTree(centres) if centres.shape[0] else None
    reach = (radii.max() if radii.shape[0] else 0.0) + c + 1e-9
    polys = obstacles.polygons
    mid = np.array([p.mean(axis=0) for p in polys]).reshape(-1, 2)
    rho = np.array([np.linalg.norm(p - m, axis=1).max() for p, m in zip(polys, mid)])

    def near(k: int) -> Obstacles:
        idx = np.asarray(tree.query_ball_point(q[k], r[k] + reach), dtype=np.intp) if tree is not None else \
            np.empty(0, dtype=np.intp)
        if idx.shape[0]:
            idx = idx[np.linalg.norm(centres[idx] - q[k], axis=1) < r[k] + radii[idx] + c + 1e-9]
        keep = np.linalg.norm(mid - q[k], axis=1) < r[k] + rho + c + 1e-9 if polys else np.zeros(0, dtype=bool)
        return Obstacles(centres[idx], radii[idx], tuple(p for p, kp in zip(polys, keep) if kp))

    return near


def _segments_clear(obstacles: Obstacles, a: FloatArray, b: FloatArray, clearance: float) -> NDArray[np.bool_]:
    """``obstacles.segment_clearance(a, b) >= clearance``, by groups of nearby segments.

    Segments are sorted by size and place and checked in groups of
    :data:`_GROUP_SEGMENTS`, each against only the obstacles that can come within
    ``clearance`` of the group's bounding box (a disc (o, ro) only if o is within
    ``ro + clearance`` of it, a polygon only if its bounding disc is): the others cannot
    make a segment of the group fail.  Memory is one group times its obstacles.
    """
    n = a.shape[0]
    out = np.ones(n, dtype=bool)
    if n == 0 or obstacles.count == 0:
        return out
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    size = np.maximum(hi - lo, 1e-3).max(axis=1)
    level = np.floor(np.log2(size)).astype(np.int64)
    cell = np.floor((lo + hi) / 2.0 / (2.0 ** level)[:, None]).astype(np.int64)
    order = np.lexsort((cell[:, 1], cell[:, 0], level))
    centres, reach = obstacles.centers, obstacles.radii + clearance
    polys = obstacles.polygons
    mid = np.array([p.mean(axis=0) for p in polys]).reshape(-1, 2)
    rho = np.array([np.linalg.norm(p - m, axis=1).max() for p, m in zip(polys, mid)]) + clearance
    for g0 in range(0, n, _GROUP_SEGMENTS):
        idx = order[g0:g0 + _GROUP_SEGMENTS]
        x0, y0 = lo[idx].min(axis=0)
        x1, y1 = hi[idx].max(axis=0)
        d_in = ((centres[:, 0] > x0 - reach) & (centres[:, 0] < x1 + reach)
                & (centres[:, 1] > y0 - reach) & (centres[:, 1] < y1 + reach))
        p_in = ((mid[:, 0] > x0 - rho) & (mid[:, 0] < x1 + rho) & (mid[:, 1] > y0 - rho) & (mid[:, 1] < y1 + rho)
                if polys else np.zeros(0, dtype=bool))
        if not d_in.any() and not p_in.any():
            continue
        near = Obstacles(centres[d_in], obstacles.radii[d_in], tuple(p for p, k in zip(polys, p_in) if k))
        step = max(1, _CHUNK_ELEMENTS // max(1, near.count + len(near._edge_a)))  # type: ignore[attr-defined]
        for k in range(0, idx.shape[0], step):
            part = idx[k:k + step]
            out[part] = near.segment_clearance(a[part], b[part]) >= clearance
    return out


def _tangent_graph_path(
    obstacles: Obstacles,
    s: FloatArray,
    g: FloatArray,
    c: float,
    bounds: tuple[float, float, float, float] | None,
) -> ExactPath:
    """The tangent graph + Dijkstra on ``obstacles`` (see the module docstring)."""
    tol = CLEARANCE_TOL_M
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

    def visible(pa: FloatArray, pb: FloatArray) -> NDArray[np.bool_]:
        """Segments with continuous clearance (and inside bounds)."""
        ok = np.ones(pa.shape[0], dtype=bool)
        if bounds is not None:
            ok &= in_bounds(pa, bounds) & in_bounds(pb, bounds)
        ok[ok] = _segments_clear(obstacles, pa[ok], pb[ok], c - tol)
        return ok

    # Candidate segments are checked as they are made and only visible ones become
    # nodes and edges: memory follows the visible graph, not all m^2 circle pairs.
    for end_node, p in ((0, s), (1, g)):
        ang, _ = _point_tangents(p, q, r)
        for col in range(2):
            k = np.nonzero(np.isfinite(ang[:, col]))[0]
            keep = visible(np.broadcast_to(p, (k.shape[0], 2)), _on_circle(q, r, k, ang[k, col]))
            idx = add_nodes(k[keep], ang[k[keep], col])
            seg_a.append(np.full(idx.shape[0], end_node))
            seg_b.append(idx)
    rows = max(1, _CHUNK_ELEMENTS // (4 * max(1, m)))
    for i0 in range(0, m - 1, rows):
        bi, bj, ai, aj = _bitangents(q, r, np.arange(i0, min(m, i0 + rows)))
        keep = visible(_on_circle(q, r, bi, ai), _on_circle(q, r, bj, aj))
        seg_a.append(add_nodes(bi[keep], ai[keep]))
        seg_b.append(add_nodes(bj[keep], aj[keep]))

    circle_of = np.concatenate(node_circle)
    angle_of = np.concatenate(node_angle)
    xy = np.concatenate(node_xy)
    ea = np.concatenate(seg_a).astype(np.intp)
    eb = np.concatenate(seg_b).astype(np.intp)
    w = np.linalg.norm(xy[eb] - xy[ea], axis=1)

    # --- arcs between angularly consecutive nodes on each circle
    arc_a: list[int] = []
    arc_b: list[int] = []
    arc_w: list[float] = []
    arc_info: dict[tuple[int, int], tuple[int, float, float]] = {}
    used = np.zeros(count, dtype=bool)
    used[ea] = used[eb] = True
    used &= circle_of >= 0
    on = np.nonzero(used)[0]
    on = on[np.lexsort((angle_of[on], circle_of[on]))]  # by circle, then by angle
    cuts = np.nonzero(np.diff(circle_of[on]))[0] + 1
    near_circle = _neighbours(obstacles, q, r, c)
    for order in np.split(on, cuts):
        if order.shape[0] < 2:
            continue
        k = int(circle_of[order[0]])
        th = angle_of[order]
        nxt = np.roll(order, -1)
        dth = np.mod(np.roll(th, -1) - th, 2 * np.pi)
        # Every arc of this circle sampled at once, checked against the obstacles that
        # can come within c of the circle at all (the others cannot veto an arc).
        real = dth > 1e-12
        steps = np.maximum(2, np.ceil(dth / _ARC_CHECK_STEP_RAD).astype(np.intp) + 1)[real]
        ok = np.ones(order.shape[0], dtype=bool)
        if steps.shape[0]:
            first = np.concatenate([[0], np.cumsum(steps)[:-1]])
            arc = np.repeat(np.arange(steps.shape[0]), steps)
            frac = (np.arange(arc.shape[0]) - first[arc]) / (steps[arc] - 1)
            tt = th[real][arc] + frac * dth[real][arc]
            pts = q[k] + r[k] * np.column_stack([np.cos(tt), np.sin(tt)])
            good = np.ones(pts.shape[0], dtype=bool)
            near = near_circle(k)
            if near.count:
                good &= _distance(near, pts) >= c - tol
            if bounds is not None:
                good &= in_bounds(pts, bounds)
            ok[real] = np.logical_and.reduceat(good, first)
        for n0, n1, t0, dt, keep, zero in zip(order, nxt, th, dth, ok, ~real):
            if zero:
                # Coincident tangent points: a free connection.
                arc_a.append(int(n0)), arc_b.append(int(n1)), arc_w.append(0.0)
                arc_info[(int(n0), int(n1))] = (k, float(t0), 0.0)
            elif keep:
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
