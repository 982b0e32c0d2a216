"""One agent freezes mid-flight: seeded Monte Carlo, offline, as the agents fly.

    python benchmarks/frozen_agent.py                 # sine tube 40 runs, Table 2 20 runs
    python benchmarks/frozen_agent.py --runs 100 --seed 3

Each run: a random victim freezes at a random time 2-7 s into the flight
(:func:`columba.planner.swarm.frozen.fly_with_frozen_agent`: no more states from it,
its vehicle flies the last setpoint for COM_OF_LOSS_T, then holds).  Rows: the mission,
the controller (Columba's defaults, ``control.FAST``, and FAST with its
``failsafe_horizon_s`` set to COM_OF_LOSS_T), and COM_OF_LOSS_T (0.5 s as the agents set
it, PX4's default 1 s; the others' model of a silent vehicle assumes the same).
Printed: runs with a pair closer than 2 r_p, the smallest distance from the victim to
anyone after the freeze (min, 10th percentile, median), and the price: the mission's
offline pass-through time with that controller and no freeze.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from columba.planner.mission.loading import load_mission
from columba.planner.swarm.control import DEFAULTS, FAST
from columba.planner.swarm.formation import start_positions
from columba.planner.swarm.frozen import fly_with_frozen_agent
from columba.planner.swarm.hierarchy import Hierarchy
from columba.planner.swarm.neighbours import COAST_S
from columba.planner.swarm.simulation import mission_tube, simulate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def rows(missions: list[tuple[str, int]], seed: int) -> list[dict]:
    out = []
    for config, runs in missions:
        m = load_mission(CONFIGS / config)
        tube = mission_tube(m)
        ids = tuple(range(1, m.swarm.count + 1))
        h = Hierarchy.from_spec(m.swarm, ids)
        starts = start_positions(tube, len(ids), m.swarm.formation)
        cases = np.random.default_rng(seed)
        draws = [(int(cases.integers(1, len(ids) + 1)), float(cases.uniform(2.0, 7.0))) for _ in range(runs)]
        for name, base, guard in (("defaults", DEFAULTS, False), ("FAST", FAST, False),
                                  ("FAST + failsafe horizon", FAST, True)):
            for coast in (COAST_S, 1.0):
                params = dataclasses.replace(base, failsafe_horizon_s=coast) if guard else base
                t0 = time.perf_counter()
                victim_min, bad = [], 0
                for victim, at in draws:
                    r = fly_with_frozen_agent(tube, params, h, starts, victim, at, coast_s=coast)
                    victim_min.append(r.victim_min_m)
                    bad += r.min_separation_m < 2 * params.r_p
                q = np.percentile(victim_min, [0, 10, 50])
                passage = simulate(m, params=params, record=False).metrics["pass_through_time_s"]
                out.append({"mission": config, "controller": name, "com_of_loss_t_s": coast, "runs": runs,
                            "conflict_runs": bad, "victim_min_m": float(q[0]), "victim_p10_m": float(q[1]),
                            "victim_p50_m": float(q[2]), "pass_through_s": passage,
                            "cpu_s": time.perf_counter() - t0})
                print(out[-1], flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=None, help="runs per row (default: 40 sine tube, 20 Table 2)")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    missions = [("sine_tube.toml", args.runs or 40), ("paper_table2.toml", args.runs or 20)]
    table = rows(missions, args.seed)
    print()
    print("| mission | controller | COM_OF_LOSS_T [s] | runs | runs < 2 r_p | victim min / p10 / p50 [m] "
          "| pass-through [s] |")
    print("|---|---|---|---|---|---|---|")
    for r in table:
        print(f"| {r['mission']} | {r['controller']} | {r['com_of_loss_t_s']:g} | {r['runs']} | {r['conflict_runs']} | "
              f"{r['victim_min_m']:.3f} / {r['victim_p10_m']:.3f} / {r['victim_p50_m']:.3f} | "
              f"{r['pass_through_s']:.2f} |")


if __name__ == "__main__":
    main()
