"""How the exact planner's time and peak memory grow with the obstacle count.

    python benchmarks/exact_scaling.py                     # 100 .. 100,000 obstacles
    python benchmarks/exact_scaling.py --counts 100 1000 --mem-cap-gib 4

Each row is one :func:`columba.planner.path.exact.shortest_path` call in a fresh
subprocess (so peak RSS is that call's, plus the interpreter's), under an address-space
cap (``RLIMIT_AS``) so that a planner that asks for too much fails with MemoryError
instead of taking the machine down.  Three layouts at 0.4 m clearance, the first two
around the paper's Table 2 route ((1, 3) -> (8, 3); its four discs block the line):

* ``far``: the four discs plus ``n`` discs of radius 0.1 m in a band 17-57 m away from
  the route (the issue's "100,000 obstacles away from the route");
* ``field``: the four discs plus ``n`` discs of radius 0.1 m spread uniformly (0.02 per
  square metre, so the field grows with ``n``) all around the route, a few near it;
* ``across``: the same field, but the route crosses all of it (from 1 m inside its
  left edge to 1 m inside its right edge): most obstacles are near the route and enter
  the tangent graph -- the worst case, where only the graph's own economy helps.

Prints a table: layout, n, wall time [s], peak RSS [MiB], the RSS before the call
[MiB], and the path length [m] (the same in every row of a layout if the planner is
exact: the added discs never touch the shortest path) or the error.  Run it under the
shared lock (``flock /tmp/columba-flight.lock python benchmarks/exact_scaling.py``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

TABLE2_CENTRES = [(2.5, 6.5), (5.0, 3.0), (2.2, 1.5), (7.5, 6.0)]
TABLE2_RADII = [1.5, 0.8, 0.8, 0.5]
START, GOAL, CLEARANCE_M = (1.0, 3.0), (8.0, 3.0), 0.4
FIELD_DENSITY_PER_M2 = 0.02


def layout(kind: str, n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float],
                                                    tuple[float, float], tuple[float, float]]:
    """(centres, radii, bounds, start, goal) of one benchmark case."""
    rng = np.random.default_rng(seed)
    if kind == "across":
        half = 0.5 * np.sqrt(n / FIELD_DENSITY_PER_M2)
        start, goal = (-half + 1.0, 0.0), (half - 1.0, 0.0)
        c = rng.uniform(-half, half, (n, 2))
        c = c[(np.linalg.norm(c - start, axis=1) > 1.0) & (np.linalg.norm(c - goal, axis=1) > 1.0)]
        return c, np.full(c.shape[0], 0.1), (-half, half, -half, half), start, goal
    if kind == "far":
        extra = np.column_stack([rng.uniform(-40.0, 50.0, n), rng.uniform(20.0, 60.0, n)])
        bounds = (-40.0, 50.0, -10.0, 60.0)
    elif kind == "field":
        half = max(10.0, 0.5 * np.sqrt(n / FIELD_DENSITY_PER_M2))
        extra = rng.uniform(-half, half, (n, 2)) + np.array([4.5, 3.0])
        # keep start and goal clear, as a valid mission must
        far = (np.linalg.norm(extra - START, axis=1) > 1.0) & (np.linalg.norm(extra - GOAL, axis=1) > 1.0)
        extra = extra[far]
        bounds = (4.5 - half, 4.5 + half, 3.0 - half, 3.0 + half)
    else:
        raise ValueError(kind)
    centres = np.vstack([np.array(TABLE2_CENTRES), extra])
    radii = np.concatenate([TABLE2_RADII, np.full(extra.shape[0], 0.1)])
    return centres, radii, bounds, START, GOAL


def run_one(kind: str, n: int) -> dict[str, object]:
    """One case in this process: the numbers of a table row."""
    from columba.planner.mission.geometry import Obstacles
    from columba.planner.path.exact import shortest_path

    centres, radii, bounds, start, goal = layout(kind, n)
    obstacles = Obstacles.discs(centres, radii)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t0 = time.perf_counter()
    try:
        path = shortest_path(obstacles, start, goal, CLEARANCE_M, bounds)
        outcome = f"{path.length_m:.4f} m"
    except MemoryError:
        outcome = "MemoryError"
    elapsed = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"kind": kind, "n": n, "time_s": elapsed, "peak_mib": peak, "before_mib": before, "outcome": outcome}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[100, 1000, 10_000, 100_000])
    ap.add_argument("--layouts", nargs="+", default=["far", "field", "across"], choices=["far", "field", "across"])
    ap.add_argument("--mem-cap-gib", type=float, default=8.0, help="address-space cap of each run")
    ap.add_argument("--timeout-s", type=float, default=600.0)
    ap.add_argument("--one", nargs=2, metavar=("LAYOUT", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one[0], int(args.one[1]))))
        return 0

    cap = int(args.mem_cap_gib * (1 << 30))

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))

    print(f"exact planner at {CLEARANCE_M} m clearance (Table 2 route but 'across'); "
          f"each run capped at {args.mem_cap_gib:g} GiB and {args.timeout_s:g} s")
    print(f"{'layout':<6} {'n':>7} {'time_s':>8} {'peak_MiB':>9} {'base_MiB':>9}  result")
    for kind in args.layouts:
        for n in args.counts:
            try:
                done = subprocess.run([sys.executable, __file__, "--one", kind, str(n)], capture_output=True,
                                      text=True, timeout=args.timeout_s, preexec_fn=limit)
                lines = done.stdout.strip().splitlines()
                row = json.loads(lines[-1]) if done.returncode == 0 and lines else None
            except subprocess.TimeoutExpired:
                row, done = None, None
            if row is None:
                why = "timeout" if done is None else (done.stderr.strip().splitlines() or ["failed"])[-1][:60]
                print(f"{kind:<6} {n:>7} {'-':>8} {'-':>9} {'-':>9}  {why}")
            else:
                print(f"{kind:<6} {n:>7} {row['time_s']:>8.2f} {row['peak_mib']:>9.0f} {row['before_mib']:>9.0f}"
                      f"  {row['outcome']}")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
