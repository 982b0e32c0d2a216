"""The independent safety monitor: separation, conflicts, tube keeping, progress.

Pure-monitor cases check the metrics' definitions against brute-force computations;
the UDP cases send real MAVLink 2 frames (pymavlink) over real loopback sockets and check
that the monitor measures what the frames say, in the plane (x = east, y = north).
"""

from __future__ import annotations

import itertools
import math
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.monitor import MavlinkListener, SafetyMonitor
from columba.planner.mission.frames import plane_to_ned, plane_velocity_to_ned
from columba.planner.mission.loading import load_mission
from columba.planner.mission.schema import GivenTube
from columba.planner.swarm.metrics import PassageRecorder
from columba.planner.swarm.simulation import simulate
from columba.planner.tube import Tube

R_P = 0.25
CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def straight_tube(length: float = 10.0, radius: float = 1.5) -> Tube:
    return Tube.from_given(GivenTube(centerline=[(0.0, 0.0), (length, 0.0)], radius=[radius, radius]))


def put(monitor: SafetyMonitor, sysid: int, x: float, y: float, t: float = 0.0) -> None:
    """Place vehicle ``sysid`` at plane (x, y): NED north = y, east = x."""
    monitor.observe(sysid, t, north_m=y, east_m=x, down_m=-5.0)


def test_inactive_monitor_judges_nothing() -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2])
    put(m, 1, 1.0, 0.0)
    put(m, 2, 1.1, 0.0)  # far too close, but the mission has not started
    m.evaluate(0.0)
    metrics = m.metrics()
    assert metrics["conflicts"] == 0 and metrics["min_separation_m"] is None
    assert m.progress(1)["along_m"] == pytest.approx(1.0, abs=1e-6)  # progress is still tracked


def test_conflict_counts_once_per_close_approach() -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2, 3])
    m.activate()
    put(m, 3, 8.0, 0.0)
    gaps = [1.0, 0.45, 0.40, 0.45, 1.0, 0.30, 1.0]  # two separate approaches under 2 r_p = 0.5
    for k, gap in enumerate(gaps):
        put(m, 1, 2.0, 0.0)
        put(m, 2, 2.0 + gap, 0.0)
        m.evaluate(float(k))
    metrics = m.metrics()
    assert metrics["conflicts"] == 2
    assert metrics["min_separation_m"] == pytest.approx(0.30, abs=1e-6)
    assert [e["sysids"] for e in metrics["events"] if e["kind"] == "conflict"] == [[1, 2], [1, 2]]


def test_two_vehicles_on_the_ground_are_not_judged_one_off_it_is() -> None:
    """Parked vehicles do not collide, and under sensor noise their telemetry says they do
    (a 0.55 m pack measured 0.493 m on the ground under RTK noise): a pair of two standing
    on the ground (below GROUND_M above their own EKF origin) is not judged; once one of
    them lifts off, the pair is, and a drift into a parked neighbour is a conflict."""
    from columba.gcs.daemon.monitor import GROUND_M

    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2, 3])
    m.activate()
    m.observe(3, 0.0, north_m=0.0, east_m=8.0, down_m=-5.0)
    for k, (gap, height) in enumerate([(0.45, 0.0), (0.40, 0.5 * GROUND_M), (0.45, 0.0)]):
        m.observe(1, float(k), north_m=0.0, east_m=2.0, down_m=0.0)
        m.observe(2, float(k), north_m=0.0, east_m=2.0 + gap, down_m=-height)
        m.evaluate(float(k))
    assert m.metrics()["conflicts"] == 0
    m.observe(2, 3.0, north_m=0.0, east_m=2.3, down_m=-1.5 * GROUND_M)  # lifting off, beside 1
    m.evaluate(3.0)
    metrics = m.metrics()
    assert metrics["conflicts"] == 1 and [e["sysids"] for e in metrics["events"] if e["kind"] == "conflict"] == [[1, 2]]
    assert metrics["min_separation_m"] == pytest.approx(math.hypot(0.3, 1.5 * GROUND_M), abs=1e-4)


def test_tube_exits_count_vehicles_and_log_every_exit() -> None:
    m = SafetyMonitor(straight_tube(radius=1.5), r_p=R_P, sysids=[1, 2])
    m.activate()
    put(m, 2, 3.0, 0.0)
    for k, y in enumerate([0.0, 1.0, 1.6, 1.7, 1.0, 1.6]):  # out, stays out, back, out again
        put(m, 1, 5.0, y)
        m.evaluate(float(k))
    metrics = m.metrics()
    assert metrics["tube_exits"] == 1  # one vehicle left the tube (columba.planner.swarm.metrics' definition)
    assert [e["t"] for e in metrics["events"] if e["kind"] == "tube_exit"] == [2.0, 5.0]
    assert metrics["min_boundary_clearance_m"] == pytest.approx(1.5 - 1.7, abs=1e-6)
    put(m, 2, 7.0, -1.8)
    m.evaluate(6.0)
    assert m.metrics()["tube_exits"] == 2 and m.metrics()["exited_sysids"] == [1, 2]


def test_beyond_the_finishing_line_is_not_an_exit() -> None:
    m = SafetyMonitor(straight_tube(radius=1.0), r_p=R_P, sysids=[1, 2])
    m.activate()
    put(m, 1, 5.0, 0.0)
    put(m, 2, 10.3, 0.2)  # crosses the finishing line inside the tube...
    m.evaluate(0.0)
    put(m, 2, 11.5, 3.0)  # ...then drifts far off the centre line beyond it
    m.evaluate(1.0)
    assert m.metrics()["tube_exits"] == 0
    assert m.finished([2]) and not m.finished([1])


def test_samples_are_brought_to_one_instant_with_their_velocity() -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2])
    m.activate()
    # vehicle 1 seen 40 ms earlier than vehicle 2, both flying +x at 3 m/s, 0.6 m apart
    m.observe(1, 10.00, north_m=0.0, east_m=2.0 - 0.12, down_m=-5.0, v_east_m_s=3.0)
    m.observe(2, 10.04, north_m=0.0, east_m=2.6, down_m=-5.0, v_east_m_s=3.0)
    m.evaluate(10.05)
    assert m.metrics()["min_separation_m"] == pytest.approx(0.6, abs=1e-4)  # not 0.72
    assert m.progress(2)["xy"] == [2.6, 0.0]  # status shows what was measured


def test_completion_needs_every_vehicle_past_the_finish_and_latches() -> None:
    m = SafetyMonitor(straight_tube(length=10.0), r_p=R_P, sysids=[1, 2])
    m.activate()
    put(m, 1, 10.2, 0.0)
    put(m, 2, 9.0, 0.0)
    m.evaluate(1.0)
    assert not m.finished()
    assert m.progress(1)["finished"] and m.progress(1)["progress"] == 1.0
    put(m, 2, 10.1, 0.5)
    m.evaluate(2.0)
    assert m.finished()
    put(m, 1, 9.9, 0.0)  # drifting back after finishing does not un-finish it
    m.evaluate(3.0)
    assert m.finished()


@pytest.mark.parametrize("seed", range(20))
def test_separation_and_conflicts_match_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 40))
    pts = rng.uniform([0.0, -1.4], [10.0, 1.4], size=(n, 2))
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=range(1, n + 1))
    m.activate()
    for i, (x, y) in enumerate(pts, start=1):
        put(m, i, float(x), float(y))
    m.evaluate(0.0)
    pair_d = [math.dist(pts[a], pts[b]) for a, b in itertools.combinations(range(n), 2)]
    metrics = m.metrics()
    assert metrics["min_separation_m"] == pytest.approx(min(pair_d), abs=1e-4)
    assert metrics["conflicts"] == sum(d < 2 * R_P for d in pair_d)


def test_restore_continues_from_a_snapshot() -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2])
    m.activate()
    put(m, 1, 2.0, 0.0)
    put(m, 2, 2.4, 0.0)
    m.evaluate(0.0)
    put(m, 1, 10.5, 0.0)
    m.evaluate(1.0)
    snap = m.metrics()
    fresh = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2])
    fresh.restore(snap)
    fresh.activate()
    put(fresh, 1, 10.5, 0.0)
    put(fresh, 2, 6.0, 0.0)
    fresh.evaluate(2.0)
    after = fresh.metrics()
    assert after["conflicts"] == 1 and after["min_separation_m"] == pytest.approx(0.4, abs=1e-6)
    assert after["finished_sysids"] == [1]


@pytest.mark.parametrize("config, controller", [("paper_table2", "flocking"), ("paper_fig6", "pigeon")])
def test_monitor_and_offline_recorder_agree_on_a_simulated_run(config: str, controller: str) -> None:
    """One offline run's trajectories, as NED telemetry through the monitor and as plane
    positions through the simulator's recorder, give the same metrics."""
    run = simulate(load_mission(CONFIGS / f"{config}.toml"), controller=controller)
    recorder = PassageRecorder(run.tube, run.ids, run.params.r_p, run.params.v_max, run.positions[0])
    monitor = SafetyMonitor(run.tube, r_p=run.params.r_p, sysids=run.ids)
    monitor.activate()
    t0 = 1_700_000_000.0  # telemetry stamps are Unix times
    for k, t in enumerate(run.times_s):
        ned = plane_to_ned(run.positions[k], 5.0)
        vel = plane_velocity_to_ned(run.velocities[k])
        for j, sysid in enumerate(run.ids):
            monitor.observe(sysid, t0 + t, *ned[j], *vel[j, :2])
        monitor.evaluate(t0 + t)
        recorder.observe(float(t), run.positions[k])
    offline, live = recorder.summary(), monitor.metrics()
    if config == "paper_table2":  # flocking through the narrow tube: conflicts and exits to count
        assert offline["conflicts"] > 0 and offline["tube_exits"] > 0
    assert live["conflicts"] == offline["conflicts"]
    assert live["exited_sysids"] == offline["exited_vehicles"] and live["tube_exits"] == offline["tube_exits"]
    assert live["min_separation_m"] == pytest.approx(offline["min_separation_m"], abs=1e-4)
    assert live["min_boundary_clearance_m"] == pytest.approx(offline["min_boundary_clearance_m"], abs=1e-4)
    assert live["finished"] == offline["passed"] == run.n
    assert monitor.finish_time(run.ids) - t0 == pytest.approx(offline["pass_through_time_s"], abs=1e-6)
    events = live["events"]
    if len(events) < 200:  # every conflict and exit is logged, up to the cap
        assert sum(e["kind"] == "conflict" for e in events) == offline["conflicts"]
        assert {e["sysid"] for e in events if e["kind"] == "tube_exit"} == set(offline["exited_vehicles"])


# ------------------------------------------------------------------ real MAVLink over UDP
class Vehicle:
    """A MAVLink 2 sender for one system id over a real UDP socket."""

    def __init__(self, sysid: int, port: int) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)
        self.boot = time.monotonic()

    def position(self, x: float, y: float, altitude: float = 5.0, vx: float = 0.0, vy: float = 0.0) -> None:
        ms = int((time.monotonic() - self.boot) * 1000)
        msg = self.mav.local_position_ned_encode(ms, y, x, -altitude, vy, vx, 0.0)
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def heartbeat(self) -> None:
        msg = self.mav.heartbeat_encode(2, 12, 1 | 128, 6 << 16, 4)
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def close(self) -> None:
        self.sock.close()


@pytest.mark.timeout(30)
def test_monitor_measures_real_mavlink_frames(wait_for: Callable[..., bool]) -> None:
    tube = straight_tube()
    monitor = SafetyMonitor(tube, r_p=R_P, sysids=[1, 2, 3])
    monitor.activate()
    heartbeats: list[tuple[int, int]] = []

    def on_message(sysid: int, stamp: float, msg) -> None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            monitor.observe(sysid, stamp, msg.x, msg.y, msg.z, msg.vx, msg.vy)
        else:
            heartbeats.append((sysid, msg.custom_mode))

    listener = MavlinkListener("127.0.0.1", 0, on_message=on_message)
    listener.start()
    vehicles = [Vehicle(i, listener.port) for i in (1, 2, 3)]
    try:
        # Vehicles 1 and 2 fly side by side; the gap closes to 0.42 m (a conflict) at step 5.
        gaps = [1.2, 1.0, 0.8, 0.6, 0.5, 0.42, 0.6, 0.9]
        true_min = math.inf
        for k, gap in enumerate(gaps):
            x = 1.0 + k
            vehicles[0].position(x, -gap / 2)
            vehicles[1].position(x, gap / 2)
            vehicles[2].position(x - 3.0 if k else 0.5, 0.0)
            for v in vehicles:
                v.heartbeat()
            def arrived(sysid: int, y: float) -> bool:
                listener.drain()
                xy = monitor.progress(sysid)["xy"]
                return xy is not None and abs(xy[1] - y) < 1e-3

            assert wait_for(lambda: arrived(1, -gap / 2) and arrived(2, gap / 2))
            assert wait_for(lambda: listener.drain() >= 0 and monitor.telemetry_stamp(3) > -math.inf)
            monitor.evaluate(float(k))
            true_min = min(true_min, gap, math.dist((x, 0), (x - 3.0 if k else 0.5, 0.0)))
        metrics = monitor.metrics()
        assert metrics["min_separation_m"] == pytest.approx(true_min, abs=1e-5)
        assert metrics["conflicts"] == 1
        # plane x is east: vehicle 1 ended at x = 8 m, progress 0.8 along the 10 m tube
        assert monitor.progress(1)["along_m"] == pytest.approx(8.0, abs=1e-4)
        assert monitor.progress(1)["altitude_m"] == pytest.approx(5.0)
        listener.drain()
        assert {s for s, _ in heartbeats} == {1, 2, 3} and all(mode == 6 << 16 for _, mode in heartbeats)
    finally:
        for v in vehicles:
            v.close()
        listener.stop()


@pytest.mark.timeout(30)
def test_garbage_datagrams_do_not_stop_the_monitor(wait_for: Callable[..., bool]) -> None:
    got: list[int] = []
    listener = MavlinkListener("127.0.0.1", 0, on_message=lambda s, t, m: got.append(s))
    listener.start()
    vehicle = Vehicle(7, listener.port)
    try:
        vehicle.sock.sendto(b"\xfd\x09garbage that is not mavlink" * 3, vehicle.addr)
        vehicle.sock.sendto(b"", vehicle.addr)
        vehicle.position(1.0, 2.0)
        assert wait_for(lambda: listener.drain() >= 0 and got == [7])
        # a fake header (flags the spec does not define) dropped whole, then a cut one
        assert listener.bad_frames == 2 and listener.counters.rx_garbage_bytes > 0
    finally:
        vehicle.close()
        listener.stop()


# ------------------------------------------------------------------ framing
def test_the_listener_records_each_valid_frame_once_around_garbage_and_a_truncated_tail(tmp_path) -> None:
    """v1, v2 and signed frames in one datagram with junk between them and a cut frame at
    the end: the codec's splitter (the simulator's) finds the three, the tlogs hold them."""
    from pymavlink.dialects.v10 import common as mavlink1

    from columba.gcs.daemon.tlog import TlogRecorder, tlog_name

    v2 = mavlink2.MAVLink(None, srcSystem=5, srcComponent=1)
    signed = mavlink2.MAVLink(None, srcSystem=6, srcComponent=1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    signed.signing.link_id = 1
    signed.signing.timestamp = 1
    v1 = mavlink1.MAVLink(None, srcSystem=7, srcComponent=1)
    a = v2.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0, 0, 0).pack(v2)
    b = signed.heartbeat_encode(2, 12, 129, 0, 4).pack(signed)
    c = v1.heartbeat_encode(2, 12, 129, 0, 4).pack(v1)
    assert len(b) == 12 + 9 + 13
    recorder = TlogRecorder(tmp_path)
    listener = MavlinkListener("127.0.0.1", 0, on_message=lambda *args: None, recorder=recorder)
    listener.handle_datagram(b"junk" + a + b + b"\x00\x01" + c + a[:10], 100.0)
    recorder.close()
    assert listener.frames == 3 and listener.last_seen == {5: 100.0, 6: 100.0, 7: 100.0}
    counters = listener.counters
    assert counters.rx_garbage_bytes == 4 + 2 and counters.rx_truncated == 1 and counters.rx_mavlink1 == 1
    for sysid, frame in ((5, a), (6, b), (7, c)):
        assert (tmp_path / tlog_name(sysid)).read_bytes()[8:] == frame


@pytest.mark.timeout(30)
def test_corrupt_frames_are_neither_recorded_nor_forwarded(tmp_path) -> None:
    from columba.gcs.daemon.tlog import TlogRecorder

    got: list[int] = []
    recorder = TlogRecorder(tmp_path)
    listener = MavlinkListener("127.0.0.1", 0, on_message=lambda s, t, m: got.append(s), recorder=recorder)
    v2 = mavlink2.MAVLink(None, srcSystem=8, srcComponent=1)
    good_pos = v2.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0, 0, 0).pack(v2)
    good_att = v2.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(v2)
    bad_pos = bytearray(good_pos)
    bad_pos[15] ^= 0xFF
    bad_att = bytearray(good_att)
    bad_att[15] ^= 0xFF
    for data in (bytes(bad_pos), bytes(bad_att), good_att, good_pos):
        listener.handle_datagram(data, 100.0)
    assert listener.drain() == 1
    recorder.close()
    assert got == [8] and listener.frames == 2 and listener.bad_frames == 2
    assert (tmp_path / "vehicle-008.tlog").read_bytes().count(b"\xfd") >= 2
    assert len((tmp_path / "vehicle-008.tlog").read_bytes()) == 2 * 8 + len(good_att) + len(good_pos)


def test_a_landed_vehicle_is_no_conflict_for_one_flying_over_it() -> None:
    m = SafetyMonitor(straight_tube(), r_p=R_P, sysids=[1, 2, 3])
    m.activate()
    m.observe(1, 0.0, north_m=0.0, east_m=4.0, down_m=0.0)  # on the ground (failsafe landing)
    m.observe(2, 0.0, north_m=0.1, east_m=4.0, down_m=-5.0)  # overhead at 5 m
    m.observe(3, 0.0, north_m=0.0, east_m=4.3, down_m=-5.1)  # 0.3 m (+0.1 m up) from vehicle 2
    m.evaluate(0.0)
    metrics = m.metrics()
    assert metrics["min_separation_m"] == pytest.approx(math.dist((0.1, 4.0, 5.0), (0.0, 4.3, 5.1)), abs=1e-4)
    assert metrics["conflicts"] == 1 and metrics["events"][0]["sysids"] == [2, 3]
