"""Benchmarks of the swarm controller and the offline simulator; prints tables.

    .venv/bin/python benchmarks/control.py            # step times, sim speed, comparison
    .venv/bin/python benchmarks/control.py --sweep 200  # plus a larger safety sweep

1. Controller step time (median of repeated calls) for N = 10, 100, 1,000, 10,000:
   the vectorised pigeon command with Columba's defaults and with the paper's preset,
   and the flocking baseline, on a packed start formation and on the same swarm 3 s
   into its flight (targets: 1,000 <= 1 ms, 10,000 <= 10 ms).
2. Simulated seconds per wall-clock second: the paper scenario and N = 1,000.
3. Pigeon vs flocking on the paper scenarios (section 5.1 tube with the paper's
   parameters and with Columba's defaults; Table 2's PIO tube with the defaults), plus
   the paper's literal finish (stop at the line, plain clip) for honesty.
4. ``--sweep N``: the randomised safety test's generator over N seeds at 0, 50 and
   100 ms of neighbour-state latency (the test runs 40 seeds).

Timings are wall-clock on whatever machine runs this (shared machines are noisy);
nothing here is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import FormationSpec, SineTube
from columba.planner.swarm.control import (
    DEFAULTS,
    PAPER,
    ControlParams,
    leader_edges,
    pigeon_commands,
)
from columba.planner.swarm.dynamics import filtered_position
from columba.planner.swarm.flocking import FlockingParams, flocking_commands
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.simulation import mission_tube, simulate
from columba.planner.tube import Tube

ROOT = Path(__file__).resolve().parents[1]


def median_ms(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def wide_tube(n: int) -> Tube:
    """A gently curving tube wide enough that N vehicles pack in its first third."""
    radius = min(8.0, max(2.0, 0.45 * np.sqrt(n)))
    length = max(40.0, 3.0 * n * 0.8 * 0.8 / (2 * radius))
    return Tube.from_sine(SineTube(length_m=length, amplitude_m=2.0, wavelength_m=max(40.0, length / 3),
                                   radius_mean_m=radius, radius_amplitude_m=0.1 * radius,
                                   radius_wavelength_m=30.0, samples=max(400, int(length / 0.05))))


def step_times() -> None:
    print("## 1. Controller step time (median ms per call, all N agents)\n")
    print("| N | state | pigeon (defaults) | pigeon (paper preset) | flocking |")
    print("|---:|---|---:|---:|---:|")
    for n in (10, 100, 1_000, 10_000):
        tube = wide_tube(n)
        ids = list(range(1, n + 1))
        h = Hierarchy.auto(ids)
        edges = leader_edges(h, ids)
        p0 = start_positions(tube, n, FormationSpec(spacing_m=0.8, jitter_m=0.05, seed=1))
        flight = simulate(tube=tube, count=n, hierarchy=h, start=p0, time_limit_s=3.0, record=True)
        states = {"packed start": (p0, np.zeros_like(p0)), "3 s in flight": (flight.positions[-1], flight.velocities[-1])}
        repeats = max(5, min(200, 20_000 // n))
        flock = FlockingParams()
        for label, (p, v) in states.items():
            xi_d = filtered_position(p, v, DEFAULTS.gain_l)
            xi_p = filtered_position(p, v, PAPER.gain_l)
            t_def = median_ms(lambda: pigeon_commands(xi_d, v, tube, DEFAULTS, h, edges=edges), repeats)
            t_pap = median_ms(lambda: pigeon_commands(xi_p, v, tube, PAPER, h, edges=edges), repeats)
            t_flk = median_ms(lambda: flocking_commands(p, v, tube, flock), repeats)
            print(f"| {n:,} | {label} | {t_def:.3f} | {t_pap:.3f} | {t_flk:.3f} |")
    print()


def sim_speed() -> None:
    print("## 2. Simulated seconds per wall-clock second\n")
    print("| scenario | N | control dt [s] | physics dt [s] | simulated [s] | wall [s] | sim s / wall s "
          "| wall per control step [ms] |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    rows: list[tuple[str, dict[str, Any]]] = []
    fig6 = load_mission(ROOT / "configs" / "paper_fig6.toml")
    sine = load_mission(ROOT / "configs" / "sine_tube.toml")
    rows.append(("paper_fig6 (paper parameters)", dict(mission=fig6)))
    rows.append(("sine_tube (Columba defaults)", dict(mission=sine)))
    tube = wide_tube(1_000)
    rows.append(("wide sine tube, defaults", dict(tube=tube, count=1_000, time_limit_s=10.0,
                                                   formation=FormationSpec(spacing_m=0.8, jitter_m=0.05))))
    for label, kw in rows:
        t0 = time.perf_counter()
        r = simulate(record=False, **kw)
        wall = time.perf_counter() - t0
        sim_t = r.metrics["simulated_time_s"]
        h = r.series_time_s[1] - r.series_time_s[0]
        step_ms = 1e3 * wall / max(1.0, sim_t / r.params.dt)  # the law, the physics in between, the metrics
        print(f"| {label} | {r.n:,} | {r.params.dt:g} | {h:g} | {sim_t:.2f} | {wall:.2f} | {sim_t / wall:.1f} "
              f"| {step_ms:.2f} |")
    print()


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def comparison() -> None:
    print("## 3. Pigeon vs flocking on the paper scenarios\n")
    print("| scenario | controller | done | pass-through [s] | lower bound [s] | ratio | min sep [m] "
          "| conflicts < 2 r_p | < r_p | min boundary [m] | exits | min disc-wall [m] | disc exits "
          "| min disc-obstacle [m] | contacts |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    fig6 = load_mission(ROOT / "configs" / "paper_fig6.toml")
    sine = load_mission(ROOT / "configs" / "sine_tube.toml")
    table2 = load_mission(ROOT / "configs" / "paper_table2.toml")
    t2_tube = mission_tube(table2)
    fig6_params = ControlParams.from_spec(fig6.controller)
    literal = dataclasses.replace(fig6_params, exit_distance_m=0.0, saturation="clip")
    runs: list[tuple[str, str, dict[str, Any]]] = [
        ("paper_fig6: paper parameters", "pigeon", dict(mission=fig6)),
        ("paper_fig6: paper parameters", "flocking", dict(mission=fig6, controller="flocking")),
        ("paper_fig6, literal: stop at line, clip", "pigeon", dict(mission=fig6, params=literal)),
        ("paper_fig6, literal: stop at line", "flocking", dict(mission=fig6, controller="flocking", params=literal)),
        ("sine_tube: Columba defaults", "pigeon", dict(mission=sine)),
        ("sine_tube: Columba defaults", "flocking", dict(mission=sine, controller="flocking")),
        ("sine_tube: defaults, 50 ms old states", "pigeon", dict(mission=sine, latency_s=0.05)),
        ("paper_table2 (PIO tube): defaults", "pigeon", dict(mission=table2, tube=t2_tube)),
        ("paper_table2 (PIO tube): defaults", "flocking", dict(mission=table2, tube=t2_tube, controller="flocking")),
        ("paper_table2: defaults, 50 ms old states", "pigeon", dict(mission=table2, tube=t2_tube, latency_s=0.05)),
        ("paper_table2: defaults, 100 ms old states", "pigeon", dict(mission=table2, tube=t2_tube, latency_s=0.1)),
        ("paper_table2: defaults, 100 ms old, own 50 ms", "pigeon",
         dict(mission=table2, tube=t2_tube, latency_s=0.1, own_latency_s=0.05)),
    ]
    for label, controller, kw in runs:
        m = simulate(record=False, **kw).metrics
        print(f"| {label} | {controller} | {'yes' if m['completed'] else 'NO'} | {_fmt(m['pass_through_time_s'])} "
              f"| {_fmt(m['lower_bound_time_s'])} | {_fmt(m['ratio_to_lower_bound'])} | {_fmt(m['min_separation_m'], 3)} "
              f"| {m['conflicts']} | {m['conflicts_rp']} | {_fmt(m['min_boundary_clearance_m'], 3)} | {m['tube_exits']} "
              f"| {_fmt(m['min_disc_boundary_clearance_m'], 3)} | {m['disc_exits']} "
              f"| {_fmt(m['min_disc_obstacle_gap_m'], 3)} | {m['obstacle_contacts']} |")
    print()
    print("r_p = 0.25 m: discs touch at 2 r_p = 0.5 m; the paper's own criterion is r_p. The disc columns "
          "measure each vehicle as a disc of radius r_p (its clearance to the tube wall, to the obstacles). "
          "Lower bound: max(last vehicle's straight-line distance / v_max, narrowest-section packing bound).\n")


def sweep(count: int) -> None:
    sys.path.insert(0, str(ROOT / "tests" / "planner" / "swarm"))
    from test_safety_montecarlo import random_case  # the test's own generator

    print(f"## 4. Safety sweep of Columba's defaults: {count} random cases per latency\n")
    print("| latency [ms] | cases | completed | with a conflict < 2 r_p | with an exit | with a disc exit "
          "| worst min sep [m] | worst min boundary [m] | worst disc-wall [m] | median ratio to lower bound | wall [s] |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    cases = [random_case(seed) for seed in range(1000, 1000 + count)]
    for latency in (0.0, 0.05, 0.10):
        t0 = time.perf_counter()
        done = conflict = exits = disc_exits = 0
        worst_sep, worst_bnd, ratios = np.inf, np.inf, []
        for tube, n, formation in cases:
            m = simulate(tube=tube, count=n, formation=formation, latency_s=latency, record=False).metrics
            done += m["completed"]
            conflict += m["conflicts"] > 0
            exits += m["tube_exits"] > 0
            disc_exits += m["disc_exits"] > 0
            worst_sep = min(worst_sep, m["min_separation_m"])
            worst_bnd = min(worst_bnd, m["min_boundary_clearance_m"])
            if m["ratio_to_lower_bound"]:
                ratios.append(m["ratio_to_lower_bound"])
        print(f"| {latency * 1000:.0f} | {count} | {done} | {conflict} | {exits} | {disc_exits} | {worst_sep:.3f} "
              f"| {worst_bnd:.3f} | {worst_bnd - DEFAULTS.r_p:.3f} "
              f"| {np.median(ratios):.2f} | {time.perf_counter() - t0:.0f} |")
    print()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", type=int, default=0, metavar="N", help="also run N random safety cases per latency")
    ap.add_argument("--only", choices=("steps", "speed", "compare", "sweep"), default=None)
    args = ap.parse_args(argv)
    if args.only in (None, "steps"):
        step_times()
    if args.only in (None, "speed"):
        sim_speed()
    if args.only in (None, "compare"):
        comparison()
    if args.sweep or args.only == "sweep":
        sweep(args.sweep or 60)


if __name__ == "__main__":
    main()
