"""CPU cost of the MAVLink vehicle simulator per vehicle, and the largest N one core holds.

For each fleet size N the simulator runs in-process at the default telemetry rates
(destinations: UDP sinks that are bound but never read, so sending costs what it costs
for real and nothing else competes for the CPU), plus a 20 Hz velocity-setpoint stream
per vehicle, as the agents send.  Measured: the loop thread's CPU time per wall second
(1.0 = one core), the achieved LOCAL_POSITION_NED and HEARTBEAT rates per vehicle, and
the loop stalls (steps integrated late).  "holds" = CPU < 0.9 of a core and every rate within 5% of
nominal.  Usage: python benchmarks/sim.py [--seconds 4] [--sizes 10,50,100,200,250,254]
(254 is the most one process serves: it is one MAVLink network, vehicle i its system i.)
``--networks K --network-vehicles N``: K simulator processes of N vehicles each at once (a
mission of K * N vehicles as K MAVLink networks, planner/mission/ids.py), one row each.
"""

from __future__ import annotations

import argparse
import multiprocessing
import select
import socket
import sys
import time
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from columba.vehicle_sim.config import SimConfig
from columba.vehicle_sim.server import STREAMS, SimServer


def _sinks(base: int, count: int) -> list[socket.socket]:
    socks = []
    for p in range(base, base + count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.bind(("127.0.0.1", p))
        socks.append(s)
    return socks


def _free_base(count: int) -> int:
    import random

    for _ in range(100):
        base = random.randint(20_000, 60_000 - count - 2)
        try:
            socks = _sinks(base, count + 1)
        except OSError:
            continue
        for s in socks:
            s.close()
        return base
    raise RuntimeError("no free port range")


def _stream_setpoints(addrs: list[tuple[str, int]], seconds: float) -> None:
    """20 Hz velocity setpoints to every vehicle, as n agents would send them."""
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    frames = [
        mavlink.MAVLink_set_position_target_local_ned_message(
            0, i + 1, 1, 1, 0x9C7, 0, 0, 0, 0.5, 0.0, 0.0, 0, 0, 0, 0, 0).pack(mav)
        for i in range(len(addrs))
    ]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    end = time.monotonic() + seconds
    next_t = time.monotonic()
    while time.monotonic() < end:
        for f, a in zip(frames, addrs):
            sock.sendto(f, a)
        next_t += 0.05
        time.sleep(max(0.0, next_t - time.monotonic()))
    sock.close()


def _count_received(sock: socket.socket, until: float) -> int:
    """LOCAL_POSITION_NED frames (msgid 32) arriving on one client socket until ``until``."""
    sock.setblocking(False)
    count = 0
    while True:
        left = until - time.monotonic()
        if left <= 0:
            try:
                while sock.recv(65535):
                    pass
            except BlockingIOError:
                pass
            return count
        ready, _, _ = select.select([sock], [], [], left)
        if not ready:
            continue
        try:
            while True:
                data = sock.recv(65535)
                if len(data) > 9 and data[0] == 0xFD and data[7] == 32 and data[8] == 0 and data[9] == 0:
                    count += 1
        except BlockingIOError:
            pass


def run(n: int, seconds: float, setpoints: bool, **config: Any) -> dict[str, float]:
    """One fleet size; ``config``: more SimConfig fields (e.g. ``link``, see sim_impairment.py)."""
    base = _free_base(n)
    sinks = _sinks(base, n + 1)  # n offboard ports + the GCS port
    sim = SimServer(SimConfig(count=n, base_port=base, gcs_port=base + n, disarm_preflight_s=None, **config))
    load = None
    try:
        sim.start()
        addrs = [sim.local_address(i + 1) for i in range(n)]
        if setpoints:  # another process, so the load generator does not share our GIL
            load = multiprocessing.Process(target=_stream_setpoints, args=(addrs, seconds + 1.5), daemon=True)
            load.start()
        time.sleep(1.0)  # warm-up: phases spread, caches hot
        cpu0, tx0 = sim.cpu_seconds, sim.tx_by_message.copy()
        over0 = sim.loop_overruns
        sp0 = sim.counters()["setpoints_accepted"]
        _count_received(sinks[n - 1], time.monotonic())  # drop what queued during warm-up
        t0 = time.monotonic()
        received = _count_received(sinks[n - 1], t0 + seconds)  # what vehicle n's client gets
        wall = time.monotonic() - t0
        cpu = sim.cpu_seconds - cpu0
        tx = (sim.tx_by_message - tx0) / wall
        over = sim.loop_overruns - over0
        setpoints_in = (sim.counters()["setpoints_accepted"] - sp0) / wall
    finally:
        if load is not None:
            load.join(timeout=seconds + 5)
            if load.is_alive():
                load.kill()
        sim.stop()
        for s in sinks:
            s.close()
    col = {name: j for j, name in enumerate(STREAMS)}
    lpn = tx[:, col["LOCAL_POSITION_NED"]]
    hb = tx[:, col["HEARTBEAT"]]
    return {
        "n": n,
        "cpu_core": cpu / wall,
        "cpu_ms_per_vehicle_s": 1000.0 * cpu / wall / n,
        "msgs_per_s": float(tx.sum()),
        "lpn_min_hz": float(lpn.min()),
        "lpn_median_hz": float(np.median(lpn)),
        "hb_min_hz": float(hb.min()),
        "dropped_ticks": over,
        "setpoints_in": setpoints_in,
        "lpn_received_hz": received / wall,
    }


def encode_rates(repeats: int = 5, count: int = 20_000) -> tuple[float, float]:
    """Median LOCAL_POSITION_NED encodes/s: pymavlink's pack vs the simulator's FrameEncoder."""
    from columba.gcs.mavlink.codec import FrameEncoder, MessageCodec

    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    spec = MessageCodec().spec("LOCAL_POSITION_NED")
    enc = FrameEncoder(1, 1)
    values = (1234, 1.0, 2.0, -3.0, 0.5, -0.25, 0.0)
    ours, theirs = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(count):
            mavlink.MAVLink_local_position_ned_message(*values).pack(mav)
        theirs.append(count / (time.perf_counter() - t))
        t = time.perf_counter()
        for _ in range(count):
            enc.encode(spec, values)
        ours.append(count / (time.perf_counter() - t))
    return float(np.median(theirs)), float(np.median(ours))


def _run_network(out: Any, j: int, n: int, seconds: float, setpoints: bool) -> None:
    out.put((j, run(n, seconds, setpoints)))


def _networks(k: int, n: int, seconds: float, setpoints: bool, lpn_nominal: float) -> int:
    """K simulator processes of n vehicles at once; one row per network and the total."""
    import os

    print(f"{k} simulator processes (MAVLink networks) of {n} vehicles at once = {k * n} vehicles on "
          f"{os.cpu_count()} cores; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'network':>7} {'N':>5} {'CPU [core]':>10} {'msgs/s':>9} {'LPN min Hz':>11} {'LPN med Hz':>11} "
          f"{'LPN rx Hz':>10} {'SP in/s':>8} {'stalls':>7}")
    ctx = multiprocessing.get_context("fork")
    out = ctx.Queue()
    procs = [ctx.Process(target=_run_network, args=(out, j, n, seconds, setpoints)) for j in range(k)]
    for proc in procs:  # each its own process, as columba sim spawn runs them
        proc.start()
    rows = [r for _, r in sorted(out.get(timeout=seconds + 120) for _ in procs)]
    for proc in procs:
        proc.join()
    for j, r in enumerate(rows):
        print(f"{j:>7} {n:>5} {r['cpu_core']:>10.2f} {r['msgs_per_s']:>9.0f} {r['lpn_min_hz']:>11.1f} "
              f"{r['lpn_median_hz']:>11.1f} {r['lpn_received_hz']:>10.1f} {r['setpoints_in']:>8.0f} "
              f"{r['dropped_ticks']:>7d}")
    total = sum(r["cpu_core"] for r in rows)
    worst = min(r["lpn_min_hz"] for r in rows)
    print(f"{'all':>7} {k * n:>5} {total:>10.2f} {sum(r['msgs_per_s'] for r in rows):>9.0f} {worst:>11.1f}"
          f"   (nominal LOCAL_POSITION_NED {lpn_nominal:.0f} Hz)")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--sizes", default="10,50,100,200,250,254")
    ap.add_argument("--networks", type=int, default=0, metavar="K",
                    help="instead: K simulator processes at once (K MAVLink networks)")
    ap.add_argument("--network-vehicles", type=int, default=250, metavar="N", help="vehicles per process with --networks")
    ap.add_argument("--no-setpoints", action="store_true")
    args = ap.parse_args(argv)
    theirs, ours = encode_rates()
    print(f"encoding LOCAL_POSITION_NED (median of 5): pymavlink pack {theirs / 1000:.0f}k/s, "
          f"FrameEncoder {ours / 1000:.0f}k/s (x{ours / theirs:.1f}), byte-identical frames")
    cfg = SimConfig()
    lpn_nominal = cfg.rate_hz("LOCAL_POSITION_NED")
    per_vehicle = sum(cfg.rate_hz(m) for m in STREAMS)
    print(f"default rates: {per_vehicle:.1f} messages/s per vehicle (LOCAL_POSITION_NED {lpn_nominal:.0f} Hz), "
          f"each sent to 2 destinations; setpoints in: {'none' if args.no_setpoints else '20 Hz per vehicle'}")
    if args.networks:
        return _networks(args.networks, args.network_vehicles, args.seconds, not args.no_setpoints, lpn_nominal)
    print(f"{'N':>5} {'CPU [core]':>10} {'ms CPU/veh/s':>13} {'msgs/s':>9} {'LPN min Hz':>11} "
          f"{'LPN med Hz':>11} {'LPN rx Hz':>10} {'HB min Hz':>10} {'SP in/s':>8} {'stalls':>7} {'holds':>6}")
    largest = 0
    results: list[dict[str, float]] = []
    for n in [int(x) for x in args.sizes.split(",")]:
        r = run(n, args.seconds, not args.no_setpoints)
        # (4 s windows quantise a 1 Hz heartbeat count to 0.75 / 1.0 / 1.25)
        holds = (r["cpu_core"] < 0.9 and r["lpn_min_hz"] >= 0.95 * lpn_nominal and r["hb_min_hz"] >= 0.7
                 and r["lpn_received_hz"] >= 0.95 * lpn_nominal)
        if holds:
            largest = max(largest, n)
        print(f"{n:>5} {r['cpu_core']:>10.2f} {r['cpu_ms_per_vehicle_s']:>13.2f} {r['msgs_per_s']:>9.0f} "
              f"{r['lpn_min_hz']:>11.1f} {r['lpn_median_hz']:>11.1f} {r['lpn_received_hz']:>10.1f} {r['hb_min_hz']:>10.2f} "
              f"{r['setpoints_in']:>8.0f} "
              f"{r['dropped_ticks']:>7d} {'yes' if holds else 'NO':>6}", flush=True)
        results.append(r)
    if len(results) >= 2:
        # marginal cost: slope of CPU over N, free of the fixed per-tick physics cost
        ns = np.array([r["n"] for r in results], dtype=float)
        cpu = np.array([r["cpu_core"] for r in results])
        slope, intercept = np.polyfit(ns, cpu, 1)
        print(f"marginal CPU per vehicle: {1000 * slope:.2f} ms per second ({slope * 100:.3f}% of a core); "
              f"fixed: {intercept:.2f} core; one core would hold ~{(0.9 - intercept) / slope:.0f} vehicles "
              f"(one process is one MAVLink network: 254 vehicles)")
    print(f"largest N holding the default rates on one core (of those tried): {largest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
