"""What the live web view costs (printed, never asserted): at 20 and 250 vehicles.

1. The feed (:mod:`columba.gcs.web.feed`): bytes per frame and per scene, and the time to
   build and encode one frame (median, p99), from a monitor fed synthetic positions.
2. The daemon in-process under synthetic MAVLink load from another process (the
   simulator's GCS frame mix, ~48 frames/s per vehicle, real UDP; every vehicle's EKF
   origin at the anchor and its LOCAL_POSITION_NED moving down the tube at 1 m/s): the
   daemon process's CPU with the web view off (``[web] enabled = false``), on with nobody
   watching, and on with one headless Chromium watching at the feed rate (10 Hz).
3. That Chromium's page: its map draw time per frame and the table + plot refresh
   (``window.columba.renderMs`` / ``tableMs``: median, p99), the frames it received per
   second, and the browser processes' CPU.

    flock /tmp/columba-flight.lock python benchmarks/web_view.py [--vehicles 20 250] [--seconds 8] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

HERE = Path(__file__).resolve().parent


def _pct(values: list[float], q: float) -> float:
    v = sorted(values)
    return v[int(q * (len(v) - 1))] if v else float("nan")


# ---------------------------------------------------------------------- 1. the feed alone
def feed_cost(n: int, updates: int = 300) -> dict[str, float]:
    from columba.gcs.daemon.monitor import SafetyMonitor
    from columba.gcs.mavlink.modes import FlightMode
    from columba.gcs.web.feed import Feed, LinkMeter
    from columba.planner.mission.schema import GivenTube
    from columba.planner.tube import Tube

    tube = Tube.from_given(GivenTube(centerline=[(0, 0), (40, 0)], radius=[12.0, 12.0]))
    ids = list(range(1, n + 1))
    monitor = SafetyMonitor(tube, r_p=0.25, sysids=ids)
    monitor.activate()
    plan = SimpleNamespace(version=1, altitude_m=5.0, controller=SimpleNamespace(r_p=0.25),
                           vehicles=[SimpleNamespace(sysid=i, level=min(i - 1, 3)) for i in ids])
    heartbeats = {i: (129, FlightMode.OFFBOARD.custom_mode) for i in ids}
    rng = np.random.default_rng(0)
    base = np.array([[(i % 25) * 1.0, ((i // 25) - 5) * 1.0] for i in range(n)])
    wall = [1000.0]

    class Source:
        store = None

        def live(self):
            return SimpleNamespace(mission_id="bench", name="bench", phase="flying", plan=plan, tube=tube,
                                   monitor=monitor, toml='[environment]\nbounds = [-5.0, 45.0, -15.0, 15.0]\n',
                                   lost=frozenset(), heartbeats=heartbeats, geofence_breaches=0, elapsed_s=1.0,
                                   wall=wall[0])

    feed = Feed(Source(), LinkMeter())
    times, sizes = [], []
    scene = ""
    for k in range(updates):
        wall[0] += 0.1
        pts = base + [0.1 * k, 0.0] + rng.normal(0, 0.01, base.shape)
        for i, (x, y) in zip(ids, pts):
            monitor.observe(i, wall[0], y, x, -5.0, 0.0, 1.0)
        monitor.evaluate(wall[0])
        t = time.perf_counter()
        new_scene, frame = feed.update()
        times.append(1e3 * (time.perf_counter() - t))
        sizes.append(len(frame))
        scene = new_scene or scene
    return {"frame_bytes": statistics.median(sizes), "scene_bytes": len(scene),
            "encode_ms": statistics.median(times[5:]), "encode_p99_ms": _pct(times[5:], 0.99)}


# ---------------------------------------------------------------------- 2-3. the daemon
_LOAD = r"""
import socket, sys, time, json
sys.path.insert(0, sys.argv[1])
from gcs_monitor import MIX_HZ, frames_for
from pymavlink.dialects.v20 import common as mavlink2
from columba.planner.mission.frames import DEFAULT_ANCHOR
n, port, duration = int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
lat, lon, alt = DEFAULT_ANCHOR.to_mavlink()
mavs = [mavlink2.MAVLink(None, srcSystem=i, srcComponent=1) for i in range(1, n + 1)]
# the simulator's mix without its static LOCAL_POSITION_NED: those are made moving below
static = [[f for f in frames_for(i) if f[7] != 32] for i in range(1, n + 1)]
per_tick = len(static[0]) / 20
origins = [m.gps_global_origin_encode(lat, lon, alt).pack(m) for m in mavs]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
dest = ("127.0.0.1", port)
t0 = time.monotonic()
sent, k = 0, 0
while time.monotonic() - t0 < duration:
    t = time.monotonic() - t0
    lo, hi = int((k % 20) * per_tick), int((k % 20 + 1) * per_tick)
    for i in range(n):
        if k % 20 == i % 20:
            sock.sendto(origins[i], dest); sent += 1
        for f in static[i][lo:hi]:
            sock.sendto(f, dest); sent += 1
        x, y = (i % 25) * 1.0 + t, ((i // 25) - 5) * 1.0
        for _ in range(2 if k % 2 == 0 else 1):  # 30 Hz from 20 ticks a second
            m = mavs[i]
            sock.sendto(m.local_position_ned_encode(int(1000 * t), y, x, -5.0, 0.0, 1.0, 0.0).pack(m), dest)
            sent += 1
    k += 1
    delay = t0 + k / 20 - time.monotonic()
    if delay > 0:
        time.sleep(delay)
print(json.dumps({"sent": sent, "wall_s": time.monotonic() - t0}))
"""


def _mission(n: int) -> str:
    return f"""
id = "web-bench"
[environment]
bounds = [-5.0, 45.0, -15.0, 15.0]
[route]
start = [0.0, 0.0]
goal = [40.0, 0.0]
[tube]
given = {{ centerline = [[0.0, 0.0], [40.0, 0.0]], radius = [12.0, 12.0] }}
[swarm]
count = {n}
formation = {{ spacing_m = 0.8 }}
"""


def _children_cpu_s(pid: int) -> float:
    """CPU seconds of a process and its descendants (the browser's renderer, GPU, ...)."""
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
            todo += [int(c) for t in Path(f"/proc/{p}/task").iterdir()
                     for c in (t / "children").read_text().split()]
        except (OSError, ValueError, IndexError):
            continue
    return total


def daemon_run(n: int, mode: str, seconds: float, screenshot: Path | None = None) -> dict[str, float]:
    """``mode``: off | idle (web on, nobody watching) | viewer (one headless Chromium, whose
    page is saved as ``screenshot`` at the end if given)."""
    from columba.gcs.daemon.config import load_config
    from columba.gcs.daemon.service import GcsDaemon
    from columba.gcs.harness import free_tcp_port

    with tempfile.TemporaryDirectory() as tmp:
        daemon = GcsDaemon(load_config(overrides={
            "data_dir": tmp, "zenoh": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"]}, "mavlink": {"port": 0},
            "mission_timeout_s": 3600.0, "web": {"enabled": mode != "off", "port": 0},
        }))
        daemon.start()
        web = driver = None
        out: dict[str, float] = {}
        try:
            reply = daemon.upload(_mission(n))
            assert reply.ok, reply.error
            daemon.command("start")  # before any vehicle is heard: no geofence to upload
            if mode != "off":
                web = daemon.start_web()
            load = subprocess.Popen([sys.executable, "-c", _LOAD, str(HERE), str(n), str(daemon.mavlink_port),
                                     str(seconds + 4.0)], stdout=subprocess.PIPE, text=True)
            time.sleep(2.0)  # origins heard, positions flowing
            if mode == "viewer":
                from columba.gcs.web.browser import selenium_driver

                driver = selenium_driver()
                driver.get(web.url)
                time.sleep(1.5)
                driver.execute_script("window.columba.renderMs = []; window.columba.tableMs = [];"
                                      "window.columba.frames = 0;")
                browser_cpu0 = _children_cpu_s(driver.service.process.pid)
            cpu0, wall0, frames0 = time.process_time(), time.monotonic(), web.frames_built if web else 0
            time.sleep(seconds)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            out["cpu_pct"] = 100.0 * cpu / wall
            if web is not None:
                built = web.frames_built - frames0
                out["feed_hz"] = built / wall
            if driver is not None and screenshot is not None:
                driver.save_screenshot(str(screenshot))
            if driver is not None:
                out["browser_cpu_pct"] = 100.0 * (_children_cpu_s(driver.service.process.pid) - browser_cpu0) / wall
                page = driver.execute_script("return {r: window.columba.renderMs, t: window.columba.tableMs,"
                                             " f: window.columba.frames, n: window.columba.rendered.length};")
                out.update(draw_ms=statistics.median(page["r"]), draw_p99_ms=_pct(page["r"], 0.99),
                           table_ms=statistics.median(page["t"]) if page["t"] else float("nan"),
                           table_p99_ms=_pct(page["t"], 0.99), page_hz=page["f"] / wall, drawn=page["n"])
            load.wait(timeout=30)
        finally:
            if driver is not None:
                driver.quit()
            if web is not None:
                web.stop()
            daemon.stop()
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, nargs="+", default=[20, 250], metavar="N")
    parser.add_argument("--seconds", type=float, default=8.0, metavar="S", help="measured load per run (default 8)")
    parser.add_argument("--repeats", type=int, default=3, metavar="K", help="runs per mode, medians (default 3)")
    parser.add_argument("--no-daemon", action="store_true", help="only the feed alone (1)")
    parser.add_argument("--screenshot", type=Path, metavar="DIR", help="save the viewer's page as DIR/web_view_N.png")
    args = parser.parse_args(argv)
    if args.screenshot:
        args.screenshot.mkdir(parents=True, exist_ok=True)
    import logging

    logging.basicConfig(level=logging.ERROR)  # the daemon's own notes (no geofence without vehicles, ...)
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())} (2 cores)")
    print("\nFeed messages (JSON; static things only in the scene)")
    print("| N | frame [bytes] | scene [bytes] | build + encode [ms] median | p99 |")
    print("|---|---|---|---|---|")
    for n in args.vehicles:
        r = feed_cost(n)
        print(f"| {n} | {r['frame_bytes']:,.0f} | {r['scene_bytes']:,.0f} | {r['encode_ms']:.2f} | {r['encode_p99_ms']:.2f} |")
    if args.no_daemon:
        return
    print(f"\nDaemon process CPU [% of one core] under synthetic MAVLink load ({args.seconds:g} s each, "
          f"median of {args.repeats})")
    print("| N | web off | web on, no viewer | web on, 1 viewer | extra for the viewer | feed [Hz] |")
    print("|---|---|---|---|---|---|")
    pages = {}
    for n in args.vehicles:
        runs: dict[str, list[dict[str, float]]] = {"off": [], "idle": [], "viewer": []}
        for _ in range(args.repeats):  # interleaved, so a busy spell of the machine hits all three
            for mode in runs:
                shot = args.screenshot / f"web_view_{n}.png" if args.screenshot and mode == "viewer" else None
                runs[mode].append(daemon_run(n, mode, args.seconds, shot))
        cpu = {m: statistics.median(r["cpu_pct"] for r in rs) for m, rs in runs.items()}
        viewer = min(runs["viewer"], key=lambda r: abs(r["cpu_pct"] - cpu["viewer"]))  # the median run
        pages[n] = viewer
        spread = max(r["cpu_pct"] for r in runs["off"]) - min(r["cpu_pct"] for r in runs["off"])
        print(f"| {n} | {cpu['off']:.1f} | {cpu['idle']:.1f} | {cpu['viewer']:.1f} "
              f"| {cpu['viewer'] - cpu['off']:+.1f} (off spread {spread:.1f}) | {viewer.get('feed_hz', 0):.1f} |")
    print("\nThe page in headless Chromium (one viewer)")
    print("| N | drawn | frames received [Hz] | map draw [ms] median | p99 | table + plot [ms] median | p99 "
          "| browser CPU [% of one core] |")
    print("|---|---|---|---|---|---|---|---|")
    for n, r in pages.items():
        print(f"| {n} | {r['drawn']} | {r['page_hz']:.1f} | {r['draw_ms']:.2f} | {r['draw_p99_ms']:.2f} "
              f"| {r['table_ms']:.2f} | {r['table_p99_ms']:.2f} | {r['browser_cpu_pct']:.1f} |")
    print(f"\nload average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    socket.setdefaulttimeout(None)
    main()
