"""Fitting a virtual tube to planned waypoints (METHOD.md sections 2 and 3).

1. Generating curve.  A clamped uniform *quadratic B-spline* whose control polygon is
   the planned polyline with two extra control points on each side of every interior
   waypoint (at ``corner_m`` along the adjacent segments).  Between those points the
   spline is exactly the polyline; around each waypoint it is a parabola tangent to
   both segments, so the curve is C1 and departs from the (feasible) polyline only
   inside a small neighbourhood of each corner.
2. Clearance repair.  Rounding a corner moves the curve toward the inside of the
   turn, which for a path wrapped around an obstacle is toward the obstacle.  Fine
   samples (``spacing_m``) closer than ``min_radius_m + margin`` to an obstacle are
   pushed out along the distance gradient to exactly that distance, then lightly
   re-smoothed and pushed again, ending with a push, so the final samples keep the
   clearance.  The moves are sub-millimetre to a few millimetres.
3. Radius.  The raw radius at each sample is the true clearance of the curve there --
   the smaller of the continuous clearances of the two chords meeting at the sample
   (so it holds between samples too) -- capped at ``max_radius_m``.  It is then
   smoothed in a way that can only lower it:

   * slope limit: ``r_L(s) = min_s' r_raw(s') + k |s - s'|`` (``k = max_slope``);
     this is the largest ``k``-Lipschitz function below ``r_raw`` and keeps
     ``|dr/ds|`` small, which :class:`~columba.planner.tube.Tube`'s boundary model needs;
   * if ``smoothing_m = h > 0``: erosion (minimum over ``|s - s'| <= h``) followed by
     two moving averages of half-width ``h / 2``.  Each averaged value is a mean of
     eroded values taken within ``h`` of ``s``, each of which is no larger than
     ``r_L(s)``, so the result never exceeds the raw clearance;

   and finally clamped to ``r_raw`` (a no-op up to rounding).  The tube is therefore
   never larger than the true clearance anywhere along the fine-sampled curve after
   smoothing.  If anywhere it ends up below ``min_radius_m`` a :class:`TubeFitError`
   names where.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline

from columba.planner.mission.geometry import Obstacles
from columba.planner.tube import Tube

FloatArray = NDArray[np.float64]

#: Extra distance [m] a repaired sample keeps beyond the required clearance, so that the
#: chords between fine samples (sagitta below 0.2 mm at 2 cm spacing) still keep it.
REPAIR_MARGIN_M = 1e-3


class TubeFitError(ValueError):
    """The tube cannot be fitted with the required minimum radius."""


def _control_polygon(path: FloatArray, corner_m: float) -> FloatArray:
    ctrl = [path[0]]
    for k in range(1, path.shape[0] - 1):
        a, v, b = path[k - 1], path[k], path[k + 1]
        la, lb = np.linalg.norm(v - a), np.linalg.norm(b - v)
        ea = min(corner_m, 0.3 * la)
        eb = min(corner_m, 0.3 * lb)
        ctrl.append(v + (a - v) * (ea / la))
        ctrl.append(v)
        ctrl.append(v + (b - v) * (eb / lb))
    ctrl.append(path[-1])
    return np.asarray(ctrl)


def generating_curve(path: ArrayLike, *, corner_m: float = 0.3, spacing_m: float = 0.02) -> FloatArray:
    """Quadratic B-spline through the polyline's corners, sampled every ``spacing_m``."""
    p = np.asarray(path, dtype=float)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
    p = p[keep]
    if p.shape[0] < 2:
        raise TubeFitError("the path has zero length")
    if p.shape[0] == 2:
        ctrl = p
        k = 1
    else:
        ctrl = _control_polygon(p, corner_m)
        k = 2
    n = ctrl.shape[0]
    inner = np.arange(1, n - k) / (n - k)
    knots = np.concatenate([np.zeros(k + 1), inner, np.ones(k + 1)])
    spline = BSpline(knots, ctrl, k)
    # Dense in the parameter first, then resampled uniformly by arc length.
    u = np.linspace(0.0, 1.0, 40 * n + 200)
    dense = spline(u)
    return resample_uniform(dense, spacing_m)


def resample_uniform(points: FloatArray, spacing_m: float) -> FloatArray:
    """Resample a polyline at (almost exactly) uniform arc length ``<= spacing_m``."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    u = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])])


def _gradient(obstacles: Obstacles, p: FloatArray, h: float = 1e-6) -> FloatArray:
    gx = obstacles.distance(p + [h, 0.0]) - obstacles.distance(p - [h, 0.0])
    gy = obstacles.distance(p + [0.0, h]) - obstacles.distance(p - [0.0, h])
    g = np.column_stack([gx, gy]) / (2 * h)
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    return g / np.where(norm > 0, norm, 1.0)


def _push_out(obstacles: Obstacles, c: FloatArray, target_m: float) -> FloatArray:
    """Move interior samples closer than ``target_m`` out to ``target_m``."""
    c = c.copy()
    for _ in range(5):
        d = obstacles.distance(c)
        bad = np.nonzero(d < target_m - 1e-12)[0]
        bad = bad[(bad > 0) & (bad < c.shape[0] - 1)]
        if bad.size == 0:
            break
        c[bad] += (target_m - d[bad])[:, None] * _gradient(obstacles, c[bad])
    return c


def repair_clearance(obstacles: Obstacles, curve: FloatArray, clearance_m: float, rounds: int = 3) -> FloatArray:
    """Push-smooth-push so every interior sample keeps ``clearance_m + REPAIR_MARGIN_M``."""
    if obstacles.count == 0:
        return curve
    target = clearance_m + REPAIR_MARGIN_M
    c = _push_out(obstacles, curve, target)
    for _ in range(rounds):
        if np.array_equal(c, curve):
            break
        smooth = c.copy()
        smooth[1:-1] = 0.25 * c[:-2] + 0.5 * c[1:-1] + 0.25 * c[2:]
        c = _push_out(obstacles, smooth, target)
    return c


def chord_clearance(obstacles: Obstacles, curve: FloatArray) -> FloatArray:
    """Clearance [m] at each sample: min continuous clearance of its adjacent chords."""
    seg = obstacles.segment_clearance(curve[:-1], curve[1:])
    out = np.empty(curve.shape[0])
    out[0] = seg[0]
    out[-1] = seg[-1]
    out[1:-1] = np.minimum(seg[:-1], seg[1:])
    return out


def _lipschitz_envelope(s: FloatArray, r: FloatArray, slope: float) -> FloatArray:
    """``min_j r_j + slope |s_i - s_j|`` for ascending ``s``, in O(n): the cones from
    behind are ``slope s_i + min_{j <= i} (r_j - slope s_j)``, those from ahead
    ``-slope s_i + min_{j >= i} (r_j + slope s_j)`` (running minima; the n x n form took
    47 ms for a 58 m tube, the time budget of a whole replan)."""
    behind = slope * s + np.minimum.accumulate(r - slope * s)
    ahead = -slope * s + np.minimum.accumulate((r + slope * s)[::-1])[::-1]
    return np.minimum(np.minimum(behind, ahead), r)


def _window_min(r: FloatArray, half: int) -> FloatArray:
    padded = np.pad(r, half, mode="edge")
    view = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return view.min(axis=1)


def _window_mean(r: FloatArray, half: int) -> FloatArray:
    padded = np.pad(r, half, mode="edge")
    view = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return view.mean(axis=1)


def smooth_radius(s: FloatArray, raw: FloatArray, *, smoothing_m: float, max_slope: float) -> FloatArray:
    """Smoothed radius that is never above ``raw`` (see the module docstring)."""
    r = _lipschitz_envelope(s, raw, max_slope)
    ds = float(np.median(np.diff(s)))
    half = int(np.floor(smoothing_m / ds)) if smoothing_m > 0 else 0
    if half >= 2:
        r = _window_min(r, half)
        quarter = half // 2
        r = _window_mean(_window_mean(r, quarter), quarter)
    return np.minimum(r, raw)


def fit_tube(
    path: ArrayLike,
    obstacles: Obstacles,
    *,
    min_radius_m: float,
    max_radius_m: float,
    smoothing_m: float = 0.0,
    max_slope: float = 0.5,
    spacing_m: float = 0.02,
    corner_m: float = 0.3,
) -> Tube:
    """The tube around a planned polyline ``path`` (start and goal included).

    ``path`` must keep ``min_radius_m`` of clearance on every segment (the planners
    guarantee it); the returned tube's radius is in ``[min_radius_m, max_radius_m]``
    and no larger than the true clearance at any centre-line sample.
    """
    curve = generating_curve(path, corner_m=corner_m, spacing_m=spacing_m)
    curve = repair_clearance(obstacles, curve, min_radius_m)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    if obstacles.count:
        raw = np.minimum(chord_clearance(obstacles, curve), max_radius_m)
    else:
        raw = np.full(curve.shape[0], max_radius_m)
    radius = smooth_radius(s, raw, smoothing_m=smoothing_m, max_slope=max_slope)
    k = int(np.argmin(radius))
    if radius[k] < min_radius_m:
        x, y = curve[k]
        raise TubeFitError(
            f"tube radius {radius[k]:.3f} m at ({x:.2f}, {y:.2f}) (arc length {s[k]:.2f} m) "
            f"is below tube.min_radius_m = {min_radius_m:g} m"
        )
    return Tube.from_samples(curve, radius, spacing=None)
