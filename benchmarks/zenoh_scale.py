"""Agent state traffic through one Zenoh router: all-to-all against partitioned keys.

N agent sessions, each one vehicle's synthetic traffic (no MAVSDK): its state at 20 Hz,
the vehicle flying along a straight tube at 3 m/s, the swarm at a fixed linear density
(``--density`` vehicles per metre of tube, lateral offsets within +/- 1.2 m), so that
the number of neighbours within range is the same at every N.  Every session is its own
Zenoh client (its own TCP link to the router, authenticated as its own ``agent-<vid>``
under Columba's access control), and it hears

* ``all``: every state (``{prefix}/state/*/*``, today's scheme), or
* ``cells``: the grid cells within ``subscription_radius_m`` of its vehicle, re-declared
  as it moves, and its leaders' keys (:class:`columba.gcs.agent.interest.Interest`, the
  agents' own code), a hierarchy ``Hierarchy.auto`` over the N vehicles.

The router is a separate process (a Python session in router mode with Columba's auth
and ACL, as the daemon hosts it).  Sessions are spread over ``--per-process`` sessions
per worker process (the machine cannot hold 250 Python processes of a few dozen MB each
next to everything else), each session still its own link and identity.  What a
session does with a state is kept small on purpose (count it; decode every 8th for its
age), so the measure is the delivery, not the agents' law.

Measured over ``--seconds`` after a warm-up: states received per agent per second (mean),
the router process's CPU (% of one core, from /proc), state age on arrival p50/p99 (the
sender's stamp to the receiver's clock, one machine).

    flock /tmp/columba-flight.lock python benchmarks/zenoh_scale.py -n 50 -n 100 -n 250
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RATE_HZ = 20.0
SPEED_M_S = 3.0
AGE_EVERY = 8  # decode every 8th state received for its age

ROUTER = r"""
import sys, time, json
from pathlib import Path
from columba.gcs.security import ensure_security_files, secured_router
from columba.gcs.zenoh_session import ZenohSettings, open_session
files = ensure_security_files(Path(sys.argv[2]), agents=int(sys.argv[3]))
router = open_session(secured_router(ZenohSettings(mode="router", listen=[sys.argv[1]]), files))
print("ready", flush=True)
sys.stdin.readline()
router.close()
"""


def worker(args: dict) -> None:
    """One worker process: its sessions, publishing and hearing, then a JSON line of results."""
    import numpy as np

    from columba.gcs.agent.interest import Interest, StatePublisher, subscription_radius_m
    from columba.gcs.agent.agent import AgentConfig
    from columba.gcs.protocol import FLAG_OFFBOARD, AgentState, Keys
    from columba.gcs.security import Credentials, agent_user
    from columba.gcs.zenoh_session import ZenohSettings, open_session
    from columba.planner.swarm.control import DEFAULTS
    from columba.planner.swarm.hierarchy import Hierarchy

    creds = Credentials.load(args["credentials"])
    keys = Keys()
    n = args["n"]
    cfg = AgentConfig()
    radius = subscription_radius_m(DEFAULTS, stale_after_s=cfg.stale_after_s, coast_s=cfg.coast_s)
    leaders = Hierarchy.auto(range(1, n + 1)).leaders

    class Sink:
        """What one session heard: a count, and the age of every AGE_EVERY-th state."""

        def __init__(self, track: tuple[int, ...] = ()) -> None:
            self.stamp = np.full(n + 1, -np.inf)  # read by Interest's duplicate check (its leaders')
            self.track = frozenset(track)
            self.count = 0
            self.ages: list[float] = []
            self.measuring = False

        def record_bytes(self, payload: bytes, sender: int) -> None:
            if sender in self.track:
                self.stamp[sender] = AgentState.decode(payload).stamp
            if not self.measuring:
                return
            self.count += 1
            if self.count % AGE_EVERY == 0:
                st = AgentState.decode(payload)
                self.ages.append(time.time() - st.stamp)

    vids = args["vids"]
    rng = random.Random(vids[0])
    lateral = {i: rng.uniform(-1.2, 1.2) for i in vids}
    sessions, sinks, pubs, interests, subs = {}, {}, {}, {}, []
    for i in vids:
        user = agent_user(i)
        s = open_session(ZenohSettings.client_of(args["endpoint"]).with_auth(user, creds.password(user)))
        sessions[i] = s
        if args["mode"] == "cells":
            sink = sinks[i] = Sink(leaders[i])
            it = interests[i] = Interest(s, keys, sink, [i])
            it.radius_m = radius
            it.follow(i, leaders[i])
            pubs[i] = StatePublisher(s, keys, i, on_move=it.moved)
        else:
            sink = sinks[i] = Sink()
            def on_state(smp, sink=sink) -> None:  # what AgentRunner's all-to-all callback does
                try:
                    sender = Keys.sysid_of(str(smp.key_expr))
                except ValueError:
                    sender = 0
                sink.record_bytes(smp.payload.to_bytes(), sender)

            subs.append(s.declare_subscriber(keys.state_any, on_state))
            pubs[i] = StatePublisher(s, keys, i)
    print("ready", flush=True)
    t_go, t_measure, t_end = (float(x) for x in sys.stdin.readline().split())
    period = 1.0 / RATE_HZ
    phase = {i: (i % 20) / 20.0 * period for i in vids}
    k = 0
    while time.time() < t_go:
        time.sleep(0.005)
    measuring = False
    cpu0 = 0.0
    while True:
        now = time.time()
        if now >= t_end:
            break
        if not measuring and now >= t_measure:
            for sink in sinks.values():
                sink.measuring = True
            measuring = True
            cpu0 = sum(os.times()[:2])
        for i in vids:
            x = (i - 1) / args["density"] + args["speed"] * (now - t_go)
            p = (x, lateral[i])
            pubs[i].put(AgentState(i, time.time(), p, (args["speed"], 0.0), p, x, FLAG_OFFBOARD).encode())
        k += 1
        time.sleep(max(0.0, t_go + k * period - time.time()))
    for sink in sinks.values():
        sink.measuring = False
    window = t_end - t_measure
    out = {"cpu_s": sum(os.times()[:2]) - cpu0, "counts": [sinks[i].count / window for i in vids],
           "ages": [a for i in vids for a in sinks[i].ages],
           "redeclared": [interests[i].redeclared for i in interests],
           "cells": [len(interests[i].cells) for i in interests]}
    print(json.dumps(out), flush=True)
    sys.stdin.readline()
    for pub in pubs.values():
        pub.undeclare()
    for it in interests.values():
        it.undeclare()
    for sub in subs:
        sub.undeclare()
    for s in sessions.values():
        s.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime (fields 14, 15 of stat)


def run(n: int, mode: str, *, seconds: float, warmup: float, density: float, per_process: int,
        tmp: Path, speed: float = SPEED_M_S) -> dict:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    sec = tmp / "security"
    router = subprocess.Popen([sys.executable, "-c", ROUTER, ep, str(sec), str(n)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    workers: list[subprocess.Popen] = []
    try:
        assert router.stdout.readline().strip() == "ready"
        ids = list(range(1, n + 1))
        groups = [ids[k:k + per_process] for k in range(0, n, per_process)]
        for g in groups:
            spec = {"vids": g, "n": n, "endpoint": ep, "credentials": str(sec / "credentials.json"),
                    "mode": mode, "density": density, "speed": speed}
            workers.append(subprocess.Popen([sys.executable, __file__, "--worker", json.dumps(spec)],
                                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
        for w in workers:
            line = w.stdout.readline().strip()
            if line != "ready":
                raise RuntimeError(f"a worker did not start: {line!r}")
        t_go = time.time() + 0.5
        t_measure = t_go + warmup
        t_end = t_measure + seconds
        for w in workers:
            w.stdin.write(f"{t_go} {t_measure} {t_end}\n")
            w.stdin.flush()
        time.sleep(max(0.0, t_measure - time.time()))
        c0, w0 = _cpu_ticks(router.pid), time.time()
        time.sleep(max(0.0, t_end - time.time()))
        c1, w1 = _cpu_ticks(router.pid), time.time()
        results = [json.loads(w.stdout.readline()) for w in workers]
        for w in workers:
            w.stdin.write("\n")
            w.stdin.flush()
        for w in workers:
            w.wait(timeout=30)
    finally:
        for w in workers:
            if w.poll() is None:
                w.kill()
                w.wait()
        if router.poll() is None:
            try:
                router.stdin.write("\n")
                router.stdin.flush()
                router.wait(timeout=10)
            except Exception:
                router.kill()
                router.wait()
    counts = [c for r in results for c in r["counts"]]
    ages = sorted(a for r in results for a in r["ages"])
    cells = [c for r in results for c in r["cells"]]
    workers_cpu = sum(r["cpu_s"] for r in results) / seconds
    redeclared = [c for r in results for c in r["redeclared"]]
    q = (lambda f: ages[min(len(ages) - 1, int(f * len(ages)))] * 1e3) if ages else (lambda f: math.nan)
    return {"n": n, "mode": mode, "per_agent_per_s": sum(counts) / len(counts),
            "min_per_agent_per_s": min(counts), "max_per_agent_per_s": max(counts),
            "offered_per_agent_per_s": n * RATE_HZ if mode == "all" else math.nan,
            "router_cpu_pct": 100.0 * (c1 - c0) / os.sysconf("SC_CLK_TCK") / (w1 - w0),
            "agents_cpu_pct": 100.0 * workers_cpu,
            "age_p50_ms": q(0.5), "age_p99_ms": q(0.99),
            "cells_mean": sum(cells) / len(cells) if cells else math.nan,
            "redeclared_mean": sum(redeclared) / len(redeclared) if redeclared else math.nan}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", action="append", type=int, help="agents (repeatable; default 50, 100, 250)")
    ap.add_argument("--mode", action="append", choices=["all", "cells"], help="default: both")
    ap.add_argument("--seconds", type=float, default=6.0, help="measured window [s]")
    ap.add_argument("--warmup", type=float, default=3.0, help="[s] before the window")
    ap.add_argument("--density", type=float, default=1.0, help="vehicles per metre of tube")
    ap.add_argument("--per-process", type=int, default=10, help="sessions per worker process")
    ap.add_argument("--speed", type=float, default=SPEED_M_S, help="the vehicles' speed along the tube [m/s]")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(json.loads(args.worker))
        return 0
    print(f"load average before: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores); density {args.density:g}/m, "
          f"{RATE_HZ:g} Hz, {args.per_process} sessions per process, {args.seconds:g} s measured")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.n or [50, 100, 250]:
            for mode in args.mode or ["all", "cells"]:
                r = run(n, mode, seconds=args.seconds, warmup=args.warmup, density=args.density,
                        per_process=args.per_process, tmp=Path(tmp) / f"{n}-{mode}", speed=args.speed)
                rows.append(r)
                print(json.dumps(r), file=sys.stderr, flush=True)
    print(f"{'N':>5} {'keys':>6} {'heard/agent/s':>13} {'(min..max)':>13} {'offered':>8} {'router CPU %':>12} "
          f"{'agents CPU %':>12} {'age p50 ms':>10} {'age p99 ms':>10} {'cells':>6} {'redeclared':>10}")
    for r in rows:
        print(f"{r['n']:>5} {r['mode']:>6} {r['per_agent_per_s']:>13.0f} "
              f"{r['min_per_agent_per_s']:>6.0f}..{r['max_per_agent_per_s']:<6.0f} {r['offered_per_agent_per_s']:>8.0f} "
              f"{r['router_cpu_pct']:>12.0f} {r['agents_cpu_pct']:>12.0f} {r['age_p50_ms']:>10.1f} {r['age_p99_ms']:>10.1f} "
              f"{r['cells_mean']:>6.1f} {r['redeclared_mean']:>10.1f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
