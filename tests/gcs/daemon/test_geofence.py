"""The daemon's geofence: the tube polygon covers every good flight and nothing much
beyond the tube; the upload reaches real simulated vehicles over UDP, with retries, and
a vehicle that refuses or never answers is named.
"""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from columba.gcs.daemon import geofence as dgf
from columba.gcs.daemon.compile import compile_mission, read_mission
from columba.gcs.harness import free_udp_block
from columba.planner.mission.frames import DEFAULT_ANCHOR, Geodetic, Projection
from columba.vehicle_sim import fence as sgf
from columba.vehicle_sim.config import Impairment, LinkImpairment, SimConfig
from columba.vehicle_sim.server import SimServer

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module", params=["sine_tube.toml", "paper_table2.toml"])
def compiled(request):
    text = (CONFIGS / request.param).read_text()
    mission = read_mission(text, request.param)
    return mission, compile_mission(mission, request.param, issued_at=0.0).plan


def _as_vehicle_fence(items, anchor):
    """The uploaded items as the simulator (PX4's rules) enforces them, in plane (x, y)."""
    proj = Projection(Geodetic(*anchor) if anchor is not None else DEFAULT_ANCHOR)
    stored = [sgf.FenceItem(k, 5, it.command, it.param1, 0, 0, 0, it.lat_e7 / 1e7, it.lon_e7 / 1e7, 0)
              for k, it in enumerate(items)]

    def to_plane(lat, lon):  # local NE through the same anchor, then NE -> plane (x = east, y = north)
        n, e, _ = proj.to_ned(lat, lon)
        return e, n

    return sgf.Geofence.build(stored, to_plane)


def test_fence_covers_the_start_grid_the_tube_and_the_run_out_and_not_beyond(compiled):
    mission, plan = compiled
    items = dgf.plan_fence(plan, mission.environment.bounds)
    assert len(items) <= 256, "within the vehicle's fence capacity"
    fence = _as_vehicle_fence(items, plan.anchor)
    assert len(fence.areas) == 2  # the tube (with its apron) and the grown bounds
    tube = plan.tube.to_tube()

    for v in plan.vehicles:  # where each vehicle arms, takes off and starts
        assert fence.clearance_m(*v.start_xy) > 0.1, v
    # anywhere a vehicle's centre can be in the tube (its disc inside the wall), with room
    left, right = tube.boundaries()
    for w in np.linspace(0.0, 1.0, 41)[1:-1]:
        for p in (left + w * (right - left))[::10]:
            proj = tube.project(p[None, :])
            if proj.boundary_distance[0] >= 0.2 or -1.0 < proj.along[0] < 0.0:  # also just behind the start
                assert fence.contains(*p), p
    # the run-out: past the finishing line along the final tangent, and a little aside
    t = tube.tangent_at(tube.length).reshape(2)
    t = t / np.linalg.norm(t)
    n = np.array([-t[1], t[0]])
    run_out = plan.controller.exit_distance_m
    for along in np.linspace(0.0, run_out + 1.0, 9):
        for side in (-1.0, 0.0, 1.0):
            p = tube.end + along * t + side * float(tube.radius[-1]) * n
            assert fence.contains(*p), (along, side)
    # 0.3 m outside the wall before the finish is a breach
    outward = tube.normal * 0.3
    for p in np.vstack([(left + outward)[5:-40:25], (right - outward)[5:-40:25]]):
        assert not fence.contains(*p), p


@pytest.mark.timeout(120)
def test_a_good_flight_never_leaves_the_fence(compiled):
    """The offline swarm (the same law the agents fly) from the plan's start grid to the
    end of the passage, every vehicle at every sample: inside both polygons, with room
    (Table 2's swarm spreads 6.6 m past its finishing line before the last is through)."""
    from columba.planner.swarm.simulation import simulate

    mission, plan = compiled
    fence = _as_vehicle_fence(dgf.plan_fence(plan, mission.environment.bounds), plan.anchor)
    run = simulate(mission, tube=plan.tube.to_tube(), start=np.array([v.start_xy for v in plan.vehicles]),
                   ids=[v.sysid for v in plan.vehicles], time_limit_s=120.0)
    assert run.completed
    worst = min(fence.clearance_m(*p) for p in run.positions[::2].reshape(-1, 2))
    assert worst > 0.1, worst


@pytest.mark.timeout(60)
def test_upload_reaches_every_vehicle_and_survives_loss():
    """Vehicle 3 loses a quarter of its datagrams each way; 4 never answers; 5 was never heard."""
    base = free_udp_block(3)
    cfg = SimConfig(count=3, base_port=base, gcs_port=None,
                    vehicle_links={3: LinkImpairment.of(Impairment(loss=0.25))}, link_seed=7)
    with SimServer(cfg) as sim:
        proj = Projection(Geodetic(*cfg.origin))
        square = np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]])
        items = []
        for x, y in square:
            lat, lon, _ = proj.to_geodetic(y, x)
            items.append(dgf.FenceItem(5001, 4.0, round(lat * 1e7), round(lon * 1e7)))
        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # an address that never answers
        silent.bind(("127.0.0.1", 0))
        try:
            uploader = dgf.FenceUploader(timeout_s=4.0)
            addresses = {i: sim.local_address(i) for i in (1, 2, 3)}
            addresses[4] = silent.getsockname()
            addresses[5] = None
            out = uploader.upload_all(addresses, items)
        finally:
            silent.close()
        for sysid in (1, 2, 3):
            assert out[sysid].ok, out[sysid]
            assert sim.fence_status(sysid)["areas"] == 1
            stored = [(round(i.lat_deg * 1e7), round(i.lon_deg * 1e7)) for i in sim.fence_items(sysid)]
            assert stored == [(i.lat_e7, i.lon_e7) for i in items]  # degE7, exactly
        assert not out[4].ok and out[4].error == "no answer" and out[4].seconds <= 4.5
        assert not out[5].ok and "not heard" in out[5].error

        too_many = items * 65  # 260 items: over the vehicle's capacity
        refused = uploader.upload(1, sim.local_address(1), too_many)
        assert not refused.ok and refused.error == "refused: MISSION_ACK NO_SPACE"
        assert sim.fence_status(1)["areas"] == 1, "a refused upload keeps the fence"


def test_upload_under_delay_and_jitter_reaches_every_vehicle():
    """80 +/- 40 ms each way (normal jitter, so datagrams overtake each other), 25 items, as
    the Table 2 fence: every vehicle accepts it.  A fixed 0.1 s re-send sent every item
    twice here, and a late duplicate answered by PX4's "No transfer" MISSION_ACK ERROR
    was taken as a refusal (the Table 2 delay flight's start was refused for it)."""
    n = 8
    base = free_udp_block(n)
    jittery = LinkImpairment.of(Impairment(delay_ms=80.0, jitter_ms=40.0, jitter_distribution="normal"))
    cfg = SimConfig(count=n, base_port=base, gcs_port=None, link=jittery, link_seed=3)
    with SimServer(cfg) as sim:
        proj = Projection(Geodetic(*cfg.origin))
        angles = np.linspace(0.0, 2.0 * np.pi, 25, endpoint=False)
        items = []
        for a in angles:
            lat, lon, _ = proj.to_geodetic(30.0 * np.sin(a), 30.0 * np.cos(a))
            items.append(dgf.FenceItem(5001, 25.0, round(lat * 1e7), round(lon * 1e7)))
        out = dgf.FenceUploader().upload_all({i: sim.local_address(i) for i in range(1, n + 1)}, items)
        for sysid in range(1, n + 1):
            assert out[sysid].ok, out[sysid]
            assert out[sysid].attempts == 1, out[sysid]
            assert len(sim.fence_items(sysid)) == 25


def test_fence_book_counts_breaches_from_sys_status():
    class Status:
        def __init__(self, present, health):
            self.onboard_control_sensors_present = present
            self.onboard_control_sensors_health = health

    bit = dgf.MAV_SYS_STATUS_GEOFENCE
    book = dgf.FenceBook()
    for present, health in [(0, 0), (bit, bit), (bit, 0), (bit, 0), (bit, bit), (bit, 0)]:
        book.observe_sys_status(2, Status(present, health))
    book.observe_sys_status(3, Status(bit, bit))
    report = book.report()
    assert report["breaches"] == 2 and report["breaches_by_vehicle"] == {"2": 2}
    assert report["breached_now"] == [2]


def _fake_daemon(plan, mission, text, addresses):
    import threading
    from types import SimpleNamespace

    return SimpleNamespace(
        _lock=threading.RLock(), fence=dgf.FenceBook(), config=SimpleNamespace(mavlink=SimpleNamespace(bind="127.0.0.1")),
        _active=SimpleNamespace(id=mission.id, phase="planned", plan=plan,
                                record=SimpleNamespace(id=mission.id, toml=text), sysids=sorted(addresses)),
        vehicles=SimpleNamespace(address_of=addresses.get, signing_key=None),
    )


class _SysStatus:
    def __init__(self, present=0, health=0):
        self.onboard_control_sensors_present = present
        self.onboard_control_sensors_health = health


@pytest.mark.timeout(60)
def test_heard_vehicles_are_fenced_in_the_background_and_the_start_gate_checks_them(monkeypatch):
    import functools

    text = (CONFIGS / "sine_tube.toml").read_text()
    mission = read_mission(text, "sine_tube.toml")
    plan = compile_mission(mission, "sine_tube.toml", issued_at=0.0).plan
    monkeypatch.setattr(dgf, "FenceUploader", functools.partial(dgf.FenceUploader, timeout_s=1.5))

    # nobody heard on MAVLink (an agents-only setup): the start goes on, the status says why
    idle = _fake_daemon(plan, mission, text, {1: None, 2: None})
    assert dgf.start_gate(idle, None) is None
    assert idle.fence.report()["uploaded"] is False

    with SimServer(SimConfig(count=2, base_port=free_udp_block(2), gcs_port=None)) as sim:
        addresses = {1: sim.local_address(1), 2: None}
        daemon = _fake_daemon(plan, mission, text, addresses)
        daemon.fence.observe_sys_status(1, _SysStatus(), daemon)  # vehicle 1 heard: fenced at once
        daemon.fence.wait(5.0)
        assert daemon.fence.report()["vehicles"]["1"]["ok"] and sim.fence_status(1)["areas"] == 2
        assert sim.fence_status(2)["areas"] == 0
        refused = dgf.start_gate(daemon, None)  # vehicle 2 not heard while 1 is
        assert refused == {"ok": False, "command": "start", "mission_id": mission.id, "phase": "planned",
                           "error": "geofence not on every vehicle: vehicle 2: not heard on MAVLink"}
        addresses[2] = sim.local_address(2)
        assert dgf.start_gate(daemon, mission.id) is None  # the gate fences vehicle 2 itself
        assert sim.fence_status(2)["areas"] == 2  # both polygons kept (home inside)
        assert daemon.fence.report()["uploaded"]

        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a vehicle that never answers
        silent.bind(("127.0.0.1", 0))
        try:
            other = _fake_daemon(plan, mission, text, {1: sim.local_address(1), 2: silent.getsockname()})
            refused = dgf.start_gate(other, None)
        finally:
            silent.close()
    assert refused is not None and refused["error"] == "geofence not on every vehicle: vehicle 2: no answer", refused
    daemon._active.phase = "holding"  # a resume after hold uploads nothing
    assert dgf.start_gate(daemon, None) is None


@pytest.mark.timeout(60)
def test_a_vehicle_still_answering_its_upload_does_not_hold_the_start():
    """50 ms each way: the sine tube's 50 items take 5 s, past the start gate's 3 s."""
    text = (CONFIGS / "sine_tube.toml").read_text()
    mission = read_mission(text, "sine_tube.toml")
    plan = compile_mission(mission, "sine_tube.toml", issued_at=0.0).plan
    slow = LinkImpairment.of(Impairment(delay_ms=50.0))
    with SimServer(SimConfig(count=1, base_port=free_udp_block(1), gcs_port=None, link=slow)) as sim:
        daemon = _fake_daemon(plan, mission, text, {1: sim.local_address(1)})
        assert dgf.start_gate(daemon, None) is None
        during = daemon.fence.report()
        assert "1" in during["in_progress"] and not during["uploaded"], during
        daemon.fence.wait(10.0)
        after = daemon.fence.report()
        assert after["uploaded"] and after["vehicles"]["1"]["ok"] and after["in_progress"] == {}, after
        assert sim.fence_status(1)["areas"] == 2
