"""Start formations: packing the swarm into the tube's start terminal.

``grid``: rows across the tube, one row every ``pitch`` metres of arc length starting
``wall_margin_m`` inside the start terminal and going forward; in each row the slots
are ``pitch`` apart, symmetric about the centre line (one on it), as many as fit at
least ``wall_margin_m + jitter_m`` inside the boundary.  ``hex``: the same, with rows
``pitch * sqrt(3) / 2`` apart and every other row shifted by ``pitch / 2`` (hexagonal
packing, about 15 % denser: for long swarms in narrow tubes).  A slot closer than ``pitch``
to an already placed vehicle (which happens on the inside of a bend) is skipped.
``pitch = spacing_m + 2 jitter_m``, so after each vehicle is moved by a seeded random
offset of at most ``jitter_m`` every pair is still at least ``spacing_m`` apart and every
vehicle at least ``wall_margin_m`` inside the tube.

Rows are returned front first, slots nearest the centre line first: vehicle 0 (the
top leader in sysid order) is at the front of the formation, at most ``pitch / 2`` off
the centre line, and the followers pack in behind it.
``wall_margin_m`` defaults to half the spacing.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from columba.planner.mission.schema import FormationSpec
from columba.planner.tube import Tube

FloatArray = NDArray[np.float64]


def start_positions(tube: Tube, count: int, formation: FormationSpec | None = None) -> FloatArray:
    """``count`` start positions [m; (count, 2)] inside the tube's start terminal.

    Raises:
        ValueError: if the swarm does not fit in the tube at the requested spacing.
    """
    formation = FormationSpec() if formation is None else formation
    if count < 1:
        raise ValueError("count must be at least 1")
    jitter = float(formation.jitter_m)
    pitch = float(formation.spacing_m) + 2.0 * jitter
    margin = getattr(formation, "wall_margin_m", None)
    margin = 0.5 * float(formation.spacing_m) if margin is None else float(margin)
    need = margin + jitter  # required boundary distance of a slot before jitter
    hexagonal = formation.kind == "hex"
    row_step = pitch * (np.sqrt(3.0) / 2.0 if hexagonal else 1.0)

    placed: list[FloatArray] = []
    row_of: list[int] = []
    lateral_of: list[float] = []
    s = margin
    row = 0
    limit = tube.length - margin
    while len(placed) < count:
        if s > limit:
            raise ValueError(
                f"swarm.formation: {count} vehicles at spacing {formation.spacing_m} m "
                f"(jitter {jitter} m) do not fit in the {tube.length:.1f} m tube "
                f"(placed {len(placed)})"
            )
        half = float(tube.radius_at(s)) - need
        if half >= 0:
            if hexagonal and row % 2 == 1:
                k_max = int(np.floor(half / pitch - 0.5 + 1e-9))
                lats = (np.arange(-k_max - 1, k_max + 1) + 0.5) * pitch if k_max >= 0 else np.empty(0)
            else:
                k_max = int(np.floor(half / pitch + 1e-9))
                lats = np.arange(-k_max, k_max + 1) * pitch
            m = max(len(lats), 1)
            # centre slot first so a row with one vehicle is on the centre line
            lats = lats[np.argsort(np.abs(lats), kind="stable")]
            foot = tube.point_at(s)
            normal = np.array([-tube.tangent_at(s)[1], tube.tangent_at(s)[0]])
            cand = foot[None, :] + lats[:, None] * normal[None, :]
            proj = tube.project(cand)
            ok = proj.boundary_distance >= need - 1e-9
            tree = cKDTree(np.array(placed)) if placed else None
            for k in np.flatnonzero(ok):
                if len(placed) >= count:
                    break
                c = cand[k]
                if tree is not None and tree.query_ball_point(c, pitch - 1e-9):
                    continue
                if any(np.hypot(*(c - q)) < pitch - 1e-9 for q in placed[-m:]):
                    continue
                placed.append(c)
                row_of.append(row)
                lateral_of.append(abs(float(lats[k])))
        s += row_step
        row += 1

    pos = np.array(placed)
    order = np.lexsort((np.array(lateral_of), -np.array(row_of)))  # front row first
    pos = pos[order]
    if jitter > 0:
        rng = np.random.default_rng(formation.seed)
        ang = rng.uniform(0.0, 2.0 * np.pi, count)
        rad = jitter * np.sqrt(rng.uniform(0.0, 1.0, count))
        pos = pos + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
    return pos
