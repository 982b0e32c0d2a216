"""The MAVLink monitor hears only the mission's vehicles (issue 11).

A real simulator streams three vehicles (each with its own EKF origin, tens of metres
apart) to the monitor's UDP port; a stranger socket sends raw datagrams: spoofed system
ids placed on top of the vehicles, a good vehicle's sysid from a new address placed
outside the tube, and garbage.  Nothing of it is recorded, judged or counted as a
vehicle; every drop is counted by reason.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.monitor import MavlinkListener, SafetyMonitor, VehicleBook
from columba.gcs.daemon.tlog import TlogRecorder, tlog_name
from columba.planner.mission.frames import DEFAULT_ANCHOR
from columba.planner.mission.schema import GivenTube
from columba.planner.tube import Tube

pytestmark = pytest.mark.timeout(60)

STARTS = {1: (1.0, 0.0), 2: (3.0, 0.0), 3: (5.0, 0.0)}  # plane (x, y) [m], 2 m apart in a 1.5 m tube


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_strangers_are_dropped_counted_and_never_recorded_or_judged(tmp_path: Path,
                                                                    wait_for: Callable[..., bool]) -> None:
    from columba.vehicle_sim.config import SimConfig, positions_from_plane
    from columba.vehicle_sim.server import SimServer

    tube = Tube.from_given(GivenTube(centerline=[(0.0, 0.0), (10.0, 0.0)], radius=[1.5, 1.5]))
    book = VehicleBook()
    book.admit(STARTS)
    monitor = SafetyMonitor(tube, r_p=0.25, sysids=list(STARTS), anchor=DEFAULT_ANCHOR, book=book)

    def on_message(sysid: int, stamp: float, msg) -> None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            monitor.observe(sysid, stamp, msg.x, msg.y, msg.z, msg.vx, msg.vy)

    recorder = TlogRecorder(tmp_path)
    listener = MavlinkListener("127.0.0.1", 0, on_message=on_message, recorder=recorder, book=book)
    listener.start()
    cfg = SimConfig(count=3, base_port=_free_port(), gcs_port=listener.port, origin_offset_m=40.0, origin_seed=1,
                    initial_positions_ned=positions_from_plane([STARTS[i] for i in (1, 2, 3)]))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with SimServer(cfg) as sim:
            origins = sim.telemetry.ekf_origin_ned
            assert min(math.dist(a[:2], b[:2]) for a in origins for b in origins if a is not b) > 10.0

            def settled() -> bool:
                listener.drain()
                return all(monitor.progress(i)["xy"] is not None for i in STARTS)

            assert wait_for(settled, 10.0), monitor.metrics()  # origins asked for and mapped
            for i, start in STARTS.items():
                assert math.dist(monitor.progress(i)["xy"], start) < 0.01
                assert book.address_of(i) == sim.local_address(i)
            monitor.activate()
            before = dict(book.dropped)
            sent = {"unknown_sysid": 0, "wrong_address": 0, "undecodable": 0}
            for k in range(300):
                # spoofed vehicles right on top of vehicle 1, and vehicle 2's sysid from here, out of the tube
                spoof = mavlink2.MAVLink(None, srcSystem=50 + k % 100, srcComponent=1)
                frame = spoof.local_position_ned_encode(k, 0.0, 1.0, -2.0, 0, 0, 0).pack(spoof)
                frame += spoof.gps_global_origin_encode(*DEFAULT_ANCHOR.to_mavlink()).pack(spoof)
                stranger.sendto(frame, ("127.0.0.1", listener.port))
                sent["unknown_sysid"] += 2
                fake2 = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
                fake = fake2.local_position_ned_encode(k, 4.0, 3.0, -2.0, 0, 0, 0).pack(fake2)
                stranger.sendto(fake + fake2.gps_global_origin_encode(473, 85, 0).pack(fake2),
                                ("127.0.0.1", listener.port))
                sent["wrong_address"] += 2
                stranger.sendto(b"\xfd\x09not mavlink at all" * 2, ("127.0.0.1", listener.port))
                sent["undecodable"] += 1
                if k % 30 == 0:
                    listener.drain()
                    monitor.evaluate(time.time())
                time.sleep(0.001)

            def all_counted() -> bool:
                listener.drain()
                monitor.evaluate(time.time())
                return all(book.dropped[r] - before[r] >= sent[r] for r in sent)

            assert wait_for(all_counted, 10.0), (book.dropped, before, sent)
            metrics = monitor.metrics()
            assert metrics["conflicts"] == 0 and metrics["tube_exits"] == 0 and metrics["obstacle_contacts"] == 0
            # both vehicles stand on the ground, so their pair is not judged; vehicle 2's
            # sysid spoofed 2 m up at (3, 4) would have been (and a conflict-free 1.4 m)
            assert metrics["min_separation_m"] is None
            assert math.dist(monitor.progress(2)["xy"], STARTS[2]) < 0.01  # vehicle 2 is where it is
            assert book.origin_of(2) == sim.telemetry.ekf_origin[1]  # its origin was not replaced
            report = metrics["admission"]
            assert report["dropped"]["wrong_address"] >= 600 and report["unknown_sysids"][:3] == [50, 51, 52]
            assert report["pinned"]["2"] == "%s:%d" % sim.local_address(2)
    finally:
        stranger.close()
        listener.stop()
        recorder.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [tlog_name(i) for i in (1, 2, 3)]


def test_a_signed_frame_is_taken_from_anywhere_when_signing_is_configured() -> None:
    key = bytes(range(32))
    book = VehicleBook(signing_key=key)
    book.admit([4])
    listener = MavlinkListener("127.0.0.1", 0, on_message=lambda *args: None, book=book)
    mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
    plain = mav.heartbeat_encode(2, 12, 129, 0, 4).pack(mav)
    listener.handle_datagram(plain, 1.0, ("10.0.0.1", 14540))  # pins 10.0.0.1:14540
    listener.handle_datagram(plain, 1.1, ("10.0.0.9", 14540))  # unsigned, elsewhere: dropped
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 1
    mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    listener.handle_datagram(mav.heartbeat_encode(2, 12, 129, 0, 4).pack(mav), 1.2, ("10.0.0.9", 14540))
    wrong = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
    wrong.signing.secret_key = bytes(32)
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = mav.signing.timestamp + 10
    listener.handle_datagram(wrong.heartbeat_encode(2, 12, 129, 0, 4).pack(wrong), 1.3, ("10.0.0.9", 14540))
    assert listener.frames == 2 and book.dropped["wrong_address"] == 2
    assert book.address_of(4) == ("10.0.0.1", 14540)
    book.admit([5])  # a new plan without vehicle 4: its pin goes, its frames are strangers'
    listener.handle_datagram(plain, 2.0, ("10.0.0.1", 14540))
    assert book.address_of(4) is None and book.dropped["unknown_sysid"] == 1


def test_a_vehicle_is_not_judged_before_its_origin_is_known() -> None:
    """Two vehicles whose local positions coincide but whose origins are 3 m apart: no
    verdict before the origins arrive, then they are 3 m apart, not in conflict."""
    from columba.planner.mission.frames import Geodetic, Projection

    tube = Tube.from_given(GivenTube(centerline=[(0.0, 0.0), (10.0, 0.0)], radius=[1.5, 1.5]))
    book = VehicleBook()
    book.admit([1, 2])
    monitor = SafetyMonitor(tube, r_p=0.25, sysids=[1, 2], anchor=DEFAULT_ANCHOR, book=book)
    monitor.activate()
    for k in range(3):
        for i in (1, 2):
            monitor.observe(i, float(k), 0.0, 0.0, -2.0)  # both at (0, 0) of their own frames
        monitor.evaluate(float(k))
    assert monitor.metrics()["awaiting_origin"] == [1, 2] and monitor.metrics()["samples"] == 0
    assert monitor.progress(1)["xy"] is None and "EKF origin not known" in monitor.progress(1)["not_judged"]
    plane = Projection(DEFAULT_ANCHOR)
    book.set_origin(1, Geodetic(*plane.to_geodetic(0.0, 2.0)))  # plane (2, 0)
    book.set_origin(2, Geodetic(*plane.to_geodetic(0.0, 5.0)))  # plane (5, 0)
    for i in (1, 2):
        monitor.observe(i, 3.0, 0.0, 0.0, -2.0)
    monitor.evaluate(3.0)
    m = monitor.metrics()
    assert m["awaiting_origin"] == [] and m["conflicts"] == 0 and m["min_separation_m"] == pytest.approx(3.0, abs=1e-3)
    assert monitor.progress(2)["xy"] == pytest.approx([5.0, 0.0], abs=1e-3)
