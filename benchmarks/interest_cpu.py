"""CPU of a process's state-key bookkeeping (gcs/agent/interest.py) as its vehicles fly.

    python benchmarks/interest_cpu.py

N vehicles hosted by one process in a 0.8 m grid fly along x at 3 m/s for 10 s at
20 Hz; every published position goes to ``Interest.moved`` (a vehicle re-anchors every
2 m, then its cells are re-computed).  The session is a stand-in that only counts
declarations: what is measured is Columba's own bookkeeping, not Zenoh.
"""

from __future__ import annotations

import time

import numpy as np

from columba.gcs.agent.agent import Heard
from columba.gcs.agent.interest import Interest
from columba.gcs.protocol import Keys


class _Subscriber:
    def undeclare(self) -> None:
        pass


class _Session:
    declared = 0

    def declare_subscriber(self, *_args, **_kwargs) -> _Subscriber:
        _Session.declared += 1
        return _Subscriber()


def run(n: int, seconds: float = 10.0, rate_hz: float = 20.0, speed: float = 3.0) -> dict:
    it = Interest(_Session(), Keys("columba"), Heard(), range(1, n + 1))
    it.radius_m = 7.75  # subscription_radius_m with the default parameters
    side = int(np.ceil(np.sqrt(n)))
    p = np.column_stack([np.repeat(np.arange(side) * 0.8, side)[:n], np.tile(np.arange(side) * 0.8, side)[:n]])
    for i in range(n):
        it.moved(i + 1, tuple(p[i]))
    t0 = time.process_time()
    for _ in range(int(seconds * rate_hz)):
        p[:, 0] += speed / rate_hz
        for i in range(n):
            it.moved(i + 1, tuple(p[i]))
    cpu = time.process_time() - t0
    return {"n": n, "cpu_ms": 1e3 * cpu, "core_pct": 100.0 * cpu / seconds, "cells": len(it.cells)}


def main() -> None:
    print("| vehicles in the process | CPU over 10 s of flight [ms] | share of a core | cells listened to |")
    print("|---|---|---|---|")
    for n in (25, 125, 250):
        r = run(n)
        print(f"| {r['n']} | {r['cpu_ms']:.0f} | {r['core_pct']:.1f} % | {r['cells']} |")


if __name__ == "__main__":
    main()
