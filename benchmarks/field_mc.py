"""Offline Monte Carlo of the swarm in field conditions (issue 10, "Measured"); prints tables.

    python benchmarks/field_mc.py                      # 250 seeded runs per mission and condition
    python benchmarks/field_mc.py --runs 50 --conditions rtk,wind --json out.json

Flies the Table 2 mission (``configs/paper_table2.toml``, 20 vehicles through the PIO
tube) and the sine tube (``configs/sine_tube.toml``, 10 vehicles) with
:func:`columba.planner.swarm.simulation.simulate` under the field models of
:mod:`columba.planner.swarm.field` -- the same models ``columba sim spawn`` flies.  Run
``k`` of a condition uses field seed ``k`` (and, for the wind, a direction drawn from it:
uniform over the compass, so head-, tail- and crosswinds all occur).  The controller
sees the measured state; every metric is of the TRUE positions.

Conditions (``--list``):

* ``calm``: no field (the reference).
* ``rtk``: position noise 0.02 m, velocity noise 0.02 m/s (white).
* ``gps03``: position noise 0.3 m, velocity noise 0.1 m/s (white).
* ``wind``: 2 m/s steady wind from a random direction + gusts 0.5 m/s (correlation 2 s),
  rejected by the autopilot over 4 s (PX4-like; the steady part starts settled).
* ``wind-norej``: the same wind, not rejected at all (the worst case).
* ``spread``: gain and v_max +-20 % per vehicle.
* ``combined``: rtk + wind + spread + dropouts (1 % of the time, 0.3 s each; declared as
  ``dropout_s`` = 0.9 s, three mean lengths).
* ``combined-nodrop``: the same without the dropouts.
* ``combined03``: the same with gps03's noise.

Each row's mission declares the row's conditions (``[conditions]``: noise, gusts, the
steady wind and whether it is rejected), so the law flies with the margins the plan
derives from them (:meth:`columba.planner.swarm.control.ControlParams.for_mission`) and
a row the mission check refuses (:func:`columba.planner.swarm.conditions.check_conditions`)
is not flown: the table says ``refused`` and why.  ``--margins off`` flies every row
with the mission as written (calm declared, margins 0: the law before issue 10's margins).

Per mission and condition: completion rate, pass-through time median / p90 (completed
runs), minimum separation min / median over runs (2 r_p = 0.5 m is a conflict), runs with
a conflict, the smallest disc-obstacle gap over all runs (negative = a contact) and runs
with a contact, the smallest disc-wall clearance and runs with a disc exit.  Uses at
most 2 worker processes; run it under the flight lock on the shared machine::

    flock /tmp/columba-flight.lock python benchmarks/field_mc.py
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import ConditionsSpec, MissionError
from columba.planner.swarm.conditions import check_conditions
from columba.planner.swarm.field import FieldSpec
from columba.planner.swarm.simulation import mission_tube, simulate

ROOT = Path(__file__).resolve().parents[1]
MISSIONS = {"table2": ROOT / "configs" / "paper_table2.toml", "sine": ROOT / "configs" / "sine_tube.toml"}

RTK = {"pos_noise_m": 0.02, "vel_noise_m_s": 0.02}
GPS03 = {"pos_noise_m": 0.3, "vel_noise_m_s": 0.1}
WIND = {"gust_m_s": 0.5, "gust_tau_s": 2.0, "wind_rejection_tau_s": 4.0}  # + 2 m/s steady, direction per run
SPREAD = {"gain_spread": 0.2, "vmax_spread": 0.2}
DROPOUT = {"dropout": 0.01, "dropout_mean_s": 0.3}
CONDITIONS: dict[str, tuple[dict[str, float], bool]] = {  # name -> (fields, steady 2 m/s wind)
    "calm": ({}, False),
    "rtk": (RTK, False),
    "gps03": (GPS03, False),
    "wind": (WIND, True),
    "wind-norej": ({**WIND, "wind_rejection_tau_s": 0.0}, True),
    "spread": (SPREAD, False),
    "combined": ({**RTK, **WIND, **SPREAD, **DROPOUT}, True),
    "combined-nodrop": ({**RTK, **WIND, **SPREAD}, True),
    "combined03": ({**GPS03, **WIND, **SPREAD, **DROPOUT}, True),
}
DEFAULT_CONDITIONS = ("calm", "rtk", "gps03", "wind", "wind-norej", "spread", "combined", "combined-nodrop",
                      "combined03")
STEADY_WIND_M_S = 2.0
# runs per mission by default: 250 for the conditions (500 per condition over the
# two missions), fewer for the reference and the extra rows (calm has no random part in
# Table 2, whose formation has no jitter)
DEFAULT_RUNS = {"calm": 10, "wind-norej": 100, "spread": 100, "combined03": 100}

_worker: dict[str, Any] = {}


def field_of(condition: str, run: int) -> FieldSpec:
    fields, windy = CONDITIONS[condition]
    spec = FieldSpec(seed=run, **fields)  # type: ignore[arg-type]
    if windy:
        angle = np.random.default_rng([run, 99]).uniform(0.0, 2.0 * math.pi)
        spec = spec.replace(wind_north_m_s=STEADY_WIND_M_S * math.cos(angle),
                            wind_east_m_s=STEADY_WIND_M_S * math.sin(angle))
    return spec


def conditions_of(spec: FieldSpec) -> dict[str, Any]:
    """The mission's ``[conditions]`` that declare ``spec`` (the spread is not declared:
    the law's margins do not depend on it)."""
    return {"pos_noise_m": spec.pos_noise_m, "pos_bias_m": spec.pos_bias_m, "vel_noise_m_s": spec.vel_noise_m_s,
            "gust_m_s": spec.gust_m_s, "wind_m_s": math.hypot(spec.wind_north_m_s, spec.wind_east_m_s),
            "wind_rejected": spec.wind_rejection_tau_s > 0,
            # the outage to ride out: 3 mean lengths (5 % of the exponentially long ones are longer)
            "dropout_s": 3.0 * spec.dropout_mean_s if spec.dropout else 0.0}


def declared(mission: Any, condition: str) -> Any:
    """``mission`` declaring ``condition`` (the magnitudes are the same in every run)."""
    return mission.model_copy(update={"conditions": ConditionsSpec(**conditions_of(field_of(condition, 0)))})


def refusal(mission: Any, tube: Any, condition: str) -> str | None:
    """Why the mission check refuses ``mission`` declaring ``condition``; None = it flies."""
    try:
        check_conditions(declared(mission, condition), mission.id, tube)
    except MissionError as err:
        return str(err)
    return None


def _init(margins: str = "declared") -> None:
    _worker["margins"] = margins
    for name, path in MISSIONS.items():
        mission = load_mission(path)
        _worker[name] = (mission, mission_tube(mission))


def one_run(job: tuple[str, str, int]) -> dict[str, Any]:
    mission_name, condition, run = job
    mission, tube = _worker[mission_name]
    if _worker.get("margins", "declared") == "declared":
        mission = declared(mission, condition)
    spec = field_of(condition, run)
    r = simulate(mission, tube=tube, record=False, field=spec if spec.active else None)
    m = r.metrics
    return {"mission": mission_name, "condition": condition, "run": run,
            **{k: m[k] for k in ("completed", "passed", "pass_through_time_s", "min_separation_m", "conflicts",
                                 "min_disc_obstacle_gap_m", "obstacle_contacts", "min_disc_boundary_clearance_m",
                                 "disc_exits", "tube_exits")}}


def summarise(rows: list[dict[str, Any]], r_p: float = 0.25) -> dict[str, Any]:
    done = [r for r in rows if r["completed"]]
    times = np.array([r["pass_through_time_s"] for r in done], dtype=float)
    sep = np.array([r["min_separation_m"] for r in rows], dtype=float)
    gaps = [r["min_disc_obstacle_gap_m"] for r in rows if r["min_disc_obstacle_gap_m"] is not None]
    walls = [r["min_disc_boundary_clearance_m"] for r in rows if r["min_disc_boundary_clearance_m"] is not None]
    return {
        "runs": len(rows),
        "completed": len(done) / len(rows),
        "pass_median_s": float(np.median(times)) if times.size else None,
        "pass_p90_s": float(np.percentile(times, 90)) if times.size else None,
        "min_sep_min_m": float(sep.min()),
        "min_sep_median_m": float(np.median(sep)),
        "conflict_runs": sum(1 for r in rows if r["conflicts"] > 0 or r["min_separation_m"] < 2 * r_p),
        "disc_obstacle_gap_min_m": min(gaps) if gaps else None,
        "contact_runs": sum(1 for r in rows if r["obstacle_contacts"] > 0),
        "disc_wall_min_m": min(walls) if walls else None,
        "disc_exit_runs": sum(1 for r in rows if r["disc_exits"] > 0),
        "disc_exits": sum(r["disc_exits"] for r in rows),
    }


def _f(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def table(summary: dict[tuple[str, str], dict[str, Any]], conditions: list[str]) -> str:
    head = ["condition", "mission", "runs", "completed", "pass med [s]", "pass p90 [s]", "min sep min [m]",
            "min sep med [m]", "conflict runs", "disc-obst gap min [m]", "contact runs", "disc-wall min [m]",
            "disc-exit runs"]
    lines = []
    for c in conditions:
        for mname in MISSIONS:
            s = summary.get((c, mname))
            if s is None:
                continue
            if s.get("refused"):
                lines.append([c, mname, "0", "refused: " + s["refused"].split(": ")[1]] + [""] * (len(head) - 4))
                continue
            lines.append([c, mname, str(s["runs"]), f"{100 * s['completed']:.1f} %", _f(s["pass_median_s"], 2),
                          _f(s["pass_p90_s"], 2), _f(s["min_sep_min_m"]), _f(s["min_sep_median_m"]),
                          str(s["conflict_runs"]), _f(s["disc_obstacle_gap_min_m"]), str(s["contact_runs"]),
                          _f(s["disc_wall_min_m"]), str(s["disc_exit_runs"])])
    widths = [max(len(h), *(len(row[i]) for row in lines)) for i, h in enumerate(head)]
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths)), "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in lines]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=None,
                    help="seeded runs per mission and condition (default 250; calm 10, extras 100)")
    ap.add_argument("--conditions", default=",".join(DEFAULT_CONDITIONS), help="comma-separated (see --list)")
    ap.add_argument("--missions", default="table2,sine", help="table2, sine or both")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (at most 2)")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write every run and the summary here")
    ap.add_argument("--margins", choices=("declared", "off"), default="declared",
                    help="declared: each row's mission declares its conditions (the law's margins, the mission "
                         "check); off: the missions as written (calm declared, margins 0)")
    ap.add_argument("--list", action="store_true", help="list the conditions and exit")
    args = ap.parse_args(argv)
    if args.list:
        for name, (fields, windy) in CONDITIONS.items():
            print(f"{name:12s} {fields}{' + 2 m/s steady wind, random direction' if windy else ''}")
        return 0
    conditions = [c.strip() for c in args.conditions.split(",") if c.strip()]
    missions = [m.strip() for m in args.missions.split(",") if m.strip()]
    for c in conditions:
        if c not in CONDITIONS:
            ap.error(f"--conditions: unknown {c!r} (see --list)")
    for m in missions:
        if m not in MISSIONS:
            ap.error(f"--missions: unknown {m!r} (table2, sine)")
    if args.runs is not None and args.runs < 1:
        ap.error("--runs: must be >= 1")
    workers = max(1, min(2, args.workers))

    def runs_of(c: str) -> int:
        return args.runs if args.runs is not None else DEFAULT_RUNS.get(c, 250)

    refused: dict[tuple[str, str], str] = {}
    if args.margins == "declared":
        _init()
        for c in conditions:
            for m in missions:
                mission, tube = _worker[m]
                why = refusal(mission, tube, c)
                if why is not None:
                    refused[(c, m)] = why
    jobs = [(m, c, k) for c in conditions for m in missions for k in range(runs_of(c)) if (c, m) not in refused]
    t0 = time.perf_counter()
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(workers, initializer=_init, initargs=(args.margins,)) as pool:
        rows = []
        for i, row in enumerate(pool.imap_unordered(one_run, jobs, chunksize=4)):
            rows.append(row)
            if (i + 1) % 200 == 0:
                print(f"  {i + 1}/{len(jobs)} runs, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    summary = {}
    for c in conditions:
        for m in missions:
            if (c, m) in refused:
                summary[(c, m)] = {"refused": refused[(c, m)]}
                continue
            sel = [r for r in rows if r["condition"] == c and r["mission"] == m]
            summary[(c, m)] = summarise(sel)
    print(f"Field Monte Carlo: {len(rows)} offline runs "
          f"{workers} workers, {wall:.0f} s. Metrics of the true positions; 2 r_p = 0.5 m is a conflict. "
          f"Margins: {args.margins}.")
    print(table(summary, conditions))
    for (c, m), why in refused.items():
        print(f"refused {c} / {m}: {why}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "runs": sorted(rows, key=lambda r: (r["condition"], r["mission"], r["run"])),
            "summary": [{"condition": c, "mission": m, **s} for (c, m), s in summary.items()],
        }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
