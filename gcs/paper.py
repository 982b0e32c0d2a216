"""``columba paper --out DIR``: the paper's tables and figures reproduced, in one report.

:func:`build_paper` runs everything offline (the planners of ``planner/path``, the
simulator of ``columba simulate``, the figures of ``gcs/figures``) and writes into DIR:

* ``report.md`` -- Table 1 (the hierarchy), Table 3 (the four planners next to the
  paper's lengths and times, with the exact optimum and why 7.117 m and 7.013 m cross
  obstacle 2), and the paper's claims (11 s, 12 s, > r_p, > 0.4 m to the boundary, ~4 s
  in Figure 15) next to ours, each disagreement explained with a number (the distance
  and capacity bounds of :mod:`columba.planner.swarm.capacity`, the runs with the paper's
  parameters);
* ``paper.json`` -- every number the report states, and the runs' metrics it took them
  from;
* ``figures/`` -- PNGs: Figures 6-9 (pigeon on the section 5.1 tube; the paper's
  parameters and Columba's defaults), 10-13 (the flocking baseline there; its defaults
  and, when ``configs/flocking_tuned.toml`` exists, the tuned set), 14 (Table 2's PIO
  tube) and 15 (Table 2's passage, with its distance figures).

Everything is seeded (the missions' seeds; Table 3 over ``seeds`` planner seeds), so the
same settings give the same report.  ``quick`` (the test suite's version) plans Table 3
with one seed and skips the figures of the runs the report only quotes.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CONFIG_NAMES = ("paper_fig6.toml", "sine_tube.toml", "paper_table2.toml")

# The paper's Table 1: vehicle -> leaders (METHOD.md section 4)
PAPER_TABLE1: dict[int, tuple[int, ...]] = {
    1: (), 2: (1,), 3: (1,), 4: (1,), 5: (1, 2), 6: (1, 3), 7: (1, 4), 8: (1, 2, 5), 9: (1, 3, 6), 10: (1, 4, 7),
}
LEVEL_NAMES = ("leader", "first", "second", "third")
# The paper's Table 3: path length [m], run time [s] (MATLAB, i5-11300H)
PAPER_TABLE3: dict[str, tuple[float, float]] = {
    "pso": (8.037, 1.216), "pio": (7.117, 1.536), "pppio": (7.013, 1.704), "ga": (9.282, 1.449),
}
PAPER_PASS_PIGEON_S = 11.0  # section 5.1, Figure 6
PAPER_PASS_FLOCKING_S = 12.0  # section 5.1, Figure 10 (and it leaves the tube)
PAPER_BOUNDARY_M = 0.4  # section 5.1, Figure 8: min distance to the boundary above this
PAPER_PASS_TABLE2_S = 4.0  # Figure 15, read off the figure: about 4 s
AGREE_TIME = 0.15  # a time agrees within 15 %


@dataclass(frozen=True)
class PaperSettings:
    out_dir: Path
    seeds: int = 5  # Table 3: planner seeds 0 .. seeds-1 per planner
    quick: bool = False  # the test suite's version: one seed, fewer figures
    configs: Path | None = None  # where the missions are (default: the shipped configs)


def _configs(settings: PaperSettings) -> Path:
    if settings.configs is not None:
        return Path(settings.configs)
    from columba.gcs.demo import shipped_configs_dir

    found = shipped_configs_dir()
    if found is None:
        raise FileNotFoundError("the shipped missions (configs/) are not installed")
    return found


def _num(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


# ---------------------------------------------------------------------- tables
def table1() -> list[dict[str, Any]]:
    """Our Table 1 (:meth:`Hierarchy.table1`) next to the paper's."""
    from columba.planner.swarm.hierarchy import Hierarchy

    h = Hierarchy.table1()
    return [{"vehicle": v, "level": h.level[v], "level_name": LEVEL_NAMES[h.level[v]],
             "leaders": list(h.leaders[v]), "paper_leaders": list(PAPER_TABLE1[v]),
             "same": tuple(sorted(h.leaders[v])) == PAPER_TABLE1[v]} for v in sorted(h.level)]


def table3(mission_path: Path, seeds: int) -> dict[str, Any]:
    """The four planners on Table 2 over ``seeds`` seeds, the exact optimum, and the
    shortest path that touches no obstacle at all (the note on obstacle 2)."""
    from columba.planner.mission.geometry import Obstacles
    from columba.planner.mission.loading import load_mission
    from columba.planner.path.exact import shortest_path
    from columba.planner.path.planning import plan_mission

    mission = load_mission(mission_path)
    rows = []
    exact_len = None
    for planner, (paper_len, paper_t) in PAPER_TABLE3.items():
        lengths, times, free = [], [], []
        for seed in range(seeds):
            t0 = time.perf_counter()
            plan = plan_mission(mission, algorithm=planner, seed=seed)
            times.append(time.perf_counter() - t0)
            lengths.append(plan.path_length_m)
            free.append(bool(plan.feasible))
            exact_len = plan.exact_length_m
        rows.append({"planner": planner, "paper_length_m": paper_len, "paper_time_s": paper_t,
                     "length_m": statistics.median(lengths), "lengths_m": lengths,
                     "time_s": statistics.median(times), "collision_free": all(free), "seeds": seeds})
    obstacles = Obstacles.from_environment(mission.environment)
    start, goal = np.asarray(mission.route.start, float), np.asarray(mission.route.goal, float)
    touching = shortest_path(obstacles, start, goal, 0.0, mission.environment.bounds).length_m
    clearance = float(mission.tube.min_radius_m)
    straight = float(np.linalg.norm(goal - start))
    # which obstacle the straight line crosses (the one any path shorter than `touching` must enter)
    line = np.linspace(start, goal, 2001)
    d_each = obstacles.distances_each(line)
    crossed = [k + 1 for k in range(d_each.shape[1]) if d_each[:, k].min() < 0]
    for row in rows:
        row["ratio_to_exact"] = row["length_m"] / exact_len if exact_len else None
        row["paper_crosses_obstacle"] = row["paper_length_m"] < touching
    return {"rows": rows, "exact_length_m": exact_len, "clearance_m": clearance,
            "shortest_touching_nothing_m": touching, "straight_line_m": straight,
            "straight_line_crosses": crossed, "start": start.tolist(), "goal": goal.tolist()}


# ---------------------------------------------------------------------- runs
def _runs(configs: Path, quick: bool) -> dict[str, tuple[Any, Any]]:
    """name -> (SimResult, mission): every passage the report quotes."""
    from columba.planner.mission.loading import load_mission
    from columba.planner.swarm.control import PAPER
    from columba.planner.swarm.flocking import tuned_file, tuned_params
    from columba.planner.swarm.simulation import mission_tube, simulate

    fig6 = load_mission(configs / "paper_fig6.toml")
    sine = load_mission(configs / "sine_tube.toml")
    table2 = load_mission(configs / "paper_table2.toml")
    t2_tube = mission_tube(table2)
    runs: dict[str, tuple[Any, Any]] = {
        "sine_pigeon_paper": (simulate(fig6), fig6),
        "sine_pigeon_defaults": (simulate(sine), sine),
        "sine_flocking": (simulate(fig6, controller="flocking"), fig6),
        "table2_pigeon_defaults": (simulate(table2, tube=t2_tube), table2),
        "table2_pigeon_paper": (simulate(table2, tube=t2_tube, params=PAPER, record=not quick), table2),
        "table2_flocking": (simulate(table2, tube=t2_tube, controller="flocking", record=not quick), table2),
    }
    if tuned_file().is_file():
        from columba.planner.swarm.control import DEFAULTS

        tuned = tuned_params(v_max=DEFAULTS.v_max, exit_distance_m=DEFAULTS.exit_distance_m)
        runs["sine_flocking_tuned"] = (simulate(sine, controller="flocking", flocking=tuned), sine)
        runs["table2_flocking_tuned"] = (simulate(table2, tube=t2_tube, controller="flocking", flocking=tuned,
                                                  record=not quick), table2)
    return runs


FIGURE_SETS = {  # run -> (figure folder, paper figures)
    "sine_pigeon_paper": ("fig06-09_pigeon_paper_parameters", "6-9"),
    "sine_pigeon_defaults": ("fig06-09_pigeon_columba_defaults", "6-9"),
    "sine_flocking": ("fig10-13_flocking_defaults", "10-13"),
    "sine_flocking_tuned": ("fig10-13_flocking_tuned", "10-13"),
    "table2_pigeon_defaults": ("fig15_table2_pigeon_columba_defaults", "15"),
    "table2_pigeon_paper": ("fig15_table2_pigeon_paper_parameters", "15"),
    "table2_flocking": ("fig15_table2_flocking_defaults", "15"),
    "table2_flocking_tuned": ("fig15_table2_flocking_tuned", "15"),
}


def _figures(out: Path, runs: dict[str, tuple[Any, Any]], configs: Path) -> list[str]:
    from columba.gcs.figures.swarm import write_swarm_figures
    from columba.gcs.figures.tube import write_plan_figure
    from columba.planner.mission.loading import load_mission
    from columba.planner.path.planning import plan_mission

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    table2 = load_mission(configs / "paper_table2.toml")
    paths = [write_plan_figure(fig_dir / "fig14_table2_pio_tube.png", table2, plan_mission(table2))]
    for name, (result, mission) in runs.items():
        if len(result.times_s) and name in FIGURE_SETS:
            paths += write_swarm_figures(result, fig_dir / FIGURE_SETS[name][0], mission)
    return [str(p.relative_to(out)) for p in paths]


def _summary(result: Any) -> dict[str, Any]:
    m = dict(result.metrics)
    m["controller"] = result.controller
    return m


# ---------------------------------------------------------------------- claims
def claims(runs: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's numbers next to ours, each with whether it agrees and why not (from
    the runs' metrics alone, so a test can recompute them)."""
    def within(ours: float | None, paper: float) -> bool:
        return ours is not None and abs(ours - paper) <= AGREE_TIME * paper

    out = []
    pp, pd = runs["sine_pigeon_paper"], runs["sine_pigeon_defaults"]
    dist, cap = pp["lower_bound_distance_s"], pp["capacity_bound_s"]
    out.append({
        "id": "pass_pigeon_5_1", "figure": "6", "claim": "pigeon pass-through, section 5.1 tube",
        "paper": f"{PAPER_PASS_PIGEON_S:g} s",
        "ours_paper": pp["pass_through_time_s"], "ours_defaults": pd["pass_through_time_s"], "unit": "s",
        "agrees": within(pp["pass_through_time_s"], PAPER_PASS_PIGEON_S),
        "why": (f"the last vehicle is {dist:.2f} s from the finishing line at v_max (distance bound); the capacity "
                f"bound is {cap:.2f} s (the {pp['capacity']['width_m']:.1f} m waist takes {pp['capacity']['lanes']} "
                f"lanes, {pp['capacity']['vehicles_per_s']:.0f} vehicles/s: 10 vehicles are no crowd there); "
                f"the paper's 11 s is "
                f"{PAPER_PASS_PIGEON_S / cap:.2f} x it, ours {pp['pass_through_time_s'] / cap:.2f} x with its "
                f"parameters, {pd['pass_through_time_s'] / pd['capacity_bound_s']:.2f} x with the defaults "
                f"(safety discs, filter, leader pull cap)"),
    })
    fl = runs["sine_flocking"]
    ft = runs.get("sine_flocking_tuned")
    out.append({
        "id": "pass_flocking_5_1", "figure": "10", "claim": "flocking pass-through, section 5.1 tube (paper: leaves the tube)",
        "paper": f"{PAPER_PASS_FLOCKING_S:g} s, leaves the tube",
        "ours_paper": fl["pass_through_time_s"], "ours_defaults": ft["pass_through_time_s"] if ft else None, "unit": "s",
        "agrees": within(fl["pass_through_time_s"], PAPER_PASS_FLOCKING_S),
        "why": (f"baseline defaults: {fl['tube_exits']} tube exits, {fl['disc_exits']} disc exits, {fl['conflicts']} "
                f"pair-events < 2 r_p (min {fl['min_separation_m']:.3f} m); "
                + (f"tuned to the same safety: {ft['pass_through_time_s']:.2f} s "
                   f"({'within' if within(ft['pass_through_time_s'], PAPER_PASS_FLOCKING_S) else 'not within'} "
                   f"{AGREE_TIME:.0%} of the paper's), {ft['conflicts']} conflicts, {ft['disc_exits']} disc exits "
                   f"(the paper does not give its flocking parameters)"
                   if ft else "no tuned set (benchmarks/flocking_tune.py)")),
    })
    out.append({
        "id": "min_separation_5_1", "figure": "7", "claim": "min inter-vehicle distance > r_p = 0.25 m",
        "paper": "> 0.25 m", "ours_paper": pp["min_separation_m"], "ours_defaults": pd["min_separation_m"], "unit": "m",
        "agrees": pp["min_separation_m"] > pp["r_p_m"],
        "why": (f"with the paper's parameters discs of radius r_p overlap: {pp['conflicts']} pair-events closer than "
                f"2 r_p = {2 * pp['r_p_m']:g} m (min {pp['min_separation_m']:.3f} m); the defaults keep "
                f"{pd['min_separation_m']:.3f} m ({pd['conflicts']} conflicts)"),
    })
    out.append({
        "id": "min_boundary_5_1", "figure": "8", "claim": "min distance to the tube boundary > 0.4 m",
        "paper": "> 0.4 m", "ours_paper": pp["min_boundary_clearance_m"], "ours_defaults": pd["min_boundary_clearance_m"],
        "unit": "m", "agrees": pp["min_boundary_clearance_m"] > PAPER_BOUNDARY_M,
        "why": (f"centre clearance; the disc's is r_p less ({pp['min_disc_boundary_clearance_m']:.3f} m with the paper's "
                f"parameters, {pd['min_disc_boundary_clearance_m']:.3f} m with the defaults, which keep xi 0.3 m "
                f"from the wall)"),
    })
    td, tp = runs["table2_pigeon_defaults"], runs["table2_pigeon_paper"]
    c2 = td["capacity"]
    out.append({
        "id": "pass_table2", "figure": "15", "claim": "pigeon pass-through, Table 2 (20 vehicles)",
        "paper": f"about {PAPER_PASS_TABLE2_S:g} s",
        "ours_paper": tp["pass_through_time_s"], "ours_defaults": td["pass_through_time_s"], "unit": "s",
        "agrees": within(tp["pass_through_time_s"], PAPER_PASS_TABLE2_S),
        "why": (f"the PIO tube's waist is {c2['width_m']:.2f} m wide: {c2['lanes']} staggered lanes at 2 r_p, "
                f"{c2['vehicles_per_s']:.1f} vehicles/s at v_max, so 20 vehicles need at least "
                f"{td['capacity_bound_s']:.2f} s (capacity bound; distance bound {td['lower_bound_distance_s']:.2f} s): "
                f"the paper's 4 s is {PAPER_PASS_TABLE2_S / td['capacity_bound_s']:.2f} x it; the paper's parameters "
                f"here take {_num(tp['pass_through_time_s'])} s "
                f"({_num(tp['ratio_to_capacity_bound'])} x the bound) with {tp['conflicts']} pair-events < 2 r_p "
                f"(min {tp['min_separation_m']:.3f} m) and {tp['disc_exits']} disc exits (discs overlapping and "
                f"outside the tube); the defaults, which allow neither, "
                f"{td['pass_through_time_s'] / td['capacity_bound_s']:.2f} x the bound with {td['conflicts']} conflicts "
                f"(benchmarks/ablation.py: which safety layer costs it)"),
    })
    return out


# ---------------------------------------------------------------------- report
def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def claim_row(c: dict[str, Any]) -> str:
    """One claim as the report's table row (the test finds these verbatim)."""
    d = 3 if c["unit"] == "m" else 2
    return ("| " + " | ".join([c["figure"], c["claim"], c["paper"], f"{_num(c['ours_paper'], d)} {c['unit']}",
                               f"{_num(c['ours_defaults'], d)} {c['unit']}", "yes" if c["agrees"] else "no",
                               c["why"]]) + " |")


def render(data: dict[str, Any]) -> str:
    """The Markdown report of :func:`build_paper`'s data."""
    t3 = data["table3"]
    lines = ["# The paper, reproduced", "",
             "Lei, She, Quan: *Pigeon-Inspired UAV Swarm Control and Planning Within a Virtual Tube*, Drones 2025. "
             "Written by `columba paper`; every number below comes from the runs in `paper.json`.", "",
             "## Table 1: the hierarchy", ""]
    lines += _md_table(["vehicle", "level", "leaders (ours)", "leaders (paper)", "same"],
                       [[str(r["vehicle"]), r["level_name"], ", ".join(map(str, r["leaders"])) or "-",
                         ", ".join(map(str, r["paper_leaders"])) or "-", "yes" if r["same"] else "no"]
                        for r in data["table1"]])
    lines += ["", f"## Table 3: the planners on Table 2 (median of {t3['rows'][0]['seeds']} seeds)", ""]
    lines += _md_table(
        ["planner", "paper length [m]", "paper time [s]", "our length [m]", "ratio to exact", "collision-free",
         "our time [s]"],
        [[r["planner"].upper(), f"{r['paper_length_m']:.3f}" + (" (crosses obstacle 2)" if r["paper_crosses_obstacle"]
                                                                  else ""),
          f"{r['paper_time_s']:.3f}", f"{r['length_m']:.4f}", f"{r['ratio_to_exact']:.4f}",
          "yes" if r["collision_free"] else "no", f"{r['time_s']:.3f}"] for r in t3["rows"]])
    crossing = [r["planner"].upper() for r in t3["rows"] if r["paper_crosses_obstacle"]]
    lines += ["", f"Exact optimum at the tube's clearance {t3['clearance_m']:g} m: **{t3['exact_length_m']:.4f} m** "
              "(tangent graph, Dijkstra). The shortest path from "
              f"({t3['start'][0]:g}, {t3['start'][1]:g}) to ({t3['goal'][0]:g}, {t3['goal'][1]:g}) that touches no "
              f"obstacle at all is {t3['shortest_touching_nothing_m']:.4f} m; the straight line "
              f"({t3['straight_line_m']:g} m) runs through obstacle(s) "
              f"{', '.join(map(str, t3['straight_line_crosses']))}. So the paper's "
              f"{' and '.join(crossing)} lengths, shorter than {t3['shortest_touching_nothing_m']:.4f} m, cannot be "
              "collision-free: they cross obstacle 2 (its planners most likely checked obstacles at the waypoints "
              "only). Ours are checked on every segment. Times: this machine, Python, with the polish; the paper's "
              "are MATLAB on an i5-11300H.", "",
              "## The paper's claims next to ours", "",
              "\"ours (paper)\": the paper's parameters (`configs/paper_fig6.toml`, `PAPER` on Table 2); "
              "\"ours (defaults)\": Columba's defaults (`configs/sine_tube.toml`, `configs/paper_table2.toml`); for "
              "Figure 10, the flocking baseline's defaults and the set tuned to the same safety. Times agree within "
              f"{AGREE_TIME:.0%}.", "",
              "| figure | claim | paper | ours (paper) | ours (defaults / tuned) | agrees | why |",
              "|---|---|---|---|---|---|---|"]
    lines += [claim_row(c) for c in data["claims"]]
    lines += ["", "## The runs", ""]
    lines += _md_table(
        ["run", "controller", "pass-through [s]", "distance bound [s]", "capacity bound [s]", "x capacity",
         "min sep [m]", "conflicts < 2 r_p", "min boundary [m]", "tube exits", "disc exits"],
        [[name, m["controller"], _num(m["pass_through_time_s"]), _num(m["lower_bound_distance_s"]),
          _num(m["capacity_bound_s"]), _num(m["ratio_to_capacity_bound"]), _num(m["min_separation_m"], 3),
          str(m["conflicts"]), _num(m["min_boundary_clearance_m"], 3), str(m["tube_exits"]), str(m["disc_exits"])]
         for name, m in data["runs"].items()])
    lines += ["", "## Figures", ""]
    lines += [f"- [{p}]({p})" for p in data["figures"]]
    return "\n".join(lines) + "\n"


def build_paper(settings: PaperSettings) -> dict[str, Any]:
    """Run everything, write ``report.md``, ``paper.json`` and ``figures/``; returns the data."""
    configs = _configs(settings)
    out = Path(settings.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds = 1 if settings.quick else settings.seeds
    runs = _runs(configs, settings.quick)
    metrics = {name: _summary(r) for name, (r, _) in runs.items()}
    data: dict[str, Any] = {
        "table1": table1(),
        "table3": table3(configs / "paper_table2.toml", seeds),
        "runs": metrics,
        "claims": claims(metrics),
        "figures": _figures(out, runs, configs),
        "quick": settings.quick,
    }
    (out / "paper.json").write_text(json.dumps(data, indent=1, default=lambda x: None if isinstance(x, float)
                                               and not math.isfinite(x) else str(x)))
    (out / "report.md").write_text(render(data))
    return data
