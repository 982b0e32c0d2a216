"""The agent fails safe, shown on real processes with injected faults.

The simulator (``columba sim spawn``), two agent processes (``columba agent run``, MAVSDK)
and a Zenoh router in the test playing the GCS side (``gcs_side``), on free 127.0.0.1
ports.  What the vehicles do is read the way a ground station reads it: pymavlink on the
simulator's GCS port (HEARTBEAT mode and system status, LOCAL_POSITION_NED, and
POSITION_TARGET_LOCAL_NED streamed at 50 Hz: the setpoint each vehicle follows).

* In-process faults (``--fault``): vehicle 1's law raises, vehicle 2's control thread
  blocks with MAVSDK alive.  Without the fail-safe MAVSDK re-sends the last velocity
  and the vehicle flies it for ever; with it, the setpoint is zero within two control
  periods (plus transport and sampling) of the fault and the vehicle holds
  (AUTO.LOITER) fault_hold_after_s later, commanded by the agent: the vehicle's own
  offboard-loss failsafe never fires, setpoints never stopped.
* Process faults: vehicle 1's agent is SIGSTOPped, vehicle 2's SIGKILLed.  MAVSDK stops
  with them, so nothing can send zero: the vehicle flies its last setpoint until its
  own offboard-loss failsafe holds it, COM_OF_LOSS_T (0.5 s, as the agent set it) after
  the last setpoint.
  Resumed (SIGCONT), the stopped agent finds its vehicle holding and says so.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from columba.gcs.harness import free_tcp_port, free_udp_block, free_udp_port
from columba.gcs.protocol import FLAG_HOLDING, FLAG_OFFBOARD, SwarmPlan, VehiclePlan
from columba.planner.swarm.control import DEFAULTS
from columba.planner.swarm.neighbours import COAST_S
from columba.planner.tube import Tube

pytestmark = pytest.mark.timeout(150)

HOLD_MODE = 0x03040000  # PX4 AUTO.LOITER
OFFBOARD_MODE = 0x00060000
MAV_STATE_CRITICAL = 5  # the simulator's HEARTBEAT system_status in a failsafe
PERIOD = 1.0 / 20.0  # the agents' control period
FAULT_HOLD_AFTER_S = 0.5  # AgentConfig.fault_hold_after_s
PX4_COM_OF_LOSS_T = 1.0  # the simulator starts with PX4's default offboard-loss timeout ...
COM_OF_LOSS_T = COAST_S  # ... and each agent sets it to this before flying
SAMPLE_S = 0.02  # POSITION_TARGET_LOCAL_NED at 50 Hz
SLACK_S = 0.1  # transport, scheduling on a loaded machine, stream sampling


class VehicleWatch:
    """Everything the simulator streams to its GCS port, time-stamped on arrival [wall s]."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254)
        self.target: dict[int, list[tuple[float, float, float, float]]] = {1: [], 2: []}  # t, vn, ve, vd
        self.velocity: dict[int, list[tuple[float, float, float, float, float]]] = {1: [], 2: []}  # t, n, e, vn, ve
        self.beats: dict[int, list[tuple[float, int, int]]] = {1: [], 2: []}  # t, custom_mode, system_status
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(type=["HEARTBEAT", "LOCAL_POSITION_NED", "POSITION_TARGET_LOCAL_NED"],
                                       blocking=True, timeout=0.1)
            if msg is None:
                continue
            i, t = msg.get_srcSystem(), time.time()
            if i not in self.beats:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self.beats[i].append((t, msg.custom_mode, msg.system_status))
            elif kind == "LOCAL_POSITION_NED":
                self.velocity[i].append((t, msg.x, msg.y, msg.vx, msg.vy))
            else:
                self.target[i].append((t, msg.vx, msg.vy, msg.vz))

    def mode(self, i: int) -> int | None:
        return self.beats[i][-1][1] if self.beats[i] else None

    def speed(self, i: int) -> float:
        return float(np.hypot(*self.velocity[i][-1][3:])) if self.velocity[i] else 0.0

    def first_hold(self, i: int, after: float) -> float | None:
        return next((t for t, mode, _ in self.beats[i] if t > after and mode == HOLD_MODE), None)

    def close(self, dump: Path | None = None) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()
        if dump is not None:  # for a failed test's post-mortem
            dump.write_text(json.dumps({"target": self.target, "velocity": self.velocity, "beats": self.beats}))


class Rig:
    """Simulator + one agent process per vehicle + the GCS side; every process stopped in close()."""

    def __init__(self, tmp_path: Path, gcs_side, agent_args: dict[int, list[str]]) -> None:
        tube = Tube.from_samples([[0.0, 0.0], [60.0, 0.0]], [3.0, 3.0])
        self.plan = SwarmPlan(
            mission_id="failsafe", version=1, issued_at=time.time(), altitude_m=3.0,
            tube=tube.to_dict(), controller=DEFAULTS.to_dict(),
            vehicles=[VehiclePlan(sysid=1, level=0, leaders=[], start_xy=(1.0, -1.2)),
                      VehiclePlan(sysid=2, level=0, leaders=[], start_xy=(1.0, 1.2))],
        )
        plan_path = tmp_path / "plan.json"
        plan_path.write_text(self.plan.model_dump_json())
        base, gcs_port = free_udp_block(2), free_udp_port()
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.tmp = tmp_path
        self.gcs = gcs_side(endpoint, self.plan)
        self.watch = VehicleWatch(gcs_port)
        self.procs: dict[str, subprocess.Popen] = {}
        env = {**os.environ, "COLUMBA_LOG": "json", "PYTHONUNBUFFERED": "1"}
        cli = [sys.executable, "-m", "columba.gcs.cli", "-v"]
        self._start("sim", [*cli, "sim", "spawn", "--plan", str(plan_path), "--base-port", str(base),
                            "--gcs-port", str(gcs_port), "--rate", "POSITION_TARGET_LOCAL_NED=50",
                            "--offboard-loss-timeout", str(PX4_COM_OF_LOSS_T), "--failsafe-land-delay", "-1"], env)
        for i, extra in agent_args.items():
            self._start(f"agent{i}", [*cli, "agent", "run", "--sysid", str(i), "--base-port", str(base),
                                      "--zenoh", endpoint, *self.gcs.agent_args, *extra], env)

    def _start(self, name: str, argv: list[str], env: dict[str, str]) -> None:
        log = open(self.tmp / f"{name}.log", "wb")
        self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                            env=env)
        log.close()

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def log_time(self, name: str, text: str) -> float:
        """Wall time of the first JSON log line of ``name`` containing ``text``."""
        for line in self.log(name).splitlines():
            if text in line and line.startswith("{"):
                return float(json.loads(line)["t"])
        raise AssertionError(f"{text!r} not in {name}'s log:\n{self.log(name)[-3000:]}")

    def fly(self) -> float:
        """Both agents up, start, until both vehicles fly their law (above 1 m/s); the wall time then."""
        deadline = time.monotonic() + 60
        while not {1, 2} <= set(self.gcs.states):
            dead = [n for n, p in self.procs.items() if p.poll() is not None]
            assert not dead and time.monotonic() < deadline, f"agents not up ({dead} exited)\n{self.logs()}"
            time.sleep(0.1)
        self.gcs.issue("start", seq=1)
        while not all(self.watch.mode(i) == OFFBOARD_MODE and self.watch.speed(i) > 1.0 for i in (1, 2)):
            assert time.monotonic() < deadline, f"not flying\n{self.logs()}"
            time.sleep(0.02)
        return time.time()

    def wait(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < deadline, f"{what} not within {timeout_s} s\n{self.logs()}"
            time.sleep(0.02)

    def logs(self) -> str:
        return "\n".join(f"===== {n}\n{self.log(n)[-2500:]}" for n in self.procs)

    def close(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is None:
                if name.startswith("agent"):
                    p.send_signal(signal.SIGCONT)
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        self.watch.close(self.tmp / "watch.json")


def _zero_after(watch: VehicleWatch, i: int, t0: float) -> float:
    """The arrival time of the first zero velocity setpoint the vehicle follows after ``t0``."""
    return next(t for t, vn, ve, _ in watch.target[i] if t > t0 and abs(vn) < 1e-6 and abs(ve) < 1e-6)


def _at_rest_and_stays(watch: VehicleWatch, i: int, since: float) -> tuple[float, float]:
    """(max speed, distance flown) of vehicle ``i`` after ``since``."""
    rows = np.array([r for r in watch.velocity[i] if r[0] > since])
    assert len(rows) > 10, f"vehicle {i}: no telemetry after {since}"
    return float(np.max(np.hypot(rows[:, 3], rows[:, 4]))), float(np.hypot(*(rows[-1, 1:3] - rows[0, 1:3])))


def test_law_raise_and_control_stall_send_zero_within_two_periods_then_hold(tmp_path: Path, gcs_side) -> None:
    rig = Rig(tmp_path, gcs_side, {1: ["--fault", "law-raise:1.5"], 2: ["--fault", "control-stall:1.5:2"]})
    try:
        flying = rig.fly()
        rig.wait(lambda: all(rig.watch.first_hold(i, flying) for i in (1, 2)), 20, "both vehicles holding")
        time.sleep(1.5)  # watch them held
        watch = rig.watch
        for i in (1, 2):
            name = f"agent{i}"
            t_fault = rig.log_time(name, "injected fault")
            before = [r for r in watch.velocity[i] if t_fault - 0.3 < r[0] < t_fault]
            assert before and min(np.hypot(r[3], r[4]) for r in before) > 1.0, f"vehicle {i} was not flying"
            t_zero = _zero_after(watch, i, t_fault)
            t_hold = watch.first_hold(i, t_fault)
            print(f"vehicle {i}: zero setpoint {t_zero - t_fault:.3f} s, hold {t_hold - t_fault:.3f} s after the fault")
            assert t_zero - t_fault <= 2 * PERIOD + SAMPLE_S + SLACK_S, f"vehicle {i}: zero {t_zero - t_fault:.3f} s"
            # every setpoint from then on is zero: nothing re-sends the last law command
            later = [(vn, ve) for t, vn, ve, _ in watch.target[i] if t_zero <= t < t_hold]
            assert later and np.allclose(later, 0.0), f"vehicle {i}: non-zero setpoint after the zero"
            # the agent holds it (fault_hold_after_s), long before anything else could
            assert t_hold - t_fault <= (2.5 * PERIOD + FAULT_HOLD_AFTER_S + SAMPLE_S + 2 * SLACK_S), \
                f"vehicle {i}: hold {t_hold - t_fault:.3f} s after the fault"
            # ... the vehicle's own offboard-loss failsafe never fired: setpoints never stopped
            assert not any(st == MAV_STATE_CRITICAL for t, _, st in watch.beats[i] if t > t_fault)
            # and it does not fly on: at rest 1 s after the zero (the vehicle's velocity
            # decays with its time constant 1/l = 0.25 s), and it stays there
            top, flown = _at_rest_and_stays(watch, i, t_zero + 1.0)
            assert top < 0.1 and flown < 0.2, f"vehicle {i}: {top:.2f} m/s, flew {flown:.2f} m after the zero"
            assert watch.mode(i) == HOLD_MODE
            log = rig.log(name)
            assert log.count("FAIL-SAFE HOLD") == 1, log[-3000:]
        assert "control law raised" in rig.log("agent1") and "control thread stalled" in rig.log("agent2")
        # the others are told: both publish FLAG_HOLDING (agent 2 from its watchdog: its control thread is stuck)
        rig.wait(lambda: all(rig.gcs.states[i].flags & FLAG_HOLDING for i in (1, 2)), 2, "FLAG_HOLDING published")
        assert time.time() - rig.gcs.states[2].stamp < 0.5  # still publishing
    finally:
        rig.close()


def test_a_stopped_or_killed_agent_process_leaves_it_to_the_vehicle_failsafe(tmp_path: Path, gcs_side) -> None:
    """SIGSTOP and SIGKILL stop MAVSDK too: the vehicle flies its last setpoint until its
    own offboard-loss failsafe holds it COM_OF_LOSS_T later -- nothing in the agent's
    process can be faster then -- and brakes to rest.  The simulator starts with PX4's
    default, 1 s: the hold 0.5 s after the signal is the value the agent set."""
    rig = Rig(tmp_path, gcs_side, {1: [], 2: []})
    try:
        rig.fly()
        time.sleep(1.0)
        rig.procs["agent1"].send_signal(signal.SIGSTOP)
        rig.procs["agent2"].kill()
        t_sig = time.time()
        rig.wait(lambda: all(rig.watch.first_hold(i, t_sig) for i in (1, 2)), 2 * COM_OF_LOSS_T + 2, "failsafe holds")
        time.sleep(2.0)
        watch = rig.watch
        for i in (1, 2):
            t_hold = watch.first_hold(i, t_sig)
            print(f"vehicle {i}: hold {t_hold - t_sig:.3f} s after the signal")
            # the vehicle's own failsafe (its system status says so), after COM_OF_LOSS_T
            assert COM_OF_LOSS_T - SLACK_S <= t_hold - t_sig <= COM_OF_LOSS_T + SAMPLE_S + 2 * SLACK_S, t_hold - t_sig
            assert any(st == MAV_STATE_CRITICAL for t, _, st in watch.beats[i] if t >= t_hold)
            top, flown = _at_rest_and_stays(watch, i, t_hold + 1.0)
            assert top < 0.15 and flown < 0.2, f"vehicle {i}: {top:.2f} m/s, flew {flown:.2f} m after the hold"
            assert watch.mode(i) == HOLD_MODE

        # The stopped agent resumes: it finds its vehicle holding and says so (it does not
        # go on publishing "in offboard"), and the vehicle stays where it is.
        rig.procs["agent1"].send_signal(signal.SIGCONT)
        t_cont = time.time()
        rig.wait(lambda: rig.gcs.states[1].stamp > t_cont and rig.gcs.states[1].flags & FLAG_HOLDING, 5,
                 "the resumed agent publishing FLAG_HOLDING")
        assert not rig.gcs.states[1].flags & FLAG_OFFBOARD
        assert "left offboard by itself (mode HOLD)" in rig.log("agent1")
        assert watch.mode(1) == HOLD_MODE and _at_rest_and_stays(watch, 1, t_cont)[1] < 0.2
    finally:
        rig.close()
