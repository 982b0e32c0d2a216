"""One simulated vehicle's geofence, as PX4's navigator keeps and checks it: pure geometry.

A fence arrives as a mission of type MAV_MISSION_TYPE_FENCE (the transfer itself is in
:mod:`columba.vehicle_sim.server`).  Its items, as PX4 reads them
(``src/modules/navigator/geofence.cpp``):

- MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION (5001) / _EXCLUSION (5002): a run of
  ``param1`` consecutive items, one per vertex, ``x``/``y`` = lat/lon;
- MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION (5003) / _EXCLUSION (5004): one item, the centre,
  ``param1`` = radius [m];
- MAV_CMD_NAV_FENCE_RETURN_POINT (5000): stored, not used (as in PX4).

A position is inside the fence when it is inside *every* inclusion area and outside every
exclusion area (PX4 ANDs the areas; it does not take their union).  Like PX4, an area
that does not contain the vehicle's home is dropped when the fence is loaded (and so is
one that does not contain the current position of a flying vehicle with a breach action),
with the STATUSTEXT PX4 sends; the items themselves stay stored and downloadable.

Geometry is done in the vehicle's local (north, east) plane [m]: the caller converts each
vertex once, when the fence is loaded.  :meth:`Geofence.clearance_m` is the signed
distance to the nearest boundary that matters (positive inside), which the breach check
compares with the margin (see :class:`columba.vehicle_sim.config.SimConfig`
``geofence_margin_m``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

MAV_MISSION_TYPE_FENCE = 1
MAV_MISSION_TYPE_ALL = 255

CMD_FENCE_RETURN_POINT = 5000
CMD_FENCE_POLYGON_INCLUSION = 5001
CMD_FENCE_POLYGON_EXCLUSION = 5002
CMD_FENCE_CIRCLE_INCLUSION = 5003
CMD_FENCE_CIRCLE_EXCLUSION = 5004
FENCE_COMMANDS = frozenset(range(5000, 5005))

# MAV_FRAME values a fence vertex may use (PX4 accepts the global frames only)
GLOBAL_FRAMES = frozenset((0, 3, 5, 6))  # GLOBAL, GLOBAL_RELATIVE_ALT, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT

# MAV_MISSION_RESULT
MISSION_ACCEPTED = 0
MISSION_ERROR = 1
MISSION_UNSUPPORTED_FRAME = 2
MISSION_UNSUPPORTED = 3
MISSION_NO_SPACE = 4
MISSION_INVALID = 5
MISSION_INVALID_PARAM1 = 6
MISSION_INVALID_SEQUENCE = 13
MISSION_DENIED = 14
MISSION_OPERATION_CANCELLED = 15

# GF_ACTION values (PX4's geofence_params): 4 (terminate) is not simulated
GF_ACTION_NONE, GF_ACTION_WARNING, GF_ACTION_HOLD, GF_ACTION_RETURN, GF_ACTION_TERMINATE, GF_ACTION_LAND = range(6)
GF_ACTIONS = (GF_ACTION_NONE, GF_ACTION_WARNING, GF_ACTION_HOLD, GF_ACTION_RETURN, GF_ACTION_LAND)

# PX4 checks the fence every 200 ms (Navigator::geofence_breach_check)
CHECK_INTERVAL_S = 0.2


@dataclass(frozen=True)
class FenceItem:
    """One stored fence item, as it came (and goes back out) on the wire."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    lat_deg: float
    lon_deg: float
    alt_m: float


class FenceRejected(ValueError):
    """An uploaded fence PX4 would refuse; ``result`` is the MAV_MISSION_RESULT."""

    def __init__(self, message: str, result: int) -> None:
        super().__init__(message)
        self.result = result


class Area:
    """One polygon or circle in local (north, east) [m]; its edges precomputed, as it is
    checked for every vehicle five times a second."""

    def __init__(self, command: int, vertices_ne: np.ndarray | None = None,
                 center_ne: tuple[float, float] | None = None, radius_m: float = 0.0) -> None:
        self.command = command
        self.vertices_ne = None if vertices_ne is None else np.asarray(vertices_ne, dtype=float)
        self.center_ne = center_ne
        self.radius_m = radius_m
        self.inclusion = command in (CMD_FENCE_POLYGON_INCLUSION, CMD_FENCE_CIRCLE_INCLUSION)
        if self.vertices_ne is not None:
            a = self.vertices_ne
            b = np.roll(a, -1, axis=0)
            self._a, self._ab = a, b - a
            length2 = np.einsum("ij,ij->i", self._ab, self._ab)
            self._inv_len2 = np.where(length2 > 0, 1.0 / np.where(length2 > 0, length2, 1.0), 0.0)
            # PNPOLY (W. R. Franklin), as PX4's Geofence::insidePolygon: edge i from vertex
            # j = i - 1 to i; x = north, y = east
            self._xi, self._yi = a[:, 0], a[:, 1]
            prev = np.roll(a, 1, axis=0)
            self._xj, self._yj = prev[:, 0], prev[:, 1]
            dy = self._yj - self._yi
            self._slope = np.divide(self._xj - self._xi, dy, out=np.zeros_like(dy), where=dy != 0)

    def inside(self, north: float, east: float) -> bool:
        """Is the point inside the area's shape (whatever its inclusion/exclusion)?"""
        if self.vertices_ne is None:
            assert self.center_ne is not None
            return math.hypot(north - self.center_ne[0], east - self.center_ne[1]) < self.radius_m
        crosses = ((self._yi >= east) != (self._yj >= east)) & (north <= self._slope * (east - self._yi) + self._xi)
        return bool(np.count_nonzero(crosses) & 1)

    def boundary_distance_m(self, north: float, east: float) -> float:
        """Unsigned distance from the point to the shape's boundary."""
        if self.vertices_ne is None:
            assert self.center_ne is not None
            return abs(math.hypot(north - self.center_ne[0], east - self.center_ne[1]) - self.radius_m)
        apx, apy = north - self._a[:, 0], east - self._a[:, 1]
        t = np.clip((apx * self._ab[:, 0] + apy * self._ab[:, 1]) * self._inv_len2, 0.0, 1.0)
        dx, dy = apx - self._ab[:, 0] * t, apy - self._ab[:, 1] * t
        return float(np.sqrt(np.min(dx * dx + dy * dy)))

    def clearance_m(self, north: float, east: float) -> float:
        """Signed distance to this area's boundary: positive where the area allows the point."""
        d = self.boundary_distance_m(north, east)
        allowed = self.inside(north, east) == self.inclusion
        return d if allowed else -d


def parse_items(items: Sequence[FenceItem]) -> list[tuple[int, int]]:
    """Check an uploaded fence's structure; return its areas as (first seq, item count).

    Raises :class:`FenceRejected` (with the MAV_MISSION_RESULT PX4's mission manager or
    navigator would give) for an unknown command, a non-global frame, a polygon run whose
    length disagrees with its ``param1``, fewer than 3 vertices, a non-positive radius or
    coordinates that are not a latitude/longitude.
    """
    areas: list[tuple[int, int]] = []
    i = 0
    while i < len(items):
        item = items[i]
        if item.command not in FENCE_COMMANDS:
            raise FenceRejected(f"item {i}: command {item.command} is not a fence item (5000-5004)",
                                MISSION_UNSUPPORTED)
        if item.frame not in GLOBAL_FRAMES:
            raise FenceRejected(f"item {i}: frame {item.frame} is not a global frame", MISSION_UNSUPPORTED_FRAME)
        if not (math.isfinite(item.lat_deg) and math.isfinite(item.lon_deg)
                and abs(item.lat_deg) <= 90.0 and abs(item.lon_deg) <= 180.0):
            raise FenceRejected(f"item {i}: ({item.lat_deg}, {item.lon_deg}) is not a latitude/longitude",
                                MISSION_INVALID)
        if item.command == CMD_FENCE_RETURN_POINT:
            i += 1
            continue
        if item.command in (CMD_FENCE_CIRCLE_INCLUSION, CMD_FENCE_CIRCLE_EXCLUSION):
            if not (math.isfinite(item.param1) and item.param1 > 0.0):
                raise FenceRejected(f"item {i}: circle radius {item.param1} must be > 0 m", MISSION_INVALID_PARAM1)
            areas.append((i, 1))
            i += 1
            continue
        count = item.param1
        if not (math.isfinite(count) and count == int(count) and count >= 3):
            raise FenceRejected(f"item {i}: a polygon needs param1 = its vertex count >= 3, got {count}",
                                MISSION_INVALID_PARAM1)
        n = int(count)
        run = items[i:i + n]
        if len(run) < n or any(v.command != item.command or v.param1 != count for v in run):
            raise FenceRejected(f"items {i}-{i + n - 1}: polygon of {n} vertices is not {n} consecutive "
                                f"items of command {item.command}", MISSION_INVALID_PARAM1)
        for v in run:
            if not (math.isfinite(v.lat_deg) and math.isfinite(v.lon_deg)
                    and abs(v.lat_deg) <= 90.0 and abs(v.lon_deg) <= 180.0):
                raise FenceRejected(f"item {v.seq}: ({v.lat_deg}, {v.lon_deg}) is not a latitude/longitude",
                                    MISSION_INVALID)
        areas.append((i, n))
        i += n
    return areas


class Geofence:
    """A loaded fence: the stored items and the areas the vehicle enforces."""

    def __init__(self, items: Sequence[FenceItem], areas: Sequence[Area]) -> None:
        self.items = tuple(items)
        self.areas = tuple(areas)

    @classmethod
    def build(cls, items: Sequence[FenceItem], to_local: Callable[[float, float], tuple[float, float]]) -> Geofence:
        """Parse ``items`` (raises :class:`FenceRejected`) and convert the areas to local NE."""
        areas = []
        for first, n in parse_items(items):
            head = items[first]
            if n == 1:
                areas.append(Area(head.command, center_ne=to_local(head.lat_deg, head.lon_deg), radius_m=head.param1))
            else:
                ne = np.array([to_local(v.lat_deg, v.lon_deg) for v in items[first:first + n]], dtype=float)
                areas.append(Area(head.command, vertices_ne=ne))
        return cls(items, areas)

    @property
    def empty(self) -> bool:
        """No area to enforce: every position is inside (as in PX4)."""
        return not self.areas

    def without(self, keep: Callable[[Area], bool]) -> Geofence:
        """The same stored items, enforcing only the areas ``keep`` accepts."""
        return Geofence(self.items, [a for a in self.areas if keep(a)])

    def contains(self, north: float, east: float) -> bool:
        return all(a.inside(north, east) == a.inclusion for a in self.areas)

    def clearance_m(self, north: float, east: float) -> float:
        """Signed distance to the nearest boundary that matters: > 0 inside, < 0 outside.

        The smallest of the areas' signed clearances (the areas are ANDed, so the point is
        inside exactly when every one is positive); ``inf`` for an empty fence.
        """
        if not self.areas:
            return math.inf
        return min(a.clearance_m(north, east) for a in self.areas)
