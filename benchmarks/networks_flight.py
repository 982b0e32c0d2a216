"""One loopback flight of a mission split into several MAVLink networks (printed, never asserted).

The whole stack (``LoopbackStack``: daemon, one simulator process per network, the
agents) flies a mission whose vehicles are split into networks of ``--network-size``
(default 3, so that six vehicles are two networks with the same sysids 1-3; real missions
use 254, planner/mission/ids.py).  Printed: per vehicle its id, its (network, sysid), the
simulator process that flew it and where the daemon's monitor had it at the end; then
the result (completed, conflicts, min separation, tube exits, the geofence on every
vehicle).  Default: ``configs/corridor.toml`` with 6 vehicles.

    nice -n 10 flock /tmp/columba-flight.lock python benchmarks/networks_flight.py [--count 6] [--network-size 3]
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from columba.gcs.harness import LoopbackStack
    from columba.planner.mission.ids import networks, split

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", type=Path, default=ROOT / "configs" / "corridor.toml")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--network-size", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="keep the stack's logs and tlogs here")
    args = ap.parse_args(argv)
    text = re.sub(r"(?m)^count = \d+", f"count = {args.count}", args.mission.read_text())
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        mission = out / "mission.toml"
        out.mkdir(parents=True, exist_ok=True)
        mission.write_text(text)
        t0 = time.monotonic()
        with LoopbackStack(mission, out / "stack", args.count, network_size=args.network_size,
                           network_stride=100) as stack:
            client = stack.client()
            reply = client.upload(mission)
            assert reply.ok, reply.error
            stack.wait_agents_up(client)
            assert client.command("start", reply.mission_id).get("ok")
            status = client.wait(reply.mission_id, timeout_s=180)
            client.close()
            sims = sorted(n for n in stack.procs if n.startswith("sim"))
        wall = time.monotonic() - t0
    result = status["result"] or {}
    print(f"{args.count} vehicles in {networks(args.count, args.network_size)} MAVLink networks of "
          f"{args.network_size}; simulator processes: {', '.join(sims)}; stack wall time {wall:.1f} s")
    print(f"{'vid':>4} {'net:sysid':>9} {'label':>6} {'finished':>8} {'geofence':>8} {'xy at end [m]':>16}")
    fence = (status.get("geofence") or {}).get("vehicles", {})
    for v in status["vehicles"]:
        n, s = split(v["sysid"], args.network_size)
        xy = v.get("xy") or [float("nan")] * 2
        print(f"{v['sysid']:>4} {f'{n}:{s}':>9} {v.get('label', ''):>6} {str(v.get('finished')):>8} "
              f"{'ok' if fence.get(str(v['sysid']), {}).get('ok') else '-':>8} {xy[0]:>7.2f} {xy[1]:>7.2f}")
    print(f"phase {status['phase']}: completed {result.get('completed')}, conflicts {result.get('conflicts')}, "
          f"min separation {result.get('min_separation_m')} m, tube exits {result.get('tube_exits')}, "
          f"pass-through {result.get('pass_through_time_s')} s")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0 if status["phase"] == "completed" else 1


if __name__ == "__main__":
    raise SystemExit(main())
