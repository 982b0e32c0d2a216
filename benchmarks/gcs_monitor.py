"""How much CPU the GCS safety monitor needs per vehicle (printed, never asserted).

Measures, on this machine, side by side:

1. MAVLink intake: frames per CPU-second for the listener's path (split every datagram,
   CRC-check and record every frame, decode only HEARTBEAT and LOCAL_POSITION_NED with
   pymavlink, update the monitor) against decoding every frame with pymavlink's
   ``parse_buffer``; the frame mix is the simulator's default GCS stream
   (columba.vehicle_sim.config.DEFAULT_RATES_HZ, about 48 frames/s per vehicle).
2. ``SafetyMonitor.evaluate`` (projection on the tube, KD-tree separation and conflicts)
   for N vehicles: median and p99 milliseconds per call.
3. The implied share of one core at the default monitor rate (20 Hz) for N vehicles.
4. The whole daemon in-process under load from another process: N vehicles' GCS
   MAVLink stream (the same frame mix, real UDP) and N agents' AgentState at 20 Hz over
   Zenoh, for 10 s: the daemon process's CPU, the share of frames recorded, and the
   status query's round trip (p50/p99) while loaded.

    python benchmarks/gcs_monitor.py [--vehicles N ...] [--seconds S] [--no-daemon | --daemon-only]

(``--help`` lists the options; ``--vehicles 50 250 --seconds 6`` is a short run.)
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.monitor import MavlinkListener, SafetyMonitor
from columba.gcs.daemon.tlog import TlogRecorder
from columba.planner.mission.schema import GivenTube
from columba.planner.tube import Tube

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
        # a 1 m grid: (plane x = east, y = north) inside the benchmark's tube, no two alike
        "LOCAL_POSITION_NED": lambda: mav.local_position_ned_encode(1, (sysid % 20) - 10.0, 1.0 + sysid // 20,
                                                                    -5.0, 0.1, 1.0, 0.0),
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
                for k, d in enumerate(datagrams):
                    listener.handle_datagram(d, 1.0)
                    if k % max(1, len(datagrams) // 20) == 0:  # the daemon drains at 20 Hz
                        listener.drain()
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


_LOAD = r"""
import sys, time, json
sys.path.insert(0, sys.argv[4])
from gcs_monitor import frames_for
from columba.gcs.protocol import AgentState, Keys
from columba.gcs.zenoh_session import ZenohSettings, open_session
import socket
n, port, endpoint, duration = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], float(sys.argv[5])
parts = sys.argv[6]  # m: MAVLink frames, s: agent states, q: status queries
from columba.gcs.security import Credentials
creds = Credentials.load(sys.argv[7])  # the synthetic load speaks for every agent: the gcs identity may
settings = ZenohSettings.client_of(endpoint).with_auth("gcs", creds.password("gcs"))
session = open_session(settings) if ("s" in parts or "q" in parts) else None
pubs = [session.declare_publisher(Keys().state(i, "0_0")) for i in range(1, n + 1)] if session else []
cycles = [frames_for(i) for i in range(1, n + 1)]  # 48 frames = one second of stream
socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
ticks = int(duration * 20)
sent = 0
rtts = []
t0 = time.monotonic()
for k in range(ticks):
    lo, hi = (k % 20) * 48 // 20, (k % 20 + 1) * 48 // 20
    for i in range(n):
        if "m" in parts:
            for f in cycles[i][lo:hi]:
                socks[i].sendto(f, ("127.0.0.1", port))
                sent += 1
        if "s" in parts:
            pubs[i].put(AgentState(i + 1, time.time(), (1.0, 0.0), (1.0, 0.0), (1.0, 0.0)).encode())
    if k % 10 == 0 and "q" in parts:
        q = time.perf_counter()
        for r in session.get(Keys().status, timeout=5.0):
            pass
        rtts.append(time.perf_counter() - q)
    delay = t0 + (k + 1) / 20 - time.monotonic()
    if delay > 0:
        time.sleep(delay)
print(json.dumps({"sent": sent, "wall_s": time.monotonic() - t0, "rtts": rtts}))
if session:
    session.close()
"""


def daemon_under_load(n: int, duration_s: float = 10.0, parts: str = "msq") -> dict[str, float]:
    from columba.gcs.daemon.config import load_config
    from columba.gcs.daemon.service import GcsDaemon

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    with tempfile.TemporaryDirectory() as tmp:
        mission = Path(tmp) / "m.toml"
        mission.write_text(f"""
id = "bench"
[environment]
bounds = [-5.0, 45.0, -20.0, 20.0]
[route]
start = [0.0, 0.0]
goal = [40.0, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [40.0, 0.0]], radius = [12.0, 12.0] }}
[swarm]
count = {n}
formation = {{ spacing_m = 0.8 }}
""")
        daemon = GcsDaemon(load_config(overrides={"data_dir": tmp, "zenoh": {"listen": [endpoint]},
                                                  "mavlink": {"port": 0}, "mission_timeout_s": 3600.0}))
        daemon.start()
        try:
            reply = daemon.upload(mission.read_text())
            assert reply.ok, reply.error
            daemon.command("start")
            cpu0, wall0 = time.process_time(), time.monotonic()
            out = subprocess.run(
                [sys.executable, "-c", _LOAD, str(n), str(daemon.mavlink_port), endpoint,
                 str(Path(__file__).resolve().parent), str(duration_s), parts,
                 str(daemon.security.credentials_path)],
                capture_output=True, text=True, check=True,
            ).stdout
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            frames = daemon._listener.frames  # noqa: SLF001 - benchmark reads the counter
        finally:
            daemon.stop()
    load = json.loads(out)
    rtts = sorted(load["rtts"]) or [float("nan")]
    return {
        "cpu_pct": 100.0 * cpu / wall,
        "received_pct": 100.0 * frames / load["sent"] if load["sent"] else float("nan"),
        "offered_frames_s": load["sent"] / load["wall_s"],
        "status_p50_ms": 1e3 * statistics.median(rtts),
        "status_p99_ms": 1e3 * rtts[int(0.99 * (len(rtts) - 1))],
    }


def print_daemon_table(sizes: list[int], seconds: float, parts_table: bool = False) -> None:
    if parts_table:
        n = max(sizes)
        print(f"Daemon CPU by load component, N = {n} (m: MAVLink stream, s: agent states, q: status at 2 Hz)")
        print("| load | daemon CPU [% of one core] | frames recorded [%] | status p50 [ms] |")
        print("|---|---|---|---|")
        for parts in ("m", "s", "q", "msq"):
            r = daemon_under_load(n, 0.6 * seconds, parts)
            print(f"| {parts} | {r['cpu_pct']:.1f} | {r['received_pct']:.1f} | {r['status_p50_ms']:.1f} |")
        print()
    print(f"Daemon process under load (N vehicles' MAVLink + N agents' states at 20 Hz, {seconds:g} s,"
          " load from another process)")
    print("| N | offered frames/s | frames recorded [%] | daemon CPU [% of one core] "
          "| status p50 [ms] | status p99 [ms] |")
    print("|---|---|---|---|---|---|")
    for n in sizes:
        r = daemon_under_load(n, seconds)
        print(f"| {n} | {r['offered_frames_s']:,.0f} | {r['received_pct']:.1f} | {r['cpu_pct']:.1f} "
              f"| {r['status_p50_ms']:.1f} | {r['status_p99_ms']:.1f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, nargs="+", default=[10, 50, 100, 250], metavar="N",
                        help="vehicle counts of the tables (default: 10 50 100 250)")
    parser.add_argument("--seconds", type=float, default=10.0, metavar="S",
                        help="load duration of each daemon run (default: 10)")
    parser.add_argument("--intake-vehicles", type=int, default=50, metavar="N",
                        help="vehicles in the intake measurement (default: 50)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--no-daemon", action="store_true", help="only the in-process measurements (1-3)")
    which.add_argument("--daemon-only", action="store_true", help="only the daemon under load (4)")
    parser.add_argument("--parts", action="store_true",
                        help="with --daemon-only: also the table by load component")
    args = parser.parse_args(argv)
    if args.daemon_only:
        print_daemon_table(args.vehicles, args.seconds, parts_table=args.parts)
        return
    lean, lean_tlog, full = intake(args.intake_vehicles)
    print("MAVLink intake (frames per CPU-second, one core; simulator's GCS frame mix)")
    print("| path | frames/s | ratio |\n|---|---|---|")
    print(f"| listener: split + CRC, decode newest 2 types at 20 Hz + monitor | {lean:,.0f} | {lean / full:.2f} |")
    print(f"| listener, also recording .tlog | {lean_tlog:,.0f} | {lean_tlog / full:.2f} |")
    print(f"| pymavlink parse_buffer of every frame (decode only) | {full:,.0f} | 1.00 |")
    print()
    print(f"Monitor cost per vehicle count ({FRAMES_PER_VEHICLE_S} frames/s per vehicle, evaluate at 20 Hz)")
    print("| N | evaluate p50 [ms] | evaluate p99 [ms] | intake+tlog [% core] | evaluate [% core] |")
    print("|---|---|---|---|---|")
    for n in args.vehicles:
        p50, p99 = evaluate_ms(n)
        intake_pct = 100.0 * n * FRAMES_PER_VEHICLE_S / lean_tlog
        print(f"| {n} | {p50:.3f} | {p99:.3f} | {intake_pct:.1f} | {100.0 * p50 * 20 / 1000:.1f} |")
    if args.no_daemon:
        return
    print()
    print_daemon_table(args.vehicles, args.seconds, parts_table=True)


if __name__ == "__main__":
    main()
