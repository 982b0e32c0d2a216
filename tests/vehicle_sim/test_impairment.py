"""Link impairments the simulator applies itself, measured at the far end of real UDP sockets.

Up (vehicle -> ground) is measured on what a client on 127.0.0.1 receives: a vehicle's
frames carry its MAVLink sequence number, one per message built, so the gaps are the
losses, the repeats the duplicates and the inversions the reorderings;
LOCAL_POSITION_NED's time_boot_ms dates the state it reports, so receive time minus it is
the delay.  Down (ground -> vehicle) is measured at the vehicle: the setpoints it
accepted and when (``SimServer.setpoint_times``, the same monotonic clock as the test).
The pure model is checked on long seeded samples, without sockets.
"""

from __future__ import annotations

import os
import random
import socket
import statistics
import struct
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from columba.gcs.mavlink.modes import FlightMode
from columba.vehicle_sim.config import Blackout, ConfigError, Impairment, LinkImpairment
from columba.vehicle_sim.impairment import DOWN, UP, DirectionModel, ImpairedLink

pytestmark = pytest.mark.timeout(60)

LPN = 32  # LOCAL_POSITION_NED
# every stream fast, so a few seconds give thousands of datagrams
FAST = {"LOCAL_POSITION_NED": 100.0, "ATTITUDE": 100.0, "GLOBAL_POSITION_INT": 100.0, "VFR_HUD": 100.0,
        "SYS_STATUS": 100.0, "GPS_RAW_INT": 100.0}


def _collect(sock: socket.socket, seconds: float) -> list[tuple[float, int, int, int, bytes]]:
    """(receive time, sysid, seq, msgid, payload) of every MAVLink 2 datagram for ``seconds``."""
    out = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        sock.settimeout(left)
        try:
            data = sock.recv(65535)
        except (TimeoutError, socket.timeout):
            break
        t = time.monotonic()
        if len(data) >= 12 and data[0] == 0xFD:
            msgid = data[7] | data[8] << 8 | data[9] << 16
            out.append((t, data[5], data[4], msgid, data[10:10 + data[1]]))
    return out


def _runs(seqs: list[int]) -> tuple[int, list[int]]:
    """Datagrams offered (from the first received to the last) and the lengths of the loss
    bursts, from sequence numbers received in order (mod 256)."""
    offered, bursts = 1, []
    for a, b in zip(seqs, seqs[1:]):
        step = (b - a) % 256
        offered += step
        if step > 1:
            bursts.append(step - 1)
    return offered, bursts


def _send_setpoints(client, to, n: int, batch: int = 100, sim=None) -> list[float]:
    """``n`` setpoints to vehicle 1 in batches, each batch read by the simulator (all of
    them dropped or received) before the next, so no socket buffer overflows; send times."""
    times = []
    for k in range(0, n, batch):
        for _ in range(min(batch, n - k)):
            client.send(client.setpoint_msg(1, vel=(0.0, 0.0, 0.0)), to)
            times.append(time.monotonic())
        if sim is not None:
            deadline = time.monotonic() + 5.0
            while (sim.counters(1)["rx_datagrams"] + sim.link_stats(1)["down"]["dropped"] < len(times)
                   and time.monotonic() < deadline):
                time.sleep(0.002)
    return times


# ---- the pure model ------------------------------------------------------------------


def _losses(spec: Impairment, n: int, seed: int = 1) -> list[bool]:
    model = DirectionModel(spec, random.Random(seed))
    return [model.lost() for _ in range(n)]


def _burst_lengths(lost: list[bool]) -> list[int]:
    runs, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            runs.append(run)
            run = 0
    return runs


def test_gilbert_elliott_has_the_mean_loss_and_mean_burst_asked_for():
    lost = _losses(Impairment(loss=0.2, loss_burst=5.0), 200_000)
    assert sum(lost) / len(lost) == pytest.approx(0.2, abs=0.01)
    assert statistics.mean(_burst_lengths(lost)) == pytest.approx(5.0, rel=0.05)
    independent = _losses(Impairment(loss=0.2), 200_000)
    assert sum(independent) / len(independent) == pytest.approx(0.2, abs=0.005)
    assert statistics.mean(_burst_lengths(independent)) == pytest.approx(1 / 0.8, rel=0.05)  # geometric
    assert _losses(Impairment(loss=0.2, loss_burst=5.0), 1000, seed=3) == \
        _losses(Impairment(loss=0.2, loss_burst=5.0), 1000, seed=3)  # seeded


@pytest.mark.parametrize("dist", ["uniform", "normal"])
def test_jitter_distributions(dist):
    model = DirectionModel(Impairment(delay_ms=100.0, jitter_ms=20.0, jitter_distribution=dist), random.Random(2))
    delays = [model.delay_s() for _ in range(50_000)]
    assert statistics.mean(delays) == pytest.approx(0.100, abs=0.001)
    if dist == "uniform":
        assert 0.080 <= min(delays) and max(delays) <= 0.120
        assert statistics.pstdev(delays) == pytest.approx(0.020 / 3 ** 0.5, rel=0.05)
    else:
        assert statistics.pstdev(delays) == pytest.approx(0.020, rel=0.05)
    no_delay = DirectionModel(Impairment(jitter_ms=50.0), random.Random(2))
    assert min(no_delay.delay_s() for _ in range(1000)) == 0.0  # clipped: never negative


def test_blackout_windows_from_boot_and_from_offboard_entry():
    link = ImpairedLink(1, LinkImpairment(), [Blackout(1, 2.0, 1.0, "boot"), Blackout(1, 0.5, 0.5)], 0, boot_s=100.0)
    assert [link.blacked_out(t) for t in (101.9, 102.0, 102.99, 103.0)] == [False, True, True, False]
    assert not link.blacked_out(110.2)  # the offboard window has not been placed: never in offboard
    link.note_offboard(110.0)
    link.note_offboard(120.0)  # re-entry: the first entry counts
    assert [link.blacked_out(t) for t in (110.4, 110.5, 110.9, 111.0, 120.7)] == [False, True, True, False, False]
    assert link.admit(UP, 110.6, fanout=2) == () and link.admit(DOWN, 110.6) == ()
    assert link.admit(UP, 111.0) == (0.0,)
    assert link.stats()["up"] == {"dropped": 2, "dropped_blackout": 2, "duplicated": 0, "delayed": 0}


def test_impairment_values_are_validated_naming_the_field():
    for kwargs, field in [({"loss": 1.5}, "loss"), ({"loss": -0.1}, "loss"), ({"duplicate": 2}, "duplicate"),
                          ({"delay_ms": -1}, "delay_ms"), ({"jitter_ms": float("inf")}, "jitter_ms"),
                          ({"loss": 0.5, "loss_burst": 0.5}, "loss_burst"),
                          ({"loss": 0.9, "loss_burst": 3}, "loss_burst"),  # needs bursts of >= 9
                          ({"loss_burst": 3}, "loss_burst"), ({"jitter_distribution": "pareto"}, "jitter_distribution")]:
        with pytest.raises(ConfigError) as err:
            Impairment(**kwargs)
        assert err.value.field == field and str(err.value).startswith(field), kwargs


# ---- real sockets ----------------------------------------------------------------------


def test_loss_fraction_up_and_down_with_a_fixed_seed(make_sim, make_client):
    sim = make_sim(1, link=LinkImpairment.of(Impairment(loss=0.25)), link_seed=7, rates_hz=FAST)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    # down: 3000 setpoints, a quarter never reach the vehicle
    sent = _send_setpoints(client, to, 3000, sim=sim)
    accepted = sim.counters(1)["setpoints_accepted"]
    assert 1 - accepted / len(sent) == pytest.approx(0.25, abs=0.03)
    assert sim.link_stats(1)["down"]["dropped"] == len(sent) - accepted  # each loss counted
    # up: the gaps in the sequence numbers of what arrives
    client.drain()
    got = _collect(client.sock, 3.0)
    offered, bursts = _runs([seq for _, _, seq, _, _ in got])
    assert offered > 1000
    assert sum(bursts) / offered == pytest.approx(0.25, abs=0.04)


def test_gilbert_elliott_bursts_are_longer_at_the_same_mean_loss(make_sim, make_client):
    sim = make_sim(2, vehicle_links={1: LinkImpairment.of(Impairment(loss=0.2), "up"),
                                     2: LinkImpairment.of(Impairment(loss=0.2, loss_burst=6.0), "up")},
                   link_seed=3, rates_hz=FAST)
    clients = [make_client(port=sim.config.base_port + i) for i in range(2)]
    time.sleep(0.2)
    for c in clients:
        c.drain()
    seqs = [[], []]
    end = time.monotonic() + 3.5
    while time.monotonic() < end:  # both sockets, so neither buffer overflows
        for k, c in enumerate(clients):
            seqs[k] += [seq for _, _, seq, _, _ in _collect(c.sock, 0.05)]
    (n1, b1), (n2, b2) = _runs(seqs[0]), _runs(seqs[1])
    assert n1 > 1000 and n2 > 1000
    assert sum(b1) / n1 == pytest.approx(0.2, abs=0.04)
    assert sum(b2) / n2 == pytest.approx(0.2, abs=0.08)  # bursts: fewer independent events
    assert statistics.mean(b1) < 1.6  # independent: mostly single losses (mean 1.25)
    assert statistics.mean(b2) > 3.5  # mean burst 6


def test_delay_and_jitter_hold_datagrams_and_reorder_them(make_sim, make_client):
    sim = make_sim(1, link=LinkImpairment.of(Impairment(delay_ms=80.0, jitter_ms=20.0), "up"), rates_hz=FAST)
    client = make_client(port=sim.config.base_port)
    client.drain()
    got = _collect(client.sock, 2.5)
    boot = sim.boot_time_s
    # the state a LOCAL_POSITION_NED reports is at most a physics step older than its send
    delays = [t - boot - struct.unpack_from("<I", p.ljust(4, b"\0"))[0] / 1000.0
              for t, _, _, msgid, p in got if msgid == LPN]
    assert len(delays) > 150
    assert min(delays) > 0.060 - 0.002  # 80 - 20 ms, less the ms truncation of time_boot_ms
    assert statistics.median(delays) == pytest.approx(0.085, abs=0.02)
    assert max(delays) < 0.100 + 0.012 + 0.1  # + a step + a busy machine
    seqs = [seq for _, _, seq, _, _ in got]
    inversions = sum(1 for a, b in zip(seqs, seqs[1:]) if 128 < (b - a) % 256)
    assert inversions > 20, "jitter of 20 ms at ~600 datagrams/s must reorder"
    assert sim.link_stats(1)["up"]["delayed"] >= len(got)
    assert sim.link_stats(1)["down"] == {"dropped": 0, "dropped_blackout": 0, "duplicated": 0, "delayed": 0}


def test_duplication_and_independent_directions(make_sim, make_client):
    link = LinkImpairment(up=Impairment(duplicate=0.3), down=Impairment(delay_ms=100.0, loss=0.3))
    sim = make_sim(1, link=link, rates_hz=FAST, link_seed=5)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    client.drain()
    sent = []
    got = []
    for _ in range(40):  # 20 Hz setpoints for 2 s, receiving in between
        client.send(client.setpoint_msg(1), to)
        sent.append(time.monotonic())
        got += _collect(client.sock, 0.05)
    got += _collect(client.sock, 0.3)
    # up: nothing lost, nothing delayed, about 30% delivered twice (back to back)
    seqs = [seq for _, _, seq, _, _ in got]
    repeats = sum(1 for a, b in zip(seqs, seqs[1:]) if a == b)
    offered, bursts = _runs([s for k, s in enumerate(seqs) if k == 0 or s != seqs[k - 1]])
    assert offered > 800 and bursts == []
    assert repeats / offered == pytest.approx(0.3, abs=0.06)
    # down: every setpoint accepted 100 ms after one was sent; about 30% lost
    arrivals = sim.setpoint_times(1)
    assert 0.5 <= len(arrivals) / len(sent) <= 0.9
    for a in arrivals:
        assert any(0.0995 <= a - s <= 0.100 + 0.1 for s in sent), a
    stats = sim.link_stats(1)
    assert stats["up"]["dropped"] == 0 and stats["up"]["delayed"] == 0 and stats["up"]["duplicated"] > 0
    assert stats["down"]["duplicated"] == 0 and stats["down"]["dropped"] == len(sent) - len(arrivals)


def test_blackout_after_offboard_entry_drops_everything_in_its_window_and_nothing_after(make_sim, make_client):
    sim = make_sim(2, blackouts=(Blackout(1, start_s=0.5, duration_s=1.0),), offboard_loss_timeout_s=5.0)
    client = make_client(port=sim.config.base_port)
    to = sim.local_address(1)
    client.stream_setpoints(to, 1, 0.5)
    assert client.command(to, 1, 176, 129, 6, 0) == 0  # offboard: the window opens 0.5 s later
    assert sim.vehicle_state(1).mode is FlightMode.OFFBOARD
    entered = sim.links[0].offboard_since
    start, end = entered + 0.5, entered + 1.5
    sent = []
    while time.monotonic() < end + 0.8:
        client.send(client.setpoint_msg(1), to)
        sent.append(time.monotonic())
        time.sleep(0.02)
    got = _collect(client.sock, 0.1)  # what queued meanwhile (the receive buffer holds it all)
    arrivals = sim.setpoint_times(1)
    assert not [a for a in arrivals if start <= a < end], "a setpoint reached the vehicle in its blackout"
    sent_after = [s for s in sent if s > end + 0.005]
    assert len([a for a in arrivals if a > end + 0.005]) >= len(sent_after) > 30  # nothing lost after
    states = [sim.boot_time_s + struct.unpack_from("<I", p.ljust(4, b"\0"))[0] / 1000.0
              for _, sysid, _, msgid, p in got if msgid == LPN and sysid == 1]
    assert not [t for t in states if start <= t < end - 0.03], "telemetry left in the blackout"
    assert len([t for t in states if t >= end]) > 15  # resumed at 30 Hz
    stats = sim.link_stats(1)
    assert stats["up"]["dropped_blackout"] > 30 and stats["down"]["dropped_blackout"] > 30
    assert stats["up"]["dropped"] == stats["up"]["dropped_blackout"]  # no other loss
    assert sim.link_stats(2)["up"]["dropped"] == 0  # one vehicle's blackout only


# ---- the command line ------------------------------------------------------------------


def _columba() -> list[str]:
    return [sys.executable, "-c", "from columba.gcs.cli import main; main()"]


@pytest.mark.parametrize("args, option", [
    (["--loss", "1.5"], "--loss"),
    (["--loss", "x"], "--loss"),
    (["--loss-burst", "3"], "--loss-burst"),
    (["--loss", "0.9", "--loss-burst", "2"], "--loss-burst"),
    (["--loss", "0.1", "--loss-burst", "0.5"], "--loss-burst"),
    (["--delay-ms", "-5"], "--delay-ms"),
    (["--jitter-ms", "inf"], "--jitter-ms"),
    (["--duplicate", "1.1"], "--duplicate"),
    (["--blackout", "1@2"], "--blackout"),
    (["--blackout", "1@2+0"], "--blackout"),
    (["-n", "2", "--blackout", "3@2+1"], "--blackout"),
    (["--impair-direction", "sideways"], "--impair-direction"),
    (["-n", "4", "--loss", "0.1", "--impair-sysids", "2-9"], "--impair-sysids"),
    (["-n", "4", "--loss", "0.1", "--impair-sysids", "a,b"], "--impair-sysids"),
    (["-n", "4", "--impair-sysids", "1-2"], "--impair-sysids"),  # nothing to impair
    (["--link-seed", "-1"], "--link-seed"),
])
def test_cli_rejects_bad_link_options_with_exit_2_naming_the_option(args, option):
    from click.testing import CliRunner

    from columba.gcs.commands.sim import command

    result = CliRunner().invoke(command, ["spawn", *args])  # in-process: nothing is opened before the checks
    assert result.exit_code == 2, result.output
    assert option in result.stderr, result.stderr


def test_cli_bad_link_option_as_a_user_sees_it():
    proc = subprocess.run([*_columba(), "sim", "spawn", "--loss", "0.9", "--loss-burst", "2"], capture_output=True,
                          text=True, timeout=30, env={**os.environ, "COLUMBA_LOG": "plain"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "columba: error: --loss-burst: a mean loss of 0.9 needs a mean burst of at least 9 datagrams, got 2"]


def test_cli_link_options_reach_the_vehicles_and_the_stats_file(tmp_path, free_ports, make_client):
    import json
    import signal

    base = free_ports(3)
    stats = tmp_path / "stats.json"
    proc = subprocess.Popen(
        [*_columba(), "sim", "spawn", "-n", "3", "--base-port", str(base), "--gcs-port", "0",
         "--loss", "0.5", "--impair-direction", "down", "--impair-sysids", "2-3", "--link-seed", "4",
         "--blackout", "1@boot:0+60", "--stats-file", str(stats)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "ready" in line and "impaired links" in line, (line, proc.stderr.read() if not line else "")
        clients = [make_client(port=base + i) for i in range(3)]
        assert clients[0].wait("HEARTBEAT", 1.0) is None  # vehicle 1 blacked out from the start
        hb = clients[1].wait("HEARTBEAT", 3.0)  # vehicle 2's up link is not impaired
        assert hb is not None and hb.get_srcSystem() == 2
        for _ in range(200):
            clients[1].send(clients[1].setpoint_msg(2), hb._source_addr)
            time.sleep(0.002)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    data = json.loads(stats.read_text())
    v1, v2, v3 = (data["vehicles"][k]["link"] for k in "123")
    assert v1["up"]["dropped_blackout"] > 0 and v1["up"]["dropped"] == v1["up"]["dropped_blackout"]
    assert v2["up"]["dropped"] == 0 and 60 <= v2["down"]["dropped"] <= 140  # half of 200 setpoints
    assert data["vehicles"]["2"]["setpoints"] + v2["down"]["dropped"] == 200
    assert v3["up"]["dropped"] == 0
    assert data["link"]["down"]["dropped"] == sum(v["down"]["dropped"] for v in (v1, v2, v3))
