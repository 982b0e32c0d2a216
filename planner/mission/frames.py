"""The one home of frames: the paper's plane, MAVLink's local NED, and the Earth.

Plane (x, y) [m] maps to NED as x -> east, y -> north; altitude ``h`` [m] up is
``down = -h``.  Velocities map the same way.

The mission plane is anchored on Earth: its origin (0, 0) is a geodetic point, the
mission's ``environment.anchor`` (default :data:`DEFAULT_ANCHOR`, PX4 SITL's home), and
its north/east axes are the local tangent plane there.  A vehicle's LOCAL_POSITION_NED
is *not* in that frame: each PX4 EKF has its own local origin (its first GPS fix,
reported in GPS_GLOBAL_ORIGIN), so one vehicle's local NED reaches the plane through
that vehicle's origin and the anchor (:class:`LocalFrame`).  Treating local positions
as plane coordinates is right only when every origin is the anchor (a motion-capture
setup, the simulator's ``--shared-origin``).

Geodetic <-> local NED is PX4's own map projection (``lib/geo``: azimuthal equidistant
about a reference point, Earth radius 6,371,000 m), so a point maps here exactly as the
autopilot maps it.  Heights: the plane's altitude of a vehicle is its height above its
own origin (``-down``), as PX4's take-off altitude is; two origins at different AMSL
heights are not levelled (a GPS altitude is metres off, a take-off ground is not).
Velocities are not rotated between frames: the axes of two tangent planes a kilometre
apart differ by less than 2e-4 rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from columba.planner.mission.schema import PX4_SITL_HOME

PX4_EARTH_RADIUS_M = 6_371_000.0  # CONSTANTS_RADIUS_OF_EARTH of PX4's lib/geo


@dataclass(frozen=True, slots=True)
class Geodetic:
    """A point on Earth: latitude, longitude [deg, WGS84] and altitude [m, AMSL]."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.lat_deg, (int, float)) and math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise ValueError(f"lat_deg: not a latitude in (-90, 90): {self.lat_deg!r}")
        if not (isinstance(self.lon_deg, (int, float)) and math.isfinite(self.lon_deg)
                and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"lon_deg: not a longitude in [-180, 180]: {self.lon_deg!r}")
        if not (isinstance(self.alt_m, (int, float)) and math.isfinite(self.alt_m) and abs(self.alt_m) < 100_000.0):
            raise ValueError(f"alt_m: not an altitude [m, AMSL]: {self.alt_m!r}")

    @classmethod
    def from_mavlink(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> Geodetic:
        """From GPS_GLOBAL_ORIGIN / HOME_POSITION fields (degE7, degE7, mm AMSL)."""
        return cls(lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000.0)

    def to_mavlink(self) -> tuple[int, int, int]:
        """(latitude degE7, longitude degE7, altitude mm AMSL)."""
        return round(self.lat_deg * 1e7), round(self.lon_deg * 1e7), round(self.alt_m * 1000.0)

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.lat_deg, self.lon_deg, self.alt_m)


# PX4 SITL's default home (Zurich): the simulator's and a mission's default anchor.
DEFAULT_ANCHOR = Geodetic(*PX4_SITL_HOME)


class Projection:
    """PX4's ``MapProjection`` about one reference point: geodetic <-> local NED [m]."""

    __slots__ = ("ref", "_lat0", "_lon0", "_sin0", "_cos0")

    def __init__(self, ref: Geodetic) -> None:
        self.ref = ref
        self._lat0 = math.radians(ref.lat_deg)
        self._lon0 = math.radians(ref.lon_deg)
        self._sin0 = math.sin(self._lat0)
        self._cos0 = math.cos(self._lat0)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float | None = None) -> tuple[float, float, float]:
        """(north, east, down) [m] of a geodetic point (down 0 when ``alt_m`` is None)."""
        lat, dlon = math.radians(lat_deg), math.radians(lon_deg) - self._lon0
        sin_lat, cos_lat, cos_dlon = math.sin(lat), math.cos(lat), math.cos(dlon)
        arg = min(1.0, max(-1.0, self._sin0 * sin_lat + self._cos0 * cos_lat * cos_dlon))
        c = math.acos(arg)
        k = c / math.sin(c) if c > 0.0 else 1.0
        north = k * (self._cos0 * sin_lat - self._sin0 * cos_lat * cos_dlon) * PX4_EARTH_RADIUS_M
        east = k * cos_lat * math.sin(dlon) * PX4_EARTH_RADIUS_M
        return north, east, 0.0 if alt_m is None else self.ref.alt_m - alt_m

    def to_geodetic(self, north_m: float, east_m: float, down_m: float = 0.0) -> tuple[float, float, float]:
        """(lat [deg], lon [deg], alt [m AMSL]) of a local NED point."""
        x, y = north_m / PX4_EARTH_RADIUS_M, east_m / PX4_EARTH_RADIUS_M
        c = math.hypot(x, y)
        alt = self.ref.alt_m - down_m
        if c == 0.0:
            return self.ref.lat_deg, self.ref.lon_deg, alt
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * self._sin0 + x * sin_c * self._cos0 / c)
        lon = self._lon0 + math.atan2(y * sin_c, c * self._cos0 * cos_c - x * self._sin0 * sin_c)
        return math.degrees(lat), (math.degrees(lon) + 180.0) % 360.0 - 180.0, alt


class LocalFrame:
    """One vehicle's local NED frame (about its EKF origin) seen from the mission plane.

    ``to_plane`` maps a local NED position to plane (x, y) and height up;
    ``from_plane`` maps back: what a position setpoint to that vehicle must say.
    ``offset_ned`` is where the origin lies in the plane's NED frame.
    """

    __slots__ = ("origin", "anchor", "_local", "_plane", "offset_ned", "shared")

    def __init__(self, origin: Geodetic, anchor: Geodetic = DEFAULT_ANCHOR) -> None:
        self.origin = origin
        self.anchor = anchor
        self._local = Projection(origin)
        self._plane = Projection(anchor)
        n, e, _ = self._plane.to_ned(origin.lat_deg, origin.lon_deg)
        self.offset_ned = (n, e)
        self.shared = origin.lat_deg == anchor.lat_deg and origin.lon_deg == anchor.lon_deg

    def to_plane(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """A local NED position [m] to plane (x, y) [m] and height above the origin [m, up]."""
        if self.shared:
            return east_m, north_m, -down_m
        lat, lon, _ = self._local.to_geodetic(north_m, east_m)
        n, e, _ = self._plane.to_ned(lat, lon)
        return e, n, -down_m

    def from_plane(self, x_m: float, y_m: float, up_m: float = 0.0) -> tuple[float, float, float]:
        """Plane (x, y) [m] and height up [m] to this vehicle's local NED [m]."""
        if self.shared:
            return y_m, x_m, -up_m
        lat, lon, _ = self._plane.to_geodetic(y_m, x_m)
        n, e, _ = self._local.to_ned(lat, lon)
        return n, e, -up_m

    def __repr__(self) -> str:
        return f"LocalFrame(origin={self.origin}, anchor={self.anchor})"


def plane_to_ned(xy: ArrayLike, altitude_m: ArrayLike = 0.0) -> NDArray[np.float64]:
    """Plane points ``(..., 2)`` [m] and altitude [m, up] to NED ``(..., 3)`` [m] (about the anchor)."""
    a = np.asarray(xy, dtype=float)
    alt = np.broadcast_to(np.asarray(altitude_m, dtype=float), a.shape[:-1])
    return np.stack([a[..., 1], a[..., 0], -alt], axis=-1)


def ned_to_plane(ned: ArrayLike) -> NDArray[np.float64]:
    """NED about the anchor ``(..., 3)`` (or north/east ``(..., 2)``) to plane ``(..., 2)`` [m]: (east, north).

    Only for NED in the plane's own frame: a vehicle's LOCAL_POSITION_NED goes
    through its :class:`LocalFrame` instead.
    """
    n = np.asarray(ned, dtype=float)
    return np.stack([n[..., 1], n[..., 0]], axis=-1)


def plane_velocity_to_ned(v_xy: ArrayLike, down_m_s: ArrayLike = 0.0) -> NDArray[np.float64]:
    """Plane velocity ``(..., 2)`` [m/s] to NED velocity ``(..., 3)`` [m/s]."""
    v = np.asarray(v_xy, dtype=float)
    d = np.broadcast_to(np.asarray(down_m_s, dtype=float), v.shape[:-1])
    return np.stack([v[..., 1], v[..., 0], d], axis=-1)


# The same mapping for one MAVLink sample's scalars, where a numpy call per sample
# would cost more than the rest of the conversion.
def ned_scalars_to_plane(north: float, east: float, down: float) -> tuple[float, float, float]:
    """One NED velocity [m/s] (or a point in the plane's own NED) to plane ``(x, y)`` and up."""
    return east, north, -down


def plane_scalars_to_ned(x: float, y: float, up: float = 0.0) -> tuple[float, float, float]:
    """One plane velocity [m/s] (or point) ``(x, y)`` and up to NED: ``(y, x, -up)``."""
    return y, x, -up
