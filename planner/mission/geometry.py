"""Obstacle geometry in the mission plane: signed distances, continuous segment clearance.

:class:`Obstacles` holds the discs and simple polygons of a mission's environment and
answers, vectorised over many points or segments at once:

* :meth:`Obstacles.distance` -- signed distance [m] from each point to the nearest
  obstacle surface (negative inside an obstacle);
* :meth:`Obstacles.segment_clearance` -- the minimum signed distance [m] over every
  point of each straight segment, i.e. a *continuous* feasibility check, not a check
  at the segment's end points only.  For discs it is exact (point-to-segment distance
  of the centre minus the radius).  For polygons it is exact while the segment stays
  outside (segment-to-edge distance); when a segment crosses a polygon the (negative)
  depth is estimated from a few samples along the segment, which is all a penalty
  needs -- the sign, which decides feasibility, is exact.

Coordinates are the paper's plane, ``x`` [m] and ``y`` [m].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.mission.schema import Environment

FloatArray = NDArray[np.float64]

#: Samples per segment used to estimate the depth of a segment that crosses a polygon.
_POLYGON_DEPTH_SAMPLES = 9


def point_segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from points ``p`` to segments ``a``-``b``, broadcasting over leading dims.

    All arguments end in a dimension of size 2; zero-length segments are handled.
    Written out per component (no einsum, no temporaries of the broadcast shape beyond
    what is needed) because the planners call it for every segment of every path.
    """
    ax, ay = a[..., 0], a[..., 1]
    abx, aby = b[..., 0] - ax, b[..., 1] - ay
    apx, apy = p[..., 0] - ax, p[..., 1] - ay
    len2 = abx * abx + aby * aby
    u = (apx * abx + apy * aby) / np.where(len2 > 0.0, len2, 1.0)
    u = np.clip(u, 0.0, 1.0)
    dx = apx - u * abx
    dy = apy - u * aby
    return np.sqrt(dx * dx + dy * dy)


def _cross(u: FloatArray, v: FloatArray) -> FloatArray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def segments_intersect(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> NDArray[np.bool_]:
    """Whether segments ``a``-``b`` and ``c``-``d`` properly cross (broadcasting)."""
    d1 = _cross(b - a, c - a)
    d2 = _cross(b - a, d - a)
    d3 = _cross(d - c, a - c)
    d4 = _cross(d - c, b - c)
    return (d1 * d2 < 0.0) & (d3 * d4 < 0.0)


def segment_segment_distance(a: FloatArray, b: FloatArray, c: FloatArray, d: FloatArray) -> FloatArray:
    """Minimum distance between segments ``a``-``b`` and ``c``-``d`` (broadcasting)."""
    dist = np.minimum(
        np.minimum(point_segment_distance(a, c, d), point_segment_distance(b, c, d)),
        np.minimum(point_segment_distance(c, a, b), point_segment_distance(d, a, b)),
    )
    return np.where(segments_intersect(a, b, c, d), 0.0, dist)


@dataclass(frozen=True, eq=False)
class Obstacles:
    """Disc and polygon obstacles.

    Attributes:
        centers: disc centres [m; (C, 2)].
        radii: disc radii [m; (C,)].
        polygons: polygon vertex arrays [m; each (V, 2)], either winding.
    """

    centers: FloatArray
    radii: FloatArray
    polygons: tuple[FloatArray, ...] = ()

    def __post_init__(self) -> None:
        c = np.asarray(self.centers, dtype=float).reshape(-1, 2)
        r = np.asarray(self.radii, dtype=float).reshape(-1)
        if c.shape[0] != r.shape[0]:
            raise ValueError("one radius per disc centre")
        polys = tuple(np.asarray(p, dtype=float).reshape(-1, 2) for p in self.polygons)
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)
        object.__setattr__(self, "polygons", polys)
        # Edge table of all polygons, for vectorised distance queries.
        if polys:
            starts = np.concatenate(polys)
            ends = np.concatenate([np.roll(p, -1, axis=0) for p in polys])
            owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(polys)])
        else:
            starts = ends = np.empty((0, 2))
            owner = np.empty(0, dtype=int)
        object.__setattr__(self, "_edge_a", starts)
        object.__setattr__(self, "_edge_b", ends)
        object.__setattr__(self, "_edge_owner", owner)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_environment(cls, env: Environment) -> "Obstacles":
        centers = np.array([o.center for o in env.obstacles], dtype=float).reshape(-1, 2)
        radii = np.array([o.radius for o in env.obstacles], dtype=float)
        polys = tuple(np.array(p.vertices, dtype=float) for p in env.polygons)
        return cls(centers, radii, polys)

    @classmethod
    def discs(cls, centers: ArrayLike, radii: ArrayLike) -> "Obstacles":
        return cls(np.asarray(centers, dtype=float), np.asarray(radii, dtype=float))

    @property
    def count(self) -> int:
        return int(self.radii.shape[0]) + len(self.polygons)

    def describe(self, index: int) -> str:
        """Human name of obstacle ``index`` (discs first, then polygons), 1-based in text."""
        nd = self.radii.shape[0]
        if index < nd:
            cx, cy = self.centers[index]
            return f"obstacle {index + 1} (centre ({cx:g}, {cy:g}), radius {self.radii[index]:g})"
        return f"polygon {index - nd + 1}"

    # ------------------------------------------------------------------ points
    def _inside_polygons(self, p: FloatArray) -> NDArray[np.bool_]:
        """(N, P) crossing-number point-in-polygon test."""
        n = p.shape[0]
        out = np.zeros((n, len(self.polygons)), dtype=bool)
        if not self.polygons:
            return out
        a, b = self._edge_a, self._edge_b  # (E, 2)
        px, py = p[:, 0:1], p[:, 1:2]
        straddle = (a[:, 1] > py) != (b[:, 1] > py)  # (N, E)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        crossing = straddle & (px < x_at)
        for k in range(len(self.polygons)):
            out[:, k] = np.count_nonzero(crossing[:, self._edge_owner == k], axis=1) % 2 == 1
        return out

    def distances_each(self, points: ArrayLike) -> FloatArray:
        """Signed distance from each point to each obstacle [m; (N, C + P)]."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        disc = np.linalg.norm(p[:, None, :] - self.centers[None, :, :], axis=2) - self.radii
        if not self.polygons:
            return disc
        edge = point_segment_distance(p[:, None, :], self._edge_a[None], self._edge_b[None])  # (N, E)
        inside = self._inside_polygons(p)
        poly = np.empty((p.shape[0], len(self.polygons)))
        for k in range(len(self.polygons)):
            poly[:, k] = edge[:, self._edge_owner == k].min(axis=1)
        poly = np.where(inside, -poly, poly)
        return np.concatenate([disc, poly], axis=1)

    def distance(self, points: ArrayLike) -> FloatArray:
        """Signed distance [m; (N,)] from each point to the nearest obstacle surface.

        Negative inside an obstacle; ``+inf`` when there are no obstacles.
        """
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if self.count == 0:
            return np.full(p.shape[0], np.inf)
        return self.distances_each(p).min(axis=1)

    def nearest(self, points: ArrayLike) -> tuple[FloatArray, NDArray[np.intp]]:
        """Signed distance and index of the nearest obstacle for each point."""
        d = self.distances_each(points)
        k = d.argmin(axis=1)
        return d[np.arange(d.shape[0]), k], k

    # ------------------------------------------------------------------ segments
    def segment_clearances_each(self, a: ArrayLike, b: ArrayLike) -> FloatArray:
        """Minimum signed distance over each segment to each obstacle [m; (..., C + P)].

        ``a`` and ``b`` are ``(..., 2)`` segment end points (any leading shape, so a
        whole population of paths is checked in one call).
        """
        a = np.asarray(a, dtype=float)
        b = np.asarray(b, dtype=float)
        lead = a.shape[:-1]
        disc = (
            point_segment_distance(self.centers, a[..., None, :], b[..., None, :]) - self.radii
        )  # (..., C)
        if not self.polygons:
            return disc
        af = a.reshape(-1, 2)
        bf = b.reshape(-1, 2)
        ea, eb = self._edge_a[None], self._edge_b[None]
        edge_d = segment_segment_distance(af[:, None], bf[:, None], ea, eb)  # (K, E)
        crosses = segments_intersect(af[:, None], bf[:, None], ea, eb)
        k_seg = af.shape[0]
        poly = np.empty((k_seg, len(self.polygons)))
        inside_a = self._inside_polygons(af)
        for k in range(len(self.polygons)):
            sel = self._edge_owner == k
            dist = edge_d[:, sel].min(axis=1)
            hit = crosses[:, sel].any(axis=1) | inside_a[:, k]
            poly[:, k] = dist
            if hit.any():
                # Depth of a crossing segment: deepest of a few samples (at least a hair).
                u = np.linspace(0.0, 1.0, _POLYGON_DEPTH_SAMPLES)
                pts = af[hit, None, :] + u[None, :, None] * (bf[hit] - af[hit])[:, None, :]
                flat = pts.reshape(-1, 2)
                e = point_segment_distance(flat[:, None], self._edge_a[sel][None], self._edge_b[sel][None]).min(axis=1)
                inside = self._inside_polygons(flat)[:, k]
                depth = np.where(inside, e, 0.0).reshape(-1, _POLYGON_DEPTH_SAMPLES).max(axis=1)
                poly[hit, k] = -np.maximum(depth, 1e-9)
        return np.concatenate([disc, poly.reshape(*lead, len(self.polygons))], axis=-1)

    def segment_clearance(self, a: ArrayLike, b: ArrayLike) -> FloatArray:
        """Minimum signed distance [m] from every point of each segment to any obstacle.

        ``a``, ``b``: ``(K, 2)`` (or any ``(..., 2)``) end points; returns ``(K,)``
        (or ``(...)``).  ``+inf`` when there are no obstacles.
        """
        a = np.asarray(a, dtype=float)
        if self.count == 0:
            return np.full(a.shape[:-1], np.inf)
        return self.segment_clearances_each(a, b).min(axis=-1)

    def path_clearance(self, points: ArrayLike) -> float:
        """Minimum clearance [m] along a polyline ``(K, 2)`` (continuous, every segment)."""
        p = np.asarray(points, dtype=float)
        if p.shape[0] < 2:
            return float(self.distance(p).min())
        return float(self.segment_clearance(p[:-1], p[1:]).min())


def in_bounds(points: ArrayLike, bounds: tuple[float, float, float, float], tol: float = 1e-9) -> NDArray[np.bool_]:
    """Whether each point lies in the rectangle ``[xmin, xmax, ymin, ymax]``."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    x0, x1, y0, y1 = bounds
    return (
        (p[..., 0] >= x0 - tol) & (p[..., 0] <= x1 + tol) & (p[..., 1] >= y0 - tol) & (p[..., 1] <= y1 + tol)
    )


def path_length(points: ArrayLike) -> float:
    """Length [m] of a polyline ``(K, 2)``."""
    p = np.asarray(points, dtype=float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
