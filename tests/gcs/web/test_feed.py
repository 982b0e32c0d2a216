"""The web view's feed (pure): the frame shows every vehicle where the monitor has it, with
its state, and the monitor's own safety figures; the scene is sent once per change and
keeps older plan versions; link quality counts the MAVLink sequence-number gaps."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from columba.gcs.daemon.monitor import SafetyMonitor
from columba.gcs.mavlink.modes import FlightMode
from columba.gcs.web.feed import FINISHED, HOLDING, KNOWN, LOST, MODE_NAMES, ARMED, Feed, LinkMeter, separation_now
from columba.planner.tube import Tube

TOML = 'id = "m"\n[environment]\nbounds = [-5.0, 45.0, -20.0, 20.0]\n'


def _tube(length: float = 40.0, radius: float = 3.0) -> Tube:
    return Tube.from_dict({"centerline": [[0.0, 0.0], [length, 0.0]], "radius": [radius, radius],
                           "length_m": length, "min_radius_m": radius})


def _plan(version: int, sysids: list[int], tube: Tube) -> SimpleNamespace:
    return SimpleNamespace(version=version, altitude_m=5.0, controller=SimpleNamespace(r_p=0.25),
                           vehicles=[SimpleNamespace(sysid=i, level=0 if i == 1 else 1) for i in sysids],
                           tube=SimpleNamespace(to_tube=lambda: tube))


class Source:
    """A daemon's live() without the daemon: one monitor fed plane positions."""

    def __init__(self, n: int, *, version: int = 1) -> None:
        self.tube = _tube()
        self.sysids = list(range(1, n + 1))
        self.monitor = SafetyMonitor(self.tube, r_p=0.25, sysids=self.sysids)
        self.version = version
        self.lost: frozenset[int] = frozenset()
        self.heartbeats: dict[int, tuple[int, int]] = {}
        self.phase = "flying"
        self.wall = 1000.0
        self.store = None

    def put(self, sysid: int, x: float, y: float, vx: float = 0.0, vy: float = 0.0, stamp: float | None = None) -> None:
        # the monitor takes NED about the vehicle's origin; without a book that is the plane's
        self.monitor.observe(sysid, self.wall if stamp is None else stamp, y, x, -5.0, vy, vx)

    def live(self) -> SimpleNamespace:
        self.monitor.evaluate(self.wall)
        return SimpleNamespace(mission_id="m", name="test", phase=self.phase, plan=_plan(self.version, self.sysids, self.tube),
                               tube=self.tube, monitor=self.monitor, toml=TOML, lost=self.lost,
                               heartbeats=self.heartbeats, geofence_breaches=2, elapsed_s=3.5, wall=self.wall)


def test_frame_has_every_vehicle_where_the_monitor_has_it_and_its_state() -> None:
    src = Source(4)
    src.monitor.activate()
    src.put(1, 1.234, 0.5, vx=1.5, vy=-0.25)
    src.put(2, 2.0, -0.5)
    src.put(3, 41.0, 0.0)  # past the finishing line
    src.lost = frozenset({2})
    offboard = FlightMode.OFFBOARD.custom_mode
    src.heartbeats = {1: (128 | 1, offboard), 2: (1, offboard), 3: (129, FlightMode.HOLD.custom_mode)}
    scene, frame = Feed(src).update()
    f = json.loads(frame)
    assert scene is not None and json.loads(scene)["vehicles"] == [
        {"sysid": i, "label": str(i), "level": 0 if i == 1 else 1} for i in (1, 2, 3, 4)]
    tracks = src.monitor.tracks
    for k, sysid in enumerate((1, 2, 3)):
        assert abs(f["x"][k] / 100 - tracks[sysid].xy[0]) <= 0.005 and abs(f["y"][k] / 100 - tracks[sysid].xy[1]) <= 0.005
    assert f["x"][3] is None and f["f"][3] == 0  # never heard: not drawn
    assert (f["vx"][0], f["vy"][0], f["z"][0]) == (150, -25, 500)
    assert f["f"][0] == KNOWN | ARMED
    assert f["f"][1] == KNOWN | LOST
    assert f["f"][2] == KNOWN | ARMED | HOLDING | FINISHED
    assert MODE_NAMES[f["m"][0]] == "OFFBOARD" and MODE_NAMES[f["m"][2]] == "HOLD" and f["m"][3] == -1
    assert f["p"][0] == round(1000 * 1.234 / 40.0) and f["p"][2] == 1000
    metrics = src.monitor.metrics()
    for key in ("min_separation_m", "conflicts", "tube_exits", "disc_exits", "obstacle_contacts",
                "min_boundary_clearance_m", "finished", "count"):
        assert f["safety"][key] == metrics[key], key
    assert f["safety"]["geofence_breaches"] == 2
    assert f["safety"]["separation_now_m"] == pytest.approx(math.dist((1.234, 0.5), (2.0, -0.5)), abs=1e-4)
    assert (f["version"], f["phase"], f["elapsed_s"]) == (1, "flying", 3.5)


def test_age_of_the_last_telemetry() -> None:
    src = Source(2)
    src.put(1, 1.0, 0.0, stamp=src.wall - 0.25)
    f = json.loads(Feed(src).update()[1])
    assert f["age"] == [250, -1]


def test_a_frame_for_250_vehicles_is_compact() -> None:
    src = Source(250)
    rng = np.random.default_rng(1)
    for i in src.sysids:
        x, y = rng.uniform(0, 40), rng.uniform(-3, 3)
        src.put(i, x, y, vx=rng.uniform(-3, 3), vy=rng.uniform(-3, 3))
    src.heartbeats = {i: (129, FlightMode.OFFBOARD.custom_mode) for i in src.sysids}
    feed = Feed(src, LinkMeter())
    scene, frame = feed.update()
    assert len(frame) < 14_000, len(frame)  # about 50 bytes per vehicle
    assert "tubes" in json.loads(scene) and "tubes" not in frame  # static things once, not per frame


def test_scene_only_on_change_and_older_plan_versions_kept_faded() -> None:
    src = Source(2)
    feed = Feed(src)
    scene, _ = feed.update()
    assert scene is not None
    first = json.loads(scene)
    assert first["bounds"] == [-5.0, 45.0, -20.0, 20.0]
    assert [(t["version"], t["active"]) for t in first["tubes"]] == [(1, True)]
    assert feed.update()[0] is None  # unchanged: frames only
    src.version = 2
    src.tube = _tube(30.0, 2.0)  # the replanned tube
    scene, frame = feed.update()
    second = json.loads(scene)
    assert [(t["version"], t["active"]) for t in second["tubes"]] == [(2, True), (1, False)]
    assert second["tubes"][0]["right"][-1] == [30.0, -2.0] and second["tubes"][1]["right"][-1] == [40.0, -3.0]
    assert json.loads(frame)["version"] == 2


def test_older_versions_come_from_the_store_when_this_feed_did_not_see_them() -> None:
    src = Source(2, version=3)
    old = _tube(20.0, 1.5).to_dict()
    plans = {1: SimpleNamespace(plan={"tube": old}), 2: None}
    src.store = SimpleNamespace(plan=lambda mission_id, version: plans.get(version))
    tubes = json.loads(Feed(src).update()[0])["tubes"]
    assert [(t["version"], t["active"]) for t in tubes] == [(3, True), (1, False)]


def test_min_separation_history_while_flying() -> None:
    src = Source(2)
    src.put(1, 1.0, 0.0)
    src.put(2, 2.0, 0.0)
    feed = Feed(src)
    for k in range(5):
        src.wall += 0.5
        feed.update()
    assert len(feed.history) == 5 and all(s == pytest.approx(1.0) for _, s in feed.history)
    src.phase = "planned"
    src.wall += 0.5
    feed.update()
    assert len(feed.history) == 5  # plotted only in flight
    assert json.loads(feed.update()[1])["type"] == "frame"


def test_separation_now_is_the_closest_pair() -> None:
    pts = np.array([[0.0, 0.0, 5.0], [3.0, 0.0, 5.0], [3.0, 0.4, 5.0]])
    assert separation_now(pts) == pytest.approx(0.4)
    assert separation_now(pts[:1]) is None


def _frame(seq: int, sysid: int = 7, v2: bool = True) -> bytes:
    # only the header bytes the meter reads matter here
    return bytes([0xFD, 9, 0, 0, seq, sysid, 1, 0, 0, 0]) if v2 else bytes([0xFE, 9, seq, sysid, 1, 0])


def test_link_meter_counts_sequence_gaps_and_passes_every_frame_on() -> None:
    recorded: list[int] = []
    clock = [0.0]
    meter = LinkMeter(SimpleNamespace(record=lambda s, f, t: recorded.append(f[4]), close=lambda: None),
                      clock=lambda: clock[0])
    meter.sample()
    for seq in [250, 251, 252, 253, 254, 255, 0, 1, 3, 4]:  # wraps at 255; 2 lost
        meter.record(7, _frame(seq), 0.0)
    meter.record(7, _frame(3), 0.0)  # a duplicate (a step back): not a loss
    clock[0] = 1.0
    quality, rate = meter.sample()[7]
    assert meter.lost[7] == 1 and meter.received[7] == 11
    assert quality == pytest.approx(11 / 12) and rate == pytest.approx(11.0)
    assert len(recorded) == 11  # the tlogs get every frame
    meter.record(8, _frame(9, sysid=8, v2=False), 0.0)
    meter.record(8, _frame(10, sysid=8, v2=False), 0.0)
    assert meter.lost[8] == 0 and meter.received[8] == 2
