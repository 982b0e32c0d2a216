"""The one place the paper's plane meets MAVLink's local NED frame.

Plane (x, y) [m] maps to NED as x -> east, y -> north; altitude ``h`` [m] up is
``down = -h``.  All simulated vehicles of a mission share one local NED origin, the
plane's origin (as a motion-capture swarm setup does), so LOCAL_POSITION_NED north/east
are directly the plane's y/x.  Velocities map the same way.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def plane_to_ned(xy: ArrayLike, altitude_m: ArrayLike = 0.0) -> NDArray[np.float64]:
    """Plane points ``(..., 2)`` [m] and altitude [m, up] to NED ``(..., 3)`` [m]."""
    a = np.asarray(xy, dtype=float)
    alt = np.broadcast_to(np.asarray(altitude_m, dtype=float), a.shape[:-1])
    return np.stack([a[..., 1], a[..., 0], -alt], axis=-1)


def ned_to_plane(ned: ArrayLike) -> NDArray[np.float64]:
    """NED ``(..., 3)`` (or north/east ``(..., 2)``) to plane ``(..., 2)`` [m]: (east, north)."""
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
    """One NED point [m] or velocity [m/s] to plane ``(x, y)`` and up: ``(east, north, -down)``."""
    return east, north, -down


def plane_scalars_to_ned(x: float, y: float, up: float = 0.0) -> tuple[float, float, float]:
    """One plane point [m] or velocity [m/s] ``(x, y)`` and up to NED: ``(y, x, -up)``."""
    return y, x, -up
