"""The virtual tube among its obstacles, like the paper's Figure 14.

:func:`draw_tube` draws onto an existing axes (other figures reuse it as their
background); :func:`write_plan_figure` writes a whole PNG for ``columba plan --plot``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import columba.gcs.figures  # noqa: F401  (selects the Agg backend before pyplot loads)
from columba.planner.mission.schema import Mission
from columba.planner.tube import Tube

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from columba.planner.path.planning import PlanResult

OBSTACLE_COLOUR = "0.55"
TUBE_COLOUR = "tab:blue"


def draw_obstacles(ax: "Axes", mission: Mission) -> None:
    """Discs and polygons of the mission's environment, and its bounds."""
    from matplotlib.patches import Circle, Polygon, Rectangle

    env = mission.environment
    x0, x1, y0, y1 = env.bounds
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="0.3", linewidth=0.8))
    for k, obs in enumerate(env.obstacles):
        ax.add_patch(Circle(obs.center, obs.radius, facecolor=OBSTACLE_COLOUR, edgecolor="0.25", zorder=2))
        ax.annotate(str(k + 1), obs.center, ha="center", va="center", fontsize=8, color="white", zorder=3)
    for poly in env.polygons:
        ax.add_patch(Polygon(poly.vertices, closed=True, facecolor=OBSTACLE_COLOUR, edgecolor="0.25", zorder=2))


def draw_tube(ax: "Axes", tube: Tube, mission: Mission | None = None, *, label: bool = True) -> None:
    """Draw obstacles (if ``mission``), start and goal, the tube boundary and centre line.

    The tube interior is shaded; the boundary curves are the centre line offset by the
    radius along the left normal.  Axes are set to equal aspect (and to the mission's
    bounds when a mission is given).
    """
    left, right = tube.boundaries()
    if mission is not None:
        draw_obstacles(ax, mission)
    ring = np.vstack([left, right[::-1]])
    ax.fill(ring[:, 0], ring[:, 1], color=TUBE_COLOUR, alpha=0.15, linewidth=0, zorder=1)
    ax.plot(left[:, 0], left[:, 1], color=TUBE_COLOUR, linewidth=1.2, zorder=4,
            label="tube boundary" if label else None)
    ax.plot(right[:, 0], right[:, 1], color=TUBE_COLOUR, linewidth=1.2, zorder=4)
    ax.plot(tube.centerline[:, 0], tube.centerline[:, 1], "--", color="tab:red", linewidth=1.0, zorder=4,
            label="centre line" if label else None)
    # Start terminal and finishing line: the end cross-sections.
    for k in (0, -1):
        ax.plot([left[k, 0], right[k, 0]], [left[k, 1], right[k, 1]], color="k", linewidth=1.0, zorder=4)
    start = mission.route.start if mission is not None and mission.tube.given is None and mission.tube.sine is None else tube.start
    goal = mission.route.goal if mission is not None and mission.tube.given is None and mission.tube.sine is None else tube.end
    ax.plot(*start, "o", color="tab:green", markersize=7, zorder=5, label="start" if label else None)
    ax.plot(*goal, "*", color="tab:orange", markersize=11, zorder=5, label="goal" if label else None)
    ax.set_aspect("equal")
    if mission is not None and mission.tube.given is None and mission.tube.sine is None:
        x0, x1, y0, y1 = mission.environment.bounds
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plan_figure(mission: Mission, plan: "PlanResult") -> Any:
    """A matplotlib Figure of a plan: obstacles, tube, centre line, waypoints."""
    import matplotlib.pyplot as plt

    left, right = plan.tube.boundaries()
    pts = np.vstack([left, right])
    x0, x1, y0, y1 = mission.environment.bounds
    if mission.tube.given is not None or mission.tube.sine is not None:
        x0, x1, y0, y1 = pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    fig, ax = plt.subplots(figsize=(7.0, float(np.clip(7.0 * aspect, 2.8, 7.0)) + 0.8), dpi=120)
    draw_tube(ax, plan.tube, mission)
    w = np.asarray(plan.waypoints)
    if plan.planner not in ("given", "sine", "exact"):
        ax.plot(w[:, 0], w[:, 1], ".", color="k", markersize=5, zorder=5, label="waypoints")
    title = f"{mission.id}: {plan.planner}"
    if plan.ratio_to_exact is not None:
        title += f", path {plan.path_length_m:.3f} m ({plan.ratio_to_exact:.4f} x exact)"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="best", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    return fig


def write_plan_figure(path: str | Path, mission: Mission, plan: "PlanResult") -> Path:
    """Write the plan figure as a PNG to ``path``; returns the path."""
    import matplotlib.pyplot as plt

    out = Path(path)
    fig = plan_figure(mission, plan)
    try:
        fig.savefig(out, format="png")
    finally:
        plt.close(fig)
    return out
