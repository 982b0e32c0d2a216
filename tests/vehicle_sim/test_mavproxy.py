"""MAVProxy (pip ``MAVProxy``), a second real ground station, flies a simulated vehicle.

Driven as a user would type at its prompt (commands on stdin, its console on stdout),
against the simulator on 127.0.0.1 free ports: connect, read parameters, ``fence list``,
arm, ``takeoff 3``, change mode, land.  The process is stopped at the end.

What MAVProxy itself gets wrong against any PX4 autopilot (not only this simulator):
``mode LAND`` (and ``mode NAME`` for every PX4 mode) fails inside pymavlink's
``set_mode_px4``, which is handed the (base_mode, main_mode, sub_mode) tuple of
``mavutil.px4_map`` as a float parameter ("ERROR in command ['LAND']: required argument is
not a float"; MAVProxy 1.8.75, pymavlink 2.4.50).  The test changes mode the way that
works with PX4: MAVProxy's ``long DO_SET_MODE`` with PX4's base mode, main mode and sub
mode (AUTO.LAND here).
"""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import threading
import time

import pytest

from columba.gcs.mavlink.modes import FlightMode
from columba.planner.mission.frames import Geodetic, Projection

# a test extra (pyproject.toml): missing, the test fails rather than skips
MAVPROXY = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(sys.executable), "mavproxy.py")


class MavProxy:
    """One ``mavproxy.py`` process: commands in, console lines out."""

    def __init__(self, master: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg", MAVLINK20="1")
        env.pop("DISPLAY", None)
        self.proc = subprocess.Popen(
            [sys.executable, MAVPROXY, f"--master={master}", "--no-state", "--source-system=250",
             "--default-modules=", "--load-module=param,fence,arm,cmdlong,mode,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout_s: float = 10.0) -> str:
        """The first console line (from now) containing ``text``; fails with what was seen."""
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            try:
                line = self.lines.get(timeout=max(left, 0.0))
            except queue.Empty:
                raise AssertionError(f"MAVProxy never printed {text!r}; last lines:\n" +
                                     "\n".join(self.seen[-25:])) from None
            self.seen.append(line)
            if text in line:
                return line

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # EOF on stdin: MAVProxy exits
                self.proc.wait(timeout=5.0)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
        self._reader.join(timeout=2.0)


@pytest.mark.timeout(120)
def test_mavproxy_connects_reads_parameters_loads_and_lists_the_fence_and_flies(make_sim, wait_until, tmp_path):
    sim = make_sim(1, disarm_after_land_s=1.0)
    proj = Projection(Geodetic(*sim.config.origin))
    fence_file = tmp_path / "fence.txt"  # QGC WPL 110: seq current frame command p1-p4 lat lon alt autocontinue
    rows = [proj.to_geodetic(n, e) for n, e in [(-10.0, -10.0), (-10.0, 10.0), (10.0, 10.0), (10.0, -10.0)]]
    fence_file.write_text("QGC WPL 110\n" + "".join(
        f"{k} 0 0 5001 4 0 0 0 {lat:.8f} {lon:.8f} 0 1\n" for k, (lat, lon, _) in enumerate(rows)))

    mp = MavProxy(f"udpin:127.0.0.1:{sim.config.base_port}")
    try:
        mp.expect("online system 1", 20.0)
        mp.expect("parameters")  # "Received N parameters": its parameter download is done
        mp.send("param show GF_ACTION")
        assert mp.expect("GF_ACTION").split()[-1] == "2.0"
        mp.send("param show MIS_TAKEOFF_ALT")
        assert mp.expect("MIS_TAKEOFF_ALT").split()[-1] == "2.5"

        mp.send(f"fence load {fence_file}")
        mp.expect("fence present")  # SYS_STATUS after the upload: a fence present ...
        assert wait_until(lambda: sim.fence_status(1)["areas"] == 1, 5.0), sim.fence_status(1)
        mp.expect("fence enabled")  # ... and enabled
        assert not any("fence breach" in line for line in mp.seen), "healthy: no breach, at connect or now"
        mp.send("fence list")
        mp.expect("Requesting 4 fence items")
        for lat, lon, _ in rows:  # "5001 0 LAT LON ALT p1=4.0 ...": the vertices as stored, in order
            command, frame, got_lat, got_lon = mp.expect("5001 0 ").split()[:4]
            assert (float(got_lat), float(got_lon)) == pytest.approx((lat, lon), abs=1.5e-7)

        mp.send("arm throttle")
        mp.expect("COMPONENT_ARM_DISARM: ACCEPTED")
        assert sim.vehicle_state(1).armed
        mp.send("takeoff 3")
        mp.expect("NAV_TAKEOFF: ACCEPTED")
        mp.expect("Using minimum takeoff altitude: 2.50 m")  # 3 m AMSL is below the ground, as on PX4
        assert wait_until(lambda: sim.vehicle_state(1).mode is FlightMode.HOLD
                          and abs(sim.vehicle_state(1).position_ned[2] + 2.5) < 0.1, 15.0), sim.vehicle_state(1)

        # not `mode LAND`: MAVProxy's own failure with PX4's mode map (the module docstring)
        mp.send(f"long DO_SET_MODE 1 4 {int(FlightMode.LAND.value[1])}")
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.expect("Mode LAND")  # MAVProxy decodes PX4's custom mode from the HEARTBEAT
        assert sim.vehicle_state(1).mode is FlightMode.LAND
        assert wait_until(lambda: sim.vehicle_state(1).landed and not sim.vehicle_state(1).armed, 15.0), \
            sim.vehicle_state(1)
        mp.expect("DISARMED")
        assert not any("fence breach" in line for line in mp.seen)
    finally:
        mp.stop()
    assert mp.proc.returncode is not None
