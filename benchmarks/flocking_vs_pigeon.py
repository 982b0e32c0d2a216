"""Pigeon vs flocking, both held to the same safety: prints one table.

    nice -n 15 python benchmarks/flocking_vs_pigeon.py              # N = 10, 20, 50
    nice -n 15 python benchmarks/flocking_vs_pigeon.py --n 10 --random 2

Tubes: the section 5.1 sine tube, Table 2's PIO tube and five seeded random tubes
(``scenarios.random_tube``: seeds 0-4, lengthened until the start pack uses at most half
of the tube, so a tube for 50 vehicles is longer than one for 10).  Controllers: the
pigeon law with Columba's defaults, the flocking baseline with its defaults, and the
flocking set tuned for speed under the same hard safety constraint
(``configs/flocking_tuned.toml``, ``benchmarks/flocking_tune.py``).  "safe": completed,
0 pairs closer than 2 r_p, no disc outside the tube, no obstacle contact.  Times are
simulated seconds; "x cap" is the pass-through over the capacity bound
(:mod:`columba.planner.swarm.capacity`).  A swarm whose start pack does not fit in the
tube's start terminal is listed as such.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scenarios import Scenario, random_tube, sine, table2  # noqa: E402

from columba.planner.swarm.control import DEFAULTS  # noqa: E402
from columba.planner.swarm.flocking import FlockingParams, tuned_file, tuned_params  # noqa: E402
from columba.planner.swarm.simulation import simulate  # noqa: E402


def controllers() -> list[tuple[str, str, FlockingParams | None]]:
    out: list[tuple[str, str, FlockingParams | None]] = [("pigeon (defaults)", "pigeon", None),
                                                         ("flocking (defaults)", "flocking", None)]
    if tuned_file().is_file():
        out.append(("flocking (tuned)", "flocking",
                    tuned_params(v_max=DEFAULTS.v_max, exit_distance_m=DEFAULTS.exit_distance_m)))
    return out


def safe(m: dict[str, Any]) -> bool:
    return bool(m["completed"] and m["conflicts"] == 0 and m["disc_exits"] == 0 and not m["obstacle_contacts"])


def _f(x: Any, d: int = 2) -> str:
    return "-" if x is None else f"{x:.{d}f}"


def scenarios(ns: list[int], randoms: int) -> list[Scenario]:
    out = []
    for n in ns:
        out += [sine(n), table2(n)] + [random_tube(seed, n) for seed in range(randoms)]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, action="append", help="swarm sizes (default 10, 20, 50)")
    ap.add_argument("--random", type=int, default=5, help="how many seeded random tubes")
    args = ap.parse_args(argv)
    ns = args.n or [10, 20, 50]
    ctls = controllers()
    t0 = time.monotonic()
    print("| tube | N | controller | safe | pass-through [s] | capacity bound [s] | x cap | min sep [m] "
          "| conflicts < 2 r_p | min disc-wall [m] | disc exits | tube exits | obstacle contacts |")
    print("|---|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    tally: dict[str, list[dict[str, Any]]] = {label: [] for label, _, _ in ctls}
    for s in scenarios(ns, args.random):
        name = s.name.split(" N=")[0] + (f" ({s.tube.length:.0f} m)" if s.name.startswith("random") else "")
        if not s.fits():
            print(f"| {name} | {s.n} | - | start pack does not fit | | | | | | | | | |", flush=True)
            continue
        for label, kind, fparams in ctls:
            kw = s.kwargs()
            m = simulate(controller=kind, params=DEFAULTS, flocking=fparams, **kw).metrics
            tally[label].append(m)
            print(f"| {name} | {s.n} | {label} | {'yes' if safe(m) else 'NO'} | {_f(m['pass_through_time_s'])} "
                  f"| {_f(m['capacity_bound_s'])} | {_f(m['ratio_to_capacity_bound'])} | {_f(m['min_separation_m'], 3)} "
                  f"| {m['conflicts']} | {_f(m['min_disc_boundary_clearance_m'], 3)} | {m['disc_exits']} "
                  f"| {m['tube_exits']} | {m['obstacle_contacts']} |", flush=True)
    print("\n| controller | runs | safe | completed | median x cap (completed) | median x cap (safe) |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, runs in tally.items():
        done = [m["ratio_to_capacity_bound"] for m in runs if m["completed"]]
        ok = [m["ratio_to_capacity_bound"] for m in runs if safe(m)]
        print(f"| {label} | {len(runs)} | {len(ok)} | {len(done)} | {_f(statistics.median(done) if done else None)} "
              f"| {_f(statistics.median(ok) if ok else None)} |")
    print(f"\n({time.monotonic() - t0:.0f} s wall)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
