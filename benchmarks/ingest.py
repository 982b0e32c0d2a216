"""The daemon's ingest for 1,000 vehicles on one core (printed, never asserted).

More than 254 vehicles are several MAVLink networks (planner/mission/ids.py), each its
own simulator process sending to its own GCS port.  Here each network is a synthetic
sender process standing in for one: its vehicles (one UDP socket each, as the simulator
has them) send the simulator's GCS stream at PX4's rates (the mix of
``benchmarks/gcs_monitor.py``, 48 frames/s per vehicle: LOCAL_POSITION_NED 30 Hz,
ATTITUDE and GLOBAL_POSITION_INT 5 Hz, ...; GPS_GLOBAL_ORIGIN every 5 s) with running
sequence numbers, from a grid of positions inside the mission's tube.  The daemon runs
in this process pinned to core 0 (every thread of it: the MAVLink listeners, the
monitor at 20 Hz judging the started mission, the .tlogs, the status queryable and the
web view's feed at 10 Hz); the senders and a probe run on core 1.  The probe asks for
the status at 4 Hz (round trip) and watches the web stream (frames per second, age of
each frame: its daemon stamp to its arrival).

Columns: ``offered`` datagrams/s the senders sent, ``handled`` datagrams/s the
listeners took (split, CRC, admitted, recorded), ``dropped`` = offered - handled (the
kernel's UDP receive-buffer drops in brackets), the daemon process's CPU [% of one
core], the status round trip (p50 / p99) and the telemetry age the status reports
(p50 over vehicles and queries), the web frames received per second and their age.

    nice -n 10 flock /tmp/columba-flight.lock python benchmarks/ingest.py [--vehicles 250 1000] [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# one sender process = one MAVLink network of vehicles
_SENDER = r"""
import json, socket, sys, time
sys.path.insert(0, sys.argv[1])
from gcs_monitor import MIX_HZ
from pymavlink.dialects.v20 import common as mavlink2
from columba.planner.mission.frames import DEFAULT_ANCHOR
first_vid, count, port, duration, cols = (int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]),
                                          int(sys.argv[6]))
lat, lon, alt = DEFAULT_ANCHOR.to_mavlink()
# the mix's messages spread evenly over a second, then 256 frames (one sequence-number cycle)
slots = sorted(((j + 0.5) / hz, name) for name, hz in MIX_HZ.items() for j in range(hz))
order = ["GPS_GLOBAL_ORIGIN"] + [slots[k % len(slots)][1] for k in range(1, 256)]

def cycle(sysid, vid):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    x, y = 2.0 + ((vid - 1) // cols) * 1.0, ((vid - 1) % cols - cols // 2) * 1.0  # plane: x east, y north
    enc = {
        "GPS_GLOBAL_ORIGIN": lambda: mav.gps_global_origin_encode(lat, lon, alt),
        "HEARTBEAT": lambda: mav.heartbeat_encode(2, 12, 129, 6 << 16, 4),
        "SYS_STATUS": lambda: mav.sys_status_encode(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0),
        "EXTENDED_SYS_STATE": lambda: mav.extended_sys_state_encode(0, 2),
        "LOCAL_POSITION_NED": lambda: mav.local_position_ned_encode(1, y, x, -5.0, 0.0, 0.0, 0.0),
        "GLOBAL_POSITION_INT": lambda: mav.global_position_int_encode(1, lat, lon, alt + 5000, 5000, 0, 0, 0, 0),
        "ATTITUDE": lambda: mav.attitude_encode(1, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0),
        "POSITION_TARGET_LOCAL_NED": lambda: mav.position_target_local_ned_encode(1, 1, 0x9C7, 0, 0, 0, 0.0, 0.0,
                                                                                  0, 0, 0, 0, 0, 0),
        "GPS_RAW_INT": lambda: mav.gps_raw_int_encode(1, 3, lat, lon, alt, 100, 100, 0, 0, 10),
        "VFR_HUD": lambda: mav.vfr_hud_encode(0.0, 0.0, 0, 50, 5.0, 0.0),
    }
    return [enc[name]().pack(mav) for name in order]

frames = [cycle(s, first_vid + s - 1) for s in range(1, count + 1)]
socks = []
for _ in range(count):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    socks.append(s.sendto)
dest = ("127.0.0.1", port)
rate = count * sum(MIX_HZ.values())
t0 = time.monotonic()
pos = 0
while True:
    now = time.monotonic() - t0
    if now >= duration:
        break
    due = int(now * rate)
    while pos < due:
        v = pos % count
        try:
            socks[v](frames[v][(pos // count) & 255], dest)
        except OSError:
            pass
        pos += 1
    time.sleep(0.004)
print(json.dumps({"sent": pos, "wall_s": time.monotonic() - t0}))
"""

# the probe: status round trips and the web stream
_PROBE = r"""
import asyncio, json, sys, threading, time
import aiohttp
from columba.gcs.client import GcsClient
endpoint, creds, ws_url, duration = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
rtts, ages, frames, frame_ages = [], [], [0], []

def status_loop():
    client = GcsClient.connect(endpoint, credentials=creds)
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < duration:
        q = time.perf_counter()
        st = client.status()
        rtts.append(time.perf_counter() - q)
        ages.extend(v["telemetry_age_s"] for v in st["vehicles"] if v.get("telemetry_age_s") is not None)
        k += 1
        delay = t0 + k / 4 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    client.close()

async def watch():
    async with aiohttp.ClientSession() as session:
        async with session.ws_connect(ws_url, max_msg_size=0) as ws:
            t0 = time.monotonic()
            while time.monotonic() - t0 < duration:
                try:
                    msg = await asyncio.wait_for(ws.receive(), timeout=1.0)
                except asyncio.TimeoutError:
                    continue
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                data = json.loads(msg.data)
                if data.get("type") == "frame":
                    frames[0] += 1
                    frame_ages.append(time.time() - data["t"])

thread = threading.Thread(target=status_loop)
thread.start()
asyncio.run(watch())
thread.join()
print(json.dumps({"rtts": rtts, "ages": ages, "frames": frames[0], "frame_ages": frame_ages, "wall_s": duration}))
"""


def _mission(n: int, cols: int) -> str:
    rows = -(-n // cols)
    length = rows + 20.0
    return f"""
id = "ingest-bench"
[environment]
bounds = [-40.0, {length + 10.0}, -{cols}.0, {cols}.0]
[route]
start = [0.0, 0.0]
goal = [{length}, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [{length}, 0.0]], radius = [{cols / 2 + 2.0}, {cols / 2 + 2.0}] }}
[swarm]
count = {n}
altitude_m = 5.0
formation = {{ spacing_m = 0.8 }}
"""


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[int(q * (len(v) - 1))] if v else float("nan")


def _udp_rcvbuf_errors() -> int:
    lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")]
    return int(dict(zip(lines[0][1:], lines[1][1:]))["RcvbufErrors"])


def _on_core(core: int) -> list[str]:
    return ["taskset", "-c", str(core)] if os.path.exists("/usr/bin/taskset") else []


def run(n: int, size: int, seconds: float, warmup_s: float = 7.0) -> dict[str, float]:
    from columba.gcs.daemon.config import load_config
    from columba.gcs.daemon.service import GcsDaemon
    from columba.gcs.harness import free_tcp_port
    from columba.planner.mission.ids import network_vids, networks

    cols = 25
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with tempfile.TemporaryDirectory() as tmp:
        daemon = GcsDaemon(load_config(overrides={
            "data_dir": tmp, "zenoh": {"listen": [endpoint]}, "mission_timeout_s": 3600.0,
            "mavlink": {"port": 0, "network_size": size, "networks": networks(n, size)},
            "security": {"agents": n}, "web": {"enabled": True, "port": 0},
        }))
        daemon.start()
        web = None
        try:
            reply = daemon.upload(_mission(n, cols))
            assert reply.ok, reply.error
            daemon.command("start")  # before any vehicle is heard: no geofence to upload
            web = daemon.start_web()
            ports = daemon._listener.ports  # noqa: SLF001 - every network's port
            total_s = warmup_s + seconds + 1.0
            senders = [subprocess.Popen(
                [*_on_core(1), sys.executable, "-c", _SENDER, str(HERE), str(vids[0]), str(len(vids)), str(ports[k]),
                 str(total_s), str(cols)], stdout=subprocess.PIPE, text=True)
                for k in range(networks(n, size)) for vids in [network_vids(k, n, size)]]
            time.sleep(warmup_s)  # origins heard (every 5.3 s), positions flowing
            probe = subprocess.Popen([*_on_core(1), sys.executable, "-c", _PROBE, endpoint,
                                      str(daemon.security.credentials_path), web.url + "ws", str(seconds)],
                                     stdout=subprocess.PIPE, text=True)
            listeners = daemon._listener.listeners  # noqa: SLF001
            rx0 = sum(x.counters.rx_datagrams for x in listeners)
            kdrop0 = _udp_rcvbuf_errors()
            cpu0, wall0 = time.process_time(), time.monotonic()
            time.sleep(seconds)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            handled = sum(x.counters.rx_datagrams for x in listeners) - rx0
            kdrop = _udp_rcvbuf_errors() - kdrop0
            status = daemon.status()
            probe_out = json.loads(probe.communicate(timeout=60)[0])
            sent = [json.loads(s.communicate(timeout=60)[0]) for s in senders]
        finally:
            if web is not None:
                web.stop()
            daemon.stop()
    offered = sum(s["sent"] / s["wall_s"] for s in sent)
    m = status["monitor"]
    return {
        "networks": len(ports), "offered": offered, "handled": handled / wall, "kernel_drops": kdrop / wall,
        "cpu_pct": 100.0 * cpu / wall,
        "status_p50_ms": 1e3 * statistics.median(probe_out["rtts"]),
        "status_p99_ms": 1e3 * _pct(probe_out["rtts"], 0.99),
        "age_p50_ms": 1e3 * statistics.median(probe_out["ages"]) if probe_out["ages"] else float("nan"),
        "age_p99_ms": 1e3 * _pct(probe_out["ages"], 0.99),
        "web_hz": probe_out["frames"] / probe_out["wall_s"],
        "web_age_p50_ms": 1e3 * statistics.median(probe_out["frame_ages"]) if probe_out["frame_ages"] else float("nan"),
        "web_age_p99_ms": 1e3 * _pct(probe_out["frame_ages"], 0.99),
        "placed": sum(v["xy"] is not None for v in status["vehicles"]), "count": len(status["vehicles"]),
        "unknown": m["admission"]["dropped"]["unknown_sysid"], "conflicts": m["conflicts"],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, nargs="+", default=[250, 1000], metavar="N")
    parser.add_argument("--network-size", type=int, default=254, metavar="S", help="vehicles per MAVLink network")
    parser.add_argument("--seconds", type=float, default=10.0, metavar="S", help="measured load per run (default 10)")
    args = parser.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.ERROR)
    try:
        os.sched_setaffinity(0, {0})  # the daemon (this process, every thread it starts) on core 0
    except (AttributeError, OSError):
        print("(cannot pin to core 0: running unpinned)")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
    print(f"\nDaemon ingest on one core (core 0; senders and probe on core 1), {args.seconds:g} s per row, "
          f"networks of {args.network_size}")
    print("| N | networks | offered [datagrams/s] | handled [/s] | dropped [/s] (kernel) | daemon CPU [% core] "
          "| status p50 / p99 [ms] | telemetry age in status p50 / p99 [ms] | web frames [Hz] | web frame age p50 / p99 [ms] "
          "| placed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.vehicles:
        r = run(n, args.network_size, args.seconds)
        print(f"| {n} | {r['networks']} | {r['offered']:,.0f} | {r['handled']:,.0f} "
              f"| {max(0.0, r['offered'] - r['handled']):,.0f} ({r['kernel_drops']:,.0f}) | {r['cpu_pct']:.0f} "
              f"| {r['status_p50_ms']:.1f} / {r['status_p99_ms']:.1f} | {r['age_p50_ms']:.0f} / {r['age_p99_ms']:.0f} "
              f"| {r['web_hz']:.1f} | {r['web_age_p50_ms']:.0f} / {r['web_age_p99_ms']:.0f} "
              f"| {r['placed']}/{r['count']} |", flush=True)
    print(f"\nload average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
