"""How much CPU the GCS safety monitor needs per vehicle (printed, never asserted).

Measures, on this machine, side by side:

1. MAVLink intake: frames per CPU-second for the listener's path (split every datagram,
   CRC-check and record every frame, decode only HEARTBEAT and LOCAL_POSITION_NED with
   pymavlink, update the monitor) against decoding every frame with pymavlink's
   ``parse_buffer``; the frame mix is the simulator's default GCS stream
   (vehicle_sim.config.DEFAULT_RATES_HZ, about 48 frames/s per vehicle).
2. ``SafetyMonitor.evaluate`` (projection on the tube, KD-tree separation and conflicts)
   for N vehicles: median and p99 milliseconds per call.
3. The implied share of one core at the default monitor rate (20 Hz) for N vehicles.

    .venv/bin/python benchmarks/gcs_monitor.py
"""

from __future__ import annotations

import statistics
import tempfile
import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from gcs.monitor import MavlinkListener, SafetyMonitor
from gcs.tlog import TlogRecorder
from planner.mission import GivenTube
from planner.tube import Tube

# frames per second per vehicle on the GCS link (vehicle_sim defaults)
MIX_HZ = {"HEARTBEAT": 1, "SYS_STATUS": 1, "EXTENDED_SYS_STATE": 2, "LOCAL_POSITION_NED": 30,
          "GLOBAL_POSITION_INT": 5, "ATTITUDE": 5, "POSITION_TARGET_LOCAL_NED": 2, "GPS_RAW_INT": 1, "VFR_HUD": 1}
FRAMES_PER_VEHICLE_S = sum(MIX_HZ.values())


def frames_for(sysid: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    enc = {
        "HEARTBEAT": lambda: mav.heartbeat_encode(2, 12, 129, 6 << 16, 4),
        "SYS_STATUS": lambda: mav.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0),
        "EXTENDED_SYS_STATE": lambda: mav.extended_sys_state_encode(0, 2),
        "LOCAL_POSITION_NED": lambda: mav.local_position_ned_encode(1, 1.0, 2.0, -5.0, 0.1, 1.0, 0.0),
        "GLOBAL_POSITION_INT": lambda: mav.global_position_int_encode(1, 473977420, 85455940, 493000, 5000, 0, 0, 0, 0),
        "ATTITUDE": lambda: mav.attitude_encode(1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0),
        "POSITION_TARGET_LOCAL_NED": lambda: mav.position_target_local_ned_encode(1, 1, 0x9C7, 0, 0, 0, 0.1, 1.0, 0,
                                                                                  0, 0, 0, 0, 0),
        "GPS_RAW_INT": lambda: mav.gps_raw_int_encode(1, 3, 473977420, 85455940, 493000, 100, 100, 0, 0, 10),
        "VFR_HUD": lambda: mav.vfr_hud_encode(1.0, 1.0, 0, 50, 5.0, 0.0),
    }
    out = []
    for name, hz in MIX_HZ.items():
        out += [enc[name]().pack(mav) for _ in range(hz)]
    return out


def intake(n_vehicles: int = 50, repeats: int = 5) -> tuple[float, float, float]:
    tube = Tube.from_given(GivenTube(centerline=[(0, 0), (10, 0)], radius=[1.5, 1.5]))
    datagrams = [f for i in range(1, n_vehicles + 1) for f in frames_for(i)]
    monitor = SafetyMonitor(tube, r_p=0.25, sysids=range(1, n_vehicles + 1))

    def on_message(sysid: int, stamp: float, msg) -> None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            monitor.observe(sysid, stamp, msg.x, msg.y, msg.z, msg.vx, msg.vy)

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for record in (False, True):
            recorder = TlogRecorder(tmp) if record else None
            listener = MavlinkListener("127.0.0.1", 0, on_message=on_message, recorder=recorder)
            t = time.process_time()
            for _ in range(repeats):
                for d in datagrams:
                    listener.handle_datagram(d, 1.0)
            results.append(repeats * len(datagrams) / (time.process_time() - t))
            if recorder is not None:
                recorder.close()
    parser = mavlink2.MAVLink(None)
    t = time.process_time()
    for _ in range(repeats):
        for d in datagrams:
            parser.parse_buffer(d)
    full = repeats * len(datagrams) / (time.process_time() - t)
    return results[0], results[1], full


def evaluate_ms(n: int, calls: int = 200) -> tuple[float, float]:
    tube = Tube.from_given(GivenTube(centerline=[(0, 0), (40, 0)], radius=[6.0, 6.0]))
    rng = np.random.default_rng(0)
    monitor = SafetyMonitor(tube, r_p=0.25, sysids=range(1, n + 1))
    monitor.activate()
    times = []
    for k in range(calls):
        pts = rng.uniform([0, -5], [40, 5], size=(n, 2))
        for i, (x, y) in enumerate(pts, start=1):
            monitor.observe(i, 0.0, y, x, -5.0)
        t = time.perf_counter()
        monitor.evaluate(float(k))
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return statistics.median(times), times[int(0.99 * (len(times) - 1))]


def main() -> None:
    lean, lean_tlog, full = intake()
    print("MAVLink intake (frames per CPU-second, one core; simulator's GCS frame mix)")
    print("| path | frames/s | ratio |\n|---|---|---|")
    print(f"| listener: split + CRC + decode 2 types + monitor | {lean:,.0f} | {lean / full:.2f} |")
    print(f"| listener, also recording .tlog | {lean_tlog:,.0f} | {lean_tlog / full:.2f} |")
    print(f"| pymavlink parse_buffer of every frame (decode only) | {full:,.0f} | 1.00 |")
    print()
    print(f"Monitor cost per vehicle count ({FRAMES_PER_VEHICLE_S} frames/s per vehicle, evaluate at 20 Hz)")
    print("| N | evaluate p50 [ms] | evaluate p99 [ms] | intake+tlog [% core] | evaluate [% core] |")
    print("|---|---|---|---|---|")
    for n in (10, 50, 100, 250):
        p50, p99 = evaluate_ms(n)
        intake_pct = 100.0 * n * FRAMES_PER_VEHICLE_S / lean_tlog
        print(f"| {n} | {p50:.3f} | {p99:.3f} | {intake_pct:.1f} | {100.0 * p50 * 20 / 1000:.1f} |")


if __name__ == "__main__":
    main()
