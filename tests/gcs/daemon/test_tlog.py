"""Telemetry logs: what the monitor receives is recorded per vehicle and pymavlink reads it back."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from columba.gcs.daemon.monitor import MavlinkListener
from columba.gcs.daemon.tlog import TlogRecorder, tlog_name


def read_tlog(path: Path) -> list:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    msgs = []
    try:
        while (msg := conn.recv_match()) is not None:
            msgs.append(msg)
    finally:
        conn.close()
    return msgs


@pytest.mark.timeout(30)
def test_each_vehicle_stream_is_a_tlog_pymavlink_reads(tmp_path: Path, wait_for: Callable[..., bool]) -> None:
    recorder = TlogRecorder(tmp_path)
    listener = MavlinkListener("127.0.0.1", 0, on_message=lambda *a: None, recorder=recorder)
    listener.start()
    sent: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    t_before = time.time()
    try:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mavs = {i: mavlink2.MAVLink(None, srcSystem=i, srcComponent=1) for i in sent}
        for k in range(25):
            for i, mav in mavs.items():
                x, y = float(k), float(i)
                sent[i].append((x, y))
                frames = mav.local_position_ned_encode(k * 50, y, x, -5.0, 0.0, 1.0, 0.0).pack(mav)
                if k % 5 == 0:  # two frames in one datagram: each must be a record of its own
                    frames += mav.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(mav)
                sock.sendto(frames, ("127.0.0.1", listener.port))
            time.sleep(0.002)
        sock.close()
        assert wait_for(lambda: listener.frames >= 2 * (25 + 5))
    finally:
        listener.stop()
        recorder.close()
    t_after = time.time()

    assert sorted(p.name for p in tmp_path.iterdir()) == [tlog_name(1), tlog_name(2)]
    for sysid, points in sent.items():
        msgs = read_tlog(tmp_path / tlog_name(sysid))
        assert all(m.get_srcSystem() == sysid for m in msgs)
        pos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
        assert [c for m in pos for c in (m.y, m.x)] == pytest.approx([c for p in points for c in p])  # east=x, north=y
        assert sum(m.get_type() == "HEARTBEAT" for m in msgs) == 5
        stamps = [m._timestamp for m in msgs]
        assert stamps == sorted(stamps)
        assert t_before - 1 <= stamps[0] and stamps[-1] <= t_after + 1


def test_record_format_is_big_endian_microseconds_then_frame(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=9, srcComponent=1)
    frame = mav.heartbeat_encode(2, 12, 129, 0, 4).pack(mav)
    recorder = TlogRecorder(tmp_path)
    recorder.record(9, frame, stamp_s=1_700_000_000.123456)
    recorder.close()
    data = (tmp_path / tlog_name(9)).read_bytes()
    assert struct.unpack(">Q", data[:8])[0] == 1_700_000_000_123_456
    assert data[8:] == frame


def test_restarted_recorder_appends(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
    for run in range(2):
        recorder = TlogRecorder(tmp_path)
        recorder.record(4, mav.heartbeat_encode(2, 12, 129, run, 4).pack(mav), stamp_s=1000.0 + run)
        recorder.close()
    msgs = read_tlog(tmp_path / tlog_name(4))
    assert [m.custom_mode for m in msgs] == [0, 1]


def test_mavlogdump_reads_the_tlog(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    recorder = TlogRecorder(tmp_path)
    for k in range(3):
        recorder.record(3, mav.local_position_ned_encode(k, 1.0, 2.0 + k, -5.0, 0, 0, 0).pack(mav), 2000.0 + k)
    recorder.close()
    tool = Path(sys.executable).with_name("mavlogdump.py")
    assert tool.exists(), "pymavlink installs mavlogdump.py next to the interpreter"
    out = subprocess.run(
        [sys.executable, str(tool), "--types", "LOCAL_POSITION_NED", str(tmp_path / tlog_name(3))],
        capture_output=True, text=True, timeout=60, check=True,
    ).stdout
    lines = [line for line in out.splitlines() if "LOCAL_POSITION_NED" in line]
    assert len(lines) == 3 and "y : 4.0" in lines[-1]


_KILLED_WRITER = """
import sys, time
from pymavlink.dialects.v20 import common as mavlink2
from columba.gcs.daemon.tlog import TlogRecorder
mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
rec = TlogRecorder(sys.argv[1], flush_interval_s=0.05)
k = 0
while True:
    rec.record(2, mav.local_position_ned_encode(k, 1.0, float(k), -5.0, 0, 0, 0).pack(mav))
    k += 1
    if k == 3000:
        print("ready", flush=True)
    time.sleep(0.0002)
"""


@pytest.mark.timeout(60)
def test_a_killed_recorder_leaves_only_whole_records(tmp_path: Path) -> None:
    import os
    import signal

    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    data = (tmp_path / tlog_name(2)).read_bytes()
    mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    size = 8 + len(mav.local_position_ned_encode(0, 1.0, 0.0, -5.0, 0, 0, 0).pack(mav))
    assert len(data) > 0 and len(data) % size == 0  # every record complete
    # and a restarted recorder appends records pymavlink reads in order
    rec = TlogRecorder(tmp_path)
    rec.record(2, mav.local_position_ned_encode(0, 1.0, -1.0, -5.0, 0, 0, 0).pack(mav))
    rec.close()
    ys = [m.y for m in read_tlog(tmp_path / tlog_name(2))]
    assert ys[-1] == -1.0 and ys[:-1] == [float(k) for k in range(len(ys) - 1)]
