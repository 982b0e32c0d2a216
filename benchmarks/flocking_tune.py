"""Tune the flocking baseline as Vasarhelyi et al. tuned theirs: an evolutionary search
over its parameters for speed under a hard safety constraint; prints what it found and
writes the set as data (``configs/flocking_tuned.toml``, read by
:func:`columba.planner.swarm.flocking.tuned_params`).

    nice -n 15 python benchmarks/flocking_tune.py                      # the bounded default search
    nice -n 15 python benchmarks/flocking_tune.py --popsize 2 --maxiter 4 --out /tmp/t.toml

Search: scipy's ``differential_evolution`` (``best1bin``, Latin-hypercube start with the
default set as one member, fixed seed, no polish, one worker) over the 13 parameters of
:data:`BOUNDS` (the speed limit ``v_max = 3 m/s`` and the 3 m run-out past the finishing
line are the pigeon agents', not searched).

Fitness, over :func:`tuning_scenarios` (short and seeded: the first 15 m of the sine
tube with 10 vehicles and two random tubes with 20, with start jitter; ``--scenarios
all`` puts Table 2's PIO tube in place of one, where no safe set was found): a *safe* set -- every scenario completed within its time limit, no pair
of centres ever closer than 2 r_p (0 conflicts, min separation >= 2 r_p) and no disc
ever outside the tube (0 disc exits, min disc clearance >= 0) -- scores the mean over the
scenarios of pass-through time / capacity bound (< 10 for anything that completes);
an unsafe or incomplete one scores 100 plus its violations (conflicts, disc exits,
vehicles not through, how far below 2 r_p and outside the wall it came), so the search
is pulled towards safety first, then speed.  The constraint is hard: no unsafe set can
beat any safe one.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scenarios import ROOT, Scenario, random_tube, sine_short, table2  # noqa: E402

from columba.planner.swarm.control import DEFAULTS  # noqa: E402
from columba.planner.swarm.flocking import FLOCKING_DEFAULTS, FlockingParams  # noqa: E402
from columba.planner.swarm.simulation import simulate  # noqa: E402

# name: (low, high); the documented search space
BOUNDS: dict[str, tuple[float, float]] = {
    "v_flock": (0.5, 3.0),  # preferred migration speed [m/s]
    "r0_rep": (0.5, 2.0),  # repulsion range [m]
    "p_rep": (0.2, 10.0),  # repulsion gain [1/s]
    "r0_frict": (0.0, 3.0),  # friction stopping-point offset [m]
    "c_frict": (0.0, 1.0),  # friction coefficient [-]
    "v_frict": (0.0, 1.0),  # friction velocity slack [m/s]
    "p_frict": (0.5, 10.0),  # friction braking gain [1/s]
    "a_frict": (0.5, 6.0),  # friction braking acceleration [m/s^2]
    "r0_shill": (0.25, 1.0),  # shill stopping-point offset from the wall [m]
    "v_shill": (0.5, 4.0),  # shill agent speed [m/s]
    "p_shill": (0.5, 10.0),  # shill braking gain [1/s]
    "a_shill": (0.5, 6.0),  # shill braking acceleration [m/s^2]
    "c_shill": (0.0, 2.0),  # shill coefficient [-]
}
NAMES = tuple(BOUNDS)
BASE = dataclasses.replace(FLOCKING_DEFAULTS, v_max=DEFAULTS.v_max, exit_distance_m=DEFAULTS.exit_distance_m)


def tuning_scenarios(which: str = "tubes") -> list[Scenario]:
    """``robust`` (default): the sine tube's first 15 m (N = 10, 20) and random tubes at
    N = 20 and 30; ``tubes``: the sine tube's first 15 m (N = 10) and two random tubes
    (N = 20), where a safe flocking set exists; ``all``: the first, Table 2's PIO tube (N = 20) and one
    random tube -- in Table 2's 0.8 m waist no set was found that keeps every disc
    inside and 2 r_p apart (507 evaluations: best 1 conflict, 7 disc exits)."""
    if which == "all":
        return [sine_short(10, seed=1), table2(20), random_tube(7, 20)]
    if which == "tubes":
        return [sine_short(10, seed=1), random_tube(0, 20), random_tube(15, 20)]
    # robust: more sizes and tubes (a set tuned on three scenarios was safe on 5 of the
    # 20 runs of benchmarks/flocking_vs_pigeon.py)
    return [sine_short(10, seed=1), sine_short(20, seed=3), random_tube(0, 20), random_tube(15, 20),
            random_tube(5, 20), random_tube(13, 20), random_tube(15, 30), random_tube(0, 30), random_tube(5, 30)]


def params_of(x: np.ndarray) -> FlockingParams:
    return dataclasses.replace(BASE, **{k: float(v) for k, v in zip(NAMES, x)})


def run(params: FlockingParams, scenario: Scenario, limit_s: float | None = None) -> dict[str, Any]:
    kw = scenario.kwargs()
    return simulate(controller="flocking", flocking=params, params=DEFAULTS, time_limit_s=limit_s, **kw).metrics


def evaluate(params: FlockingParams, scenarios: list[Scenario], limits: list[float]) -> tuple[float, list[dict[str, Any]]]:
    """(fitness, the runs' metrics): see the module docstring."""
    runs = [run(params, s, lim) for s, lim in zip(scenarios, limits)]
    violation = 0.0
    ratios = []
    for m in runs:
        sep = m["min_separation_m"] if m["min_separation_m"] is not None else math.inf
        disc = m["min_disc_boundary_clearance_m"] if m["min_disc_boundary_clearance_m"] is not None else 0.0
        violation += m["conflicts"] + m["disc_exits"] + (m["n"] - m["passed"])
        violation += 10.0 * max(0.0, 2 * m["r_p_m"] - sep) + 10.0 * max(0.0, -disc)
        if m["completed"]:
            ratios.append(m["pass_through_time_s"] / m["capacity_bound_s"])
    if violation > 0 or len(ratios) < len(runs):
        return 100.0 + violation, runs
    return float(np.mean(ratios)), runs


def write_params(path: Path, params: FlockingParams, fitness: float, note: str) -> None:
    lines = [
        "# The flocking baseline (Vasarhelyi et al. 2018) tuned by benchmarks/flocking_tune.py:",
        "# differential evolution for speed under a hard safety constraint (0 pairs closer than",
        "# 2 r_p, no disc outside the tube) on short seeded scenarios; read by",
        "# columba.planner.swarm.flocking.tuned_params() (names as FlockingParams; unset = default).",
        f"# {note}",
        f"# fitness {fitness:.4f} (< 10: safe on every tuning scenario; mean pass-through / capacity bound)",
        "",
        "[flocking]",
    ]
    for k in (*NAMES, "v_max", "exit_distance_m"):
        lines.append(f"{k} = {getattr(params, k):.6g}")
    path.write_text("\n".join(lines) + "\n")


def _row(name: str, m: dict[str, Any]) -> str:
    def f(x: Any, d: int = 2) -> str:
        return "-" if x is None else f"{x:.{d}f}"
    return (f"| {name} | {'yes' if m['completed'] else 'NO'} | {f(m['pass_through_time_s'])} | {f(m['capacity_bound_s'])} "
            f"| {f(m['ratio_to_capacity_bound'])} | {f(m['min_separation_m'], 3)} | {m['conflicts']} "
            f"| {f(m['min_disc_boundary_clearance_m'], 3)} | {m['disc_exits']} |")


def main(argv: list[str] | None = None) -> int:
    from scipy.optimize import differential_evolution

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--popsize", type=int, default=3, help="population = popsize x 13 parameters")
    ap.add_argument("--maxiter", type=int, default=12, help="generations")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "configs" / "flocking_tuned.toml")
    ap.add_argument("--scenarios", choices=("robust", "tubes", "all"), default="robust")
    ap.add_argument("--start", choices=("defaults", "tuned"), default="defaults",
                    help="the set put into the first population (tuned: configs/flocking_tuned.toml)")
    args = ap.parse_args(argv)

    scenarios = tuning_scenarios(args.scenarios)
    bounds_t = [run(BASE, s)["capacity_bound_s"] for s in scenarios]
    limits = [3.0 * b + 5.0 for b in bounds_t]  # short: a safe set slower than this is no baseline
    start = BASE
    if args.start == "tuned":
        from columba.planner.swarm.flocking import tuned_params

        start = tuned_params(v_max=BASE.v_max, exit_distance_m=BASE.exit_distance_m)
    x0 = np.array([getattr(start, k) for k in NAMES])
    lo = np.array([BOUNDS[k][0] for k in NAMES])
    hi = np.array([BOUNDS[k][1] for k in NAMES])
    x0 = np.clip(x0, lo, hi)
    base_fit, base_runs = evaluate(params_of(x0), scenarios, limits)
    print(f"scenarios: {', '.join(s.name for s in scenarios)}; time limits {', '.join(f'{x:.1f}' for x in limits)} s")
    print(f"{args.start} set: fitness {base_fit:.3f}")
    evals = [0]
    best = [math.inf]
    t0 = time.monotonic()

    def fitness(x: np.ndarray) -> float:
        evals[0] += 1
        value, _ = evaluate(params_of(x), scenarios, limits)
        if value < best[0]:
            best[0] = value
            print(f"  eval {evals[0]} ({time.monotonic() - t0:.0f} s): best {value:.4f}", flush=True)
        return value

    res = differential_evolution(fitness, list(zip(lo, hi)), popsize=args.popsize, maxiter=args.maxiter,
                                 seed=args.seed, polish=False, init="latinhypercube", x0=x0, tol=1e-3,
                                 workers=1, updating="immediate")
    tuned = params_of(res.x)
    fit, runs = evaluate(tuned, scenarios, limits)
    wall = time.monotonic() - t0
    note = (f"popsize {args.popsize}, maxiter {args.maxiter}, seed {args.seed}, from the {args.start} set: "
            f"{res.nfev} evaluations "
            f"of {len(scenarios)} scenarios ({', '.join(s.name for s in scenarios)}) in {wall:.0f} s")
    print(f"\n{note}; fitness {fit:.4f} ({'safe' if fit < 10 else 'NOT safe'} on every scenario)\n")
    print(f"| parameter | default | {args.start} start | tuned | search range |")
    print("|---|---:|---:|---:|---|")
    for k in NAMES:
        print(f"| {k} | {getattr(BASE, k):.3g} | {getattr(start, k):.3g} | {getattr(tuned, k):.3g} "
              f"| {BOUNDS[k][0]:g}-{BOUNDS[k][1]:g} |")
    print("\n| scenario | set | done | pass-through [s] | capacity bound [s] | ratio | min sep [m] | conflicts "
          "| min disc-wall [m] | disc exits |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for s, a, b in zip(scenarios, base_runs, runs):
        print(_row(f"{s.name} | start ({args.start})", a))
        print(_row(f"{s.name} | tuned", b))
    write_params(args.out, tuned, fit, note)
    print(f"\nwritten: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
