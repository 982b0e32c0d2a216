"""What costs the time: Columba's safety layer against the paper's gains, one change at a
time, offline; prints a table per tube.

    nice -n 15 python benchmarks/ablation.py                  # Table 2 and the sine tube
    nice -n 15 python benchmarks/ablation.py --latency-ms 50  # with 50 ms old neighbour states
    nice -n 15 python benchmarks/ablation.py --random 5       # and five seeded random tubes (N = 20)

Rows: Columba's defaults (:data:`columba.planner.swarm.control.DEFAULTS`), the set tuned
for issue 14 (:data:`~columba.planner.swarm.control.FAST`, not the default), then each part
of the safety layer changed on its own from FAST
(safety discs r_s, the wall offset of xi and its bend margin, the discrete safety filter,
its rate and how a pair shares a gap, the leader pull cap, the pair cap, the wall step,
the latency margin, the influence bands r_c / r_d, the barriers, the saturation, the
hierarchy), then the paper's preset (:data:`~columba.planner.swarm.control.PAPER`) at
Columba's 20 Hz control with and without the filter.  Columns: pass-through, its ratio
to the capacity bound (:mod:`columba.planner.swarm.capacity`), min separation and
pair-events < 2 r_p, min disc-wall clearance, disc exits, obstacle contacts.  "safe"
means completed, 0 conflicts, no disc outside the tube and no obstacle contact (on this
one run; the defaults are chosen on the randomised safety tests too, see ``DEFAULTS``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scenarios import Scenario, random_tube, sine, table2  # noqa: E402

from columba.planner.swarm.control import DEFAULTS, FAST, PAPER, ControlParams  # noqa: E402
from columba.planner.swarm.hierarchy import Hierarchy  # noqa: E402
from columba.planner.swarm.simulation import simulate  # noqa: E402


def variants() -> list[tuple[str, ControlParams, str | None]]:
    """(label, parameters, hierarchy override: None = the scenario's, "none").

    The variants start from FAST, the set tuned for issue 14, to show what each of its
    parts costs; DEFAULTS (wider discs and bands, the filter at half rate with gaps shared
    evenly, the leader pull capped, no bend margin) is the first row."""
    d = FAST
    r = dataclasses.replace
    return [
        ("defaults", DEFAULTS, None),
        ("FAST (issue 14; not the default)", d, None),
        ("gaps shared evenly (ahead 0.5, side 0.5)", r(d, ahead_share=0.5, side_share=0.5), None),
        ("ahead share 0.5 (side 0.25)", r(d, ahead_share=0.5), None),
        ("side share 0.5 (ahead 0.8)", r(d, side_share=0.5), None),
        ("ahead share 0.9", r(d, ahead_share=0.9), None),
        ("safety discs off (r_s = r_p = 0.25)", r(d, r_s=d.r_p), None),
        ("r_s = 0.35", r(d, r_s=0.35), None),
        ("wall offset = r_p (0.25)", r(d, wall_offset_m=d.r_p), None),
        ("bend margin off", r(d, bend_margin=0.0), None),
        ("bend margin 0.5, wall offset 0.30", r(d, bend_margin=0.5, wall_offset_m=0.30), None),
        ("discrete filter off", r(d, filter_gamma=None), None),
        ("filter gamma = 0.5", r(d, filter_gamma=0.5), None),
        ("leader pull cap = 1.5", r(d, follow_cap=1.5), None),
        ("no leaders (hierarchy none)", d, "none"),
        ("pair cap off", r(d, pair_cap=None), None),
        ("wall step off", r(d, wall_step=None), None),
        ("latency margin 0", r(d, latency_margin_s=0.0), None),
        ("bands r_c = r_d = 0.4 (paper)", r(d, r_c=0.4, r_d=0.4), None),
        ("bands r_c = 0.8, r_d = 0.6 (previous)", r(d, r_c=0.8, r_d=0.6), None),
        ("k1 = 1.5 (migration)", r(d, k1=1.5), None),
        ("saturation clip (paper)", r(d, saturation="clip"), None),
        ("paper preset, dt = 0.05", r(PAPER, dt=d.dt, time_limit_s=d.time_limit_s,
                                      exit_distance_m=d.exit_distance_m), None),
        ("paper preset, dt = 0.05, + filter", r(PAPER, dt=d.dt, time_limit_s=d.time_limit_s,
                                                exit_distance_m=d.exit_distance_m, filter_gamma=0.5,
                                                latency_margin_s=0.05), None),
        ("paper preset (dt = 0.01, as the paper)", r(PAPER, exit_distance_m=d.exit_distance_m), None),
    ]


def _f(x: Any, d: int = 2) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def safe(m: dict[str, Any]) -> bool:
    return bool(m["completed"] and m["conflicts"] == 0 and m["disc_exits"] == 0 and not m["obstacle_contacts"])


def table(scenario: Scenario, latency_s: float) -> None:
    kw = scenario.kwargs()
    print(f"## {scenario.name}" + (f", neighbour states {latency_s * 1000:.0f} ms old" if latency_s else "") + "\n")
    print("| variant | safe | pass-through [s] | x capacity | min sep [m] | conflicts < 2 r_p | min disc-wall [m] "
          "| disc exits | obstacle contacts |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    cap = None
    for label, params, hier in variants():
        k = dict(kw)
        if hier == "none":
            k["hierarchy"] = Hierarchy.none(tuple(range(1, scenario.n + 1)))
        m = simulate(params=params, latency_s=latency_s, **k).metrics
        cap = m["capacity_bound_s"]
        print(f"| {label} | {'yes' if safe(m) else 'NO'} | {_f(m['pass_through_time_s'])} "
              f"| {_f(m['ratio_to_capacity_bound'])} | {_f(m['min_separation_m'], 3)} | {m['conflicts']} "
              f"| {_f(m['min_disc_boundary_clearance_m'], 3)} | {m['disc_exits']} | {m['obstacle_contacts']} |",
              flush=True)
    print(f"\ncapacity bound {_f(cap)} s; distance bound {_f(m['lower_bound_distance_s'])} s\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--latency-ms", type=float, default=0.0)
    ap.add_argument("--random", type=int, default=0, metavar="K", help="also K seeded random tubes, N = 20")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    for s in (table2(20), sine(10, jitter_m=0.0), *(random_tube(seed, 20) for seed in range(args.random))):
        table(s, args.latency_ms / 1000.0)
    print(f"({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
