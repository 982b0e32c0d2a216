"""Replanning in flight, measured: plan time and the time until every agent flies the new version.

    python benchmarks/replan.py                      # 20 vehicles, 30 obstacles, 12 updates 2 s apart in one flight
    python benchmarks/replan.py --updates 40 --period 0.8 --flights 2 --offline 500

Two parts, one table:

* offline (no processes): the daemon's replan compile (:func:`columba.gcs.daemon.compile.compile_replan`:
  the stretch of the current tube around the swarm, the exact planner from its end to the
  goal, the tube fit, the checks) for ``--offline`` swarm positions along the tube, each with
  an obstacle dropped ahead of the swarm;
* flown (``LoopbackStack``: the daemon, the simulator and the agents as processes, security
  on): while the swarm flies, every ``--period`` seconds an update -- an obstacle dropped on
  the current tube 5 m ahead of the leading vehicle, or the goal moved -- and, for each, the
  daemon's plan time (its reply) and the time from sending the update to the moment every
  agent's published state carries the new plan version (this script's own subscription to
  the agents' states; a state is published every control period, 50 ms), and the daemon's
  own figure (from the update's arrival, status ``replan.switch``).  The flight's safety
  figures are the daemon monitor's.

Aims (issue 13): plan under 50 ms, every agent switched within 250 ms p99, at 20 vehicles
and 30 obstacles.  Run flights under the shared lock: ``flock /tmp/columba-flight.lock python
benchmarks/replan.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def mission_text(count: int, obstacles: int, seed: int) -> str:
    """A 60 m field with ``obstacles`` seeded discs away from the start and the goal."""
    rng = np.random.default_rng(seed)
    discs = []
    while len(discs) < obstacles:
        x, y, r = rng.uniform(10.0, 52.0), rng.uniform(-5.5, 5.5), rng.uniform(0.3, 0.6)
        if all(math.hypot(x - a, y - b) > r + c + 1.5 for a, b, c in discs):
            discs.append((round(x, 2), round(y, 2), round(r, 2)))
    obst = ", ".join(f"{{ center = [{x}, {y}], radius = {r} }}" for x, y, r in discs)
    return f"""id = "replan-bench"
name = "benchmarks/replan.py: {count} vehicles, {obstacles} obstacles"

[environment]
bounds = [-1.0, 61.0, -7.0, 7.0]
obstacles = [{obst}]

[route]
start = [0.0, 0.0]
goal = [58.0, 0.0]

[tube]
min_radius_m = 0.6
max_radius_m = 1.5

[planner]
algorithm = "exact"

[swarm]
count = {count}
altitude_m = 2.0

[swarm.formation]
kind = "grid"
spacing_m = 0.8
"""


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def offline(text: str, runs: int) -> list[float]:
    """Plan times [s] of the daemon's replan compile at ``runs`` swarm positions."""
    from columba.gcs.daemon import replan
    from columba.gcs.daemon.compile import compile_mission, compile_replan, read_mission

    mission = read_mission(text, "bench")
    plan = compile_mission(mission, "bench", issued_at=0.0).plan
    tube = plan.tube.to_tube()
    n = mission.swarm.count
    times = []
    rng = np.random.default_rng(1)
    for k in range(runs):
        lead = rng.uniform(8.0, tube.length - 12.0)
        along = {i + 1: lead - 0.5 * (i // 3) for i in range(n)}
        positions = {i: tuple(float(c) for c in tube.point_at(a)) for i, a in along.items()}
        x, y = tube.point_at(lead + 5.0) + tube.tangent_at(lead + 5.0)[::-1] * np.array([-1, 1]) * 0.4
        update = replan.add_obstacle(text, "bench", float(x), float(y), 0.3)
        t0 = time.perf_counter()
        try:
            compile_replan(update, plan, positions, along, issued_at=1.0, source="bench")
        except replan.NoRoute:
            continue
        times.append(time.perf_counter() - t0)
    return times


class StateWatch:
    """When each agent's published state first carried each plan version code, from our own
    subscription (perf_counter s)."""

    def __init__(self, session, prefix: str = "columba") -> None:
        from columba.gcs.protocol import AgentState, Keys

        self._first: dict[tuple[int, int], float] = {}
        self._cond = threading.Condition()

        def on_state(sample) -> None:
            t = time.perf_counter()
            try:
                st = AgentState.decode(sample.payload.to_bytes())
            except ValueError:
                return
            with self._cond:
                if (st.sysid, st.plan_code) not in self._first:
                    self._first[(st.sysid, st.plan_code)] = t
                    self._cond.notify_all()

        self._sub = session.declare_subscriber(Keys(prefix).state_any, on_state)

    def wait_all(self, code: int, sysids: range, timeout_s: float) -> float | None:
        """When [perf_counter s] the last of ``sysids`` first carried ``code`` (None: not within the timeout)."""
        deadline = time.perf_counter() + timeout_s
        with self._cond:
            while True:
                seen = [self._first.get((i, code)) for i in sysids]
                if all(t is not None for t in seen):
                    return max(seen)  # type: ignore[type-var]
                left = deadline - time.perf_counter()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def close(self) -> None:
        self._sub.undeclare()


def flown(text: str, count: int, updates: int, period_s: float, out: Path) -> dict:
    from columba.gcs.client import GcsClient
    from columba.gcs.harness import LoopbackStack
    from columba.gcs.protocol import version_code

    out.mkdir(parents=True, exist_ok=True)
    path = out / "replan-bench.toml"
    path.write_text(text)
    rows = {"plan_s": [], "switch_s": [], "daemon_switch_s": [], "kinds": [], "missed": 0, "no_route": 0}
    with LoopbackStack(path, out / "stack", count) as s:  # started; stopped whatever happens
        client = s.client()
        reply = client.upload(path)
        assert reply.ok, reply.error
        s.wait_agents_up(client)
        watch = StateWatch(client.session)
        try:
            ack = client.command("start", reply.mission_id)
            assert ack.get("ok"), ack
            deadline = time.monotonic() + 60
            while client.status()["phase"] != "flying" or min(v.get("along_m") or 0 for v in client.status()["vehicles"]) < 1.0:
                if time.monotonic() > deadline:
                    raise RuntimeError("the swarm did not get going")
                time.sleep(0.2)
            goal_y = 0.0
            for k in range(updates):
                status = client.status()
                if status["phase"] != "flying":
                    break
                plan = client.plan()
                tube = plan.tube.to_tube()
                lead = max(v.get("along_m") or 0.0 for v in status["vehicles"])
                if lead > tube.length - 10.0:
                    break
                t0 = time.perf_counter()
                if k % 3 == 2:  # every third: the goal moves
                    goal_y = 2.0 if goal_y <= 0.0 else -2.0
                    r = client.replan(goal=(58.0, goal_y))
                    kind = "goal"
                else:  # an obstacle on the tube 5 m ahead, beside the centre line
                    p = tube.point_at(lead + 5.0)
                    n = tube.tangent_at(lead + 5.0)
                    side = 0.5 if k % 2 else -0.5
                    r = client.replan(obstacle=(float(p[0] - n[1] * side), float(p[1] + n[0] * side), 0.3))
                    kind = "obstacle"
                if not r.ok:
                    rows["no_route"] += r.field == "route"
                    if r.field == "route":
                        break
                    continue
                done = watch.wait_all(version_code(r.version), range(1, count + 1), timeout_s=5.0)
                rows["plan_s"].append(float(r.summary["plan_time_s"]))
                rows["kinds"].append(kind)
                if done is None:
                    rows["missed"] += 1
                else:
                    rows["switch_s"].append(done - t0)
                sw = client.status()["replan"]["switch"]
                if sw and sw.get("version") == r.version and sw.get("switched_after_s") is not None:
                    rows["daemon_switch_s"].append(float(sw["switched_after_s"]))
                time.sleep(max(0.0, period_s - (time.perf_counter() - t0)))
            final = client.wait(reply.mission_id, timeout_s=180)
        finally:
            watch.close()
            client.close()
    rows["phase"] = final["phase"]
    rows["result"] = final.get("result") or {}
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", "--vehicles", type=int, default=20)
    ap.add_argument("--obstacles", type=int, default=30)
    ap.add_argument("--updates", type=int, default=12, help="updates per flight")
    ap.add_argument("--period", type=float, default=2.0, help="seconds between updates")
    ap.add_argument("--flights", type=int, default=1)
    ap.add_argument("--offline", type=int, default=200, help="offline replan compiles (0: none)")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    text = mission_text(args.vehicles, args.obstacles, args.seed)
    out = args.out or Path(tempfile.mkdtemp(prefix="columba-replan-"))
    out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    table = []
    numbers: dict = {"vehicles": args.vehicles, "obstacles": args.obstacles, "load_avg": load}
    if args.offline:
        t = offline(text, args.offline)
        numbers["offline_plan_s"] = t
        table.append(("plan time, offline compile", len(t), percentile(t, 50), percentile(t, 99), max(t)))
    for f in range(args.flights):
        rows = flown(text, args.vehicles, args.updates, args.period, out / f"flight{f}")
        numbers[f"flight{f}"] = rows
        for name, key in (("plan time, daemon in flight", "plan_s"),
                          ("update -> every agent on it (states)", "switch_s"),
                          ("  the same, daemon's own figure", "daemon_switch_s")):
            v = rows[key]
            table.append((f"{name} [flight {f}]", len(v), percentile(v, 50), percentile(v, 99), max(v) if v else math.nan))
        res = rows["result"]
        numbers[f"flight{f}_summary"] = (
            f"flight {f}: {rows['phase']}, {len(rows['kinds'])} updates ({rows['kinds'].count('obstacle')} obstacles, "
            f"{rows['kinds'].count('goal')} goals), {rows['missed']} not switched within 5 s, "
            f"{rows['no_route']} without route; conflicts {res.get('conflicts')}, obstacle contacts "
            f"{res.get('obstacle_contacts')}, min disc-obstacle gap {res.get('min_disc_obstacle_gap_m')} m, "
            f"min separation {res.get('min_separation_m')} m, tube exits {res.get('tube_exits')}")
    print(f"replanning in flight: {args.vehicles} vehicles, {args.obstacles} obstacles; load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the start")
    print(f"{'what':<48} {'n':>4} {'p50 [ms]':>9} {'p99 [ms]':>9} {'max [ms]':>9}")
    print("-" * 83)
    for name, n, p50, p99, mx in table:
        print(f"{name:<48} {n:>4} {1000 * p50:>9.1f} {1000 * p99:>9.1f} {1000 * mx:>9.1f}")
    for f in range(args.flights):
        print(numbers[f"flight{f}_summary"])
    print("aims: plan < 50 ms; every agent switched < 250 ms p99")
    if args.json:
        args.json.write_text(json.dumps(numbers, indent=2, default=float))


if __name__ == "__main__":
    main()
