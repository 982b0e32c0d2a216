"""What the web view is sent: a scene per change, a compact frame per update (pure).

The source is the daemon's own MAVLink monitor (the vehicles' telemetry mapped into the
mission plane, :mod:`columba.gcs.daemon.monitor`), never the agents' Zenoh states.  The
daemon hands it over as a :class:`~columba.gcs.daemon.service.LiveView` (``source.live()``).

Two JSON messages, both ``{"type": ...}``:

* ``scene``, sent on connect and whenever the mission, its plan version or its obstacles
  change: ``mission_id``, ``name``, ``version``, ``bounds`` [xmin, xmax, ymin, ymax],
  ``obstacles`` (``discs`` [[x, y, r]], ``polygons`` [[[x, y], ...]]), ``tubes`` (the
  active plan's and up to :data:`OLD_VERSIONS` older versions of the same mission, each
  ``version``, ``active``, ``left`` / ``right`` boundary polylines [m, cm-rounded]),
  ``r_p``, ``conflict_m`` (2 r_p), ``vehicles`` (``sysid``, ``label`` -- ``"17"``, or
  ``"2:17"`` (network 2, sysid 17) in a mission of several MAVLink networks --, hierarchy ``level``, in frame
  order), ``modes`` (PX4 mode names by index) and ``history`` (the min-separation plot so far).
* ``frame``, at the feed rate: ``t`` [Unix s, the daemon's clock], ``version``, ``phase``,
  ``elapsed_s``, the per-vehicle arrays in scene order -- ``x``, ``y``, ``z`` (altitude)
  [cm, null while unknown], ``vx``, ``vy`` [cm/s], ``f`` (flags, :data:`FLAGS`), ``m``
  (mode index, -1 unknown), ``p`` (progress along the tube [per mille]), ``age`` (of the
  last position telemetry [ms], -1 never), ``lq`` (link quality [%], -1 unknown), ``hz``
  (MAVLink frames received per second) -- and ``safety``: the monitor's figures as the
  daemon's status has them (``min_separation_m`` so far, ``conflicts``, ``tube_exits``,
  ``disc_exits``, ``obstacle_contacts``, ``min_boundary_clearance_m``,
  ``min_disc_obstacle_gap_m``, ``finished``, ``count``), ``geofence_breaches``, and
  ``separation_now_m`` (the smallest 3-D distance between two vehicles' latest positions).

About 40 bytes per vehicle: 10 kB a frame at 250 vehicles (``benchmarks/web_view.py``).
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from columba.gcs.mavlink.modes import AutoSubMode, FlightMode, MainMode, encode_custom_mode
from columba.planner.mission.ids import NETWORK_SIZE, label

OLD_VERSIONS = 4  # older plan versions of the mission shown (faded)
MAX_TUBE_POINTS = 600  # per boundary polyline
HISTORY_PERIOD_S = 0.5  # the min-separation plot's sampling
HISTORY_POINTS = 7200  # one hour of it
LINK_WINDOW_S = 2.0  # link quality and rate over this window

# frame flags
KNOWN, LOST, HOLDING, FINISHED, ARMED, NOT_JUDGED = 1, 2, 4, 8, 16, 32
FLAGS = {"known": KNOWN, "lost": LOST, "holding": HOLDING, "finished": FINISHED, "armed": ARMED,
         "not_judged": NOT_JUDGED}
MAV_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED
HOLD_MODE = FlightMode.HOLD.custom_mode

SAFETY_KEYS = ("min_separation_m", "conflicts", "tube_exits", "disc_exits", "obstacle_contacts",
               "min_boundary_clearance_m", "min_disc_boundary_clearance_m", "min_disc_obstacle_gap_m",
               "finished", "count")


def _mode_table() -> tuple[list[str], dict[int, int]]:
    """PX4's mode names (``custom_mode`` -> index into the names)."""
    names, index = [], {}
    for main in MainMode:
        subs = list(AutoSubMode) if main == MainMode.AUTO else [None]
        for sub in subs:
            code = encode_custom_mode(int(main), int(sub) if sub is not None else 0)
            name = main.name if sub is None else {"LOITER": "HOLD"}.get(sub.name, sub.name)
            index[code] = len(names)
            names.append(name)
    return names, index


MODE_NAMES, MODE_INDEX = _mode_table()


def dumps(message: dict[str, Any]) -> str:
    return json.dumps(message, separators=(",", ":"), allow_nan=False)


def _cm(values: np.ndarray) -> list[int | None]:
    """Metres to whole centimetres (None for NaN)."""
    values = np.asarray(values, dtype=float)
    bad = ~np.isfinite(values)
    out = np.round(np.where(bad, 0.0, values) * 100.0).astype(np.int64).tolist()
    if bad.any():
        for k in np.flatnonzero(bad).tolist():
            out[k] = None
    return out


def _ints(values: np.ndarray, scale: float, missing: int = -1) -> list[int]:
    """``values * scale`` rounded, ``missing`` where not finite."""
    values = np.asarray(values, dtype=float) * scale
    return np.where(np.isfinite(values), np.round(np.nan_to_num(values)), missing).astype(np.int64).tolist()


def _polyline(points: np.ndarray) -> list[list[float]]:
    """A boundary polyline, decimated to at most MAX_TUBE_POINTS (ends kept), rounded to cm."""
    n = len(points)
    if n > MAX_TUBE_POINTS:
        keep = np.unique(np.linspace(0, n - 1, MAX_TUBE_POINTS).round().astype(int))
        points = points[keep]
    return np.round(points, 2).tolist()


def tube_outline(tube: Any, version: int, active: bool) -> dict[str, Any]:
    left, right = tube.boundaries()
    return {"version": int(version), "active": bool(active), "left": _polyline(np.asarray(left)),
            "right": _polyline(np.asarray(right))}


def separation_now(points: np.ndarray) -> float | None:
    """The smallest distance between two of ``points`` [m; (N, d)] (None with fewer than two)."""
    if len(points) < 2:
        return None
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=2)
    return round(float(d[:, 1].min()), 4)


class LinkMeter:
    """Each vehicle's MAVLink link quality, as QGroundControl shows it, from the sequence
    numbers of the frames the monitor admits.

    Sits in the monitor listener's recorder slot (an observer of every admitted frame,
    :class:`~columba.gcs.daemon.monitor.MavlinkListener`) and passes each frame on to the
    real recorder (``inner``: the ``.tlog`` files).  A sender numbers its frames 0..255;
    a jump of ``k`` means ``k - 1`` frames lost on the way (a step back of more than
    :data:`REORDER` is taken as a reordered or duplicated frame, not as loss).
    :meth:`sample` gives per vehicle the share of frames received and the frame rate
    over the last :data:`LINK_WINDOW_S`.
    """

    REORDER = 200

    def __init__(self, inner: Any = None, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.inner = inner
        self._clock = clock
        self._seq: dict[int, int] = {}
        self.received: dict[int, int] = {}
        self.lost: dict[int, int] = {}
        self._window: deque[tuple[float, dict[int, int], dict[int, int]]] = deque()

    def record(self, sysid: int, frame: bytes, stamp: float) -> None:
        seq = frame[4] if frame[0] == 0xFD else frame[2]
        last = self._seq.get(sysid)
        self._seq[sysid] = seq
        if last is None:
            self.received[sysid] = 1
            self.lost[sysid] = 0
        else:
            self.received[sysid] += 1
            gap = (seq - last - 1) & 0xFF
            if gap < self.REORDER:
                self.lost[sysid] += gap
        if self.inner is not None:
            self.inner.record(sysid, frame, stamp)

    def close(self) -> None:
        if self.inner is not None:
            self.inner.close()

    def sample(self) -> dict[int, tuple[float, float]]:
        """``{sysid: (quality 0..1, frames per second)}`` over the last window."""
        now = self._clock()
        received, lost = dict(self.received), dict(self.lost)
        self._window.append((now, received, lost))
        while len(self._window) > 2 and now - self._window[1][0] >= LINK_WINDOW_S:
            self._window.popleft()
        t0, rx0, lost0 = self._window[0]
        span = now - t0
        out = {}
        for sysid, rx in received.items():
            got = rx - rx0.get(sysid, 0)
            missed = lost[sysid] - lost0.get(sysid, 0)
            if span <= 0 or got + missed <= 0:
                out[sysid] = (0.0 if span > 0.5 else math.nan, 0.0)
                continue
            out[sysid] = (got / (got + missed), got / span)
        return out


class Feed:
    """Builds the scene and frame messages from ``source`` (the daemon: ``live()``,
    optionally ``store`` for older plan versions) and ``link`` (a :class:`LinkMeter`)."""

    def __init__(self, source: Any, link: LinkMeter | None = None) -> None:
        self.source = source
        self.link = link
        self._scene_key: tuple[Any, ...] | None = None
        self._scene: dict[str, Any] = {"type": "scene", "mission_id": None, "history": []}
        self._outlines: dict[tuple[str, int], dict[str, Any]] = {}
        self.history: deque[tuple[float, float | None]] = deque(maxlen=HISTORY_POINTS)
        self._last_history = -math.inf
        self._link: dict[int, tuple[float, float]] = {}
        self._last_link = -math.inf

    # ------------------------------------------------------------------ scene
    @property
    def scene(self) -> dict[str, Any]:
        """The latest scene message, with the plot's history so far."""
        return {**self._scene, "history": [[t, s] for t, s in self.history]}

    def _scene_of(self, live: Any) -> dict[str, Any]:
        plan, monitor = live.plan, live.monitor
        try:
            bounds = list(tomllib.loads(live.toml)["environment"]["bounds"])
        except (tomllib.TOMLDecodeError, KeyError, TypeError):
            bounds = None
        obstacles = monitor.obstacles
        discs, polygons = [], []
        if obstacles is not None:
            discs = [[round(float(c[0]), 3), round(float(c[1]), 3), round(float(r), 3)]
                     for c, r in zip(obstacles.centers, obstacles.radii)]
            polygons = [np.round(p, 3).tolist() for p in obstacles.polygons]
        tubes = [self._outline(live.mission_id, plan.version, live.tube)]
        for version in range(plan.version - 1, max(0, plan.version - 1 - OLD_VERSIONS), -1):
            old = self._old_outline(live.mission_id, version)
            if old is not None:
                tubes.append(old)
        levels = {v.sysid: v.level for v in plan.vehicles}
        count, size = max(monitor.tracks, default=0), getattr(live, "network_size", NETWORK_SIZE)
        return {
            "type": "scene", "mission_id": live.mission_id, "name": live.name, "version": plan.version,
            "bounds": bounds, "obstacles": {"discs": discs, "polygons": polygons},
            "tubes": [{**t, "active": t["version"] == plan.version} for t in tubes],
            "r_p": plan.controller.r_p, "conflict_m": 2.0 * plan.controller.r_p,
            "altitude_m": plan.altitude_m, "tube_length_m": round(live.tube.length, 3),
            "vehicles": [{"sysid": i, "label": label(i, count, size), "level": levels.get(i, 0)}
                         for i in monitor.tracks],
            "modes": MODE_NAMES,
        }

    def _outline(self, mission_id: str, version: int, tube: Any) -> dict[str, Any]:
        key = (mission_id, version)
        if key not in self._outlines:
            self._outlines[key] = tube_outline(tube, version, True)
        return self._outlines[key]

    def _old_outline(self, mission_id: str, version: int) -> dict[str, Any] | None:
        """An older plan version's tube: seen by this feed, else from the daemon's store."""
        key = (mission_id, version)
        if key in self._outlines:
            return self._outlines[key]
        store = getattr(self.source, "store", None)
        try:
            record = store.plan(mission_id, version) if store is not None else None
        except Exception:  # a stopped store: nothing older to show
            record = None
        if record is None:
            return None
        from columba.planner.tube import Tube

        self._outlines[key] = tube_outline(Tube.from_dict(record.plan["tube"]), version, False)
        return self._outlines[key]

    # ------------------------------------------------------------------ frames
    def update(self) -> tuple[str | None, str]:
        """One update: (the new scene message if it changed, else None; the frame message)."""
        live = self.source.live()
        scene_msg = None
        if live is None:
            key: tuple[Any, ...] = (None,)
            if key != self._scene_key:
                self._scene_key = key
                self._scene = {"type": "scene", "mission_id": None}
                self.history.clear()
                scene_msg = dumps(self.scene)
            return scene_msg, dumps({"type": "frame", "t": round(time.time(), 3), "version": None, "phase": "idle"})
        key = (live.mission_id, live.plan.version, id(live.monitor.obstacles), id(live.monitor))
        if key != self._scene_key:
            if self._scene_key is None or self._scene_key[0] != live.mission_id:
                self.history.clear()
            self._scene_key = key
            self._scene = self._scene_of(live)
            scene_msg = dumps(self.scene)
        return scene_msg, dumps(self.frame(live))

    def frame(self, live: Any) -> dict[str, Any]:
        """The frame message of one :class:`~columba.gcs.daemon.service.LiveView`."""
        monitor, wall = live.monitor, live.wall
        tracks = list(monitor.tracks.values())
        passed = dict(zip(monitor.passage.ids, monitor.passage.passed.tolist()))
        book = monitor.book
        length = live.tube.length
        xy = np.array([t.xy for t in tracks], dtype=float).reshape(-1, 2)
        alt = np.array([t.altitude_m for t in tracks], dtype=float)
        vel = np.array([t.v_xy for t in tracks], dtype=float).reshape(-1, 2)
        known = np.isfinite(xy[:, 0])
        if self.link is not None and wall - self._last_link >= 0.5:
            self._last_link = wall
            self._link = self.link.sample()
        flags, modes, lq, hz = [], [], [], []
        for t in tracks:
            i = t.sysid
            f = KNOWN if t.known else 0
            if i in live.lost:
                f |= LOST
            hb = live.heartbeats.get(i)
            if hb is not None:
                if hb[0] & MAV_ARMED:
                    f |= ARMED
                if hb[1] == HOLD_MODE:
                    f |= HOLDING
            if passed.get(i):
                f |= FINISHED
            if book is not None and book.origin_of(i) is None:
                f |= NOT_JUDGED
            flags.append(f)
            modes.append(MODE_INDEX.get(hb[1], -1) if hb is not None else -1)
            q, rate = self._link.get(i, (math.nan, 0.0))
            lq.append(int(round(100 * q)) if math.isfinite(q) else -1)
            hz.append(int(round(rate)))
        along = np.array([t.along_m for t in tracks], dtype=float)
        stamps = np.array([t.stamp_s for t in tracks], dtype=float)
        prog = _ints(np.clip(along / length, 0.0, 1.0), 1000.0)
        age = _ints(np.maximum(wall - stamps, 0.0), 1000.0)
        metrics = monitor.metrics()
        sep = separation_now(np.column_stack([xy, alt])[known])
        if wall - self._last_history >= HISTORY_PERIOD_S and live.phase in ("flying", "holding"):
            self._last_history = wall
            self.history.append((round(wall, 2), sep))
        safety = {k: metrics.get(k) for k in SAFETY_KEYS}
        safety["separation_now_m"] = sep
        safety["geofence_breaches"] = live.geofence_breaches
        return {
            "type": "frame", "t": round(wall, 3), "mission_id": live.mission_id, "version": live.plan.version,
            "phase": live.phase, "elapsed_s": live.elapsed_s,
            "x": _cm(xy[:, 0]), "y": _cm(xy[:, 1]), "z": _cm(alt), "vx": _cm(vel[:, 0]), "vy": _cm(vel[:, 1]),
            "f": flags, "m": modes, "p": prog, "age": age, "lq": lq, "hz": hz, "safety": safety,
        }
