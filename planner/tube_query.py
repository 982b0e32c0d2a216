"""The compiled tube query (numba): the nearest centre-line sample of every point.

:func:`project_points` is the one implementation behind
:meth:`columba.planner.tube.Tube.project`.  The nearest sample is found from a grid over
the tube's surroundings that stores, for every cell, the sample nearest to the cell's
centre; from there a descent along the centre line reaches the nearest sample (the
distance to the samples is unimodal along the curve near its foot), which is then refined
on the two segments next to it.  Points off the grid are searched exhaustively.  Only a
point about equidistant from two far-apart stretches of the centre line (well outside the
tube, near the medial axis of a doubling-back curve) can end on the farther one, and then
by at most the cell's diagonal.  ``cache=True`` keeps the machine code next to this file.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _dist2(px: float, py: float, c: np.ndarray, k: int) -> float:
    dx = px - c[k, 0]
    dy = py - c[k, 1]
    return dx * dx + dy * dy


@njit(cache=True, nogil=True)
def project_points(
    p: np.ndarray,  # (N, 2) points [m]
    c: np.ndarray,  # (M, 2) centre-line samples [m]
    s_tab: np.ndarray,  # (M,) arc length of each sample [m]
    r_tab: np.ndarray,  # (M,) radius at each sample [m]
    t_start: np.ndarray,  # (2,) unit tangent at the start terminal
    t_end: np.ndarray,  # (2,) unit tangent at the finishing line
    seed: np.ndarray,  # (GX, GY) int32: nearest sample to each cell centre
    x0: float,
    y0: float,
    h: float,  # grid origin [m] and cell size [m]
):
    n = p.shape[0]
    m = c.shape[0]
    gx, gy = seed.shape
    s = np.empty(n)
    along = np.empty(n)
    foot = np.empty((n, 2))
    tangent = np.empty((n, 2))
    normal = np.empty((n, 2))
    lateral = np.empty(n)
    offset = np.empty(n)
    radius = np.empty(n)
    length = s_tab[m - 1]
    t0x, t0y = t_start[0], t_start[1]
    tex, tey = t_end[0], t_end[1]
    for i in range(n):
        px = p[i, 0]
        py = p[i, 1]
        ix = int(math.floor((px - x0) / h))
        iy = int(math.floor((py - y0) / h))
        if 0 <= ix < gx and 0 <= iy < gy:
            k = seed[ix, iy]
            d = _dist2(px, py, c, k)
            while k + 1 < m:
                dn = _dist2(px, py, c, k + 1)
                if dn < d:
                    k += 1
                    d = dn
                else:
                    break
            while k > 0:
                dn = _dist2(px, py, c, k - 1)
                if dn < d:
                    k -= 1
                    d = dn
                else:
                    break
        else:
            k = 0
            d = _dist2(px, py, c, 0)
            for j in range(1, m):
                dj = _dist2(px, py, c, j)
                if dj < d:
                    d = dj
                    k = j
        # refine on the two segments adjacent to the nearest sample
        best_d2 = np.inf
        best_a = 0
        best_u = 0.0
        for a in (k - 1, k):
            a = min(max(a, 0), m - 2)
            abx = c[a + 1, 0] - c[a, 0]
            aby = c[a + 1, 1] - c[a, 1]
            len2 = abx * abx + aby * aby
            u = ((px - c[a, 0]) * abx + (py - c[a, 1]) * aby) / len2
            u = min(max(u, 0.0), 1.0)
            fx = c[a, 0] + u * abx
            fy = c[a, 1] + u * aby
            d2 = (px - fx) ** 2 + (py - fy) ** 2
            if d2 < best_d2:
                best_d2 = d2
                best_a = a
                best_u = u
        a = best_a
        u = best_u
        si = s_tab[a] + u * (s_tab[a + 1] - s_tab[a])
        abx = c[a + 1, 0] - c[a, 0]
        aby = c[a + 1, 1] - c[a, 1]
        fx = c[a, 0] + u * abx
        fy = c[a, 1] + u * aby
        norm = math.sqrt(abx * abx + aby * aby)
        tx = abx / norm
        ty = aby / norm
        relx = px - fx
        rely = py - fy
        s[i] = si
        foot[i, 0] = fx
        foot[i, 1] = fy
        tangent[i, 0] = tx
        tangent[i, 1] = ty
        normal[i, 0] = -ty
        normal[i, 1] = tx
        lateral[i] = -relx * ty + rely * tx
        offset[i] = math.sqrt(relx * relx + rely * rely)
        radius[i] = r_tab[a] + u * (r_tab[a + 1] - r_tab[a])
        al = si
        if si >= length - 1e-9:
            al += max(0.0, (px - c[m - 1, 0]) * tex + (py - c[m - 1, 1]) * tey)
        if si <= 1e-9:
            al += min(0.0, (px - c[0, 0]) * t0x + (py - c[0, 1]) * t0y)
        along[i] = al
    return s, along, foot, tangent, normal, lateral, offset, radius
