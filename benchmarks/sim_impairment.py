"""What the simulator's own link impairments cost: the same fleet with perfect and impaired links.

Each row is one run of ``benchmarks/sim.py``'s measurement (default telemetry rates to
two UDP sinks per vehicle, 20 Hz velocity setpoints in from another process) with the
link impairment of that row on every vehicle, both directions.  Reported: the loop's CPU
(cores), the built LOCAL_POSITION_NED rate (the physics and telemetry schedule, which
impairments must not slow down), what vehicle N's client receives, the setpoints that
reach the vehicles, and loop stalls.  Usage:
python benchmarks/sim_impairment.py [--sizes 250] [--seconds 4]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import sim as sim_benchmark  # noqa: E402  (the sibling script)

from columba.vehicle_sim.config import Impairment, LinkImpairment  # noqa: E402

ROWS: list[tuple[str, LinkImpairment | None]] = [
    ("perfect", None),
    ("loss 0.2", LinkImpairment.of(Impairment(loss=0.2))),
    ("loss 0.2 bursts 5", LinkImpairment.of(Impairment(loss=0.2, loss_burst=5.0))),
    ("delay 50+-20 ms", LinkImpairment.of(Impairment(delay_ms=50.0, jitter_ms=20.0))),
    ("all: loss 0.2 b5, 50+-20 ms, dup 0.05",
     LinkImpairment.of(Impairment(loss=0.2, loss_burst=5.0, delay_ms=50.0, jitter_ms=20.0, duplicate=0.05))),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--sizes", default="250")
    ap.add_argument("--rows", default=",".join(str(k) for k in range(len(ROWS))), help="which rows, e.g. 0,3")
    args = ap.parse_args(argv)
    rows = [ROWS[int(k)] for k in args.rows.split(",")]
    print(f"{'N':>4} {'link (both directions)':<38} {'CPU [core]':>10} {'ms CPU/veh/s':>13} {'LPN built Hz':>13} "
          f"{'LPN rx Hz':>10} {'SP in/s':>8} {'stalls':>7}")
    for n in [int(x) for x in args.sizes.split(",")]:
        for name, link in rows:
            r = sim_benchmark.run(n, args.seconds, True, **({} if link is None else {"link": link}))
            print(f"{n:>4} {name:<38} {r['cpu_core']:>10.2f} {r['cpu_ms_per_vehicle_s']:>13.2f} "
                  f"{r['lpn_min_hz']:>13.1f} {r['lpn_received_hz']:>10.1f} {r['setpoints_in']:>8.0f} "
                  f"{r['dropped_ticks']:>7d}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
