"""The virtual tube: a generating curve plus a radius along it, and its query API.

A :class:`Tube` holds a finely arc-length-sampled centre line ``c(s)`` [m], its unit
tangents ``t(s)``, left normals ``n(s)`` (tangent rotated +90 degrees) and the radius
``r(s)`` [m] at every sample.  The start terminal is the cross-section at ``s = 0``,
the finishing line the cross-section at ``s = length``.

:meth:`Tube.project` is what the controller calls many times per step: vectorised over
``(N, 2)`` points, it returns the nearest centre-line point (arc length), the unit
tangent there, the signed lateral offset, the radius, the distance to the boundary and
whether each point is past the finishing line.

Model of the boundary: a point ``p`` whose nearest centre-line point is ``c(s)`` is at
distance ``r(s) - |p - c(s)|`` from the boundary, measured along the normal.  For a
radius that varies slowly (|dr/ds| << 1, which the tube builder enforces by smoothing)
this is the distance to the canal surface to first order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from columba.planner.mission.schema import GivenTube, SineTube

FloatArray = NDArray[np.float64]

GRID_MARGIN_M = 4.0  # the projection grid reaches this far beyond the widest tube [m]
GRID_CELLS = 60_000  # at most this many cells (4 bytes each)


@dataclass(frozen=True)
class Projection:
    """Result of projecting ``N`` points onto a tube (all arrays have leading dim N).

    Attributes:
        s: arc length of the nearest centre-line point [m], in ``[0, length]``.
        along: ``s`` extended past the ends along the end tangents [m]
            (negative before the start terminal, > length past the finishing line).
        foot: nearest centre-line point [m; (N, 2)].
        tangent: unit tangent at ``foot`` [(N, 2)].
        normal: unit left normal at ``foot`` [(N, 2)].
        lateral: signed offset from the centre line along ``normal`` [m].
        offset: unsigned distance from the centre line, ``|p - foot|`` [m].
        radius: tube radius at ``s`` [m].
        boundary_distance: ``radius - offset`` [m]; negative outside the tube.
        past_finish: ``along >= length``.
    """

    s: FloatArray
    along: FloatArray
    foot: FloatArray
    tangent: FloatArray
    normal: FloatArray
    lateral: FloatArray
    offset: FloatArray
    radius: FloatArray
    boundary_distance: FloatArray
    past_finish: NDArray[np.bool_]

    @property
    def inside(self) -> NDArray[np.bool_]:
        return self.boundary_distance > 0.0


@dataclass(frozen=True, eq=False)
class Tube:
    """A virtual tube sampled by arc length.  Build with the ``from_*`` constructors."""

    centerline: FloatArray  # (M, 2) [m]
    s: FloatArray  # (M,) [m], s[0] = 0
    radius: FloatArray  # (M,) [m]
    tangent: FloatArray  # (M, 2) unit
    normal: FloatArray  # (M, 2) unit, left of tangent
    _tree: cKDTree = field(repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def from_samples(
        cls, centerline: ArrayLike, radius: ArrayLike, *, spacing: float | None = 0.05
    ) -> "Tube":
        """Tube through centre-line points with a radius at each point.

        The polyline is resampled uniformly by arc length at ``spacing`` [m] (radius
        linearly interpolated) unless ``spacing`` is None, in which case the samples are
        used as given (they must already be fine).
        """
        c = np.asarray(centerline, dtype=float)
        r = np.asarray(radius, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise ValueError("centerline must be an (M, 2) array with M >= 2")
        if r.shape != (c.shape[0],):
            raise ValueError(f"radius must have one value per centre-line point ({c.shape[0]})")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
            raise ValueError("centerline and radius must be finite")
        if np.any(r <= 0):
            raise ValueError("radius must be positive everywhere")
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-12])
        c, r = c[keep], r[keep]
        if c.shape[0] < 2:
            raise ValueError("centerline has zero length")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
        if spacing is not None:
            n = max(2, int(np.ceil(s[-1] / spacing)) + 1)
            s_new = np.linspace(0.0, s[-1], n)
            c = np.column_stack([np.interp(s_new, s, c[:, 0]), np.interp(s_new, s, c[:, 1])])
            r = np.interp(s_new, s, r)
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
        d = np.gradient(c, s, axis=0)
        t = d / np.linalg.norm(d, axis=1, keepdims=True)
        nrm = np.column_stack([-t[:, 1], t[:, 0]])
        return cls(c, s, r, t, nrm, cKDTree(c))

    @classmethod
    def from_given(cls, given: GivenTube, *, spacing: float = 0.05) -> "Tube":
        return cls.from_samples(given.centerline, given.radius, spacing=spacing)

    @classmethod
    def from_sine(cls, sine: SineTube, *, spacing: float = 0.05) -> "Tube":
        """The sinusoidal tube of a :class:`~columba.planner.mission.schema.SineTube` spec."""
        x0, y0 = sine.origin
        u = np.linspace(0.0, sine.length_m, max(sine.samples, int(sine.length_m / 0.01)))
        c = np.column_stack(
            [x0 + u, y0 + sine.amplitude_m * np.sin(2 * np.pi * u / sine.wavelength_m)]
        )
        r = sine.radius_mean_m + sine.radius_amplitude_m * np.cos(
            2 * np.pi * u / sine.radius_wavelength_m
        )
        return cls.from_samples(c, r, spacing=spacing)

    # ------------------------------------------------------------------ facts
    @property
    def length(self) -> float:
        """Arc length of the centre line [m]."""
        return float(self.s[-1])

    @property
    def min_radius(self) -> float:
        return float(self.radius.min())

    @property
    def start(self) -> FloatArray:
        return self.centerline[0]

    @property
    def end(self) -> FloatArray:
        return self.centerline[-1]

    def boundaries(self) -> tuple[FloatArray, FloatArray]:
        """Left and right boundary curves [m; (M, 2) each]."""
        off = self.normal * self.radius[:, None]
        return self.centerline + off, self.centerline - off

    def radius_at(self, s: ArrayLike) -> FloatArray:
        return np.interp(np.asarray(s, dtype=float), self.s, self.radius)

    def point_at(self, s: ArrayLike) -> FloatArray:
        s = np.asarray(s, dtype=float)
        return np.stack(
            [np.interp(s, self.s, self.centerline[:, 0]), np.interp(s, self.s, self.centerline[:, 1])],
            axis=-1,
        )

    def tangent_at(self, s: ArrayLike) -> FloatArray:
        s = np.asarray(s, dtype=float)
        t = np.stack(
            [np.interp(s, self.s, self.tangent[:, 0]), np.interp(s, self.s, self.tangent[:, 1])],
            axis=-1,
        )
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    # ------------------------------------------------------------------ queries
    def project(self, points: ArrayLike) -> Projection:
        """Project ``(N, 2)`` points (or one ``(2,)`` point as N = 1) onto the tube.

        The nearest centre-line sample, refined on the two segments next to it
        (:func:`columba.planner.tube_query.project_points`).
        """
        from columba.planner.tube_query import project_points

        p = np.ascontiguousarray(np.atleast_2d(np.asarray(points, dtype=float)))
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points must be (N, 2), got shape {p.shape}")
        seed, x0, y0, h = self._seed_grid()
        s, along, foot, tangent, normal, lateral, offset, radius = project_points(
            p, self.centerline, self.s, self.radius, self.tangent[0], self.tangent[-1], seed, x0, y0, h)
        return Projection(
            s=s,
            along=along,
            foot=foot,
            tangent=tangent,
            normal=normal,
            lateral=lateral,
            offset=offset,
            radius=radius,
            boundary_distance=radius - offset,
            past_finish=along >= self.length - 1e-9,
        )

    def _seed_grid(self) -> tuple[NDArray[np.int32], float, float, float]:
        """For each cell of a grid over the tube and its surroundings, the centre-line
        sample nearest to the cell's centre (built on first use, then kept).

        The grid reaches ``max radius + GRID_MARGIN_M`` beyond the centre line's
        bounding box, with cells of at least the sample spacing and at most
        ``GRID_CELLS`` of them; points beyond it are searched exhaustively.
        """
        grid = self.__dict__.get("_grid")
        if grid is None:
            c = self.centerline
            reach = float(self.radius.max()) + GRID_MARGIN_M
            x0, y0 = c.min(axis=0) - reach
            x1, y1 = c.max(axis=0) + reach
            spacing = float(np.median(np.diff(self.s)))
            h = max(spacing, float(np.sqrt((x1 - x0) * (y1 - y0) / GRID_CELLS)))
            gx, gy = int(np.ceil((x1 - x0) / h)), int(np.ceil((y1 - y0) / h))
            cx = x0 + (np.arange(gx) + 0.5) * h
            cy = y0 + (np.arange(gy) + 0.5) * h
            centres = np.stack(np.meshgrid(cx, cy, indexing="ij"), axis=-1).reshape(-1, 2)
            _, k = self._tree.query(centres)
            grid = (np.ascontiguousarray(np.asarray(k, dtype=np.int32).reshape(gx, gy)), float(x0), float(y0), h)
            object.__setattr__(self, "_grid", grid)
        return grid

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether each point lies strictly inside the tube."""
        return self.project(points).inside

    # ------------------------------------------------------------------ exchange
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able form (centre line and radius at every sample)."""
        return {
            "centerline": self.centerline.round(6).tolist(),
            "radius": self.radius.round(6).tolist(),
            "length_m": self.length,
            "min_radius_m": self.min_radius,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Tube":
        return cls.from_samples(data["centerline"], data["radius"], spacing=None)
