"""Figures of a simulated swarm passage, like the paper's Figures 6-9.

* :func:`snapshots_figure` -- the swarm at four instants in the tube, vehicles drawn as
  discs of radius ``r_p`` coloured by hierarchy level (Figure 6: leader yellow, first
  level blue, second green, third red; deeper levels purple).
* :func:`min_distance_figure` -- minimum inter-vehicle distance over time with the
  ``r_p`` (paper) and ``2 r_p`` (discs touch) lines (Figure 7).
* :func:`boundary_distance_figure` -- minimum distance to the tube boundary over time
  of the vehicles still in the tube (Figure 8).
* :func:`trajectories_figure` -- every vehicle's path (Figure 9).

:func:`write_swarm_figures` writes all four PNGs into a directory.  Observers only: they
take a finished :class:`columba.planner.swarm.simulation.SimResult`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import columba.gcs.figures  # noqa: F401  (selects the Agg backend before pyplot loads)
from columba.gcs.figures.tube import draw_tube
from columba.planner.mission.schema import Mission

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from columba.planner.swarm.simulation import SimResult

LEVEL_COLOURS = ("gold", "tab:blue", "tab:green", "tab:red")
DEEPER_COLOUR = "tab:purple"
LEVEL_NAMES = ("leader", "first level", "second level", "third level")


def level_colour(level: int) -> str:
    return LEVEL_COLOURS[level] if level < len(LEVEL_COLOURS) else DEEPER_COLOUR


def _colours(result: "SimResult") -> list[str]:
    return [level_colour(result.hierarchy.level.get(sysid, 0)) for sysid in result.ids]


def _frame(ax: "Axes", result: "SimResult", mission: Mission | None) -> None:
    draw_tube(ax, result.tube, mission, label=False)
    if mission is None or mission.tube.given is not None or mission.tube.sine is not None:
        left, right = result.tube.boundaries()
        pts = np.vstack([left, right])
        pad = 1.0
        ax.set_xlim(pts[:, 0].min() - pad, pts[:, 0].max() + pad + result.params.exit_distance_m)
        ax.set_ylim(pts[:, 1].min() - pad, pts[:, 1].max() + pad)


def _title(result: "SimResult") -> str:
    m = result.metrics
    t = m["pass_through_time_s"]
    done = f"pass-through {t:.2f} s" if t is not None else "did not complete"
    return f"{result.controller}, N = {result.n}: {done}"


def snapshots_figure(result: "SimResult", mission: Mission | None = None, *, frames: int = 4) -> Any:
    """The swarm at ``frames`` instants evenly spread over the run (Figure 6)."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    times = result.times_s
    picks = np.unique(np.linspace(0, len(times) - 1, frames).round().astype(int))
    # wide scenes (the sinusoidal tube) stack the frames; squarish ones (Table 2) tile 2 x 2
    probe = plt.figure()
    probe_ax = probe.add_subplot()
    _frame(probe_ax, result, mission)
    (x0, x1), (y0, y1) = probe_ax.get_xlim(), probe_ax.get_ylim()
    plt.close(probe)
    aspect = (x1 - x0) / max(y1 - y0, 1e-9)
    cols = 1 if aspect >= 2.0 or len(picks) < 4 else 2
    rows = int(np.ceil(len(picks) / cols))
    panel_w = 9.0 / cols
    fig, axes = plt.subplots(rows, cols, figsize=(9.0, rows * (panel_w / aspect + 0.9) + 0.5), dpi=110,
                             squeeze=False)
    colours = _colours(result)
    r_p = result.params.r_p
    flat = axes.ravel()
    for ax, k in zip(flat, picks):
        _frame(ax, result, mission)
        discs = [Circle(tuple(p), r_p) for p in result.positions[k]]
        ax.add_collection(PatchCollection(discs, facecolors=colours, edgecolors="k", linewidths=0.4, zorder=6))
        ax.set_title(f"t = {times[k]:.2f} s", fontsize=9)
    for ax in flat[len(picks):]:
        ax.set_visible(False)
    levels = sorted(set(result.hierarchy.level.get(i, 0) for i in result.ids))
    handles = [Line2D([], [], marker="o", linestyle="", markerfacecolor=level_colour(lv), markeredgecolor="k",
                      label=LEVEL_NAMES[lv] if lv < len(LEVEL_NAMES) else f"level {lv}") for lv in levels]
    fig.suptitle(_title(result), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.965), fontsize=8, ncol=len(handles),
               frameon=False)
    return fig


def min_distance_figure(result: "SimResult") -> Any:
    """Minimum pairwise distance over time (Figure 7)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 3.4), dpi=110)
    sep = np.where(np.isfinite(result.min_separation_series_m), result.min_separation_series_m, np.nan)
    ax.plot(result.series_time_s, sep, color="tab:blue", linewidth=1.2, label="min inter-vehicle distance")
    r_p = result.params.r_p
    ax.axhline(r_p, color="tab:orange", linestyle="--", linewidth=1.0, label=f"r_p = {r_p:g} m (paper)")
    ax.axhline(2 * r_p, color="tab:red", linestyle=":", linewidth=1.0, label=f"2 r_p = {2 * r_p:g} m (discs touch)")
    m = result.metrics
    if m["min_separation_m"] is not None:
        ax.plot([m["min_separation_time_s"]], [m["min_separation_m"]], "v", color="k",
                label=f"minimum {m['min_separation_m']:.3f} m")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_ylim(bottom=0.0)
    ax.set_title(_title(result) + f"; conflicts < 2 r_p: {m['conflicts']}, < r_p: {m['conflicts_rp']}", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def boundary_distance_figure(result: "SimResult") -> Any:
    """Minimum distance to the tube boundary over time (Figure 8)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 3.4), dpi=110)
    bnd = np.where(np.isfinite(result.min_boundary_series_m), result.min_boundary_series_m, np.nan)
    ax.plot(result.series_time_s, bnd, color="tab:green", linewidth=1.2, label="min distance to the boundary")
    ax.axhline(0.0, color="tab:red", linestyle=":", linewidth=1.0, label="boundary (exit below)")
    ax.axhline(result.params.r_p, color="tab:orange", linestyle="--", linewidth=1.0,
               label=f"r_p = {result.params.r_p:g} m")
    m = result.metrics
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title(_title(result) + f"; exits: {m['tube_exits']}", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def trajectories_figure(result: "SimResult", mission: Mission | None = None) -> Any:
    """Every vehicle's path, coloured by hierarchy level (Figure 9)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.0, 4.2), dpi=110)
    _frame(ax, result, mission)
    for k, colour in enumerate(_colours(result)):
        path = result.positions[:, k, :]
        ax.plot(path[:, 0], path[:, 1], color=colour, linewidth=0.9, zorder=6)
        ax.plot(*path[0], "o", color=colour, markersize=3, markeredgecolor="k", markeredgewidth=0.3, zorder=7)
    ax.set_title(_title(result), fontsize=10)
    fig.tight_layout()
    return fig


def write_swarm_figures(result: "SimResult", out_dir: str | Path, mission: Mission | None = None) -> list[Path]:
    """Write ``<controller>_{snapshots,min_distance,boundary_distance,trajectories}.png``
    into ``out_dir`` (created if needed); returns the paths."""
    import matplotlib.pyplot as plt

    if len(result.times_s) == 0:
        raise ValueError("the run was simulated without recording trajectories")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    makers = {
        "snapshots": lambda: snapshots_figure(result, mission),
        "min_distance": lambda: min_distance_figure(result),
        "boundary_distance": lambda: boundary_distance_figure(result),
        "trajectories": lambda: trajectories_figure(result, mission),
    }
    paths = []
    for name, make in makers.items():
        fig = make()
        path = out / f"{result.controller}_{name}.png"
        try:
            fig.savefig(path, format="png")
        finally:
            plt.close(fig)
        paths.append(path)
    return paths
