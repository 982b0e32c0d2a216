"""The Table 2 mission and the sine tube flown end to end in field conditions (issue 10).

Each row is one loopback flight (:class:`columba.gcs.harness.LoopbackStack`: the daemon,
the simulator with the row's options, the agents; security on) of one mission under one
condition:

=============  ===================================================================
``calm``       as the simulator starts by default (each vehicle's origin at its start)
``origins``    per-vehicle EKF origins moved 20 m from each start (seeded)
``rtk``        position noise 0.02 m, velocity 0.02 m/s (``--sensor rtk``)
``gps03``      position noise 0.3 m (``--pos-noise 0.3 --vel-noise 0.1``)
``wind``       2 m/s steady + 0.5 m/s gusts, RTK noise
``loss20``     20 % loss on every link, RTK noise
``delay``      80 +/- 40 ms delay (normal jitter) on every link, RTK noise
``wind_loss20`` wind and 20 % loss, RTK noise
``wind_delay`` wind and 80 +/- 40 ms delay, RTK noise
``combined``   all of the above at RTK noise
=============  ===================================================================

Each row's mission declares the same noise and wind in ``[conditions]`` (``DECLARED``), so
the plan takes the law's margins from them, or the daemon refuses the mission up front
(``refused``, with its reason).  It prints, per row: the verdict, pass-through, minimum
separation (2 r_p = 0.5 m is a conflict), conflicts, the smallest disc-to-obstacle gap,
tube and disc exits, geofence breaches.  The safety figures are the daemon's monitor's,
from the vehicles' own (noisy) telemetry, as a real ground station sees them::

    python benchmarks/field_flown.py                     # every row, both missions
    python benchmarks/field_flown.py -c rtk -m sine_tube --seed 3
    python benchmarks/field_flown.py -m paper_fig6 -c calm   # the paper's parameters, flown
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

RTK = ("--sensor", "rtk")
CONDITIONS: dict[str, tuple[str, ...]] = {
    "calm": (),
    "origins": ("--origin-offset", "20"),
    "rtk": RTK,
    "gps03": ("--pos-noise", "0.3", "--vel-noise", "0.1"),
    "wind": (*RTK, "--wind", "1.2,1.6", "--gust", "0.5"),
    "loss20": (*RTK, "--loss", "0.2"),
    "delay": (*RTK, "--delay-ms", "80", "--jitter-ms", "40", "--jitter-dist", "normal"),
    "wind_loss20": (*RTK, "--wind", "1.2,1.6", "--gust", "0.5", "--loss", "0.2"),
    "wind_delay": (*RTK, "--wind", "1.2,1.6", "--gust", "0.5", "--delay-ms", "80", "--jitter-ms", "40",
                   "--jitter-dist", "normal"),
    "combined": (*RTK, "--origin-offset", "20", "--wind", "1.2,1.6", "--gust", "0.5", "--loss", "0.2",
                 "--delay-ms", "80", "--jitter-ms", "40", "--jitter-dist", "normal"),
}
MISSIONS = ("paper_table2", "sine_tube", "paper_fig6")
DEFAULT_MISSIONS = ("paper_table2", "sine_tube")
# what each row's mission declares (``[conditions]``, planner/mission/schema.py ConditionsSpec):
# the same noise and wind the simulator makes, so the plan takes its margins from them
# (or the daemon refuses the mission up front)
_RTK_DECL = {"pos_noise_m": 0.02, "vel_noise_m_s": 0.02}
_WIND_DECL = {"wind_m_s": 2.0, "gust_m_s": 0.5}
_LINK_DECL = {"link_delay_s": 0.08}  # what `ping` says of an 80 +/- 40 ms link
DECLARED: dict[str, dict[str, float]] = {
    "calm": {},
    "origins": {},
    "rtk": _RTK_DECL,
    "gps03": {"pos_noise_m": 0.3, "vel_noise_m_s": 0.1},
    "wind": {**_RTK_DECL, **_WIND_DECL},
    "loss20": _RTK_DECL,
    "delay": {**_RTK_DECL, **_LINK_DECL},
    "wind_loss20": {**_RTK_DECL, **_WIND_DECL},
    "wind_delay": {**_RTK_DECL, **_WIND_DECL, **_LINK_DECL},
    "combined": {**_RTK_DECL, **_WIND_DECL, **_LINK_DECL},
}


def declared_mission(path: Path, condition: str, out_dir: Path) -> Path:
    """The mission file with the row's ``[conditions]`` appended (or as it is, when calm)."""
    decl = DECLARED[condition]
    if not decl:
        return path
    out_dir.mkdir(parents=True, exist_ok=True)
    out = out_dir / f"{path.stem}-{condition}.toml"
    out.write_text(path.read_text(encoding="utf-8") + "\n[conditions]\n"
                   + "".join(f"{k} = {v}\n" for k, v in decl.items()), encoding="utf-8")
    return out


def fly(mission: str, condition: str, out_dir: Path, seed: int, agent_args: tuple[str, ...] = ()) -> dict[str, Any]:
    from columba.gcs.harness import LoopbackStack, UploadRefused, fly_under_fault
    from columba.planner.mission.loading import load_mission

    here = Path(__file__).resolve().parent.parent
    path = declared_mission(here / "configs" / f"{mission}.toml", condition, out_dir / "missions")
    count = load_mission(path, check_geometry=False).swarm.count
    seeds = ("--field-seed", str(seed), "--link-seed", str(seed), "--origin-seed", str(seed))
    stack = LoopbackStack(path, out_dir / f"{mission}-{condition}", count, sim_args=(*CONDITIONS[condition], *seeds),
                          agent_args=agent_args)
    row: dict[str, Any] = {"mission": mission, "condition": condition, "declared": DECLARED[condition]}
    t0 = time.monotonic()
    try:
        stack.start()
    except UploadRefused as err:
        stack.stop()
        return {**row, "phase": "refused", "error": str(err)}
    except Exception as err:  # noqa: BLE001 -- the row reports it
        stack.stop()
        return {**row, "phase": "error", "error": f"{type(err).__name__}: {err}"}
    flight = fly_under_fault(stack, None, timeout_s=200.0)
    r = flight.result
    fence = (flight.settled.get("geofence") or {})
    breaches = fence.get("breaches") or {}
    return {
        **row, "phase": flight.phase, "completed": r.get("completed"), "finished": f"{r.get('finished')}/{r.get('count')}",
        "pass_s": r.get("pass_through_time_s"), "min_sep_m": r.get("min_separation_m"), "conflicts": r.get("conflicts"),
        "disc_obstacle_gap_m": r.get("min_disc_obstacle_gap_m"), "contacts": r.get("obstacle_contacts"),
        "tube_exits": r.get("tube_exits"), "disc_exits": r.get("disc_exits"),
        "breaches": sum(breaches.values()) if isinstance(breaches, dict) else breaches,
        "failures": [f.get("kind") for f in r.get("failures", [])], "error": flight.error,
        "wall_s": round(time.monotonic() - t0, 1),
    }


def _f(v: Any) -> str:
    return f"{v:.3f}" if isinstance(v, float) else "-" if v is None else str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-c", "--condition", action="append", choices=tuple(CONDITIONS))
    ap.add_argument("-m", "--mission", action="append", choices=MISSIONS)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("/tmp/columba-field-flown"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--agent-arg", action="append", default=[],
                    help="passed to every `columba agent run`, e.g. --agent-arg=--takeoff --agent-arg=autopilot")
    args = ap.parse_args(argv)
    print(f"load before: {os.getloadavg()[0]:.2f}")
    cols = ("mission", "condition", "phase", "finished", "pass_s", "min_sep_m", "conflicts", "disc_obstacle_gap_m",
            "contacts", "tube_exits", "disc_exits", "breaches", "failures")
    print(" | ".join(cols), flush=True)
    rows = []
    for mission in args.mission or DEFAULT_MISSIONS:
        for condition in args.condition or tuple(c for c in CONDITIONS if c != "calm"):
            row = fly(mission, condition, args.out, args.seed, tuple(args.agent_arg))
            rows.append(row)
            print(" | ".join(_f(row.get(c)) for c in cols) + (f"  ({row['error']})" if row.get("error") else ""),
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main())
